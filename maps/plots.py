"""Plots of a scan: the paper's Fig. 15 surface, a heatmap with detections, the scan path.
Headless (Agg); axes labelled with units; every figure has a colour bar where colour
carries a value."""
from __future__ import annotations

from pathlib import Path

import numpy as np


#: picture formats by extension, and how each file begins (to never overwrite a
#: file that is not a picture of that kind)
FORMATS = {".png": (b"\x89PNG",), ".pdf": (b"%PDF",), ".svg": (b"<?xml", b"<svg"), ".jpg": (b"\xff\xd8",),
           ".jpeg": (b"\xff\xd8",)}


def check_picture_path(path) -> Path:
    """The file a picture written to ``path`` replaces (a symlink's target), checked:
    a known extension, a directory that exists and is writable, and nothing there but
    a picture of that format. ValueError (one line, naming the path) otherwise."""
    import os
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in FORMATS:
        raise ValueError(f"{p}: a picture needs one of the extensions {', '.join(FORMATS)}"
                         + (f" (not {p.suffix})" if p.suffix else ""))
    target = Path(os.path.realpath(p))
    if not target.parent.is_dir():
        raise ValueError(f"{p}: directory {target.parent} does not exist")
    if target.exists():
        if not target.is_file():
            raise ValueError(f"{p}: is {'a directory' if target.is_dir() else 'not a regular file'}; "
                             "give the path of a picture")
        with open(target, "rb") as fh:
            head = fh.read(8)
        if head and not head.lstrip().startswith(FORMATS[ext]):
            raise ValueError(f"{p}: exists and is not a {ext[1:].upper()} picture"
                             + (f" (it is {target})" if target != p.absolute() else "") + "; not overwritten")
    if not os.access(target.parent, os.W_OK):
        raise ValueError(f"{p}: cannot write in {target.parent} (read-only); give another -o")
    return target


def save_figure(fig, path, **kw):
    """Save atomically beside the (checked) target: an interrupted save leaves the old
    picture, or none."""
    import os
    import tempfile

    from .scanfile import _umask
    target = check_picture_path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=target.suffix, dir=target.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=120, **kw)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def plot_profile(m, path, *, label="stiffness (N/mm)", inclusions=None, truth=None, title="Stiffness profile"):
    """A one-row (or one-column) map as a line over its axis; detections and true balls
    (simulation) as spans. A 1-D map has no surface or heatmap to draw."""
    plt = _plt()
    along_x = len(m.y) == 1
    t, v = (m.x, m.stiffness[0]) if along_x else (m.y, m.stiffness[:, 0])
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(t, v, "-", color="C0", lw=1.5)
    for inc in inclusions or []:
        c = inc.center_mm[0 if along_x else 1]
        ax.axvspan(c - inc.diameter_mm / 2, c + inc.diameter_mm / 2, color="red", alpha=0.15)
    for k, tr in enumerate(truth or []):
        c = tr["center_mm"][0 if along_x else 1]
        ax.axvspan(c - tr["diameter_mm"] / 2, c + tr["diameter_mm"] / 2, fill=False, ec="0.4", ls="--",
                   label="true ball (simulation)" if k == 0 else None)
    if inclusions:
        ax.axvspan(np.nan, np.nan, color="red", alpha=0.15, label="detected")
    if inclusions or truth:
        ax.legend(loc="upper right", fontsize=8)
    where = f"Y = {m.y[0]:g} mm" if along_x else f"X = {m.x[0]:g} mm"
    ax.set_xlabel(_axes_names(m)[0 if along_x else 1])
    ax.set_ylabel(label)
    ax.set_title(f"{title} (one line, at {where})")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    try:
        save_figure(fig, path)
    finally:
        plt.close(fig)
    return path


#: axis labels of maps in a surface's own coordinates (imported records)
SURFACE_AXES = ("in-surface u (mm)", "in-surface v (mm)")


def _axes_names(m) -> tuple[str, str]:
    """The map's axis labels: stage X, Y for a scan; in-surface u, v for imported records."""
    if getattr(m, "metadata", {}).get("coordinates") == "surface":
        return SURFACE_AXES
    return "stage X (mm)", "stage Y (mm)"


def is_line(m) -> bool:
    """Whether ``m`` is a one-row or one-column map (drawn as a profile)."""
    return min(m.stiffness.shape) == 1


def plot_surface(m, path, *, title="Stiffness map", stride: int | None = None):
    """Fig. 15: the stiffness surface with its contour projected beneath it."""
    if is_line(m):
        return plot_profile(m, path, title=title)
    plt = _plt()
    K = m.stiffness
    X, Y = np.meshgrid(m.x, m.y)
    stride = stride or max(1, int(np.ceil(max(K.shape) / 300)))
    fig = plt.figure(figsize=(9, 6))
    ax = fig.add_subplot(projection="3d")
    Km = np.ma.masked_invalid(K)
    lo = float(np.nanmin(K)) if np.isfinite(K).any() else 0.0
    hi = float(np.nanmax(K)) if np.isfinite(K).any() else 1.0
    surf = ax.plot_surface(X[::stride, ::stride], Y[::stride, ::stride], Km[::stride, ::stride],
                           cmap="viridis", vmin=lo, vmax=hi, linewidth=0, antialiased=True, rcount=200, ccount=200)
    floor = lo - 0.35 * (hi - lo)
    if np.isfinite(K).sum() > 4 and hi > lo:
        ax.contour(X, Y, np.where(np.isfinite(K), K, lo), levels=10, zdir="z", offset=floor, cmap="viridis")
    ax.set_zlim(floor, hi)
    ax.set_xlabel(_axes_names(m)[0])
    ax.set_ylabel(_axes_names(m)[1])
    ax.set_zlabel("stiffness (N/mm)")
    span = [np.ptp(m.x), np.ptp(m.y), 0.5 * max(np.ptp(m.x), np.ptp(m.y))]
    ax.set_box_aspect([max(s, 1e-9) for s in span])
    ax.set_title(title)
    fig.colorbar(surf, ax=ax, shrink=0.6, label="stiffness (N/mm)")
    fig.tight_layout()
    try:
        save_figure(fig, path)
    finally:
        plt.close(fig)
    return path


def plot_heatmap(m, path, *, inclusions=None, truth=None, title="Stiffness map and detections"):
    """Heatmap with every detection outlined and labelled, and the true balls (simulation) dashed."""
    if is_line(m):
        return plot_profile(m, path, inclusions=inclusions, truth=truth, title=title)
    plt = _plt()
    from matplotlib.patches import Circle
    inclusions = m.inclusions if inclusions is None else inclusions
    fig, ax = plt.subplots(figsize=(10, min(10, max(3.0, 9 * np.ptp(m.y) / max(np.ptp(m.x), 1e-9) + 1.2))))
    im = ax.imshow(np.ma.masked_invalid(m.stiffness), origin="lower", cmap="viridis", aspect="equal",
                   extent=[m.x[0], m.x[-1], m.y[0], m.y[-1]], interpolation="nearest")
    fig.colorbar(im, ax=ax, label="stiffness (N/mm)", fraction=0.025, pad=0.02)
    for k, inc in enumerate(inclusions or []):
        c = Circle(inc.center_mm, inc.diameter_mm / 2, fill=False, ec="red", lw=1.8)
        ax.add_patch(c)
        ax.annotate(f"#{k + 1} {inc.diameter_mm:.1f} mm\n{inc.peak_n_per_mm:.2f} N/mm",
                    (inc.center_mm[0], inc.center_mm[1] + inc.diameter_mm / 2), color="red", fontsize=8,
                    ha="center", va="bottom", bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.8))
    for t in truth or []:
        ax.add_patch(Circle(t["center_mm"], t["diameter_mm"] / 2, fill=False, ec="white", lw=1.2, ls="--"))
    handles = [plt.Line2D([], [], color="red", lw=1.8, label="detected")]
    if truth:
        handles.append(plt.Line2D([], [], color="white", lw=1.2, ls="--", label="true ball (simulation)"))
    leg = ax.legend(handles=handles, loc="upper right", fontsize=8, facecolor="0.3", labelcolor="white")
    leg.get_frame().set_alpha(0.8)
    ax.set_xlabel(_axes_names(m)[0])
    ax.set_ylabel(_axes_names(m)[1])
    ax.set_title(title)
    fig.tight_layout()
    try:
        save_figure(fig, path, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def plot_path(x, y, done, stiffness, path, *, title="Scan path", names=None, order=None):
    """The planned path in visiting order; finished points coloured by stiffness.
    ``names``: the axes' labels (default stage X, Y). ``order``: the indices of the
    probes in the order they were taken (an adaptive scan: the rest of the lattice is
    drawn as points not probed)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, min(10, max(3.0, 9 * np.ptp(y) / max(np.ptp(x), 1e-9) + 1.2))))
    if order is None:
        ax.plot(x, y, "-", color="0.75", lw=0.8, zorder=1, label="planned path" if names is None else "record order")
        first = 0 if len(x) else None
    else:
        order = np.asarray(order, int)
        ax.plot(x[order], y[order], "-", color="0.6", lw=0.8, zorder=1, label="probing order")
        first = int(order[0]) if len(order) else None
    if first is not None:
        ax.plot(x[first], y[first], "g^", ms=8, label="start", zorder=3)
    if done.any():
        sc = ax.scatter(x[done], y[done], c=stiffness[done], s=12, cmap="viridis", zorder=2, label="measured")
        fig.colorbar(sc, ax=ax, label="stiffness (N/mm)", fraction=0.025, pad=0.02)
    if (~done).any() and order is not None:
        ax.scatter(x[~done], y[~done], s=1.5, color="0.8", zorder=0, label="not probed")
    elif (~done).any():
        ax.scatter(x[~done], y[~done], s=8, facecolors="none", edgecolors="0.5", zorder=2, label="pending")
    ax.set_aspect("equal")
    xl, yl = names or ("stage X (mm)", "stage Y (mm)")
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    ax.set_title(f"{title}: {int(done.sum())} of {len(x)} points measured")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    try:
        save_figure(fig, path)
    finally:
        plt.close(fig)
    return path


def plot_height(h, path, *, title="Surface height", label="stage Z of the surface (mm)"):
    """The measured surface: the stage Z of contact at each point (``h.stiffness`` holds it,
    mm), as the surface search found it. Its slope is the sample's tilt, its curvature the
    bow; the scan followed it point by point."""
    if is_line(h):
        return plot_profile(h, path, label=label, title=title)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, min(10, max(3.0, 9 * np.ptp(h.y) / max(np.ptp(h.x), 1e-9) + 1.2))))
    Z = np.ma.masked_invalid(h.stiffness)
    im = ax.imshow(Z, origin="lower", cmap="cividis", aspect="equal", extent=[h.x[0], h.x[-1], h.y[0], h.y[-1]],
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, label=label, fraction=0.025, pad=0.02)
    if Z.count() > 4 and float(Z.max() - Z.min()) > 0:
        cs = ax.contour(h.x, h.y, Z, levels=8, colors="k", linewidths=0.6)
        ax.clabel(cs, fmt="%.2f", fontsize=7)
    ax.set_xlabel(_axes_names(h)[0])
    ax.set_ylabel(_axes_names(h)[1])
    ax.set_title(f"{title}: {float(Z.min()):.3f} to {float(Z.max()):.3f} mm" if Z.count() else title)
    fig.tight_layout()
    try:
        save_figure(fig, path)
    finally:
        plt.close(fig)
    return path

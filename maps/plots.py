"""Plots of a scan: the paper's Fig. 15 surface, a heatmap with detections, the scan path,
the surface height, the contours over a photo of the sample.

Every public function builds a :class:`matplotlib.figure.Figure` (never pyplot: the
global backend is left alone, so these work in a notebook, a script or a server) and
returns it; given ``path`` it also saves it there. Axes are labelled with units, every
colour that carries a value has a colour bar the height of its axes, and legends sit
outside the data."""
from __future__ import annotations

from pathlib import Path

import numpy as np


#: picture formats by extension, and how each file begins (to never overwrite a
#: file that is not a picture of that kind)
FORMATS = {".png": (b"\x89PNG",), ".pdf": (b"%PDF",), ".svg": (b"<?xml", b"<svg"), ".jpg": (b"\xff\xd8",),
           ".jpeg": (b"\xff\xd8",)}


def check_picture_path(path, default_format: str = ".png") -> Path:
    """The file a picture written to ``path`` replaces (a symlink's target), checked:
    a known extension, a directory that exists and is writable, and nothing there but
    a picture of that format. ``-`` (standard output) and streams (a FIFO, /dev/stdout)
    are written as they are, in their name's format or ``default_format``. ValueError
    (one line, naming the path) otherwise (``maps.outputs`` says what is written how)."""
    from . import outputs
    p = Path(path)
    k = outputs.kind(p)
    ext = picture_format(p, default_format)
    if k != "file":
        return p
    if p.suffix.lower() not in FORMATS:
        raise ValueError(f"{p}: a picture needs one of the extensions {', '.join(FORMATS)}"
                         + (f" (not {p.suffix})" if p.suffix else ""))
    target = outputs.target(p)
    if target.exists():
        with open(target, "rb") as fh:   # a regular file (outputs.kind): a sniff never waits
            head = fh.read(8)
        if head and not head.lstrip().startswith(FORMATS[ext]):
            raise ValueError(f"{p}: exists and is not a {ext[1:].upper()} picture"
                             + (f" (it is {target})" if target != p.absolute() else "") + "; not overwritten")
    return target


def picture_format(path, default_format: str = ".png") -> str:
    """The picture format (".png", ".pdf", ...) a write to ``path`` makes: its extension's,
    else (``-``, /dev/stdout) ``default_format``."""
    ext = Path(str(path)).suffix.lower()
    return ext if ext in FORMATS else default_format


def save_figure(fig, path, default_format: str = ".png", **kw):
    """Save whole or not at all (``maps.outputs.open_output``): an interrupted save leaves
    the old picture, or none; ``-`` and streams get the bytes as they come."""
    from . import outputs
    check_picture_path(path, default_format)
    with outputs.open_output(path) as fh:
        fig.savefig(fh, dpi=120, format=picture_format(path, default_format)[1:], **kw)


def save_pages(figures, path, *, metadata=None):
    """Save ``figures`` as the pages of one PDF, whole or not at all (as
    :func:`save_figure`); ``metadata``: the PDF's document information (Title, ...)."""
    from matplotlib.backends.backend_pdf import PdfPages

    from . import outputs
    check_picture_path(path, ".pdf")
    with outputs.open_output(path) as fh, PdfPages(fh, metadata=metadata) as pdf:
        for fig in figures:
            pdf.savefig(fig)


#: the most pixels a drawn map keeps along each side: a page shows about 1200 (10 in at
#: 120 dpi); a finer map is drawn strided, so its picture costs no more memory than this
DISPLAY_PIXELS = 2000


def _display(x, y, *maps):
    """The axes ``x`` (nx,), ``y`` (ny,) and the maps (ny, nx) strided to at most
    ``DISPLAY_PIXELS`` along each side, for drawing only (the map itself is untouched)."""
    sx = max(1, -(-len(x) // DISPLAY_PIXELS))
    sy = max(1, -(-len(y) // DISPLAY_PIXELS))
    return (np.asarray(x)[::sx], np.asarray(y)[::sy], *(np.asarray(z)[::sy, ::sx] for z in maps))


#: the middle of the viridis scale: a legend's marker for "coloured by stiffness"
_MID = "#21918c"


def _figure(width_in: float, height_in: float):
    """A Figure of its own (no pyplot, no global state), laid out by constrained layout."""
    from matplotlib.figure import Figure
    return Figure(figsize=(width_in, height_in), layout="constrained")


def _canvas(figure, width_in: float, height_in: float):
    """``figure``: a Figure or SubFigure to draw into (a panel of a report's page), or
    None for a new Figure of its own of that size (inches)."""
    return figure if figure is not None else _figure(width_in, height_in)


def _finish(fig, path, **kw):
    """Save ``fig`` to ``path`` when one is given; the figure either way."""
    if path is not None:
        save_figure(fig, path, **kw)
    return fig


def _plan_size(x_span: float, y_span: float, *, width: float = 10.0, extra: float = 1.6) -> tuple[float, float]:
    """Figure size for a plan view drawn to scale: ``width`` inches, the height from the
    aspect ratio, plus ``extra`` inches for the title, labels and legend."""
    ratio = y_span / max(x_span, 1e-9)
    return width, float(np.clip(0.8 * width * ratio + extra, 3.2, 11.0))


def _colorbar(fig, mappable, ax, label: str):
    """A colour bar exactly the height of ``ax`` (an inset beside it: an equal-aspect
    axes is shorter than its slot, and a slot-height bar would overhang it); below a
    strip too flat for one beside it. Call it after the axes' limits are set."""
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    ratio = abs(y1 - y0) / max(abs(x1 - x0), 1e-12)   # drawn at equal aspect: the axes' height / width
    if ratio < 0.12:   # a strip a few mm high: a bar its height would be unreadable; one below it
        cb = fig.colorbar(mappable, ax=ax, location="bottom", shrink=0.6, aspect=40, label=label)
        cb.formatter.set_useOffset(False)
        cb.update_ticks()
        return cb
    # as wide as 2.5 % of a wide map, and no sliver beside a tall one
    cax = ax.inset_axes([1.02, 0.0, float(np.clip(0.025 * ratio, 0.025, 0.3)), 1.0])
    cb = fig.colorbar(mappable, cax=cax, label=label)
    cb.formatter.set_useOffset(False)   # the values as they are, never "+1e1"
    cb.update_ticks()
    return cb


def _legend_below(fig, handles, **kw):
    """The legend outside the data, under the axes, on one row."""
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncols=min(len(handles), 5), fontsize=8,
                   frameon=False, **kw)


def _half(v) -> float:
    """Half a grid step of axis ``v`` (mm), so a pixel is centred on its node."""
    return 0.5 * float(v[1] - v[0]) if len(v) > 1 else 0.5


def _extent(m) -> list[float]:
    hx, hy = _half(m.x), _half(m.y)
    return [float(m.x[0]) - hx, float(m.x[-1]) + hx, float(m.y[0]) - hy, float(m.y[-1]) + hy]


def silicone_level(K) -> tuple[float, float]:
    """The plain tissue's level and spread in a map ``K`` (N/mm): the sigma-clipped median
    (what stands out, the inclusions, clipped off) and the robust sigma of what is left.
    The spread is the tissue's own variation on the map, noise and nonuniformity both."""
    from .background import clipped_median
    from .robust import robust_sigma
    v = np.asarray(K, float)[np.isfinite(K)]
    if len(v) < 4:
        return (float(np.median(v)) if len(v) else 0.0), 0.0
    med = clipped_median(v)
    below = v[v <= med]   # the lower half holds no inclusion: its spread is the tissue's alone
    spread = float(robust_sigma(np.concatenate([below, 2 * med - below])))
    return med, spread


def contour_levels(K, *, sigmas: float = 3.0, most: int = 8) -> np.ndarray:
    """Contour levels of a stiffness map ``K`` (N/mm) that stand out of the tissue: from
    the tissue's level plus ``sigmas`` of its spread (:func:`silicone_level`) up to the
    map's maximum, at most ``most`` of them, spaced no closer than the spread. Plain
    silicone gets no contour (no squiggles of noise); empty when nothing stands out."""
    K = np.asarray(K, float)
    if not np.isfinite(K).any():
        return np.array([])
    med, spread = silicone_level(K)
    lo, hi = med + sigmas * max(spread, 1e-12), float(np.nanmax(K))
    if hi <= lo:
        return np.array([])
    n = int(min(most, max(1, np.floor((hi - lo) / max(spread, 1e-12)))))
    return np.linspace(lo, hi, n + 1)[:-1] if n > 1 else np.array([lo])


def _decimals(levels) -> int:
    """The fewest decimals (up to 6) that print every one of ``levels`` exactly: round
    contour levels (0.02 apart) get two, not a fixed three."""
    levels = np.asarray(levels, float)
    for d in range(7):
        if np.allclose(np.round(levels, d), levels, rtol=0, atol=1e-9 * max(1.0, np.abs(levels).max())):
            return d
    return 6


def _axes_names(m) -> tuple[str, str]:
    """The map's axis labels: stage X, Y for a scan; in-surface u, v for imported records."""
    if getattr(m, "metadata", {}).get("coordinates") == "surface":
        return SURFACE_AXES
    return "stage X (mm)", "stage Y (mm)"


#: axis labels of maps in a surface's own coordinates (imported records)
SURFACE_AXES = ("in-surface u (mm)", "in-surface v (mm)")


def is_line(m) -> bool:
    """Whether ``m`` is a one-row or one-column map (drawn as a profile)."""
    return min(m.stiffness.shape) == 1


def _inside(truth, region):
    """The true balls (simulation) whose centre lies in ``region`` (x0, x1, y0, y1), mm."""
    if region is None or not truth:
        return list(truth or [])
    x0, x1, y0, y1 = region
    return [t for t in truth if x0 <= t["center_mm"][0] <= x1 and y0 <= t["center_mm"][1] <= y1]


#: what a map's values are (``m.metadata["quantity"]``, default the stiffness), as axes name them
QUANTITY_LABELS = {"stiffness": "stiffness (N/mm)", "modulus": "Hertz modulus (kPa)"}


def quantity(m) -> str:
    """What map ``m`` holds: "stiffness" (N/mm), or "modulus" (kPa) for a map of the Hertz
    modulus layer (``maps.layer_map``)."""
    return getattr(m, "metadata", {}).get("quantity", "stiffness")


def _label(m) -> str:
    return QUANTITY_LABELS[quantity(m)]


#: the gid of the probe markers ``points=`` draws: the usable probes, and the measured ones
#: the map left out (flagged: force limit, no contact, unfit, ...)
PROBES_USABLE, PROBES_UNUSABLE = "probes: usable", "probes: not usable"


def _probes(ax, points, handles):
    """The measured probes over a plan view: ``points`` = (x, y, usable) (n,) each, mm
    and bool; small hollow dots for the usable ones (the map's data), red crosses for the
    rest; one legend entry each, with its count."""
    from matplotlib.lines import Line2D
    if points is None:
        return
    x, y, ok = (np.asarray(a) for a in points)
    ok = ok.astype(bool)
    if ok.any():
        ax.scatter(x[ok], y[ok], s=5, facecolors="none", edgecolors="k", linewidths=0.4, alpha=0.7, zorder=3,
                   gid=PROBES_USABLE)
        handles.append(Line2D([], [], ls="", marker="o", mfc="none", mec="k", mew=0.6, ms=3.5,
                              label=f"probe ({int(ok.sum())} usable)"))
    if (~ok).any():
        ax.scatter(x[~ok], y[~ok], s=10, marker="x", color="red", linewidths=0.7, zorder=3, gid=PROBES_UNUSABLE)
        handles.append(Line2D([], [], ls="", marker="x", color="red", ms=4,
                              label=f"probe not usable ({int((~ok).sum())}: flagged, left out of the map)"))


def _image(ax, m, Z, *, cmap, outline=None, **kw):
    """Map ``m``'s values ``Z`` (its grid) as an image, pixels centred on the nodes. With
    ``outline`` (a closed polygon (k, 2) mm, or a list of them: ``maps.views.probed_outline``)
    the image is clipped to it, its NaN pixels within filled from their nearest for
    drawing, so the edge of a scattered map's probed area is its true smooth shape, not
    its pixels' stairs; the outline is drawn as a thin line."""
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MPath
    ext = _extent(m)
    Z = _display(m.x, m.y, Z)[2]
    if outline is not None:
        from .views import fill_nearest
        polys = [np.asarray(outline, float)] if np.ndim(outline) == 2 else [np.asarray(p, float) for p in outline]
        im = ax.imshow(np.ma.masked_invalid(fill_nearest(Z)), origin="lower", cmap=cmap, aspect="equal", extent=ext,
                       interpolation="none", **kw)
        clip = PathPatch(MPath.make_compound_path(*(MPath(p, closed=True) for p in polys)), transform=ax.transData,
                         fc="none", ec="0.35", lw=0.6, zorder=2, gid="probed outline")
        ax.add_patch(clip)
        im.set_clip_path(clip)
        return im
    # "none": a PDF holds the map's own pixels (a PNG looks as with "nearest")
    return ax.imshow(np.ma.masked_invalid(Z), origin="lower", cmap=cmap, aspect="equal", extent=ext,
                     interpolation="none", **kw)


def plot_profile(m, path=None, *, label=None, inclusions=None, truth=None, title="Stiffness profile",
                 samples=None, where=None, figure=None):
    """A one-row (or one-column) map ``m`` as a line over its axis (mm); detections and
    true balls (simulation) as spans. A 1-D map has no surface or heatmap to draw. Where
    ``m`` carries a standard deviation (``metadata["std"]``, as ``maps.views.section``
    cuts it) a band of +-2 of it is drawn about the line. ``samples``: (t, v) the
    measured values near the line (t along it, mm), drawn as points; ``where``: the
    title's words for the line's place (default "one line, at Y = ..."). Returns the
    Figure (saved to ``path`` when given)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    label = _label(m) if label is None else label
    along_x = len(m.y) == 1
    t, v = (m.x, m.stiffness[0]) if along_x else (m.y, m.stiffness[:, 0])
    std = m.metadata.get("std")
    std = np.ravel(std) if isinstance(std, np.ndarray) and std.size == v.size else None
    fig = _canvas(figure, 10, 4.2)
    ax = fig.add_subplot()
    handles = []
    if std is not None:
        ax.fill_between(t, v - 2 * std, v + 2 * std, color="C0", alpha=0.22, lw=0, gid="error band")
    ax.plot(t, v, "-", color="C0", lw=1.5, gid="profile")
    handles.append(Line2D([], [], color="C0", lw=1.5, label=label))
    if std is not None:
        handles.append(Patch(color="C0", alpha=0.22, label="+-2 standard deviations"))
    if samples is not None and len(samples[0]):
        ax.plot(samples[0], samples[1], "o", ms=3, mfc="none", mec="k", mew=0.6, gid="samples near the line")
        handles.append(Line2D([], [], ls="", marker="o", mfc="none", mec="k", ms=4,
                              label="measured, within half a step of the line"))
    for inc in inclusions or []:
        c = inc.center_mm[0 if along_x else 1]
        ax.axvspan(c - inc.diameter_mm / 2, c + inc.diameter_mm / 2, color="red", alpha=0.15)
    for tr in truth or []:
        c = tr["center_mm"][0 if along_x else 1]
        ax.axvspan(c - tr["diameter_mm"] / 2, c + tr["diameter_mm"] / 2, fill=False, ec="0.4", ls="--")
    if inclusions:
        handles.append(Patch(color="red", alpha=0.15, label="detected"))
    if truth:
        handles.append(Patch(fill=False, ec="0.4", ls="--", label="true ball (simulation)"))
    _legend_below(fig, handles)
    names = _axes_names(m)
    if where is None:
        at = f"{names[1 if along_x else 0].split(' (')[0]} = {(m.y[0] if along_x else m.x[0]):g} mm"
        where = f"one line, at {at}"
    ax.set_xlabel(names[0 if along_x else 1])
    ax.set_ylabel(label)
    ax.set_title(f"{title} ({where})")
    ax.grid(alpha=0.3)
    return _finish(fig, path)


def _ticks(ax, axis: str, span: float, longest: float):
    """At most as many ticks as fit the axis's share of the longest side (no overlap)."""
    from matplotlib.ticker import MaxNLocator
    n = int(np.clip(round(7 * span / max(longest, 1e-9)), 2, 7))
    getattr(ax, f"{axis}axis").set_major_locator(MaxNLocator(nbins=n, steps=[1, 2, 2.5, 5, 10]))


def plot_surface(m, path=None, *, title="Stiffness map", max_facets: int = 250, figure=None, zoom: float = 1.25):
    """The paper's Fig. 15: the stiffness surface of map ``m`` (N/mm over stage mm), x and
    y to scale, with the contours that stand out of the tissue (:func:`contour_levels`)
    projected beneath it. ``max_facets``: the most facets drawn along a side (a finer map
    is strided). Returns the Figure (saved to ``path`` when given)."""
    from matplotlib.ticker import MaxNLocator
    if min(m.stiffness.shape) < 3:   # one or two lines: no surface to speak of
        return plot_profile(m if is_line(m) else _first_line(m), path, title=title, figure=figure)
    K = m.stiffness
    X, Y = np.meshgrid(m.x, m.y)
    sx, sy = float(np.ptp(m.x)), float(np.ptp(m.y))
    longest = max(sx, sy, 1e-9)
    fig = _canvas(figure, 9.0, float(np.clip(3.2 + 4.0 * sy / longest, 4.0, 8.0)))
    ax = fig.add_subplot(projection="3d")
    fin = np.isfinite(K)
    lo = float(np.nanmin(K)) if fin.any() else 0.0
    hi = float(np.nanmax(K)) if fin.any() else 1.0
    hi = hi if hi > lo else lo + 1.0
    stride = max(1, int(np.ceil(max(K.shape) / max_facets)))
    # no edges and no antialiasing: the facets' seams are what draws a moire mesh
    surf = ax.plot_surface(X, Y, np.ma.masked_invalid(K), rstride=stride, cstride=stride, cmap="viridis",
                           vmin=lo, vmax=hi, linewidth=0, edgecolor="none", antialiased=False, shade=False)
    floor = lo - 0.6 * (hi - lo)   # room for the contours beneath, seen past the surface
    levels = contour_levels(K)
    if fin.sum() > 4 and len(levels):
        ax.contour(X, Y, np.where(fin, K, lo), levels=levels, zdir="z", offset=floor, cmap="viridis",
                   vmin=lo, vmax=hi, linewidths=0.9)
    ax.set_zlim(floor, hi)
    xl, yl = _axes_names(m)
    ax.set_xlabel(xl, labelpad=8)
    ax.set_ylabel(yl, labelpad=8)
    ax.set_zlabel(_label(m), labelpad=6)
    _ticks(ax, "x", sx, longest)
    _ticks(ax, "y", sy, longest)
    zt = MaxNLocator(4).tick_values(max(lo, 0.0), hi)
    ax.set_zticks(zt[(zt >= lo - 1e-12) & (zt <= hi + 1e-12)])   # no value ticks on the contour floor
    ax.set_box_aspect((max(sx, 1e-9), max(sy, 1e-9), 0.35 * longest), zoom=zoom)   # zoom: of the axes box
    ax.view_init(elev=25, azim=-60)
    ax.set_title(title + ("" if len(levels) else "\n(no contour: nothing stands 3 sigma above the tissue)"))
    # below, not beside: a bar at the side covers the z axis's label
    cb = fig.colorbar(surf, ax=ax, location="bottom", shrink=0.5, aspect=40, pad=0.02, label=_label(m))
    cb.formatter.set_useOffset(False)
    return _finish(fig, path)


def _first_line(m):
    """The first row of a two-row map, as a one-row map (drawn as a profile)."""
    from .stiffness import StiffnessMap
    return StiffnessMap(m.x, m.y[:1], m.stiffness[:1], dict(getattr(m, "metadata", {})))


def _label_inclusions(ax, inclusions, *, color="red"):
    """Outline and number each detection; its label above the ball, or below it when
    above would leave the axes."""
    from matplotlib.patches import Circle
    top = ax.get_ylim()[1]
    for k, inc in enumerate(inclusions or []):
        cx, cy = inc.center_mm
        r = inc.diameter_mm / 2
        ax.add_patch(Circle((cx, cy), r, fill=False, ec=color, lw=1.8))
        above = cy + r + 0.12 * (top - ax.get_ylim()[0]) < top
        peak = (f"{inc.peak_kpa:.4g} kPa" if np.isfinite(getattr(inc, "peak_kpa", np.nan)) else
                f"{inc.peak_n_per_mm:.2f} N/mm")
        ax.annotate(f"#{k + 1} {inc.diameter_mm:.1f} mm, {peak}",
                    (cx, cy + r if above else cy - r), xytext=(0, 3 if above else -3), textcoords="offset points",
                    color=color, fontsize=8, ha="center", va="bottom" if above else "top", annotation_clip=True,
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.8))


def _region_box(ax, region, **kw):
    from matplotlib.patches import Rectangle
    x0, x1, y0, y1 = region
    return ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, **kw))


def plot_heatmap(m, path=None, *, inclusions=None, truth=None, region=None, title="Stiffness map and detections",
                 points=None, outline=None, figure=None):
    """Map ``m`` (N/mm, or kPa for a modulus map: :func:`quantity`, over stage mm) as an image, pixels centred on the grid nodes, with
    every detection outlined and numbered and the true balls (simulation) dashed.

    ``region``: (x0, x1, y0, y1) mm, the planned scan region; the axes span it (a partial
    scan keeps the whole plan's extent, its unscanned part blank) and only the true balls
    inside it are drawn. ``inclusions``: default ``m.inclusions``. ``points``: the
    probes (x, y, usable), drawn small (``PROBES_USABLE``, ``PROBES_UNUSABLE``);
    ``outline``: the probed area's polygon, the image clipped to it (a scattered map's
    smooth edge: ``maps.views.probed_outline``). Returns the Figure (saved to ``path``
    when given)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    inclusions = m.inclusions if inclusions is None else inclusions
    if is_line(m):
        return plot_profile(m, path, inclusions=inclusions, truth=_inside(truth, region), title=title, figure=figure)
    ext = _extent(m)
    if region is not None:
        hx, hy = _half(m.x), _half(m.y)
        view = [min(ext[0], region[0] - hx), max(ext[1], region[1] + hx),
                min(ext[2], region[2] - hy), max(ext[3], region[3] + hy)]
    else:
        view = ext
    fig = _canvas(figure, *_plan_size(view[1] - view[0], view[3] - view[2]))
    ax = fig.add_subplot()
    im = _image(ax, m, m.stiffness, cmap="viridis", outline=outline)
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    ax.set_facecolor("0.92")   # unmeasured: light grey, not a colour of the scale
    _colorbar(fig, im, ax, _label(m))
    handles = [Line2D([], [], color="red", lw=1.8, label="detected (#: by rows from the top, each row left to right)")] \
        if inclusions else []
    _probes(ax, points, handles)
    if region is not None and view != ext:
        _region_box(ax, region, ec="0.3", lw=1.0, ls=":")
        handles.append(Patch(fill=False, ec="0.3", ls=":", label="planned region (not all scanned)"))
    _label_inclusions(ax, inclusions)
    shown = _inside(truth, region)
    for t in shown:
        from matplotlib.patches import Circle
        ax.add_patch(Circle(t["center_mm"], t["diameter_mm"] / 2, fill=False, ec="white", lw=1.2, ls="--"))
    if shown:
        handles.append(Line2D([], [], color="0.5", lw=1.2, ls="--", label="true ball (simulation)"))
    _legend_below(fig, handles)
    ax.set_xlabel(_axes_names(m)[0])
    ax.set_ylabel(_axes_names(m)[1])
    ax.set_title(title)
    return _finish(fig, path)


#: what a standard deviation map's colour bar names, by the map's quantity
STD_LABELS = {"stiffness": "standard deviation of the stiffness (N/mm)",
              "modulus": "standard deviation of the Hertz modulus (kPa)"}


def plot_std(s, path=None, *, inclusions=None, points=None, outline=None, title="Map uncertainty"):
    """The standard deviation map ``s`` (``maps.views.std_map``: N/mm, or kPa for the
    modulus) as an image on the map's grid, with the detections outlined, the probes
    (``points`` = (x, y, usable)) and the probed area's ``outline`` as ``plot_heatmap``
    draws them; how it was found under the title (``s.metadata["std_method"]``). A
    one-line map is drawn as its profile. Returns the Figure (saved to ``path`` when
    given)."""
    from matplotlib.lines import Line2D
    label = STD_LABELS[quantity(s)]
    how = s.metadata.get("std_method", "")
    if is_line(s):
        return plot_profile(s, path, label=label, title=title)
    ext = _extent(s)
    fig = _figure(*_plan_size(ext[1] - ext[0], ext[3] - ext[2], extra=1.9))
    ax = fig.add_subplot()
    S = np.asarray(s.stiffness, float)
    im = _image(ax, s, S, cmap="magma", outline=outline, vmin=0.0,
                vmax=float(np.nanmax(S)) if np.isfinite(S).any() and np.nanmax(S) > 0 else 1.0)
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_facecolor("0.92")
    _colorbar(fig, im, ax, label)
    handles = []
    if inclusions:
        _label_inclusions(ax, inclusions, color="cyan")
        handles.append(Line2D([], [], color="cyan", lw=1.8, label="detected"))
    _probes(ax, points, handles)
    _legend_below(fig, handles)
    ax.set_xlabel(_axes_names(s)[0])
    ax.set_ylabel(_axes_names(s)[1])
    fin = S[np.isfinite(S)]
    rng = f": {fin.min():.3g} to {fin.max():.3g} {label.rsplit('(', 1)[1][:-1]}" if len(fin) else ""
    ax.set_title(f"{title}{rng}" + (f"\n{how}" if how else ""), fontsize=10)
    return _finish(fig, path)


def plot_difference(c, path=None, *, names=("A", "B"), axes=None, title=None):
    """The difference map of a comparison (``maps.compare.Comparison``): B - A over the
    common region (N/mm, or kPa for two modulus maps), in a diverging colour map centred
    at 0 with symmetric limits (the largest |B - A|), unmeasured pixels grey; A's
    detections solid black, B's dashed magenta, and each match joined by a line.

    ``names``: the two maps' names (their files) in the legend and title; ``axes``: the
    axis labels (default stage X, Y). Returns the Figure (saved to ``path`` when given)."""
    from matplotlib.colors import TwoSlopeNorm
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle
    na, nb = names
    D = np.asarray(c.difference, float)
    fin = np.isfinite(D)
    lim = float(np.max(np.abs(D[fin]))) if fin.any() else 0.0
    lim = lim if lim > 0 else 1e-9   # two equal maps: a scale around 0 all the same
    hx, hy = _half(c.x), _half(c.y)
    ext = [float(c.x[0]) - hx, float(c.x[-1]) + hx, float(c.y[0]) - hy, float(c.y[-1]) + hy]
    fig = _figure(*_plan_size(ext[1] - ext[0], ext[3] - ext[2]))
    ax = fig.add_subplot()
    im = ax.imshow(np.ma.masked_invalid(_display(c.x, c.y, D)[2]), origin="lower", cmap="RdBu_r", aspect="equal",
                   extent=ext, interpolation="nearest", norm=TwoSlopeNorm(0.0, -lim, lim))
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_facecolor("0.92")   # measured in one map only, or in neither
    what = "Hertz modulus" if c.unit == "kPa" else "stiffness"
    _colorbar(fig, im, ax, f"{what} B - A ({c.unit})")
    handles = []
    for incs, style, name in ((c.inclusions_a, dict(ec="black", ls="-"), na), (c.inclusions_b, dict(ec="m", ls="--"), nb)):
        for inc in incs:
            ax.add_patch(Circle(inc.center_mm, inc.diameter_mm / 2, fill=False, lw=1.5, **style))
        if incs:
            handles.append(Line2D([], [], color=style["ec"], ls=style["ls"], lw=1.5, label=f"detected in {name}"))
    for m in c.matches:
        (xa, ya), (xb, yb) = c.inclusions_a[m.a].center_mm, c.inclusions_b[m.b].center_mm
        ax.plot([xa, xb], [ya, yb], color="0.1", lw=1.2, marker="o", ms=2.5, zorder=5)
    if c.matches:
        handles.append(Line2D([], [], color="0.1", lw=1.2, marker="o", ms=2.5, label="matched (centres joined)"))
    _legend_below(fig, handles)
    xl, yl = axes or ("stage X (mm)", "stage Y (mm)")
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    rms = f"rms {c.rms_difference:.3g} {c.unit}, mean {c.mean_difference:+.3g} {c.unit}"
    ax.set_title(title or f"{nb} - {na}: {what} difference ({rms})", fontsize=10)
    return _finish(fig, path)


def _arrows(ax, x, y, *, count: int = 40, color="0.25"):
    """Arrowheads pointing the way the polyline (x, y) is travelled: one at the middle of
    each straight run (a serpentine's rows), at most ``count`` evenly chosen runs."""
    if len(x) < 2:
        return
    d = np.column_stack([np.diff(x), np.diff(y)])
    seg = np.hypot(d[:, 0], d[:, 1])
    u = d / np.where(seg > 0, seg, 1.0)[:, None]
    # a new run where the direction turns (or the path stands still)
    turn = np.concatenate([[True], np.einsum("ij,ij->i", u[1:], u[:-1]) < 0.999]) | (seg <= 0)
    starts = np.nonzero(turn)[0]
    ends = np.concatenate([starts[1:], [len(seg)]])
    length = np.array([seg[a:b].sum() for a, b in zip(starts, ends)])
    # the long runs only: a serpentine's rows, not its 1 mm steps between them
    runs = [(a, b) for a, b, L in zip(starts, ends, length) if L > 0 and L >= 0.25 * length.max()]
    if len(runs) > count:
        runs = [runs[i] for i in np.unique(np.linspace(0, len(runs) - 1, count).round().astype(int))]
    for a, b in runs:
        s = np.concatenate([[0.0], np.cumsum(seg[a:b])])
        i = a + int(np.clip(np.searchsorted(s, s[-1] / 2) - 1, 0, b - a - 1))
        t = (s[-1] / 2 - s[i - a]) / seg[i] if seg[i] > 0 else 0.0
        px, py = x[i] + t * d[i, 0], y[i] + t * d[i, 1]
        ax.annotate("", xy=(px + 1e-3 * u[i, 0], py + 1e-3 * u[i, 1]), xytext=(px, py),
                    arrowprops=dict(arrowstyle="-|>", color=color, lw=0, mutation_scale=12), zorder=4)


def _overview(ax, limits, outline, region, view):
    """The whole of the stage's soft limits, with the sample, the planned region and the
    main panel's view in it: where on the stage the scan lies."""
    from matplotlib.patches import Rectangle
    _region_box(ax, limits, ec="red", lw=1.2, ls="--")
    if outline is not None:
        ax.add_patch(Rectangle((outline[0], outline[2]), outline[1] - outline[0], outline[3] - outline[2],
                               fc="#f3e6d0", ec="#a0784a", lw=1.0))
    if region is not None:
        _region_box(ax, region, ec="0.3", lw=1.0, ls=":")
    _region_box(ax, view, ec="C0", lw=1.0)
    m = 0.04 * max(limits[1] - limits[0], limits[3] - limits[2])
    ax.set_xlim(min(limits[0], view[0]) - m, max(limits[1], view[1]) + m)
    ax.set_ylim(min(limits[2], view[2]) - m, max(limits[3], view[3]) + m)
    ax.set_aspect("equal")
    ax.set_title("on the stage", fontsize=9)
    ax.set_xlabel("stage X (mm)", fontsize=8)
    ax.tick_params(labelsize=7)


def plot_path(x, y, done, stiffness, path=None, *, title="Scan path", names=None, order=None, outline=None,
              limits=None, region=None, figure=None):
    """The path of a scan: the planned points ``x``, ``y`` (n,) mm in visiting order, the
    finished ones (``done``, (n,) bool) coloured by ``stiffness`` (n,) N/mm, arrowheads
    in the direction travelled and the start and end marked.

    ``names``: the axes' labels (default stage X, Y). ``order``: the indices of the probes
    in the order they were taken (an adaptive scan: the rest of the lattice is drawn as
    points not probed). ``outline``: (x0, x1, y0, y1) mm of the sample (the simulated
    strip); ``limits``: the stage's soft limits (x0, x1, y0, y1) mm; ``region``: the
    planned region. Each is drawn when given, so a plan shows where the probe will go
    before anything moves. ``figure``: a Figure or SubFigure to draw into (a report's
    panel; default a new one). Returns the Figure (saved to ``path`` when given)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    x, y, done = np.asarray(x, float), np.asarray(y, float), np.asarray(done, bool)
    stiffness = np.asarray(stiffness, float)
    near = [b for b in (outline, region) if b is not None]
    xs = np.concatenate([x] + [np.asarray(b[:2], float) for b in near]) if len(x) or near else np.zeros(1)
    ys = np.concatenate([y] + [np.asarray(b[2:], float) for b in near]) if len(y) or near else np.zeros(1)
    pad = 0.03 * max(np.ptp(xs), np.ptp(ys), 1.0)
    view = (xs.min() - pad, xs.max() + pad, ys.min() - pad, ys.max() + pad)
    # soft limits far larger than the scan get a small overview of their own beside it
    overview = limits is not None and ((limits[1] - limits[0]) * (limits[3] - limits[2])
                                       > 4 * (view[1] - view[0]) * (view[3] - view[2]))
    if limits is not None and not overview:
        view = (min(view[0], limits[0] - pad), max(view[1], limits[1] + pad),
                min(view[2], limits[2] - pad), max(view[3], limits[3] + pad))
    w, h = _plan_size(view[1] - view[0], view[3] - view[2], extra=2.0)
    fig = _canvas(figure, w + (2.5 if overview else 0), h)
    if overview:
        ax, ov = fig.subplots(1, 2, width_ratios=[4, 1])
        _overview(ov, limits, outline, region, view)
    else:
        ax = fig.add_subplot()
    ax.set_xlim(view[0], view[1])   # first: the colour bar's shape follows the axes'
    ax.set_ylim(view[2], view[3])
    handles = []
    if limits is not None:
        _region_box(ax, limits, ec="red", lw=1.2, ls="--", zorder=0)
        handles.append(Patch(fill=False, ec="red", ls="--", label="stage soft limits" + (" (overview, right)" if overview else "")))
    if outline is not None:
        from matplotlib.patches import Rectangle
        ax.add_patch(Rectangle((outline[0], outline[2]), outline[1] - outline[0], outline[3] - outline[2],
                               fc="#f3e6d0", ec="#a0784a", lw=1.2, zorder=0))
        handles.append(Patch(fc="#f3e6d0", ec="#a0784a", label="sample (simulated strip)"))
    if region is not None:
        _region_box(ax, region, ec="0.3", lw=1.0, ls=":", zorder=1)
        handles.append(Patch(fill=False, ec="0.3", ls=":", label="planned region"))
    seq = np.arange(len(x)) if order is None else np.asarray(order, int)
    label = ("planned path" if names is None else "record order") if order is None else "probing order"
    if len(seq):
        ax.plot(x[seq], y[seq], "-", color="0.45", lw=1.0, zorder=1)
        _arrows(ax, x[seq], y[seq])
        handles.append(Line2D([], [], color="0.45", lw=1.0, marker=">", ms=5, label=label))
    if (~done).any() and order is not None:
        ax.scatter(x[~done], y[~done], s=1.5, color="0.7", zorder=0)
        handles.append(Line2D([], [], ls="", marker=".", color="0.7", label="not probed"))
    elif (~done).any():
        ax.scatter(x[~done], y[~done], s=8, facecolors="none", edgecolors="0.5", lw=0.6, zorder=2)
        handles.append(Line2D([], [], ls="", marker="o", mfc="none", mec="0.5", ms=4, label="pending"))
    if done.any():
        sc = ax.scatter(x[done], y[done], c=stiffness[done], s=12, cmap="viridis", zorder=2)
        _colorbar(fig, sc, ax, "stiffness (N/mm)")
        handles.append(Line2D([], [], ls="", marker="o", color=_MID, ms=4, label="measured (colour: stiffness)"))
    if len(seq):
        partial = order is None and done.any() and not done.all()
        ax.plot(x[seq[0]], y[seq[0]], "^", color="limegreen", mec="k", ms=10, zorder=5)
        ax.plot(x[seq[-1]], y[seq[-1]], "s", color="orangered", mec="k", ms=8, zorder=5)
        handles += [Line2D([], [], ls="", marker="^", color="limegreen", mec="k", ms=8, label="start"),
                    Line2D([], [], ls="", marker="s", color="orangered", mec="k", ms=7,
                           label="planned end" if partial else "end")]
        if partial:   # a scan that stopped: where it stopped
            last = int(np.nonzero(done)[0][-1])
            ax.plot(x[last], y[last], "o", ms=11, mfc="none", mec="red", mew=2, zorder=5)
            handles.append(Line2D([], [], ls="", marker="o", mfc="none", mec="red", mew=2, ms=8,
                                  label="last measured"))
    ax.set_aspect("equal")
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    xl, yl = names or ("stage X (mm)", "stage Y (mm)")
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    ax.set_title(f"{title}: {int(done.sum())} of {len(x)} points measured" if done.any() else
                 f"{title}: {len(x)} points")
    _legend_below(fig, handles)
    return _finish(fig, path)


def plot_height(h, path=None, *, title="Surface height", label="stage Z of the surface (mm)", unit="mm",
                points=None, outline=None, caption=None, figure=None):
    """The measured surface: the stage Z of contact at each point (``h.stiffness`` holds it,
    mm), as the surface search found it, with labelled contours at round heights. Its
    slope is the sample's tilt, its curvature the bow; the scan followed it point by
    point. ``h`` may hold any height (``maps.views.plane_departure``'s, in ``unit``, as
    ``label`` says); ``points``, ``outline`` as ``plot_heatmap`` draws them; ``caption``
    a line under the title. Returns the Figure (saved to ``path`` when given)."""
    from matplotlib.ticker import MaxNLocator
    if is_line(h):
        fig = plot_profile(h, None, label=label, title=title, figure=figure)
        if caption:
            fig.axes[0].set_title(f"{fig.axes[0].get_title()}\n{caption}", fontsize=10)
        return _finish(fig, path)
    ext = _extent(h)
    fig = _canvas(figure, *_plan_size(ext[1] - ext[0], ext[3] - ext[2], extra=1.6 + (0.3 if caption else 0)))
    ax = fig.add_subplot()
    hx, hy, Z = _display(h.x, h.y, h.stiffness)
    Z = np.ma.masked_invalid(Z)
    im = _image(ax, h, h.stiffness, cmap="cividis", outline=outline)
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    _colorbar(fig, im, ax, label)
    handles = []
    _probes(ax, points, handles)
    _legend_below(fig, handles)
    if Z.count() > 4 and float(Z.max() - Z.min()) > 0:
        levels = MaxNLocator(nbins=7, steps=[1, 2, 2.5, 5, 10]).tick_values(float(Z.min()), float(Z.max()))
        levels = levels[(levels > float(Z.min())) & (levels < float(Z.max()))]
        if len(levels):
            cs = ax.contour(hx, hy, Z, levels=levels, colors="k", linewidths=0.6)
            ax.clabel(cs, fmt=f"%.{_decimals(levels)}f", fontsize=7)
    ax.set_xlabel(_axes_names(h)[0])
    ax.set_ylabel(_axes_names(h)[1])
    digits = 3 if unit == "mm" else 1
    text = f"{title}: {float(Z.min()):.{digits}f} to {float(Z.max()):.{digits}f} {unit}" if Z.count() else title
    ax.set_title(text + (f"\n{caption}" if caption else ""), fontsize=10 if caption else None)
    return _finish(fig, path)


#: a photo is drawn from at most this many pixels along its longer side (a 50 Mpx camera
#: picture would otherwise take gigabytes to draw behind a map of a few thousand points)
PHOTO_MAX_SIDE = 3000
#: and refused beyond this many pixels in all (a decompression bomb, not a photo)
PHOTO_MAX_PIXELS = 400_000_000


def read_photo(path) -> np.ndarray:
    """A photo of the sample as an image array (PNG, JPEG and what else Pillow reads),
    reduced to at most PHOTO_MAX_SIDE pixels along its longer side; greyscale stays one
    channel. ValueError (one line, naming the file) when it cannot be read."""
    from PIL import Image
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{p}: is a directory; give --photo the path of a PNG or JPEG of the sample")
    if not p.is_file():
        raise ValueError(f"{p}: no such photo; give --photo the path of a PNG or JPEG of the sample")
    try:
        with Image.open(p) as im:
            w, h = im.size
            if w * h > PHOTO_MAX_PIXELS:
                raise ValueError(f"{p}: {w} x {h} pixels is more than a photo of a sample needs "
                                 f"(at most {PHOTO_MAX_PIXELS // 1_000_000} Mpx); reduce it")
            im.draft(None, (PHOTO_MAX_SIDE, PHOTO_MAX_SIDE))   # JPEG: decode at a reduced scale
            im = im.convert("L" if im.mode in ("1", "L", "I", "I;16", "F") else "RGBA" if "A" in im.mode else "RGB")
            im.thumbnail((PHOTO_MAX_SIDE, PHOTO_MAX_SIDE))
            img = np.asarray(im)
    except ValueError:
        raise
    except Exception as exc:   # Pillow's many errors for a file that is not an image
        raise ValueError(f"{p}: cannot read it as an image ({type(exc).__name__}: {exc}); "
                         "give a PNG or JPEG") from None
    if img.ndim not in (2, 3) or min(img.shape[:2]) < 2:
        raise ValueError(f"{p}: is not a picture (array of shape {img.shape})")
    return img


def plot_overlay(m, photo, extent_mm, path=None, *, inclusions=None, title="Stiffness contours on the sample"):
    """The stiffness contours of map ``m`` that stand out of the tissue
    (:func:`contour_levels`) drawn over a photo of the sample, as the paper's Fig. 15
    shows them on top of the silicone strip.

    ``photo``: an image array (h, w[, 3 or 4]), or a path (:func:`read_photo`);
    ``extent_mm``: (x0, x1, y0, y1), the stage X, Y (mm) of the photo's left, right,
    bottom and top edges (the photo's top row is drawn at y1). ``inclusions``: outlined
    and numbered (default ``m.inclusions``). Returns the Figure (saved to ``path`` when
    given)."""
    from matplotlib.lines import Line2D
    img = read_photo(photo) if isinstance(photo, (str, Path)) else np.asarray(photo)
    x0, x1, y0, y1 = (float(v) for v in extent_mm)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"photo extent must be x0,x1,y0,y1 with x1 > x0 and y1 > y0 (mm), got {list(extent_mm)}")
    inclusions = m.inclusions if inclusions is None else inclusions
    ext = _extent(m)
    view = [min(x0, ext[0]), max(x1, ext[1]), min(y0, ext[2]), max(y1, ext[3])]
    fig = _figure(*_plan_size(view[1] - view[0], view[3] - view[2]))
    ax = fig.add_subplot()
    grey = dict(cmap="gray", vmin=0, vmax=255 if img.dtype == np.uint8 else 1.0) if img.ndim == 2 else {}
    ax.imshow(img, extent=(x0, x1, y0, y1), origin="upper", interpolation="bilinear", zorder=0, **grey)
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    handles = [Line2D([], [], color="0.3", lw=0.8, ls=":", label="scanned region")]
    _region_box(ax, ext, ec="0.3", lw=0.8, ls=":", zorder=1)
    levels = contour_levels(m.stiffness) if not is_line(m) else np.array([])
    if len(levels):
        mx, my, K = _display(m.x, m.y, m.stiffness)
        cs = ax.contour(mx, my, np.where(np.isfinite(K), K, np.nanmin(K)), levels=levels, cmap="plasma",
                        linewidths=1.4, zorder=2)
        name, unit = _label(m).rsplit(" ", 1)
        _colorbar(fig, cs, ax, f"{name} contour {unit}")
        handles.append(Line2D([], [], color="C1", lw=1.4, label=f"{name} contours (from 3 sigma above the tissue)"))
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    ax.set_aspect("equal")
    _label_inclusions(ax, inclusions, color="blue")
    if inclusions:
        handles.append(Line2D([], [], color="blue", lw=1.8, label="detected"))
    _legend_below(fig, handles)
    ax.set_xlabel(_axes_names(m)[0])
    ax.set_ylabel(_axes_names(m)[1])
    ax.set_title(title if len(levels) else title + (" (a one-line map has no contours: see --kind heatmap)"
                                                    if is_line(m) else " (nothing stands 3 sigma above the tissue)"))
    return _finish(fig, path)


def plot_progress(x, y, done, stiffness, *, order=None, region=None, m=None, inclusions=None, step_mm=1.0,
                  title="Scan", status="", fig=None):
    """The live view of a scan: the stiffness so far on the planned ``region`` (x0, x1,
    y0, y1) mm (each finished point a square of the grid ``step_mm``, coloured by
    ``stiffness`` N/mm; or the map ``m`` once it exists), the path taken so far (``order``:
    indices of the finished points in the order taken) and the point last probed,
    detections outlined, and ``status`` (points done, rate, ETA) under the title.

    ``x``, ``y`` (n,) mm, ``done`` (n,) bool: the planned points. ``fig``: a Figure to
    draw into (cleared first; a window that refreshes); default a new one. Returns the
    Figure."""
    from matplotlib.lines import Line2D
    x, y, done = np.asarray(x, float), np.asarray(y, float), np.asarray(done, bool)
    stiffness = np.asarray(stiffness, float)
    if region is None:
        region = (x.min(), x.max(), y.min(), y.max()) if len(x) else (0, 1, 0, 1)
    pad = max(step_mm, 0.02 * max(region[1] - region[0], region[3] - region[2]))
    view = (region[0] - pad, region[1] + pad, region[2] - pad, region[3] + pad)
    size = _plan_size(view[1] - view[0], view[3] - view[2], extra=2.2)
    if fig is None:
        fig = _figure(*size)
    else:
        fig.clear()
    ax = fig.add_subplot()
    ax.set_aspect("equal")
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    _region_box(ax, region, ec="0.3", lw=1.0, ls=":", zorder=0)
    handles = [Line2D([], [], color="0.3", lw=1.0, ls=":", label="planned region")]
    finite = done & np.isfinite(stiffness)
    lo, hi = ((float(np.nanmin(stiffness[finite])), float(np.nanmax(stiffness[finite]))) if finite.any()
              else (0.0, 1.0))
    if m is not None and not is_line(m):
        im = ax.imshow(np.ma.masked_invalid(m.stiffness), origin="lower", cmap="viridis", extent=_extent(m),
                       interpolation="nearest", zorder=1)
        _colorbar(fig, im, ax, "stiffness (N/mm)")
        handles.append(Line2D([], [], ls="", marker="s", color=_MID, label="map (colour: stiffness)"))
    elif finite.any():
        # squares the size of a grid cell: the map so far, point by point
        ppm = 0.85 * size[0] * 72 / (view[1] - view[0])
        sc = ax.scatter(x[finite], y[finite], c=stiffness[finite], marker="s", s=(0.95 * step_mm * ppm) ** 2,
                        cmap="viridis", vmin=lo, vmax=hi if hi > lo else lo + 1e-9, lw=0, zorder=1)
        _colorbar(fig, sc, ax, "stiffness (N/mm)")
        handles.append(Line2D([], [], ls="", marker="s", color=_MID, label="measured (colour: stiffness)"))
    if (~done).any():
        ax.scatter(x[~done], y[~done], s=1.5, color="0.6", zorder=0)
        handles.append(Line2D([], [], ls="", marker=".", color="0.6", label="not yet probed"))
    bad = done & ~np.isfinite(stiffness)
    if bad.any():
        ax.scatter(x[bad], y[bad], marker="x", s=14, color="red", lw=0.8, zorder=2)
        handles.append(Line2D([], [], ls="", marker="x", color="red", label="no stiffness (flagged)"))
    seq = np.nonzero(done)[0] if order is None else np.asarray(order, int)
    if len(seq):
        ax.plot(x[seq], y[seq], "-", color="white", lw=0.5, alpha=0.35, zorder=2)
        ax.plot(x[seq[-1]], y[seq[-1]], "o", ms=11, mfc="none", mec="red", mew=2, zorder=5)
        handles.append(Line2D([], [], ls="", marker="o", mfc="none", mec="red", mew=2, ms=8, label="last probed"))
    if inclusions:
        _label_inclusions(ax, inclusions)
        handles.append(Line2D([], [], color="red", lw=1.8, label="detected"))
    _legend_below(fig, handles)
    ax.set_xlabel("stage X (mm)")
    ax.set_ylabel("stage Y (mm)")
    ax.set_title(f"{title}\n{status}" if status else title, fontsize=10)
    return fig


def plot_contact_fit(depth_mm, force_n, hertz, *, threshold_n: float | None = None, tip_radius_mm: float,
                     poisson: float = 0.5, thickness_mm=None, path=None, title="A force-depth ramp and its contact fit"):
    """One ramp's readings (depth mm, force N) with its Hertz fit (``maps.contact.HertzFit``)
    and, given ``threshold_n``, the linear slope from where the force first passes that
    threshold: what a threshold does to a curve that starts flat."""
    from .contact import hertz_force
    from .forcedepth import fit_force_depth
    d = np.asarray(depth_mm, float)
    f = np.asarray(force_n, float)
    fig = _figure(7.0, 4.2)
    ax = fig.add_subplot()
    ax.plot(d, f, ".", color="0.45", ms=4, label="readings")
    if hertz.ok:
        dd = np.linspace(d.min(), d.max(), 400)
        ax.plot(dd, hertz_force(dd, hertz.modulus_kpa, hertz.contact_mm, tip_radius_mm=tip_radius_mm, poisson=poisson,
                                offset_n=hertz.offset_n, thickness_mm=thickness_mm), color="C0", lw=2,
                label=f"Hertz fit: E = {hertz.modulus_kpa:.1f} +/- {hertz.modulus_std_kpa:.1f} kPa")
        ax.axvline(hertz.contact_mm, color="C0", ls=":", lw=1.2, label=f"fitted contact {hertz.contact_mm:.3f} mm")
    if threshold_n is not None:
        above = np.nonzero(f - f[0] > threshold_n)[0]
        if len(above):
            c = int(above[0])
            line = fit_force_depth(d[c:], f[c:])
            dd = np.linspace(d[c], d.max(), 50)
            ax.plot(dd, line.stiffness * (dd - line.zero_depth_mm), color="C3", lw=1.5, ls="--",
                    label=f"line from the threshold contact: k = {line.stiffness:.3f} N/mm")
            ax.axvline(d[c], color="C3", ls=":", lw=1.2, label=f"threshold contact {d[c]:.3f} mm")
    ax.set_xlabel("depth (mm)")
    ax.set_ylabel("normal force (N)")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    return _finish(fig, path)

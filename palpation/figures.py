"""Figures of the model that are not maps: Fig. 6 (sensible cylindroid, insensible
wrenches). Like :mod:`maps.plots`, it builds a :class:`matplotlib.figure.Figure` of its
own (never pyplot, no global backend) and returns it."""
from __future__ import annotations

import numpy as np


def fmt_number(v, fmt="{:.4f}") -> str:
    """``fmt`` of ``v``, but never "-0.0000": a value that rounds to zero prints as zero."""
    text = fmt.format(v)
    return fmt.format(0.0) if float(text) == 0.0 else text


def _pitch_text(pitch: float) -> str:
    return r"$\infty$ (a couple)" if not np.isfinite(pitch) else f"{fmt_number(pitch, '{:.2f}')} mm"


def plot_sensibility(psi, length_mm, path=None, *, n_lines: int = 24):
    """Fig. 6 at configuration ``psi`` = (theta_L, delta) rad of a segment ``length_mm``
    long: the sensible wrenches as a pencil/cylindroid of lines (combinations
    cos(phi) u1 + sin(phi) u2, eq (31)), and the insensible basis u3..u6 as arrows, each
    labelled with its pitch (mm; a pure couple, pitch infinite, is drawn at the end
    disk), in a frame parallel to BDS centred at the end disk (mm). The robot's backbone
    is drawn for orientation. Returns the Figure (saved to ``path`` when given)."""
    import estimator as est
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    s = est.sensibility(psi, length_mm)
    fig = Figure(figsize=(7.5, 7.5), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    tip = est.tip_position(psi, length_mm)
    arc = est.tip_position(np.stack([np.pi / 2 + np.linspace(0, 1, 40)[:, None] * (psi[0] - np.pi / 2),
                                     np.full((40, 1), psi[1])], axis=-1)[:, 0], 1.0)
    # backbone of a robot with the same bend at every arc length fraction t: scale by t*L
    t = np.linspace(0, 1, 40)[:, None]
    backbone = arc * t * length_mm - tip
    ax.plot(*backbone.T, color="0.6", lw=3)
    ax.scatter(*backbone[0], color="0.3", s=30)
    ax.text(*backbone[0], "  base disk", fontsize=8, color="0.3")
    ax.scatter(0, 0, 0, color="k", s=30)
    ax.text(0, 0, 0, "  end disk", fontsize=8)
    half = 0.35 * length_mm
    pitches = []
    for k in range(n_lines if s.rank == 2 else 1):
        phi = np.pi * k / max(n_lines, 1)
        u = np.cos(phi) * s.U[:, 0] + (np.sin(phi) * s.U[:, 1] if s.rank == 2 else 0)
        sc = est.screw_of(u)
        if not np.isfinite(sc.pitch):
            continue
        pitches.append(sc.pitch)
        p0, p1 = sc.point - half * sc.direction, sc.point + half * sc.direction
        ax.plot(*np.stack([p0, p1]).T, color="tab:blue", lw=1)
    if s.rank == 1:  # the flat pencil: every line through the axis of u1 in the XY plane
        sc = s.screws[0]
        for k in range(n_lines):
            phi = np.pi * k / n_lines
            d = np.array([np.cos(phi), np.sin(phi), 0.0])
            ax.plot(*np.stack([sc.point - half * d, sc.point + half * d]).T, color="tab:blue", lw=0.6, alpha=0.5)
    L = 0.3 * length_mm
    lim = 0.6 * length_mm
    off_view = False
    tips, lines = [], []   # arrow labels at their tips (coinciding tips share one); pitches listed below
    for k in range(s.rank, 6):
        sc = s.screws[k]
        line = f"$u_{k + 1}$: pitch h = {_pitch_text(sc.pitch)}"
        if not np.isfinite(sc.pitch):   # a couple has no axis: drawn at the end disk
            at, style = np.zeros(3), dict(color="tab:red", lw=1.5)
        elif np.abs(sc.point).max() > lim:   # its axis passes outside the view: the arrow at the end disk, dashed
            at, style, off_view = np.zeros(3), dict(color="0.35", lw=1.2, linestyle="--"), True
            line += ", axis through (" + ", ".join(fmt_number(v, "{:.0f}") for v in sc.point) + ") mm, off the view"
        else:
            at, style = sc.point, dict(color="k", lw=1.5)
        lines.append(line)
        ax.quiver(*at, *(L * sc.direction), arrow_length_ratio=0.15, **style)
        tip = at + 1.1 * L * sc.direction
        for t in tips:
            if np.linalg.norm(t[0] - tip) < 0.1 * L:
                t[1].append(k + 1)
                break
        else:
            tips.append((tip, [k + 1], style["color"]))
    for tip, ks, color in tips:
        ax.text(*tip, ", ".join(f"$u_{k}$" for k in ks), fontsize=9, color=color)
    ax.set_xlabel("$x$ (mm)")
    ax.set_ylabel("$y$ (mm)")
    ax.set_zlabel("$z$ (mm)")
    d1, d2 = (fmt_number(v) for v in s.singular_values)
    ax.set_title(rf"Sensibility at $\theta_L$ = {fmt_number(np.degrees(psi[0]), '{:.1f}')}$^\circ$, "
                 rf"$\delta$ = {fmt_number(np.degrees(psi[1]), '{:.1f}')}$^\circ$, $L$ = {length_mm:g} mm" "\n"
                 rf"$d_1$ = {d1}, $d_2$ = {d2} mm/rad (frame at the end disk)", fontsize=10)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    from matplotlib.ticker import MaxNLocator
    ticks = MaxNLocator(5).tick_values(-0.8 * lim, 0.8 * lim)
    ticks = ticks[np.abs(ticks) < 0.9 * lim]   # none at the box's corners, where x's and y's would meet
    ax.set_xticks(ticks)
    ax.set_yticks(ticks)
    ax.set_zlim(-1.05 * length_mm, 0.4 * lim)
    ax.set_box_aspect(None, zoom=0.85)   # room for the tick and axis labels inside the figure
    if pitches:
        lo, hi = min(pitches), max(pitches)
        rng = (f"h = {fmt_number(lo, '{:.2f}')} mm" if abs(hi - lo) < 5e-3
               else f"h = {fmt_number(lo, '{:.2f}')} to {fmt_number(hi, '{:.2f}')} mm")
    else:
        rng = "h = 0 mm"
    handles = [Line2D([], [], color="0.6", lw=3, label="primary backbone"),
               Line2D([], [], color="tab:blue", lw=1, label=f"sensible wrench axes ({rng})"),
               Line2D([], [], color="k", lw=1.5, label="insensible basis (a wrench along its axis)")]
    if off_view:
        handles.append(Line2D([], [], color="0.35", lw=1.2, ls="--", label="insensible, its axis off the view "
                              "(drawn at the end disk)"))
    if any(not np.isfinite(s.screws[k].pitch) for k in range(s.rank, 6)):
        handles.append(Line2D([], [], color="tab:red", lw=1.5, label="insensible pure couple"))
    fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=8, frameon=False,
               title="\n".join(lines), title_fontsize=8)
    if path is not None:
        from maps.plots import save_figure
        save_figure(fig, path)
    return fig

"""Figures of the model that are not maps: Fig. 6 (sensible cylindroid, insensible
wrenches). Headless (Agg)."""
from __future__ import annotations

import numpy as np


def _agg():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def plot_sensibility(psi, length_mm, path, *, n_lines: int = 24):
    """Fig. 6: the sensible wrenches as a pencil/cylindroid of lines (combinations
    cos(phi) u1 + sin(phi) u2, eq 31), and the insensible basis u3..u6 as arrows, in a
    frame parallel to BDS centred at the end disk (mm). The robot's backbone is drawn
    for orientation."""
    import estimator as est
    plt = _agg()
    s = est.sensibility(psi, length_mm)
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    tip = est.tip_position(psi, length_mm)
    arc = est.tip_position(np.stack([np.pi / 2 + np.linspace(0, 1, 40)[:, None] * (psi[0] - np.pi / 2),
                                     np.full((40, 1), psi[1])], axis=-1)[:, 0], 1.0)
    # backbone of a robot with the same bend at every arc length fraction t: scale by t*L
    t = np.linspace(0, 1, 40)[:, None]
    backbone = arc * t * length_mm - tip
    ax.plot(*backbone.T, color="0.6", lw=3, label="primary backbone")
    ax.scatter(*backbone[0], color="0.3", s=30)
    ax.text(*backbone[0], "  base disk", fontsize=8, color="0.3")
    ax.scatter(0, 0, 0, color="k", s=30)
    ax.text(0, 0, 0, "  end disk", fontsize=8)
    half = 0.35 * length_mm
    for k in range(n_lines if s.rank == 2 else 1):
        phi = np.pi * k / max(n_lines, 1)
        u = np.cos(phi) * s.U[:, 0] + (np.sin(phi) * s.U[:, 1] if s.rank == 2 else 0)
        sc = est.screw_of(u)
        if not np.isfinite(sc.pitch):
            continue
        p0, p1 = sc.point - half * sc.direction, sc.point + half * sc.direction
        ax.plot(*np.stack([p0, p1]).T, color="tab:blue", lw=1,
                label="sensible wrenches (axes)" if k == 0 else None)
    if s.rank == 1:  # the flat pencil: every line through the axis of u1 in the XY plane
        sc = s.screws[0]
        for k in range(n_lines):
            phi = np.pi * k / n_lines
            d = np.array([np.cos(phi), np.sin(phi), 0.0])
            ax.plot(*np.stack([sc.point - half * d, sc.point + half * d]).T, color="tab:blue", lw=0.6, alpha=0.5)
    for k in range(s.rank, 6):
        sc = s.screws[k]
        if not np.isfinite(sc.pitch):
            continue
        L = 0.3 * length_mm
        ax.quiver(*sc.point, *(L * sc.direction), color="k", lw=1.5, arrow_length_ratio=0.15,
                  label="insensible basis" if k == s.rank else None)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(f"Sensibility at theta_L = {np.degrees(psi[0]):.1f} deg, delta = {np.degrees(psi[1]):.1f} deg\n"
                 f"d = {s.singular_values[0]:.4f}, {s.singular_values[1]:.4f} mm/rad (frame at end disk)")
    lim = 0.6 * length_mm
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_zlim(-1.05 * length_mm, 0.4 * lim)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    from maps.plots import save_figure
    save_figure(fig, path)
    plt.close(fig)
    return path

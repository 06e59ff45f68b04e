"""Every figure the tool draws, rendered and checked for what a reader of the paper would
look at: labels and units, extents, nothing outside the figure or overlapping, colour
bars the height of their axes, legends off the data; and that drawing never touches
pyplot's global state."""
import subprocess
import sys

import numpy as np
import pytest

import maps
from maps import plots
from maps.stiffness import StiffnessMap


def _bump_map(rng, nx=63, ny=21, balls=((12, 10, 3.0), (30, 10, 4.5)), noise=0.01, spacing=1.0):
    """A silicone map (N/mm) with Gaussian bumps of height 1 N/mm at (x, y, sigma) mm."""
    x = np.arange(nx) * spacing
    y = np.arange(ny) * spacing
    X, Y = np.meshgrid(x, y)
    K = 0.2 + noise * rng.standard_normal(X.shape)
    for cx, cy, s in balls:
        K += np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * s * s))
    return StiffnessMap(x, y, K)


def _incs(*centres):
    return [maps.Inclusion((cx, cy), d, 1.2, 6.0, np.pi * d * d / 4) for cx, cy, d in centres]


def _render(fig):
    """Lay out and draw ``fig`` on an Agg canvas (a Figure made without pyplot has only
    the base canvas); the renderer measures the text."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


def _drawn_ticklabels(axis):
    """The tick labels an axis draws: those of ticks within its view (the locator makes
    a few beyond it that are never drawn)."""
    lo, hi = sorted(axis.get_view_interval())
    eps = 1e-9 * max(1.0, abs(hi - lo))
    return [t for t, loc in zip(axis.get_ticklabels(), axis.get_ticklocs())
            if t.get_visible() and t.get_text() and lo - eps <= loc <= hi + eps]


def _axes_axis(fig):
    """(axes, name, axis) of every 2-D axes (a 3-D axes' tick labels are placed in its own
    projection and measured whole, by its tight box)."""
    for ax in fig.axes:
        if ax.name == "3d":
            continue
        for name in ("x", "y", "z"):
            axis = getattr(ax, f"{name}axis", None)
            if axis is not None:
                yield ax, name, axis


def _texts(fig):
    """Every text the figure draws: titles, labels, drawn tick labels, legends, annotations."""
    from matplotlib.text import Text
    ticks = {id(t) for ax in fig.axes for axis in (ax.xaxis, ax.yaxis, getattr(ax, "zaxis", ax.xaxis))
             for t in axis.get_ticklabels()}
    drawn = [t for _, _, axis in _axes_axis(fig) for t in _drawn_ticklabels(axis)]
    return drawn + [t for t in fig.findobj(Text) if id(t) not in ticks and t.get_visible() and t.get_text().strip()
                    and not (t.axes is not None and t.axes.name == "3d")]


def assert_inside_and_apart(fig, *, apart=("x", "y")):
    """No text leaves the figure, and the drawn tick labels of each axis named in
    ``apart`` do not overlap one another."""
    r = _render(fig)
    box = fig.bbox
    for ax in fig.axes:
        if ax.name == "3d":
            e = ax.get_tightbbox(r)
            assert e.x0 >= box.x0 - 1 and e.x1 <= box.x1 + 1 and e.y0 >= box.y0 - 1 and e.y1 <= box.y1 + 1, \
                f"the 3-D axes leave the figure: {e} not in {box}"
    for t in _texts(fig):
        e = t.get_window_extent(r)
        assert e.x0 >= box.x0 - 1 and e.x1 <= box.x1 + 1 and e.y0 >= box.y0 - 1 and e.y1 <= box.y1 + 1, \
            f"{t.get_text()!r} leaves the figure: {e} not in {box}"
    for ax, name, axis in _axes_axis(fig):
        if name not in apart:
            continue
        ex = [lab.get_window_extent(r) for lab in _drawn_ticklabels(axis)]
        for a, b in zip(ex, ex[1:]):
            assert not a.overlaps(b), f"tick labels overlap on {name}: {a} {b}"


def _no_negative_zero(fig):
    bad = [t.get_text() for t in _texts(fig) if "-0.00" in t.get_text().replace("\u2212", "-")
           and not any(c in "123456789" for c in t.get_text().split("-0.00")[1][:3])]
    assert not bad, bad


def test_contour_levels_follow_the_noise_not_the_squiggles(rng):
    flat = _bump_map(rng, balls=())
    assert len(plots.contour_levels(flat.stiffness)) == 0   # plain silicone: no contour at all
    m = _bump_map(rng)
    lv = plots.contour_levels(m.stiffness)
    med, spread = plots.silicone_level(m.stiffness)
    assert med == pytest.approx(0.2, abs=0.01) and spread == pytest.approx(0.01, rel=0.3)
    assert lv[0] == pytest.approx(med + 3 * spread) and lv[-1] < m.stiffness.max() and len(lv) <= 8
    # every contour of the lowest level encloses a ball: none lies on the silicone alone
    X, Y = np.meshgrid(m.x, m.y)
    above = m.stiffness > lv[0]
    far = (np.hypot(X - 12, Y - 10) > 12) & (np.hypot(X - 30, Y - 10) > 16)
    assert not (above & far).any()


def test_surface_is_to_scale_without_mesh_lines_or_figure_number(rng, tmp_path):
    m = _bump_map(rng)
    fig = plots.plot_surface(m, tmp_path / "s.png", title="s.h5: stiffness surface")
    assert (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG"
    ax = fig.axes[0]
    aspect = ax.get_box_aspect()
    assert aspect[0] / aspect[1] == pytest.approx(np.ptp(m.x) / np.ptp(m.y))   # x and y to scale
    (surf,) = [c for c in ax.collections if type(c).__name__ == "Poly3DCollection"]
    assert np.all(surf.get_linewidths() == 0)   # no mesh drawn over the facets
    assert ax.get_zlabel() == "stiffness (N/mm)" and "Fig" not in ax.get_title()
    floor = ax.get_zlim()[0]
    assert min(ax.get_zticks()) >= m.stiffness.min() - 1e-9 > floor   # no stiffness ticks on the contour floor
    assert_inside_and_apart(fig)
    # the short side gets fewer ticks, so its labels do not run into each other
    lo, hi = ax.get_ylim()
    assert len([t for t in ax.get_yticks() if lo <= t <= hi]) <= 3 < len([t for t in ax.get_xticks()
                                                                         if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]])
    contours = [c for c in ax.collections if type(c).__name__.startswith(("QuadContourSet", "ContourSet"))]
    assert contours and np.allclose(contours[0].levels, plots.contour_levels(m.stiffness))


def test_surface_of_a_flat_map_says_it_has_no_contour(rng):
    fig = plots.plot_surface(_bump_map(rng, balls=()))
    assert "no contour" in fig.axes[0].get_title()


def test_heatmap_colorbar_matches_the_axes_and_the_legend_is_off_the_data(rng, tmp_path):
    m = _bump_map(rng)
    incs = _incs((12, 10, 6.0), (30, 10, 9.0))
    truth = [{"center_mm": [12, 10], "diameter_mm": 6.0}, {"center_mm": [30, 10], "diameter_mm": 9.0}]
    fig = plots.plot_heatmap(m, tmp_path / "h.png", inclusions=incs, truth=truth)
    r = _render(fig)
    ax = fig.axes[0]
    cax = ax.child_axes[0]
    a, c = ax.get_window_extent(r), cax.get_window_extent(r)
    assert c.y0 == pytest.approx(a.y0, abs=1) and c.y1 == pytest.approx(a.y1, abs=1)   # the axes' height
    assert cax.get_ylabel() == "stiffness (N/mm)"
    (leg,) = fig.legends
    assert not leg.get_window_extent(r).overlaps(a)
    # pixels centred on the nodes: the image spans half a step beyond the first and last
    assert ax.images[0].get_extent() == [-0.5, 62.5, -0.5, 20.5]
    labels = [t.get_text() for t in ax.texts]
    assert labels[0].startswith("#1 6.0 mm") and labels[1].startswith("#2 9.0 mm")
    assert_inside_and_apart(fig)


def test_heatmap_of_a_partial_scan_keeps_the_planned_region(rng):
    m = _bump_map(rng, ny=8)   # the first 8 rows of a 21-row plan
    truth = [{"center_mm": [12, 10], "diameter_mm": 6.0}, {"center_mm": [80, 10], "diameter_mm": 6.0}]
    fig = plots.plot_heatmap(m, inclusions=[], truth=truth, region=(0, 62, 0, 20))
    ax = fig.axes[0]
    assert ax.get_xlim() == (-0.5, 62.5) and ax.get_ylim() == (-0.5, 20.5)
    circles = [p for p in ax.patches if type(p).__name__ == "Circle"]
    assert [tuple(c.center) for c in circles] == [(12, 10)]   # the ball outside the plan is not drawn
    assert any("planned region" in t.get_text() for t in fig.legends[0].get_texts())
    assert_inside_and_apart(fig)


def test_a_detection_near_the_top_is_labelled_inside_the_axes(rng):
    m = _bump_map(rng, balls=((30, 19, 2.0),))
    fig = plots.plot_heatmap(m, inclusions=_incs((30, 19, 5.0)))
    r = _render(fig)
    (label,) = fig.axes[0].texts
    assert label.get_window_extent(r).y1 <= fig.axes[0].get_window_extent(r).y1 + 1


def _plan_points():
    x = np.tile(np.arange(0, 11.0), 6)
    y = np.repeat(np.arange(0, 6.0), 11)
    x = np.concatenate([x[i * 11:(i + 1) * 11][::(-1) ** i] for i in range(6)])   # serpentine
    return x, y


def test_plan_shows_direction_start_end_sample_and_limits(tmp_path):
    x, y = _plan_points()
    done = np.zeros(len(x), bool)
    fig = plots.plot_path(x, y, done, np.full(len(x), np.nan), tmp_path / "p.png", title="Planned scan path",
                          outline=(0, 62, 0, 20), limits=(-5, 100, -5, 100), region=(0, 10, 0, 5))
    main, overview = fig.axes   # the limits are far larger than the scan: an overview beside it
    arrows = [a for a in main.texts if getattr(a, "arrow_patch", None) is not None]
    assert len(arrows) == 6   # one per row, none on the 1 mm steps between rows
    for a in arrows:   # each points the way its row is travelled
        (x0, y0), (x1, y1) = a.xyann, a.xy
        row = int(round(y0))
        assert y1 == pytest.approx(y0) and np.sign(x1 - x0) == (1 if row % 2 == 0 else -1)
    lines = {ln.get_marker(): ln for ln in main.lines if ln.get_marker() in ("^", "s")}
    assert tuple(lines["^"].get_xydata()[0]) == (0, 0) and tuple(lines["s"].get_xydata()[0]) == (0, 5)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert {"start", "end", "sample (simulated strip)", "planned region"} <= set(labels)
    assert any(lab.startswith("stage soft limits") for lab in labels)
    ov = [tuple(np.round(p.get_bbox().bounds, 6)) for p in overview.patches]
    assert (-5, -5, 105, 105) in ov   # the whole of the soft limits, in the overview
    assert_inside_and_apart(fig)


def test_path_of_a_scan_colours_what_was_measured(tmp_path):
    x, y = _plan_points()
    done = np.arange(len(x)) < 30
    k = np.where(done, 0.2 + 0.01 * np.arange(len(x)), np.nan)
    fig = plots.plot_path(x, y, done, k, limits=(-1, 12, -1, 7))
    (ax,) = [a for a in fig.axes if a.get_label() != "<colorbar>" and a.get_xlabel()]
    assert "30 of 66 points measured" in ax.get_title()
    assert ax.child_axes[0].get_ylabel() == "stiffness (N/mm)"
    assert ax.get_xlim()[0] < -1 and ax.get_xlim()[1] > 12   # limits close to the scan: drawn in the main view
    assert_inside_and_apart(fig)


def test_height_contours_are_labelled_as_finely_as_their_levels(rng):
    x, y = np.arange(40.0), np.arange(20.0)
    X, Y = np.meshgrid(x, y)
    h = StiffnessMap(x, y, 10.0 + 0.002 * X + 0.0005 * rng.standard_normal(X.shape))   # 10.0 to 10.08 mm
    fig = plots.plot_height(h)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.texts]
    assert labels and len(set(labels)) > 1 and all(lab.count(".") == 1 and len(lab.split(".")[1]) == 2
                                                   for lab in labels)   # 10.02, 10.04, ...: not all "10.00"
    cb = ax.child_axes[0]
    _render(fig)
    assert cb.yaxis.get_offset_text().get_text() == ""   # no "+1e1" offset on the colour bar
    assert_inside_and_apart(fig)


def test_a_one_or_two_row_map_is_a_profile(rng):
    for ny in (1, 2):
        m = _bump_map(rng, ny=ny, balls=((30, 0, 3.0),))
        fig = plots.plot_surface(m)
        assert fig.axes[0].name == "rectilinear" and "one line" in fig.axes[0].get_title()
        assert_inside_and_apart(fig)


def test_overlay_draws_contours_on_the_photo(rng, tmp_path):
    import matplotlib.image as mpimg
    photo = tmp_path / "strip.png"
    mpimg.imsave(photo, np.clip(0.8 + 0.05 * rng.standard_normal((40, 124, 3)), 0, 1))
    m = _bump_map(rng)
    fig = plots.plot_overlay(m, photo, (0, 62, 0, 20), tmp_path / "o.png", inclusions=_incs((12, 10, 6.0)))
    ax = fig.axes[0]
    assert ax.images[0].get_extent() == [0, 62, 0, 20] and ax.images[0].get_array().shape[:2] == (40, 124)
    contours = [c for c in ax.collections if type(c).__name__.startswith(("QuadContourSet", "ContourSet"))]
    assert np.allclose(contours[0].levels, plots.contour_levels(m.stiffness))
    assert_inside_and_apart(fig)
    with pytest.raises(ValueError, match="not-a-photo.png: cannot read it as an image"):
        (tmp_path / "not-a-photo.png").write_text("hello")
        plots.read_photo(tmp_path / "not-a-photo.png")


def test_fig6_labels_are_mathtext_with_every_pitch_and_no_negative_zero(tmp_path):
    from palpation.figures import plot_sensibility
    for theta in (60.0, 90.0):   # bent, and straight (rank 1, pure couples)
        fig = plot_sensibility(np.radians([theta, 30.0]), 50.0, tmp_path / "f6.png")
        ax = fig.axes[0]
        assert ax.get_xlabel() == "$x$ (mm)" and r"$\theta_L$" in ax.get_title()
        title = fig.legends[0].get_title().get_text()
        import estimator as est
        s = est.sensibility(np.radians([theta, 30.0]), 50.0)
        for k in range(s.rank, 6):
            assert f"$u_{k + 1}$: pitch h = " in title
        if theta == 90.0:
            assert r"$\infty$ (a couple)" in title
        _no_negative_zero(fig)
        assert_inside_and_apart(fig, apart=())


def test_fig10_has_the_fit_residuals_beneath(tmp_path):
    from palpation.calibrate import fit_kinematics, plot_kinematics
    rng = np.random.default_rng(3)
    d = np.linspace(30, 150, 13)
    a = (d + 2.0) / 1.05 + rng.normal(0, 0.15, 13)
    fit = fit_kinematics(d, a)
    fig = plot_kinematics(d, a, fit, tmp_path / "f10.png")
    top, res = fig.axes
    (pts,) = [ln for ln in res.lines if ln.get_marker() == "o"]
    assert np.allclose(pts.get_ydata(), fit.residuals_deg)   # the residuals the CLI prints, in degrees
    assert res.get_ylabel() == "residual (deg)" and r"$\kappa$" in top.get_legend().get_texts()[1].get_text()
    assert_inside_and_apart(fig)


def test_fig13_has_error_panels_on_one_scale(tmp_path):
    from palpation.calibrate import N_PER_GRAM, ForceTrials, plot_forces
    rng = np.random.default_rng(4)
    n = 12
    psi = np.radians(np.repeat([[60, 0], [75, 240]], n // 2, axis=0))
    force = np.column_stack([rng.uniform(0, 0.5, n), rng.uniform(-0.3, 0.3, n), np.zeros(n)])
    sensed = force + np.column_stack([rng.normal(0, 0.3 * N_PER_GRAM, (n, 2)), np.zeros(n)])
    trials = ForceTrials(psi, force, np.zeros((n, 3)), np.full((n, 3), np.nan), np.repeat([0, 1], n // 2),
                         np.arange(n))
    fig = plot_forces(trials, sensed, tmp_path / "f13.png")
    errs = [ax for ax in fig.axes if ax.get_ylabel() == "sensed - actual (g)"]
    assert len(errs) == 2 and errs[0].get_ylim() == errs[1].get_ylim()
    ex = errs[0].lines[1].get_ydata()   # f_x errors of the first configuration, grams
    assert np.allclose(ex, (sensed[:6, 0] - force[:6, 0]) / N_PER_GRAM)
    assert_inside_and_apart(fig)


def test_drawing_leaves_pyplot_and_the_backend_alone(tmp_path):
    code = f"""
import sys, numpy as np, matplotlib
matplotlib.use("svg")
from maps import plots
from maps.stiffness import StiffnessMap
x = np.arange(20.0); m = StiffnessMap(x, x, 0.2 + np.exp(-((x[None] - 10) ** 2 + (x[:, None] - 10) ** 2) / 8))
for f in (plots.plot_surface, plots.plot_heatmap, plots.plot_height):
    fig = f(m, {str(tmp_path / 'x.png')!r})
    assert type(fig).__name__ == "Figure", fig
assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
assert "matplotlib.pyplot" not in sys.modules
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "ok", r.stderr


def test_reprs_are_compact_and_say_what_matters(rng, tmp_path):
    import estimator as est
    from palpation import config
    m = _bump_map(rng)
    m.inclusions = _incs((12, 10, 6.0))
    text = repr(m)
    assert text.startswith("StiffnessMap(63 x 21 nodes, x 0..62 mm, y 0..20 mm, spacing 1 mm, ")
    assert text.endswith("1 inclusion(s))") and "\n" not in text and len(text) < 160
    assert repr(config.defaults()).startswith("Config(<defaults>: raster scan x 0..62 mm, y 0..20 mm, step 1 mm;")
    assert repr(est.sensibility(np.radians([90.0, 0.0]), 50.0)).startswith("Sensibility(rank 1, d = ")
    inc = maps.Inclusion((12.345, 9.876), 6.01, 1.234, 5.6, 28.4, snr=40.2)
    assert repr(inc) == ("Inclusion(centre (12.35, 9.88) mm, diameter 6.01 mm, peak 1.234 N/mm, contrast 5.60, "
                         "SNR 40.2)")
    res = maps.DetectionResult(_incs((15, 10, 6.0), (45, 10, 6.0)), [], 0.2, 0.01, maps.DetectParams())
    lines = repr(res).splitlines()
    assert lines[0].startswith("DetectionResult(2 inclusion(s), ") and len(lines) == 3
    assert lines[1].startswith("  #1 Inclusion(centre (15.") and lines[2].startswith("  #2 Inclusion(centre (45.")


def test_a_grey_photo_is_grey_and_a_huge_one_is_reduced(rng, tmp_path):
    from PIL import Image
    grey = tmp_path / "grey.png"
    Image.fromarray((200 + 20 * rng.random((60, 180))).astype(np.uint8), mode="L").save(grey)
    fig = plots.plot_overlay(_bump_map(rng), grey, (0, 62, 0, 20))
    im = fig.axes[0].images[0]
    assert im.get_cmap().name == "gray" and im.get_clim() == (0, 255)
    big = tmp_path / "big.png"
    Image.new("RGB", (9000, 3000), (230, 220, 200)).save(big)
    img = plots.read_photo(big)
    assert img.shape == (1000, 3000, 3)   # the longer side at PHOTO_MAX_SIDE, the aspect kept


def test_a_flat_strip_gets_its_colour_bar_below_and_a_tall_one_a_wide_bar(rng):
    flat = plots.plot_heatmap(_bump_map(rng, ny=3, balls=((30, 1, 2.0),)), inclusions=[])
    ax = flat.axes[0]
    assert not ax.child_axes and any(a.get_xlabel() == "stiffness (N/mm)" for a in flat.axes[1:])
    r = _render(flat)
    bar = [a for a in flat.axes[1:] if a.get_xlabel() == "stiffness (N/mm)"][0]
    assert bar.get_window_extent(r).y1 < ax.get_window_extent(r).y0   # under the strip
    tall = plots.plot_heatmap(_bump_map(rng, nx=3, ny=40, balls=((1, 20, 2.0),)), inclusions=[])
    ax = tall.axes[0]
    r = _render(tall)
    assert ax.child_axes[0].get_window_extent(r).width >= 10   # pixels: a bar, not a sliver
    assert not tall.legends   # nothing detected, nothing in the legend about detections


def test_the_path_of_a_stopped_scan_marks_where_it_stopped():
    x, y = _plan_points()
    done = np.arange(len(x)) < 30
    fig = plots.plot_path(x, y, done, np.where(done, 0.2, np.nan))
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "planned end" in labels and "last measured" in labels
    (ring,) = [ln for ln in fig.axes[0].lines if ln.get_marker() == "o"]
    assert tuple(ring.get_xydata()[0]) == (x[29], y[29])

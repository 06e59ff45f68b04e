"""What a map hides, drawn by ``palpation show``: its standard deviation (--kind std), a
line through it with its error band (--kind profile), the probes (--points), the height
less its fitted plane (--kind height) and a scattered map's smooth edge."""
import numpy as np
import pytest

import maps
from maps import plots, views
from maps.scattered import build_scattered_map, hull_mask
from maps.stiffness import StiffnessMap, build_map
from tests.helpers import cli, one_line_error


def _lattice(rng, nx=20, ny=12, noise=0.01):
    X, Y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float))
    K = 0.2 + 0.5 * np.exp(-((X - nx / 2) ** 2 + (Y - ny / 2) ** 2) / 8) + noise * rng.standard_normal(X.shape)
    return X.ravel(), Y.ravel(), K.ravel()


def _spy(monkeypatch, name):
    """Record the Figures ``plots.<name>`` returns while a command runs in-process."""
    figs = []
    real = getattr(plots, name)

    def spy(*a, **k):
        figs.append(real(*a, **k))
        return figs[-1]
    monkeypatch.setattr(plots, name, spy)
    return figs


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """Another robot's records of a small bowed, tilted sample, probed about every 3 mm at
    scattered places, imported: a Gaussian-process map masked to the probed area."""
    from stage.sim.phantom import Inclusion, Phantom
    from stage.sim.probing import CurvedSample, probing_records, scattered_places, write_csv
    d = tmp_path_factory.mktemp("imported")
    rng = np.random.default_rng(5)
    ph = Phantom(size_mm=(30.0, 20.0, 15.0), seed=5, inclusions=(Inclusion((15.0, 10.0), 8.0, 0.5),))
    sample = CurvedSample(ph, bow_x_mm=2.0, bow_y_mm=1.0, tilt_deg=5.0)
    write_csv(probing_records(sample, scattered_places(sample, 3.0, rng), rng), d / "rec.csv")
    r = cli("import", "probing", d / "rec.csv", "-o", d / "imp.h5", "--no-plot")
    assert r.returncode == 0, r.stderr
    return d / "imp.h5"


# -- the uncertainty -------------------------------------------------------------------------

def test_a_spline_maps_std_is_the_noise_at_an_interpolants_nodes_and_less_where_it_smooths(rng):
    x, y, k = _lattice(rng)
    m = build_map(x, y, k, spacing_mm=0.5, step_mm=1.0, smoothing=0.0, std=True)
    sigma = m.metadata["noise_sigma_n_per_mm"]
    S = m.metadata["std"]
    assert sigma > 0 and S.shape == m.stiffness.shape
    # s = 0 interpolates: a node's value is its sample, its std the sample noise exactly
    np.testing.assert_allclose(S[::2, ::2], sigma, rtol=1e-9)
    sm = build_map(x, y, k, spacing_mm=0.5, step_mm=1.0, std=True)   # smoothing s = m sigma^2
    S = sm.metadata["std"]
    assert np.all(S[np.isfinite(sm.stiffness)] > 0)
    assert np.nanmedian(S) < 0.8 * sm.metadata["noise_sigma_n_per_mm"]   # the smoothing averages the noise down
    assert S[0, 0] > np.nanmedian(S)                                     # a corner has one-sided support
    line = build_map(x[:20], np.zeros(20), k[:20], spacing_mm=0.5, step_mm=1.0, smoothing=0.0, std=True)
    np.testing.assert_allclose(line.metadata["std"][0, ::2], line.metadata["noise_sigma_n_per_mm"], rtol=1e-9)


def test_a_scattered_maps_std_is_its_posterior_larger_far_from_the_points():
    rng = np.random.default_rng(2)
    P = rng.uniform(0, 20, (60, 2))
    k = 0.2 + 0.3 * np.exp(-((P[:, 0] - 10) ** 2 + (P[:, 1] - 10) ** 2) / 10) + 0.01 * rng.standard_normal(60)
    m = build_scattered_map(P[:, 0], P[:, 1], k, spacing_mm=0.25)
    S, how = views.map_std(m)
    assert "posterior" in how and np.array_equal(np.isfinite(S), np.isfinite(m.stiffness))
    assert np.all(S[np.isfinite(S)] > 0)
    from scipy.spatial import cKDTree
    X, Y = np.meshgrid(m.x, m.y)
    d = cKDTree(P).query(np.column_stack([X.ravel(), Y.ravel()]))[0].reshape(X.shape)
    fin = np.isfinite(S)
    at, far = fin & (d < 0.2), fin & (d > np.percentile(d[fin], 95))
    assert at.any() and far.any() and np.median(S[far]) > 2 * np.median(S[at])


def test_the_std_of_a_scans_lattice_map_is_rebuilt_from_its_samples_and_drawn(scanned, tmp_path, monkeypatch):
    import matplotlib.image
    m, s = maps.load(scanned), maps.read_samples(scanned)
    S, how = views.map_std(m, s)
    assert "upper bound" in how and np.array_equal(np.isfinite(S), np.isfinite(m.stiffness))
    assert np.all(S[np.isfinite(S)] > 0) and np.nanmax(S) < 3 * m.metadata["noise_sigma_n_per_mm"]
    figs = _spy(monkeypatch, "plot_std")
    out = tmp_path / "std.png"
    r = cli("show", scanned, "--kind", "std", "--points", "-o", out)
    assert r.returncode == 0, r.stderr
    assert matplotlib.image.imread(out).ndim == 3
    ax = figs[0].axes[0]
    np.testing.assert_array_equal(np.ma.filled(ax.images[0].get_array(), np.nan), S)
    assert ax.child_axes[0].get_ylabel() == "standard deviation of the stiffness (N/mm)"
    # a map type that has no such layer says why, in one line
    line = one_line_error(cli("show", scanned, "--kind", "std", "--signal", "modulus", "-o", out))
    assert "no modulus map" in line


# -- the probes ------------------------------------------------------------------------------

def test_each_measured_probe_is_one_small_marker_usable_or_not(rng):
    x, y, k = _lattice(rng)
    m = build_map(x, y, k, spacing_mm=0.5, step_mm=1.0)
    ok = np.ones(len(x), bool)
    ok[[3, 50, 101]] = False
    fig = plots.plot_heatmap(m, points=(x, y, ok))
    by = {c.get_gid(): c for c in fig.axes[0].collections}
    assert len(by[plots.PROBES_USABLE].get_offsets()) == ok.sum()
    np.testing.assert_array_equal(by[plots.PROBES_UNUSABLE].get_offsets(), np.column_stack([x[~ok], y[~ok]]))
    assert by[plots.PROBES_USABLE].get_sizes()[0] <= 6        # small: the map shows between them


def test_show_points_marks_every_measured_sample_and_only_on_a_plan_view(scanned, tmp_path, monkeypatch):
    figs = _spy(monkeypatch, "plot_heatmap")
    r = cli("show", scanned, "--kind", "heatmap", "--points", "-o", tmp_path / "h.png")
    assert r.returncode == 0, r.stderr
    s = maps.read_samples(scanned)
    marks = [c for c in figs[0].axes[0].collections if c.get_gid() in (plots.PROBES_USABLE, plots.PROBES_UNUSABLE)]
    assert sum(len(c.get_offsets()) for c in marks) == s.done.sum()
    line = one_line_error(cli("show", scanned, "--kind", "surface", "--points", "-o", tmp_path / "s.png"))
    assert "--points" in line and "--kind surface" in line


# -- the profile -----------------------------------------------------------------------------

def test_a_section_is_the_maps_values_along_its_line(rng):
    x, y, k = _lattice(rng)
    m = build_map(x, y, k, spacing_mm=0.5, step_mm=1.0, std=True)
    row = views.section(m, y=float(m.y[7]))
    np.testing.assert_array_equal(row.stiffness[0], m.stiffness[7])
    np.testing.assert_array_equal(row.metadata["std"][0], m.metadata["std"][7])
    mid = views.section(m, x=0.5 * (m.x[4] + m.x[5]))
    np.testing.assert_allclose(mid.stiffness[:, 0], 0.5 * (m.stiffness[:, 4] + m.stiffness[:, 5]))
    last = views.section(m, x=float(m.x[-1]))
    np.testing.assert_array_equal(last.stiffness[:, 0], m.stiffness[:, -1])
    with pytest.raises(ValueError, match=r"Y = 40 mm is outside the map \(Y 0 to 11 mm\)"):
        views.section(m, y=40.0)
    fig = plots.plot_profile(row)
    drawn = [ln for ln in fig.axes[0].lines if ln.get_gid() == "profile"][0]
    np.testing.assert_array_equal(drawn.get_ydata(), m.stiffness[7])
    band = [c for c in fig.axes[0].collections if c.get_gid() == "error band"][0]
    ys = band.get_paths()[0].vertices[:, 1]
    assert ys.max() == pytest.approx(np.nanmax(m.stiffness[7] + 2 * m.metadata["std"][7]))


def test_show_profile_draws_the_line_through_the_map_with_its_band(scanned, tmp_path, monkeypatch):
    import matplotlib.image
    figs = _spy(monkeypatch, "plot_profile")
    out = tmp_path / "p.png"
    r = cli("show", scanned, "--kind", "profile", "--y", "9", "--points", "-o", out)
    assert r.returncode == 0, r.stderr
    assert matplotlib.image.imread(out).shape[2] in (3, 4)
    m = maps.load(scanned)
    j = int(np.argmin(np.abs(m.y - 9.0)))
    assert abs(m.y[j] - 9.0) < 1e-9
    ax = figs[0].axes[0]
    drawn = [ln for ln in ax.lines if ln.get_gid() == "profile"][0]
    np.testing.assert_allclose(drawn.get_xdata(), m.x)
    np.testing.assert_allclose(drawn.get_ydata(), m.stiffness[j])
    assert [c for c in ax.collections if c.get_gid() == "error band"]
    near = [ln for ln in ax.lines if ln.get_gid() == "samples near the line"][0]
    s = maps.read_samples(scanned)
    assert len(near.get_xdata()) == (s.usable & (np.abs(s.y - 9.0) < 0.5)).sum()
    assert "Y = 9 mm" in ax.get_title()
    assert [p for p in ax.patches if p.get_fill()]   # the detection at (12, 9) it crosses, spanned


@pytest.mark.parametrize("args, says", [
    (["--kind", "profile"], "needs exactly one of --x X"),
    (["--kind", "profile", "--x", "5", "--y", "9"], "not both"),
    (["--kind", "profile", "--y", "40"], "--y 40: Y = 40 mm is outside the map (Y 4 to 14 mm)"),
    (["--kind", "profile", "--x", "-3"], "--x -3: X = -3 mm is outside the map (X 4 to 20 mm)"),
    (["--kind", "heatmap", "--x", "5"], "--x places the line of --kind profile"),
    (["--kind", "surface", "--absolute"], "--absolute is for --kind height"),
])
def test_show_refuses_flags_that_do_not_fit_its_kind(scanned, tmp_path, args, says):
    out = tmp_path / "x.png"
    line = one_line_error(cli("show", scanned, *args, "-o", out))
    assert says in line and not out.exists()


# -- the height ------------------------------------------------------------------------------

def test_the_plane_fit_removes_an_exact_tilt():
    x, y = np.arange(0.0, 30.0, 0.5), np.arange(0.0, 20.0, 0.5)
    X, Y = np.meshgrid(x, y)
    a, b = np.tan(np.radians(1.0)), -0.004          # 1 degree along X, 4 um/mm down along Y
    Z = 12.4 + a * X + b * Y
    Z[:3, :4] = np.nan                               # a hole: skipped
    dep, plane = views.plane_departure(StiffnessMap(x, y, Z))
    assert np.nanmax(np.abs(dep)) < 1e-12 and np.isnan(dep[0, 0])
    assert plane.slope_x == pytest.approx(a) and plane.slope_y == pytest.approx(b)
    assert plane.tilt_deg == pytest.approx(np.degrees(np.arctan(np.hypot(a, b))))
    # heights on one line (a one-row scan): the slope along it, none across it
    line = views.fit_plane(x, 2 * x + 1, 3.0 + 0.01 * x)
    assert np.allclose(line(x, 2 * x + 1), 3.0 + 0.01 * x) and line(0.0, 1.0) == pytest.approx(line(-2.0, 2.0))
    with pytest.raises(ValueError, match="2 places at least"):
        views.fit_plane([1.0, 1.0], [2.0, 2.0], [3.0, 4.0])


def test_show_height_is_the_departure_from_the_plane_in_um_towards_the_probe(scanned, tmp_path, monkeypatch):
    figs = _spy(monkeypatch, "plot_height")
    r = cli("show", scanned, "--kind", "height", "-o", tmp_path / "h.png")
    assert r.returncode == 0, r.stderr
    s, h = maps.read_samples(scanned), maps.load_surface(scanned)
    ok = s.usable & np.isfinite(s.surface_z)
    plane = views.fit_plane(s.x[ok], s.y[ok], s.surface_z[ok])
    X, Y = np.meshgrid(h.x, h.y)
    ax = figs[0].axes[0]
    # stage +Z moves into the sample: a surface nearer the probe has a smaller stage Z
    want = -(h.stiffness - plane(X, Y)) * 1000
    np.testing.assert_allclose(np.ma.filled(ax.images[0].get_array(), np.nan), want, atol=1e-9)
    assert ax.child_axes[0].get_ylabel() == "height above the fitted plane (um), + towards the probe"
    assert f"tilt {plane.tilt_deg:.3f} deg" in ax.get_title()
    r = cli("show", scanned, "--kind", "height", "--absolute", "-o", tmp_path / "a.png")
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(np.ma.filled(figs[1].axes[0].images[0].get_array(), np.nan), h.stiffness)


# -- a scattered map's edge ------------------------------------------------------------------

def test_the_probed_outline_is_the_masks_edge_not_its_pixels():
    from matplotlib.path import Path
    rng = np.random.default_rng(4)
    P = rng.uniform(0, 20, (40, 2))
    g = np.arange(-3.0, 23.0, 0.25)
    poly = views.probed_outline(P[:, 0], P[:, 1], 1.5)
    X, Y = np.meshgrid(g, g)
    inside = Path(poly).contains_points(np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape)
    np.testing.assert_array_equal(inside, hull_mask(P, g, g, 1.5))
    from scipy.spatial import ConvexHull
    assert len(poly) == len(ConvexHull(P).vertices) + 1    # one vertex a corner of the hull: no stairs


def test_an_imported_map_is_clipped_to_its_smooth_probed_edge(imported, tmp_path, monkeypatch):
    import matplotlib.image
    figs = _spy(monkeypatch, "plot_heatmap")
    out = tmp_path / "imp.png"
    r = cli("show", imported, "--kind", "heatmap", "--points", "-o", out)
    assert r.returncode == 0, r.stderr
    assert matplotlib.image.imread(out).ndim == 3
    m, s = maps.load(imported), maps.read_samples(imported)
    u = s.usable
    want = views.probed_outline(s.x[u], s.y[u], m.metadata["margin_mm"])
    ax = figs[0].axes[0]
    im = ax.images[0]
    edge = [p for p in ax.patches if p.get_gid() == "probed outline"][0]
    assert im.get_clip_path() is not None
    np.testing.assert_allclose(edge.get_path().vertices, want)
    # every pixel the outline reaches is drawn (its nearest value), none blank within it
    assert not np.ma.getmaskarray(im.get_array()).any()
    # the std too: the posterior's, clipped the same way
    figs = _spy(monkeypatch, "plot_std")
    r = cli("show", imported, "--kind", "std", "-o", tmp_path / "s.png")
    assert r.returncode == 0, r.stderr
    assert figs[0].axes[0].images[0].get_clip_path() is not None
    assert "posterior" in figs[0].axes[0].get_title()

"""Maps: spline interpolation, gaps, NeXus layout, detection and scoring, bad files."""
import h5py
import numpy as np
import pytest

import maps
from maps import scanfile
from stage.sim.phantom import Inclusion, Phantom
from tests.helpers import cli, one_line_error


def lattice(nx=41, ny=31, h=1.0):
    X, Y = np.meshgrid(np.arange(nx) * h, np.arange(ny) * h)
    return X.ravel(), Y.ravel()


def smooth(x, y):
    return 0.3 + 0.05 * np.sin(x / 6.0) * np.cos(y / 5.0)


def test_map_reproduces_a_smooth_field_between_samples(rng):
    x, y = lattice()
    k = smooth(x, y) + rng.normal(0, 0.002, x.shape)
    m = maps.build_map(x, y, k, spacing_mm=0.1)
    assert m.stiffness.shape == (301, 401)
    X, Y = np.meshgrid(m.x, m.y)
    err = np.nanmax(np.abs(m.stiffness - smooth(X, Y)))
    assert err < 0.004              # below 2 sigma of the sample noise, between samples too
    assert m.metadata["noise_sigma_n_per_mm"] == pytest.approx(0.002, rel=0.25)
    assert m.metadata["smoothing"] == pytest.approx(len(x) * m.metadata["noise_sigma_n_per_mm"] ** 2)


def test_map_fills_single_gaps_and_masks_holes(rng):
    x, y = lattice()
    k = smooth(x, y)
    k[(x == 10) & (y == 10)] = np.nan                           # a flagged point: interpolated
    hole = (x >= 25) & (x <= 32) & (y >= 15) & (y <= 22)         # an unmeasured patch: NaN
    k[hole] = np.nan
    m = maps.build_map(x, y, k)
    def at(px, py):
        return m.stiffness[np.argmin(np.abs(m.y - py)), np.argmin(np.abs(m.x - px))]
    assert at(10, 10) == pytest.approx(smooth(10.0, 10.0), abs=1e-3)
    assert np.isnan(at(28.5, 18.5))
    assert np.isfinite(at(20, 18.5))


def test_map_from_scattered_samples(rng):
    x = rng.uniform(0, 30, 900)
    y = rng.uniform(0, 20, 900)
    m = maps.build_map(x, y, smooth(x, y), step_mm=1.0)
    X, Y = np.meshgrid(m.x, m.y)
    inner = (X > 3) & (X < 27) & (Y > 3) & (Y < 17)
    assert np.nanmax(np.abs(m.stiffness - smooth(X, Y))[inner]) < 0.01


def test_map_input_errors():
    with pytest.raises(ValueError, match="same length"):
        maps.build_map([0, 1], [0], [1, 2])
    with pytest.raises(ValueError, match="at least 4 usable samples"):
        maps.build_map([0, 1], [0, 1], [1, np.nan])
    with pytest.raises(ValueError, match="spacing_mm must be positive"):
        maps.build_map(*lattice(5, 5), np.ones(25), spacing_mm=0)


def phantom_map(incs, seed=0, noise=0.01, **kw):
    """The map and the samples (x, y, k) it was built from."""
    ph = Phantom(size_mm=(60, 30, 15), inclusions=tuple(incs), seed=seed, **kw)
    x, y = lattice(61, 31)
    rng = np.random.default_rng(seed)
    k = ph.stiffness(x, y) + rng.normal(0, noise, x.shape)
    return maps.build_map(x, y, k), (x, y, k)


def test_detection_finds_balls_not_spikes():
    incs = [Inclusion((12, 12), 6.34, 0.5), Inclusion((30, 18), 9.51, 0.5), Inclusion((48, 12), 12.69, 0.5)]
    m, smp = phantom_map(incs, spikes=12, spike_amplitude=2.5, seed=4)   # spikes far above threshold
    found = maps.detect_inclusions(m, samples=smp)
    sc = maps.score(found, [dict(center_mm=i.center_mm, diameter_mm=i.diameter_mm) for i in incs])
    assert sc["recall"] == 1.0 and sc["precision"] == 1.0, sc
    assert sc["mean_center_error_mm"] < 0.3
    by_x = sorted(found, key=lambda i: i.center_mm[0])
    assert by_x[0].diameter_mm < by_x[1].diameter_mm < by_x[2].diameter_mm
    for det, inc in zip(by_x, incs):   # the bump model's diameter: near the true one
        assert abs(det.diameter_mm - inc.diameter_mm) < 0.15 * inc.diameter_mm
    assert found.background_n_per_mm == pytest.approx(0.22, rel=0.1)
    for inc in found:
        assert inc.contrast == pytest.approx(inc.peak_n_per_mm / float(found.background(*inc.center_mm)))
        assert inc.area_mm2 > 0


def test_detection_nothing_on_a_plain_strip():
    m, smp = phantom_map([], spikes=6, seed=9)
    assert len(maps.detect_inclusions(m, samples=smp)) == 0
    assert len(maps.detect_inclusions(m)) == 0          # from the map alone too


def test_score_counts_misses_and_false_alarms():
    from maps.detect import Inclusion as Det
    truth = [dict(center_mm=[10, 10], diameter_mm=6.0), dict(center_mm=[30, 10], diameter_mm=6.0)]
    found = [Det((10.4, 10.0), 5.0, 1.0, 4.0, 20.0), Det((50, 10), 3.0, 1.0, 4.0, 7.0)]
    sc = maps.score(found, truth)
    assert sc["recall"] == 0.5 and sc["precision"] == 0.5
    assert sc["missed"][0]["truth"] == 1 and sc["false"][0]["detection"] == 1
    assert sc["mean_center_error_mm"] == pytest.approx(0.4)
    assert sc["mean_diameter_error_mm"] == pytest.approx(-1.0)


def test_scan_file_round_trip(tmp_path):
    path = tmp_path / "a.h5"
    xy = np.column_stack(lattice(6, 5))
    scanfile.create(path, xy, config_text="", program="palpation", version="t", sim=None)
    with scanfile.Recorder(path, sync=False) as rec:
        for i in range(0, 30, 2):
            rec.record(i, time=0.5 * i, tau_free=[1, 2, 3], tau_contact=[4, 5, 6], wrench=[i, 0, 0, 0, 0, 1],
                       normal_force=0.1 * i, stiffness=0.2 * i, flags=0)
    s = maps.read_samples(path)
    assert s.done.sum() == 15 and s.done[::2].all() and not s.done[1::2].any()
    np.testing.assert_array_equal(s.stiffness[::2], 0.2 * np.arange(0, 30, 2))
    np.testing.assert_array_equal(s.tau_contact[4], [4, 5, 6])
    assert np.isnan(s.stiffness[1])
    from palpation.analysis import finish_map
    from palpation import config
    finish_map(path, config.defaults())
    with h5py.File(path, "r") as f:
        assert f["entry/status"][()].decode() == "complete"
        assert f["entry/map/stiffness"].shape[1] == len(f["entry/map/x"])
    assert maps.read_samples(path).done.sum() == 15     # the rewrite kept the rows


def make_bad(tmp_path, kind):
    p = tmp_path / f"{kind}.h5"
    if kind == "text":
        p.write_text("hello")
    elif kind == "truncated":
        src = tmp_path / "full.h5"
        scanfile.create(src, np.column_stack(lattice(20, 20)), config_text="", program="p", version="v")
        data = src.read_bytes()
        p.write_bytes(data[: len(data) // 3])
    elif kind == "nogroup":
        with h5py.File(p, "w") as f:
            f.create_group("entry")
    elif kind == "shape":
        scanfile.create(p, np.column_stack(lattice(4, 4)), config_text="", program="p", version="v")
        with h5py.File(p, "r+") as f:
            del f["entry/samples/tau_contact"]
            f["entry/samples/tau_contact"] = np.zeros((16, 2))
    return p


@pytest.mark.parametrize("kind, needle", [
    ("text", "not an HDF5 file"),
    ("truncated", "truncated or damaged"),
    ("nogroup", "has no /entry/samples group"),
    ("shape", "/entry/samples/tau_contact has shape (16, 2), expected (n, 3)"),
])
@pytest.mark.parametrize("command", ["info", "detect", "show", "map"])
def test_bad_files_exit_2_naming_file(tmp_path, kind, needle, command):
    p = make_bad(tmp_path, kind)
    line = one_line_error(cli(command, p))
    assert str(p) in line and needle in line


def test_missing_file_exit_2(tmp_path):
    assert "no such file" in one_line_error(cli("detect", tmp_path / "none.h5"))


def test_samples_group_is_a_nexus_2d_scatter(tmp_path):
    path = tmp_path / "n.h5"
    scanfile.create(path, np.column_stack(lattice(3, 3)), config_text="", program="p", version="v")
    with h5py.File(path, "r") as f:
        s = f["entry/samples"]
        assert s.attrs["NX_class"] == "NXdata" and s.attrs["signal"] == "stiffness"
        assert list(s.attrs["x_indices"]) == [0] and list(s.attrs["y_indices"]) == [0]
        assert list(s.attrs["axes"]) == ["x", "y"]   # named, so readers (silx) see a scatter, not a curve
        assert s["x"].shape == s["y"].shape == s["stiffness"].shape == (9,)


def test_journal_alone_recovers_points_and_rejects_torn_rows(tmp_path):
    """A crash between syncs: rows are only in the journal (fields not yet written)."""
    path = tmp_path / "j.h5"
    scanfile.create(path, np.column_stack(lattice(5, 4)), config_text="", program="p", version="v")
    rec = scanfile.Recorder(path, field_every=10_000)
    for i in range(7):
        rec.record(i, time=float(i), tau_free=[1, 1, 1], tau_contact=[2, 2, i], wrench=[i, 0, 0, 0, 0, 0],
                   normal_force=0.1 * i, stiffness=0.2 * i, flags=0)
    import os
    os.close(rec._fd)          # the process dies: no field flush, no close()
    rec._fd = None
    with h5py.File(path, "r") as f:
        assert (f["entry/samples/flags"][...] & 1).sum() == 0      # fields never written
    s = maps.read_samples(path)
    assert s.done.sum() == 7
    np.testing.assert_array_equal(s.stiffness[:7], 0.2 * np.arange(7))
    np.testing.assert_array_equal(s.tau_contact[6], [2, 2, 6])
    # a torn journal row (its CRC no longer matches) is not a finished point
    with h5py.File(path, "r+") as f:
        j = f["entry/samples/journal"]
        row = j[3]
        row[5] += 1.0
        j[3] = row
    with pytest.warns(scanfile.ScanFileWarning, match="fail their checksum .*first: point 3"):
        s = maps.read_samples(path)
    assert s.done.sum() == 6 and not s.done[3]
    # resuming repairs the fields from the journal (and the torn point is measured again)
    with pytest.warns(scanfile.ScanFileWarning, match="--resume measures them again"):
        rec = scanfile.Recorder(path)
    rec.close()
    with h5py.File(path, "r") as f:
        assert (f["entry/samples/flags"][...] & 1).sum() == 6


def rough_silicone(seed):
    """(x, y, k, map) of a 60 x 20 mm silicone with 40 spikes, on which FITPACK's
    smoothing spline swings between its nodes for seeds 4, 8 and 21; the map stays
    within the samples' range widened by a fifth (asserted)."""
    ph = Phantom(size_mm=(60, 20, 15), inclusions=(), seed=seed, nonuniformity=0.3, spikes=40, spike_amplitude=1.0)
    x, y = lattice(61, 21)
    k = ph.stiffness(x, y) + np.random.default_rng(seed).normal(0, 0.005, x.shape)
    m = maps.build_map(x, y, k)
    span = k.max() - k.min()
    assert k.min() - 0.2 * span < np.nanmin(m.stiffness) and np.nanmax(m.stiffness) < k.max() + 0.2 * span
    return x, y, k, m


@pytest.mark.parametrize("seed", [4, 8, 21])
def test_map_of_rough_silicone_stays_within_its_samples(seed):
    """FITPACK's smoothing regrid puts a knot at every node near an edge of these
    fields and swings between the nodes (unguarded: -109..96, -602..236 and
    -3580..1466 N/mm over samples of 0.13-0.39 N/mm); the map must stay with its data."""
    x, y, k, m = rough_silicone(seed)
    assert "interpolated through its node values" in m.metadata["method"]
    nodes = m.stiffness[::10, ::10].ravel()          # spacing 0.1 mm: every 10th pixel is a node
    assert np.sqrt(np.mean((nodes - k) ** 2)) < 3 * m.metadata["noise_sigma_n_per_mm"] + 0.01


def test_map_of_ordinary_silicone_is_the_smoothing_spline_itself():
    ph = Phantom(size_mm=(60, 20, 15), inclusions=(), seed=3)
    x, y = lattice(61, 21)
    m = maps.build_map(x, y, ph.stiffness(x, y) + np.random.default_rng(3).normal(0, 0.005, x.shape))
    assert m.metadata["method"] == "RectBivariateSpline on the sample lattice (RBF gap fill)"


def test_balls_on_the_scans_edge_and_corner_are_found():
    incs = [Inclusion((30, 0), 6.34, 0.5), Inclusion((0, 0), 9.51, 0.5), Inclusion((60, 15), 8.0, 1.0)]
    m, smp = phantom_map(incs, seed=5)
    found = maps.detect_inclusions(m, samples=smp)
    sc = maps.score(found, [dict(center_mm=i.center_mm, diameter_mm=i.diameter_mm) for i in incs])
    assert sc["recall"] == 1.0 and sc["precision"] == 1.0, (sc, found.candidates)
    assert sc["mean_center_error_mm"] < 0.5


def test_score_leaves_out_balls_beyond_the_scanned_area():
    truth = [dict(center_mm=[10, 10], diameter_mm=6.0), dict(center_mm=[50, 10], diameter_mm=6.0),
             dict(center_mm=[20.8, 10], diameter_mm=6.0)]        # 0.8 mm beyond the edge: within EDGE_MM
    found = [maps.Inclusion((10.1, 10.0), 6.2, 0.3, 1.5, 28.0, 9.0)]
    sc = maps.score(found, truth, region=(0, 20, 0, 14))
    assert (sc["true"], sc["outside"], sc["matched"]) == (2, 1, 1) and sc["recall"] == 0.5
    assert sc["missed"][0]["center_mm"] == [20.8, 10]
    assert maps.score(found, truth)["true"] == 3


def test_robust_sigma_is_the_normal_scaled_mad_and_ignores_non_finite(rng):
    from maps.robust import robust_sigma
    x = rng.normal(3.0, 0.5, 20001)
    assert robust_sigma(x) == pytest.approx(0.5, rel=0.03)
    assert robust_sigma(x) == pytest.approx(1.4826 * np.median(np.abs(x - np.median(x))), rel=1e-5)
    x[::7] = np.nan
    assert robust_sigma(x) == pytest.approx(robust_sigma(x[np.isfinite(x)]))
    # the whole-array path (finite values, np.median) is bit for bit the per-axis one (nanmedian)
    for n in (1, 2, 7, 40, 41, 1500):
        y = np.where(rng.random(n) < 0.1, np.nan, rng.normal(0.2, 0.05, n))
        assert robust_sigma(y) == robust_sigma(y[None, :], axis=1)[0] or np.isnan(robust_sigma(y))
    two = np.stack([x[:100], 10 * x[:100]], axis=1)
    got = robust_sigma(two, axis=0)
    assert got[1] == pytest.approx(10 * got[0])


def test_robust_sigma_is_scipys_mad_at_the_four_digit_scale(rng):
    from scipy.stats import median_abs_deviation

    from maps.robust import robust_sigma
    x = rng.normal(0, 2, (301, 3))
    x[5, 1] = np.nan
    np.testing.assert_allclose(robust_sigma(x, axis=0),
                               median_abs_deviation(x, axis=0, scale=1 / 1.4826, nan_policy="omit"), rtol=1e-12)


def test_a_partial_scan_map_has_no_seams_where_fitpack_misorders_knots():
    """The first eight rows of the demo strip: FITPACK's regrid returns the X knots out
    of order at this s, and the map stepped by 5 noise sigmas at each break."""
    from scipy.interpolate import RectBivariateSpline

    from palpation import config
    from palpation.factory import build_phantom
    ph = build_phantom(config.defaults())
    X, Y = np.meshgrid(np.arange(0, 63.0), np.arange(0, 8.0))
    K = ph.stiffness(X, Y)
    Z = K + 0.006 * np.random.default_rng(0).standard_normal(K.shape)
    raw = RectBivariateSpline(np.arange(0, 8.0), np.arange(0, 63.0), Z, s=Z.size * 0.006 ** 2)
    assert not np.all(np.diff(raw.get_knots()[1]) >= 0)   # the fault this guards against is there
    m = maps.build_map(X.ravel(), Y.ravel(), Z.ravel())
    xf, yf = np.meshgrid(m.x, m.y)
    truth = ph.stiffness(xf, yf)
    # no step between neighbouring 0.1 mm pixels larger than the truth's own, and the map
    # within 5 noise sigmas of the truth everywhere
    assert np.nanmax(np.abs(np.diff(m.stiffness, axis=1))) <= np.nanmax(np.abs(np.diff(truth, axis=1)))
    assert np.nanmax(np.abs(m.stiffness - truth)) < 5 * 0.006


def test_a_scan_stopped_early_in_its_second_row_still_maps():
    """One full row and 38 points of the next (serpentine: from the far end): the gaps
    of the second row have only first-row samples among their 16 nearest, all on one line."""
    x0 = np.arange(0, 63.0)
    x = np.concatenate([x0, x0[::-1][:38]])
    y = np.concatenate([np.zeros(63), np.ones(38)])
    k = 0.2 + 0.01 * np.sin(x / 7) + 0.002 * np.random.default_rng(1).standard_normal(len(x))
    m = maps.build_map(x, y, k)
    inside = np.isfinite(m.stiffness)
    assert inside[0].all() and inside[-1].sum() > 0.5 * len(m.x)   # measured rows mapped, NaN beyond
    assert np.nanmax(m.stiffness) < 0.22 and np.nanmin(m.stiffness) > 0.18


def test_a_refit_s_at_which_fitpack_runs_out_of_iterations_is_passed_over(monkeypatch):
    """The refits of a misordered spline may meet FITPACK's ier = 3 (a ValueError from
    RectBivariateSpline); the map goes on to the next s (a scan's detect failed so)."""
    import scipy.interpolate as si

    from palpation import config
    from palpation.factory import build_phantom
    ph = build_phantom(config.defaults())
    X, Y = np.meshgrid(np.arange(0, 63.0), np.arange(0, 8.0))
    Z = ph.stiffness(X, Y) + 0.006 * np.random.default_rng(0).standard_normal(X.shape)
    real, calls = si.RectBivariateSpline, []

    def fitpack(*a, s=0.0, **k):
        calls.append(s)
        if len(calls) in (2, 3):   # the first two refits: out of iterations
            raise ValueError("The maximal number of iterations maxit (set to 20 by the program) allowed for "
                             "finding a smoothing spline with fp=s has been reached")
        return real(*a, s=s, **k)
    monkeypatch.setattr(si, "RectBivariateSpline", fitpack)
    m = maps.build_map(X.ravel(), Y.ravel(), Z.ravel())
    assert len(calls) >= 4 and calls[3] > calls[0] > 0   # went on past the failed ones
    xf, yf = np.meshgrid(m.x, m.y)
    assert np.nanmax(np.abs(m.stiffness - ph.stiffness(xf, yf))) < 5 * 0.006

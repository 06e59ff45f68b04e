"""Every fallback a map's build takes is recorded in ``metadata["fallbacks"]`` (one line
of text each, with its figures), survives the scan file, and shows in ``palpation info``;
a clean map records none. Each test triggers one path and checks the map is still sound."""
import re

import h5py
import numpy as np
import pytest

import maps
from maps import scanfile
from maps.scattered import build_scattered_map
from stage.sim.phantom import Inclusion, Phantom
from tests.helpers import cli


def lattice(nx, ny, h=1.0):
    X, Y = np.meshgrid(np.arange(nx) * h, np.arange(ny) * h)
    return X.ravel(), Y.ravel()


def one(fallbacks, start):
    """The one recorded line that starts with ``start``."""
    got = [f for f in fallbacks if f.startswith(start)]
    assert len(got) == 1, fallbacks
    return got[0]


def stopped_in_second_row():
    """One full row and 38 points of the next (serpentine: from the far end)."""
    x0 = np.arange(0, 63.0)
    x = np.concatenate([x0, x0[::-1][:38]])
    y = np.concatenate([np.zeros(63), np.ones(38)])
    k = 0.2 + 0.01 * np.sin(x / 7) + 0.002 * np.random.default_rng(1).standard_normal(len(x))
    return x, y, k


def stopped_in_eighth_row():
    """The first eight rows of the demo strip, where FITPACK misorders the X knots."""
    from palpation import config
    from palpation.factory import build_phantom
    ph = build_phantom(config.defaults())
    X, Y = np.meshgrid(np.arange(0, 63.0), np.arange(0, 8.0))
    Z = ph.stiffness(X, Y) + 0.006 * np.random.default_rng(0).standard_normal(X.shape)
    return X.ravel(), Y.ravel(), Z.ravel(), ph


def sound(m, k, noise):
    """Finite where measured (the map has values) and within the samples' range plus noise."""
    fin = np.isfinite(m.stiffness)
    assert fin.any()
    assert k.min() - 5 * noise <= np.nanmin(m.stiffness) and np.nanmax(m.stiffness) <= k.max() + 5 * noise


# -- the lattice spline ----------------------------------------------------------------

def test_a_clean_phantom_scan_records_no_fallbacks():
    ph = Phantom(size_mm=(60, 30, 15), inclusions=(Inclusion((20, 15), 8.0, 1.0),), seed=3)
    x, y = lattice(61, 31)
    k = ph.stiffness(x, y) + np.random.default_rng(3).normal(0, 0.005, x.shape)
    m = maps.build_map(x, y, k)
    assert m.metadata["fallbacks"] == []
    assert m.metadata["method"] == "RectBivariateSpline on the sample lattice (RBF gap fill)"
    line = maps.build_map(x[:61], y[:61], k[:61])   # one row of it
    assert line.metadata["fallbacks"] == []
    rng = np.random.default_rng(3)
    px, py = rng.uniform(0, 60, 300), rng.uniform(0, 30, 300)
    g = build_scattered_map(px, py, ph.stiffness(px, py) + rng.normal(0, 0.005, 300), spacing_mm=0.5)
    assert g.metadata["fallbacks"] == []


def test_gap_fill_is_linear_only_where_the_nearest_samples_lie_on_one_line():
    x, y, k = stopped_in_second_row()
    m = maps.build_map(x, y, k)
    sound(m, k, 0.002)
    assert np.isfinite(m.stiffness[0]).all()
    note = one(m.metadata["fallbacks"], "gap fill:")
    # 25 gap nodes in the second row (x 0..24); the 16 nearest samples of x 0..16 are all in the first row
    assert note == ("gap fill: the 16 nearest samples of 17 of the 25 filled nodes lie on one line (x 0..16, y 1 mm): "
                    "a linear RBF there, the thin-plate spline elsewhere")


def test_gap_fill_falls_back_to_linear_everywhere_when_the_line_test_misses(monkeypatch):
    from maps import stiffness
    monkeypatch.setattr(stiffness, "_on_one_line", lambda src, at, k: np.zeros(len(at), bool))
    x, y, k = stopped_in_second_row()
    m = maps.build_map(x, y, k)
    sound(m, k, 0.002)
    assert one(m.metadata["fallbacks"], "gap fill:") == (
        "gap fill: the thin-plate spline is not determined at some of the 25 filled nodes (their 16 nearest samples "
        "on one line, or nearly): a linear RBF at all of them")


def test_noise_that_cannot_be_measured_is_recorded_with_its_count():
    x, y, k = stopped_in_second_row()
    m = maps.build_map(x, y, k)
    assert m.metadata["smoothing"] == 0.0
    assert one(m.metadata["fallbacks"], "noise not measurable") == (
        "noise not measurable (0 measured nodes with four measured neighbours, 8 needed): s = 0, the spline "
        "interpolates the nodes")
    # a given smoothing is no fallback
    assert not [f for f in maps.build_map(x, y, k, smoothing=1e-3).metadata["fallbacks"] if "noise" in f]


def test_misordered_knots_at_every_s_give_the_interpolating_spline_and_say_each_s():
    x, y, z, ph = stopped_in_eighth_row()
    m = maps.build_map(x, y, z)
    xf, yf = np.meshgrid(m.x, m.y)
    assert np.nanmax(np.abs(m.stiffness - ph.stiffness(xf, yf))) < 5 * 0.006   # sound: within 5 sigma of the truth
    note = one(m.metadata["fallbacks"], "smoothing spline:")
    got = re.fullmatch(r"smoothing spline: knots along X out of order at s = (.*): the interpolating spline "
                       r"\(s = 0\) instead", note)
    assert got, note
    s0 = 63 * 8 * m.metadata["noise_sigma_n_per_mm"] ** 2   # m sigma^2, and its raises
    assert got.group(1) == ", ".join(f"{s0 * f:.4g}" for f in (1.0, 1.001, 1.01, 1.1, 1.5))
    assert m.metadata["smoothing"] == 0.0


def _fitpack_failing(monkeypatch, calls_failing, message):
    import scipy.interpolate as si
    real, calls = si.RectBivariateSpline, []

    def fitpack(*a, s=0.0, **k):
        calls.append(s)
        if len(calls) in calls_failing:
            raise ValueError(message)
        return real(*a, s=s, **k)
    monkeypatch.setattr(si, "RectBivariateSpline", fitpack)
    return calls


MAXIT = ("The maximal number of iterations maxit (set to 20 by the program)\nallowed for finding a smoothing spline "
         "with fp=s has been reached: s too small.")


def test_an_s_at_which_fitpack_stops_is_passed_over_and_the_raise_recorded(monkeypatch):
    ph = Phantom(size_mm=(40, 20, 15), inclusions=(), seed=2)
    x, y = lattice(41, 21)
    k = ph.stiffness(x, y) + np.random.default_rng(2).normal(0, 0.005, x.shape)
    calls = _fitpack_failing(monkeypatch, (1,), MAXIT)
    m = maps.build_map(x, y, k)
    sound(m, k, 0.005)
    s0 = calls[0]
    assert m.metadata["smoothing"] == pytest.approx(1.001 * s0)
    assert one(m.metadata["fallbacks"], "smoothing spline:") == (
        f"smoothing spline: FITPACK stopped (The maximal number of iterations maxit (set to 20 by the program) "
        f"allowed for finding a smoothing spline with fp=s has been reached) at s = {s0:.4g}: s raised to "
        f"{1.001 * s0:.4g} (x1.001)")


def test_fitpacks_error_in_its_input_is_not_swallowed(monkeypatch):
    x, y = lattice(21, 11)
    _fitpack_failing(monkeypatch, (1,), "Error on entry, no approximation returned.")
    with pytest.raises(ValueError, match="Error on entry"):
        maps.build_map(x, y, 0.2 + 0.01 * np.sin(x))


@pytest.mark.parametrize("seed", [4, 21])
def test_a_spline_that_swings_between_its_nodes_is_interpolated_through_them_and_says_how_far(seed):
    from tests.test_maps import rough_silicone
    x, y, k, m = rough_silicone(seed)
    assert m.metadata["method"].endswith("interpolated through its node values")   # the method still says it
    note = one(m.metadata["fallbacks"], "smoothing spline swung")
    got = re.fullmatch(r"smoothing spline swung beyond its nodes \(map (\S+) to (\S+) over node values of (\S+) to "
                       r"(\S+), up to (\S+) beyond the 5 x 5 nodes about a pixel\): interpolated through its node "
                       r"values", note)
    assert got, note
    lo, hi, nlo, nhi, up = map(float, got.groups())
    assert lo < -50 and hi > 50 and up > 50            # the swing: far beyond samples of 0.13-0.39 N/mm
    assert k.min() - 0.05 < nlo < nhi < k.max() + 0.05


def test_a_line_maps_fallbacks_are_recorded(monkeypatch):
    from maps import stiffness
    x = np.arange(0, 40.0)
    k = 0.2 + 0.05 * np.random.default_rng(0).standard_normal(len(x))
    m = maps.build_map(x, np.zeros_like(x), k, smoothing=1e-9)   # FITPACK cannot reach so small an s
    sound(m, k, 0.05)
    assert one(m.metadata["fallbacks"], "smoothing spline along the line:") == (
        "smoothing spline along the line: FITPACK stopped short of s = 1e-09 (The maximal number of iterations "
        "maxit (set to 20 by the program) allowed for finding a smoothing spline with fp=s has been reached): its "
        "last spline kept")
    # the swing refit (forced: a 1-D smoothing spline of a real scan has not been seen to swing)
    real, seen = stiffness._swing, []
    monkeypatch.setattr(stiffness, "_swing", lambda *a: (seen.append(1), 7.5 if len(seen) == 1 else real(*a))[1])
    m = maps.build_map(x, np.zeros_like(x), k)
    sound(m, k, 0.05)
    assert m.metadata["method"] == "UnivariateSpline along the one line of samples, interpolated through its node values"
    assert "up to 7.5 beyond the 5 x 5 nodes about a pixel): interpolated through its node values" in one(
        m.metadata["fallbacks"], "smoothing spline swung")


def test_a_short_lines_unmeasurable_noise_is_recorded():
    x = np.arange(0, 8.0)
    k = 0.2 + 0.01 * np.sin(x)
    m = maps.build_map(x, np.zeros_like(x), k)
    sound(m, k, 0.01)
    assert m.metadata["smoothing"] == 0.0
    assert m.metadata["fallbacks"] == ["noise not measurable (6 second differences along the line, 8 needed): s = 0, "
                                       "the spline interpolates the nodes"]


def test_a_layers_fallbacks_join_the_maps():
    from palpation.analysis import mechanics_layer
    ph = Phantom(size_mm=(62, 20, 15), inclusions=(), seed=3)
    x, y = lattice(63, 3)
    m = maps.build_map(x, y, ph.stiffness(x, y) + np.random.default_rng(3).normal(0, 0.005, x.shape))
    assert m.metadata["fallbacks"] == []
    v = np.full(x.shape, np.nan)     # the layer's points: a scan stopped in its second row
    px, py, pv = stopped_in_second_row()
    for a, b, c in zip(px, py, pv):
        v[(x == a) & (y == b)] = 100 * c
    mechanics_layer(m, x, y, v, name="modulus", what="a Hertz modulus", step_mm=1.0, with_std=False)
    assert isinstance(m.metadata["modulus"], np.ndarray)
    assert one(m.metadata["fallbacks"], "modulus layer: gap fill:").startswith(
        "modulus layer: gap fill: the 16 nearest samples of 17 of the 25 filled nodes lie on one line")
    # a posterior's layer (scattered points): its values all equal
    rng = np.random.default_rng(3)
    px, py = rng.uniform(0, 20, 40), rng.uniform(0, 20, 40)
    g = build_scattered_map(px, py, 0.2 + 0.01 * np.sin(px), spacing_mm=0.5)
    assert g.metadata["fallbacks"] == []
    mechanics_layer(g, px, py, np.full(40, 55.0), name="modulus", what="a Hertz modulus")
    assert g.metadata["fallbacks"] == ["modulus layer: all 40 values equal (55): no process fitted, the map is that value"]


# -- the scattered posterior ----------------------------------------------------------------

def test_scattered_points_on_one_line_map_as_a_band_and_say_so():
    rng = np.random.default_rng(5)
    t = np.sort(rng.uniform(0, 30, 40))
    x, y = 2.0 + t, 1.0 + 0.5 * t
    k = 0.2 + 0.02 * np.sin(t / 4) + rng.normal(0, 0.002, 40)
    m = build_scattered_map(x, y, k, spacing_mm=0.5)
    sound(m, k, 0.002)
    h = m.metadata["point_spacing_mm"]
    assert one(m.metadata["fallbacks"], "the 40 points lie on one line") == (
        f"the 40 points lie on one line (no convex hull): the map is the band within {0.5 * h:.3g} mm of them, and "
        "the noise a detector assumes is the samples' own, not scaled to the lattice step")
    assert m.metadata["noise_sigma_n_per_mm"] == m.metadata["sample_noise"]


def test_scattered_values_all_equal_say_no_process_was_fitted():
    rng = np.random.default_rng(6)
    x, y = rng.uniform(0, 20, 30), rng.uniform(0, 20, 30)
    m = build_scattered_map(x, y, np.full(30, 0.25), spacing_mm=0.5)
    assert np.nanmin(m.stiffness) == np.nanmax(m.stiffness) == 0.25
    assert m.metadata["fallbacks"] == ["all 30 values equal (0.25): no process fitted, the map is that value"]


@pytest.mark.parametrize("failing", [1, 3])
def test_a_gp_fits_rejected_hyperparameters_are_counted(monkeypatch, failing):
    """The fit's first ``failing`` likelihood evaluations meet a covariance that is not
    positive definite: 1, the first start's only one (its gradient is then zero: it
    stops), the other two starts fit; 3, all three starts: nothing was fitted."""
    import scipy.linalg
    real, calls = scipy.linalg.cho_factor, []

    def cho(K, *a, **kw):
        calls.append(1)
        if len(calls) <= failing:
            raise np.linalg.LinAlgError("not positive definite")
        return real(K, *a, **kw)
    monkeypatch.setattr(scipy.linalg, "cho_factor", cho)
    rng = np.random.default_rng(7)
    x, y = rng.uniform(0, 20, 60), rng.uniform(0, 20, 60)
    k = 0.2 + 0.02 * np.sin(x / 4) + rng.normal(0, 0.002, 60)
    m = build_scattered_map(x, y, k, spacing_mm=0.5)
    sound(m, k, 0.002)
    note = one(m.metadata["fallbacks"], "Gaussian-process fit:")
    if failing == 1:
        got = re.fullmatch(r"Gaussian-process fit: the covariance was not positive definite \(its Cholesky factor "
                           r"failed\) at 1 of (\d+) likelihood evaluations; those hyperparameters were rejected", note)
        assert got and int(got.group(1)) > 3, note
    else:
        assert note == ("Gaussian-process fit: the covariance was not positive definite (its Cholesky factor failed) "
                        f"at all 3 likelihood evaluations: the hyperparameters are the fit's start (a = "
                        f"{m.metadata['gp_amplitude']:.4g}, l = {m.metadata['gp_length_mm']:.4g} mm, sigma_n = "
                        f"{m.metadata['gp_noise']:.4g}), not fitted")


# -- detection ----------------------------------------------------------------------------------

def test_a_ball_fitted_to_the_lattice_for_want_of_probes_is_recorded():
    rng = np.random.default_rng(1)
    ph = Phantom(size_mm=(60, 60, 15), inclusions=(Inclusion((30, 30), 8.0, 0.5),), seed=1)
    X, Y = np.meshgrid(np.arange(0, 60.1, 3.0), np.arange(0, 60.1, 3.0))   # a sparse import
    px, py = X.ravel() + rng.uniform(-0.3, 0.3, X.size), Y.ravel() + rng.uniform(-0.3, 0.3, X.size)
    pk = ph.stiffness(px, py) + rng.normal(0, 0.005, px.shape)
    m = build_scattered_map(px, py, pk, spacing_mm=0.5)
    res = maps.detect_inclusions(m, scattered=(px, py, pk))
    assert res.fallbacks, res
    for note in res.fallbacks:
        assert re.fullmatch(r"the cluster near \(\S+, \S+\) mm: [0-5] probes under it \(6 needed\): fitted to the "
                            r"map's \d+ lattice values", note), note
    # on a lattice scan with its samples every cluster has its probes
    x, y = lattice(61, 31)
    k = ph.stiffness(x, y)[: x.size] + rng.normal(0, 0.005, x.shape)
    assert maps.detect_inclusions(maps.build_map(x, y, k), samples=(x, y, k)).fallbacks == []


# -- the scan file and info ----------------------------------------------------------------------

def _stored(tmp_path, x, y, k):
    """A scan file of these samples, finished (its map built and stored) as a scan finishes it."""
    from palpation import config
    from palpation.analysis import finish_map
    path = tmp_path / "s.h5"
    scanfile.create(path, np.column_stack([x, y]), config_text="", program="palpation", version="t", sim=None)
    with scanfile.Recorder(path, sync=False) as rec:
        for i, ki in enumerate(k):
            rec.record(i, time=0.5 * i, tau_free=[1, 2, 3], tau_contact=[4, 5, 6], wrench=[0, 0, 0, 0, 0, 1],
                       normal_force=0.1, stiffness=float(ki), flags=0)
    finish_map(path, config.defaults())
    return path


def test_fallbacks_survive_the_scan_file_and_show_in_info(tmp_path):
    x, y, k = stopped_in_second_row()
    built = maps.build_map(x, y, k, step_mm=1.0)
    path = _stored(tmp_path, x, y, k)
    m = maps.load(path)
    assert m.metadata["fallbacks"] == built.metadata["fallbacks"] and len(built.metadata["fallbacks"]) == 2
    with h5py.File(path, "r") as f:
        ds = f["entry/map/fallbacks"]
        assert h5py.check_string_dtype(ds.dtype).encoding == "utf-8" and h5py.check_string_dtype(ds.dtype).length is None
        assert ds.attrs["description"].startswith("each fallback the map's build took")
        assert list(ds.asstr()[()]) == built.metadata["fallbacks"]
    out = cli("info", path).stdout
    lines = out.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("  map fallbacks: "))
    assert lines[at] == f"  map fallbacks: {built.metadata['fallbacks'][0]}"
    assert lines[at + 1] == f"  {'':14} {built.metadata['fallbacks'][1]}"


def test_a_clean_scans_file_holds_an_empty_list_and_info_says_nothing(scanned):
    m = maps.load(scanned)
    assert m.metadata["fallbacks"] == []
    with h5py.File(scanned, "r") as f:
        assert f["entry/map/fallbacks"].shape == (0,)
    assert "fallbacks" not in cli("info", scanned).stdout


def test_a_file_from_before_fallbacks_were_recorded_has_none_to_say(tmp_path):
    x, y, k = stopped_in_second_row()
    path = _stored(tmp_path, x, y, k)
    with h5py.File(path, "r+") as f:
        del f["entry/map/fallbacks"]
    assert "fallbacks" not in maps.load(path).metadata
    assert "fallbacks" not in cli("info", path).stdout

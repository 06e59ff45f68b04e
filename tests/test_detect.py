"""Detection: known blobs, a background the inclusions do not move, touching balls split,
sizes and depths with error bars, the input left alone, the bump model, scoring, and
`palpation detect` re-tuning a scan file without rescanning.

Phantoms here use seeds 0-99 and hand-placed balls; the detector was tuned and its bump
model calibrated on seeds 1000-1099 (benchmarks.calibrate_bump)."""
import copy
import json

import h5py
import numpy as np
import pytest

import maps
from maps.bump import BumpModel, fit_balls
from stage.sim.phantom import Inclusion, Phantom
from tests.helpers import cli, one_line_error

NOISE = 0.015   # N/mm, about the simulated rig's


def samples(incs, *, seed, size=(40.0, 30.0, 15.0), noise=NOISE, **kw):
    """Samples of a phantom on a 1 mm lattice with white noise: (x, y, k) and the map."""
    ph = Phantom(size_mm=size, inclusions=tuple(incs), seed=seed, **kw)
    X, Y = np.meshgrid(np.arange(size[0] + 1), np.arange(size[1] + 1))
    x, y = X.ravel().astype(float), Y.ravel().astype(float)
    k = ph.stiffness(x, y) + np.random.default_rng([seed, 1]).normal(0, noise, x.shape)
    return (x, y, k), maps.build_map(x, y, k)


def truth(incs):
    return [dict(center_mm=list(i.center_mm), diameter_mm=i.diameter_mm, depth_mm=i.depth_mm) for i in incs]


THREE = [Inclusion((10, 10), 5.0, 0.8), Inclusion((27, 9), 9.0, 1.5), Inclusion((20, 22), 7.0, 2.2)]


@pytest.fixture(scope="module")
def three():
    smp, m = samples(THREE, seed=3)
    return smp, m, maps.detect_inclusions(m, samples=smp)


def test_finds_known_blobs_with_sizes_and_depths_that_cover_the_truth(three):
    _, _, res = three
    sc = maps.score(res, truth(THREE))
    assert sc["recall"] == 1.0 and sc["precision"] == 1.0, sc
    assert sc["mean_center_error_mm"] < 0.5
    for mt in sc["matches"]:
        det, t = res[mt["detection"]], THREE[mt["truth"]]
        assert det.diameter_std_mm > 0 and det.depth_std_mm > 0
        assert abs(det.diameter_mm - t.diameter_mm) <= 3 * det.diameter_std_mm, (det, t)
        assert abs(det.depth_mm - t.depth_mm) <= 3 * det.depth_std_mm, (det, t)
        assert abs(det.diameter_mm - t.diameter_mm) < 1.0
        assert det.snr >= res.params.threshold_sigma
        assert det.contrast == pytest.approx(det.peak_n_per_mm / float(res.background(*det.center_mm)), rel=1e-6)


def test_the_result_reads_like_the_list_of_detections(three):
    _, _, res = three
    assert len(res) == 3 and list(res) == res.inclusions and res[0] is res.inclusions[0]
    # numbered as the picture reads: the top ball (20, 22), then the row of (10, 10) and
    # (27, 9) (1 mm apart in Y, well within a ball) left to right; not by peak (2.2, 1.5, 0.8)
    want = [(20, 22), (10, 10), (27, 9)]
    for det, (x, y) in zip(res, want):
        assert np.hypot(det.center_mm[0] - x, det.center_mm[1] - y) < 1.0, (det.center_mm, (x, y))
    d = res.to_dict(candidates=True)
    assert set(d["inclusions"][0]) >= {"center_mm", "diameter_mm", "peak_n_per_mm", "contrast", "area_mm2", "snr",
                                       "diameter_std_mm", "depth_mm", "depth_std_mm"}
    assert d["parameters"]["threshold_sigma"] == res.params.threshold_sigma
    json.dumps(d)


def test_reading_order_is_rows_top_down_then_left_to_right_whatever_the_input_order():
    from maps.detect import Inclusion, reading_order   # detections, not the phantom's balls
    balls = [Inclusion((30.0, 10.0), 6.0, 1.0, 1.0, 1.0), Inclusion((10.0, 10.5), 4.0, 1.0, 1.0, 1.0),
             Inclusion((50.0, 9.8), 8.0, 1.0, 1.0, 1.0), Inclusion((20.0, 4.0), 6.0, 1.0, 1.0, 1.0),
             Inclusion((5.0, 4.2), 3.0, 1.0, 1.0, 1.0), Inclusion((40.0, 17.0), 4.0, 1.0, 1.0, 1.0),
             Inclusion((60.0, 7.5), 2.0, 1.0, 1.0, 1.0)]
    want = [(40.0, 17.0),                              # the top row
            (10.0, 10.5), (30.0, 10.0), (50.0, 9.8),   # within half a diameter of (10, 10.5)
            (60.0, 7.5),                               # 3 mm below (10, 10.5), 3.5 mm above (20, 4): a row of its own
            (5.0, 4.2), (20.0, 4.0)]
    rng = np.random.default_rng(11)
    for _ in range(20):
        got = reading_order([balls[i] for i in rng.permutation(len(balls))])
        assert [i.center_mm for i in got] == want
    assert reading_order([]) == []
    # a ball of unknown diameter shares no row it is not exactly on
    odd = [Inclusion((9.0, 5.0), float("nan"), 1.0, 1.0, 1.0), Inclusion((1.0, 5.0), float("nan"), 1.0, 1.0, 1.0),
           Inclusion((0.0, 4.9), float("nan"), 1.0, 1.0, 1.0)]
    assert [i.center_mm for i in reading_order(odd)] == [(1.0, 5.0), (9.0, 5.0), (0.0, 4.9)]


def test_detection_leaves_the_map_alone(three):
    smp, m, _ = three
    before = copy.deepcopy(m)
    maps.detect_inclusions(m, samples=smp)
    maps.detect_inclusions(m)                      # the map-only path too
    np.testing.assert_array_equal(m.stiffness, before.stiffness)
    np.testing.assert_array_equal(m.x, before.x)
    assert m.metadata == before.metadata
    assert m.inclusions is None and m.background_n_per_mm is None


def test_background_and_noise_are_the_tissues_not_the_inclusions():
    crowded = [Inclusion((8, 8), 9.5, 0.5), Inclusion((20, 8), 10.0, 0.5), Inclusion((32, 9), 9.0, 0.6),
               Inclusion((9, 21), 10.0, 0.5), Inclusion((22, 21), 9.0, 0.5), Inclusion((33, 22), 8.0, 0.7)]
    smp_free, m_free = samples([], seed=11)
    smp, m = samples(crowded, seed=11)             # the same silicone and noise, a third of it over balls
    cover = sum(np.pi * i.diameter_mm ** 2 / 4 for i in crowded) / (40 * 30)
    assert cover > 0.3
    free = maps.detect_inclusions(m_free, samples=smp_free)
    res = maps.detect_inclusions(m, samples=smp)
    assert res.noise_n_per_mm == pytest.approx(free.noise_n_per_mm, rel=0.15)
    assert res.noise_n_per_mm == pytest.approx(NOISE, rel=0.15)
    assert res.background_n_per_mm == pytest.approx(free.background_n_per_mm, rel=0.03)
    # the whole map's median (inclusions included) is lifted above the tissue's
    assert np.nanmedian(m.stiffness) > 1.02 * free.background_n_per_mm
    sc = maps.score(res, truth(crowded))
    assert sc["recall"] == 1.0 and sc["precision"] == 1.0, sc


def test_touching_balls_are_split():
    pair = [Inclusion((15, 15), 7.0, 1.0), Inclusion((23, 15), 7.0, 1.0)]    # 1 mm apart, edge to edge
    smp, m = samples(pair, seed=5, size=(38.0, 30.0, 15.0))
    res = maps.detect_inclusions(m, samples=smp)
    sc = maps.score(res, truth(pair))
    assert sc["recall"] == 1.0 and sc["precision"] == 1.0, sc
    assert all(abs(mt["diameter_error_mm"]) < 1.0 for mt in sc["matches"])


def test_nothing_on_plain_silicone_and_spikes_are_no_inclusions():
    smp, m = samples([], seed=9, spikes=12, spike_amplitude=2.0)
    res = maps.detect_inclusions(m, samples=smp)
    assert len(res) == 0
    assert all(c.snr < res.params.threshold_sigma or not c.reason.startswith("below threshold_sigma") for c in res.candidates)


def test_a_lower_threshold_admits_more():
    deep = [Inclusion((20, 15), 4.0, 3.0)]
    smp, m = samples(deep, seed=21)
    hi = maps.detect_inclusions(m, samples=smp, threshold_sigma=50)
    lo = maps.detect_inclusions(m, samples=smp, threshold_sigma=3, candidate_sigma=3)
    assert len(hi) == 0 and any(c.reason.startswith("below threshold_sigma: SNR ") for c in hi.candidates)
    assert len(lo) >= 1 and lo.params.threshold_sigma == 3


def test_bad_parameters_name_themselves():
    m = samples([], seed=1)[1]
    with pytest.raises(ValueError, match="threshold_sigma"):
        maps.DetectParams(threshold_sigma=-1)
    with pytest.raises(TypeError, match="no_such"):
        maps.detect_inclusions(m, no_such=1)
    with pytest.raises(ValueError, match="samples"):
        maps.detect_inclusions(m, samples=([0, 1], [0, 1], [1.0, 2.0]))


def test_bump_model_inverts():
    """fit(simulate(d, z)) recovers d and z within the stated errors."""
    model = BumpModel.stored()
    X, Y = np.meshgrid(np.arange(30.0), np.arange(30.0))
    x, y = X.ravel(), Y.ravel()
    rng = np.random.default_rng(7)
    for d, z in [(4.0, 1.0), (8.0, 2.0), (12.0, 0.7)]:
        bg = np.full(x.shape, 0.21)
        k = bg * (1 + model.excess(x, y, [[15.3, 14.6, d, z]])) + rng.normal(0, NOISE, x.shape)
        fit = fit_balls(model, x, y, k, bg, NOISE, [[15.0, 15.0, d * 0.8, z * 1.3]])
        (fx, fy, fd, fz), s = fit.params[0], fit.std[0]
        assert fit.ok
        assert abs(fd - d) <= 3 * s[2] and abs(fz - z) <= 3 * s[3]
        assert abs(fx - 15.3) < 0.3 and abs(fy - 14.6) < 0.3


def test_the_sample_thickness_sizes_a_large_ball():
    """A 13 mm ball 1 mm deep, in a 14 mm and in a 25 mm strip: at its rim the layer is
    7.5 mm, a step out of the thin strip's background smaller than out of the thick
    one's. With the strip's own thickness the detector sizes the ball; with the other
    one it misreads it, the way a model fitted on 20 mm strips read 13 mm balls in 15 mm
    strips 1 mm small."""
    ball = [Inclusion((20.0, 15.0), 13.0, 1.0)]
    for T, other in ((14.0, 25.0), (25.0, 14.0)):
        (x, y, k), m = samples(ball, seed=41, size=(40.0, 30.0, T), spikes=0)
        err = {}
        for assumed in (T, other):
            res = maps.detect_inclusions(m, maps.DetectParams(layer_mm=assumed), samples=(x, y, k))
            assert len(res) == 1 and res.params.layer_mm == assumed
            err[assumed] = res[0].diameter_mm - 13.0
        assert abs(err[T]) <= 0.4, (T, err)
        assert abs(err[other]) >= abs(err[T]) + 0.3, (T, err)


def test_a_bump_model_thickness_must_be_positive_and_the_law_vanishes_far_from_any_ball():
    model = BumpModel.stored()
    with pytest.raises(ValueError, match="layer_mm"):
        model.with_layer(0.0)
    with pytest.raises(ValueError, match="layer_mm"):
        maps.DetectParams(layer_mm=-1.0)
    far = model.excess(np.array([50.0]), np.array([0.0]), [[0.0, 0.0, 6.0, 1.0]])
    assert far[0] == pytest.approx(0.0, abs=1e-12)
    # a half-space (no support) is the limit of ever thicker samples
    half = model.with_layer(np.inf).excess(np.array([0.0]), np.array([0.0]), [[0.0, 0.0, 6.0, 1.0]])
    thick = model.with_layer(1e6).excess(np.array([0.0]), np.array([0.0]), [[0.0, 0.0, 6.0, 1.0]])
    assert half[0] == pytest.approx(thick[0], rel=1e-5)


def test_stored_bump_table_agrees_with_a_quick_refit():
    """Refit the coefficients on two phantoms (noise-free layer model, known balls) and
    compare the bump the two tables predict."""
    from maps.bump import calibrate
    scans = []
    for seed, incs in [(31, [Inclusion((10, 10), 5.0, 0.6), Inclusion((26, 12), 10.0, 1.5), Inclusion((15, 24), 7.0, 2.5)]),
                       (32, [Inclusion((10, 12), 12.0, 1.0), Inclusion((27, 10), 4.0, 1.2), Inclusion((28, 23), 8.0, 3.0)])]:
        (x, y, k), _ = samples(incs, seed=seed, spikes=0)
        bg = Phantom(size_mm=(40.0, 30.0, 15.0), inclusions=(), seed=seed, spikes=0).stiffness(x, y)
        scans.append(dict(x=x, y=y, k=k, background=bg, sigma=NOISE, layer_mm=15.0,
                          balls=[[*i.center_mm, i.diameter_mm, i.depth_mm] for i in incs]))
    refit, stored = calibrate(scans), BumpModel.stored().with_layer(15.0)
    r = np.array([0.0, 1.0, 2.0])
    for d, z in [(6.0, 1.0), (10.0, 2.0)]:
        a = refit.excess(r, 0 * r, [[0, 0, d, z]])
        b = stored.excess(r, 0 * r, [[0, 0, d, z]])
        np.testing.assert_allclose(a, b, rtol=0.15)


def test_score_names_misses_and_false_detections_and_precision_na():
    from maps.detect import Inclusion as Det
    t = [dict(center_mm=[10, 10], diameter_mm=6.0, depth_mm=1.0), dict(center_mm=[30, 10], diameter_mm=6.0, depth_mm=2.0)]
    found = [Det((10.3, 10.0), 5.5, 1.0, 4.0, 20.0), Det((50, 10), 3.0, 1.0, 4.0, 7.0)]
    sc = maps.score(found, t)
    assert sc["recall"] == 0.5 and sc["precision"] == 0.5
    assert sc["missed"] == [{"truth": 1, "center_mm": [30, 10], "diameter_mm": 6.0, "depth_mm": 2.0}]
    assert sc["false"] == [{"detection": 1, "center_mm": [50.0, 10.0], "diameter_mm": 3.0}]
    assert sc["mean_abs_diameter_error_mm"] == pytest.approx(0.5)
    none = maps.score([], t)
    assert none["precision"] is None and none["recall"] == 0.0 and len(none["missed"]) == 2


def test_background_noise_unmoved_by_a_third_of_the_field_over_balls():
    crowded = [Inclusion((8, 8), 9.5, 0.5), Inclusion((20, 8), 10.0, 0.5), Inclusion((32, 9), 9.0, 0.6),
               Inclusion((9, 21), 10.0, 0.5), Inclusion((22, 21), 9.0, 0.5), Inclusion((33, 22), 8.0, 0.7)]
    smp_free, m_free = samples([], seed=11)
    smp, m = samples(crowded, seed=11)
    free = maps.detect_inclusions(m_free, samples=smp_free)
    res = maps.detect_inclusions(m, samples=smp)
    assert res.noise_n_per_mm == pytest.approx(free.noise_n_per_mm, rel=0.15)
    assert res.noise_n_per_mm == pytest.approx(NOISE, rel=0.15)
    assert res.background_n_per_mm == pytest.approx(free.background_n_per_mm, rel=0.05)


# -- palpation detect on a scan file ---------------------------------------------------

def test_detect_json_keys_and_stored_parameters(scanned, tmp_path):
    f = tmp_path / "a.h5"
    f.write_bytes(scanned.read_bytes())
    d = json.loads(cli("detect", f, "--json", "--candidates", "--store").stdout)
    assert {"background_n_per_mm", "noise_n_per_mm", "inclusions", "parameters", "candidates", "score"} <= set(d)
    (inc,) = d["inclusions"]
    assert {"center_mm", "diameter_mm", "peak_n_per_mm", "contrast", "area_mm2", "snr", "diameter_std_mm",
            "depth_mm", "depth_std_mm"} <= set(inc)
    assert abs(inc["diameter_mm"] - 8.0) <= 3 * inc["diameter_std_mm"]
    assert d["score"]["recall"] == 1.0 and d["score"]["missed"] == [] and d["score"]["false"] == []
    with h5py.File(f, "r") as h:
        g = h["entry/inclusions"]
        assert g["parameters/threshold_sigma"][()] == d["parameters"]["threshold_sigma"]
        assert g["depth_mm"].shape == (1,) and g["depth_mm"].attrs["units"] == "mm"


def test_threshold_flag_retunes_without_rescanning(scanned, tmp_path):
    f = tmp_path / "b.h5"
    f.write_bytes(scanned.read_bytes())
    rows = maps.read_samples(f).stiffness.copy()
    d = json.loads(cli("detect", f, "--json", "--threshold-sigma", "1000", "--store").stdout)
    assert d["inclusions"] == [] and d["parameters"]["threshold_sigma"] == 1000
    assert d["score"]["precision"] is None and d["score"]["recall"] == 0.0
    assert len(d["score"]["missed"]) == 1
    np.testing.assert_array_equal(maps.read_samples(f).stiffness, rows)    # no rescan, samples untouched
    with h5py.File(f, "r") as h:                                            # stored with the detections
        assert h["entry/inclusions/parameters/threshold_sigma"][()] == 1000
        assert h["entry/inclusions/center_mm"].shape == (0, 2)
    assert maps.load(f).inclusions == []
    text = cli("detect", f, "--threshold-sigma", "1000", "--candidates").stdout
    assert "No inclusions detected." in text and "precision n/a" in text and "missed: the 8 mm ball" in text
    assert "below threshold_sigma" in text
    again = json.loads(cli("detect", f, "--json").stdout)                  # the file's own [detect] again
    assert len(again["inclusions"]) == 1


def test_detect_config_and_flag_errors_are_one_line(scanned, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[detect]\nthreshold_sigma = -1\n")
    assert "threshold_sigma" in one_line_error(cli("detect", scanned, "--config", bad))
    assert "--threshold-sigma must be a positive" in one_line_error(cli("detect", scanned, "--threshold-sigma", "0"))
    assert "--min-diameter-mm must be" in one_line_error(cli("detect", scanned, "--min-diameter-mm", "-2"))
    assert "invalid float value" in one_line_error(cli("detect", scanned, "--threshold-sigma", "abc"))
    never = tmp_path / "never.toml"
    never.write_text("[detect]\nmin_diameter_mm = 20.0\n")
    assert ("[detect] min_diameter_mm (20) must be below max_diameter_mm (16), or nothing can ever be detected"
            in one_line_error(cli("detect", scanned, "--config", never)))
    assert ("min_diameter_mm (20) must be below max_diameter_mm (16), or nothing can ever be detected"
            in one_line_error(cli("detect", scanned, "--min-diameter-mm", "20")))
    good = tmp_path / "good.toml"
    good.write_text("[detect]\nmin_diameter_mm = 15.0\n")
    d = json.loads(cli("detect", scanned, "--json", "--config", good).stdout)
    assert d["inclusions"] == [] and d["parameters"]["min_diameter_mm"] == 15.0


def test_a_ball_on_a_wide_field_is_fitted_where_its_peak_is():
    # a 74 x 30 mm field scanned on the simulated rig (its samples stored, see
    # tests/data/README.md): the ball's watershed segment spreads over the silicone's own
    # structure, whose excess pulled a whole-segment centroid (the fit's start) off the
    # ball (5 mm on the scan that found it, 0.64 mm on these samples), and the ball was
    # missed or misplaced; the fit starts within the template's radius of the peak now
    from pathlib import Path

    from palpation import config
    d = np.load(Path(__file__).parent / "data" / "wide_field_seed3102.npz")
    params = config.defaults().updated(detect={"min_diameter_mm": 4.5}).detect.params()
    m = maps.build_map(d["x"], d["y"], d["stiffness"], spacing_mm=0.1, step_mm=1.0)
    found = maps.detect_inclusions(m, params, samples=(d["x"], d["y"], d["stiffness"]))
    sc = maps.score(found, truth([Inclusion((43.01, 14.75), 6.7, 1.23)]))
    assert sc["recall"] == 1.0 and sc["precision"] == 1.0, sc
    assert sc["matches"][0]["center_error_mm"] < 0.3


def test_a_fit_out_of_evaluations_goes_on_from_where_it_stopped(monkeypatch):
    """A fit that stops at its evaluation limit (least_squares status 0) is continued
    from its last iterate, not reported as failed."""
    import scipy.optimize
    model = BumpModel.stored()
    X, Y = np.meshgrid(np.arange(30.0), np.arange(30.0))
    x, y = X.ravel(), Y.ravel()
    bg = np.full(x.shape, 0.21)
    k = bg * (1 + model.excess(x, y, [[15.3, 14.6, 8.0, 1.0]])) + np.random.default_rng(8).normal(0, NOISE, x.shape)
    real, starts = scipy.optimize.least_squares, []

    def few(fun, x0, **kw):   # the first solve is starved of evaluations, as a hard joint fit is
        starts.append(np.array(x0))
        return real(fun, x0, **{**kw, "max_nfev": 3 if len(starts) == 1 else kw["max_nfev"]})
    monkeypatch.setattr(scipy.optimize, "least_squares", few)
    fit = fit_balls(model, x, y, k, bg, NOISE, [[14.0, 16.0, 6.0, 1.5]])
    assert len(starts) == 2 and not np.allclose(starts[1], starts[0])   # continued, from elsewhere
    assert fit.ok
    assert abs(fit.params[0, 0] - 15.3) < 0.3 and abs(fit.params[0, 2] - 8.0) <= 3 * fit.std[0, 2]


def test_a_trend_of_mostly_equal_values_is_not_clipped_to_nothing():
    """Five equal stiffnesses and one ball (a flat stretch of a partial map): their robust
    sigma is 0, which would clip every point off the fit and leave a zero trend (a
    detect on a running scan divided by it)."""
    from maps.background import Trend
    x = np.arange(6.0)
    y = np.zeros(6)
    k = np.array([0.2, 0.2, 0.2, 0.2, 0.2, 1.0])
    t = Trend.fit(x, y, k, (0, 0), (0.0, 5.0, -1.0, 1.0))
    level = float(t(np.array([2.0]), np.array([0.0]))[0])
    assert 0.2 <= level <= k.mean() + 1e-9


def test_inside_share_of_a_disc_in_the_scan():
    box = (0.0, 40.0, 0.0, 30.0)
    assert maps.ballfit.inside_share(20.0, 15.0, 8.0, box) == 1.0
    assert maps.ballfit.inside_share(0.0, 15.0, 8.0, box) == pytest.approx(0.5, abs=0.02)
    assert maps.ballfit.inside_share(0.0, 0.0, 8.0, box) == pytest.approx(0.25, abs=0.02)
    assert maps.ballfit.inside_share(-5.0, 15.0, 8.0, box) == 0.0


@pytest.mark.parametrize("corner, reported", [(3.6, False), (2.0, True)])
def test_a_ball_mostly_beyond_the_scans_corner_is_a_candidate_not_an_inclusion(corner, reported):
    """A 10 mm ball centred 0.6 mm beyond both edges of the scan's corner (18 % of its disc
    scanned) is fitted where it is, but only listed as a candidate: a fit that far into a
    corner is what the background's corner gives on plain silicone. Scanned from 1 mm
    before its centre on (38 % of its disc), it is an inclusion."""
    ph = Phantom(size_mm=(40.0, 30.0, 15.0), inclusions=(Inclusion((3.0, 3.0), 10.0, 1.0),), seed=5, spikes=0)
    X, Y = np.meshgrid(np.arange(corner, 40.0 + 1e-9), np.arange(corner, 30.0 + 1e-9))
    x, y = X.ravel(), Y.ravel()
    k = ph.stiffness(x, y) + np.random.default_rng([5, 1]).normal(0, NOISE, x.shape)
    res = maps.detect_inclusions(maps.build_map(x, y, k), samples=(x, y, k))
    near = [c for c in res.candidates if np.hypot(c.center_mm[0] - 3, c.center_mm[1] - 3) < 1.0]
    if reported:
        assert len(res) == 1 and np.hypot(res[0].center_mm[0] - 3, res[0].center_mm[1] - 3) < 0.5
    else:
        assert len(res) == 0 and len(near) == 1 and "corner" in near[0].reason


@pytest.mark.parametrize("seed", [41, 43])
def test_balls_whose_tops_have_no_samples_are_one_ball_each_not_rings_of_small_ones(seed):
    """The paper's strip with the samples over each ball's top taken away (holes of 1.5-3 mm
    radius, as a modulus map has where no Hertz contact explains the ramps over a shallow
    ball): the peaks on each ring are one ball's rim, fitted as that ball, with no ring of
    small detections around it (the detector before found 9 and 10 balls here)."""
    from stage.sim.phantom import PAPER_INCLUSIONS
    (x, y, k), _ = samples(PAPER_INCLUSIONS, seed=seed, size=(62.0, 20.0, 15.0), spikes=0)
    keep = np.ones(len(x), bool)
    for i in PAPER_INCLUSIONS:
        keep &= np.hypot(x - i.center_mm[0], y - i.center_mm[1]) > 3.0 * i.diameter_mm / 12.69
    x, y, k = x[keep], y[keep], k[keep]
    res = maps.detect_inclusions(maps.build_map(x, y, k), samples=(x, y, k))
    sc = maps.score(res, truth(PAPER_INCLUSIONS))
    assert len(res) == 3 and sc["recall"] == 1.0, res
    for mt in sc["matches"]:
        inc, t = res[mt["detection"]], PAPER_INCLUSIONS[mt["truth"]]
        assert abs(inc.diameter_mm - t.diameter_mm) < 3 * inc.diameter_std_mm, (inc, t)


def test_a_cluster_of_hundreds_of_touching_balls_is_fitted_in_parts():
    """A crowded field's one cluster of 225 markers (a 15 x 15 grid) is split across its
    longer spread until each part can be fitted jointly; a cluster the size of the
    benchmark's crowded fields is fitted whole, as before."""
    from maps.ballfit import MAX_JOINT_BALLS, split_cluster
    kept = [(10 * r, 10 * c) for r in range(15) for c in range(15)]
    parts = split_cluster(list(range(len(kept))), kept)
    assert sorted(i for p in parts for i in p) == list(range(225))
    assert all(0 < len(p) <= MAX_JOINT_BALLS for p in parts) and len(parts) == 16
    for p in parts:   # each part a compact patch of the grid, not a scatter over it
        rows, cols = zip(*(kept[i] for i in p))
        assert max(rows) - min(rows) <= 40 and max(cols) - min(cols) <= 40
    assert split_cluster(list(range(MAX_JOINT_BALLS)), kept) == [list(range(MAX_JOINT_BALLS))]

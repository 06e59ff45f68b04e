"""The probing procedure and the engine on the simulated rig: force sensing at a fixed
configuration, the force-depth fit, surface prediction, surface search on a tilted and
bowed sample, contact and no contact, the force limit at every reading, failures inside
a point, honest outcomes, and pricing by the same procedure."""
import os

import numpy as np
import pytest

import estimator as est
import maps
from maps import scanfile
from maps.forcedepth import bin_force_depth, fit_force_depth
from palpation import config, pricing, run
from palpation.errors import RunFailed
from palpation.procedure import ForceSensor, ProbeSettings, SurfacePredictor
from tests.helpers import cli, one_line_error, small_config

QUIET = open(os.devnull, "w")


def job(tmp_path, extra="", name="job.toml"):
    return config.load(small_config(tmp_path, extra=extra, name=name))


def scan(cfg, path, **kw):
    return run.run_scan(cfg, path, save_picture=False, progress_stream=QUIET, **kw)


def true_stiffness(cfg, s):
    from palpation.factory import build_phantom
    return build_phantom(cfg).stiffness(s.x, s.y)


def test_force_sensor_is_the_estimator_at_its_configuration(rng):
    params = est.RobotParams.paper()
    psi = np.radians([60.0, 20.0])
    prior = est.ContactPrior.point_contact([-1, 0, 0], [0, 1, 0])
    fs = ForceSensor(psi, params, prior)
    tau = rng.normal(0, 2, (50, 3))
    free = rng.normal(0, 2, (50, 3))
    np.testing.assert_allclose(fs.wrench(tau, free), est.sense_wrench(psi, tau, params, prior, tau_free=free),
                               rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fs.wrench(tau), est.sense_wrench(psi, tau, params, prior), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fs.normal_force(tau, free), est.normal_force(psi, tau, params, prior, tau_free=free),
                               rtol=1e-10, atol=1e-12)


def test_force_depth_fit_slope_zero_and_residual(rng):
    d = np.linspace(0.0, 0.5, 6)
    fit = fit_force_depth(d, 0.3 * (d + 0.07))          # F = k (d - d0), d0 = -0.07
    assert fit.stiffness == pytest.approx(0.3) and fit.zero_depth_mm == pytest.approx(-0.07)
    assert fit.rms_n == pytest.approx(0.0, abs=1e-15) and fit.points == 6
    # a shift of every depth moves the zero, never the slope (the contact-threshold offset)
    shifted = fit_force_depth(d + 0.1, 0.3 * (d + 0.07))
    assert shifted.stiffness == pytest.approx(0.3) and shifted.zero_depth_mm == pytest.approx(0.03)
    noisy = fit_force_depth(d, 0.3 * d + rng.normal(0, 0.002, d.shape))
    assert noisy.rms_n == pytest.approx(0.002, rel=0.8) and noisy.stiffness == pytest.approx(0.3, rel=0.05)
    # non-finite points are skipped; one point, or one depth, is no line
    assert fit_force_depth([0.1, np.nan, 0.3], [1.0, 2.0, 3.0]).stiffness == pytest.approx(10.0)
    assert np.isnan(fit_force_depth([0.1], [1.0]).stiffness)
    assert np.isnan(fit_force_depth([0.2, 0.2], [1.0, 2.0]).stiffness)
    with pytest.raises(ValueError, match="same length"):
        fit_force_depth([0, 1], [1])


def test_bin_force_depth_means_per_interval():
    d = np.array([0.01, 0.04, 0.12, 0.13, 0.5, 0.6, -0.1])
    f = np.array([1.0, 3.0, 5.0, 7.0, 9.0, 100.0, 100.0])
    depths, forces = bin_force_depth(d, f, 0.5, 5)
    np.testing.assert_allclose(depths[[0, 1, 4]], [0.025, 0.125, 0.5])
    np.testing.assert_allclose(forces[[0, 1, 4]], [2.0, 6.0, 9.0])     # beyond the range: left out
    assert np.isnan(depths[2]) and np.isnan(forces[3])


def _settings(**kw):
    base = dict(surface="search", surface_z_mm=10.0, safe_z_mm=2.0, depth_mm=0.5, depth_steps=5, readings=10,
                settle_s=0.2, max_force_n=2.0, contact_force_n=0.02, search_range_mm=2.0, approach_margin_mm=0.1,
                feed_mm_min=600.0, approach_feed_mm_min=150.0, baseline="each")
    base.update(kw)
    return ProbeSettings(**base)


def test_surface_predictor_plane_margin_and_fallback(rng):
    p = SurfacePredictor(1.0, _settings())
    assert p.predict(5, 5) == (10.0, 2.0)                     # nothing probed: the config, the whole range
    plane = lambda x, y: 9.5 + 0.017 * x - 0.01 * y          # a 1 degree tilt
    for x in range(3, 8):
        p.add(x, 4.0, plane(x, 4.0))
    p.add(3, 5.0, plane(3, 5.0))
    z, margin = p.predict(4.0, 5.0)
    assert z == pytest.approx(plane(4.0, 5.0), abs=1e-12) and margin == pytest.approx(0.1)
    noisy = SurfacePredictor(1.0, _settings())
    for x in range(3, 8):
        for y in (3.0, 4.0):
            noisy.add(x, y, plane(x, y) + rng.normal(0, 0.01))
    z, margin = noisy.predict(5.0, 5.0)
    assert abs(z - plane(5.0, 5.0)) < 0.05 and 0.1 < margin < 0.2   # the scatter widens the margin
    far = SurfacePredictor(1.0, _settings())
    far.add(0, 0, 9.0)
    assert far.predict(10, 10) == (10.0, 2.0)                 # no neighbour within two steps


TILTED = """
[scan]
x_mm = [2.0, 58.0]
y_mm = [4.0, 16.0]
step_mm = 2.0

[sim.phantom]
size_mm = [62.0, 20.0, 15.0]
surface_tilt_deg = [1.0, -0.6]
surface_bow_mm = 0.2
"""


def test_surface_search_on_a_tilted_bowed_sample_measures_stiffness_and_height(tmp_path):
    cfg = job(tmp_path, TILTED)
    res = scan(cfg, tmp_path / "search.h5")
    s = maps.read_samples(res.path)
    assert s.usable.all()
    err = np.abs(s.stiffness / true_stiffness(cfg, s) - 1)
    assert np.median(err) <= 0.05
    from palpation.factory import build_rig
    z_true = build_rig(cfg).surface_z_at(s.x, s.y)
    assert np.median(np.abs(s.surface_z - z_true)) <= 0.05
    # the stored force-depth points reproduce the stored stiffness (one fit for both)
    i = len(s.x) // 2
    assert fit_force_depth(s.depths[i], s.forces[i]).stiffness == pytest.approx(s.stiffness[i], rel=1e-12)
    assert s.depths.shape == (len(s.x), cfg.probe.depth_steps)
    # the height map is stored beside the stiffness map
    import h5py
    with h5py.File(res.path, "r") as f:
        g = f["entry/surface"]
        assert g.attrs["NX_class"] == "NXdata" and g.attrs["signal"] == "surface_z"
        assert g["surface_z"].attrs["units"] == "mm"
        zmap = g["surface_z"][...]
    assert np.nanmax(zmap) - np.nanmin(zmap) > 0.8               # the 1 degree tilt over 56 mm


def test_a_hertzian_sample_gives_its_modulus_and_contact_point_and_a_linear_one_its_old_stiffness(tmp_path):
    """The same tilted strip with a spherical tip (Hertz, 100 kPa with its nonuniformity)
    and with the flat punch: the Hertz fit gives the modulus and where contact began;
    on the linear sample the line fits better than Hertz and the stiffness is the
    threshold contact's, over depth_mm, as it always was."""
    from palpation.factory import build_rig
    cfg = job(tmp_path, TILTED + 'contact = "hertz"\n')
    s = maps.read_samples(scan(cfg, tmp_path / "hertz.h5").path)
    rig = build_rig(cfg)
    has = s.usable & np.isfinite(s.modulus)
    assert has.mean() >= 0.8
    e_true = rig.phantom.modulus(s.x, s.y) * 1000.0
    assert np.median(np.abs(s.modulus[has] / e_true[has] - 1)) <= 0.05
    z_true = rig.surface_z_at(s.x, s.y)
    assert np.median(np.abs(s.contact_z[has] - z_true[has])) <= 0.05
    # the threshold's contact comes late on a curve that starts flat: the fitted one is earlier
    assert np.median(s.stiffness_span[has]) > cfg.probe.depth_mm + 0.1
    m = maps.load(tmp_path / "hertz.h5")
    assert np.nanmedian(m.metadata["modulus"]) == pytest.approx(100.0, rel=0.08)
    lin = job(tmp_path, TILTED, name="lin.toml")
    s = maps.read_samples(scan(lin, tmp_path / "lin.h5").path)
    # (on a noisy ramp Hertz may still win by chance: rarely, and those are the ramps that
    # start at a fitted contact, not the threshold's)
    line = s.stiffness_span[s.usable] == lin.probe.depth_mm
    assert line.mean() >= 0.98
    np.testing.assert_array_equal(np.isfinite(s.modulus[s.usable]) | line, True)


def test_fixed_surface_on_the_same_sample_is_wrong_by_the_tilt(tmp_path):
    cfg = job(tmp_path, TILTED + '\n[probe]\nsurface = "fixed"\n')
    s = maps.read_samples(scan(cfg, tmp_path / "fixed.h5").path)
    err = np.abs(s.stiffness / true_stiffness(cfg, s) - 1)
    assert np.nanmax(err[s.usable]) > 0.5 and np.nanmedian(err[s.usable]) > 0.15
    assert np.isnan(s.surface_z).all()


def test_off_the_sample_is_no_contact_and_the_scan_goes_on(tmp_path):
    # the strip ends at X = 24; the region goes 6 mm past it
    cfg = job(tmp_path, "[scan]\nx_mm = [14.0, 30.0]\ny_mm = [4.0, 8.0]\n")
    res = scan(cfg, tmp_path / "edge.h5")
    s = maps.read_samples(res.path)
    off = s.x > 24.5
    assert ((s.flags[off] & scanfile.NO_CONTACT) != 0).all() and not s.usable[off].any()
    assert s.usable[s.x < 23.5].all()
    assert np.isnan(s.stiffness[off]).all()


def test_noise_alone_is_no_contact_in_fixed_mode(tmp_path):
    cfg = job(tmp_path, '[scan]\nx_mm = [18.0, 26.0]\ny_mm = [4.0, 8.0]\n[probe]\nsurface = "fixed"\n')
    s = maps.read_samples(scan(cfg, tmp_path / "fixed_edge.h5").path)
    off = s.x > 24.5
    assert ((s.flags[off] & scanfile.NO_CONTACT) != 0).all()
    assert np.all(np.abs(s.normal_force[off]) < 0.02)    # the force there is noise


def test_a_scan_that_touches_nothing_fails_naming_the_cause(tmp_path):
    cfg = small_config(tmp_path, extra="[sim.phantom]\nsurface_offset_mm = 5.0\n")
    line = one_line_error(cli("scan", cfg, "-o", tmp_path / "none.h5", "--no-plot"), code=1)
    assert "no point is usable" in line and "surface_z_mm = 10" in line and "search_range_mm = 2 mm" in line
    assert maps.read_meta(tmp_path / "none.h5")["status"] == "complete"


def test_a_higher_surface_than_told_is_found_by_the_descent(tmp_path):
    cfg = job(tmp_path, "[scan]\nx_mm = [6.0, 10.0]\ny_mm = [6.0, 8.0]\n[sim.phantom]\nsurface_offset_mm = -1.5\n")
    s = maps.read_samples(scan(cfg, tmp_path / "high.h5").path)
    assert s.usable.all()
    assert np.median(np.abs(s.surface_z - 8.5)) < 0.03 and np.max(np.abs(s.surface_z - 8.5)) < 0.1
    assert np.median(np.abs(s.stiffness / true_stiffness(cfg, s) - 1)) < 0.05


def test_force_limit_in_the_fixed_descent_stops_before_pressing_on(tmp_path):
    # the surface is 1.5 mm nearer than told: the fixed descent would press 2 mm into a ball
    cfg = job(tmp_path, '[scan]\nx_mm = [12.0, 13.0]\ny_mm = [9.0, 10.0]\n[probe]\nsurface = "fixed"\nmax_force_n = 0.5\n'
                        "[sim.phantom]\nsurface_offset_mm = -1.5\n")
    with pytest.raises(RunFailed, match="exceeded probe.max_force_n = 0.5 N during the descent"):
        scan(cfg, tmp_path / "limit.h5")
    s = maps.read_samples(tmp_path / "limit.h5")
    assert s.flags[0] & scanfile.FORCE_LIMIT
    # stopped once the force extrapolated over the stage's reach (its deceleration) passed
    # the limit, two readings in a row (0.1 mm each at the descent's feed): at rest it is
    # within a reading's rise of the limit, not the two readings and the deceleration past it
    k = true_stiffness(cfg, s)[0]
    assert 0.5 - k * 2 * 0.1 < s.normal_force[0] < 0.5 + k * 0.1 + 0.02


@pytest.mark.parametrize("policy", ["stop", "skip"])
def test_force_limit_policy(tmp_path, policy):
    extra = f'[scan]\nx_mm = [8.0, 16.0]\ny_mm = [9.0, 10.0]\n[probe]\nmax_force_n = 0.5\non_force_limit = "{policy}"\n'
    cfg = job(tmp_path, extra)
    out = tmp_path / f"{policy}.h5"
    if policy == "stop":
        with pytest.raises(RunFailed, match="exceeded probe.max_force_n = 0.5 N during the indentation at point"):
            scan(cfg, out)
        s = maps.read_samples(out)
        assert 0 < s.done.sum() < len(s.x) and ((s.flags & scanfile.FORCE_LIMIT) != 0).sum() == 1
        assert maps.read_meta(out)["status"].startswith("interrupted: normal force")
        # resumable, and "skip" is allowed on resume to get past the stiff point
        skip = job(tmp_path, extra.replace('"stop"', '"skip"'), name="skip.toml")
        scan(skip, out, resume=True)
    else:
        scan(cfg, out)
    s = maps.read_samples(out)
    limited = (s.flags & scanfile.FORCE_LIMIT) != 0
    assert s.done.all() and limited.sum() >= 3 and not s.usable[limited].any()
    assert (np.abs(s.x[limited] - 12.0) <= 3.2).all()            # over the ball only


@pytest.fixture
def devices(monkeypatch):
    """The (stage, load cells, rig) the next run_scan opens, under "all"."""
    seen = {}
    real_open = run.open_devices

    def spy(c):
        seen["all"] = real_open(c)
        return seen["all"]
    monkeypatch.setattr(run, "open_devices", spy)
    return seen


def test_an_exception_inside_a_point_stops_retracts_and_marks_the_file(tmp_path, monkeypatch, devices):
    cfg = job(tmp_path, "[scan]\nx_mm = [4.0, 8.0]\ny_mm = [4.0, 6.0]\n")
    monkeypatch.setattr(run, "predicted_per_point", lambda cfg, motion: None)   # pricing runs the sensor too
    calls = {"n": 0}
    real = ForceSensor.wrench

    def flaky(self, tau, tau_free=None):
        calls["n"] += 1
        if calls["n"] == 4:
            raise ZeroDivisionError("injected")
        return real(self, tau, tau_free)
    monkeypatch.setattr(ForceSensor, "wrench", flaky)
    with pytest.raises(ZeroDivisionError):
        scan(cfg, tmp_path / "bug.h5")
    stage, _, rig = devices["all"]
    assert stage.stopped                                      # feed hold and reset
    assert rig.position[2] == pytest.approx(8.0, abs=0.05)    # the probe raised to travel height
    meta = maps.read_meta(tmp_path / "bug.h5")
    assert meta["status"].startswith("interrupted: internal error: ZeroDivisionError: injected")
    assert maps.read_samples(tmp_path / "bug.h5").done.sum() == 3   # the finished points are kept


def test_dry_run_prices_the_same_procedure_the_scan_runs(tmp_path, devices):
    cfg = job(tmp_path, TILTED + "[scan]\ny_mm = [4.0, 14.0]\n")
    d = pricing.dry_run(cfg)
    assert d["exact"] and d["points"] == 29 * 6
    scan(cfg, tmp_path / "priced.h5")
    stage, loadcells, _ = devices["all"]
    assert d["predicted_duration_s"] == pytest.approx(stage.elapsed_s + loadcells.elapsed_s, rel=1e-9)
    assert d["path_length_mm"] == pytest.approx(stage.path_mm, rel=1e-9)


def test_dry_run_of_a_long_plan_extrapolates_from_its_first_points(tmp_path):
    cfg = job(tmp_path, "[scan]\nx_mm = [0.0, 20.0]\ny_mm = [0.0, 15.0]\n[sim.phantom]\nsize_mm = [24.0, 18.0, 15.0]\n")
    full = pricing.price(cfg, points=10_000)
    part = pricing.price(cfg, points=120)
    assert full.exact and not part.exact
    assert part.duration_s == pytest.approx(full.duration_s, rel=0.03)
    assert part.path_length_mm == pytest.approx(full.path_length_mm, rel=0.03)


@pytest.mark.parametrize("offset", [-10.0, -5.0])
def test_a_sample_nearer_than_the_travel_height_stops_the_scan(tmp_path, offset):
    """The probe would travel inside the sample: its 'free-space' baseline is no such
    thing, and the scan stops at once, whatever on_force_limit says."""
    cfg = small_config(tmp_path, extra=f'[sim.phantom]\nsurface_offset_mm = {offset}\n[probe]\non_force_limit = "skip"\n')
    line = one_line_error(cli("scan", cfg, "-o", tmp_path / "near.h5", "--no-plot"), code=1)
    assert ("free-space reading at travel height already shows" in line or "the sample stands higher" in line) and \
        "surface_z_mm" in line
    assert maps.read_samples(tmp_path / "near.h5").done.sum() <= 1


def test_a_tilted_sample_near_the_z_limit_is_searched_within_it(tmp_path):
    extra = ("[stage]\nlimits_mm = [[-5.0, 100.0], [-5.0, 100.0], [-20.0, 13.0]]\n[scan]\nx_mm = [2.0, 60.0]\n"
             "y_mm = [2.0, 4.0]\nstep_mm = 2.0\n[sim.phantom]\nsize_mm = [62.0, 20.0, 15.0]\nsurface_tilt_deg = [0.0, -3.0]\n")
    cfg = small_config(tmp_path, extra=extra)
    assert cli("scan", cfg, "--dry-run").returncode == 0
    r = cli("scan", cfg, "-o", tmp_path / "tilt.h5", "--no-plot")
    assert r.returncode == 0, r.stderr
    s = maps.read_samples(tmp_path / "tilt.h5")
    assert s.usable.all() and np.nanmax(s.surface_z) > 11.3          # the far end stands 1.5 mm lower


def test_a_contact_threshold_above_what_the_sample_gives_is_named(tmp_path):
    cfg = small_config(tmp_path, extra="[probe]\ncontact_force_n = 0.6\n")
    line = one_line_error(cli("scan", cfg, "-o", tmp_path / "cf.h5", "--no-plot"), code=1)
    assert "contact_force_n = 0.6 N is too high" in line


@pytest.mark.parametrize("extra, needle", [
    ("[probe]\ndepth_steps = 40\n", "depth_steps = 40 but the ramp takes about 20 readings"),
    ("[probe]\ncontact_force_n = 2.0\n", "contact_force_n = 2 N must be below max_force_n = 2 N"),
    ("[stage]\npoll_s = 1000.0\n", "[stage] poll_s must be >= 0.001 and <= 0.05"),
    ("[probe]\napproach_feed_mm_min = 1e-6\n", "[probe] approach_feed_mm_min must be >= 1 and <= 6000"),
])
def test_settings_that_cannot_work_are_refused_before_anything_moves(tmp_path, extra, needle):
    out = tmp_path / "never.h5"
    assert needle in one_line_error(cli("scan", small_config(tmp_path, extra=extra), "-o", out))
    assert not out.exists()


def test_robust_mean_rejects_a_garbled_reading_and_is_the_mean_otherwise(rng):
    from palpation.procedure import robust_mean
    r = 5.0 + rng.normal(0, 0.02, (10, 3))
    np.testing.assert_array_equal(robust_mean(r), r.mean(axis=0))
    bad = r.copy()
    bad[4, 1] = 50.0                                  # "5.01" read as "50.1"
    np.testing.assert_allclose(robust_mean(bad), np.delete(r, 4, axis=0).mean(axis=0))


def test_a_ramp_with_a_gap_is_unfit():
    from palpation.procedure import _unfit
    s = _settings()
    d = np.concatenate([np.linspace(0, 0.15, 7), np.linspace(0.4, 0.5, 5)])   # silent from 0.15 to 0.4 mm
    depths, forces = bin_force_depth(d, 0.3 * d, 0.5, 5)
    why = _unfit(depths, d, fit_force_depth(depths, forces), 0.02, s)
    assert "gap of 0.250 mm" in why
    full = np.linspace(0, 0.5, 20)
    depths, forces = bin_force_depth(full, 0.3 * full, 0.5, 5)
    assert _unfit(depths, full, fit_force_depth(depths, forces), 0.02, s) == ""
    flat = np.full(20, 0.01)
    depths, forces = bin_force_depth(full, flat, 0.5, 5)
    assert "did not rise" in _unfit(depths, full, fit_force_depth(depths, forces), 0.02, s)


def test_robust_mean_of_a_few_quantised_readings_is_never_nan():
    # three readings one quantum apart: each channel's MAD is 0 and each channel rejects
    # a different reading; seen on the LC3 fake as a NaN baseline reported as contact
    from palpation.procedure import robust_mean
    r = np.array([[1.0, 2.0, 3.0], [1.0, 2.01, 3.01], [1.01, 2.01, 3.0]])
    got = robust_mean(r)
    assert np.all(np.isfinite(got))
    np.testing.assert_array_equal(got, np.median(r, axis=0))


def test_a_baseline_that_is_not_a_number_is_not_read_as_contact():
    from palpation.procedure import PointResult, _touching
    res = _touching(PointResult(), float("nan"), _settings())
    assert res is not None and res.fatal
    assert "no usable free-space reading" in res.note and "touches" not in res.note



def test_the_rise_ahead_is_the_force_slope_over_travel_times_the_reach(rng):
    from palpation.executor import RiseAhead
    k, reach, window = 0.8, 0.21, 0.21          # N/mm; mm
    rise = RiseAhead((None, None, -2.0), window, reach)   # x and y stay where the move starts
    start = np.array([3.0, 4.0, 0.0])
    got = []
    for s in np.arange(0.0, 1.0, 0.01):        # 10 um per reading, a ramp that bends at 0.5 mm
        f = k * s if s < 0.5 else k * 0.5 + 3 * k * (s - 0.5)
        got.append(rise(start + [0.0, 0.0, -s], f + rng.normal(0, 1e-4)))
    got = np.array(got)
    assert np.all(got[:10] == 0.0)              # under half a window of travel: no slope yet
    np.testing.assert_allclose(got[30:45], k * reach, rtol=0.02)
    # the window forgets: a reach of travel after the bend, the slope is the new one alone
    np.testing.assert_allclose(got[75:], 3 * k * reach, rtol=0.02)
    falling = RiseAhead((0.0, 0.0, -1.0), window, reach)
    assert max(falling([0.0, 0.0, -s], 1.0 - s) for s in np.arange(0.0, 0.5, 0.01)) == 0.0   # never negative


def test_a_ramp_with_a_gap_is_probed_once_more(monkeypatch):
    """A gap in a ramp (the line quiet for a moment: a late report on a loaded host) is
    no property of the tissue: the point is probed again, once; a second gap is kept
    flagged unfit."""
    from maps import scanfile
    from palpation import procedure
    from palpation.procedure import GAP, PointResult, probe_search

    def run(outcomes):
        calls = []

        def once(x, y, ctx, after_z=None):
            calls.append(after_z)
            yield from ()          # a generator of no steps, as the procedures are
            return outcomes[len(calls) - 1]()
        monkeypatch.setattr(procedure, "_search_once", once)
        gen = probe_search(1.0, 2.0, None)
        try:
            next(gen)
        except StopIteration as stop:
            return stop.value, calls
        raise AssertionError("the procedure yielded a step of its own")

    def gap():
        return PointResult(flags=scanfile.UNFIT, note=f"{GAP} of 0.250 mm", silent=True)

    def good():
        return PointResult(stiffness=0.3)

    res, calls = run([gap, good])
    assert len(calls) == 2 and res.stiffness == 0.3 and not res.flags & scanfile.UNFIT
    assert res.note.startswith("probed twice: the ramp's readings have a gap of 0.250 mm")
    res, calls = run([gap, gap, good])
    assert len(calls) == 2 and res.flags & scanfile.UNFIT      # once more, not forever
    res, calls = run([good])
    assert len(calls) == 1


# -- the watch's judgement, a state machine fed readings ----------------------------------

def test_the_watch_judge_declares_contact_on_a_rise_over_the_free_readings_median():
    from palpation.procedure import Watch, WatchJudge
    j = WatchJudge(Watch(None, limit_n=2.0, contact_n=0.05, consecutive=2, reference=3))
    # free readings with a friction offset of 0.3 N, one garbled among them
    for z, f in ((0.0, 0.30), (0.1, 0.9), (0.2, 0.31)):
        assert j.feed(z, f) is False
    assert j.feed(0.3, 0.33) is False and j.feed(0.4, 0.37) is False   # one reading above: not yet
    assert j.feed(0.5, 0.38) is True and j.contact_now and j.stopped == "contact"
    assert j.feed(0.6, 0.40) is True and not j.contact_now             # coming to rest: still stopped


def test_the_watch_judge_goes_on_to_depth_and_holds_the_limits_on_two_readings():
    from palpation.procedure import Watch, WatchJudge
    j = WatchJudge(Watch(None, limit_n=1.0, contact_n=0.05, reference=1, then_mm=0.5), reach_mm=0.1)
    assert j.feed(0.0, 0.0) is False                        # the reference
    assert j.feed(1.0, 0.1) is False and j.feed(1.1, 0.1) is False and j.contact_now   # contact at Z 1.1
    assert j.feed(1.4, 0.3) is False                        # short of 1.6 less the 0.1 mm reach
    assert j.feed(1.5, 0.4) is True and j.stopped == "depth"
    k = WatchJudge(Watch(None, limit_n=1.0))
    assert k.feed(0.0, 1.5) is False                        # one reading over: a garbled one
    assert k.feed(0.1, 0.2) is False
    assert k.feed(0.2, 0.8, rise_n=0.3) is False and k.feed(0.3, 0.9, rise_n=0.3) is True   # the rise to come counts
    assert k.stopped == "limit"
    s = WatchJudge(Watch(None, limit_n=1.0))
    assert s.feed(0.0, 0.0, saturated=True) is False and s.feed(0.1, 0.0, saturated=True) is True
    assert s.stopped == "saturated"

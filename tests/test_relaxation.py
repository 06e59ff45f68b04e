"""Stress relaxation of a hold (maps.relaxation) and the viscoelastic simulated phantom."""
import math

import numpy as np
import pytest
from scipy.integrate import quad

import maps
from maps import scanfile
from maps.relaxation import fit_relaxation, recent_load_share, relaxed_ratio
from palpation import config
from palpation.factory import build_rig
from palpation.run import run_scan
from tests.helpers import cli, one_line_error


def _hold(tau, f_inf, amp, *, seconds, rate=200.0, noise=0.004, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(1, int(seconds * rate) + 1) / rate
    return t, f_inf + amp * np.exp(-t / tau) + rng.normal(0.0, noise, t.size)


@pytest.mark.parametrize("tau", [0.3, 1.0, 2.5])
def test_the_fit_recovers_the_time_constant_and_its_error_covers_it(tau):
    pulls = []
    for seed in range(20):
        t, f = _hold(tau, 0.15, 0.12, seconds=3 * tau, seed=seed)
        fit = fit_relaxation(t, f, noise_n=0.004)
        assert fit.ok, fit.flag
        assert abs(fit.time_s / tau - 1) < 0.1
        assert abs(fit.relaxed_force_n - 0.15) < 6 * fit.relaxed_force_std_n
        pulls.append((fit.time_s - tau) / fit.time_std_s)
    # the stated standard error is the scatter's (20 seeds: 0.6-1.5 is a loose 95 % band)
    assert 0.6 < np.std(pulls) < 1.5


def test_a_hold_too_short_or_an_elastic_sample_is_flagged_not_guessed():
    t, f = _hold(4.0, 0.15, 0.12, seconds=1.0)
    fit = fit_relaxation(t, f)
    assert not fit.ok and "too short" in fit.flag and math.isnan(fit.time_s)
    t, f = _hold(1.0, 0.15, 0.0, seconds=3.0)
    fit = fit_relaxation(t, f)
    assert not fit.ok and "no relaxation" in fit.flag
    fit = fit_relaxation(t[:5], f[:5])
    assert not fit.ok and "8" in fit.flag
    with pytest.raises(ValueError, match="same length"):
        fit_relaxation(t, f[:-1])


def test_the_fit_takes_readings_in_any_order_and_refuses_a_meaningless_noise():
    t, f = _hold(1.0, 0.15, 0.12, seconds=3.0)
    want = fit_relaxation(t, f)
    for order in (slice(None, None, -1), np.random.default_rng(4).permutation(len(t))):
        got = fit_relaxation(t[order], f[order])
        assert got.ok and got.time_s == pytest.approx(want.time_s, rel=1e-9)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="noise_n"):
            fit_relaxation(t, f, noise_n=bad)


def test_a_very_slow_solid_answers_with_its_instantaneous_modulus():
    """tau far beyond the test: the arm never relaxes, and the push is E_0's (1 - exp(-x)
    for x near 1e-16 must not round to 0)."""
    cfg = config.defaults().updated(inclusions=[], sim_phantom={
        "contact": "hertz", "spikes": 0, "nonuniformity": 0.0, "relaxation_time_s": 1e20, "relaxed_ratio": 0.4})
    rig = build_rig(cfg)
    z0 = float(rig.surface_z_at(20.0, 10.0))
    times = np.linspace(0.01, 0.5, 50)
    pos = np.column_stack([np.full(50, 20.0), np.full(50, 10.0), z0 + 2.0 * times])
    rig.moved([20.0, 10.0, z0])
    got, _ = rig._relax(pos, times)
    np.testing.assert_allclose(got, rig.contact_force(pos) / 0.4, rtol=1e-9)


def test_recent_load_share_is_the_hereditary_weight_of_the_ramp():
    # a step (all the load at the hold's start) relaxed nothing yet
    assert recent_load_share([0.0, 0.0], [0.0, 1.0], 1.0) == pytest.approx(1.0)
    # a linear ramp of T: (tau / T)(1 - exp(-T / tau)), analytically
    T, tau = 2.0, 0.7
    t = np.linspace(-T, 0.0, 41)
    assert recent_load_share(t, t + T, tau) == pytest.approx(tau / T * (1 - math.exp(-T / tau)), rel=1e-12)
    # a Hertzian ramp (Phi ~ d^1.5 at constant speed), against quadrature
    t = np.linspace(-T, 0.0, 2001)
    want = quad(lambda s: math.exp(s / tau) * 1.5 * (s + T) ** 0.5, -T, 0.0)[0] / T ** 1.5
    assert recent_load_share(t, (t + T) ** 1.5, tau) == pytest.approx(want, rel=1e-5)


def _sls_hertz_force(t, E_inf, ratio, tau, depth_of):
    """Lee & Radok's hereditary integral by quadrature: F(t) = int E(t - s) dPhi(s), Phi ~ d^1.5."""
    E0 = E_inf / ratio
    dphi = lambda s: 1.5 * depth_of(s) ** 0.5 * (depth_of(s + 1e-7) - depth_of(s - 1e-7)) / 2e-7
    return quad(lambda s: (E_inf + (E0 - E_inf) * math.exp(-(t - s) / tau)) * dphi(s), 1e-9, min(t, 0.5),
                limit=200)[0]


def test_the_ratio_from_a_hold_after_a_finite_ramp_is_the_solids_own():
    """A ramp of 0.5 s into a solid of tau 0.8 s relaxes during its rise: the ratio read as
    F_inf / F(0) overstates r; with the ramp's kappa it is r again."""
    tau, ratio = 0.8, 0.4
    depth_of = lambda s: 2.0 * min(max(s, 0.0), 0.5)          # 1 mm in 0.5 s, then held
    t = 0.5 + np.arange(1, 801) / 200.0
    f = np.array([_sls_hertz_force(ti, 1.0, ratio, tau, depth_of) for ti in t])
    fit = fit_relaxation(t - 0.5, f, noise_n=1e-6)
    assert fit.time_s == pytest.approx(tau, rel=1e-3)
    naive = fit.relaxed_force_n / (fit.relaxed_force_n + fit.amplitude_n)
    ramp_t = np.linspace(-0.5, 0.0, 101)
    r, r_sd = relaxed_ratio(fit, recent_load_share(ramp_t, (2.0 * (ramp_t + 0.5)) ** 1.5, fit.time_s))
    assert r == pytest.approx(ratio, rel=1e-3)
    assert naive > ratio + 0.05


def test_the_ratio_from_the_ramps_peak_ignores_the_friction_at_rest():
    """The hold read with a constant offset (the actuation lines' friction at rest, a
    draw of its own): from the hold's level the ratio errs; from the push at the ramp's
    end (the ramp's fit, net of the ramp's own offset) less the decay's amplitude, it is
    the solid's again, whatever the offset."""
    tau, ratio = 0.8, 0.4
    depth_of = lambda s: 2.0 * min(max(s, 0.0), 0.5)
    t = 0.5 + np.arange(1, 801) / 200.0
    f = np.array([_sls_hertz_force(ti, 1.0, ratio, tau, depth_of) for ti in t])
    peak = _sls_hertz_force(0.5, 1.0, ratio, tau, depth_of)      # the push when the hold began
    ramp_t = np.linspace(-0.5, 0.0, 101)
    kappa = recent_load_share(ramp_t, (2.0 * (ramp_t + 0.5)) ** 1.5, tau)
    for offset in (-0.1, 0.0, 0.1):
        fit = fit_relaxation(t - 0.5, f + offset, noise_n=1e-6)
        level, _ = relaxed_ratio(fit, kappa)
        r, _ = relaxed_ratio(fit, kappa, peak_force_n=peak)
        assert r == pytest.approx(ratio, rel=2e-3), offset
        if offset:
            assert abs(level - ratio) > 0.01, offset


def test_the_simulated_phantom_integrates_the_same_hereditary_law():
    """The rig's recursion (exact for a force linear in time between samples) against
    quadrature of Lee & Radok's integral, on a Hertzian ramp and hold."""
    cfg = config.defaults().updated(inclusions=[], sim_phantom={
        "contact": "hertz", "spikes": 0, "nonuniformity": 0.0, "relaxation_time_s": 0.8, "relaxed_ratio": 0.4})
    rig = build_rig(cfg)
    x, y = 20.0, 10.0
    z0 = float(rig.surface_z_at(x, y))
    v = 2.0     # mm/s, 1 mm in 0.5 s
    times = np.concatenate([np.linspace(0.0, 0.5, 501)[1:], 0.5 + np.arange(1, 601) / 100.0])
    pos = np.column_stack([np.full(times.size, x), np.full(times.size, y), z0 + v * np.minimum(times, 0.5)])
    rig.moved([x, y, z0])
    got, _ = rig._relax(pos, times)
    c, h = rig.phantom.law(np.array([x]), np.array([y]))
    elastic = lambda d: float(rig.phantom.force(c, h, np.array([max(d, 1e-12)]))[0]) if d > 0 else 0.0
    # the relaxed law's force is E_inf Phi; quadrature of F(t) = int E(t - s) dPhi with E(t)/E_inf
    ratio, tau = 0.4, 0.8
    def want(t):
        dphi = lambda s: (elastic(v * min(s + 1e-6, 0.5)) - elastic(v * min(max(s - 1e-6, 0), 0.5))) / 2e-6
        k = lambda s: 1.0 + (1.0 / ratio - 1.0) * math.exp(-(t - s) / tau)
        return quad(lambda s: k(s) * dphi(s), 0.0, min(t, 0.5), limit=400)[0]
    for i in (99, 249, 499, 550, 699):
        assert got[i] == pytest.approx(want(times[i]), rel=2e-3)
    # after 7.5 tau the force is E_inf's; at the ramp's end it stood well above it
    assert got[-1] == pytest.approx(elastic(1.0), rel=0.02)
    assert got[499] > 1.5 * elastic(1.0)


def _visco_config(**probe):
    return config.defaults().updated(
        sim={"seed": 3}, inclusions=[],
        sim_phantom={"size_mm": [15.0, 12.0, 15.0], "contact": "hertz", "youngs_modulus_mpa": 0.05,
                     "probe_radius_mm": 2.0, "relaxation_time_s": 1.0, "relaxed_ratio": 0.5},
        probe={"tip_radius_mm": 2.0, "depth_mm": 1.0, "contact_force_n": 0.005, "approach_margin_mm": 0.4, **probe},
        scan={"x_mm": [5.0, 8.0], "y_mm": [5.0, 7.0]})


def test_a_scan_with_a_hold_maps_the_relaxation_of_a_viscoelastic_phantom(tmp_path):
    cfg = _visco_config(hold_s=3.0)
    run_scan(cfg, tmp_path / "v.h5", force=True, save_picture=False, progress_stream=open("/dev/null", "w"))
    s = maps.read_samples(tmp_path / "v.h5")
    rig = build_rig(cfg)
    assert s.done.all() and not (s.flags & scanfile.RELAX_UNRESOLVED).any()
    assert np.median(np.abs(s.relax_time / 1.0 - 1)) < 0.05
    assert np.median(np.abs(s.relaxed_ratio - 0.5)) < 0.03
    E_inf = rig.phantom.modulus(s.x, s.y) * 1000.0
    assert np.median(np.abs(s.relaxed_modulus / E_inf - 1)) < 0.05
    # the ramp's own modulus lies between the relaxed and the instantaneous one
    assert np.all((s.modulus > E_inf) & (s.modulus < E_inf / 0.5))
    pulls = (s.relax_time - 1.0) / s.relax_time_std
    assert np.abs(np.median(pulls)) < 3
    # the map carries the relaxation beside the stiffness
    m = maps.load(tmp_path / "v.h5")
    assert np.nanmedian(m.metadata["relax_time"]) == pytest.approx(1.0, rel=0.05)
    assert np.nanmedian(m.metadata["relaxed_ratio"]) == pytest.approx(0.5, abs=0.03)


def test_a_short_hold_is_flagged_and_keeps_the_point(tmp_path):
    cfg = _visco_config(hold_s=0.5).updated(sim_phantom={"relaxation_time_s": 4.0})
    run_scan(cfg, tmp_path / "s.h5", force=True, save_picture=False, progress_stream=open("/dev/null", "w"))
    s = maps.read_samples(tmp_path / "s.h5")
    assert s.done.all() and s.usable.all()
    assert (s.flags & scanfile.RELAX_UNRESOLVED).all() and np.isnan(s.relax_time).all()
    assert np.isfinite(s.modulus).all()


@pytest.mark.parametrize("text, words", [
    ('[probe]\nhold_s = 2.0\nsurface = "fixed"\n', ("hold_s", "surface")),
    ('[probe]\nhold_s = -1.0\n', ("hold_s",)),
    ('[scan]\nstrategy = "sliding"\n[sim.phantom]\nrelaxation_time_s = 1.0\nrelaxed_ratio = 0.5\n',
     ("relaxation_time_s", "sliding")),
    ('[sim.phantom]\nrelaxed_ratio = 1.5\n', ("relaxed_ratio",)),
    ('[probe]\nhold_s = 1e-9\n', ("hold_s", "too short")),
    ('[sim.phantom]\nrelaxation_time_s = 1.0\n', ("relaxation_time_s", "relaxed_ratio", "both")),
    ('[sim.phantom]\nrelaxed_ratio = 0.5\n', ("relaxation_time_s", "relaxed_ratio", "both")),
    ('[scan]\nstrategy = "sliding"\n[probe]\nhold_s = 2.0\n', ("hold_s", "sliding", "strategy = \"raster\"")),
])
def test_bad_relaxation_keys_are_one_line_errors(tmp_path, text, words):
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    r = cli("scan", cfg, "-o", tmp_path / "o.h5", "--no-plot")
    line = one_line_error(r)
    assert r.returncode == 2 and all(w in line for w in words), line
    assert not (tmp_path / "o.h5").exists()


def test_a_viscoelastic_scan_resumed_after_a_fault_reads_what_the_whole_one_did(tmp_path):
    """Each site relaxes on its own clock from the tip's arrival: a scan stopped by a
    stage alarm and resumed reads, point for point, what the uninterrupted one did. The
    hold's reading times come from the rig's clock, which a resumed run starts elsewhere:
    the fits agree to rounding, not to the bit."""
    good = _visco_config(hold_s=2.0)
    cfg = tmp_path / "v.toml"
    cfg.write_text(config.to_toml(good.to_dict()))
    faulty = tmp_path / "f.toml"
    faulty.write_text(config.to_toml(good.updated(sim_faults={"alarm_after_moves": 30}).to_dict()))
    out, ref = tmp_path / "v.h5", tmp_path / "ref.h5"
    r = cli("scan", faulty, "-o", out, "--no-plot")
    assert r.returncode == 1 and "resume" in r.stderr
    kept = maps.read_samples(out).done.sum()
    assert 0 < kept < 12
    assert cli("scan", cfg, "-o", out, "--resume", "--no-plot").returncode == 0
    assert cli("scan", cfg, "-o", ref, "--no-plot").returncode == 0
    got, want = maps.read_samples(out), maps.read_samples(ref)
    assert got.done.all()
    for name in ("tau_contact", "stiffness", "modulus", "flags"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    for name in ("relax_time", "relaxed_ratio", "relaxed_modulus"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-9, err_msg=name)


def test_the_relaxation_is_exported_per_point(tmp_path):
    cfg = tmp_path / "v.toml"
    cfg.write_text(config.to_toml(_visco_config(hold_s=3.0).to_dict()))
    assert cli("scan", cfg, "-o", tmp_path / "v.h5", "--no-plot").returncode == 0
    assert cli("export", tmp_path / "v.h5", "--csv", tmp_path / "p.csv").returncode == 0
    a = np.genfromtxt(tmp_path / "p.csv", delimiter=",", names=True, dtype=None, encoding=None)
    s = maps.read_samples(tmp_path / "v.h5")
    np.testing.assert_array_equal(a["relax_time_s"], s.relax_time)
    assert np.median(a["relax_time_s"]) == pytest.approx(1.0, rel=0.05)
    r = cli("info", tmp_path / "v.h5")
    import re
    got = re.search(r"relaxation: 12 of 12 holds resolved; time constant median ([0-9.]+) s", r.stdout)
    assert got and float(got.group(1)) == pytest.approx(1.0, rel=0.05), r.stdout
    assert "also modulus, relax_time, relaxed_ratio, relaxed_modulus" in r.stdout
    from palpation.report import summary_lines
    from palpation.stored import file_config
    lines = summary_lines(tmp_path / "v.h5", maps.read_meta(tmp_path / "v.h5"), file_config(tmp_path / "v.h5"), s)
    assert any(line.startswith("Relaxation (holds of 3 s): 12 of 12 holds resolved; time constant median")
               for line in lines)
    assert any(line.startswith("Mechanics: Hertz modulus median") for line in lines)


def test_an_adaptive_scan_maps_the_modulus_and_the_relaxation_as_posteriors(tmp_path):
    cfg = _visco_config(hold_s=2.0).updated(
        scan={"strategy": "adaptive", "x_mm": [0.0, 14.0], "y_mm": [0.0, 11.0]})
    run_scan(cfg, tmp_path / "a.h5", force=True, save_picture=False, progress_stream=open("/dev/null", "w"))
    m = maps.load(tmp_path / "a.h5")
    s = maps.read_samples(tmp_path / "a.h5")
    rig = build_rig(cfg)
    assert m.metadata["modulus_std"].shape == m.stiffness.shape
    assert np.nanmedian(m.metadata["relax_time"]) == pytest.approx(1.0, rel=0.05)
    E = rig.phantom.modulus(s.x[s.usable], s.y[s.usable]) * 1000.0
    assert np.nanmedian(m.metadata["relaxed_modulus"]) == pytest.approx(np.median(E), rel=0.06)

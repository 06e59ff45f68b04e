"""Continuous palpation: eq (21) with the slip direction, the contact-point fit, the
sliding rig's friction, the plan's lines and price, and a sliding scan's estimates."""
import math

import numpy as np
import pytest

import estimator as est
from maps.forcedepth import NO_RISE, fit_contact_line
from palpation import config, factory
from palpation.sliding import (MIN_CONDITIONING, SlidingPlan, SlidingSettings, SlipSensor, SurfaceFollower,
                               estimate_stream, slide, slip_conditioning)
from stage.base import stage_axes_in_bds
from stage.sim.phantom import Inclusion, Phantom
from stage.sim.rig import SimRig, paper_probe_psi

PAPER = est.RobotParams.paper()
PSI = paper_probe_psi()
N = np.array([-1.0, 0.0, 0.0])


# -- eq (21)'s plane: what three actuator forces can tell apart ---------------------------

def test_friction_along_bds_z_is_unobservable_and_along_y_is_not():
    """At theta_L = 60 deg, delta = 0 with the normal along -x_b, a force along z_b enters
    the same sensible combination as the normal force; one along y_b does not."""
    assert est.contact_plane_conditioning(PSI, N, [0, 0, 1], PAPER.length_mm) < 1e-9
    assert est.contact_plane_conditioning(PSI, N, [0, 1, 0], PAPER.length_mm) > 0.3
    with pytest.raises(est.InsensibleError):
        est.sense_wrench(PSI, [1.0, 2.0, 3.0], PAPER, est.ContactPrior.point_contact(N, [0, 0, 1]))


def test_conditioning_is_the_planes_smallest_singular_value_against_the_poses_largest():
    rng = np.random.default_rng(11)
    for _ in range(5):
        psi = np.array([rng.uniform(0.3, 1.4), rng.uniform(-np.pi, np.pi)])
        n = rng.normal(size=3)
        t = np.cross(n, rng.normal(size=3))
        jv = est.jacobian_x_psi(psi, PAPER.length_mm)[:3]
        m = jv.T @ np.column_stack([n / np.linalg.norm(n), t / np.linalg.norm(t)])
        want = np.linalg.svd(m, compute_uv=False)[1] / np.linalg.svd(jv, compute_uv=False)[0]
        assert est.contact_plane_conditioning(psi, n, t, PAPER.length_mm) == pytest.approx(want, rel=1e-9)
        # the tangent's sign and length do not change the plane
        assert est.contact_plane_conditioning(psi, n, -3 * t, PAPER.length_mm) == pytest.approx(want, rel=1e-9)
        assert 0 <= want <= 1


def test_stage_axes_are_a_right_handed_frame_with_z_along_the_normal():
    ax = stage_axes_in_bds([-2.0, 0, 0], [0.3, 1.0, 0.2])
    assert ax @ ax.T == pytest.approx(np.eye(3), abs=1e-12)
    assert np.linalg.det(ax) == pytest.approx(1.0)
    assert ax[2] == pytest.approx([-1, 0, 0])
    with pytest.raises(ValueError, match="stage_x .* parallel to the normal"):
        stage_axes_in_bds([-1, 0, 0], [2, 0, 0])


def test_sliding_axis_follows_the_pose_and_an_unobservable_pose_is_refused():
    s = SlidingSettings()
    # stage X along BDS y: X observable, Y (along BDS z) not
    cx, cy = slip_conditioning(PSI, N, [0, 1, 0], PAPER.length_mm)
    assert cx > MIN_CONDITIONING > cy
    assert SlidingPlan.for_pose((0, 20), (0, 10), s, PSI, N, [0, 1, 0], PAPER.length_mm).axis == 0
    assert SlidingPlan.for_pose((0, 20), (0, 10), s, PSI, N, [0, 0, 1], PAPER.length_mm).axis == 1
    # the straight robot senses no force in the surface plane at all
    with pytest.raises(ValueError, match=r"neither stage axis can slide.*\[probe\] stage_x"):
        SlidingPlan.for_pose((0, 20), (0, 10), s, [math.pi / 2 - 1e-3, 0.0], [0, 0, 1], [1, 0, 0], PAPER.length_mm)


# -- the simulated tip's friction -------------------------------------------------------

def rig(mu=0.3, stage_x=(0, 1, 0), **kw):
    ph = Phantom(size_mm=(60, 30, 15), nonuniformity=0.0, spikes=0, inclusions=(), **kw)
    return SimRig(ph, PSI, N, [0, 1, 0], 10.0, tip_friction_mu=mu, stage_x=np.array(stage_x, float))


def test_friction_drags_the_tip_along_the_samples_motion_with_mu_times_the_normal_push():
    r = rig(mu=0.3, stage_x=(0, 0.8, 0.6))
    p = np.array([[20.0, 10.0, 10.4], [20.0, 10.0, 10.4], [20.0, 10.0, 10.4], [20.0, 10.0, 9.0]])
    v = np.array([[5.0, 0, 0], [-5.0, 0, 0], [0, 0, 3.0], [5.0, 0, 0]])
    f = r.contact_forces_sliding(p, v)
    push = r.contact_force(p[:1])[0]
    assert push > 0
    axes = stage_axes_in_bds(N, (0, 0.8, 0.6))
    assert f[0] == pytest.approx(push * N + 0.3 * push * axes[0])
    assert f[1] == pytest.approx(push * N - 0.3 * push * axes[0])
    assert f[2] == pytest.approx(push * N)            # moving along the normal: no slip
    assert f[3] == pytest.approx(np.zeros(3))         # out of contact: no force at all


def test_stream_readings_are_eq_15_under_the_whole_force_and_read_the_same_in_pieces():
    r = rig()
    r.loadcells.noise_n = 0.0
    r.loadcells.friction_n = 0.0
    p = np.column_stack([np.linspace(10, 20, 40), np.full(40, 12.0), np.linspace(10.0, 10.5, 40)])
    v = np.tile([6.0, 0.0, 1.0], (40, 1))
    raw = r.stream_readings(p, v, key=3)
    f = r.contact_forces_sliding(p, v)
    want = est.actuation_forces(r.psi_actual, np.concatenate([f, np.zeros((40, 3))], axis=1), r.actual)
    q = r.loadcells.quantum_n
    assert np.abs(raw - (want + r.loadcells.preload_n)).max() <= q / 2 + 1e-12
    noisy = rig()
    whole = noisy.stream_readings(p, v, key=3)
    pieces = np.vstack([noisy.stream_readings(p[:15], v[:15], key=3), noisy.stream_readings(p[15:], v[15:], key=3, first=15)])
    assert np.array_equal(whole, pieces)
    assert not np.array_equal(whole, noisy.stream_readings(p, v, key=4))


def test_sensing_with_the_slip_direction_recovers_the_normal_force_and_a_fixed_tangent_does_not():
    """The same stream: eq (21) through the slip direction gives the normal push exactly
    (no noise); through the configured tangent, 30 degrees off the slip, the friction
    leaks into it, with the sign of the sliding direction."""
    sx = (0, math.cos(math.radians(30)), math.sin(math.radians(30)))
    r = rig(mu=0.3, stage_x=sx)
    r.loadcells.noise_n = r.loadcells.friction_n = 0.0
    r.loadcells.bits = 40
    p = np.array([[20.0, 10.0, 10.4]] * 2)
    v = np.array([[6.0, 0, 0], [-6.0, 0, 0]])
    tau = r.stream_readings(p, v, key=0)
    tau_free = r.free_space_tau()
    push = r.contact_force(p)[0]
    slip = SlipSensor(PSI, PAPER, N, [0, 1, 0], sx)
    fixed = SlipSensor(PSI, PAPER, N, [0, 1, 0], sx, slip=False)
    assert slip.normal_force(tau, tau_free, 0) == pytest.approx([push, push], rel=1e-6)
    leak = fixed.normal_force(tau, tau_free, 0) / push - 1
    assert abs(leak[0]) > 0.03 and leak[1] == pytest.approx(-leak[0], rel=1e-6)


# -- the contact-point fit ---------------------------------------------------------------

def hinge(z, zc, k, b=0.0):
    return b + k * np.maximum(z - zc, 0.0)


def test_contact_fit_recovers_stiffness_and_contact_point_and_its_std_is_calibrated():
    rng = np.random.default_rng(5)
    z = np.linspace(9.9, 10.5, 40)
    ks, cs, kstd, cstd = [], [], [], []
    for _ in range(300):
        f = hinge(z, 10.02, 0.3, 0.01) + rng.normal(0, 0.004, z.size)
        fit = fit_contact_line(z, f, noise_n=0.004)
        assert fit.flag == ""
        ks.append(fit.stiffness); cs.append(fit.contact_mm); kstd.append(fit.stiffness_std); cstd.append(fit.contact_std)
    assert np.mean(ks) == pytest.approx(0.3, rel=0.01)
    assert np.mean(cs) == pytest.approx(10.02, abs=0.003)
    # the reported standard deviations are the scatter's, within 25 %
    assert np.std(ks) == pytest.approx(np.median(kstd), rel=0.25)
    assert np.std(cs) == pytest.approx(np.median(cstd), rel=0.25)


def test_contact_fit_of_a_ramp_in_contact_throughout_keeps_the_slope_without_a_surface():
    z = np.linspace(10.1, 10.5, 30)
    fit = fit_contact_line(z, hinge(z, 10.0, 0.25))
    assert fit.flag == "" and fit.stiffness == pytest.approx(0.25, rel=1e-6)
    assert math.isnan(fit.contact_mm)


def test_contact_fit_flags_no_contact_a_spike_and_too_few_points():
    rng = np.random.default_rng(6)
    z = np.linspace(9.0, 9.6, 40)
    assert fit_contact_line(z, rng.normal(0, 0.004, 40), noise_n=0.004).flag == NO_RISE
    f = hinge(z, 9.2, 0.3) + rng.normal(0, 0.004, 40)
    f[20] += 0.2
    assert fit_contact_line(z, f, noise_n=0.004).flag.startswith("rms")
    assert math.isnan(fit_contact_line(z, f, noise_n=0.004).stiffness)
    assert fit_contact_line(z[:3], f[:3]).flag == "too few distinct positions to fit"
    with pytest.raises(ValueError, match="same length"):
        fit_contact_line(z, f[:-1])


# -- the plan ----------------------------------------------------------------------------

def test_lines_cover_the_region_serpentine_at_no_more_than_the_spacing():
    plan = SlidingPlan((0, 30), (2, 12), SlidingSettings(line_spacing_mm=1.5), axis=0)
    ls = plan.lines
    across = [ln.across_mm for ln in ls]
    assert across[0] == 2 and across[-1] == 12
    assert np.diff(across).max() <= 1.5 + 1e-12
    assert [ln.direction for ln in ls[:3]] == [1.0, -1.0, 1.0]
    plan_y = SlidingPlan((0, 30), (2, 12), SlidingSettings(line_spacing_mm=1.5), axis=1)
    assert plan_y.lines[0].point([5.0], [1.0])[0].tolist() == [0.0, 5.0, 1.0]


def test_settings_refuse_what_cannot_fit_a_ramp():
    with pytest.raises(ValueError, match="depth_mm = 0.2 must exceed half of modulation_mm"):
        SlidingSettings(depth_mm=0.2, modulation_mm=0.6)
    with pytest.raises(ValueError, match="fewer than 8 readings per ramp"):
        SlidingSettings(rate_hz=20, modulation_hz=2.5)
    with pytest.raises(ValueError, match="speed_mm_s must be a positive number"):
        SlidingSettings(speed_mm_s=0)


def test_surface_follower_carries_a_tilt_across_lines_and_an_offset_along_one():
    f = SurfaceFollower(10.0)
    assert f.predict(3.0) == 10.0
    f.add(0.0, 10.0)
    f.add(1.0, 10.1)
    assert f.predict(5.0) == pytest.approx(10.05)     # too few for a slope: their median
    for a in (2.0, 3.0, 4.0, 5.0, 6.0, 7.0):
        f.add(a, 10.0 + 0.1 * a)
    assert f.predict(9.0) == pytest.approx(10.9)      # a straight line through the first line's estimates
    f.end_line()
    for a in range(8):
        f.add(float(a), 10.2 + 0.1 * a)
    f.end_line()
    # profiles are smoothed over 5 neighbours (a straight one stays straight inside)
    assert f.predict(3.0) == pytest.approx(10.7)      # the next line extrapolated from the last two
    f.add(3.0, 10.6)
    assert f.predict(4.0) == pytest.approx(10.7)      # the previous profile, offset by this line's estimate


# -- a sliding scan on the simulated rig ---------------------------------------------------

def sliding_scan(*, mu=0.3, tilt=(0.0, 0.0), x=(5.0, 35.0), y=(5.0, 15.0), incs=(Inclusion((20.0, 10.0), 8.0, 0.5),),
                 **settings):
    cfg = config.defaults().updated(sim_phantom={"size_mm": [40.0, 20.0, 15.0], "surface_tilt_deg": list(tilt)},
                                    inclusions=[{"center_mm": list(i.center_mm), "diameter_mm": i.diameter_mm,
                                                 "depth_mm": i.depth_mm} for i in incs])
    stage, lc, r = factory.open_devices(cfg)
    r.tip_friction_mu = mu
    p = cfg.probe
    s = SlidingSettings(**settings)
    plan = SlidingPlan.for_pose(x, y, s, PSI, p.surface_normal, p.surface_tangent, PAPER.length_mm)
    sensor = SlipSensor(PSI, cfg.robot.params(), p.surface_normal, p.surface_tangent, p.surface_tangent)
    with stage, lc:
        res = slide(plan, stage, lc, sensor, surface_z_mm=cfg.scan.surface_z_mm)
    return res, r, plan, sensor


def test_a_sliding_scan_estimates_stiffness_and_surface_where_it_slid():
    res, r, plan, sensor = sliding_scan(tilt=(1.0, -1.5))
    e = res.estimates
    u = e.usable
    assert u.mean() > 0.95
    truth = r.phantom.stiffness(e.x[u], e.y[u])
    assert np.median(np.abs(e.stiffness[u] / truth - 1)) < 0.05
    # the surface followed a tilt it was not told of: the estimates find it
    z = u & np.isfinite(e.surface_z)
    assert z.sum() > 0.9 * u.sum()                    # the ramps bracket their contact point
    assert np.median(np.abs(e.surface_z[z] - r.surface_z_at(e.x[z], e.y[z]))) < 0.02
    # the reported stiffness std is the scatter's order (within a factor of two, far from the ball)
    far = u & (np.hypot(e.x - 20, e.y - 10) > 6)
    z = (e.stiffness[far] - r.phantom.stiffness(e.x[far], e.y[far])) / e.stiffness_std[far]
    assert 0.5 < np.std(z) < 2.0
    # the rig's clock: the plan's price (which knows no tilt) to within 1 %
    price = plan.price(surface_z_mm=config.defaults().scan.surface_z_mm, start=(0.0, 0.0, 0.0))
    assert res.duration_s == pytest.approx(price, rel=0.01)
    # every reading kept, each ramp's estimate at the place it slid
    assert len(res.stream) == len(e) * plan.settings.readings_per_ramp
    assert np.all(np.isin(e.line, [ln.index for ln in plan.lines]))


def test_the_stream_sensed_again_with_the_same_sensor_gives_the_same_estimates():
    res, r, plan, sensor = sliding_scan(x=(5.0, 20.0), y=(8.0, 12.0))
    again = estimate_stream(res.stream, sensor, plan.axis)
    assert np.array_equal(again.stiffness, res.estimates.stiffness, equal_nan=True)
    assert again.flags == res.estimates.flags


def test_the_force_limit_stops_the_line_flags_the_ramp_and_lifts():
    res, r, plan, sensor = sliding_scan(x=(5.0, 35.0), y=(9.5, 10.5), max_force_n=0.25)
    # every line crosses the ball and stops there
    assert len(res.stops) == len(plan.lines) == 2
    assert res.stops[0].startswith("line 0: the force limit 0.25 N was reached at [1")
    limited = [f for f in res.estimates.flags if f.startswith("force limit 0.25 N reached")]
    assert len(limited) == len(plan.lines)
    # the rest of each line was skipped: nothing slid past the ball's near half, every
    # planned ramp has its row
    e = res.estimates
    slid = np.array([not f.startswith("skipped") for f in e.flags])
    assert e.x[slid & (e.line == 0)].max() < 20.0 and e.x[slid & (e.line == 1)].min() > 20.0
    assert len(e) == len(plan) and np.all(np.isnan(e.stiffness[~slid]))
    assert res.stream.position[:, 0][res.stream.line == 0].max() < 20.0
    # no reading past the first one over the limit in any ramp
    force = sensor.normal_force(res.stream.tau, res.stream.tau_free, plan.axis)
    for ramp in np.unique(res.stream.ramp):
        f = force[res.stream.ramp == ramp]
        assert (f > 0.25).sum() <= 1 and (f[:-1] <= 0.25).all()


def test_a_ramp_over_a_changing_stiffness_is_fitted_with_its_slope_free_along_the_slide():
    """Over an inclusion's flank the stiffness under a sliding tip changes within a ramp:
    a single line does not explain the ramp (flagged), the graded fit gives the stiffness
    at the ramp's middle."""
    rng = np.random.default_rng(21)
    s = np.linspace(-0.6, 0.6, 40)                    # along the slide, mm
    d = np.linspace(-0.1, 0.5, 40)                    # depth, mm
    f = (0.5 + 0.6 * s) * np.maximum(d - 0.0, 0) + rng.normal(0, 0.003, 40)
    plain = fit_contact_line(d, f, noise_n=0.003)
    assert plain.flag.startswith("rms")
    graded = fit_contact_line(d, f, noise_n=0.003, along_mm=s)
    assert graded.flag == "" and graded.stiffness == pytest.approx(0.5, abs=3 * graded.stiffness_std)
    assert graded.contact_mm == pytest.approx(0.0, abs=0.02)
    with pytest.raises(ValueError, match="along_mm must have one value per reading"):
        fit_contact_line(d, f, along_mm=s[:-1])


def test_lines_along_y_see_an_inclusion_as_lines_along_x_do():
    """The same ball slid across along Y (stage X mounted along z_b, unobservable) and
    along X: every ramp over it gives a stiffness, and the peaks agree."""
    peaks = {}
    for stage_x, axis in (([0.0, 1.0, 0.0], 0), ([0.0, 0.0, 1.0], 1)):
        cfg = config.defaults().updated(sim_phantom={"size_mm": [40.0, 20.0, 15.0]}, probe={"stage_x": stage_x},
                                        inclusions=[{"center_mm": [20.0, 10.0], "diameter_mm": 8.0, "depth_mm": 0.5}])
        stage, lc, r = factory.open_devices(cfg)
        p = cfg.probe
        plan = SlidingPlan.for_pose((12.0, 28.0), (4.0, 16.0), SlidingSettings(), PSI, p.surface_normal, p.stage_x,
                                    PAPER.length_mm)
        assert plan.axis == axis
        sensor = SlipSensor(PSI, cfg.robot.params(), p.surface_normal, p.surface_tangent, p.stage_x)
        with stage, lc:
            e = slide(plan, stage, lc, sensor, surface_z_mm=cfg.scan.surface_z_mm).estimates
        near = np.hypot(e.x - 20, e.y - 10) < 3
        assert e.usable[near].all()
        truth = r.phantom.stiffness(e.x[near], e.y[near])
        assert np.median(np.abs(e.stiffness[near] / truth - 1)) < 0.1
        peaks[axis] = e.stiffness[near].max()
    assert peaks[1] == pytest.approx(peaks[0], rel=0.15)

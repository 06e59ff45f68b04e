"""The simulated rig: Fig. 15 observations, noise model, determinism, motion model, faults."""
import inspect
import math

import numpy as np
import pytest

import estimator as est
from stage import GrblStage, Lc3LoadCells, SimLoadCells, SimStage
from stage.errors import StageAlarm, StageDisconnected, StageTimeout
from stage.motion import MotionModel
from stage.sim.phantom import Inclusion, Phantom
from stage.base import N_PER_GRAM
from stage.sim.rig import LoadCellModel, SimRig, paper_probe_psi


def clean(incs, **kw):
    return Phantom(size_mm=(80, 30, 15), nonuniformity=0.0, spikes=0, inclusions=tuple(incs), **kw)


def profile(ph, inc, r):
    return ph.stiffness(inc.center_mm[0] + r, np.full_like(r, inc.center_mm[1]))


def fwhm(ph, inc):
    r = np.linspace(0, 10, 2001)
    k = profile(ph, inc, r)
    bg = ph.stiffness(1.0, 1.0)
    half = bg + (k[0] - bg) / 2
    return 2 * r[np.argmax(k < half)]


def test_fig15_equal_depth_equal_peaks_bigger_wider():
    incs = [Inclusion((15, 15), 6.34, 0.5), Inclusion((38, 15), 9.51, 0.5), Inclusion((62, 15), 12.69, 0.5)]
    ph = clean(incs)
    peaks = [float(ph.stiffness(*i.center_mm)) for i in incs]
    bg = float(ph.stiffness(2.0, 2.0))
    assert min(peaks) > 5 * bg
    # equal depth -> equal height; the finite footprint sees a little more silicone over
    # a more curved (smaller) ball, so its peak is a few per cent lower
    assert max(peaks) / min(peaks) < 1.06
    assert max(peaks) / min(peaks) - 1 < 0.02 * (max(peaks) - bg) / bg
    widths = [fwhm(ph, i) for i in incs]
    assert widths[0] < widths[1] < widths[2]              # bigger ball -> wider peak


def test_fig15_deeper_is_lower():
    incs = [Inclusion((15, 15), 9.51, 0.5), Inclusion((40, 15), 9.51, 1.0), Inclusion((65, 15), 9.51, 2.0)]
    ph = clean(incs)
    peaks = [float(ph.stiffness(*i.center_mm)) for i in incs]
    assert peaks[0] > peaks[1] > peaks[2]


def test_spikes_are_small_and_local():
    ph = Phantom(inclusions=(), spikes=5, spike_amplitude=0.35, nonuniformity=0.0, seed=3)
    f = ph._field
    for x, y, a in zip(f["sx"], f["sy"], f["sa"]):
        if 2 < x < 60 and 2 < y < 18:
            on = float(ph.stiffness(x, y))
            off = float(ph.stiffness(x + 1.5, y))
            assert on > off * (1 + 0.3 * a) and off == pytest.approx(ph.stiffness(x + 3, y), rel=0.02)


def test_phantom_rejects_inclusion_outside():
    with pytest.raises(ValueError, match=r"inclusions\[0\]: center_mm \[70, 5\] is outside the 62 x 20 mm strip"):
        Phantom(inclusions=(Inclusion((70, 5), 5, 0.5),))


def make_rig(**kw):
    ph = Phantom()
    return SimRig(ph, paper_probe_psi(), [-1, 0, 0], [0, 1, 0], 10.0, **kw)


def test_rig_reads_eq15_plus_preload_in_free_space():
    rig = make_rig(loadcells=LoadCellModel(noise_n=0, friction_n=0, preload_n=3.0, range_n=1e3, bits=40))
    rig.moved([5, 5, 5])
    tau = rig.read(4)
    want = est.actuation_forces(paper_probe_psi(), np.zeros(6), est.RobotParams.paper()) + 3.0
    np.testing.assert_allclose(tau, np.tile(want, (4, 1)), atol=1e-9)


def test_rig_contact_force_is_stiffness_times_depth_along_normal():
    rig = make_rig(loadcells=LoadCellModel(noise_n=0, friction_n=0, range_n=1e3, bits=40))
    rig.moved([12.0, 10.0, 10.5])
    w = rig.contact_wrench()
    k = float(rig.phantom.stiffness(12.0, 10.0))
    np.testing.assert_allclose(w, [-0.5 * k, 0, 0, 0, 0, 0])
    p = est.ContactPrior.point_contact([-1, 0, 0], [0, 1, 0])
    fn = est.normal_force(rig.psi, rig.read(1)[0], rig.nominal, p, tau_free=rig.free_space_tau())
    assert fn == pytest.approx(0.5 * k, rel=1e-6)


def test_rig_noise_is_deterministic_in_seed_position_and_reading():
    a, b, c = make_rig(seed=1), make_rig(seed=1), make_rig(seed=2)
    for r in (a, b, c):
        r.moved([3.0, 4.0, 10.5])
    ra, rb, rc = a.read(5), b.read(5), c.read(5)
    np.testing.assert_array_equal(ra, rb)
    assert not np.array_equal(ra, rc)
    np.testing.assert_array_equal(a.read(3), b.read(3))      # next readings: same again
    assert not np.array_equal(a.read(1), ra[:1])             # but not a repeat of the first
    a.moved([3.0, 4.0, 10.5])
    np.testing.assert_array_equal(a.read(5), ra)             # revisiting the point repeats it


def test_rig_quantisation_and_effective_resolution():
    lc = LoadCellModel()
    assert lc.quantum_n == pytest.approx(40 / 4096)
    rig = make_rig()
    errs = []
    truth = rig.free_space_tau()
    for i in range(400):
        rig.moved([i * 0.5, 3.0, 5.0])
        errs.append(rig.read(10).mean(axis=0) - truth)
    errs = np.abs(np.array(errs)) / N_PER_GRAM
    q = rig.read(3) / lc.quantum_n
    np.testing.assert_allclose(q, np.round(q), atol=1e-6)
    # the paper's effective +/-10 g: errors of an averaged reading stay within it
    assert errs.max() <= 10.0 and np.percentile(errs, 50) > 1.0


def test_rig_robot_mismatch_changes_readings():
    stiff = make_rig(actual=est.RobotParams.paper().replace(youngs_modulus_mpa=62000 * 1.05,
                                                            theta_c=est.RobotParams.paper().theta_c + math.radians(1)))
    nominal = make_rig()
    assert not np.allclose(stiff.free_space_tau(), nominal.free_space_tau(), atol=1e-3)


def test_motion_model_trapezoid_and_triangle():
    m = MotionModel(max_rate_mm_min=(600, 600, 600), accel_mm_s2=(100, 100, 100))
    # 10 mm at 10 mm/s, 100 mm/s^2: cruise reached (d >= v^2/a = 1): t = d/v + v/a
    assert m.move_time([0, 0, 0], [10, 0, 0], 600) == pytest.approx(1.0 + 0.1)
    # 0.25 mm: triangle, t = 2 sqrt(d/a)
    assert m.move_time([0, 0, 0], [0, 0.25, 0], 600) == pytest.approx(2 * math.sqrt(0.25 / 100))
    # diagonal move limited by the slow axis
    slow = MotionModel(max_rate_mm_min=(600, 600, 60), accel_mm_s2=(100, 100, 100))
    assert slow.move_time([0, 0, 0], [0, 0, 1], 600) > m.move_time([0, 0, 0], [0, 0, 1], 600)


def test_sim_stage_faults_and_limits():
    st = SimStage(limits_mm=[[0, 10], [0, 10], [0, 10]], sim_faults={"alarm_after_moves": 2})
    with st:
        st.move_to(1, 1, 1)
        st.move_to(2, 2, 2)
        with pytest.raises(StageAlarm, match="ALARM:1"):
            st.move_to(3, 3, 3)
        with pytest.raises(ValueError, match="outside the soft limits"):
            st.move_to(x=11)
    with SimStage(sim_faults={"timeout_after_moves": 0}) as st, pytest.raises(StageTimeout):
        st.move_to(1, 1, 1)
    with SimStage(sim_faults={"disconnect_after_moves": 0}) as st, pytest.raises(StageDisconnected):
        st.move_to(1, 1, 1)


def test_sim_devices_share_the_real_constructors():
    for sim, real in ((SimStage, GrblStage), (SimLoadCells, Lc3LoadCells)):
        s = inspect.signature(sim).parameters
        r = inspect.signature(real).parameters
        shared = [k for k in s if not k.startswith("sim_")]
        assert set(r) <= set(shared), (sim, set(r) - set(shared))
        # every public method of the real driver, with the same parameters (a script written
        # against the simulation runs on the bench)
        for name, fn in inspect.getmembers(real, callable):
            if name.startswith("_"):
                continue
            assert callable(getattr(sim, name, None)), (sim.__name__, name)
            want = [p for p in inspect.signature(fn).parameters]
            got = [p for p in inspect.signature(getattr(sim, name)).parameters if not p.startswith("sim_")]
            assert got == want, (sim.__name__, name, got, want)


def test_hashed_noise_is_a_pure_function_and_well_distributed():
    from stage.sim.rig import hashed_normals, hashed_uniforms
    a = hashed_uniforms([1, 2, 3], 100000)
    np.testing.assert_array_equal(a, hashed_uniforms([1, 2, 3], 100000))
    assert not np.array_equal(a[:10], hashed_uniforms([1, 2, 4], 10))
    assert 0 < a.min() and a.max() < 1
    assert abs(a.mean() - 0.5) < 0.005 and abs(a.var() - 1 / 12) < 0.002
    z = hashed_normals([9], 100001)
    assert len(z) == 100001 and abs(z.mean()) < 0.01 and abs(z.std() - 1) < 0.01
    assert abs(np.corrcoef(z[:-1], z[1:])[0, 1]) < 0.01


def test_path_readings_are_the_readings_one_by_one(rng):
    rig = make_rig(seed=3)
    rig.phantom = Phantom(surface_tilt_deg=(1.0, -0.6), surface_bow_mm=0.2)
    P = np.column_stack([rng.uniform(-2, 64, 400), rng.uniform(-2, 22, 400), rng.uniform(9.0, 11.5, 400)])
    one_by_one = []
    for p in P:
        rig.moved(p)
        one_by_one.append(rig.read(1)[0])
    np.testing.assert_array_equal(rig.path_readings(P), np.array(one_by_one))


def test_guarded_move_stops_after_its_deceleration_and_keeps_one_friction():
    rig = make_rig()
    m = MotionModel(max_rate_mm_min=(600, 600, 600), accel_mm_s2=(100, 100, 100))
    st = SimStage(sim_rig=rig, motion=m, poll_s=0.01)
    with st:
        st.move_to(12.0, 10.0, 9.0)
        t0 = st.elapsed_s
        seen = []

        def monitor(p):
            seen.append((p[2], rig.read(1)[0]))
            return p[2] >= 10.2
        res = st.guarded_move(z=12.0, feed=120, monitor=monitor)     # 2 mm/s: 0.02 mm per report
    assert res.stopped
    z = np.array([s[0] for s in seen])
    np.testing.assert_allclose(np.diff(z), 0.02, atol=1e-9)
    assert res.position[2] == pytest.approx(z[-1] + 2.0 ** 2 / (2 * 100))   # v^2 / 2a past the trigger
    # in free space the readings of one move differ by noise alone (one friction draw)
    free = np.array([s[1] for s, zz in zip(seen, z) if zz < 9.9])
    lc = rig.loadcells
    assert np.std(free, axis=0).max() < 2 * lc.noise_n
    assert st.elapsed_s - t0 == pytest.approx(m.move_time([12, 10, 9], res.position, 120))


def test_surface_tilt_and_bow():
    ph = Phantom(surface_tilt_deg=(1.0, -0.6), surface_bow_mm=0.2)
    L, W = 62.0, 20.0
    assert ph.surface_height(L / 2, W / 2) == pytest.approx(0.2)                      # the bow, at the centre
    assert ph.surface_height(0, W / 2) == pytest.approx(-math.tan(math.radians(-0.6)) * (-L / 2))
    assert ph.surface_height(L / 2, W) - ph.surface_height(L / 2, 0) == pytest.approx(math.tan(math.radians(1.0)) * W)
    rig = make_rig()
    rig.phantom = ph
    assert rig.surface_z_at(L / 2, W / 2) == pytest.approx(10.0 - 0.2)


def test_the_simulated_stage_follows_a_path_as_the_real_driver_does():
    st = SimStage(poll_s=0.01)
    st.connect()
    seen = []
    path = [(np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]), 600.0), (np.array([[1.0, 1.0, 0.5]]), 300.0)]
    res = st.follow_path(path, monitor=lambda t, p, unc: seen.append((t, *p)) or False)
    t = np.array([s[0] for s in seen])
    # a report every poll_s of travel at each segment's feed, on the simulated clock
    assert not res.stopped and np.allclose(res.position, [1.0, 1.0, 0.5]) and np.allclose(res.end, [1.0, 1.0, 0.5])
    assert len(seen) == 10 + 10 + 10 and np.allclose(np.diff(t), 0.01) and t[-1] == pytest.approx(0.3)
    assert st.elapsed_s == pytest.approx(0.3) and st.path_mm == pytest.approx(2.5)
    np.testing.assert_allclose(res.track_position, np.array(seen)[:, 1:])
    # stopped: the deceleration along the segment under way, v^2 / 2a (10 mm/s, 200 mm/s^2)
    st2 = SimStage(poll_s=0.01)
    st2.connect()
    res = st2.follow_path([(np.array([[5.0, 0.0, 0.0]]), 600.0)], monitor=lambda t, p, unc: p[0] >= 1.0)
    assert res.stopped and res.position[0] == pytest.approx(1.0 + 10.0 ** 2 / (2 * min(st2.motion.accel_mm_s2)))

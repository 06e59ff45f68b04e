"""The paper's model: Table III, derivative checks, round trips, invariances."""
import math

import numpy as np
import pytest

import estimator as est
from estimator import ContactPrior, InsensibleError, RobotParams

deg = np.radians
PAPER = RobotParams.paper()
# Table III was computed with L = 55 mm, not Table II's 50 mm: its J11 = -L/2 cos 45 deg
# = -19.4454 gives L/2 = 27.5 (and d_1 = sqrt((L/2)^2 + 1) = 27.5182).
TABLE_III_L = 55.0

TABLE_III = {
    (90, 45): dict(
        J=[[-19.4454, 0], [19.4454, 0], [0, 0], [-0.7071, 0], [-0.7071, 0], [0, 0]],
        D=[27.5182, 0.0],
        U_sensible=[[-.7066, .7066, 0, -.0257, -.0257, 0]]),
    (30, 45): dict(
        J=[[-14.4304, -18.5690], [14.4304, -18.5690], [17.1741, 0], [-0.7071, 0.6124],
           [-0.7071, -0.6124], [0, -0.5000]],
        D=[26.6912, 26.2796],
        U_sensible=[[-.5406, .5406, .6434, -.0265, -.0265, 0],
                    [-.7066, -.7066, .0000, .0233, -.0233, -.0190]]),
}


@pytest.mark.parametrize("cfg", list(TABLE_III))
def test_table_iii(cfg):
    ref = TABLE_III[cfg]
    s = est.sensibility(deg(cfg), TABLE_III_L)
    np.testing.assert_allclose(s.jacobian, ref["J"], atol=5e-5)
    np.testing.assert_allclose(s.singular_values, ref["D"], atol=5e-5)
    assert s.rank == len(ref["U_sensible"])
    for k, col in enumerate(ref["U_sensible"]):
        u = s.U[:, k]
        sign = np.sign(u @ np.array(col))
        np.testing.assert_allclose(sign * u, col, atol=5e-5)
    np.testing.assert_allclose(np.abs(s.V), np.eye(2), atol=1e-12)


def test_table_ii_length_does_not_give_table_iii():
    s = est.sensibility(deg([90, 45]), PAPER.length_mm)
    assert abs(s.jacobian[0, 0] - (-19.4454)) > 1.0


def test_paper_params_second_moment():
    # I = pi/64 (0.889^4 - 0.762^4) mm^4
    assert PAPER.second_moment_mm4 == pytest.approx(math.pi / 64 * (0.889 ** 4 - 0.762 ** 4), rel=1e-15)
    assert PAPER.bending_stiffness_nmm2 == pytest.approx(62000 * 0.0141095, rel=1e-4)
    assert PAPER.kappa == 1.169 and math.degrees(PAPER.theta_c) == pytest.approx(15.21)


def fd_jacobian(f, psi, h=1e-6):
    cols = []
    for k in range(2):
        dp = np.zeros(2)
        dp[k] = h
        cols.append((f(psi + dp) - f(psi - dp)) / (2 * h))
    return np.stack(cols, axis=-1)


CONFIGS = deg(np.array([[60, 0], [30, 45], [45, 135], [75, -100], [10, 200], [89, 33]]))


@pytest.mark.parametrize("psi", CONFIGS)
def test_jq_is_derivative_of_joint_values(psi):
    # The printed eq (34) has kappa cos(delta_i) in column 0; the derivative of
    # eq (33) is kappa r cos(delta_i). This test fails for the printed form.
    fd = fd_jacobian(lambda p: est.joint_values(p, PAPER), psi)
    jq = est.jacobian_q_psi(psi, PAPER)
    np.testing.assert_allclose(jq, fd, rtol=1e-8, atol=1e-9)
    printed_col0 = PAPER.kappa * np.cos(psi[1] + np.arange(3) * 2 * np.pi / 3)
    assert np.max(np.abs(printed_col0 - fd[:, 0])) > 1.0


@pytest.mark.parametrize("psi", CONFIGS)
def test_gradient_is_derivative_of_energy(psi):
    # The printed eq (35) has (theta_L - theta_0)^3 in the delta component; the
    # derivative of eq (10) with (33) has (theta_L - theta_0)^2 there.
    fd = fd_jacobian(lambda p: np.array([est.elastic_energy(p, PAPER)]), psi)[0]
    grad = est.energy_gradient(psi, PAPER)
    np.testing.assert_allclose(grad, fd, rtol=1e-7, atol=1e-8)
    e = psi[0] - np.pi / 2
    printed_delta = grad[1] * e  # the printed form: one more factor (theta_L - theta_0)
    if abs(grad[1]) > 1e-6:
        assert abs(printed_delta - fd[1]) > 1e-3 * abs(fd[1])


@pytest.mark.parametrize("psi", CONFIGS)
def test_jx_position_rows_are_derivative_of_tip_position(psi):
    fd = fd_jacobian(lambda p: est.tip_position(p, 50.0), psi)
    np.testing.assert_allclose(est.jacobian_x_psi(psi, 50.0)[:3], fd, rtol=1e-7, atol=1e-7)


def _rot(psi):
    # bR_g = Rz(-delta) Ry(theta_0 - theta_L) Rz(delta)  (Appendix B)
    tl, d = psi
    def rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    b = np.pi / 2 - tl
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    return rz(-d) @ ry @ rz(d)


@pytest.mark.parametrize("psi", CONFIGS)
def test_jx_angular_rows_match_rotation_derivative(psi):
    R = _rot(psi)
    for k in range(2):
        h = 1e-6
        dp = np.zeros(2)
        dp[k] = h
        dR = (_rot(psi + dp) - _rot(psi - dp)) / (2 * h)
        W = dR @ R.T
        w = np.array([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(est.jacobian_x_psi(psi, 50.0)[3:, k], w, atol=1e-8)


def test_jx_accurate_near_straight_pose():
    # Reference: the same entries in 50-digit arithmetic.
    import mpmath as mp
    mp.mp.dps = 50
    L = 50.0
    for e in [1e-1, 1e-3, 1e-5, 1e-7, 1e-9, 1e-12, 0.0, -1e-6]:
        psi = np.array([np.pi / 2 + e, 0.3])
        J = est.jacobian_x_psi(psi, L)
        # theta_0 is the double nearest pi/2; the subtraction is exact (Sterbenz)
        E = mp.mpf(float(psi[0])) - mp.mpf(np.pi / 2)
        d = mp.mpf(0.3)
        if E == 0:
            a, b, c = mp.mpf(-0.5), mp.mpf(0), mp.mpf(0)
        else:
            a = (1 - mp.cos(E) - E * mp.sin(E)) / E ** 2
            b = (E * mp.cos(E) - mp.sin(E)) / E ** 2
            c = (mp.cos(E) - 1) / E
        ref = [L * mp.cos(d) * a, L * b, -L * mp.sin(d) * c, mp.cos(E) - 1]  # sin(theta_L) - 1 = cos(E) - 1
        got = [J[0, 0], J[2, 0], J[0, 1], J[5, 1]]
        for g, r in zip(got, ref):
            assert abs(g - float(r)) <= 1e-14 * max(1.0, abs(float(r))) + 4e-16 * L, (e, g, float(r))
        if e != 0.0:
            assert J[2, 0] != 0.0 and abs(J[2, 0] / float(ref[1]) - 1) < 1e-12


def test_eq7_limit_at_straight_pose():
    d = 0.7
    J = est.jacobian_x_psi([np.pi / 2, d], 50.0)
    ref = np.zeros((6, 2))
    ref[:, 0] = [-25 * np.cos(d), 25 * np.sin(d), 0, -np.sin(d), -np.cos(d), 0]
    np.testing.assert_allclose(J, ref, atol=1e-15)


def test_configuration_round_trip(rng):
    psi = np.stack([rng.uniform(deg(5), deg(85), 200), rng.uniform(-np.pi, np.pi, 200)], axis=-1)
    q = est.joint_values(psi, PAPER)
    back = est.configuration(q, PAPER)
    np.testing.assert_allclose(back[:, 0], psi[:, 0], atol=1e-12)
    np.testing.assert_allclose(np.angle(np.exp(1j * (back[:, 1] - psi[:, 1]))), 0, atol=1e-12)


def test_configuration_errors():
    with pytest.raises(ValueError, match="q1 \\+ q2 \\+ q3"):
        est.configuration([1.0, 1.0, 1.0], PAPER)
    with pytest.raises(ValueError, match="straight robot"):
        est.configuration([0.0, 0.0, 0.0], PAPER)
    with pytest.raises(ValueError, match="q must have shape"):
        est.configuration([0.0, 0.0], PAPER)


def _wrenches(rng, n):
    return np.concatenate([rng.normal(0, 0.5, (n, 3)), rng.normal(0, 5.0, (n, 3))], axis=1)


def test_actuation_forces_satisfy_equilibrium(rng):
    # eq (13): J_q^T tau + J_x^T W = grad E, and no homogeneous part.
    psi = CONFIGS
    W = _wrenches(rng, len(psi))
    tau = est.actuation_forces(psi, W, PAPER)
    jq = est.jacobian_q_psi(psi, PAPER)
    jx = est.jacobian_x_psi(psi, PAPER.length_mm)
    lhs = np.einsum("nij,ni->nj", jq, tau) + np.einsum("nij,ni->nj", jx, W)
    np.testing.assert_allclose(lhs, est.energy_gradient(psi, PAPER), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(tau.sum(axis=1), 0, atol=1e-10)


def test_round_trip_point_contact(rng):
    n = 500
    psi = np.stack([rng.uniform(deg(20), deg(80), n), rng.uniform(-np.pi, np.pi, n)], -1)
    normal, tangent = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    prior = ContactPrior.point_contact(normal, tangent)
    f = rng.normal(0, 0.5, (n, 1)) * normal + rng.normal(0, 0.5, (n, 1)) * tangent
    W = np.concatenate([f, np.zeros((n, 3))], axis=1)
    tau = est.actuation_forces(psi, W, PAPER)
    np.testing.assert_allclose(est.sense_wrench(psi, tau, PAPER, prior), W, atol=1e-9)
    np.testing.assert_allclose(est.normal_force(psi, tau, PAPER, prior), f @ normal, atol=1e-9)


def test_closed_form_equals_printed_eq20(rng):
    psi = CONFIGS[:5]
    prior = ContactPrior.point_contact([0.3, -1, 0.2], [1, 0.3, 0])
    tau = rng.normal(0, 2, (5, 3))
    fast = est.sense_wrench(psi, tau, PAPER, prior)
    lit = est.sense_wrench(psi, tau, PAPER, prior, method="eq20")
    np.testing.assert_allclose(fast, lit, rtol=1e-9, atol=1e-10)
    # a prior of full rank takes the general path; it must still satisfy eq (16)
    general = ContactPrior(np.diag([1, 2, 3, 4, 5, 6.0]), [0.1, 0, 0, 0, 0, 0])
    W = est.sense_wrench(psi, tau, PAPER, general)
    g = est.energy_gradient(psi, PAPER) - np.einsum("nij,ni->nj", est.jacobian_q_psi(psi, PAPER), tau)
    np.testing.assert_allclose(np.einsum("nij,ni->nj", est.jacobian_x_psi(psi, 50.0), W), g, atol=1e-9)


def test_sensible_part_without_prior_is_projection(rng):
    psi = deg(np.array([30.0, 45.0]))
    W = _wrenches(rng, 1)[0]
    tau = est.actuation_forces(psi, W, PAPER)
    s = est.sensibility(psi, PAPER.length_mm)
    # eq (26): W_sb = U I~ U^T W_e
    np.testing.assert_allclose(est.sense_wrench(psi, tau, PAPER), s.sensible @ (s.sensible.T @ W), atol=1e-9)


def test_common_mode_preload_invariance(rng):
    psi = CONFIGS
    prior = ContactPrior.point_contact([1, 0, 0], [0, 1, 0])
    tau = rng.normal(0, 2, (len(psi), 3))
    pre = rng.uniform(-20, 20, (len(psi), 1))
    a = est.sense_wrench(psi, tau, PAPER, prior)
    b = est.sense_wrench(psi, tau + pre, PAPER, prior)
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_tau_free_cancels_model_error(rng):
    # The real robot is 5 % stiffer with a different theta_c; tau_free taken on the
    # real robot removes its elastic term, the model-only estimate does not.
    real = PAPER.replace(youngs_modulus_mpa=PAPER.youngs_modulus_mpa * 1.05)
    psi = deg(np.array([[60.0, 0], [45, 135], [30, 45]]))
    prior = ContactPrior.point_contact([1, 0, 0], [0, 1, 0])
    W = np.zeros((3, 6))
    W[:, 0], W[:, 1] = 0.3, -0.2
    tau = est.actuation_forces(psi, W, real) + 7.0
    tau_free = est.actuation_forces(psi, np.zeros((3, 6)), real) + 7.0
    with_free = est.sense_wrench(psi, tau, PAPER, prior, tau_free=tau_free)
    model_only = est.sense_wrench(psi, tau, PAPER, prior)
    np.testing.assert_allclose(with_free, W, atol=1e-9)
    assert np.max(np.abs(model_only - W)) > 0.05


def test_batched_equals_one_by_one(rng):
    n = 40
    psi = np.stack([rng.uniform(deg(10), deg(89), n), rng.uniform(-np.pi, np.pi, n)], -1)
    tau = rng.normal(0, 2, (n, 3))
    tf = rng.normal(0, 2, (n, 3))
    prior = ContactPrior.point_contact([0, 1, 0], [1, 0, 0])
    for kw in ({}, {"prior": prior}, {"prior": prior, "tau_free": tf}):
        batch = est.sense_wrench(psi, tau, PAPER, **kw)
        for i in range(n):
            one = est.sense_wrench(psi[i], tau[i], PAPER, kw.get("prior"),
                                   None if "tau_free" not in kw else tf[i])
            np.testing.assert_allclose(batch[i], one, rtol=1e-12, atol=1e-12)
    # one shared configuration broadcast over readings, and a 2-D batch
    shared = est.sense_wrench(psi[0], tau, PAPER, prior)
    np.testing.assert_allclose(shared, est.sense_wrench(np.broadcast_to(psi[0], (n, 2)), tau, PAPER, prior), atol=1e-12)
    for kw in ({}, {"tau_free": tf}, {"tau_free": tf[0]}):   # the affine shared-configuration path
        for pr in (prior, None):
            got = est.sense_wrench(psi[0], tau, PAPER, pr, **kw)
            want = est.sense_wrench(np.broadcast_to(psi[0], (n, 2)), tau, PAPER, pr, **kw)
            np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    grid = est.sense_wrench(psi.reshape(4, 10, 2), tau.reshape(4, 10, 3), PAPER, prior)
    np.testing.assert_allclose(grid.reshape(n, 6), est.sense_wrench(psi, tau, PAPER, prior), atol=1e-12)
    np.testing.assert_allclose(est.joint_values(psi, PAPER)[3], est.joint_values(psi[3], PAPER))
    np.testing.assert_allclose(est.jacobian_x_psi(psi, 50)[7], est.jacobian_x_psi(psi[7], 50))


def test_straight_robot_normal_along_z_is_refused():
    prior = ContactPrior.point_contact([0, 0, 1], [1, 0, 0])
    with pytest.raises(InsensibleError, match="cannot be sensed.*theta_L = 90.000 deg"):
        est.normal_force([np.pi / 2, 0.0], [1.0, -0.5, -0.5], PAPER, prior)
    with pytest.raises(InsensibleError, match="rank deficient"):
        est.sense_wrench([np.pi / 2, 0.0], [1.0, -0.5, -0.5], PAPER, prior, method="eq20")
    s = est.sensibility([np.pi / 2, 0.0], 50.0, normal=[0, 0, 1])
    assert s.rank == 1 and s.normal_fraction == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("bad, match", [
    (dict(tau=[1.0, np.nan, 0.0]), "tau contains NaN"),
    (dict(tau=[1.0, np.inf, 0.0]), "tau contains NaN or inf"),
    (dict(tau=[1.0, 2.0]), r"tau must have shape \(\.\.\., 3\)"),
    (dict(psi=[0.5]), r"psi must have shape \(\.\.\., 2\)"),
    (dict(tau_free=[0, 0, np.nan]), "tau_free contains NaN"),
])
def test_bad_inputs_name_the_argument(bad, match):
    args = dict(psi=[1.0, 0.0], tau=[1.0, 0.0, -1.0], tau_free=None)
    args.update(bad)
    with pytest.raises(ValueError, match=match):
        est.sense_wrench(args["psi"], args["tau"], PAPER, ContactPrior.point_contact([1, 0, 0], [0, 1, 0]),
                         tau_free=args["tau_free"])


def test_prior_validation_and_normalisation():
    with pytest.raises(ValueError, match="normal is the zero vector"):
        ContactPrior.point_contact([0, 0, 0], [1, 0, 0])
    with pytest.raises(ValueError, match="tangent is parallel to normal"):
        ContactPrior.point_contact([0, 0, 2], [0, 0, -1])
    p = ContactPrior.point_contact([3, 0, 0], [1, 1, 0])
    np.testing.assert_allclose(p.normal, [1, 0, 0])
    np.testing.assert_allclose(p.tangent, [0, 1, 0])
    # Experiment I: normal/tangent in the XY plane give S_e = diag(0,0,1,1,1,1)
    np.testing.assert_allclose(p.selection, np.diag([0, 0, 1, 1, 1, 1.0]), atol=1e-15)
    with pytest.raises(ValueError, match="symmetric"):
        ContactPrior(np.triu(np.ones((6, 6))), np.zeros(6))


def test_params_validation():
    with pytest.raises(ValueError, match="tube_inner_mm"):
        RobotParams.from_tubes(50, 3, 62000, 0.8, 0.9)
    with pytest.raises(ValueError, match="length_mm"):
        RobotParams.from_tubes(-1, 3, 62000, 0.9, 0.8)


def test_screws_follow_eq31():
    s = est.sensibility(deg([90, 45]), TABLE_III_L)
    # Eq (31) reads u = [n; r x n + lambda n] (ray coordinates): U's column [0 0 1 0 0 0]
    # is a zero-pitch line along z (a pure force), [0 0 0 0 0 1] an infinite-pitch
    # screw (a pure moment). The paper's prose swaps the two pitch labels.
    cols = {tuple(np.round(np.abs(s.U[:, k]), 6)): s.screws[k] for k in range(6)}
    fz = cols[(0, 0, 1, 0, 0, 0)]
    mz = cols[(0, 0, 0, 0, 0, 1)]
    assert fz.pitch == 0.0 and np.allclose(fz.point, 0)
    assert math.isinf(mz.pitch)
    # every screw reassembles to its column
    for k in range(6):
        sc = s.screws[k]
        if math.isfinite(sc.pitch):
            u = sc.magnitude * np.concatenate([sc.direction, np.cross(sc.point, sc.direction) + sc.pitch * sc.direction])
            np.testing.assert_allclose(u, s.U[:, k], atol=1e-12)


def test_cvxpy_equals_closed_form_when_unconstrained(rng):
    psi = CONFIGS[:3]
    prior = ContactPrior.point_contact([1, 0, 0], [0, 1, 0])
    W = np.zeros((3, 6))
    W[:, 0] = [0.2, 0.4, 0.1]
    W[:, 1] = [0.05, -0.02, 0.0]
    tau = est.actuation_forces(psi, W, PAPER) + rng.normal(0, 1e-3, (3, 3))
    closed = est.sense_wrench(psi, tau, PAPER, prior)
    cvx = est.sense_wrench(psi, tau, PAPER, prior, method="cvxpy", unilateral=True, mu=1.0)
    np.testing.assert_allclose(cvx, closed, atol=1e-6)


def test_cvxpy_unilateral_constraint_active():
    psi = deg(np.array([60.0, 0.0]))
    prior = ContactPrior.point_contact([1, 0, 0], [0, 1, 0])
    W = np.array([-0.3, 0.1, 0, 0, 0, 0])      # a pull: f . n < 0
    tau = est.actuation_forces(psi, W, PAPER)
    closed = est.sense_wrench(psi, tau, PAPER, prior)
    np.testing.assert_allclose(closed, W, atol=1e-9)
    cvx = est.sense_wrench(psi, tau, PAPER, prior, method="cvxpy", unilateral=True)
    assert cvx[0] >= -1e-7
    # Reference: the same problem with f . n = 0 as an equality (the active set), by KKT.
    jx = est.jacobian_x_psi(psi, PAPER.length_mm)
    g = jx.T @ W
    se = prior.selection
    A = np.vstack([jx.T, np.r_[prior.normal, 0, 0, 0][None]])
    b = np.r_[g, 0.0]
    kkt = np.block([[2 * se, A.T], [A, np.zeros((3, 3))]])
    ref = np.linalg.lstsq(kkt, np.r_[np.zeros(6), b], rcond=None)[0][:6]
    np.testing.assert_allclose(cvx, ref, atol=1e-6)
    np.testing.assert_allclose(jx.T @ cvx, g, atol=1e-6)   # equilibrium still holds


def test_cvxpy_friction_cone_active():
    psi = deg(np.array([60.0, 0.0]))
    prior = ContactPrior.point_contact([1, 0, 0], [0, 1, 0])
    W = np.array([0.2, 0.3, 0, 0, 0, 0])       # tangential 1.5x normal
    tau = est.actuation_forces(psi, W, PAPER)
    cvx = est.sense_wrench(psi, tau, PAPER, prior, method="cvxpy", mu=0.5)
    f = cvx[:3]
    fn = f @ prior.normal
    assert np.linalg.norm(f - fn * prior.normal) <= 0.5 * fn + 1e-6
    assert np.linalg.norm(cvx[3:]) > 1e-4     # the excess shows as a moment
    loose = est.sense_wrench(psi, tau, PAPER, prior, method="cvxpy", mu=2.0)
    np.testing.assert_allclose(loose, W, atol=1e-6)


def test_inequalities_need_cvxpy():
    prior = ContactPrior.point_contact([1, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="method='cvxpy'"):
        est.sense_wrench([1.0, 0.0], [0, 0, 0], PAPER, prior, unilateral=True)


def test_sensibility_broadcasts(rng):
    psi = np.stack([rng.uniform(0.2, 1.5, 12), rng.uniform(-3, 3, 12)], -1).reshape(3, 4, 2)
    psi[0, 0] = [np.pi / 2, 0.4]
    b = est.sensibility(psi, 50.0, normal=[1, 0, 0])
    assert b.U.shape == (3, 4, 6, 6) and b.singular_values.shape == (3, 4, 2) and b.rank.shape == (3, 4)
    for i in range(3):
        for j in range(4):
            one = est.sensibility(psi[i, j], 50.0, normal=[1, 0, 0])
            np.testing.assert_allclose(b.singular_values[i, j], one.singular_values, atol=1e-12)
            np.testing.assert_allclose(b.U[i, j, :, : one.rank], one.sensible, atol=1e-10)
            np.testing.assert_allclose(b.V[i, j], one.V, atol=1e-12)
            assert b.rank[i, j] == one.rank
            assert b.normal_fraction[i, j] == pytest.approx(one.normal_fraction, abs=1e-12)
    assert b.rank[0, 0] == 1

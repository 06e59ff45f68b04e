"""Intrinsic force sensing, eqs (16)-(22): actuator forces tau -> external wrench."""
from __future__ import annotations

import math

import numpy as np

from . import _core
from ._checks import as_last_dim, as_unit_vector
from .params import RobotParams


class InsensibleError(ValueError):
    """The requested wrench (component) cannot be sensed at this configuration."""


class ContactPrior:
    """A priori contact knowledge for eq (19): weights S_e (6x6) and estimate W_se (6,).

    Parameters
    ----------
    selection : array_like, shape (6, 6)
        S_e, symmetric positive semi-definite; the wrench directions it penalises.
    wrench : array_like, shape (6,)
        W_se, [f (N); m (N mm)].
    normal, tangent : array_like, shape (3,), optional
        Surface normal n_n and tangent n_t in BDS (unit), kept for ``normal_force``.
    """

    def __init__(self, selection, wrench, normal=None, tangent=None):
        se = np.array(selection, dtype=float)
        if se.shape != (6, 6) or not np.all(np.isfinite(se)):
            raise ValueError(f"selection (S_e) must be a finite 6x6 matrix, got shape {se.shape}")
        if not np.allclose(se, se.T, atol=1e-12 * max(1.0, np.abs(se).max())):
            raise ValueError("selection (S_e) must be symmetric")
        evals, evecs = np.linalg.eigh(se)
        scale = max(1.0, float(np.abs(evals).max()))
        if evals.min() < -1e-12 * scale:
            raise ValueError(f"selection (S_e) must be positive semi-definite, smallest eigenvalue {evals.min():.3g}")
        self.selection = se
        self.wrench = as_last_dim(wrench, "wrench (W_se)", 6).reshape(6).copy()
        self.normal = None if normal is None else as_unit_vector(normal, "normal")
        self.tangent = None if tangent is None else as_unit_vector(tangent, "tangent")
        null = evecs[:, evals <= 1e-12 * scale]
        # A clean basis for the usual axis-aligned priors (keeps exact zeros exact).
        null[np.abs(null) < 1e-15] = 0.0
        self.null_basis = null                       # K: S_e K = 0, shape (6, k)
        self.sqrt_selection = (evecs * np.sqrt(np.clip(evals, 0, None))) @ evecs.T
        for arr in (self.selection, self.wrench, self.null_basis, self.sqrt_selection):
            arr.setflags(write=False)

    @classmethod
    def point_contact(cls, normal, tangent, c_n: float = 0.0, c_t: float = 0.0) -> "ContactPrior":
        """Point contact with friction, eq (21).

        S_e = blockdiag((n_t x n_n)(n_t x n_n)^T, I_3) and W_se = [c_t n_t + c_n n_n; 0]:
        no moment, and the force lies in the plane of the normal n_n and the tangent
        n_t (both in BDS). A tangent not perpendicular to the normal is made so
        (Gram-Schmidt); a tangent parallel to it is refused. (The printed eq (21)
        writes the off-diagonal block 0_{1x3}; it is 0_{3x3}.)
        """
        n = as_unit_vector(normal, "normal")
        t = as_unit_vector(tangent, "tangent")
        t = t - (t @ n) * n
        tn = float(np.linalg.norm(t))
        if tn < 1e-6:
            raise ValueError("tangent is parallel to normal; give a tangent in the surface plane")
        t = t / tn
        b = np.cross(t, n)
        se = np.zeros((6, 6))
        se[:3, :3] = np.outer(b, b)
        se[3:, 3:] = np.eye(3)
        w = np.concatenate([c_t * t + c_n * n, np.zeros(3)])
        return cls(se, w, normal=n, tangent=t)

    def __repr__(self):
        return (f"ContactPrior(rank(S_e)={6 - self.null_basis.shape[1]}, "
                f"normal={None if self.normal is None else self.normal.tolist()})")


def _generalized_force(tl, d, tau, tau_free, params, sc=None):
    """g = J_x^T W_e from eq (16): grad E - J_q^T tau, or J_q^T (tau_free - tau).

    A free-space reading at the same configuration obeys J_q^T tau_free = grad E
    (eq 13 with W_e = 0) for the *real* robot, so the difference cancels both the
    elastic-model error and any common-mode preload (J_q^T 1 = 0).
    """
    jq, grad = _core.jq_and_gradient(tl, d, params, gradient=tau_free is None, sc=sc)
    if tau_free is None:
        g_t, g_d = grad
        dt = (-tau[0], -tau[1], -tau[2])
    else:
        g_t = g_d = 0.0
        dt = (tau_free[0] - tau[0], tau_free[1] - tau[1], tau_free[2] - tau[2])
    g0 = g_t + jq[0][0] * dt[0] + jq[1][0] * dt[1] + jq[2][0] * dt[2]
    g1 = g_d + jq[0][1] * dt[0] + jq[1][1] * dt[1] + jq[2][1] * dt[2]
    return g0, g1


def _deg(x):
    return math.degrees(float(x))


def _sense_minimum_norm(jx, g0, g1, rcond):
    """W_sb = (J_x^T)^+ g: eq (17) with eta = 0, the sensible part alone."""
    a = sum(jx[j][0] * jx[j][0] for j in range(6))
    b = sum(jx[j][0] * jx[j][1] for j in range(6))
    c = sum(jx[j][1] * jx[j][1] for j in range(6))
    ia, ib, ic = _core.sym2_pinv(a, b, c, rcond)
    y0 = ia * g0 + ib * g1
    y1 = ib * g0 + ic * g1
    return [jx[j][0] * y0 + jx[j][1] * y1 for j in range(6)]


def _sense_two_unknowns(jx, g0, g1, prior, rcond, tl, d):
    """Eq (20) where S_e has a 2-D null space K (point contact, eq 21; Experiment I).

    The objective of (19) vanishes exactly on W = W_se + K gamma, and the equilibrium
    J_x^T W = g (eq 16) fixes gamma through the 2x2 system (J_x^T K) gamma =
    g - J_x^T W_se. When that system is regular the minimiser of (19) is unique, so it
    equals the closed form (20); when it is singular, (19) has no unique minimiser and
    the contact force cannot be sensed.
    """
    K, w = prior.null_basis, prior.wrench
    # the rows that enter the 2x2 solve (most priors are axis-aligned: exact zeros skipped)
    rows = [j for j in range(6) if K[j].any()]
    wrows = [j for j in range(6) if w[j] != 0.0]
    m00 = sum(jx[j][0] * K[j][0] for j in rows)
    m01 = sum(jx[j][0] * K[j][1] for j in rows)
    m10 = sum(jx[j][1] * K[j][0] for j in rows)
    m11 = sum(jx[j][1] * K[j][1] for j in rows)
    r0 = g0 - sum(jx[j][0] * w[j] for j in wrows)
    r1 = g1 - sum(jx[j][1] * w[j] for j in wrows)
    det = m00 * m11 - m01 * m10
    fro2 = m00 * m00 + m01 * m01 + m10 * m10 + m11 * m11
    bad = np.abs(det) <= rcond * fro2
    if bad.any():
        idx = np.unravel_index(int(np.argmax(bad)), np.shape(bad)) if np.ndim(bad) else ()
        tl_b = np.broadcast_to(tl, np.shape(bad))[idx]
        d_b = np.broadcast_to(d, np.shape(bad))[idx]
        raise InsensibleError(
            f"the contact force cannot be sensed at theta_L = {_deg(tl_b):.3f} deg, "
            f"delta = {_deg(d_b):.3f} deg (reading {tuple(int(i) for i in idx)}): a force in "
            "the prior's contact plane is reciprocal to both sensible twists (J_x^T f = 0), "
            "e.g. a force along z_b on the straight robot; bend the robot or change the normal")
    inv = 1.0 / det
    c0 = (m11 * r0 - m01 * r1) * inv
    c1 = (m00 * r1 - m10 * r0) * inv
    return [w[j] + K[j][0] * c0 + K[j][1] * c1 for j in range(6)]


def sense_wrench(psi, tau, params: RobotParams, prior: ContactPrior | None = None,
                 tau_free=None, *, method: str = "closed", unilateral: bool = False,
                 mu: float | None = None, rcond: float = 1e-9):
    """Sensed external wrench W_s = [f; m] on the end disk from actuator forces, eqs (16)-(22).

    Parameters
    ----------
    psi : array_like, shape (..., 2)
        Configuration [theta_L, delta], rad.
    tau : array_like, shape (..., 3)
        Measured actuator forces, N. Broadcasts against ``psi``: one configuration
        with many readings, or one configuration per reading.
    params : RobotParams
    prior : ContactPrior, optional
        The a priori knowledge of eq (19). Without one, the sensible part alone,
        W_sb = (J_x^T)^+ (grad E - J_q^T tau) (eq 17 with eta = 0).
    tau_free : array_like, shape (..., 3), optional
        Free-space reading at the same configuration: g = J_q^T (tau_free - tau)
        replaces grad E - J_q^T tau.
    method : {"closed", "eq20", "cvxpy"}
        "closed": eq (20) (for a prior whose S_e has a 2-D null space, by the
        equivalent 2x2 solve); "eq20": eq (20) literally, with pseudo-inverses;
        "cvxpy": eq (19) as a convex program, which also admits ``unilateral``
        (f . n >= 0) and a friction cone ``mu`` (|f_t| <= mu f . n).
    rcond : float
        Relative cut-off below which a system is treated as singular.

    Returns
    -------
    ndarray, shape (..., 6)
        [f (N); m (N mm)] in BDS, at the end-disk centre.

    Raises
    ------
    InsensibleError
        The prior does not determine the wrench at some configuration.
    """
    psi = as_last_dim(psi, "psi", 2)
    tau = as_last_dim(tau, "tau", 3)
    if tau_free is not None:
        tau_free = as_last_dim(tau_free, "tau_free", 3)
    if prior is not None and not isinstance(prior, ContactPrior):
        raise TypeError(f"prior must be a ContactPrior or None, got {type(prior).__name__}")
    if method not in ("closed", "eq20", "cvxpy"):
        raise ValueError(f"method must be 'closed', 'eq20' or 'cvxpy', got {method!r}")
    if (unilateral or mu is not None) and method != "cvxpy":
        raise ValueError("unilateral and mu are inequality constraints: use method='cvxpy'")
    if mu is not None and (not math.isfinite(mu) or mu < 0):
        raise ValueError(f"mu must be a non-negative friction coefficient, got {mu}")
    if (unilateral or mu is not None) and (prior is None or prior.normal is None):
        raise ValueError("unilateral and mu need a prior with a surface normal (ContactPrior.point_contact)")

    tl, d = psi[..., 0], psi[..., 1]
    tau_c = tuple(tau[..., i] for i in range(3))
    tf_c = None if tau_free is None else tuple(tau_free[..., i] for i in range(3))
    sc = _core._trig(d)   # sin/cos delta, shared by J_q, grad E and J_x
    g0, g1 = _generalized_force(tl, d, tau_c, tf_c, params, sc)

    if method == "closed" and (prior is None or prior.null_basis.shape[1] == 2):
        jx = _core.jx_components(tl, d, params.length_mm, sc)
        if prior is None:
            w = _sense_minimum_norm(jx, g0, g1, rcond)
        else:
            w = _sense_two_unknowns(jx, g0, g1, prior, rcond, tl, d)
        return np.stack(np.broadcast_arrays(*w), axis=-1)

    g = np.stack(np.broadcast_arrays(g0, g1), axis=-1)
    psi_b = np.broadcast_to(psi, g.shape[:-1] + (2,))
    if method == "cvxpy":
        from ._cvx import sense_cvxpy
        return sense_cvxpy(psi_b, g, params, prior, unilateral, mu)
    return _eq20(psi_b, g, params, prior, rcond)


def _eq20(psi, g, params, prior, rcond):
    """Eq (20) literally: eta = Omega^+ N^T S_e (W_se - W0), W_s = W0 + N eta."""
    from .kinematics import jacobian_x_psi
    jx = jacobian_x_psi(psi, params.length_mm)                  # (..., 6, 2)
    jxt_pinv = np.linalg.pinv(np.swapaxes(jx, -1, -2), rcond=rcond)  # (..., 6, 2)
    w0 = (jxt_pinv @ g[..., None])[..., 0]
    if prior is None:
        return w0
    n = np.eye(6) - jxt_pinv @ np.swapaxes(jx, -1, -2)
    se = prior.selection
    omega = np.swapaxes(n, -1, -2) @ se @ n
    rank_n = np.linalg.matrix_rank(n, hermitian=True)
    rank_o = np.linalg.matrix_rank(omega, rtol=rcond, hermitian=True)
    if np.any(rank_o < rank_n):
        idx = np.unravel_index(int(np.argmax(rank_o < rank_n)), np.shape(rank_o)) if np.ndim(rank_o) else ()
        p = psi[idx]
        raise InsensibleError(
            f"the prior does not determine the wrench at theta_L = {_deg(p[0]):.3f} deg, "
            f"delta = {_deg(p[1]):.3f} deg: S_e leaves {int(np.ravel(rank_n - rank_o)[0])} "
            "insensible direction(s) free (Omega of eq 20 is rank deficient)")
    rhs = np.swapaxes(n, -1, -2) @ (se @ (prior.wrench - w0)[..., None])
    eta = np.linalg.pinv(omega, rcond=rcond, hermitian=True) @ rhs
    return w0 + (n @ eta)[..., 0]


def normal_force(psi, tau, params: RobotParams, prior: ContactPrior, tau_free=None, **kwargs):
    """Normal resistance force f_s . n_n of the sensed wrench, N, shape (...).

    Positive when the tissue pushes back on the robot (n_n is the tissue's outward
    normal, in BDS). ``prior`` must carry a normal (``ContactPrior.point_contact``);
    the remaining keywords go to ``sense_wrench``.
    """
    if not isinstance(prior, ContactPrior) or prior.normal is None:
        raise ValueError("normal_force needs prior=ContactPrior.point_contact(normal, tangent)")
    w = sense_wrench(psi, tau, params, prior, tau_free, **kwargs)
    n = prior.normal
    return w[..., 0] * n[0] + w[..., 1] * n[1] + w[..., 2] * n[2]


def contact_plane_conditioning(psi, normal, tangent, length_mm):
    """How well eq (21)'s contact plane is observed: sigma_min(J_v^T [n_n n_t]) / sigma_max(J_v).

    A point contact with friction has two unknowns, the force along the normal n_n and
    along the tangent n_t (eq 21); the three actuator forces observe a force f only
    through J_x^T [f; 0] = J_v^T f (eq 16, J_v the translational rows of eq 6's J_x), two
    numbers. The two unknowns are told apart when the 2x2 matrix J_v^T [n_n n_t] is
    regular; its smallest singular value, against the largest the pose has for any
    force (sigma_max of J_v), is 1 for a plane sensed as well as the pose senses
    anything and 0 when the plane holds a force reciprocal to both sensible twists
    (``sense_wrench`` then raises ``InsensibleError``). Its inverse is the worst
    amplification of reading noise into the plane's two forces, against the pose's best.

    Parameters
    ----------
    psi : array_like, shape (..., 2)
        [theta_L, delta], rad.
    normal, tangent : array_like, shape (3,)
        n_n and n_t in BDS (the tangent is made perpendicular to the normal).
    length_mm : float
        Backbone length L, mm.

    Returns
    -------
    ndarray, shape (...)
        In [0, 1], dimensionless.
    """
    from .kinematics import jacobian_x_psi
    n = as_unit_vector(normal, "normal")
    t = as_unit_vector(tangent, "tangent")
    t = t - (t @ n) * n
    if np.linalg.norm(t) < 1e-6:
        raise ValueError("tangent is parallel to normal; give a tangent in the surface plane")
    t = t / np.linalg.norm(t)
    jv = jacobian_x_psi(as_last_dim(psi, "psi", 2), length_mm)[..., :3, :]      # (..., 3, 2)
    m = np.swapaxes(jv, -1, -2) @ np.stack([n, t], axis=-1)                  # (..., 2, 2)
    s_plane = np.linalg.svd(m, compute_uv=False)[..., 1]
    s_best = np.linalg.svd(jv, compute_uv=False)[..., 0]
    return np.where(s_best > 0, s_plane / np.where(s_best > 0, s_best, 1.0), 0.0)

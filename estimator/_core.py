"""Component-wise model shared by the public functions.

Every function here takes theta_L and delta as numpy arrays (any broadcastable shapes)
and returns tuples of components: one broadcasting path, each matrix entry an array over
the readings (a batch of a million readings is a few dozen array operations).
"""
from __future__ import annotations

import math

import numpy as np

from .params import BETA, THETA_0, RobotParams

# Below this |theta_L - theta_0| (rad) the arc terms use their Taylor series: the direct
# forms of b(e) lose ~eps/e^2 of relative accuracy by cancellation (e cos e ~ sin e).
# At 0.25 the direct form is still good to ~4e-15 and the series (to e^15) to ~1e-17.
SERIES_BELOW = 0.25
_NTERMS = 8

_COS_D = (1.0, math.cos(BETA), math.cos(2 * BETA))
_SIN_D = (0.0, math.sin(BETA), math.sin(2 * BETA))


def _series_a(e):
    # a(e) = (1 - cos e - e sin e)/e^2 = sum_k>=1 (-1)^k (2k-1)/(2k)! e^(2k-2)
    e2 = e * e
    out, p = 0.0, 1.0
    for k in range(1, _NTERMS + 1):
        out = out + (-1) ** k * (2 * k - 1) / math.factorial(2 * k) * p
        p = p * e2
    return out


def _series_b(e):
    # b(e) = (e cos e - sin e)/e^2 = sum_k>=1 (-1)^k 2k/(2k+1)! e^(2k-1)
    e2 = e * e
    out, p = 0.0, e
    for k in range(1, _NTERMS + 1):
        out = out + (-1) ** k * (2 * k) / math.factorial(2 * k + 1) * p
        p = p * e2
    return out


def _series_c(e):
    # c(e) = (cos e - 1)/e = sum_k>=1 (-1)^k e^(2k-1)/(2k)!
    e2 = e * e
    out, p = 0.0, e
    for k in range(1, _NTERMS + 1):
        out = out + (-1) ** k / math.factorial(2 * k) * p
        p = p * e2
    return out


def arc_terms(e):
    """The three shape functions of eq (6) in e = theta_L - theta_0 (rad), and sin e and
    1 - cos e, as (a, b, c, sin_e, one_minus_cos_e).

    With s_thetaL = cos e and c_thetaL = -sin e, eq (6) reads
    J11 = L c_delta a(e), J31 = L b(e), J12 = -L s_delta c(e) with
    a = (1 - cos e - e sin e)/e^2, b = (e cos e - sin e)/e^2, c = (cos e - 1)/e.
    1 - cos e is written 2 sin^2(e/2) so no term cancels near the straight pose, and
    for |e| < SERIES_BELOW the series are used; at e = 0 they give eq (7).
    """
    shape = np.shape(e)
    e = np.atleast_1d(np.asarray(e, dtype=float))   # 1-d at least: the series go in by mask
    h = np.sin(0.5 * e)
    omc = 2.0 * h * h
    se = np.sin(e)
    ce = 1.0 - omc
    small = np.abs(e) < SERIES_BELOW
    es = np.where(small, 1.0, e)
    inv = 1.0 / es
    inv2 = inv * inv
    a = (omc - e * se) * inv2
    b = (e * ce - se) * inv2
    c = -omc * inv
    if small.any():
        # series only where needed: evaluating them everywhere would triple the cost
        es_small = e[small]
        a[small], b[small], c[small] = _series_a(es_small), _series_b(es_small), _series_c(es_small)
    return tuple(v.reshape(shape) for v in (a, b, c, se, omc))


def _trig(x):
    return np.sin(x), np.cos(x)


def jx_components(tl, d, length, sc=None):
    """The 12 entries of J_x_psi, eq (6)/(7), row-major ((J11, J12), ..., (J61, J62)).

    ``sc`` = (sin delta, cos delta) when the caller has them already.
    """
    e = tl - THETA_0
    a, b, c, se, omc = arc_terms(e)
    sd, cd = _trig(d) if sc is None else sc
    c_tl = -se                       # cos(theta_L)
    s_tl_m1 = -omc                   # sin(theta_L) - 1, without cancellation
    zero = 0.0 * e
    return ((length * cd * a, -length * sd * c),
            (-length * sd * a, -length * cd * c),
            (length * b, zero),
            (-sd + zero, cd * c_tl),
            (-cd + zero, -sd * c_tl),
            (zero, s_tl_m1))


def bend_commanded(tl, p: RobotParams):
    """e' = kappa theta_L - theta_c - theta_0, the bend the actuators are driven to (eq 33)."""
    return p.kappa * tl - p.theta_c - THETA_0


def _delta_i(d, sc=None):
    sd, cd = _trig(d) if sc is None else sc
    # cos(d + i beta), sin(d + i beta) by the angle-sum rule: one sin/cos pair for all i.
    cos_i = tuple(cd * _COS_D[i] - sd * _SIN_D[i] for i in range(3))
    sin_i = tuple(sd * _COS_D[i] + cd * _SIN_D[i] for i in range(3))
    return cos_i, sin_i


def jq_and_gradient(tl, d, p: RobotParams, *, gradient=True, sc=None):
    """``jq_components`` and the energy gradient together, sharing the trigonometry."""
    ep = bend_commanded(tl, p)
    cos_i, sin_i = _delta_i(d, sc)
    r = p.pitch_radius_mm
    jq = tuple((p.kappa * r * cos_i[i], -r * ep * sin_i[i]) for i in range(3))
    if not gradient:
        return jq, None
    return jq, _gradient(tl - THETA_0, ep, cos_i, sin_i, p)


def _gradient(e, ep, cos_i, sin_i, p):
    L, r, ei = p.length_mm, p.pitch_radius_mm, p.bending_stiffness_nmm2
    inv = tuple(1.0 / (L + r * cos_i[i] * ep) for i in range(3))
    s_inv = inv[0] + inv[1] + inv[2]
    s_cos = cos_i[0] * inv[0] * inv[0] + cos_i[1] * inv[1] * inv[1] + cos_i[2] * inv[2] * inv[2]
    s_sin = sin_i[0] * inv[0] * inv[0] + sin_i[1] * inv[1] * inv[1] + sin_i[2] * inv[2] * inv[2]
    g_t = e * (ei / L + ei * s_inv) - 0.5 * e * e * ei * r * p.kappa * s_cos
    g_d = 0.5 * e * e * ei * r * ep * s_sin
    return g_t, g_d


def jq_components(tl, d, p: RobotParams):
    """Rows (dq_i/dtheta_L, dq_i/ddelta) of J_q_psi, derived from eq (33).

    The printed eq (34) has kappa cos(delta_i) in the first column; differentiating
    q_i = r cos(delta_i) (kappa theta_L - theta_c - theta_0) gives kappa r cos(delta_i).
    The printed form drops r (it is not even dimensionally a length).
    """
    ep = bend_commanded(tl, p)
    cos_i, sin_i = _delta_i(d)
    r = p.pitch_radius_mm
    return tuple((p.kappa * r * cos_i[i], -r * ep * sin_i[i]) for i in range(3))


def joint_components(tl, d, p: RobotParams):
    """q_i = r cos(delta_i) (kappa theta_L - theta_c - theta_0), eq (33) (eq (1) when
    kappa = 1, theta_c = 0), mm."""
    ep = bend_commanded(tl, p)
    cos_i, _ = _delta_i(d)
    return tuple(p.pitch_radius_mm * cos_i[i] * ep for i in range(3))


def energy_and_gradient(tl, d, p: RobotParams, *, gradient=True):
    """Elastic energy eq (10) with L_i from eq (33), N mm, and its gradient (N mm/rad).

    The gradient is differentiated from that energy. The printed eq (35) has
    (theta_L - theta_0)^3 in the delta component, on top of the factor
    (kappa theta_L - theta_c - theta_0) that comes from dL_i/ddelta: the derivative of
    (theta_L - theta_0)^2 sum E_s I_s / (2 L_i) has (theta_L - theta_0)^2 there, and the
    printed form double counts one bend factor (it reduces to the uncorrected gradient
    after (14) only because e' = e when kappa = 1, theta_c = 0).
    """
    e = tl - THETA_0
    ep = bend_commanded(tl, p)
    cos_i, sin_i = _delta_i(d)
    L, r, ei = p.length_mm, p.pitch_radius_mm, p.bending_stiffness_nmm2
    s_inv = sum(1.0 / (L + r * cos_i[i] * ep) for i in range(3))
    energy = e * e * 0.5 * (ei / L + ei * s_inv)
    if not gradient:
        return energy, None
    return energy, _gradient(e, ep, cos_i, sin_i, p)


def sym2_pinv(a, b, c, rcond):
    """Pseudo-inverse of the symmetric PSD 2x2 [[a, b], [b, c]] as (ia, ib, ic).

    Full inverse when lambda_min / lambda_max > rcond^2 (rcond on singular values of
    the factor, like numpy.linalg.pinv); otherwise the rank-1 pinv G / trace(G)^2.
    """
    det = a * c - b * b
    tr = a + c
    full = det > rcond * rcond * tr * tr
    safe_det = np.where(full, det, 1.0)
    safe_tr2 = np.where(tr == 0.0, 1.0, tr * tr)
    return (np.where(full, c / safe_det, a / safe_tr2),
            np.where(full, -b / safe_det, b / safe_tr2),
            np.where(full, a / safe_det, c / safe_tr2))

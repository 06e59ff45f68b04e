"""Statics: elastic energy, its gradient and the actuation forces, eqs (10)-(15), (35)."""
from __future__ import annotations

import numpy as np

from . import _core
from ._checks import as_last_dim
from .kinematics import split_psi
from .params import RobotParams


def elastic_energy(psi, params: RobotParams):
    """Elastic energy of the bent backbones, eq (10) with L_i from eq (33), N mm, shape (...).

    E = (theta_L - theta_0)^2 (E_p I_p / (2L) + sum_i E_s I_s / (2 L_i)).
    """
    _, tl, d = split_psi(psi)
    energy, _ = _core.energy_and_gradient(tl, d, params, gradient=False)
    return np.asarray(energy)


def energy_gradient(psi, params: RobotParams):
    """Gradient of eq (10) with eq (33) with respect to psi, N mm / rad, shape (..., 2).

    The delta component is differentiated from the energy; the printed eq (35) carries
    one factor (theta_L - theta_0) too many (see ``estimator._core.energy_and_gradient``).
    """
    _, tl, d = split_psi(psi)
    _, grad = _core.energy_and_gradient(tl, d, params)
    return np.stack(np.broadcast_arrays(*grad), axis=-1)


def actuation_forces(psi, wrench, params: RobotParams, *, rcond: float = 1e-12):
    """Actuation forces tau, eq (15): tau = J_q (J_q^T J_q)^+ (grad E - J_x^T W_e), N.

    Parameters
    ----------
    psi : array_like, shape (..., 2)
        [theta_L, delta], rad.
    wrench : array_like, shape (..., 6)
        External wrench on the end disk [f; m], N and N mm, in BDS.
    rcond : float
        Relative singular-value cut-off of the pseudo-inverse; J_q loses its delta
        column at the commanded straight pose, where (15)'s inverse becomes a pinv.

    Returns
    -------
    ndarray, shape (..., 3)
        tau in N, with no homogeneous (common-mode) component: sum(tau) = 0.
    """
    psi, tl, d = split_psi(psi)
    w = as_last_dim(wrench, "wrench", 6)
    w = [w[..., j] for j in range(6)]
    jx = _core.jx_components(tl, d, params.length_mm)
    jq = _core.jq_components(tl, d, params)
    _, (g_t, g_d) = _core.energy_and_gradient(tl, d, params)
    # rhs = grad E - J_x^T W
    r0 = g_t - sum(jx[j][0] * w[j] for j in range(6))
    r1 = g_d - sum(jx[j][1] * w[j] for j in range(6))
    a = sum(jq[i][0] * jq[i][0] for i in range(3))
    b = sum(jq[i][0] * jq[i][1] for i in range(3))
    c = sum(jq[i][1] * jq[i][1] for i in range(3))
    ia, ib, ic = _core.sym2_pinv(a, b, c, rcond)
    y0 = ia * r0 + ib * r1
    y1 = ib * r0 + ic * r1
    tau = [jq[i][0] * y0 + jq[i][1] * y1 for i in range(3)]
    return np.stack(np.broadcast_arrays(*tau), axis=-1)

"""Eq (19) as a convex program (cvxpy), with the inequality constraints the closed form
cannot take: a unilateral contact (f . n >= 0) and a Coulomb friction cone."""
from __future__ import annotations

import numpy as np

from .kinematics import jacobian_x_psi


def sense_cvxpy(psi, g, params, prior, unilateral, mu):
    """Solve min (W - W_se)^T S_e (W - W_se) s.t. J_x^T W = g (eq 19) per reading.

    One parametrised problem (DPP) is built and re-solved for every reading.
    Without a prior the objective is |W|^2, i.e. the minimum-norm wrench of eq (17).
    """
    import cvxpy as cp

    jx = jacobian_x_psi(psi, params.length_mm)
    shape = g.shape[:-1]
    jx_f = jx.reshape(-1, 6, 2)
    g_f = g.reshape(-1, 2)
    A = cp.Parameter((2, 6))
    b = cp.Parameter(2)
    W = cp.Variable(6)
    if prior is None:
        objective = cp.sum_squares(W)
    else:
        objective = cp.sum_squares(prior.sqrt_selection @ (W - prior.wrench))
    cons = [A @ W == b]
    if unilateral or mu is not None:
        n = prior.normal
        fn = n @ W[:3]
        cons.append(fn >= 0)
        if mu is not None:
            cons.append(cp.norm(W[:3] - cp.multiply(fn, n)) <= mu * fn)
    problem = cp.Problem(cp.Minimize(objective), cons)
    out = np.empty((jx_f.shape[0], 6))
    for i in range(jx_f.shape[0]):
        A.value = jx_f[i].T
        b.value = g_f[i]
        problem.solve()
        if problem.status not in ("optimal", "optimal_inaccurate"):
            raise ValueError(
                f"eq (19) with the contact constraints has no solution at reading {i} "
                f"(solver status {problem.status!r}): the measured forces are not consistent "
                "with a unilateral/frictional contact")
        out[i] = W.value
    return out.reshape(shape + (6,))

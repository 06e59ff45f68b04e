"""sense_wrench throughput against a naive per-reading loop (a numpy.linalg.pinv each).

Target: 10^6 readings with per-reading configurations >= 1e6 readings/s on one core (a
scan takes one estimate per second of stage motion; the batch is what analyses need).
One shared configuration and a single-reading call are reported, with no target: the
estimator has one broadcasting path and no branch for either.
"""
from __future__ import annotations

import os
import sys

import numpy as np

import estimator as est

from ._common import best_time, report


def naive_sense(psi, tau, params, prior):
    """The textbook eq (20) per reading: pinv of J_x^T, N, Omega^+ (the baseline)."""
    out = np.empty((len(tau), 6))
    se, wse = prior.selection, prior.wrench
    for i in range(len(tau)):
        jx = est.jacobian_x_psi(psi[i], params.length_mm)
        jq = est.jacobian_q_psi(psi[i], params)
        g = est.energy_gradient(psi[i], params) - jq.T @ tau[i]
        p = np.linalg.pinv(jx.T)
        w0 = p @ g
        n = np.eye(6) - p @ jx.T
        om = n.T @ se @ n
        eta = np.linalg.pinv(om) @ n.T @ se @ (wse - w0)
        out[i] = w0 + n @ eta
    return out


def main(quick: bool = False) -> bool:
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_setaffinity") else None
    if cpus:
        os.sched_setaffinity(0, {min(cpus)})     # the targets are per core
    try:
        return _run(quick)
    finally:
        if cpus:
            os.sched_setaffinity(0, cpus)


def _run(quick: bool) -> bool:
    rng = np.random.default_rng(1)
    params = est.RobotParams.paper()
    prior = est.ContactPrior.point_contact([1, 0, 0], [0, 1, 0])
    n = 100_000 if quick else 1_000_000
    psi = np.stack([rng.uniform(0.3, 1.4, n), rng.uniform(-np.pi, np.pi, n)], -1)
    tau = rng.normal(0, 2, (n, 3))
    m = 2000
    t_naive = best_time(lambda: naive_sense(psi[:m], tau[:m], params, prior), repeat=2) / m
    rate_naive = 1 / t_naive
    ref = naive_sense(psi[:50], tau[:50], params, prior)
    assert np.allclose(est.sense_wrench(psi[:50], tau[:50], params, prior), ref, atol=1e-9)

    print(f"estimator: sense_wrench, point-contact prior, {n:.0e} readings (naive loop {rate_naive:.3g}/s)")
    ok = True
    t = best_time(lambda: est.sense_wrench(psi, tau, params, prior), repeat=3)
    r = n / t
    ok &= report("per-reading configurations", f"{r:.3g} readings/s", f"{rate_naive:.3g}/s",
                 r / rate_naive, ">= 1e6/s", r >= 1e6)
    t = best_time(lambda: est.sense_wrench(psi[0], tau, params, prior), repeat=3)
    r = n / t
    report("one shared configuration", f"{r:.3g} readings/s", f"{rate_naive:.3g}/s",
           r / rate_naive, "(reported)", True)
    p1, t1 = psi[0].copy(), tau[0].copy()
    t = best_time(lambda: est.sense_wrench(p1, t1, params, prior), repeat=5, number=2000)
    report("single-reading call", f"{t * 1e6:.2f} us", f"{t_naive * 1e6:.1f} us",
           t_naive / t, "(reported)", True)
    return ok


if __name__ == "__main__":
    sys.exit(0 if main("--quick" in sys.argv) else 1)

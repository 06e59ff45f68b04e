"""Maps from scattered points at the sizes continuous palpation gives: the local posterior
against the exact one.

    python -m benchmarks.scattered [--quick]

The points lie as a sliding scan leaves its estimates: along raster lines 0.5 mm apart
over a 66 x 26 mm field (the size of a public continuous-palpation record), a stiff
bump of 3 mm on a 0.2 N/mm background with 0.01 N/mm noise, mapped at the default
0.1 mm spacing by ``maps.scattered.build_scattered_map`` with every default (the
hyperparameters fitted; exact posterior up to ``EXACT_POINTS`` points, local beyond).

1. Accuracy, on sets the exact posterior can still take (1000 and 2000 points, the same
   fitted hyperparameters for both): the largest difference of the local mean from the
   exact one, in units of the noise sigma_n, and of the standard deviation, relative.
   The baseline is the exact posterior itself, timed in the same run.
2. Cost growth: time and peak memory (tracemalloc) of the whole map from 3,000 to
   100,000 points, and the growth exponent between the ends (the exact posterior's is 3).

Targets: the local mean within 0.2 sigma_n and the standard deviation within 3 % of the
exact ones; 10^5 points mapped in under a minute in under 512 MiB, and the time growing
no faster than n^1.2.
"""
from __future__ import annotations

import sys
import time
import tracemalloc

import numpy as np

from ._common import report

FIELD_MM = (66.0, 26.0)
LINE_MM = 0.5


def sliding_points(n: int, seed: int = 11):
    """``n`` estimates along raster lines LINE_MM apart (0.05 mm off the line, as a tip
    drags), their stiffness: (X (n, 2) mm, values (n,) N/mm)."""
    rng = np.random.default_rng(seed)
    lines = np.arange(0.0, FIELD_MM[1] + 1e-9, LINE_MM)
    per = max(2, n // len(lines))
    X = np.concatenate([np.column_stack([np.sort(rng.uniform(0.0, FIELD_MM[0], per)),
                                         np.full(per, yy) + rng.normal(0.0, 0.05, per)]) for yy in lines])
    v = 0.2 + 0.3 * np.exp(-((X[:, 0] - 30.0) ** 2 + (X[:, 1] - 12.0) ** 2) / (2 * 3.0 ** 2))
    return X, v + rng.normal(0.0, 0.01, len(X))


def _accuracy(n: int) -> dict:
    from maps.scattered import fit_hyperparameters, local_posterior, posterior
    X, v = sliding_points(n)
    X, v = X[X[:, 0] < 30.0], v[X[:, 0] < 30.0]   # a denser half field: the exact posterior's reach
    hyper = fit_hyperparameters(X, v)
    G = np.column_stack([a.ravel() for a in np.meshgrid(np.arange(0.0, 30.0, 0.1), np.arange(0.0, 26.0, 0.1))])
    t0 = time.perf_counter()
    m0, s0 = posterior(hyper, X, v, G)
    t_exact = time.perf_counter() - t0
    t0 = time.perf_counter()
    m1, s1 = local_posterior(hyper, X, v, G)
    t_local = time.perf_counter() - t0
    return {"n": len(X), "dm": float(np.max(np.abs(m1 - m0)) / hyper.noise), "ds": float(np.max(np.abs(s1 / s0 - 1))),
            "t_exact": t_exact, "t_local": t_local}


def _cost(n: int) -> dict:
    from maps.scattered import build_scattered_map
    X, v = sliding_points(n)
    tracemalloc.start()
    t0 = time.perf_counter()
    m = build_scattered_map(X[:, 0], X[:, 1], v, spacing_mm=0.1)
    dt = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    return {"n": len(X), "s": dt, "mib": peak, "how": m.metadata["gp_posterior"], "shape": m.stiffness.shape}


def main(quick: bool = False, argv=None) -> bool:
    print("scattered: maps of 10^3-10^5 scattered points (the local Gaussian-process posterior)")
    ok = True
    for n in ((2200,) if quick else (2200, 4400)):
        a = _accuracy(n)
        print(f"  {a['n']} points: exact {a['t_exact']:.1f} s, local {a['t_local']:.1f} s")
        ok &= report(f"local mean off the exact, {a['n']} pts", f"{a['dm']:.3f} sigma_n", "exact posterior",
                     a["t_exact"] / max(a["t_local"], 1e-9), "<= 0.2 sigma_n", a["dm"] <= 0.2)
        ok &= report(f"local sd off the exact, {a['n']} pts", f"{100 * a['ds']:.2f} %", "exact posterior",
                     a["t_exact"] / max(a["t_local"], 1e-9), "<= 3 %", a["ds"] <= 0.03)
    sizes = (3000, 30000) if quick else (3000, 10000, 30000, 100000)
    runs = [_cost(n) for n in sizes]
    for r in runs:
        print(f"  {r['n']:>7} points -> a {r['shape'][1]} x {r['shape'][0]} map ({r['how']} posterior): "
              f"{r['s']:.1f} s, peak {r['mib']:.0f} MiB")
    first, last = runs[0], runs[-1]
    growth = np.log(last["s"] / first["s"]) / np.log(last["n"] / first["n"])
    ok &= report(f"map of {last['n']} points", f"{last['s']:.1f} s", f"{first['n']} pts {first['s']:.1f} s",
                 last["s"] / first["s"], "< 60 s", last["s"] < 60.0)
    ok &= report(f"peak memory, {last['n']} points", f"{last['mib']:.0f} MiB", f"{first['n']} pts {first['mib']:.0f} MiB",
                 last["mib"] / first["mib"], "< 512 MiB", last["mib"] < 512)
    ok &= report("time growth exponent", f"n^{growth:.2f}", "exact n^3", growth / 3.0, "<= n^1.2", growth <= 1.2)
    return ok


if __name__ == "__main__":
    sys.exit(0 if main(quick="--quick" in sys.argv) else 1)

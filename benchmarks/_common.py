"""Shared helpers: best-of-N wall-clock timing and a uniform report line."""
from __future__ import annotations

import time


def best_time(fn, repeat: int = 5, number: int = 1) -> float:
    """Best of ``repeat`` timings of ``number`` calls, seconds per call."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def report(name: str, figure: str, baseline: str, ratio: float, target: str, ok: bool) -> bool:
    print(f"  {name:<38} {figure:>22}   baseline {baseline:>18}   ratio {ratio:>9.1f}x   "
          f"target {target:<18} {'PASS' if ok else 'FAIL'}")
    return ok

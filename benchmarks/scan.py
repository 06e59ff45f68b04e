"""Per-point cost of a simulated scan at time_scale 0 (procedure, engine, rig, estimation,
durable recording) at 3,000 points, for the surface search (the default) and the fixed
surface, beside a bare loop of durable h5py appends of the same rows.

Targets: the simulated rig stands in for the bench in the demo and the tests, so a point
must run at least 300 times faster than on the bench (1.5 s a point searching, 1.15 s
fixed): <= 5 ms per point with the search's ~50 readings in guarded moves, <= 3 ms with
the fixed surface's ~25. (The 1 ms per point of the first version was for a procedure of
21 readings and no guarded moves.)
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ._common import report


def h5py_append_loop(path: Path, n: int) -> float:
    """The baseline: the same rows appended to resizable h5py datasets, flushed and
    fsync'd per point (what a naive durable recorder does). Seconds per point."""
    import h5py
    fields = {"time": (), "tau_free": (3,), "tau_contact": (3,), "force": (3,), "moment": (3,), "normal_force": (),
              "stiffness": (), "flags": ()}
    row = {k: np.ones(s) for k, s in fields.items()}
    with h5py.File(path, "w") as f:
        g = f.create_group("entry/samples")
        ds = {k: g.create_dataset(k, shape=(0,) + s, maxshape=(None,) + s, chunks=(256,) + s, dtype="<f8")
              for k, s in fields.items()}
        fd = os.open(path, os.O_RDONLY)
        t0 = time.perf_counter()
        for i in range(n):
            for k, d in ds.items():
                d.resize(i + 1, axis=0)
                d[i] = row[k]
            f.flush()
            os.fsync(fd)
        dt = time.perf_counter() - t0
        os.close(fd)
    return dt / n


def _per_point(cfg, d: Path, name: str) -> tuple[float, float, int]:
    """(seconds per point, seconds of the final map, points) of one simulated scan."""
    from palpation.analysis import finish_map
    from palpation.run import run_scan
    out = d / f"{name}.h5"
    t0 = time.perf_counter()
    res = run_scan(cfg, out, save_picture=False, progress_stream=open(os.devnull, "w"))
    total = time.perf_counter() - t0
    # the map and detection at the end are not per point: time them apart
    t1 = time.perf_counter()
    finish_map(out, cfg)
    t_map = time.perf_counter() - t1
    return (total - t_map) / res.points_total, t_map, res.points_total


def main(quick: bool = False) -> bool:
    from palpation import config
    from palpation.run import run_scan

    n_target = 600 if quick else 3000
    cfg = config.defaults().updated(scan={"x_mm": [0.0, 59.0], "y_mm": [0.0, n_target / 60 - 1.0]},
                                    sim_phantom={"size_mm": [62.0, 52.0, 15.0]})
    fixed = cfg.updated(probe={"surface": "fixed"})
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        # warm-up: imports and first-call costs are paid once per process, not per point
        warm = config.defaults().updated(scan={"x_mm": [0.0, 9.0], "y_mm": [0.0, 4.0]})
        t0 = time.perf_counter()
        run_scan(warm, d / "warm.h5", save_picture=False, progress_stream=open(os.devnull, "w"))
        cold = time.perf_counter() - t0
        search_s, t_map, n = _per_point(cfg, d, "search")
        fixed_s, _, _ = _per_point(fixed, d, "fixed")
        base = h5py_append_loop(d / "base.h5", n)
    print(f"scan: simulated scans at time_scale 0, {n} points (map + detection {t_map:.2f} s once at the end; "
          f"a first 50-point scan in a fresh process takes {cold:.2f} s with imports)")
    ok = report("surface search, per point", f"{search_s * 1e3:.3f} ms/point", f"{base * 1e3:.3f} ms/point",
                base / search_s, "<= 5 ms/point", search_s <= 5e-3)
    ok &= report("fixed surface, per point", f"{fixed_s * 1e3:.3f} ms/point", f"{base * 1e3:.3f} ms/point",
                 base / fixed_s, "<= 3 ms/point", fixed_s <= 3e-3)
    return ok


if __name__ == "__main__":
    sys.exit(0 if main("--quick" in sys.argv) else 1)

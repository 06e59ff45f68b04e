"""Per-point cost of a simulated scan at time_scale 0 (planning, rig, estimation, durable
recording) at 3,000 points, beside a bare loop of the same durable h5py appends.

Target (issue 4): <= 1 ms per point.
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
    fields = {"time": (), "tau_free": (3,), "tau_contact": (3,), "wrench": (6,), "normal_force": (),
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


def main(quick: bool = False) -> bool:
    from palpation import config
    from palpation.run import run_scan

    n_target = 600 if quick else 3000
    cfg = config.defaults()
    cfg["scan"]["x_mm"] = [0.0, 59.0]
    cfg["scan"]["y_mm"] = [0.0, n_target / 60 - 1.0]
    cfg["sim.phantom"]["size_mm"] = [62.0, 52.0, 15.0]
    with tempfile.TemporaryDirectory() as d:
        # warm-up: imports and first-call costs are paid once per process, not per point
        warm = config.defaults()
        warm["scan"]["x_mm"], warm["scan"]["y_mm"] = [0.0, 9.0], [0.0, 4.0]
        t0 = time.perf_counter()
        run_scan(warm, Path(d) / "warm.h5", save_picture=False, progress_stream=open(os.devnull, "w"))
        cold = time.perf_counter() - t0
        out = Path(d) / "bench.h5"
        t0 = time.perf_counter()
        res = run_scan(cfg, out, save_picture=False, progress_stream=open(os.devnull, "w"))
        total = time.perf_counter() - t0
        n = res.points_total
        # the map and detection at the end are not per point: time them apart
        from palpation.run import finish_map
        t1 = time.perf_counter()
        finish_map(out, cfg)
        t_map = time.perf_counter() - t1
        per_point = (total - t_map) / n
        base = h5py_append_loop(Path(d) / "base.h5", n)
    print(f"scan: simulated scan at time_scale 0, {n} points (map + detection {t_map:.2f} s once at the end; "
          f"a first 50-point scan in a fresh process takes {cold:.2f} s with imports)")
    ok = report("everything per point", f"{per_point * 1e3:.3f} ms/point", f"{base * 1e3:.3f} ms/point",
                base / per_point, "<= 1 ms/point", per_point <= 1e-3)
    return ok


if __name__ == "__main__":
    sys.exit(0 if main("--quick" in sys.argv) else 1)

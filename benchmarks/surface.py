"""Surface search on a sample that is neither flat nor level, beside the fixed surface
(the paper's force / 0.5 mm) on the same simulated scan: the paper's strip, tilted 1.0
and -0.6 degrees and bowed 0.2 mm, while the scan is told only ``surface_z_mm``.

Targets: search stiffness median relative error <= 5 %, surface height median error
<= 0.05 mm, predicted time per point of search <= 1.3x fixed.
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from ._common import report


def _config(surface: str, quick: bool):
    from palpation import config
    return config.defaults().updated(sim_phantom={"surface_tilt_deg": [1.0, -0.6], "surface_bow_mm": 0.2},
                                     probe={"surface": surface}, scan={"step_mm": 2.0} if quick else {})


def main(quick: bool = False) -> bool:
    from palpation.factory import build_rig
    from palpation.pricing import dry_run
    from palpation.run import run_scan
    import maps

    out = {}
    with tempfile.TemporaryDirectory() as d:
        for surface in ("search", "fixed"):
            cfg = _config(surface, quick)
            run_scan(cfg, Path(d) / f"{surface}.h5", save_picture=False, progress_stream=open(os.devnull, "w"))
            s = maps.read_samples(Path(d) / f"{surface}.h5")
            rig = build_rig(cfg)
            u = s.usable
            k_true = rig.phantom.stiffness(s.x, s.y)
            err = np.abs(s.stiffness[u] / k_true[u] - 1)
            z_err = np.abs(s.surface_z - rig.surface_z_at(s.x, s.y))[u]
            out[surface] = dict(n=len(s.x), usable=int(u.sum()), median=float(np.median(err)),
                                p95=float(np.percentile(err, 95)), z=float(np.median(z_err)) if np.isfinite(z_err).any()
                                else float("nan"), per_point=dry_run(cfg)["predicted_duration_s"] / len(s.x))
    se, fx = out["search"], out["fixed"]
    print(f"surface: the paper's strip tilted 1.0 / -0.6 deg and bowed 0.2 mm, {se['n']} points "
          f"({'2 mm' if quick else '1 mm'} grid); the scan is told only surface_z_mm")
    print(f"  search: {se['usable']} usable, stiffness error median {se['median']:.1%} (95th percentile "
          f"{se['p95']:.1%}), surface height error median {se['z'] * 1000:.0f} um, {se['per_point']:.3f} s/point")
    print(f"  fixed:  {fx['usable']} usable, stiffness error median {fx['median']:.1%} (95th percentile "
          f"{fx['p95']:.1%}), no surface height, {fx['per_point']:.3f} s/point")
    ok = True
    ok &= report("stiffness error, median (search)", f"{se['median']:.2%}", f"{fx['median']:.2%} fixed",
                 fx["median"] / se["median"], "<= 5 %", se["median"] <= 0.05)
    ok &= report("surface height error, median (search)", f"{se['z']:.4f} mm", "not measured", 1.0,
                 "<= 0.05 mm", se["z"] <= 0.05)
    ratio = se["per_point"] / fx["per_point"]
    ok &= report("predicted time per point", f"{se['per_point']:.3f} s", f"{fx['per_point']:.3f} s fixed", ratio,
                 "<= 1.3x fixed", ratio <= 1.3)
    return ok


if __name__ == "__main__":
    sys.exit(0 if main("--quick" in sys.argv) else 1)

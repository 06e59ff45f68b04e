"""Adaptive palpation against the raster, side by side on the same phantoms.

Ten random phantoms (1-4 balls of 5-13 mm at 0.5-1.5 mm depth, fields 50-80 x 25-40 mm,
each scanned whole) are scanned twice on the simulated rig, as a raster and adaptively,
with the same probing procedure and detector ([detect] min_diameter_mm = 5: the smallest
inclusion of interest here). Scored: recall, precision and centre error against the
simulation's truth, probes, and the predicted scan time (the motion model's price of the
probes in the order they were taken). Goals: adaptive recall = precision = 1, centre
error <= 0.5 mm, <= 10 % of the raster's probes and <= 15 % of its time.

Seeds: the plan was tuned on ``TUNING_SEEDS`` (``--tune`` runs them); the benchmark
scores ``SEEDS``, never used for tuning.
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from ._common import report

TUNING_SEEDS = range(3000, 3010)
SEEDS = range(3100, 3110)


def phantom(seed: int):
    """(size_mm, inclusions) of the seed's random phantom."""
    from ._sim import random_layout
    rng = np.random.default_rng([seed, 0xADA])
    L, W = float(rng.integers(50, 81)), float(rng.integers(25, 41))
    n = int(rng.integers(1, 5))
    return (L, W, 15.0), random_layout(rng, (L, W), n, (5.0, 13.0), (0.5, 1.5), gap_mm=4.0)


def _config(seed, size, incs, strategy):
    """The job: the whole strip, with the detector's smallest diameter 4.5 mm (its
    diameters are good to about 0.5 mm, for 5 mm balls); everything else the defaults: the
    coarse step chosen from that diameter (the largest that leaves no hole: 4 mm) and no
    budget, so the stopping rule alone ends the scan."""
    from palpation import config
    L, W, T = size
    return config.defaults().updated(
        sim={"seed": int(seed)}, sim_phantom={"size_mm": [L, W, T]}, inclusions=incs,
        scan={"x_mm": [0.0, L], "y_mm": [0.0, W], "strategy": strategy}, detect={"min_diameter_mm": 4.5})


def _one(seed, tmp: Path):
    import maps
    from palpation.pricing import price
    from palpation.run import run_scan

    size, incs = phantom(seed)
    out = {}
    for strategy in ("raster", "adaptive"):
        cfg = _config(seed, size, incs, strategy)
        path = tmp / f"{seed}-{strategy}.h5"
        with open(os.devnull, "w") as null:
            res = run_scan(cfg, path, force=True, save_picture=False, progress_stream=null)
        s = maps.read_samples(path)
        done = np.nonzero(s.done)[0]
        order = done[np.argsort(s.time[done], kind="stable")]
        visited = np.column_stack([s.x[order], s.y[order]])
        if strategy == "raster":
            t = price(cfg).duration_s
        else:
            t = price(cfg, path=visited, points=len(visited)).duration_s
        sc = maps.score(res.inclusions, [dict(i) for i in incs])
        ce = [m["center_error_mm"] for m in sc["matches"]]
        out[strategy] = dict(recall=sc["recall"], precision=sc["precision"] if sc["precision"] is not None else 0.0,
                             centre=float(np.mean(ce)) if ce else float("nan"), probes=len(done), time_s=t,
                             note=None if res.inclusions else maps.load(path).metadata.get("detection"))
    return size, incs, out


def main(quick: bool = False, seeds=None) -> bool:
    seeds = list(seeds if seeds is not None else (SEEDS[:3] if quick else SEEDS))
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for seed in seeds:
            size, incs, r = _one(seed, Path(d))
            rows.append(r)
            a, b = r["adaptive"], r["raster"]
            print(f"  seed {seed}: {size[0]:g} x {size[1]:g} mm, {len(incs)} ball(s) "
                  f"({', '.join('%g@%g' % (i['diameter_mm'], i['depth_mm']) for i in incs)} mm); "
                  f"adaptive {a['probes']} probes (raster {b['probes']}, {a['probes'] / b['probes']:.1%}), "
                  f"recall {a['recall']:.2f} precision {a['precision']:.2f} centre {a['centre']:.3f} mm; "
                  f"time {a['time_s'] / b['time_s']:.1%}; raster: recall {b['recall']:.2f} precision "
                  f"{b['precision']:.2f} centre {b['centre']:.3f} mm" + (f" ({b['note']})" if b["note"] else ""))
    agg = {k: {m: [r[k][m] for r in rows] for m in ("recall", "precision", "centre", "probes", "time_s")}
           for k in ("raster", "adaptive")}
    ad, ra = agg["adaptive"], agg["raster"]
    rec, rec0 = min(ad["recall"]), min(ra["recall"])
    prec, prec0 = min(ad["precision"]), min(ra["precision"])
    ce, ce0 = float(np.nanmax(ad["centre"])), float(np.nanmax(ra["centre"]))
    frac = float(np.max(np.array(ad["probes"]) / np.array(ra["probes"])))
    tfrac = float(np.max(np.array(ad["time_s"]) / np.array(ra["time_s"])))
    print(f"adaptive: {len(rows)} phantoms (seeds {seeds[0]}-{seeds[-1]}), worst phantom of each figure; "
          "baseline: the raster of the same phantom")
    ok = report("adaptive: recall (worst)", f"{rec:.2f}", f"{rec0:.2f}", rec / max(rec0, 1e-9), "1", rec == 1.0)
    ok &= report("adaptive: precision (worst)", f"{prec:.2f}", f"{prec0:.2f}", prec / max(prec0, 1e-9), "1", prec == 1.0)
    ok &= report("adaptive: centre error (worst mean)", f"{ce:.3f} mm", f"{ce0:.3f} mm", ce / max(ce0, 1e-9),
                 "<= 0.5 mm", ce <= 0.5)
    ok &= report("adaptive: probes (mean)", f"{np.mean(ad['probes']):.0f}", f"{np.mean(ra['probes']):.0f}",
                 float(np.mean(ad["probes"]) / np.mean(ra["probes"])), "-", True)
    ok &= report("adaptive: probes / raster's (worst)", f"{frac:.1%}", "100%", frac, "<= 10 %", frac <= 0.10)
    ok &= report("adaptive: predicted time (mean)", f"{np.mean(ad['time_s']) / 60:.1f} min",
                 f"{np.mean(ra['time_s']) / 60:.1f} min", float(np.mean(ad["time_s"]) / np.mean(ra["time_s"])), "-", True)
    ok &= report("adaptive: time / raster's (worst)", f"{tfrac:.1%}", "100%", tfrac, "<= 15 %", tfrac <= 0.15)
    per = float(np.mean(np.array(ad["time_s"]) / np.array(ad["probes"])))
    per0 = float(np.mean(np.array(ra["time_s"]) / np.array(ra["probes"])))
    ok &= report("adaptive: time per probe (mean)", f"{per:.2f} s", f"{per0:.2f} s", per / per0, "(reported)", True)
    return ok


if __name__ == "__main__":
    tune = "--tune" in sys.argv
    sys.exit(0 if main("--quick" in sys.argv, seeds=TUNING_SEEDS if tune else None) else 1)

"""Sliding palpation against the raster, side by side on the same phantoms.

    python -m benchmarks.sliding [--quick] [--tune]

Ten random phantoms (1-4 balls of 5-13 mm at 0.5-1.5 mm depth, fields 50-80 x 25-40 mm,
each scanned whole) are mapped twice on the simulated rig: as the raster (one probe per
1 mm lattice point, ``palpation scan`` with every default) and sliding
(``[scan] strategy = "sliding"`` with its defaults, the tip's friction [sim] tip_friction_mu
= 0.3 on the sample), run in memory as the job runs it.
Both maps go through the same detector, with the defaults but [detect] min_diameter_mm =
4.5 (the smallest inclusion of interest here is 5 mm), as in the adaptive benchmark.

Scored against the simulation's truth: recall, precision, centre and diameter errors,
the stiffness error (the map against the phantom's stiffness at the map's nodes more
than 1 mm inside the strip, median |relative error|; and for sliding, each estimate
against the phantom at its place), and the duration on the rig's clock (the raster's:
its dry-run price, the motion model's time of its probes; the sliding scan's: the
simulated clock of its run, which its own price matches).

The fixed-tangent baseline: the same stream sensed with eq (21)'s plane through the
configured tangent ([probe] surface_tangent) instead of the slip direction. With the
default mounting (stage +X along the tangent, BDS y) the slip lies in that plane and
the two coincide; the benchmark mounts the stage 30 degrees off (stage +X =
cos 30 y_b + sin 30 z_b), where the friction's z_b part enters the sensed normal force
unless the slip is known.

Goals: sliding recall = precision = 1, centre error <= 0.5 mm, |diameter error| <= 1 mm,
stiffness median error <= 5 %, in <= 10 % of the raster's time.

Seeds: the defaults were chosen on ``TUNING_SEEDS`` (``--tune`` runs them); the benchmark
scores ``SEEDS``, never used for tuning.
"""
from __future__ import annotations

import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ._common import report

TUNING_SEEDS = range(7000, 7005)
SEEDS = range(7100, 7110)
#: stage +X in BDS for the benchmark's mounting (see the module's docstring)
STAGE_X = (0.0, math.cos(math.radians(30.0)), math.sin(math.radians(30.0)))


def phantom(seed: int):
    """(size_mm, inclusions) of the seed's random phantom."""
    from ._sim import random_layout
    rng = np.random.default_rng([seed, 0x511DE])
    L, W = float(rng.integers(50, 81)), float(rng.integers(25, 41))
    n = int(rng.integers(1, 5))
    return (L, W, 15.0), random_layout(rng, (L, W), n, (5.0, 13.0), (0.5, 1.5), gap_mm=4.0)


def _config(seed, size, incs, strategy="raster"):
    """The job: the whole strip, every default but the detector's smallest diameter and
    (sliding) the stage's mounting, [probe] stage_x = ``STAGE_X``, which the simulated
    rig takes too."""
    from palpation import config
    L, W, T = size
    return config.defaults().updated(
        sim={"seed": int(seed)}, sim_phantom={"size_mm": [L, W, T]}, inclusions=incs,
        scan={"x_mm": [0.0, L], "y_mm": [0.0, W], "strategy": strategy}, detect={"min_diameter_mm": 4.5},
        probe={"stage_x": list(STAGE_X)})


def map_error(m, ph, size) -> float:
    """Median |map / truth - 1| over the map's nodes more than 1 mm inside the strip."""
    X, Y = np.meshgrid(m.x, m.y)
    L, W = size[0], size[1]
    inside = (X > 1) & (X < L - 1) & (Y > 1) & (Y < W - 1) & np.isfinite(m.stiffness)
    truth = ph.stiffness(X[inside], Y[inside])
    return float(np.median(np.abs(m.stiffness[inside] / truth - 1)))


def _scored(found, incs):
    import maps
    sc = maps.score(found or [], [dict(i) for i in incs])
    ce = [m["center_error_mm"] for m in sc["matches"]]
    de = [m["diameter_error_mm"] for m in sc["matches"]]
    return dict(recall=sc["recall"], precision=sc["precision"] if sc["precision"] is not None else 0.0,
                centre=float(np.max(ce)) if ce else float("nan"),
                diameter=float(de[int(np.argmax(np.abs(de)))]) if de else float("nan"))


def _raster(seed, size, incs, tmp: Path):
    import maps
    from palpation import factory
    from palpation.pricing import price
    from palpation.run import run_scan
    cfg = _config(seed, size, incs)
    path = tmp / f"{seed}-raster.h5"
    with open(os.devnull, "w") as null:
        res = run_scan(cfg, path, force=True, save_picture=False, progress_stream=null)
    m = maps.load(path)
    ph = factory.build_rig(cfg).phantom
    return dict(_scored(res.inclusions, incs), stiffness=map_error(m, ph, size), time_s=price(cfg).duration_s)


def _sliding(seed, size, incs):
    """The sliding scan as ``palpation scan`` runs it (``slidejob``'s plan, sensor and
    settings from the config), in memory; and its stream sensed again with the fixed
    tangent."""
    from palpation import factory
    from palpation.analysis import scattered_analysis
    from palpation.slidejob import make_sliding_plan, sensor_of
    from palpation.sliding import SlipSensor, estimate_stream, slide
    cfg = _config(seed, size, incs, "sliding")
    stage, lc, rig = factory.open_devices(cfg)
    plan = make_sliding_plan(cfg)
    t0 = time.perf_counter()
    start = rig.position.copy()   # where the simulated stage starts
    with stage, lc:
        res = slide(plan, stage, lc, sensor_of(cfg), surface_z_mm=cfg.scan.surface_z_mm)
    p = cfg.probe
    fixed = SlipSensor(factory.probe_psi(cfg), cfg.robot.params(), p.surface_normal, p.surface_tangent, p.stage_x,
                       slip=False)
    out = {}
    for name, est in (("sliding", res.estimates), ("fixed", estimate_stream(res.stream, fixed, plan.axis))):
        u = est.usable
        a = scattered_analysis((est.x[u], est.y[u], est.stiffness[u]), ([], [], []), cfg)
        m, found = a.stiffness_map, a.detections
        # each estimate against the phantom where it was placed, more than 1 mm inside the strip
        # (at its edge the probe's footprint hangs off it)
        L, W = size[0], size[1]
        inner = u & (est.x > 1) & (est.x < L - 1) & (est.y > 1) & (est.y < W - 1)
        truth = rig.phantom.stiffness(est.x[inner], est.y[inner])
        out[name] = dict(_scored(found, incs), stiffness=map_error(m, rig.phantom, size),
                         estimate_error=float(np.median(np.abs(est.stiffness[inner] / truth - 1))),
                         flagged=float(1 - u.mean()), estimates=len(est), time_s=res.duration_s,
                         price_s=plan.price(stage.motion, surface_z_mm=cfg.scan.surface_z_mm, start=start))
    out["sliding"]["cpu_s"] = time.perf_counter() - t0
    out["sliding"]["stops"] = len(res.stops)
    return out


#: readings of the imported record (the goal: under a minute)
IMPORT_READINGS = 30_000


def import_timing(tmp: Path):
    """(seconds to import a 30,000-reading continuous-palpation record with ``palpation
    import sliding``, seconds numpy.loadtxt takes to parse it: the baseline). The record
    is a sliding scan of the demo strip exported (``palpation export -o``), cut to its
    first 30,000 readings."""
    import io
    from contextlib import redirect_stderr, redirect_stdout
    from palpation.cli import main as cli
    (tmp / "job.toml").write_text('[scan]\nstrategy = "sliding"\n')
    sink = io.StringIO()
    with redirect_stdout(sink), redirect_stderr(sink):
        assert cli(["scan", str(tmp / "job.toml"), "-o", str(tmp / "demo.h5"), "--no-plot"]) == 0, sink.getvalue()
        assert cli(["export", str(tmp / "demo.h5"), "-o", str(tmp / "all.csv")]) == 0
    lines = (tmp / "all.csv").read_text().splitlines()
    if len(lines) - 1 < IMPORT_READINGS:
        raise RuntimeError(f"the demo strip's stream has {len(lines) - 1} readings, fewer than {IMPORT_READINGS}")
    (tmp / "rec.csv").write_text("\n".join(lines[:IMPORT_READINGS + 1]) + "\n")
    t0 = time.perf_counter()
    np.loadtxt(tmp / "rec.csv", delimiter=",", skiprows=1)
    parse = time.perf_counter() - t0
    t0 = time.perf_counter()
    with redirect_stdout(sink), redirect_stderr(sink):
        assert cli(["import", "sliding", str(tmp / "rec.csv"), "-o", str(tmp / "rec.h5"), "--no-plot"]) == 0, \
            sink.getvalue()
    return time.perf_counter() - t0, parse


def main(quick: bool = False, seeds=None) -> bool:
    seeds = list(seeds if seeds is not None else (SEEDS[:2] if quick else SEEDS))
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for seed in seeds:
            size, incs = phantom(seed)
            r = {"raster": _raster(seed, size, incs, Path(d)), **_sliding(seed, size, incs)}
            rows.append(r)
            ra, sl, fx = r["raster"], r["sliding"], r["fixed"]
            print(f"  seed {seed}: {size[0]:g} x {size[1]:g} mm, {len(incs)} ball(s) "
                  f"({', '.join('%g@%g' % (i['diameter_mm'], i['depth_mm']) for i in incs)} mm)")
            for name, x in (("raster", ra), ("sliding", sl), ("fixed n_t", fx)):
                extra = (f", {x['estimates']} estimates ({x['flagged']:.1%} flagged), each {x['estimate_error']:.1%} "
                         f"off (median)" if "estimates" in x else "")
                print(f"    {name:<9} recall {x['recall']:.2f} precision {x['precision']:.2f} centre {x['centre']:.2f} mm "
                      f"diameter {x['diameter']:+.2f} mm, map {x['stiffness']:.1%} off (median), "
                      f"{x['time_s'] / 60:.1f} min{extra}")
    agg = {k: {m: np.array([r[k][m] for r in rows]) for m in rows[0][k] if m != "stops"}
           for k in ("raster", "sliding", "fixed")}
    ra, sl, fx = agg["raster"], agg["sliding"], agg["fixed"]
    print(f"sliding: {len(rows)} phantoms (seeds {seeds[0]}-{seeds[-1]}), worst phantom of each figure; "
          "baseline: the raster of the same phantom, and (fixed n_t) the same stream sensed with the configured tangent")
    ok = True
    for name, a, b, want, good in (
            ("recall (worst)", sl["recall"].min(), ra["recall"].min(), "1", sl["recall"].min() == 1.0),
            ("precision (worst)", sl["precision"].min(), ra["precision"].min(), "1", sl["precision"].min() == 1.0)):
        ok &= report(f"sliding: {name}", f"{a:.2f}", f"{b:.2f}", a / max(b, 1e-9), want, good)
    ok &= report("sliding: fixed n_t recall, precision", f"{fx['recall'].min():.2f}, {fx['precision'].min():.2f}",
                 "-", 1.0, "(reported)", True)
    ce, ce0 = float(np.nanmax(sl["centre"])), float(np.nanmax(ra["centre"]))
    ok &= report("sliding: centre error (worst)", f"{ce:.2f} mm", f"{ce0:.2f} mm", ce / max(ce0, 1e-9), "<= 0.5 mm",
                 ce <= 0.5)
    de, de0 = float(np.nanmax(np.abs(sl["diameter"]))), float(np.nanmax(np.abs(ra["diameter"])))
    ok &= report("sliding: |diameter error| (worst)", f"{de:.2f} mm", f"{de0:.2f} mm", de / max(de0, 1e-9),
                 "<= 1 mm", de <= 1.0)
    st, st0, stf = float(sl["stiffness"].max()), float(ra["stiffness"].max()), float(fx["stiffness"].max())
    ok &= report("sliding: map stiffness error (worst)", f"{st:.1%}", f"{st0:.1%}", st / max(st0, 1e-9), "<= 5 %",
                 st <= 0.05)
    ok &= report("sliding: fixed n_t map error (worst)", f"{stf:.1%}", f"{st:.1%} slip", stf / max(st, 1e-9),
                 "(reported)", True)
    ee, eef = float(sl["estimate_error"].max()), float(fx["estimate_error"].max())
    ok &= report("sliding: estimate error (worst median)", f"{ee:.1%}", f"{eef:.1%} fixed", ee / max(eef, 1e-9),
                 "<= 5 %", ee <= 0.05)
    tf = float(np.max(sl["time_s"] / ra["time_s"]))
    ok &= report("sliding: time / raster's (worst)", f"{tf:.1%}", "100%", tf, "<= 10 %", tf <= 0.10)
    ok &= report("sliding: duration (mean)", f"{np.mean(sl['time_s']) / 60:.1f} min",
                 f"{np.mean(ra['time_s']) / 60:.1f} min", float(np.mean(sl["time_s"]) / np.mean(ra["time_s"])),
                 "(reported)", True)
    pe = float(np.max(np.abs(sl["time_s"] / sl["price_s"] - 1)))
    ok &= report("sliding: clock vs its price (worst)", f"{pe:.2%}", "0%", 1.0 + pe, "(reported)", True)
    ok &= report("sliding: flagged estimates (worst)", f"{sl['flagged'].max():.1%}", "-", 1.0, "(reported)", True)
    ok &= report("sliding: compute per scan (mean)", f"{np.mean(sl['cpu_s']):.1f} s", "-", 1.0, "(reported)", True)
    with tempfile.TemporaryDirectory() as d:
        t_imp, t_parse = import_timing(Path(d))
    ok &= report(f"import sliding: {IMPORT_READINGS:,} readings", f"{t_imp:.1f} s", f"{t_parse:.2f} s loadtxt",
                 t_imp / max(t_parse, 1e-9), "< 60 s", t_imp < 60.0)
    return ok


if __name__ == "__main__":
    tune = "--tune" in sys.argv
    sys.exit(0 if main("--quick" in sys.argv, seeds=TUNING_SEEDS if tune else None) else 1)

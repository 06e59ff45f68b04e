"""Imported probing records on curved, tilted samples (``palpation import probing``).

Ten dome-shaped phantoms (13 mm of height over 50 x 40 mm, turned 15 degrees, two balls
of 7-13 mm at 0.5-1 mm depth placed at random), probed along their normals about every
4 mm with ragged edges (``stage.sim.probing``), are imported; the detections are scored
in the surface's own coordinates. Baseline, in the same run: the same records mapped in
the robot's x, y (no surface frame), which shortens distances across the tilt; the
figure is the error of the distance between the two balls, against their distance on the
sample.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from ._common import report

SEEDS = range(2000, 2010)    # not the tests' seeds (3, 4)


def _phantom(seed):
    from stage.sim.phantom import Inclusion, Phantom
    rng = np.random.default_rng(seed)
    while True:
        d = rng.uniform(7.0, 13.0, 2)
        c = np.column_stack([rng.uniform(10, 40, 2), rng.uniform(10, 30, 2)])
        if np.hypot(*(c[0] - c[1])) > d.sum() / 2 + 4:
            break
    incs = tuple(Inclusion((float(c[i, 0]), float(c[i, 1])), float(d[i]), float(rng.uniform(0.5, 1.0)))
                 for i in range(2))
    return Phantom(size_mm=(50.0, 40.0, 15.0), seed=seed, inclusions=incs), rng


def _one(seed, tmp: Path):
    import maps
    from maps import probing
    from palpation import config
    from maps.scanfile import read_source
    from palpation.importing import import_probing
    from stage.sim.probing import CurvedSample, probing_records, scattered_places, write_csv

    ph, rng = _phantom(seed)
    sample = CurvedSample(ph, bow_x_mm=10.0, bow_y_mm=3.0, tilt_deg=15.0)
    places = scattered_places(sample, 4.0, rng)
    write_csv(probing_records(sample, places, rng), tmp / f"{seed}.csv")
    t0 = time.perf_counter()
    res = import_probing(config.defaults(), tmp / f"{seed}.csv", tmp / f"{seed}.h5", save_picture=False)
    dt = time.perf_counter() - t0
    src = read_source(tmp / f"{seed}.h5")
    frame = probing.SurfaceFrame(*(np.array(src["frame"][k]) for k in ("origin", "e1", "e2", "e3")))
    truth = []
    for inc in ph.inclusions:
        u, v, _ = frame.coordinates(sample.surface_point(*inc.center_mm))
        truth.append({"center_mm": [float(u), float(v)], "diameter_mm": inc.diameter_mm, "depth_mm": inc.depth_mm})
    sc = maps.score(res.inclusions, truth)
    s = maps.read_samples(tmp / f"{seed}.h5")
    k_err = float(np.median(np.abs(s.stiffness[s.usable] / ph.stiffness(*places[s.usable].T) - 1)))
    true_dist = float(np.hypot(*np.subtract(*[i.center_mm for i in ph.inclusions])))
    # the distance between the two detections, in surface coordinates and (baseline) in
    # the robot's x, y of the same surface points
    dist = base = np.nan
    if len(res.inclusions) == 2:
        a, b = (np.array(i.center_mm) for i in res.inclusions)
        dist = float(np.hypot(*(a - b)))
        # the robot-frame points under the detections: back from (u, v) onto the plane
        P = [frame.origin + (c[0] - frame.origin[0]) * frame.e1 + (c[1] - frame.origin[1]) * frame.e2 for c in (a, b)]
        base = float(np.hypot(*(P[0][:2] - P[1][:2])))
    return sc, k_err, abs(dist - true_dist), abs(base - true_dist), dt / len(places), len(places)


def main(quick: bool = False) -> bool:
    seeds = list(SEEDS)[:3] if quick else list(SEEDS)
    print(f"importing: {len(seeds)} curved phantoms (dome 13 mm over 50 mm, turned 15 deg), two balls each, "
          "probed about every 4 mm along the normals")
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for seed in seeds:
            rows.append(_one(seed, Path(d)))
    print("   seed  points  found  false  centre (mm)  |d err| (mm)  stiffness err  distance err: surface  robot x,y")
    for seed, (sc, k, de, be, _, n) in zip(seeds, rows):
        ce = sc["mean_center_error_mm"]
        dd = sc["mean_abs_diameter_error_mm"]
        print(f"   {seed}  {n:6d}  {sc['matched']:5d}  {len(sc['false']):5d}  "
              f"{'-' if ce is None else f'{ce:11.2f}'}  {'-' if dd is None else f'{dd:12.2f}'}  "
              f"{100 * k:12.2f} %  {de:20.2f}  {be:9.2f}")
    tp = sum(r[0]["matched"] for r in rows)
    n_true = 2 * len(rows)
    fp = sum(len(r[0]["false"]) for r in rows)
    ce = float(np.mean([r[0]["mean_center_error_mm"] for r in rows if r[0]["mean_center_error_mm"] is not None]))
    de = float(np.nanmean([r[2] for r in rows]))
    be = float(np.nanmean([r[3] for r in rows]))
    ke = float(np.median([r[1] for r in rows]))
    per = float(np.median([r[4] for r in rows]))
    ok = True
    ok &= report("recall, precision", f"{tp / n_true:.2f}, {tp / max(tp + fp, 1):.2f}", "-", 1.0, "1, 1",
                 tp == n_true and fp == 0)
    ok &= report("mean centre error (surface coords)", f"{ce:.3f} mm", "-", 1.0, "<= 0.5 mm", ce <= 0.5)
    ok &= report("ball-to-ball distance error", f"{de:.3f} mm", f"{be:.3f} mm x,y", be / max(de, 1e-9),
                 "< robot x,y", de < be)
    ok &= report("stiffness error at the probes, median", f"{100 * ke:.2f}%", "-", 1.0, "<= 2 %", ke <= 0.02)
    report("import time per point", f"{1e3 * per:.1f} ms", "-", 1.0, "(reported)", True)
    return ok

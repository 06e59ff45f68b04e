"""Detection on phantoms scanned end to end on the simulated rig, beside the previous
detector (``legacy``: whole-map median/MAD threshold, connected regions, sizes on the
peak's foot; kept here as the baseline) on the same scans.

- detectability: balls of 4, 6, 8, 10 and 13 mm in a row at one depth (0.5 to 3 mm),
  detection rate per depth and diameter;
- false positives per 1000 mm^2 on inclusion-free phantoms with more spikes and drift;
- crowded phantoms: up to 35 % of the field covered, 0.5-2 mm deep, gaps down to 2 mm:
  recall, precision, centre error, mean |diameter error|, and how often the stated
  diameter and depth errors (1 sigma) cover the truth;
- the demo (the paper's strip) and a small two-ball field (a third of it covered).

Every phantom here uses evaluation seeds 0-99; the thresholds and the bump model were
tuned and calibrated on seeds 1000-1099 (``benchmarks.calibrate_bump``).
"""
from __future__ import annotations

import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import maps
from maps.robust import robust_sigma

from ._common import report
from ._sim import EVALUATION_SEEDS, random_layout, scan

DEPTHS = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
DIAMETERS = (4.0, 6.0, 8.0, 10.0, 13.0)
ROW_X = (8.0, 21.0, 36.0, 53.0, 72.0)       # ball centres along the row, >= 6 mm apart edge to edge


@dataclass(frozen=True)
class _Found:
    center_mm: tuple
    diameter_mm: float


def legacy(m, threshold_mad=8.0, min_contrast=1.5, min_diameter_mm=2.5, size_fraction=0.05):
    """The detector this one replaces: median/MAD of the whole map, threshold, regions."""
    from scipy import ndimage
    v = m.stiffness[np.isfinite(m.stiffness)]
    bg = float(np.median(v))
    spread = float(robust_sigma(v))   # about bg, the median of v
    level = max(bg + threshold_mad * spread, min_contrast * bg)
    K = np.where(np.isfinite(m.stiffness), m.stiffness, -np.inf)
    labels, n = ndimage.label(K > level, structure=np.ones((3, 3)))
    dx = m.spacing_mm
    X, Y = np.meshgrid(m.x, m.y)
    cores = []
    for lab in range(1, n + 1):
        sel = labels == lab
        if 2 * np.sqrt(float(sel.sum()) * dx * dx / np.pi) < min_diameter_mm:
            continue
        w = K[sel] - bg
        flat = np.flatnonzero(sel)[np.argmax(K[sel])]
        cores.append((float(np.sum(w * X[sel]) / np.sum(w)), float(np.sum(w * Y[sel]) / np.sum(w)),
                      float(K.flat[flat]), np.unravel_index(flat, K.shape)))
    out = []
    if cores:
        owner = np.argmin(np.stack([(X - c[0]) ** 2 + (Y - c[1]) ** 2 for c in cores]), axis=0)
    for i, (cx, cy, peak, at) in enumerate(cores):
        lab_i, _ = ndimage.label((K > bg + max(size_fraction * (peak - bg), 3 * spread)) & (owner == i),
                                 structure=np.ones((3, 3)))
        out.append(_Found((cx, cy), float(2 * np.sqrt(float((lab_i == lab_i[at]).sum()) * dx * dx / np.pi))))
    return out


def _run(seed, size, incs, d, **kw):
    t0 = time.perf_counter()
    res, _ = scan(seed, size, incs, Path(d) / "p.h5", **kw)
    m = maps.load(Path(d) / "p.h5")
    return res.inclusions, legacy(m), time.perf_counter() - t0


def crowded_layout(seed):
    rng = np.random.default_rng([seed, 35])
    size = (40.0, 30.0)
    for _ in range(50):
        incs = random_layout(rng, size, 16, (4.0, 12.0), (0.5, 2.0), gap_mm=2.0, edge_mm=2.0)
        if sum(np.pi * i["diameter_mm"] ** 2 / 4 for i in incs) / (size[0] * size[1]) <= 0.35:
            return size, incs
    return size, incs[:-1]


def _cover(size, incs):
    return sum(np.pi * i["diameter_mm"] ** 2 / 4 for i in incs) / (size[0] * size[1])


def main(quick: bool = False) -> bool:
    seeds = list(EVALUATION_SEEDS)
    n_rows, n_free, n_crowd = (1, 10, 4) if quick else (3, 12, 12)
    ok = True
    with tempfile.TemporaryDirectory() as d:
        # -- detectability -------------------------------------------------------------
        hit = np.zeros((len(DEPTHS), len(DIAMETERS)))
        hit0 = np.zeros_like(hit)
        for a, z in enumerate(DEPTHS):
            for r in range(n_rows):
                seed = seeds[10 * a + r]
                incs = [{"center_mm": [x, 10.0], "diameter_mm": D, "depth_mm": z} for x, D in zip(ROW_X, DIAMETERS)]
                new, old, _ = _run(seed, (80.0, 20.0, 20.0), incs, d)
                for j, t in enumerate(incs):
                    hit[a, j] += any(np.hypot(f.center_mm[0] - t["center_mm"][0], f.center_mm[1] - 10) <= t["diameter_mm"] / 2 for f in new)
                    hit0[a, j] += any(np.hypot(f.center_mm[0] - t["center_mm"][0], f.center_mm[1] - 10) <= t["diameter_mm"] / 2 for f in old)
        hit /= n_rows
        hit0 /= n_rows
        print(f"detection: detectability on the simulated rig (rows of balls at one depth, {n_rows} phantom(s) per depth)")
        print("   rate: new (legacy)  " + "".join(f"{D:>6g} mm    " for D in DIAMETERS))
        for a, z in enumerate(DEPTHS):
            print(f"   depth {z:3.1f} mm        " + "".join(f"  {hit[a, j]:4.2f} ({hit0[a, j]:4.2f})" for j in range(len(DIAMETERS))))
        big_deep = hit[[DEPTHS.index(z) for z in DEPTHS if z <= 2.5]][:, [j for j, D in enumerate(DIAMETERS) if D >= 6]]
        big_deep0 = hit0[[DEPTHS.index(z) for z in DEPTHS if z <= 2.5]][:, [j for j, D in enumerate(DIAMETERS) if D >= 6]]
        ok &= report(">= 6 mm found down to 2.5 mm deep", f"rate {big_deep.min():.2f}", f"rate {big_deep0.min():.2f}",
                     big_deep.mean() / max(big_deep0.mean(), 1e-9), "1.00 in every cell", bool(big_deep.min() == 1.0))
        ok &= report("detection rate over the whole table", f"{hit.mean():.2f}", f"{hit0.mean():.2f}",
                     hit.mean() / max(hit0.mean(), 1e-9), "(reported)", True)

        # -- inclusion-free ------------------------------------------------------------
        fp = fp0 = 0
        area = 0.0
        for k in range(n_free):
            new, old, _ = _run(seeds[60 + k], (60.0, 40.0, 20.0), [], d, phantom={"spikes": 12, "nonuniformity": 0.08})
            fp += len(new)
            fp0 += len(old)
            area += 60.0 * 40.0
        print(f"detection: {n_free} inclusion-free phantoms (60 x 40 mm, 12 spikes, 8 % drift)")
        ok &= report("false positives per 1000 mm^2", f"{1000 * fp / area:.3f} ({fp})", f"{1000 * fp0 / area:.3f} ({fp0})",
                     (fp0 + 1) / (fp + 1), "0", fp == 0)

        # -- crowded -------------------------------------------------------------------
        print(f"detection: {n_crowd} crowded phantoms (40 x 30 mm, balls 4-12 mm, 0.5-2 mm deep, gaps >= 2 mm)")
        print("   seed  cover  balls  found  false  centre (mm)  |d err| (mm)  covered by 1 sd: d, z   | legacy: found false |d err|")
        tot = dict(t=0, m=0, d=0, ce=[], de=[], cd=[], cz=[], t0m=0, t0d=0, de0=[])
        for k in range(n_crowd):
            seed = seeds[80 + k]
            size, incs = crowded_layout(seed)
            new, old, _ = _run(seed, (*size, 20.0), incs, d)
            sc, sc0 = maps.score(new, incs), maps.score(old, incs)
            cd = [abs(mt["diameter_error_mm"]) <= new[mt["detection"]].diameter_std_mm for mt in sc["matches"]]
            cz = [abs(mt["depth_error_mm"]) <= new[mt["detection"]].depth_std_mm for mt in sc["matches"]]
            tot["t"] += sc["true"]
            tot["m"] += sc["matched"]
            tot["d"] += sc["detected"]
            tot["ce"] += [mt["center_error_mm"] for mt in sc["matches"]]
            tot["de"] += [abs(mt["diameter_error_mm"]) for mt in sc["matches"]]
            tot["cd"] += cd
            tot["cz"] += cz
            tot["t0m"] += sc0["matched"]
            tot["t0d"] += sc0["detected"]
            tot["de0"] += [abs(mt["diameter_error_mm"]) for mt in sc0["matches"]]
            missed = "; ".join(f"missed {t['diameter_mm']:g} mm at {t['depth_mm']:g} mm" for t in sc["missed"])
            print(f"  {seed:5d}  {_cover(size, incs):5.2f} {sc['true']:6d} {sc['matched']:6d} {sc['detected'] - sc['matched']:6d}"
                  f" {sc['mean_center_error_mm'] or float('nan'):12.2f} {sc['mean_abs_diameter_error_mm'] or float('nan'):13.2f}"
                  f"        {np.mean(cd) if cd else float('nan'):4.2f}  {np.mean(cz) if cz else float('nan'):4.2f}"
                  f"     | {sc0['matched']:5d} {sc0['detected'] - sc0['matched']:5d} {sc0['mean_abs_diameter_error_mm'] or float('nan'):6.2f}"
                  f"  {missed}")
        rec, prec = tot["m"] / tot["t"], tot["m"] / max(tot["d"], 1)
        rec0, prec0 = tot["t0m"] / tot["t"], tot["t0m"] / max(tot["t0d"], 1)
        ce, de = float(np.mean(tot["ce"])), float(np.mean(tot["de"]))
        de0 = float(np.mean(tot["de0"])) if tot["de0"] else float("nan")
        ok &= report("crowded: recall", f"{rec:.3f}", f"{rec0:.3f}", rec / max(rec0, 1e-9), "1", rec == 1.0)
        ok &= report("crowded: precision", f"{prec:.3f}", f"{prec0:.3f}", prec / max(prec0, 1e-9), "1", prec == 1.0)
        ok &= report("crowded: mean centre error", f"{ce:.3f} mm", "-", 1.0, "<= 0.5 mm", ce <= 0.5)
        ok &= report("crowded: mean |diameter error|", f"{de:.3f} mm", f"{de0:.3f} mm", de0 / de, "<= 1.0 mm", de <= 1.0)
        print(f"  (stated 1-sigma errors cover the truth for {np.mean(tot['cd']):.0%} of diameters and "
              f"{np.mean(tot['cz']):.0%} of depths; 68 % expected)")

        # -- the demo and a small field ----------------------------------------------------
        from palpation import config
        demo = config.defaults()
        for name, size, incs in (("demo (the paper's strip)", demo.sim_phantom.size_mm, demo.to_dict()["sim.phantom.inclusions"]),
                                 ("22 x 14 mm, two balls", (22.0, 14.0, 15.0),
                                  [{"center_mm": [6.0, 7.0], "diameter_mm": 6.34, "depth_mm": 0.5},
                                   {"center_mm": [15.0, 7.0], "diameter_mm": 9.51, "depth_mm": 0.5}])):
            new, old, _ = _run(0, size, incs, d)
            sc, sc0 = maps.score(new, incs), maps.score(old, incs)
            print(f"detection: {name}: diameters true -> found "
                  + ", ".join(f"{incs[mt['truth']]['diameter_mm']:g} -> {new[mt['detection']].diameter_mm:.2f}"
                              f" +/- {new[mt['detection']].diameter_std_mm:.2f}" for mt in sc["matches"]))
            good = sc["recall"] == 1.0 and sc["precision"] == 1.0
            ok &= report(f"{name}: recall, precision", f"{sc['recall']:.2f}, {sc['precision'] or 0:.2f}",
                         f"{sc0['recall']:.2f}, {sc0['precision'] if sc0['precision'] is not None else float('nan'):.2f}",
                         sc["recall"] / max(sc0["recall"], 1e-9), "1, 1", good)
    return ok


if __name__ == "__main__":
    sys.exit(0 if main("--quick" in sys.argv) else 1)

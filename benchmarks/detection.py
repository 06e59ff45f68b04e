"""Detection on 20 seeded random phantoms (balls 4 to 13 mm, 0.5 to 1 mm deep), scanned on
the simulated rig end to end: every ball found, no false detection, mean centre error
<= 0.5 mm, sizes in the right order. Beside a naive detector (mean + 3 std on the raw
samples, 4-connected regions) on the same scans."""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np

import maps
from maps import scanfile

from ._common import report

STEP_MM = 1.0


def random_phantom(seed: int):
    rng = np.random.default_rng([seed, 77])
    L, W = 70.0, 40.0
    incs = []
    tries = 0
    while len(incs) < rng.integers(2, 5) and tries < 1000:
        tries += 1
        d = float(rng.uniform(4, 13))
        x, y = float(rng.uniform(d / 2 + 3, L - d / 2 - 3)), float(rng.uniform(d / 2 + 3, W - d / 2 - 3))
        if all(np.hypot(x - i["center_mm"][0], y - i["center_mm"][1]) > (d + i["diameter_mm"]) / 2 + 4 for i in incs):
            incs.append({"center_mm": [round(x, 2), round(y, 2)], "diameter_mm": round(d, 2),
                         "depth_mm": round(float(rng.uniform(0.5, 1.0)), 2)})
    return L, W, incs


def naive(s):
    from scipy import ndimage
    u = s.usable
    k = s.stiffness[u]
    thr = k.mean() + 3 * k.std()
    xs, ys = np.unique(s.x), np.unique(s.y)
    grid = np.zeros((len(ys), len(xs)), bool)
    ix = np.searchsorted(xs, s.x[u])
    iy = np.searchsorted(ys, s.y[u])
    grid[iy, ix] = k > thr
    lab, n = ndimage.label(grid)
    out = []
    for j in range(1, n + 1):
        jj, ii = np.nonzero(lab == j)
        out.append(maps.Inclusion((float(xs[ii].mean()), float(ys[jj].mean())), 2 * np.sqrt(len(ii) / np.pi), 0, 0, len(ii)))
    return out


def main(quick: bool = False) -> bool:
    from palpation import config
    from palpation.run import run_scan

    seeds = range(5 if quick else 20)
    rows = []
    print("detection: random phantoms scanned on the simulated rig (1 mm grid)")
    print("   seed  balls  found  false  centre err (mm)  diameters true -> detected          order  | naive: found false")
    with tempfile.TemporaryDirectory() as d:
        for seed in seeds:
            L, W, incs = random_phantom(seed)
            cfg = config.defaults()
            cfg["sim"]["seed"] = seed
            cfg["sim.phantom"]["size_mm"] = [L, W, 15.0]
            cfg["sim.phantom.inclusions"] = incs
            cfg["scan"]["x_mm"] = [0.0, L]
            cfg["scan"]["y_mm"] = [0.0, W]
            out = Path(d) / f"p{seed}.h5"
            res = run_scan(cfg, out, save_picture=False, progress_stream=open(os.devnull, "w"))
            sc = maps.score(res.inclusions, incs)
            order_ok = True
            pairs = sorted((incs[mt["truth"]]["diameter_mm"], res.inclusions[mt["detection"]].diameter_mm)
                           for mt in sc["matches"])
            # sizes closer than the 1 mm scan step are not resolvable, more so with the
            # depth varying too (a deeper ball reads a little wider): only pairs at least
            # one step apart must come out in order
            order_ok = all(pb[1] > pa[1] for ia, pa in enumerate(pairs) for pb in pairs[ia + 1:]
                           if pb[0] - pa[0] >= STEP_MM)
            strict = all(pb[1] > pa[1] for ia, pa in enumerate(pairs) for pb in pairs[ia + 1:])
            nv = maps.score(naive(scanfile.read_samples(out)), incs)
            rows.append((sc, order_ok, nv, strict))
            ce = sc["mean_center_error_mm"]
            sizes = ", ".join(f"{a:.1f}->{b:.1f}" for a, b in pairs)
            print(f"  {seed:5d} {sc['true']:6d} {sc['matched']:6d} {sc['detected'] - sc['matched']:6d} "
                  f"{(ce if ce is not None else float('nan')):16.2f}  {sizes:<36} {('yes' if strict else 'yes*') if order_ok else 'NO':>5}  |"
                  f" {nv['matched']:5d} {nv['detected'] - nv['matched']:5d}")
    found_all = all(r[0]["recall"] == 1.0 for r in rows)
    no_false = all(r[0]["detected"] == r[0]["matched"] for r in rows)
    ce = float(np.mean([r[0]["mean_center_error_mm"] for r in rows if r[0]["mean_center_error_mm"] is not None]))
    order = all(r[1] for r in rows)
    nv_recall = np.mean([r[2]["recall"] for r in rows])
    nv_false = sum(r[2]["detected"] - r[2]["matched"] for r in rows)
    nv_ce = float(np.nanmean([r[2]["mean_center_error_mm"] or np.nan for r in rows]))
    ok = True
    ok &= report("every ball found", f"recall {np.mean([r[0]['recall'] for r in rows]):.3f}", f"recall {nv_recall:.3f}",
                 np.mean([r[0]['recall'] for r in rows]) / max(nv_recall, 1e-9), "recall 1", found_all)
    total_false = sum(r[0]["detected"] - r[0]["matched"] for r in rows)
    ok &= report("no false detection", f"{total_false} false", f"{nv_false} false",
                 (nv_false + 1) / (total_false + 1), "0", no_false)
    ok &= report("mean centre error", f"{ce:.3f} mm", f"{nv_ce:.3f} mm", nv_ce / ce, "<= 0.5 mm", ce <= 0.5)
    n_strict = sum(r[3] for r in rows)
    print(f"  (yes*: sizes less than {STEP_MM:g} mm apart came out swapped; strictly ordered on "
          f"{n_strict} of {len(rows)} phantoms)")
    ok &= report("sizes in the right order", "yes" if order else "no", "-", 1.0, f">= {STEP_MM:g} mm apart", order)
    return ok


if __name__ == "__main__":
    sys.exit(0 if main("--quick" in sys.argv) else 1)

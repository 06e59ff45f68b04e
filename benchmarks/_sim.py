"""Phantoms scanned end to end on the simulated rig, for the detection benchmark and the
bump-model calibration.

Seeds: calibration and tuning use seeds 1000-1099 (``CALIBRATION_SEEDS``), the
benchmark scores seeds 0-99 (``EVALUATION_SEEDS``); a seed fixes both the phantom's
layout (where drawn) and the silicone's nonuniformity, spikes and the rig's noise.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

CALIBRATION_SEEDS = range(1000, 1100)
EVALUATION_SEEDS = range(0, 100)


def scan(seed: int, size_mm, inclusions, out: Path, *, step_mm: float = 1.0, phantom: dict | None = None,
         margin_mm: float = 0.0):
    """Scan a phantom on the simulated rig; returns (ScanResult, samples).

    Parameters
    ----------
    seed : the rig's and the phantom's seed.
    size_mm : (length, width[, thickness]) of the strip, mm; scanned whole (less margin_mm).
    inclusions : list of {"center_mm": [x, y], "diameter_mm": d, "depth_mm": z}.
    phantom : further [sim.phantom] keys (nonuniformity, spikes, spike_amplitude).
    """
    import maps
    from palpation import config
    from palpation.run import run_scan

    L, W = float(size_mm[0]), float(size_mm[1])
    T = float(size_mm[2]) if len(size_mm) > 2 else 20.0
    cfg = config.defaults().updated(
        sim={"seed": int(seed)}, sim_phantom={"size_mm": [L, W, T], **(phantom or {})}, inclusions=inclusions,
        scan={"x_mm": [margin_mm, L - margin_mm], "y_mm": [margin_mm, W - margin_mm], "step_mm": step_mm})
    with open(os.devnull, "w") as null:
        res = run_scan(cfg, out, force=True, save_picture=False, progress_stream=null)
    return res, maps.read_samples(out)


def random_layout(rng, size_mm, n, diameters, depths, gap_mm, edge_mm=3.0, tries=4000):
    """Up to ``n`` non-overlapping balls with edge-to-edge gaps of at least ``gap_mm``
    (a (lo, hi) pair draws each pair's required gap), diameters and depths drawn
    uniformly from the (lo, hi) ranges."""
    L, W = size_mm[0], size_mm[1]
    out = []
    for _ in range(tries):
        if len(out) >= n:
            break
        d = float(rng.uniform(*diameters))
        x = float(rng.uniform(d / 2 + edge_mm, L - d / 2 - edge_mm))
        y = float(rng.uniform(d / 2 + edge_mm, W - d / 2 - edge_mm))
        if all(np.hypot(x - i["center_mm"][0], y - i["center_mm"][1]) - (d + i["diameter_mm"]) / 2 >= gap_mm
               for i in out):
            out.append({"center_mm": [round(x, 2), round(y, 2)], "diameter_mm": round(d, 2),
                        "depth_mm": round(float(rng.uniform(*depths)), 2)})
    return out


def usable(samples, signal: str = "stiffness"):
    """(x, y, value) of the usable points that have the signal: the stiffness (N/mm) or
    the Hertz modulus (kPa)."""
    v = samples.modulus if signal == "modulus" else samples.stiffness
    u = samples.usable & np.isfinite(v)
    return samples.x[u], samples.y[u], v[u]

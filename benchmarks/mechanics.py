"""Young's modulus from each ramp against the linear slope, on Hertzian phantoms.

    python -m benchmarks.mechanics [--quick] [--tune]

Twelve simulated phantoms with a spherical tip (``[sim.phantom] contact = "hertz"``:
F = 4/3 E/(1 - nu^2) sqrt(R) d^1.5 with the bonded thin-layer factor over a 15 mm strip),
their moduli spread over 5-500 kPa on a log scale (with the phantom's own smooth
nonuniformity and stiff spots), the load cells' noise and friction as the rig's
defaults, are each probed on a 9 x 6 mm raster (70 points) by ``palpation scan``.

Settings chosen, and why: the tip radius is 2 mm ([sim.phantom] probe_radius_mm and
[probe] tip_radius_mm, the same tip) and [probe] depth_mm = 1.0 mm, so a 5 kPa sample
still pushes back 0.04 N at full depth, twice the rig's per-reading noise; on the default
0.75 mm tip and 0.5 mm depth it would push 0.003 N, which no fit tells from the noise.
[probe] contact_force_n = 0.005 N lets the threshold find the surface of the softest
ones (the default 0.02 N is more than they ever push within the search range).
[probe] approach_margin_mm = 0.4 mm starts each slow ramp well above the surface, so
that the fit sees the force before contact and can tell its offset (the actuation
line's friction) from the contact point; with the default 0.1 mm many ramps begin in
contact, the offset is then fixed at the tare, and the softest samples' moduli err
5-6 % instead of 2-4 %. Everything else is the default a user gets.

Scored against the simulation's truth at each point: the modulus (``Phantom.modulus``,
in kPa; the thin-layer factor is the fit's own, with [sample] thickness_mm the strip's),
and the contact point (the stage Z at which the tip touches there). Figures: the median
|E error| of each phantom (the worst phantom), the median |contact error|, and the share
of ramps given no modulus (flagged). The baseline is the linear slope from the
threshold's contact, as every scan had it: the same phantom scanned again with the
Hertz contact never chosen for the stiffness (``procedure.assess_ramp`` patched to say
Hertz never fits better, so each ramp's slope starts at the threshold's contact and its surface is where
that line meets zero force); k = dF/dd is turned into a modulus with the Hertz contact
stiffness at full depth D, k = 2 E/(1 - nu^2) sqrt(R D), and its contact is its surface.

Goals: median |E error| <= 5 %, contact point error <= 0.05 mm.

Seeds: the fit's constants were chosen on ``TUNING_SEEDS`` (``--tune``); the benchmark
scores ``SEEDS``.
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

SEEDS = range(7300, 7312)
TUNING_SEEDS = range(7290, 7294)
TIP_MM = 2.0
DEPTH_MM = 1.0
SIZE_MM = (15.0, 12.0, 15.0)
REGION = ((3.0, 12.0), (3.0, 8.0))


def phantom_modulus_kpa(seed: int) -> float:
    """The seed's modulus, kPa: the scored seeds span 5-500 kPa on a log scale (every
    decade covered), jittered by up to 10 % by the seed; other seeds draw log-uniformly."""
    rng = np.random.default_rng([seed, 0x3EC])
    if seed in SEEDS:
        i = SEEDS.index(seed)
        return float(5.0 * 100.0 ** (i / (len(SEEDS) - 1)) * rng.uniform(0.9, 1.0 if i == len(SEEDS) - 1 else 1.1))
    return float(np.exp(rng.uniform(math.log(5.0), math.log(500.0))))


def _config(seed: int, E_kpa: float):
    from palpation import config
    return config.defaults().updated(
        sim={"seed": int(seed)}, inclusions=[],
        sim_phantom={"size_mm": list(SIZE_MM), "contact": "hertz", "youngs_modulus_mpa": E_kpa / 1000.0,
                     "probe_radius_mm": TIP_MM},
        probe={"tip_radius_mm": TIP_MM, "depth_mm": DEPTH_MM, "contact_force_n": 0.005, "approach_margin_mm": 0.4},
        scan={"x_mm": list(REGION[0]), "y_mm": list(REGION[1])})


def _scan(cfg, path, *, threshold_only=False):
    from dataclasses import replace
    from unittest import mock

    from palpation import procedure
    from palpation.run import run_scan
    assess = procedure.assess_ramp
    never = (lambda *a, **k: replace(assess(*a, **k), hertz_better=False))   # the threshold's contact always
    with open(os.devnull, "w") as null, mock.patch.object(procedure, "assess_ramp", never if threshold_only else assess):
        run_scan(cfg, path, force=True, save_picture=False, progress_stream=null)


def run_one(seed: int, tmp: Path) -> dict:
    import maps
    from palpation import factory
    E = phantom_modulus_kpa(seed)
    cfg = _config(seed, E)
    path = tmp / f"{seed}.h5"
    t0 = time.perf_counter()
    _scan(cfg, path)
    wall = time.perf_counter() - t0
    _scan(cfg, tmp / f"{seed}-line.h5", threshold_only=True)
    b = maps.read_samples(tmp / f"{seed}-line.h5")
    s = maps.read_samples(path)
    rig = factory.build_rig(cfg)
    bad = maps.scanfile.NO_CONTACT | maps.scanfile.FORCE_LIMIT | maps.scanfile.SATURATED
    done = s.done & ((s.flags & bad) == 0)
    truth_e = rig.phantom.modulus(s.x, s.y) * 1000.0
    truth_z = rig.surface_z_at(s.x, s.y)
    nu = cfg.probe.poisson_ratio
    # the baseline: the line's slope as a Hertz contact stiffness at full depth
    e_lin = b.stiffness * (1 - nu ** 2) / (2.0 * math.sqrt(TIP_MM * DEPTH_MM)) * 1000.0
    has = done & np.isfinite(s.modulus)
    lin = b.done & ((b.flags & bad) == 0) & np.isfinite(e_lin)
    err = np.abs(s.modulus[has] / truth_e[has] - 1)
    err_lin = np.abs(e_lin[lin] / truth_e[lin] - 1)
    pull = (s.modulus[has] - truth_e[has]) / s.modulus_std[has]
    return dict(seed=seed, E=E, n=int(done.sum()), flagged=1.0 - has.sum() / max(1, done.sum()),
                e_err=float(np.median(err)) if len(err) else np.nan,
                e_err_lin=float(np.median(err_lin)) if len(err_lin) else np.nan,
                c_err=float(np.median(np.abs(s.contact_z[has] - truth_z[has]))) if has.any() else np.nan,
                c_err_lin=float(np.median(np.abs(b.surface_z[lin] - truth_z[lin]))) if lin.any() else np.nan,
                pull=float(1.4826 * np.median(np.abs(pull - np.median(pull)))) if len(pull) > 2 else np.nan,
                wall_s=wall)


def main(quick: bool = False, seeds=None) -> bool:
    seeds = list(seeds if seeds is not None else (SEEDS[:3] if quick else SEEDS))
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for seed in seeds:
            r = run_one(seed, Path(d))
            rows.append(r)
            print(f"  seed {seed}: E {r['E']:6.1f} kPa, {r['n']} ramps, flagged {r['flagged']:.0%}; |E error| "
                  f"{r['e_err']:.1%} (line {r['e_err_lin']:.1%}), contact {r['c_err'] * 1000:.0f} um "
                  f"(line {r['c_err_lin'] * 1000:.0f} um), error / stated sd {r['pull']:.2f}, {r['wall_s']:.1f} s")
    col = {k: np.array([r[k] for r in rows], float) for k in rows[0] if k != "seed"}
    print(f"mechanics: {len(rows)} Hertzian phantoms (seeds {seeds[0]}-{seeds[-1]}), E "
          f"{col['E'].min():.0f}-{col['E'].max():.0f} kPa; the worst phantom of each figure; baseline: the linear "
          "slope from the threshold contact, as a Hertz contact stiffness at full depth")
    ok = True
    e, e0 = float(np.nanmax(col["e_err"])), float(np.nanmax(col["e_err_lin"]))
    ok &= report("mechanics: median |E error| (worst)", f"{e:.1%}", f"{e0:.1%}", e / max(e0, 1e-9), "<= 5 %",
                 e <= 0.05)
    c, c0 = float(np.nanmax(col["c_err"])), float(np.nanmax(col["c_err_lin"]))
    ok &= report("mechanics: median |contact error| (worst)", f"{c * 1000:.0f} um", f"{c0 * 1000:.0f} um",
                 c / max(c0, 1e-9), "<= 0.05 mm", c <= 0.05)
    ok &= report("mechanics: ramps flagged (worst)", f"{np.nanmax(col['flagged']):.1%}",
                 f"{np.nanmean(col['flagged']):.1%} mean", 1.0, "(reported)", True)
    ok &= report("mechanics: error / stated sd (robust, worst)", f"{np.nanmax(col['pull']):.2f}", "1", float(np.nanmax(col["pull"])),
                 "(reported)", True)
    return ok


if __name__ == "__main__":
    tune = "--tune" in sys.argv
    sys.exit(0 if main("--quick" in sys.argv, seeds=TUNING_SEEDS if tune else None) else 1)

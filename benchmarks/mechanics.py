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

Viscoelastic phantoms (``VISCO_SEEDS``): ten more, a standard linear solid each
(``[sim.phantom] relaxation_time_s`` tau log-uniform over 0.3-4 s, ``relaxed_ratio``
E_inf / E_0 uniform over 0.3-0.8, relaxed modulus E_inf over 5-500 kPa on a log scale),
scanned with ``[probe] hold_s = 6`` s, so tau <= 2 s are held at least 3 time constants
and the longer ones show what a short hold gives, and ``[probe] max_force_n = 5`` N (a
stiff sample's instantaneous modulus pushes up to 4 N at full depth; the simulated
robot takes it). Scored:
the relaxation time where the hold is >= 3 tau (goal: median |error| <= 10 %), the
ratio, and the relaxed modulus (the ramp fitted again as the solid answers it, with the
hold's time constant and ratio) against E_inf (goal <= 5 %), beside the same two baselines: the threshold line's slope
as a modulus, and the ramp's own Hertz modulus (which a viscoelastic sample raises
toward E_0 by the ramp's speed); and the share of holds flagged ``relax_unresolved``.

Seeds: the fit's constants were chosen on ``TUNING_SEEDS`` (``--tune``); the benchmark
scores ``SEEDS`` and ``VISCO_SEEDS``. The relaxation fit's constants (5 sigmas, one time
constant, a 20 % error) were set from its definition, not tuned.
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
VISCO_SEEDS = range(7320, 7330)
HOLD_S = 6.0
VISCO_FORCE_N = 5.0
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


def visco_phantom(seed: int) -> tuple[float, float, float]:
    """(E_inf kPa, tau s, ratio) of a viscoelastic seed: E_inf over 5-500 kPa on a log
    scale by its place in ``VISCO_SEEDS``, tau and the ratio drawn."""
    rng = np.random.default_rng([seed, 0x5E5])
    i = VISCO_SEEDS.index(seed)
    E = 5.0 * 100.0 ** (i / (len(VISCO_SEEDS) - 1)) * rng.uniform(0.9, 1.0 if i == len(VISCO_SEEDS) - 1 else 1.1)
    # E_0 = E_inf / ratio at most 1 MPa: the ramp's peak force then stays under 4 N at
    # 1 mm with the 2 mm tip (the stiffest phantom draws a ratio of 0.5-0.8)
    lo = max(0.3, E / 1000.0)
    return float(E), float(np.exp(rng.uniform(math.log(0.3), math.log(4.0)))), float(rng.uniform(lo, 0.8))


def _config(seed: int, E_kpa: float, tau_s: float = 0.0, ratio: float = 1.0, hold_s: float = 0.0,
            max_force_n: float = 2.0):
    from palpation import config
    return config.defaults().updated(
        sim={"seed": int(seed)}, inclusions=[],
        sim_phantom={"size_mm": list(SIZE_MM), "contact": "hertz", "youngs_modulus_mpa": E_kpa / 1000.0,
                     "probe_radius_mm": TIP_MM, "relaxation_time_s": tau_s, "relaxed_ratio": ratio},
        probe={"tip_radius_mm": TIP_MM, "depth_mm": DEPTH_MM, "contact_force_n": 0.005, "approach_margin_mm": 0.4,
               "hold_s": hold_s, "max_force_n": max_force_n},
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


def _kept(s):
    """Finished ramps that met a surface within the force limit and the cells' range."""
    from maps import scanfile
    return s.done & ((s.flags & (scanfile.NO_CONTACT | scanfile.FORCE_LIMIT | scanfile.SATURATED)) == 0)


def _line_modulus(b, nu: float):
    """The baseline: the threshold line's slope as a Hertz contact stiffness at full depth D,
    k = 2 E/(1 - nu^2) sqrt(R D); (moduli kPa, the ramps that have one)."""
    e = b.stiffness * (1 - nu ** 2) / (2.0 * math.sqrt(TIP_MM * DEPTH_MM)) * 1000.0
    return e, _kept(b) & np.isfinite(e)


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
    done = _kept(s)
    truth_e = rig.phantom.modulus(s.x, s.y) * 1000.0
    truth_z = rig.surface_z_at(s.x, s.y)
    e_lin, lin = _line_modulus(b, cfg.probe.poisson_ratio)
    has = done & np.isfinite(s.modulus)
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


def run_visco(seed: int, tmp: Path) -> dict:
    import maps
    from palpation import factory
    E, tau, ratio = visco_phantom(seed)
    cfg = _config(seed, E, tau, ratio, HOLD_S, VISCO_FORCE_N)
    path = tmp / f"{seed}-v.h5"
    _scan(cfg, path)
    _scan(_config(seed, E, tau, ratio, max_force_n=VISCO_FORCE_N), tmp / f"{seed}-v-line.h5", threshold_only=True)
    s = maps.read_samples(path)
    b = maps.read_samples(tmp / f"{seed}-v-line.h5")
    rig = factory.build_rig(cfg)
    done = _kept(s)
    truth = rig.phantom.modulus(s.x, s.y) * 1000.0
    e_lin, lin = _line_modulus(b, cfg.probe.poisson_ratio)
    res = done & np.isfinite(s.relax_time)
    rel = done & np.isfinite(s.relaxed_modulus)
    ramp = done & np.isfinite(s.modulus)

    def med(v):
        return float(np.median(v)) if len(v) else np.nan
    return dict(seed=seed, E=E, tau=tau, ratio=ratio, held=HOLD_S >= 3 * tau, n=int(done.sum()),
                flagged=1.0 - res.sum() / max(1, done.sum()),
                tau_err=med(np.abs(s.relax_time[res] / tau - 1)), ratio_err=med(np.abs(s.relaxed_ratio[res] - ratio)),
                e_err=med(np.abs(s.relaxed_modulus[rel] / truth[rel] - 1)),
                e_err_ramp=med(np.abs(s.modulus[ramp] / truth[ramp] - 1)),
                e_err_lin=med(np.abs(e_lin[lin] / truth[lin] - 1)))


def main_visco(quick: bool = False) -> bool:
    seeds = list(VISCO_SEEDS[::3] if quick else VISCO_SEEDS)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for seed in seeds:
            r = run_visco(seed, Path(d))
            rows.append(r)
            print(f"  seed {seed}: E_inf {r['E']:6.1f} kPa, tau {r['tau']:.2f} s, ratio {r['ratio']:.2f}, hold "
                  f"{HOLD_S / r['tau']:.1f} tau; unresolved {r['flagged']:.0%}; |tau error| {r['tau_err']:.1%}, "
                  f"|ratio error| {r['ratio_err']:.3f}, |E_inf error| {r['e_err']:.1%} (ramp's Hertz "
                  f"{r['e_err_ramp']:.1%}, line {r['e_err_lin']:.1%})")
    held = [r for r in rows if r["held"]]
    short = [r for r in rows if not r["held"]]
    print(f"mechanics: {len(rows)} viscoelastic phantoms (seeds {seeds[0]}-{seeds[-1]}), hold {HOLD_S:g} s; "
          f"{len(held)} held >= 3 tau; the worst phantom of each figure")
    ok = True
    t = max((r["tau_err"] for r in held), default=np.nan)
    ok &= report("mechanics: median |relaxation time error|, hold >= 3 tau (worst)", f"{t:.1%}", "-", 1.0, "<= 10 %",
                 bool(held) and t <= 0.10)
    ok &= report("mechanics: median |E_inf / E_0 error|, hold >= 3 tau (worst)",
                 f"{max((r['ratio_err'] for r in held), default=np.nan):.3f}", "-", 1.0, "(reported)", True)
    e = float(np.nanmax([r["e_err"] for r in rows]))
    e_ramp = float(np.nanmax([r["e_err_ramp"] for r in rows]))
    e_lin = float(np.nanmax([r["e_err_lin"] for r in rows]))
    ok &= report("mechanics: median |relaxed E error| (worst)", f"{e:.1%}",
                 f"{e_lin:.1%} line, {e_ramp:.1%} ramp's Hertz", e / max(e_lin, 1e-9), "<= 5 %", e <= 0.05)
    ok &= report("mechanics: holds flagged unresolved, hold >= 3 tau / shorter (worst)",
                 f"{max((r['flagged'] for r in held), default=np.nan):.0%}",
                 f"{min((r['flagged'] for r in short), default=np.nan):.0%} shorter (least)", 1.0, "(reported)", True)
    return ok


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
    if seeds is None or list(seeds) == list(SEEDS):
        ok &= main_visco(quick)
    return ok


if __name__ == "__main__":
    tune = "--tune" in sys.argv
    sys.exit(0 if main("--quick" in sys.argv, seeds=TUNING_SEEDS if tune else None) else 1)

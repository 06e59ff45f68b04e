"""Calibrate the bump model (``maps.bump``) on the simulated rig and write
``maps/bump_table.py``: ``python -m benchmarks.calibrate_bump [--quick] [--dry-run]
[--signal stiffness|modulus] [--jobs N]``.

Phantoms of calibration seeds 1000-1039 (``benchmarks._sim.CALIBRATION_SEEDS``; the
benchmark never scores them): 60 x 40 mm strips 12-25 mm thick with up to six balls of
3-15 mm (less where the strip is too thin for them) at 0.5-3 mm depth, 4 mm or more
apart, scanned end to end on a 1 mm grid. The thicknesses vary so that the thin-layer
law's shape is told apart from any one strip's background. The
coefficients are fitted to the samples near the true balls, over a background fitted
to the rest (as the detector does, with the true balls masked). The systematic errors
are then measured by running the detector with the new coefficients on seeds 1040-1059
and comparing its fitted diameters and depths with the truth: the systematic term is
their rms error, added in quadrature to each fit's own. Seeds 1060-1079
(inclusion-free, with more spikes) give the largest false-candidate significance, to
check the threshold against.

``--signal modulus`` calibrates the table of the Hertz modulus instead (``MODULUS_TABLE``,
what ``[detect] signal = "modulus"`` uses): the same phantoms with a spherical tip
(``[sim.phantom] contact = "hertz"``), whose ramps the surface search fits. Over a ball
the modulus rises by the sphere's thin-layer factor f(sqrt(R d) / h) averaged over the
ramp's depths d, again a polynomial in 1/h, so the model's form holds with its own
coefficients. Each such scan takes about a minute, so this table is fitted on the first
16 fitting seeds, its systematic terms on 10 and its threshold check on 8 (``--jobs 2``
scans two phantoms at a time).
"""
from __future__ import annotations

import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

import maps
from maps import bump
from maps.background import Trend
from maps.detect import DetectParams, detect_inclusions
from maps.matched import lattice_from_samples
from maps.stiffness import noise_sigma

from ._sim import CALIBRATION_SEEDS, random_layout, scan, usable

LENGTH_MM, WIDTH_MM = 60.0, 40.0
DIAMETERS_MM, DEPTHS_MM, LAYERS_MM = (3.0, 15.0), (0.5, 3.0), (12.0, 25.0)
#: the reference thickness, mm: the stored model's, for a sample whose thickness is not
#: given (the simulated rig's default strip)
REFERENCE_LAYER_MM = 15.0
TABLE = Path(__file__).resolve().parents[1] / "maps" / "bump_table.py"


def layout(seed):
    """(size_mm, balls) of a calibration seed: its thickness first, then balls that fit in it."""
    rng = np.random.default_rng([seed, 11])
    T = round(float(rng.uniform(*LAYERS_MM)), 1)
    d_hi = min(DIAMETERS_MM[1], T - DEPTHS_MM[1] - 0.2)
    return (LENGTH_MM, WIDTH_MM, T), random_layout(rng, (LENGTH_MM, WIDTH_MM), 6, (DIAMETERS_MM[0], d_hi), DEPTHS_MM,
                                                   gap_mm=4.0)


def true_background(x, y, k, balls, trend_mm):
    """Trend fitted outside the true balls (+1.5 mm) and the noise there."""
    xs, ys, Z, _ = lattice_from_samples(x, y, k, 1.0)
    X, Y = np.meshgrid(xs, ys)
    out = np.zeros(Z.shape, bool)
    for x0, y0, d, _ in balls:
        out |= np.hypot(X - x0, Y - y0) < d / 2 + 1.5
    free = np.isfinite(Z) & ~out
    box = (xs[0], xs[-1], ys[0], ys[-1])
    deg = tuple(int(min(3, (hi - lo) // trend_mm)) for lo, hi in ((box[0], box[1]), (box[2], box[3])))
    t = Trend.fit(X[free], Y[free], Z[free], deg, box)
    return t(x, y), noise_sigma(np.where(free, Z, np.nan))


#: per signal: the phantom's extra [sim.phantom] keys, the table's name in bump_table.py,
#: the (fit, systematic, inclusion-free) seed counts, the search's start
SIGNALS = {
    "stiffness": dict(phantom={}, table="TABLE", counts=(40, 20, 20), start=((0.8, 0.6, 0.4, 0.05), 0.45)),
    "modulus": dict(phantom={"contact": "hertz"}, table="MODULUS_TABLE", counts=(16, 10, 8),
                    start=((0.5, 0.5, 0.2, 0.02), 0.3)),
}


def _scan_one(job):
    """((x, y, value), contact size) of one calibration scan (a process pool's task): the
    usable points with the signal, and for the modulus the tip's contact size at full
    indentation, sqrt(R D) mm (``maps.contact.contact_size_mm``; NaN for the stiffness)."""
    from maps.contact import contact_size_mm
    from palpation import config
    from palpation.procedure import indentation_mm

    seed, size, incs, signal, extra = job
    with tempfile.TemporaryDirectory() as d:
        _, smp = scan(seed, size, incs, Path(d) / "c.h5", phantom={**SIGNALS[signal]["phantom"], **extra})
    got = usable(smp, signal)
    if signal != "modulus":
        return got, float("nan")
    probe = config.defaults().probe
    return got, contact_size_mm(indentation_mm(smp, probe.depth_mm)[smp.usable], probe.tip_radius_mm)


def _model_for(model, contact_mm, layer_mm):
    """The model carried to one scan: its thickness, and for a modulus table its contact size."""
    model = model.with_layer(layer_mm)
    return model.at_contact(contact_mm) if np.isfinite(model.contact_mm) and np.isfinite(contact_mm) else model


def _scans(seeds, signal, jobs, *, free=False):
    """The scans of ``seeds`` (their layouts; inclusion-free and spikier when ``free``), in order."""
    extra = {"spikes": 12, "nonuniformity": 0.08} if free else {}
    work = [(s, layout(s)[0], [] if free else layout(s)[1], signal, extra) for s in seeds]
    if jobs <= 1:
        return [_scan_one(w) for w in work]
    with ProcessPoolExecutor(jobs) as pool:
        return list(pool.map(_scan_one, work))


def _table_text(name: str, model) -> str:
    return (f"{name} = {{\n"
            f"    \"coeffs\": ({', '.join(repr(round(c, 6)) for c in model.coeffs)}),\n"
            f"    \"rho_mm\": {round(model.rho_mm, 6)!r},\n"
            f"    \"layer_mm\": {model.layer_mm!r},\n"
            f"    \"diameter_sys_mm\": {round(model.diameter_sys_mm, 4)!r},\n"
            f"    \"depth_sys_mm\": {round(model.depth_sys_mm, 4)!r},\n"
            f"    \"diameter_range_mm\": {model.diameter_range_mm!r},\n"
            f"    \"depth_range_mm\": {model.depth_range_mm!r},\n"
            f"    \"layer_range_mm\": {model.layer_range_mm!r},\n"
            f"    \"note\": {model.note!r},\n"
            + (f"    \"contact_mm\": {round(model.contact_mm, 5)!r},\n" if np.isfinite(model.contact_mm) else "")
            + "}\n")


def write_table(signal: str, model) -> None:
    """Write ``model`` as the signal's table in ``maps/bump_table.py``, keeping the other
    signal's stored table."""
    tables = {sig: (model if sig == signal else bump.BumpModel.stored(sig)) for sig in SIGNALS}
    TABLE.write_text(
        '"""The bump model\'s calibration tables: ``TABLE`` for the stiffness map, ``MODULUS_TABLE``\n'
        'for the Hertz modulus map. Generated by ``python -m benchmarks.calibrate_bump [--signal modulus]``;\n'
        'do not edit by hand (rerun it, on the lab\'s own phantoms for real silicone)."""\n'
        + "".join(_table_text(SIGNALS[sig]["table"], m) for sig, m in tables.items()))
    print(f"  wrote {TABLE} ({SIGNALS[signal]['table']})")


def main(quick: bool = False, write: bool = True, signal: str = "stiffness", jobs: int = 1) -> bool:
    spec = SIGNALS[signal]
    n_fit, n_sys, n_free = (8, 6, 4) if quick else spec["counts"]
    seeds = list(CALIBRATION_SEEDS)
    fit_seeds = seeds[:n_fit]
    sys_seeds = seeds[40:40 + n_sys]
    free_seeds = seeds[60:60 + n_free]
    p = DetectParams()
    print(f"calibrate_bump ({signal}): scanning {n_fit + n_sys + n_free} phantoms", flush=True)
    scans, contacts = [], []
    for s, ((x, y, k), contact) in zip(fit_seeds, _scans(fit_seeds, signal, jobs)):
        contacts.append(contact)
        size, incs = layout(s)
        balls = np.array([[*i["center_mm"], i["diameter_mm"], i["depth_mm"]] for i in incs])
        bg, sg = true_background(x, y, k, balls, p.trend_mm)
        scans.append(dict(x=x, y=y, k=k, background=bg, sigma=sg, balls=balls, layer_mm=size[2]))
    n_balls = sum(len(s["balls"]) for s in scans)
    model = bump.calibrate(scans, start=bump.BumpModel(*spec["start"], REFERENCE_LAYER_MM))
    # the fitting scans share one silicone, tip and depth, so one contact size: their median
    s0 = float(np.nanmedian(contacts)) if np.isfinite(contacts).any() else float("nan")
    model = replace(model, contact_mm=s0)
    if np.isfinite(s0):
        print(f"  contact size sqrt(R D) {s0:.4f} mm (scans {np.nanmin(contacts):.4f}-{np.nanmax(contacts):.4f} mm)")
    print(f"calibrate_bump: {len(scans)} phantoms (seeds {fit_seeds[0]}-{fit_seeds[-1]}), {n_balls} balls, "
          f"{min(s['layer_mm'] for s in scans):g}-{max(s['layer_mm'] for s in scans):g} mm thick")
    print(f"  coefficients c1..c4 = {', '.join(f'{c:.5g}' for c in model.coeffs)}; footprint rho = {model.rho_mm:.4f} mm")
    # systematic errors, on other seeds, through the whole detector
    errs, stats = [], []
    by_size = []
    for s, (got, contact) in zip(sys_seeds, _scans(sys_seeds, signal, jobs)):
        size, incs = layout(s)
        res = detect_inclusions(maps.build_map(*got), samples=got, model=_model_for(model, contact, size[2]))
        sc = maps.score(res, incs)
        for mt in sc["matches"]:
            det, t = res[mt["detection"]], incs[mt["truth"]]
            errs.append((det.diameter_mm - t["diameter_mm"], det.depth_mm - t["depth_mm"]))
            stats.append((det.diameter_std_mm, det.depth_std_mm))
            by_size.append(t["diameter_mm"])
    errs, stats, by_size = np.array(errs), np.array(stats), np.array(by_size)
    for lo, hi in ((3, 6), (6, 9), (9, 12), (12, 15.01)):
        sel = (by_size >= lo) & (by_size < hi)
        if sel.any():
            print(f"    balls of {lo:g}-{hi:g} mm: {int(sel.sum())}, diameter error mean {errs[sel, 0].mean():+.3f} "
                  f"worst {errs[sel, 0][np.argmax(np.abs(errs[sel, 0]))]:+.3f} mm")
    # the held-out rms error itself (not less the statistical part): the fit's own
    # error can collapse where the model's edge is steep, and the stated error must
    # still cover the truth
    sys_ = np.sqrt(np.mean(errs ** 2, axis=0))
    print(f"  held-out seeds {sys_seeds[0]}-{sys_seeds[-1]}: {len(errs)} balls; diameter error mean {errs[:, 0].mean():+.3f}"
          f" rms {np.sqrt(np.mean(errs[:, 0] ** 2)):.3f} mm, depth error mean {errs[:, 1].mean():+.3f}"
          f" rms {np.sqrt(np.mean(errs[:, 1] ** 2)):.3f} mm")
    print(f"  systematic terms: diameter {sys_[0]:.3f} mm, depth {sys_[1]:.3f} mm")
    model = bump.BumpModel(model.coeffs, model.rho_mm, REFERENCE_LAYER_MM, float(sys_[0]), float(sys_[1]),
                           DIAMETERS_MM, DEPTHS_MM, LAYERS_MM, contact_mm=s0, note=(
                           f"fitted by benchmarks.calibrate_bump --signal {signal} on {len(scans)} simulated phantoms"
                           f"{' with a spherical tip' if signal == 'modulus' else ''} (seeds "
                           f"{fit_seeds[0]}-{fit_seeds[-1]}, {n_balls} balls of 3-15 mm at 0.5-3 mm, in strips "
                           f"12-25 mm thick); systematic terms from seeds {sys_seeds[0]}-{sys_seeds[-1]}"))
    worst = 0.0
    for s, (got, contact) in zip(free_seeds, _scans(free_seeds, signal, jobs, free=True)):
        size, _ = layout(s)
        res = detect_inclusions(maps.build_map(*got), samples=got, model=_model_for(model, contact, size[2]),
                                threshold_sigma=1e9)
        # the threshold is checked first, so every candidate says "below": judge the
        # rest here, as the detector would
        x, y, _ = got
        big = [c.snr for c in res.candidates
               if p.min_diameter_mm <= c.diameter_mm <= p.max_diameter_mm and c.depth_mm <= p.max_depth_mm
               and x.min() <= c.center_mm[0] <= x.max() and y.min() <= c.center_mm[1] <= y.max()]
        worst = max([worst] + big)
    print(f"  inclusion-free seeds {free_seeds[0]}-{free_seeds[-1]}: strongest false candidate of "
          f"plausible size and depth at {worst:.2f} sigma (threshold_sigma {p.threshold_sigma:g})")
    if write:
        write_table(signal, model)
    return True


if __name__ == "__main__":
    import argparse
    ap = argparse.ArgumentParser(prog="python -m benchmarks.calibrate_bump", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a few phantoms only (a smoke run; not for the table)")
    ap.add_argument("--dry-run", action="store_true", help="print the fit, write no table")
    ap.add_argument("--signal", choices=tuple(SIGNALS), default="stiffness", help="the map the table is for")
    ap.add_argument("--jobs", type=int, default=1, help="phantoms scanned at once (processes)")
    a = ap.parse_args()
    sys.exit(0 if main(a.quick, write=not a.dry_run, signal=a.signal, jobs=max(1, a.jobs)) else 1)

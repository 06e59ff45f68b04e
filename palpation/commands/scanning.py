"""The commands that make scan files: ``config``, ``scan`` (and its dry run), ``watch``
and ``import``."""
from __future__ import annotations

import math
import sys

import numpy as np

from ..errors import BadInput
from ..stored import plan_boxes
from .common import checked_picture, drawing, print_detections, scan_errors


def cmd_config(args):
    from ..config import default_toml
    sys.stdout.write(default_toml())
    return 0


@scan_errors
def cmd_scan(args):
    from pathlib import Path

    from .. import config
    from ..jobs import hms
    from ..pricing import dry_run
    from ..run import run_scan

    if args.output is not None and not args.output.strip():
        raise BadInput("-o/--output is empty: give the scan file's name, such as scan.h5")
    if args.plot and not args.dry_run:   # before anything connects or moves
        raise BadInput(f"--plot {args.plot} draws the planned path of a dry run: use 'palpation scan --dry-run --plot "
                       f"{args.plot}'; a scan saves its map picture beside the scan file, and 'palpation show SCAN.h5 "
                       "--kind path' draws the path it took")
    cfg = config.load(args.config)
    out = Path("scan.h5" if args.output is None else args.output)
    if args.dry_run:
        d = dry_run(cfg)
        if d["strategy"] == "sliding":
            print_sliding_plan(d, cfg)
            if args.plot:
                from maps.plots import plot_path
                from ..planning import make_plan
                pts = make_plan(cfg)[0].candidate_points()
                with drawing(checked_picture(args.plot)):
                    plot_path(pts[:, 0], pts[:, 1], np.zeros(len(pts), bool), np.full(len(pts), np.nan), args.plot,
                              title="Planned sliding ramps", **plan_boxes(cfg))
                print(f"  plan picture: {args.plot}")
            print("  dry run: nothing moved")
            return 0
        if d["strategy"] == "adaptive":
            print(f"Plan: adaptive on the {d['grid']} lattice ({d['lattice']} points, step {cfg.scan.step_mm:g} mm): "
                  f"a coarse pass of {d['min_probes']} points (step {d['coarse_step_mm']:g} mm), then batches where "
                  f"the map cannot yet tell inclusion from silicone; {d['min_probes']} to {d['max_probes']} probes"
                  + ("" if cfg.scan.budget else " (no budget: at most the whole lattice)"))
        else:
            print(f"Plan: {d['points']} points ({d['grid']} grid, {cfg.scan.order}), "
                  f"step {cfg.scan.step_mm:g} mm")
        if d["surface"] == "search":
            print(f"  surface search from travel at Z = {d['z_travel_mm']:g} mm; contact expected near Z = "
                  f"{cfg.scan.surface_z_mm:g} mm, searched to Z = {d['z_search_mm']:g} mm at most")
        else:
            print(f"  travel at Z = {d['z_travel_mm']:g} mm, indent to Z = {d['z_indent_mm']:g} mm")
        how = "" if d["exact"] else f" (the first {d['priced']} points priced, the rest extrapolated)"
        if d["strategy"] == "adaptive":
            print(f"  coarse pass: path length {d['path_length_mm'] / 1000:.2f} m, predicted duration "
                  f"{hms(d['predicted_duration_s'])} (motion {hms(d['motion_s'])}){how}")
            if d["max_probes"] > d["min_probes"]:
                print(f"  whole scan: {hms(d['min_duration_s'])} to {hms(d['max_duration_s'])} (the upper bound "
                      f"crosses the field before each of the {d['max_probes'] - d['min_probes']} further probes)")
            else:
                print("  whole scan: the coarse pass alone (the budget allows no more)")
        else:
            print(f"  path length {d['path_length_mm'] / 1000:.2f} m, predicted duration "
                  f"{hms(d['predicted_duration_s'])} (motion {hms(d['motion_s'])}){how}")
        if cfg.stage.driver == "grbl":
            print("  (with the default motion model: a scan uses the controller's own $110-$122 rates and "
                  "accelerations, which 'palpation hardware check' prints)")
        print(f"  every target within the stage's soft limits {d['limits']} mm")
        print(bench_note(cfg, d.get("max_duration_s", d["predicted_duration_s"])))
        if note := region_note(cfg):
            print(note)
        if args.plot:
            from maps.plots import plot_path
            from ..planning import make_plan
            plan = make_plan(cfg)[0]
            pts = plan.candidate_points()
            if d["strategy"] == "adaptive":   # what is planned before anything is measured: the coarse pass
                pts = pts[plan.coarse]
            with drawing(checked_picture(args.plot)):
                plot_path(pts[:, 0], pts[:, 1], np.zeros(len(pts), bool), np.full(len(pts), np.nan), args.plot,
                          title="Planned coarse pass" if d["strategy"] == "adaptive" else "Planned scan path",
                          **plan_boxes(cfg))
            print(f"  plan picture: {args.plot}")
        print("  dry run: nothing moved")
        return 0
    res = run_scan(cfg, out, resume=args.resume, force=args.force, save_picture=not args.no_plot)
    if res.status == "already complete":
        print(f"{out}: the scan is already complete ({res.points_done} points); nothing was moved. "
              f"Rebuild its map with 'palpation map {out}', or detect again with 'palpation detect {out}'.")
        return 0
    what = "ramps" if cfg.scan.strategy == "sliding" else "points"
    print(f"Scan complete: {res.points_done} {what} ({res.measured_now} this run) in {res.duration_s:.1f} s -> {res.path}")
    for device, stats in (res.recoveries or {}).items():
        print(f"  {device}: the serial line needed " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in sorted(stats.items())))
    for device, counts in (res.traffic or {}).items():
        print(f"  {device}: serial traffic " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    print_detections(res.inclusions, out)
    if res.picture:
        print(f"Map picture: {res.picture}")
    return 0


def region_note(cfg) -> str | None:
    """On the simulated rig, a warning when the planned region reaches beyond the
    simulated sample (its corner at stage X = Y = 0): those points would measure no
    tissue. (A region inside it, leaving some of it unscanned, is a partial scan.)"""
    if cfg.stage.driver != "sim":
        return None
    (x0, x1), (y0, y1) = cfg.scan.x_mm, cfg.scan.y_mm
    sx, sy = cfg.sim_phantom.size_mm[:2]
    tol = 0.5 * cfg.scan.step_mm
    if x0 >= -tol and y0 >= -tol and x1 <= sx + tol and y1 <= sy + tol:
        return None
    return (f"  warning: the scan region X {x0:g} to {x1:g} mm, Y {y0:g} to {y1:g} mm reaches beyond the simulated "
            f"sample (X 0 to {sx:g} mm, Y 0 to {sy:g} mm, [sim.phantom] size_mm): points there meet no tissue; "
            "set [scan] x_mm and y_mm within it")


def bench_note(cfg, seconds: float) -> str:
    """What a dry run's durations are: the bench's, and on the simulated rig what its
    ``[sim] time_scale`` makes of the longest of them (``seconds``)."""
    from ..jobs import hms
    if cfg.stage.driver != "sim":
        return "  durations: the bench's, from this stage's motion model and the load cells' reading times"
    ts = cfg.sim.time_scale
    then = ("[sim] time_scale = 0 runs them as fast as this computer goes (seconds to minutes)" if ts == 0 else
            f"[sim] time_scale = {ts:g} takes about {hms(seconds * ts)} of wall time for {hms(seconds)}")
    return f"  durations: the bench's (a real stage and load cells); on the simulated rig, {then}"


def print_sliding_plan(d: dict, cfg):
    """A sliding plan's dry run: its lines, ramps, motion and price."""
    from ..jobs import hms
    print(f"Plan: sliding, {d['lines']} lines along stage {d['axis']} ({d['line_spacing_mm']:.3g} mm apart, serpentine) "
          f"at {d['speed_mm_s']:g} mm/s; {d['ramps_per_line']} ramps per line, {d['points']} in all "
          f"({d['readings']} readings)")
    print(f"  indentation {d['depth_mm'] - d['modulation_mm']:.3g} to {d['depth_mm']:g} mm below the followed surface "
          f"at {d['modulation_hz']:g} Hz (peak Z acceleration {d['peak_z_acceleration']:.0f} mm/s^2 of "
          f"{d['z_accel_limit']:g}); eq (21)'s plane along the slip: conditioning {d['conditioning']:.2f}")
    if d["peak_z_acceleration"] > d["z_accel_limit"]:
        print(f"  warning: the modulation asks more Z acceleration than the stage's {d['z_accel_limit']:g} mm/s^2: "
              "lower [scan] modulation_hz or modulation_mm")
    print(f"  travel between lines at Z = {d['z_travel_mm']:g} mm; the first line's start finds the surface near "
          f"Z = {cfg.scan.surface_z_mm:g} mm")
    print(f"  path length {d['path_length_mm'] / 1000:.2f} m, predicted duration {hms(d['predicted_duration_s'])} "
          f"(motion {hms(d['motion_s'])}), line turns and accelerations included")
    print(f"  every target within the stage's soft limits {d['limits']} mm")
    print(bench_note(cfg, d["predicted_duration_s"]))
    if note := region_note(cfg):
        print(note)


@scan_errors
def cmd_watch(args):
    from pathlib import Path

    from .. import watch

    if not (math.isfinite(args.interval) and 0.1 <= args.interval <= 3600):
        raise BadInput(f"--interval must be 0.1 to 3600 seconds, got {args.interval:g}")
    window = not args.no_window and watch.has_display()
    out = Path(args.output) if args.output else None
    if out is None and not window:
        out = Path(args.scan).with_name(Path(args.scan).stem + "_watch.png")
    if out is not None:
        checked_picture(out)
    first = watch.snapshot(args.scan)   # a file that is not a scan file: one line, before any window opens
    if first.running and out is not None and not window:
        print(f"Watching {args.scan} (no display: the view is {out}, rewritten every {args.interval:g} s; "
              "Ctrl+C stops watching, not the scan)")
    try:
        with drawing(out or "the window"):
            snap = watch.watch(args.scan, out=out, interval_s=args.interval, window=window, first=first)
    except KeyboardInterrupt:
        print("Stopped watching; the scan goes on.")
        return 0
    if not snap.running:
        print(f"{args.scan}: not running: {snap.status}; drawn once" + (f" -> {out}" if out else ""))
    return 0


@scan_errors
def cmd_import(args):
    from pathlib import Path

    from .. import config
    from ..importing import import_probing

    if args.output is not None and not args.output.strip():
        raise BadInput("-o/--output is empty: give the scan file's name, such as probing.h5")
    if args.what == "sliding":
        return _import_sliding(args)
    if args.min_contact_steps < 2:
        raise BadInput(f"--min-contact-steps must be 2 or more (a line needs two points), got {args.min_contact_steps}")
    import math
    lo, hi = config.TIP_RADIUS_MM
    if args.tip_radius_mm is not None and not (math.isfinite(args.tip_radius_mm) and lo <= args.tip_radius_mm <= hi):
        raise BadInput(f"--tip-radius-mm must be the tip's radius in mm, {lo:g} to {hi:g}, got {args.tip_radius_mm}")
    if args.poisson is not None and not (math.isfinite(args.poisson) and -1 < args.poisson <= 0.5):
        raise BadInput(f"--poisson must be a Poisson ratio > -1 and <= 0.5 (0.5: incompressible), got {args.poisson}")
    cfg = _scattered_config(config.load(args.config), args.config, "an import's records")
    out = Path(args.output) if args.output else Path(args.data).with_suffix(".h5")
    res = import_probing(cfg, args.data, out, force=args.force, sign=args.force_sign,
                         min_contact_steps=args.min_contact_steps, save_picture=not args.no_plot,
                         tip_radius_mm=args.tip_radius_mm, poisson=args.poisson)
    print(f"Imported {res.points} points from {args.data}: {res.usable} with a stiffness, {res.with_modulus} with a "
          f"Hertz modulus (median {res.modulus_median_kpa:.4g} kPa) -> {res.path}")
    return _imported(res, out, f"  normal force {res.sign_how}; force noise {res.noise_n:.4g} N",
                     f"  surface: a plane tilted {res.tilt_deg:.1f} deg, the points within {res.height_range_mm:.2f} "
                     "mm of it")


def _imported(res, out, *lines) -> int:
    """The end of an import's report: its flagged counts, ``lines``, the detections, the picture."""
    for name, count in res.flagged.items():
        print(f"  {count} flagged {name}")
    for line in lines:
        print(line)
    print_detections(res.inclusions, out)
    if res.picture:
        print(f"Map picture: {res.picture}")
    return 0


def _scattered_config(cfg, source, what: str):
    """``cfg`` for points off a lattice: ``[detect] signal = "modulus"`` is refused, since
    scattered points are detected on their stiffness."""
    if cfg.detect.signal == "modulus":
        raise BadInput(f"{source or 'the default config'}: [detect] signal = \"modulus\": {what} are scattered "
                       "points, detected on their stiffness; set signal = \"stiffness\"")
    return cfg


def _import_sliding(args):
    from pathlib import Path

    from .. import config
    from ..importing import import_sliding
    cfg = _scattered_config(config.load(args.config), args.config, "a sliding record's ramps")
    out = Path(args.output) if args.output else Path(args.data).with_suffix(".h5")
    res = import_sliding(cfg, args.data, out, force=args.force, save_picture=not args.no_plot)
    print(f"Imported {res.readings} readings from {args.data}: {res.ramps} ramps, {res.usable} with a stiffness "
          f"-> {res.path}")
    return _imported(res, out, f"  surface normal {res.normals}; a plane tilted {res.tilt_deg:.1f} deg; force noise "
                               f"{res.noise_n:.4g} N")

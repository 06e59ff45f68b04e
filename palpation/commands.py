"""Handlers of the CLI subcommands. Heavy imports stay inside each handler."""
from __future__ import annotations

import dataclasses
import json
import math
import sys

import numpy as np

from .batch import STDOUT_NAMES, each_file as _each_file, summary_row as _summary_row, with_file as _with_file
from .errors import BadInput, RunFailed
from .figures import fmt_number
from .jobs import writing
from .stored import file_config, plan_boxes, relaxation_summary, scanned_region


def _fmt_matrix(m, fmt="{:9.4f}"):
    return "\n".join("    [" + " ".join(fmt_number(v, fmt) for v in row) + " ]" for row in np.atleast_2d(m))


def cmd_analyze(args):
    import estimator as est

    length = est.RobotParams.paper().length_mm if args.length_mm is None else args.length_mm
    if not (math.isfinite(length) and 0 < length <= 1000):   # [robot] length_mm's range
        raise BadInput(f"--length-mm must be a length in mm, > 0 and <= 1000, got {args.length_mm}")
    for flag, v in (("--theta-l", args.theta_l), ("--delta", args.delta)):
        if not math.isfinite(v):
            raise BadInput(f"{flag} must be a finite angle in degrees, got {v}")
    if not (0 < args.theta_l <= 180):
        raise BadInput(f"--theta-l must be in (0, 180] degrees (90 = straight), got {args.theta_l}")
    if not abs(args.delta) <= 360:   # [probe] delta_deg's range
        raise BadInput(f"--delta must be within +/-360 degrees, got {args.delta:g}")
    psi = np.radians([args.theta_l, args.delta])
    try:
        s = est.sensibility(psi, length, normal=args.normal)
    except ValueError as exc:
        raise BadInput(f"--normal: {exc}") from None
    if args.json:
        out = s.to_dict()
        out.update({"theta_l_deg": args.theta_l, "delta_deg": args.delta, "length_mm": length})
        print(json.dumps(out))
    else:
        print(f"Sensibility at theta_L = {args.theta_l:g} deg, delta = {args.delta:g} deg, L = {length:g} mm")
        print("  J_x_psi (rows v [mm/rad], w [rad/rad]), eq (6):")
        print(_fmt_matrix(s.jacobian))
        print(f"  singular values D_x (mm/rad), eq (23): {s.singular_values[0]:.4f}, {s.singular_values[1]:.4f}")
        print(f"  sensible directions: {s.rank}   insensible: {6 - s.rank}")
        print("  U_x (columns 1..rank sensible):")
        print(_fmt_matrix(s.U))
        print("  V_x:")
        print(_fmt_matrix(s.V))
        print("  screws of U_x columns, eq (31) (ray coordinates):")
        print("    col  kind        direction                   point (mm)                  pitch (mm)")
        for k, sc in enumerate(s.screws):
            kind = "sensible" if k < s.rank else "insensible"
            pt = "       (none)" if np.isnan(sc.point).any() else " ".join(fmt_number(v, "{:8.3f}") for v in sc.point)
            pitch = "inf" if math.isinf(sc.pitch) else fmt_number(sc.pitch)
            print(f"    {k + 1:>3}  {kind:<10} " + " ".join(fmt_number(v, "{:7.4f}") for v in sc.direction)
                  + f"   {pt:<27} {pitch}")
        if s.normal_fraction is not None:
            verdict = "insensible" if s.normal_fraction < 1e-6 else "sensible"
            print(f"  normal force: fraction in the sensible space {s.normal_fraction:.4f}, "
                  f"gain {s.normal_gain_mm:.4f} N mm/N ({verdict})")
    if args.plot:
        from .figures import plot_sensibility
        with _drawing(_picture(args.plot)):
            plot_sensibility(psi, length, args.plot)
        if not args.json:
            print(f"  Fig. 6 picture: {args.plot}")
    return 0


# -- scan files ------------------------------------------------------------------------

def _scan_errors(fn):
    """Turn a ScanFileError (bad file) into BadInput (exit 2)."""
    import functools

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        from maps import ScanFileError
        try:
            return fn(*a, **kw)
        except ScanFileError as exc:
            raise BadInput(str(exc)) from None
    return wrapper


def _picture(path, default_format=".png"):
    """Check a picture's path before any work (BadInput, one line, when it cannot be written)."""
    from maps.plots import check_picture_path
    try:
        check_picture_path(path, default_format)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    return path


def _not_an_input(out, inputs: dict):
    """BadInput when the output ``out`` is one of the command's ``inputs`` (a descriptor
    or standard output opened on it too: ``maps.outputs.refuse_inputs``)."""
    from maps import outputs
    try:
        outputs.refuse_inputs(out, inputs)
    except outputs.OutputError as exc:
        raise BadInput(str(exc)) from None


def _drawing(path):
    """A context in which a failed write of the picture ``path`` is one line (exit 2)."""
    import contextlib

    @contextlib.contextmanager
    def guard():
        try:
            yield
        except BrokenPipeError:
            raise
        except OSError as exc:
            import errno

            from maps.scanfile import write_hint
            # a path the user can fix is bad input; a full disk or a failing device is a failed run
            err = BadInput if exc.errno in (errno.EACCES, errno.EPERM, errno.ENOENT, errno.EISDIR) else RunFailed
            raise err(f"{path}: cannot write the picture ({exc.strerror or exc}); {write_hint(exc)}") from None
        except ValueError as exc:   # the path changed under us (check_picture_path again)
            if str(path) in str(exc):
                raise BadInput(str(exc)) from None
            raise
    return guard()


def cmd_config(args):
    from .config import default_toml
    sys.stdout.write(default_toml())
    return 0


@_scan_errors
def cmd_scan(args):
    from pathlib import Path

    from . import config
    from .jobs import hms
    from .run import dry_run, run_scan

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
            _print_sliding_plan(d, cfg)
            if args.plot:
                from maps.plots import plot_path
                from .run import make_plan
                pts = make_plan(cfg)[0].candidate_points()
                with _drawing(_picture(args.plot)):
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
        print(_bench_note(cfg, d.get("max_duration_s", d["predicted_duration_s"])))
        if note := _region_note(cfg):
            print(note)
        if args.plot:
            from maps.plots import plot_path
            from .run import make_plan
            plan = make_plan(cfg)[0]
            pts = plan.candidate_points()
            if d["strategy"] == "adaptive":   # what is planned before anything is measured: the coarse pass
                pts = pts[plan.coarse]
            with _drawing(_picture(args.plot)):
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
    _print_detections(res.inclusions, out)
    if res.picture:
        print(f"Map picture: {res.picture}")
    return 0


def _region_note(cfg) -> str | None:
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


def _bench_note(cfg, seconds: float) -> str:
    """What a dry run's durations are: the bench's, and on the simulated rig what its
    ``[sim] time_scale`` makes of the longest of them (``seconds``)."""
    from .jobs import hms
    if cfg.stage.driver != "sim":
        return "  durations: the bench's, from this stage's motion model and the load cells' reading times"
    ts = cfg.sim.time_scale
    then = ("[sim] time_scale = 0 runs them as fast as this computer goes (seconds to minutes)" if ts == 0 else
            f"[sim] time_scale = {ts:g} takes about {hms(seconds * ts)} of wall time for {hms(seconds)}")
    return f"  durations: the bench's (a real stage and load cells); on the simulated rig, {then}"


def _print_sliding_plan(d: dict, cfg):
    """A sliding plan's dry run: its lines, ramps, motion and price."""
    from .jobs import hms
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
    print(_bench_note(cfg, d["predicted_duration_s"]))
    if note := _region_note(cfg):
        print(note)


def _print_detections(found, path, *, candidates=False, ran=False):
    """Print detections (a DetectionResult or a list of Inclusion) and, for a
    simulated scan, the score naming each missed ball and each false detection.
    ``ran``: the detector has just run (the map's note of an earlier attempt is stale)."""
    import maps
    from maps import read_meta
    attempted = True
    if not len(found):
        note = "" if ran or not read_meta(path)["has_map"] else maps.load(path).metadata.get("detection", "")
        attempted = not note.startswith("none: ")
        print("No inclusions detected." if attempted else f"No detection: {note[len('none: '):]}.")
    else:
        modulus = any(math.isfinite(i.peak_kpa) for i in found)
        print(f"{len(found)} inclusion(s)" + (" (found on the Hertz modulus map; contrast of the modulus):" if modulus
                                              else ":"))
        print("   #   x (mm)   y (mm)   diameter (mm)     depth (mm)   peak (N/mm)  contrast  area (mm^2)    SNR"
              + ("  peak (kPa)" if modulus else ""))
        for k, i in enumerate(found):
            print(f"  {k + 1:>2} {i.center_mm[0]:8.2f} {i.center_mm[1]:8.2f} {_pm(i.diameter_mm, i.diameter_std_mm):>15} "
                  f"{_pm(i.depth_mm, i.depth_std_mm):>14} {i.peak_n_per_mm:13.3f} {i.contrast:9.2f} {i.area_mm2:12.1f} "
                  f"{i.snr:6.1f}" + (f" {i.peak_kpa:11.4g}" if modulus else ""))
    if candidates:
        cands = getattr(found, "candidates", [])
        print(f"{len(cands)} candidate(s) not reported:" if cands else "No other candidates.")
        for c in cands:
            d = "-" if not math.isfinite(c.diameter_mm) else f"{c.diameter_mm:.1f} mm"
            z = "-" if not math.isfinite(c.depth_mm) else f"{c.depth_mm:.2f} mm"
            print(f"      ({c.center_mm[0]:.2f}, {c.center_mm[1]:.2f}) mm  SNR {c.snr:5.1f}  diameter {d}  depth {z}: "
                  f"{c.reason}")
    meta = read_meta(path)
    if meta["sim"] and attempted:   # no score for a detection that was not run
        from maps import score
        sc = score(found, meta["sim"]["inclusions"], region=scanned_region(path))
        ce = "n/a" if sc["mean_center_error_mm"] is None else f"{sc['mean_center_error_mm']:.2f} mm"
        de = "n/a" if sc["mean_diameter_error_mm"] is None else f"{sc['mean_diameter_error_mm']:+.2f} mm"
        rc = "n/a" if sc["recall"] is None else f"{sc['recall']:.2f}"
        pr = "n/a" if sc["precision"] is None else f"{sc['precision']:.2f}"
        out = f" ({sc['outside']} true ball(s) outside the scanned area not counted)" if sc["outside"] else ""
        print(f"Against the simulation truth: recall {rc}, precision {pr}, "
              f"mean centre error {ce}, mean diameter error {de}{out}")
        for t in sc["missed"]:
            print(f"  missed: the {t['diameter_mm']:g} mm ball at ({t['center_mm'][0]:g}, {t['center_mm'][1]:g}) mm, "
                  f"{t.get('depth_mm', float('nan')):g} mm deep")
        for f_ in sc["false"]:
            print(f"  false detection #{f_['detection'] + 1}: {f_['diameter_mm']:.1f} mm at "
                  f"({f_['center_mm'][0]:.2f}, {f_['center_mm'][1]:.2f}) mm")


def _pm(v, s):
    if not math.isfinite(v):
        return "-"
    return f"{v:.2f} +/- {s:.2f}" if math.isfinite(s) else f"{v:.2f}"


def _status_after_writer(path, meta) -> str:
    """The status a rewrite keeps: "running" only while a writer lives (the caller holds
    the lock, so none does): a gone writer's file was interrupted."""
    from maps import scanfile
    if meta["status"] != scanfile.Status.RUNNING:
        return meta["status"]
    return scanfile.Status.interrupted("the scan process ended without closing the file (writer gone)")


def _check_map_size(samples, cfg, path):
    from maps.stiffness import map_shape, sample_layers
    u = samples.usable
    if u.sum() >= 4:
        try:
            map_shape(samples.x[u], samples.y[u], min(cfg.map.spacing_mm, cfg.scan.step_mm), cfg.scan.step_mm,
                      layers=sample_layers(samples.modulus[u], samples.relax_time[u]))
        except ValueError as exc:
            raise BadInput(f"{path}: {exc}") from None


@_scan_errors
def cmd_map(args):
    import math as _m

    from maps import scanfile
    from .run import finish_map

    from .run import is_imported

    cfg = file_config(args.scan)
    imported = is_imported(scanfile.read_meta(args.scan))
    if args.spacing_mm is not None:
        if not (_m.isfinite(args.spacing_mm) and args.spacing_mm > 0):
            raise BadInput(f"--spacing-mm must be a positive spacing in mm, got {args.spacing_mm}")
        if imported and args.spacing_mm > 1.0:
            raise BadInput(f"--spacing-mm {args.spacing_mm:g} is coarser than the 1 mm at which inclusions are "
                           "detected; use 1 or less")
        if not imported and args.spacing_mm > cfg.scan.step_mm:
            raise BadInput(f"--spacing-mm {args.spacing_mm:g} is coarser than the scan's {cfg.scan.step_mm:g} mm "
                           f"step: the map would fall between measured points; use {cfg.scan.step_mm:g} or less")
        cfg = cfg.updated(map={"spacing_mm": args.spacing_mm})
    if args.smoothing is not None and (imported or cfg.scan.strategy in ("adaptive", "sliding")):
        what = "an imported file's" if imported else f"{'an adaptive' if cfg.scan.strategy == 'adaptive' else 'a sliding'} scan's"
        raise BadInput(f"{args.scan}: --smoothing is for raster scans; {what} map is a Gaussian-process "
                       "posterior whose noise is fitted to the points")
    if args.smoothing is not None:
        if not (_m.isfinite(args.smoothing) and args.smoothing >= 0):
            raise BadInput(f"--smoothing must be >= 0, got {args.smoothing}")
        cfg = cfg.updated(map={"smoothing": args.smoothing})
    cfg, kept = _stored_detection(args.scan, cfg)   # (kept: the stored run whose parameters map reuses)
    target, picture = _map_output(args)
    new = args.output is not None
    with writing(target, "palpation map -o" if new else "palpation map"):
        meta = scanfile.read_meta(args.scan)
        samples = scanfile.read_samples(args.scan)   # a damaged file is reported as such first
        if not imported:
            _check_map_size(samples, cfg, args.scan)
        status = _status_after_writer(args.scan, meta)
        work = target
        if new:   # only the copy is written: the scan file (even one being scanned) is only read
            if samples.usable.sum() < 4:
                raise BadInput(f"{args.scan}: fewer than 4 usable samples; nothing to map, nothing written")
            if meta["status"] == scanfile.Status.RUNNING and scanfile.writer(args.scan) is not None:
                status = scanfile.Status.interrupted("copied by palpation map -o from a scan file still being "
                                                     "written")
            # the copy is made and mapped in a temporary file, renamed over NEW.h5 only when
            # whole: an existing NEW.h5 (--force) stays as it was until then, whatever happens
            try:
                work = scanfile.new_temp(target)
                scanfile.copy(args.scan, work)
            except OSError as exc:
                if work != target:
                    work.unlink(missing_ok=True)
                raise RunFailed(f"{target}: could not write the copy ({exc.strerror or exc}); nothing was "
                                "written") from None
            except BaseException:
                if work != target:
                    work.unlink(missing_ok=True)
                raise
        try:
            by = ("palpation map -o" if new else "palpation map") + (f", with the parameters of {kept[0]}" if kept else "")
            m, found = finish_map(work, cfg, status=status, end=False, stored_by=by)
            if new:
                scanfile.publish(work, target)
        except OSError as exc:
            if new:
                work.unlink(missing_ok=True)
            raise RunFailed(f"{target}: could not store the map ({exc.strerror or exc}); "
                            + ("nothing was written" if new else "the file is unchanged")) from None
        except BaseException:   # a map that cannot be built (or Ctrl+C): no half-made copy stays behind
            if new:
                work.unlink(missing_ok=True)
            raise
    if m is None:
        raise BadInput(f"{args.scan}: fewer than 4 usable samples; nothing to map")
    if imported:
        how = (f"Gaussian process: noise {m.metadata['sample_noise']:.4f} N/mm, length scale "
               f"{m.metadata['gp_length_mm']:.2f} mm")
    else:
        how = f"noise {m.metadata['noise_sigma_n_per_mm']:.4f} N/mm, smoothing {m.metadata['smoothing']:.4g}"
    print(f"Map rebuilt: {m.stiffness.shape[1]} x {m.stiffness.shape[0]} at {m.spacing_mm:g} mm "
          f"from {m.metadata['samples_used']} samples ({how}) -> {target}")
    if imported and args.spacing_mm is not None and abs(m.spacing_mm - args.spacing_mm) > 1e-9:
        print(f"  (at {m.spacing_mm:g} mm, not the {args.spacing_mm:g} asked: a tenth of the points' "
              f"{m.metadata['point_spacing_mm']:.2g} mm spacing is as fine as a map of them gets)")
    if kept:
        print(f"Detections found again with the parameters of {kept[0]} (stored {kept[1]}): threshold_sigma "
              f"{cfg.detect.threshold_sigma:g}, min_diameter_mm {cfg.detect.min_diameter_mm:g}")
    _print_detections(found if found is not None else [], target)
    if picture is None and not new:
        picture = _own_picture(target)   # the scan's own picture follows its new map
    if picture is not None:
        _map_picture(m, found, target, picture, meta)
    return 0


def _stored_detection(path, cfg):
    """(``cfg`` with the ``[detect]`` of the detections a user stored with ``detect
    --store``, (the command that chose them, when they were stored)) so that a rebuilt
    map finds them again as they were tuned, not with the scan's own; (``cfg``, None)
    when the file holds none of those."""
    from maps import scanfile
    runs = scanfile.detection_runs(path)
    cur = runs[-1] if runs and runs[-1]["current"] else None
    # (a map rebuilt from them keeps them too: its run names the detect that chose them)
    if cur is None or not cur["parameters"] or "palpation detect" not in cur["stored_by"]:
        return cfg, None
    keys = set(dataclasses.asdict(cfg.detect))
    keep = {k: v for k, v in cur["parameters"].items() if k in keys}
    keep["signal"] = cur["signal"]
    # the detect that chose them (a map's run: "palpation map, with the parameters of <it>")
    chose = cur["stored_by"].split("parameters of ", 1)[-1]
    return cfg.updated(detect=keep), (chose, cur["stored_at"])


def _map_output(args):
    """(the file map writes, the picture it refreshes): the scan file itself and no
    picture, or -o's new file, checked before any work, and the picture beside it."""
    from pathlib import Path

    from .run import check_output
    if args.output is None:
        if args.force:
            raise BadInput("--force is for -o NEW.h5 (map rewrites the scan file itself otherwise)")
        return args.scan, None
    if not args.output.strip():
        raise BadInput("-o/--output is empty: give the new scan file's name, such as remapped.h5")
    out = Path(args.output)
    picture = out.with_suffix(".png")
    target = check_output(out, picture)
    from maps import scanfile
    if target == scanfile.resolve(args.scan):
        raise BadInput(f"{out}: is the scan file itself; leave out -o to rebuild its map in place")
    if out.exists() and not args.force:
        raise BadInput(f"{out}: already exists; use --force to overwrite it")
    return out, picture


def _map_picture(m, found, path, picture, meta, *, stream=None):
    """The heat map with its detections, as a scan saves it; a failure is a warning (the
    map is stored)."""
    import warnings
    from pathlib import Path

    from maps.plots import plot_heatmap
    truth = meta["sim"]["inclusions"] if meta["sim"] else None
    try:
        plot_heatmap(m, picture, inclusions=found, truth=truth, title=f"{Path(path).name}: stiffness and detections")
    except (OSError, ValueError) as exc:
        warnings.warn(f"{picture}: the map picture was not written ({getattr(exc, 'strerror', None) or exc}); "
                      f"draw it with: palpation show {path} --kind heatmap", stacklevel=1)
        return
    print(f"Map picture: {picture}", file=stream or sys.stdout)


@_scan_errors
def _detect_one(args):
    """Detect again from the file's samples with the file's [detect] (or --config's,
    or the flags'), print, and store the detections and parameters in the file."""
    import maps
    from maps import scanfile

    from . import config

    if args.config:   # its [detect] over the file's own config (its [sample] thickness and the rest stay the file's)
        given = config.load(args.config)
        try:
            cfg = file_config(args.scan).updated(detect=dataclasses.asdict(given.detect))
        except BadInput:   # the file's own does not load: the one given, whole (what the error says to do)
            cfg = given
    else:
        cfg = file_config(args.scan)
    det = dataclasses.asdict(cfg.detect_params())
    # the ranges of their [detect] keys: what a flag sets, a config (and a map rebuilt from
    # the stored parameters) can hold
    for flag, key, ok, need in (("--threshold-sigma", "threshold_sigma", lambda v: 0 < v <= 1000,
                                 "a positive number of sigmas, at most 1000"),
                                ("--min-diameter-mm", "min_diameter_mm", lambda v: 0 <= v <= 1000,
                                 "a diameter >= 0 and <= 1000 in mm")):
        v = getattr(args, key)
        if v is not None:
            if not (math.isfinite(v) and ok(v)):
                raise BadInput(f"{flag} must be {need}, got {v}")
            det[key] = v
    try:
        params = maps.DetectParams(**det)
    except ValueError as exc:
        raise BadInput(f"{args.config or args.scan}: [detect] {exc}") from None
    meta = scanfile.read_meta(args.scan)
    s = scanfile.read_samples(args.scan)
    m = maps.load(args.scan)
    u = s.usable
    from .analysis import detect_file
    found = detect_file(args.scan, cfg, params, signal=args.signal, m=m, samples=s, meta=meta)
    # a trial unless --store: a re-tuning never silently replaces what the file holds
    stored, why = False, "a trial; --store keeps these as the file's detections"
    if args.store and not meta["has_map"]:
        why = ("a scan is writing it; store once it has finished" if scanfile.writer(args.scan) is not None
               else "the file has no map yet (palpation map builds it)")
    elif args.store:
        try:   # the detections are printed whatever happens
            with writing(args.scan, "palpation detect"):
                def store(f):
                    scanfile.write_inclusions(f, found, stored_by=_detect_command(args))   # the old: an earlier run
                    f["entry/map"].attrs.pop("detection", None)   # why an earlier attempt gave none: stale now
                scanfile.rewrite(args.scan, store)
            stored = True
        except BadInput as exc:   # the lock: busy, or its path is not a lock file's
            why = "a scan is writing it" if "is being written by" in str(exc) else str(exc)
        except (OSError, scanfile.ScanFileError) as exc:
            why = f"it cannot be updated ({getattr(exc, 'strerror', None) or exc})"
    if args.json:
        out = found.to_dict(candidates=args.candidates)
        out["stored"] = bool(stored)
        if found.signal == "modulus":
            out["ramps_without_modulus"] = int((u & ~np.isfinite(s.modulus)).sum())
        if meta["sim"]:
            out["score"] = maps.score(found, meta["sim"]["inclusions"], region=scanned_region(args.scan))
        print(json.dumps(_with_file(out, args)))
    else:
        if found.signal == "modulus":
            print(f"Detected on the Hertz modulus map: background {found.background_kpa:.4g} kPa, sample noise "
                  f"{found.noise_kpa:.3g} kPa ({args.scan})")
            none = int((u & ~np.isfinite(s.modulus)).sum())
            if none:   # where they cluster, the map has a hole the detector cannot see into
                print(f"  {none} of {int(u.sum())} usable ramps have no modulus (no Hertz contact explains them): over "
                      "a shallow or stiff inclusion they leave a hole in the map; compare with --signal stiffness")
        else:
            print(f"Background stiffness {found.background_n_per_mm:.3f} N/mm, sample noise "
                  f"{found.noise_n_per_mm:.4f} N/mm ({args.scan})")
        pr = found.params
        print(f"Parameters: threshold_sigma {pr.threshold_sigma:g}, min_diameter_mm {pr.min_diameter_mm:g} "
              f"({'stored in the file, the earlier detections kept' if stored else 'not stored: ' + why})")
        _print_detections(found, args.scan, candidates=args.candidates, ran=True)
    if stored:
        picture = _own_picture(args.scan)
        if picture is not None:   # the scan's map picture follows what the file holds
            m.inclusions = list(found)
            try:
                _map_picture(m, found, args.scan, picture, meta, stream=sys.stderr if args.json else sys.stdout)
            except BaseException:   # Ctrl+C, SIGTERM: the detections are stored, the picture is the old one
                print(f"palpation: note: the detections are stored; {picture} still shows the earlier ones: redraw "
                      f"it with: palpation show {args.scan} --kind heatmap -o {picture}", file=sys.stderr)
                raise
    elif args.store:   # asked for and not done: said, after the detections (nothing is lost)
        raise RunFailed(f"{args.scan}: --store: the detections were not stored: {why}")
    return _summary_row(args.scan, found=found, stored=stored)


def _detect_command(args) -> str:
    """What stored a detection run: the command and the options that chose its parameters."""
    words = ["palpation detect"]
    for flag, v in (("--config", args.config), ("--signal", args.signal), ("--threshold-sigma", args.threshold_sigma),
                    ("--min-diameter-mm", args.min_diameter_mm)):
        if v is not None:
            words.append(f"{flag} {v:g}" if isinstance(v, float) else f"{flag} {v}")
    return " ".join(words + ["--store"])


def _own_picture(path):
    """The map picture a scan saved beside its file (SCAN.png), if it is there: redrawn
    when the file's detections change, so that it shows what the file holds."""
    from pathlib import Path

    picture = Path(path).with_suffix(".png")
    return picture if picture.is_file() else None


@_scan_errors
def cmd_detect(args):
    """``detect SCAN.h5 ...``: each file in turn (``_detect_one``), one's error not
    stopping the others; ``--summary``: a row per file."""
    return _each_file(args, _detect_one, ["stored"])


def _file_detections(path, m):
    """(the detections of scan file ``path``'s map ``m``, where they came from), as
    ``analysis.file_detections`` finds them."""
    from .analysis import file_detections
    d = file_detections(path, m)
    if d.source == "stored":
        return d.found, "stored in the file"
    if d.source == "detected":
        return list(d.found), "detected now: the file stores none (as report detects)"
    return [], f"none: the file stores none and the detector cannot run ({d.reason})"


@_scan_errors
def cmd_compare(args):
    """B - A on the two maps' common region, and their detections matched: the
    computation is ``maps.compare.compare_maps``; this prints and draws it."""
    from pathlib import Path

    import maps
    from maps import compare, outputs, plots

    out = args.output
    to_stream = False
    if out is not None:
        if not out.strip():
            raise BadInput("-o/--output is empty: give the difference picture's name, such as diff.png")
        if args.json and out in STDOUT_NAMES:
            raise BadInput(f"-o {out} and --json would both write standard output; give the picture a file name")
        _picture(out)
        _not_an_input(out, {"A": args.a, "B": args.b})
        for scan in (args.a, args.b):   # a scan's own map picture (which detect --store redraws) stays its own
            own = Path(scan).with_suffix(".png")
            if outputs.kind(out) == "file" and own.exists() and outputs.same_file(out, own):
                raise BadInput(f"-o {out}: is {scan}'s own map picture; give the difference picture another name, "
                               "such as diff.png")
        to_stream = outputs.kind(out) != "file"
    if args.gate_mm is not None and not (math.isfinite(args.gate_mm) and args.gate_mm > 0):
        raise BadInput(f"--gate-mm must be a positive distance in mm, got {args.gate_mm}")
    loaded = []
    for path in (args.a, args.b):
        m = maps.load(path)
        if plots.is_line(m):
            raise BadInput(f"{path}: is a line scan (a map of one {'row' if m.stiffness.shape[0] == 1 else 'column'}); "
                           "compare needs two maps of an area")
        loaded.append((m, *_file_detections(path, m)))
    (ma, ia, how_a), (mb, ib, how_b) = loaded
    try:
        c = compare.compare_maps(ma, mb, inclusions_a=ia, inclusions_b=ib, gate_mm=args.gate_mm, names=(args.a, args.b))
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    if out is not None:
        with _drawing(out):
            plots.plot_difference(c, out, names=(Path(args.a).name, Path(args.b).name), axes=plots.SURFACE_AXES if ma.metadata.get("coordinates") == "surface" else None)
    if args.json:
        d = {"a": str(args.a), "b": str(args.b), "detections_a": how_a, "detections_b": how_b,
             "map_source_a": ma.metadata.get("map_source"), "map_source_b": mb.metadata.get("map_source"),
             "gate": ("--gate-mm" if args.gate_mm is not None else
                      f"per pair, the larger of {compare.MIN_GATE_MM:g} mm and the larger ball's radius")}
        d.update(c.to_dict())
        d["picture"] = out
        print(json.dumps(d))
        return 0
    stream = sys.stderr if to_stream else sys.stdout
    for line in _comparison_lines(c, args, (ma, how_a), (mb, how_b)):
        print(line, file=stream)
    if out is not None:
        print(f"Difference picture: {out}", file=stream)
    return 0


def _comparison_lines(c, args, a, b) -> list[str]:
    """The comparison ``c`` of ``args.b`` against ``args.a`` for a reader."""
    from maps import compare

    u = c.unit
    x0, x1, y0, y1 = c.region_mm
    lines = [f"{args.b} - {args.a} ({'Hertz modulus' if u == 'kPa' else 'stiffness'}, {u})"]
    for name, (m, _) in ((args.a, a), (args.b, b)):
        if m.metadata.get("map_source") == "samples":
            lines.append(f"  {name}: no map stored; built from its samples (not written back)")
    lines += [f"  common region: X {x0:g}..{x1:g} mm, Y {y0:g}..{y1:g} mm; {c.pixels} pixels measured in both "
              f"(on {args.a}'s grid, {len(c.x)} x {len(c.y)} at {c.spacing_mm:.3g} mm)",
              f"  difference: mean {c.mean_difference:+.4g} {u}, rms {c.rms_difference:.4g} {u}"]
    if c.within_share is None:
        lines.append(f"  within the uncertainty: not known ({c.uncertainty})")
    else:
        lines.append(f"  within the uncertainty: {100 * c.within_share:.1f} % of the pixels have |B - A| <= "
                     f"{c.k:g} sqrt(sA^2 + sB^2), with {c.uncertainty}")
    lines += [f"  note: {n}" for n in c.notes]
    lines.append(f"  detections: {len(c.inclusions_a)} in {args.a} ({a[1]}), {len(c.inclusions_b)} in {args.b} ({b[1]})")
    gate = (f"{args.gate_mm:g} mm (--gate-mm)" if args.gate_mm is not None else
            f"the larger of {compare.MIN_GATE_MM:g} mm and the larger ball's radius")
    if c.matches:
        lines.append(f"  {len(c.matches)} matched one to one (centre distance within {gate}):")
        lines.append("      A#   B#   dx (mm)   dy (mm)   distance (mm)   diameter B - A (mm)")
        for m in c.matches:
            dd = "-" if not math.isfinite(m.diameter_difference_mm) else f"{m.diameter_difference_mm:+.2f}"
            lines.append(f"    {m.a + 1:>4} {m.b + 1:>4} {m.dx_mm:+9.2f} {m.dy_mm:+9.2f} {m.distance_mm:15.2f} {dd:>21}")
    elif c.inclusions_a and c.inclusions_b:
        lines.append(f"  no detection matched (none within {gate} of one in the other)")
    for name, incs, idx, out in ((args.a, c.inclusions_a, c.unmatched_a, c.outside_a),
                                 (args.b, c.inclusions_b, c.unmatched_b, c.outside_b)):
        for what, ids in (("unmatched in", idx), ("outside the common region, in", out)):
            for i in ids:
                inc = incs[i]
                lines.append(f"  {what} {name}: #{i + 1}, {inc.diameter_mm:.1f} mm at "
                             f"({inc.center_mm[0]:.2f}, {inc.center_mm[1]:.2f}) mm")
    return lines


#: the narrowest photo an overlay draws, mm (a narrower span is a typing error, and
#: matplotlib refuses the aspect of a vanishing one)
MIN_PHOTO_MM = 0.001


@_scan_errors
def cmd_show(args):
    from pathlib import Path

    import maps
    from maps import plots

    out = Path(args.output) if args.output else Path(args.scan).with_name(Path(args.scan).stem + f"_{args.kind}.png")
    if args.kind == "overlay":
        if args.photo is None or args.photo_extent_mm is None:
            raise BadInput("--kind overlay needs --photo IMAGE and --photo-extent-mm X0,X1,Y0,Y1 (the stage X, Y "
                           "in mm of the photo's left, right, bottom and top edges)")
        from .config import MAX_MM
        x0, x1, y0, y1 = args.photo_extent_mm
        got = ','.join(f'{v:g}' for v in args.photo_extent_mm)
        if not all(abs(v) <= MAX_MM for v in args.photo_extent_mm):
            # a finite but absurd edge overflows the photo's span (1e308 - -1e308 = inf)
            raise BadInput(f"--photo-extent-mm must be X0,X1,Y0,Y1 within +/-{MAX_MM:g} mm, got {got}")
        if not (x1 > x0 and y1 > y0):
            raise BadInput(f"--photo-extent-mm must be X0,X1,Y0,Y1 with X1 > X0 and Y1 > Y0, got {got}")
        if not (x1 - x0 >= MIN_PHOTO_MM and y1 - y0 >= MIN_PHOTO_MM):
            raise BadInput(f"--photo-extent-mm must span at least {MIN_PHOTO_MM:g} mm in X and in Y, got {got}")
        try:
            args.photo_image = plots.read_photo(args.photo)
        except ValueError as exc:
            raise BadInput(f"--photo: {exc}") from None
    elif args.photo is not None or args.photo_extent_mm is not None:
        raise BadInput(f"--photo and --photo-extent-mm are for --kind overlay, not --kind {args.kind}")
    _check_show_flags(args)
    _picture(out)
    _not_an_input(out, {"the scan file": args.scan, "the photo": args.photo})
    meta = maps.read_meta(args.scan)
    with _drawing(out):
        _draw(args, out, meta)
    _said(out, f"Wrote {out}")
    return 0


#: the kinds ``show --points`` marks the probes on (a plan view or a profile)
POINTS_KINDS = ("heatmap", "std", "height", "profile")


def _check_show_flags(args):
    """BadInput (one line) for flags of ``show`` that do not fit its --kind."""
    if args.kind == "profile":
        if (args.x is None) == (args.y is None):
            raise BadInput("--kind profile needs exactly one of --x X (the line X = X mm, along Y) or --y Y (the line "
                           "Y = Y mm, along X)" + (", not both" if args.x is not None else ""))
        v = args.x if args.x is not None else args.y
        if not math.isfinite(v):
            raise BadInput(f"--{'x' if args.x is not None else 'y'} must be a finite number of mm, got {v:g}")
    elif args.x is not None or args.y is not None:
        raise BadInput(f"--{'x' if args.x is not None else 'y'} places the line of --kind profile; --kind {args.kind} "
                       "draws no line (add --kind profile)")
    if args.points and args.kind not in POINTS_KINDS:
        why = ("draws every probe already" if args.kind == "path" else
               "is a 3-D surface, which would hide them" if args.kind == "surface" else "draws contours on a photo")
        raise BadInput(f"--points marks the probes on --kind {', '.join(POINTS_KINDS)}; --kind {args.kind} {why}")
    if args.absolute and args.kind != "height":
        raise BadInput(f"--absolute is for --kind height (the stage Z itself), not --kind {args.kind}")


def _probe_points(s):
    """(x, y, usable) of the measured probes, for ``plots``' ``points``."""
    x, y = s.places
    d = s.done
    return x[d], y[d], s.usable[d]


def _outline(m, x, y, *, layer: bool = False):
    """The polygon a scattered map ``m`` is masked to, from the points it was built of
    (x, y mm): its smooth edge (``maps.views.probed_outline``); None for a lattice map,
    whose blank pixels are the lattice nodes not measured. ``layer``: the outline of a
    layer of ``m`` (the modulus), built of its own points with the default margin, half
    their spacing (``palpation.run.mechanics_layer``)."""
    from maps import views
    from maps.scattered import nearest_spacing
    margin = m.metadata.get("margin_mm")
    if not views.is_scattered(m) or margin is None or len(x) < 4:
        return None
    if layer:
        margin = 0.5 * nearest_spacing(np.column_stack([x, y]))
    return views.probed_outline(x, y, float(margin)) if np.isfinite(margin) else None


def _draw_height(args, out, name, imported, cfg, s):
    """``show --kind height``: the surface height map less its least-squares plane, um,
    + towards the probe (or, --absolute, the stored height itself)."""
    import maps
    from maps import plots

    h = maps.load_surface(args.scan)
    if h is None:
        why = ("the scan used [probe] surface = \"fixed\"" if cfg.probe.surface == "fixed" else
               "too few points met the surface for one, or the file has not been mapped yet (palpation map)")
        raise BadInput(f"{args.scan}: has no surface height map (/entry/surface): {why}")
    x, y = s.places
    # the points the height map was built of (palpation.run: an import's measured points,
    # a scan's usable ones), each with a height
    ok = (s.done if imported else s.usable) & np.isfinite(s.surface_z)
    points = _probe_points(s) if args.points else None
    outline = _outline(h, x[ok], y[ok])
    if args.absolute:
        label = "height above the fitted plane (mm)" if imported else "stage Z of the surface (mm)"
        plots.plot_height(h, out, title=f"{name}: surface height", label=label, points=points, outline=outline)
        return
    from .stored import height_view
    try:
        H, label, caption = height_view(h, x[ok], y[ok], s.surface_z[ok], imported=imported)
    except ValueError as exc:
        raise BadInput(f"{args.scan}: no plane to take out of the height ({exc}); draw it with --absolute") from None
    plots.plot_height(H, out, title=f"{name}: surface height less its plane", label=label, unit="um", points=points,
                      outline=outline, caption=caption)


def _draw_profile(args, out, name, m, view, signal, s, found, truth):
    """``show --kind profile``: the map along the line --x or --y, its +-2 std band where
    the map's standard deviation is known."""
    from maps import plots, views
    quantity = "modulus" if signal == "modulus" else "stiffness"
    note = ""
    try:
        view.metadata["std"] = views.map_std(m, s, quantity)[0]
    except ValueError as exc:
        view.metadata.pop("std", None)
        note = f"; no error band: {exc}"
    flag = f"--{'x' if args.x is not None else 'y'} {args.x if args.x is not None else args.y:g}"
    try:
        line = views.section(view, x=args.x, y=args.y)
    except ValueError as exc:
        raise BadInput(f"{flag}: {exc}; give a line through the map") from None
    if np.isfinite(line.stiffness).sum() < 2:   # a line across a one-row map, or through unmeasured pixels only
        raise BadInput(f"{flag}: the map has {'no value' if not np.isfinite(line.stiffness).any() else 'one value'} "
                       f"along that line ({line.stiffness.size} pixels); give a line along the map's measured part"
                       + (" (a one-row map: the profile along its row is --kind profile with --y of that row)"
                          if min(m.stiffness.shape) == 1 else ""))
    along_x = args.y is not None
    at = float(line.y[0] if along_x else line.x[0])
    c = 1 if along_x else 0   # the inclusions the line crosses
    crossed = [i for i in (found or []) if abs(i.center_mm[c] - at) < i.diameter_mm / 2]
    shown = [t for t in (truth or []) if abs(t["center_mm"][c] - at) < t["diameter_mm"] / 2]
    near = None
    if args.points:
        x, y = s.places
        v = s.modulus if quantity == "modulus" else s.stiffness
        ok = s.usable & np.isfinite(v)
        half = 0.5 * float(m.metadata.get("lattice_step_mm") or m.metadata.get("point_spacing_mm") or m.spacing_mm)
        across, along = (y, x) if along_x else (x, y)
        sel = ok & (np.abs(across - at) <= half + 1e-9)
        near = (along[sel], v[sel])
    axes = plots.SURFACE_AXES if m.metadata.get("coordinates") == "surface" else ("stage X (mm)", "stage Y (mm)")
    where = f"{axes[1 if along_x else 0].split(' (')[0]} = {at:g} mm{note}"
    what = "Hertz modulus" if quantity == "modulus" else "stiffness"
    plots.plot_profile(line, out, inclusions=crossed, truth=shown, samples=near, where=where,
                       title=f"{name}: {what} profile")


def _draw(args, out, meta):
    from pathlib import Path

    import maps
    from maps import plots

    from .run import is_imported
    name = Path(args.scan).name
    imported = is_imported(meta)
    cfg = file_config(args.scan, strict=False)
    region = None if imported else (*cfg.scan.x_mm, *cfg.scan.y_mm)
    if args.signal and args.kind in ("path", "height"):
        raise BadInput(f"--signal {args.signal} chooses the map drawn by --kind surface, heatmap, std, profile or "
                       f"overlay; --kind {args.kind} draws no map of it")
    need = args.points or args.kind in ("std", "profile", "height", "path")
    s = maps.read_samples(args.scan) if need else None
    if args.kind == "path":
        adaptive = not imported and cfg.scan.strategy == "adaptive"
        done = np.nonzero(s.done)[0]
        order = done[np.argsort(s.time[done], kind="stable")] if adaptive else None
        plots.plot_path(s.x, s.y, s.done, s.stiffness, out, title=f"{name}: "
                        + ("probed points, in record order" if imported else
                           "adaptive scan, in probing order" if adaptive else "scan path"),
                        names=plots.SURFACE_AXES if imported else None, order=order,
                        **({} if imported else plan_boxes(cfg, meta)))
    elif args.kind == "height":
        _draw_height(args, out, name, imported, cfg, s)
    else:
        m = maps.load(args.scan)
        # the map drawn: --signal, else what the stored detections were found in, else [detect] signal
        signal = args.signal or m.metadata.get("detection_signal") or cfg.detect.signal
        view = m
        if signal == "modulus":
            try:
                view = maps.layer_map(m, "modulus")
            except ValueError as exc:
                raise BadInput(f"{args.scan}: {exc}; draw the stiffness (--signal stiffness)") from None
        what = "Hertz modulus" if signal == "modulus" else "stiffness"
        if args.kind == "surface":
            plots.plot_surface(view, out, title=f"{name}: {what} surface")
            return
        from maps import views
        if s is None and views.is_scattered(m):   # its smooth edge is the points'
            s = maps.read_samples(args.scan)
        points = _probe_points(s) if args.points else None
        outline = None
        if s is not None:   # a scattered map's smooth edge: the points it was built of
            x, y = s.places
            layer = signal == "modulus"
            ok = s.usable & np.isfinite(s.modulus if layer else s.stiffness)
            outline = _outline(m, x[ok], y[ok], layer=layer)
        from .analysis import file_detections
        found = file_detections(args.scan, m, signal=signal).found   # stored, else as the engine finds them
        if found is None and not plots.is_line(m):
            found = []   # too small a field to detect in: the map alone
        truth = meta["sim"]["inclusions"] if meta["sim"] else None
        if args.kind == "std":
            try:
                sm = views.std_map(m, s, "modulus" if signal == "modulus" else "stiffness")
            except ValueError as exc:
                raise BadInput(f"{args.scan}: --kind std: {exc}") from None
            plots.plot_std(sm, out, inclusions=found, points=points, outline=outline,
                           title=f"{name}: {what} standard deviation")
            return
        if args.kind == "profile":
            _draw_profile(args, out, name, m, view, signal, s, found, truth)
            return
        if args.kind == "overlay":
            x0, x1, y0, y1 = args.photo_extent_mm
            e = plots._extent(m)
            if x1 <= e[0] or x0 >= e[1] or y1 <= e[2] or y0 >= e[3]:
                raise BadInput(f"--photo-extent-mm {x0:g},{x1:g},{y0:g},{y1:g}: the photo does not overlap the map "
                               f"(X {e[0]:g} to {e[1]:g}, Y {e[2]:g} to {e[3]:g} mm); give the stage X, Y of the "
                               "photo's edges")
            plots.plot_overlay(view, args.photo_image, args.photo_extent_mm, out, inclusions=found,
                               title=f"{name}: {what} contours on the sample")
            return
        on = m.metadata.get("detection_signal", signal) if m.inclusions is not None else signal
        plots.plot_heatmap(view, out, inclusions=found, truth=truth, region=region, points=points, outline=outline,
                           title=f"{name}: {what} and detections" + (f" (found on the {on})" if on != signal else ""))


@_scan_errors
def cmd_report(args):
    from pathlib import Path

    from .report import write_report

    from maps import outputs

    if args.output is not None and not args.output.strip():
        raise BadInput("-o/--output is empty: give the report's name, such as report.pdf (or - for standard output)")
    out = Path(args.output) if args.output else Path(args.scan).with_name(Path(args.scan).stem + "_report.pdf")
    try:
        stream = outputs.kind(out) != "file"
    except outputs.OutputError as exc:
        raise BadInput(str(exc)) from None
    if not stream and out.suffix.lower() != ".pdf":
        raise BadInput(f"{out}: a report is a PDF; give -o a name ending in .pdf (or - for standard output)")
    _picture(out, ".pdf")
    _not_an_input(out, {"the scan file": args.scan})
    with _drawing(out):
        write_report(args.scan, out)
    _said(out, f"Wrote {out}")
    return 0


@_scan_errors
def cmd_watch(args):
    from pathlib import Path

    from . import watch

    if not (math.isfinite(args.interval) and 0.1 <= args.interval <= 3600):
        raise BadInput(f"--interval must be 0.1 to 3600 seconds, got {args.interval:g}")
    window = not args.no_window and watch.has_display()
    out = Path(args.output) if args.output else None
    if out is None and not window:
        out = Path(args.scan).with_name(Path(args.scan).stem + "_watch.png")
    if out is not None:
        _picture(out)
    first = watch.snapshot(args.scan)   # a file that is not a scan file: one line, before any window opens
    if first.running and out is not None and not window:
        print(f"Watching {args.scan} (no display: the view is {out}, rewritten every {args.interval:g} s; "
              "Ctrl+C stops watching, not the scan)")
    try:
        with _drawing(out or "the window"):
            snap = watch.watch(args.scan, out=out, interval_s=args.interval, window=window, first=first)
    except KeyboardInterrupt:
        print("Stopped watching; the scan goes on.")
        return 0
    if not snap.running:
        print(f"{args.scan}: not running: {snap.status}; drawn once" + (f" -> {out}" if out else ""))
    return 0


#: the most detection runs ``info`` lists (the latest)
INFO_RUNS = 10


@_scan_errors
def cmd_info(args):
    """``info SCAN.h5 ...``: each file in turn (``_info_one``); ``--summary``: a row per file."""
    return _each_file(args, _info_one)


@_scan_errors
def _info_one(args):
    """Print the summary of the one scan file ``args.scan``; its row of a batch summary."""
    import maps
    from maps import scanfile

    meta = maps.read_meta(args.scan)
    s = maps.read_samples(args.scan)
    status = scanfile.describe_status(args.scan, meta)
    print(f"{args.scan}")
    print(f"  status:     {status}")
    from .stored import sample_line
    sample = sample_line(args.scan)
    if sample:
        print(f"  sample:     {sample}")
    print(f"  program:    {meta['program_name']} {meta['version']}")
    print(f"  started:    {meta['start_time']}   ended: {meta['end_time'] or '-'}")
    done = s.done
    if s.sliding:
        print(f"  ramps:      {int(done.sum())} of {len(done)} slid, {int(s.usable.sum())} usable (one estimate each)")
        try:
            recs = scanfile.read_sliding_records(args.scan)
            if recs is not None:
                print(f"  records:    {len(recs['t_s'])} readings, as imported")
            else:
                print(f"  stream:     {len(scanfile.read_stream(args.scan))} readings")
        except scanfile.ScanFileError as exc:
            print(f"  stream:     unreadable ({exc})")
    else:
        print(f"  points:     {int(done.sum())} of {len(done)} measured, {int(s.usable.sum())} usable")
    from .run import is_imported
    own = None if is_imported(meta) else file_config(args.scan, strict=False)
    if own is not None and own.scan.strategy == "adaptive":
        own_budget = own.scan.budget
        print(f"  strategy:   adaptive: the {int((~done).sum())} lattice points not measured "
              + (("were not needed (every one classified" + (", or the budget reached)" if own_budget else ")"))
                 if meta["status"] == scanfile.Status.COMPLETE
                 else "are unprobed so far"))
    for bit, name in scanfile.FLAG_NAMES.items():
        if bit != scanfile.MEASURED and (s.flags & bit).any():
            print(f"              {int(((s.flags & bit) != 0).sum())} flagged {name}")
    if done.any():
        k = s.stiffness[s.usable]
        if len(k):
            print(f"  stiffness:  {np.nanmin(k):.3f} .. {np.nanmax(k):.3f} N/mm (median {np.nanmedian(k):.3f})")
        e = s.modulus[s.usable & np.isfinite(s.modulus)]
        if len(e):
            print(f"  modulus:    {np.min(e):.4g} .. {np.max(e):.4g} kPa (median {np.median(e):.4g}; Hertz fits, "
                  f"{len(e)} of {int(s.usable.sum())} usable ramps)")
        holds = relaxation_summary(s)
        if holds:
            print(f"  relaxation: {holds}")
        x, y = s.places
        if s.sliding:   # its ramps where they were taken (a raster's region: its planned points)
            x, y = x[done], y[done]
        x, y = x[np.isfinite(x)], y[np.isfinite(y)]
        if len(x):
            print(f"  region:     X {x.min():g}..{x.max():g} mm, Y {y.min():g}..{y.max():g} mm")
    z = s.surface_z[s.usable & np.isfinite(s.surface_z)]
    if len(z) and is_imported(meta) and s.sliding:
        print(f"  surface:    {z.min():.3f} .. {z.max():.3f} mm above the plane fitted to the probe's path "
              "(each ramp's contact point)")
    elif len(z) and is_imported(meta):
        print(f"  surface:    {z.min():.3f} .. {z.max():.3f} mm above the plane fitted to it "
              f"(up to {s.depths.shape[1]} force-depth points a sample)")
    elif len(z) and s.sliding:
        print(f"  surface:    stage Z {z.min():.3f} .. {z.max():.3f} mm where each ramp's contact-point fit put it")
    elif len(z):
        print(f"  surface:    stage Z {z.min():.3f} .. {z.max():.3f} mm where the probe met it "
              f"({s.depths.shape[1]} force-depth points a sample)")
    if meta["has_map"]:
        m = maps.load(args.scan)
        layers = [k for k in scanfile.MAP_LAYERS if isinstance(m.metadata.get(k), np.ndarray)]
        print(f"  map:        {m.stiffness.shape[1]} x {m.stiffness.shape[0]} at {m.spacing_mm:g} mm"
              + (f" (stiffness; also {', '.join(layers)})" if layers else ""))
        for i, line in enumerate(m.metadata.get("fallbacks") or []):   # what the map's build fell back on
            print(f"  {'map fallbacks:' if i == 0 else '':14} {line}")
        print(f"  inclusions: {len(m.inclusions or [])}" + (" (found on the modulus map)"
                                                          if m.metadata.get("detection_signal") == "modulus" else ""))
        try:
            runs = scanfile.detection_runs(args.scan)
        except scanfile.ScanFileError as exc:   # an earlier run damaged: the rest of the file still reads
            print(f"              the detection runs cannot be read ({str(exc).split(': ', 1)[-1]})")
            runs = []
        shown = runs if len(runs) > 1 or any(r["stored_by"] for r in runs) else []
        if len(shown) > INFO_RUNS:
            print(f"              ({len(shown) - INFO_RUNS} earlier runs not listed; "
                  "maps.scanfile.detection_runs reads them all)")
            shown = shown[-INFO_RUNS:]
        for r in shown:
            pr = r["parameters"] or {}
            how = ", ".join(f"{k} {pr[k]:g}" for k in ("threshold_sigma", "min_diameter_mm") if k in pr)
            print(f"              {'current' if r['current'] else r['name'].rsplit('/', 1)[-1]}: "
                  f"{len(r['inclusions'])} on the {r['signal']}" + (f" ({how})" if how else "")
                  + (f", stored {r['stored_at']} by {r['stored_by']}" if r["stored_by"] else ""))
    else:
        print("  map:        none (palpation map builds it)")
    if meta["sim"]:
        incs = meta["sim"]["inclusions"]
        print(f"  simulation: phantom {meta['sim']['size_mm']} mm, {len(incs)} true inclusion(s)")
    from maps.scanfile import read_source
    src = read_source(args.scan)
    if src:
        print(f"  source:     imported from {src['name']} ({src['rows']} rows, {src['points']} points; "
              f"sha256 {src['sha256'][:16]}...)")
        print(f"              normal force = {src['normal_force']}, {src['sign_chosen']}; force noise "
              f"{src['force_noise_n']:.4g} N")
        print(f"              x, y: in the plane fitted to the surface (tilted {src['tilt_deg']:.1f} deg from the "
              f"data's z); surface_z: the height above it")
    return _summary_row(args.scan)


@_scan_errors
def cmd_import(args):
    from pathlib import Path

    from . import config
    from .importing import import_probing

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
    for name, count in res.flagged.items():
        print(f"  {count} flagged {name}")
    print(f"  normal force {res.sign_how}; force noise {res.noise_n:.4g} N")
    print(f"  surface: a plane tilted {res.tilt_deg:.1f} deg, the points within {res.height_range_mm:.2f} mm of it")
    _print_detections(res.inclusions, out)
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

    from . import config
    from .importing import import_sliding
    cfg = _scattered_config(config.load(args.config), args.config, "a sliding record's ramps")
    out = Path(args.output) if args.output else Path(args.data).with_suffix(".h5")
    res = import_sliding(cfg, args.data, out, force=args.force, save_picture=not args.no_plot)
    print(f"Imported {res.readings} readings from {args.data}: {res.ramps} ramps, {res.usable} with a stiffness "
          f"-> {res.path}")
    for name, count in res.flagged.items():
        print(f"  {count} flagged {name}")
    print(f"  surface normal {res.normals}; a plane tilted {res.tilt_deg:.1f} deg; force noise {res.noise_n:.4g} N")
    _print_detections(res.inclusions, out)
    if res.picture:
        print(f"Map picture: {res.picture}")
    return 0


@_scan_errors
def cmd_export(args):
    """``export SCAN.h5 ...``: the flags checked once, then each file in turn
    (``_export_one``); with several files the output's name holds ``{stem}``."""
    if (args.output is None) == (args.csv is None):
        raise BadInput("export takes one of -o OUT.csv (the force-depth records) or --csv OUT.csv (one row per "
                       "point)" + (", not both" if args.output is not None else ""))
    flag, out = ("-o/--output", args.output) if args.output is not None else ("--csv", args.csv)
    if not out.strip():
        raise BadInput(f"{flag} is empty: give the CSV's name")
    stems = {}
    for p in args.scan:
        stems.setdefault(_stem(p), []).append(p)
    if len(args.scan) > 1:
        if STEM not in out:
            raise BadInput(f"{flag} {out}: with {len(args.scan)} scan files, give a name with {STEM} in it, such as "
                           f"'{STEM}_points.csv' ({STEM}: each scan file's name without .h5), so that each gets a CSV "
                           "of its own")
        same = next((ps for ps in stems.values() if len(ps) > 1), None)
        if same:
            raise BadInput(f"{same[0]} and {same[1]} have one stem, {_stem(same[0])!r}: {flag} {out} would write both "
                           "to one CSV; put the directory in the name too, or export them apart")
    return _each_file(args, _export_one, ["rows", "csv"],
                      outputs=[out.replace(STEM, _stem(p)) for p in args.scan])


#: what an export's output name holds in place of each scan file's stem
STEM = "{stem}"


def _stem(path) -> str:
    from pathlib import Path
    return Path(path).stem


@_scan_errors
def _export_one(args):
    """Export the one scan file ``args.scan`` (``{stem}`` in the output's name: its
    stem); its row of a batch summary."""
    from .importing import export_probing, export_samples

    out = (args.csv if args.csv is not None else args.output).replace(STEM, _stem(args.scan))
    if args.csv is not None:
        n = export_samples(args.scan, out, force=args.force)
        _said(out, f"Wrote {n} rows, one per probed point, to {out}")
    else:
        n, sliding = export_probing(args.scan, out, force=args.force)
        _said(out, f"Wrote {n} rows of the sliding stream (t_s, x_mm, y_mm, z_mm, fx_n, fy_n, fz_n, nx, ny, nz) to {out}"
              if sliding else f"Wrote {n} rows of force-depth records to {out}")
    return dict(_summary_row(args.scan), rows=n, csv=out)


def _said(out, text: str):
    """What was written, on stdout, or on stderr when the output itself went to a stream
    (``-``, /dev/stdout): the message never lands inside the data."""
    from maps import outputs
    try:
        stream = outputs.kind(out) != "file"
    except outputs.OutputError:
        stream = True
    print(text, file=sys.stderr if stream else sys.stdout)


# -- hardware ----------------------------------------------------------------------------

def cmd_hardware(args):
    from . import config
    from .factory import open_devices

    cfg = config.load(args.config)
    stage, loadcells, rig = open_devices(cfg)

    def report_stage():
        pos = stage.position()
        print(f"  position: X {pos[0]:.3f}  Y {pos[1]:.3f}  Z {pos[2]:.3f} mm")
        print(f"  soft limits: {stage.limits.as_list()} mm")
        print("  controller settings:")
        for line in stage.describe_settings():
            print(f"    {line}")
        m = stage.motion
        print(f"  motion model: max rates {list(m.max_rate_mm_min)} mm/min, accelerations {list(m.accel_mm_s2)} mm/s^2")

    def report_loadcells():
        r = loadcells.read(1)[0]
        print(f"  reading: tau = [{', '.join(fmt_number(v) for v in r)}] N")

    ok = _check_device("Stage", cfg.stage, stage, report_stage)
    ok &= _check_device("Load cells", cfg.loadcells, loadcells, report_loadcells)
    if not ok:

        raise RunFailed("hardware check found a problem (see above)")
    print("Hardware check passed.")
    return 0


def _check_device(title, section, device, report) -> bool:
    """Connect, print the identity and what ``report`` prints, or the problem; always close."""
    from stage.errors import HardwareError

    print(f"{title}: driver {section.driver}, port {section.port or '(simulated)'}, {section.baudrate} baud")
    try:
        print(f"  connected: {device.connect()}")
        how = getattr(device, "left_alarm", None)
        if how:   # $X leaves the alarm but not its cause, nor a homed position
            print(f"  alarm: the controller was in alarm when it connected; {how} ([stage] home = "
                  f"\"{section.home}\")" + ("; its position is not homed, and whatever raised the alarm "
                                             "(a limit switch, an abort) is worth a look before a scan"
                                             if section.home == "unlock" else ""))
        report()
        return True
    except HardwareError as exc:
        print(f"  PROBLEM: {exc}")
        return False
    finally:
        device.close()


# -- calibration ------------------------------------------------------------------------

def cmd_calibrate(args):
    return {"kinematics": _cal_kinematics, "loadcells": _cal_loadcells, "forces": _cal_forces}[args.what](args)


def _cal_kinematics(args):
    from .calibrate import fit_kinematics, plot_kinematics, read_csv

    if args.plot:
        _picture(args.plot)   # before any work: a picture that cannot be written is refused first
    d = read_csv(args.data, ["desired_deg", "actual_deg"], min_rows=3)
    try:
        fit = fit_kinematics(d["desired_deg"], d["actual_deg"])
    except ValueError as exc:
        raise BadInput(f"{args.data}: {exc}") from None
    if args.plot:
        plot_kinematics(d["desired_deg"], d["actual_deg"], fit, args.plot)
    if args.json:
        print(json.dumps(fit.to_dict()))
        return 0
    print(f"Eq (32) fit from {fit.n} pairs ({args.data}): desired = kappa * actual - theta_c")
    print(f"  kappa   = {fit.kappa:.4f} +/- {fit.kappa_se:.4f}")
    print(f"  theta_c = {fit.theta_c_deg:.3f} +/- {fit.theta_c_deg_se:.3f} deg")
    print(f"  residuals: rms {fit.rms_deg:.3f} deg, max {np.abs(fit.residuals_deg).max():.3f} deg")
    print("Paste into your config:")
    print("[robot]")
    print(f"kappa = {fit.kappa:.4f}")
    print(f"theta_c_deg = {fit.theta_c_deg:.3f}")
    if args.plot:
        print(f"Fig. 10 picture: {args.plot}")
    return 0


def _cal_loadcells(args):
    from stage.errors import HardwareError

    from . import config
    from stage.base import N_PER_GRAM
    from .factory import build_rig, make_loadcells

    if not (math.isfinite(args.mass_g) and args.mass_g > 0):
        raise BadInput(f"--mass-g must be a positive mass in grams, got {args.mass_g}")
    cfg = config.load(args.config)
    sim = cfg.loadcells.driver == "sim"
    rig = build_rig(cfg) if sim else None
    lc = make_loadcells(cfg, rig)
    if not sim and not args.yes and not sys.stdin.isatty():
        raise BadInput("calibrate loadcells prompts you to hang the weight; run it on a terminal or pass --yes")
    old = np.asarray(cfg.loadcells.gains, float)
    load_n = args.mass_g * N_PER_GRAM
    gains = old.copy()
    try:
        print(f"Load cells: {lc.connect()}")
        _step(args, "Remove every load from the actuators")
        lc.tare()
        zero = lc.read(32).mean(axis=0)
        print(f"  tared; residual {np.round(zero / N_PER_GRAM, 2).tolist()} g")
        for i in range(3):
            _step(args, f"Hang the {args.mass_g:g} g weight on actuator {i + 1}")
            hang = getattr(lc, "sim_hang_weight", None)   # on the simulated rig, its operator does it
            if hang is not None:
                hang(i, load_n)
            r = lc.read(32).mean(axis=0) - zero
            if hang is not None:
                hang(i, 0.0)
            if abs(r[i]) < 0.2 * load_n:
                raise BadInput(f"channel {i + 1} read {r[i] / N_PER_GRAM:.1f} g for a {args.mass_g:g} g weight: "
                               "is the weight on the right actuator, the cell wired?")
            gains[i] = old[i] * load_n / r[i]
            print(f"  channel {i + 1}: read {r[i] / N_PER_GRAM:.2f} g -> gain {gains[i]:.5f}")
    except HardwareError as exc:

        raise RunFailed(f"load-cell calibration failed: {exc}") from None
    finally:
        lc.close()
    print("Paste into your config:")
    print("[loadcells]")
    print(f"gains = [{gains[0]:.5f}, {gains[1]:.5f}, {gains[2]:.5f}]")
    return 0


def _step(args, text):
    if args.yes or not sys.stdin.isatty():
        print(f"  {text}.")
    else:
        input(f"  {text}, then press Enter: ")


def _cal_forces(args):
    import estimator as est

    from . import config
    from .calibrate import error_table, estimate_forces, plot_forces, read_force_csv, simulate_experiment_one
    from .factory import build_rig, robot_params

    if bool(args.sim) == bool(args.data):
        raise BadInput("calibrate forces takes either DATA.csv or --sim")
    if args.plot:
        _picture(args.plot)   # before any work: a picture that cannot be written is refused first
    if args.sim and not 0 <= args.seed <= config.MAX_INT:
        raise BadInput(f"--seed must be an integer from 0 to {config.MAX_INT:,} (got {args.seed})")
    cfg = config.load(args.config)
    params = robot_params(cfg)
    if args.sim:
        cfg = cfg.updated(sim={"seed": args.seed})
        trials = simulate_experiment_one(lambda psi: build_rig(cfg, psi))
    else:
        trials = read_force_csv(args.data)
    use_free = bool(np.all(np.isfinite(trials.tau_free)))
    where = "the simulated rig" if args.sim else str(args.data)
    try:
        sensed_model = estimate_forces(trials, params, use_free=False)
        free_sensed = estimate_forces(trials, params, use_free=True) if use_free else None
    except est.InsensibleError as exc:   # a configuration (theta_L = 90: straight) that cannot sense the force
        raise BadInput(f"{where}: {exc}; use configurations with theta_l_deg in (0, 90)") from None
    table = error_table(trials, sensed_model)
    out = {"mean_error_g": table["mean_error_g"], "std_error_g": table["std_error_g"],
           "mean_abs_error_g": table["mean_abs_error_g"], "max_abs_error_g": table["max_abs_error_g"],
           "estimate": "model", "tables": table["tables"]}
    if use_free:
        free = error_table(trials, free_sensed)
        out["with_tau_free"] = {k: free[k] for k in ("mean_error_g", "std_error_g", "mean_abs_error_g", "max_abs_error_g")}
    if args.plot:
        plot_forces(trials, sensed_model, args.plot)
    if args.json:
        print(json.dumps(out))
        return 0
    from .calibrate import STAND_IN
    src = f"simulated rig, seed {args.seed}" if args.sim else str(args.data)
    print(f"Experiment I ({src}): S_e = diag(0,0,1,1,1,1), forces in the BDS XY plane; grams")
    for t in table["tables"]:
        stand_in = ("   (a stand-in: the paper's heading for its second configuration is lost)"
                    if args.sim and (round(t["theta_l_deg"]), round(t["delta_deg"])) == STAND_IN else "")
        print(f"\n  theta_L = {t['theta_l_deg']:.0f} deg, delta = {t['delta_deg']:.0f} deg{stand_in}")
        print("      actual force        sensed (mean)          error")
        print("       x        y         x        y         x        y")
        for r in t["rows"]:
            a, s, e = r["actual_g"], r["sensed_g"], r["error_g"]
            print(f"  {a[0]:8.2f} {a[1]:8.2f}  {s[0]:8.2f} {s[1]:8.2f}  {e[0]:8.2f} {e[1]:8.2f}")
    print(f"\nError over all values: mean {out['mean_error_g']:.2f} g, std {out['std_error_g']:.2f} g "
          f"(paper: 0.34 g, 0.83 g); max |error| {out['max_abs_error_g']:.2f} g")
    if use_free:
        w = out["with_tau_free"]
        print(f"With the free-space baseline (tau_free): mean {w['mean_error_g']:.2f} g, std {w['std_error_g']:.2f} g")
    if args.plot:
        print(f"Fig. 13 picture: {args.plot}")
    return 0

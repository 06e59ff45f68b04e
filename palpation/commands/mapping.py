"""The commands that rebuild what a scan file holds: ``map`` (the maps and detections
again, in place or into a copy) and ``detect`` (a trial, or ``--store``)."""
from __future__ import annotations

import dataclasses
import json
import math
import sys

import numpy as np

from ..batch import each_file as _each_file, summary_row as _summary_row, with_file as _with_file
from ..analysis import SampleKind
from ..errors import BadInput, RunFailed
from ..jobs import writing
from ..stored import file_config, scanned_region
from .common import print_detections, scan_errors


def status_after_writer(path, meta) -> str:
    """The status a rewrite keeps: "running" only while a writer lives (the caller holds
    the lock, so none does): a gone writer's file was interrupted."""
    from maps import scanfile
    if meta["status"] != scanfile.Status.RUNNING:
        return meta["status"]
    return scanfile.Status.interrupted("the scan process ended without closing the file (writer gone)")


@scan_errors
def cmd_map(args):
    from maps import scanfile
    from ..analysis import check_map_size, finish_map, map_config, sample_kind

    cfg = file_config(args.scan)   # the file's own: map stops when it does not load
    kind = sample_kind(scanfile.read_meta(args.scan), cfg.scan.strategy)
    cfg = map_config(args.scan, cfg, kind, spacing_mm=args.spacing_mm, smoothing=args.smoothing)
    cfg, kept = stored_detection(args.scan, cfg)   # (kept: the stored run whose parameters map reuses)
    target, picture = _map_output(args)
    new = args.output is not None
    with writing(target, "palpation map -o" if new else "palpation map"):
        meta = scanfile.read_meta(args.scan)
        samples = scanfile.read_samples(args.scan)   # a damaged file is reported as such first
        if kind is not SampleKind.IMPORTED:
            check_map_size(samples, cfg, args.scan)
        status = status_after_writer(args.scan, meta)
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
            done = finish_map(work, cfg, status=status, end=False, stored_by=by)
            m, found = done.stiffness_map, done.detections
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
    if kind.scattered:   # a posterior: its fitted noise and length scale (no spline smoothing)
        how = (f"Gaussian process: noise {m.metadata['sample_noise']:.4f} N/mm, length scale "
               f"{m.metadata['gp_length_mm']:.2f} mm")
    else:
        how = f"noise {m.metadata['noise_sigma_n_per_mm']:.4f} N/mm, smoothing {m.metadata['smoothing']:.4g}"
    print(f"Map rebuilt: {m.stiffness.shape[1]} x {m.stiffness.shape[0]} at {m.spacing_mm:g} mm "
          f"from {m.metadata['samples_used']} samples ({how}) -> {target}")
    if kind is SampleKind.IMPORTED and args.spacing_mm is not None and abs(m.spacing_mm - args.spacing_mm) > 1e-9:
        print(f"  (at {m.spacing_mm:g} mm, not the {args.spacing_mm:g} asked: a tenth of the points' "
              f"{m.metadata['point_spacing_mm']:.2g} mm spacing is as fine as a map of them gets)")
    if kept:
        print(f"Detections found again with the parameters of {kept[0]} (stored {kept[1]}): threshold_sigma "
              f"{cfg.detect.threshold_sigma:g}, min_diameter_mm {cfg.detect.min_diameter_mm:g}")
    print_detections(found if found is not None else [], target)
    if picture is None and not new:
        picture = own_picture(target)   # the scan's own picture follows its new map
    if picture is not None:
        _map_picture(m, found, target, picture, meta)
    return 0


def stored_detection(path, cfg):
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

    from ..runfile import check_output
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


@scan_errors
def _detect_one(args):
    """Detect again from the file's samples with the file's [detect] (or --config's,
    or the flags'), print, and store the detections and parameters in the file."""
    import maps
    from maps import scanfile

    from .. import config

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
    from ..analysis import detect_file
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
                    for why in ("no_detection", "detection"):   # why an earlier attempt gave none: stale now
                        f["entry/map"].attrs.pop(why, None)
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
        print_detections(found, args.scan, candidates=args.candidates, ran=True)
    if stored:
        picture = own_picture(args.scan)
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


def own_picture(path):
    """The map picture a scan saved beside its file (SCAN.png), if it is there: redrawn
    when the file's detections change, so that it shows what the file holds."""
    from pathlib import Path

    picture = Path(path).with_suffix(".png")
    return picture if picture.is_file() else None


@scan_errors
def cmd_detect(args):
    """``detect SCAN.h5 ...``: each file in turn (``_detect_one``), one's error not
    stopping the others; ``--summary``: a row per file."""
    return _each_file(args, _detect_one, ["stored"])

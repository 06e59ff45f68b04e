"""The scan file of a run, before and around the points: the output path checked, the
disk's room for the file and its map phase, a resumed file's config and grid compared
with the job's, the file created (or reopened running), and its status marked when a
run stops early."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

import maps.stiffness
from maps import scanfile
from maps.scanfile import Status

from . import __version__
from . import config as config_mod
from .analysis import is_imported
from .errors import BadInput
from .jobs import shell_arg
from .plan import GridPlan
from .planning import planned_layers
from .sliding import SlidingPlan


def config_diff(a: dict, b: dict, defaults: dict | None = None, prefix="") -> list[str]:
    """The keys in which the nested config dicts ``a`` (the file's) and ``b`` (the
    config's) differ, one "key: file has .., config has .." each. A key one side leaves
    out (``Config.comparable`` drops those that do not matter to its scan) reads as its
    value in ``defaults``, so only real differences are named."""
    out = []
    defaults = defaults or {}
    for k in sorted(set(a) | set(b)):
        ref = defaults.get(k, "<absent>")
        va, vb = a.get(k, ref), b.get(k, ref)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, ref if isinstance(ref, dict) else None, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: file has {va!r}, config has {vb!r}")
    return out


def check_resumable(cfg, out: Path, plan: GridPlan):
    """The file may be resumed with ``cfg``: BadInput naming what differs otherwise.
    Returns the file's samples."""
    if not out.exists():
        raise BadInput(f"{out}: nothing to resume (no such file); run without --resume to start a scan")
    meta = scanfile.read_meta(out)
    if is_imported(meta):
        raise BadInput(f"{out}: was imported from probing records (palpation import probing), not scanned: there is "
                       "no scan to resume; rebuild its map with palpation map")
    samples = scanfile.read_samples(out)
    try:
        old = config_mod.parse(meta["config"], f"{out}:/entry/config")
    except BadInput as exc:
        raise BadInput(f"cannot resume: the file's own config does not load: {exc}") from None
    diff = config_diff(old.comparable(), cfg.comparable(), config_mod.defaults().to_dict())
    if diff:
        raise BadInput(f"{out}: cannot resume, the config differs: " + "; ".join(diff[:4])
                       + (f" (+{len(diff) - 4} more)" if len(diff) > 4 else ""))
    pts = plan.candidate_points()
    if len(samples.x) != len(pts) or not np.allclose(np.column_stack([samples.x, samples.y]), pts):
        raise BadInput(f"{out}: cannot resume, the file's grid differs from the config's")
    return meta, samples


def check_room(cfg, out: Path, plan: GridPlan, depth_steps: int, resume: bool):
    """Refuse, before anything moves, a scan whose file and map phase the disk (or the
    file-size limit) cannot hold: the map phase writes a copy of the file with both
    maps (counted uncompressed: an upper bound) beside the file itself."""
    sliding = isinstance(plan, SlidingPlan)
    rows = scanfile.estimated_size(len(plan), depth_steps, len(cfg.text.encode()), sliding=sliding,
                                   stream_rows=plan.readings if sliding else 0)
    s = cfg.scan
    layers = planned_layers(cfg)
    ny, nx = maps.stiffness.map_shape(np.array(s.x_mm), np.array(s.y_mm),
                                      min(cfg.map.spacing_mm, s.step_mm), s.step_mm, layers=layers)
    # as store_results asks: the stiffness map and its mask, each further layer, the axes
    copy = rows + (2 + layers) * 8 * (nx * ny) + 2 * 8 * (nx + ny) + 2 * 64 * 1024 + 256 * 1024
    new = (0 if resume else rows) + copy
    try:
        scanfile.check_space(scanfile.resolve(out), new, file_bytes=copy)
    except OSError as exc:
        raise BadInput(f"{out}: not started, the scan file and its map phase: {exc.strerror}") from None


def prepare_file(cfg, out: Path, plan: GridPlan, resume: bool, rig, depth_steps: int, devices=(None, None)):
    """Create the scan file (or mark a resumed one running). ``devices``: the connected
    stage and load cells, whose firmware versions /entry/instrument records. A resumed
    file keeps the instrument of the run that created it."""
    if resume:   # the config as run now (its [map] and [detect] may differ) is the file's
        scanfile.set_status(out, Status.RUNNING, pid=os.getpid(), config_text=cfg.text,
                            resolved_text=cfg.resolved_text())
        return
    from . import describe
    sim = rig.phantom.to_dict() if rig is not None and cfg.stage.driver == "sim" else None
    try:
        scanfile.create(out, plan.candidate_points(), config_text=cfg.text, resolved_text=cfg.resolved_text(),
                        program="palpation", version=__version__, sim=sim, extra={"surface_normal": cfg.probe.surface_normal}, depth_steps=depth_steps,
                        instrument=describe.instrument(cfg, *devices), sample=describe.sample(cfg, sim),
                        stream_rows=plan.readings if isinstance(plan, SlidingPlan) else None)
    except OSError as exc:
        raise BadInput(f"{out}: cannot create the scan file: {exc.strerror or exc}") from None


def check_output(out: Path, picture: Path | None, inputs: dict | None = None) -> Path:
    """The file a write to ``out`` replaces, checked with the map ``picture`` beside it
    before any work: BadInput (one line) when either cannot be written, or is one of the
    command's ``inputs`` ({what: path}: the config it runs, the data it reads)."""
    from maps import outputs
    if str(out) == "-":
        raise BadInput("-o -: a scan file is HDF5, written in place as it grows, and cannot go to standard output; "
                       "give a file name such as scan.h5")
    try:
        for p in (out, picture):
            if p is not None:
                outputs.refuse_inputs(p, {k: v for k, v in (inputs or {}).items() if v and v != "<defaults>"})
        target = scanfile.resolve(out)
        if picture is not None and scanfile.resolve(picture) == target:
            raise BadInput(f"{out}: the map picture would be written over the scan file itself; name the scan "
                           "file .h5 (or pass --no-plot)")
        if picture is not None:
            from maps.plots import check_picture_path
            check_picture_path(picture)
    except ValueError as exc:   # ScanFileError too
        raise BadInput(f"{exc} (the map picture; or pass --no-plot)" if picture is not None and str(picture) in str(exc)
                       else str(exc)) from None
    return target


def resume_hint(cfg, out: Path) -> str:
    config = [] if cfg.source == "<defaults>" else [shell_arg(cfg.source)]
    return " ".join(["palpation", "scan", *config, "-o", shell_arg(out), "--resume"])


def stored_complete(out: Path) -> bool:
    """The file's status on disk is "complete" (its map stored)."""
    try:
        return scanfile.read_meta(out)["status"] == Status.COMPLETE
    except (OSError, scanfile.ScanFileError):
        return False


def mark_interrupted(out: Path, reason: str):
    """Best effort: the status says why the run ended (a full disk may refuse even that;
    the lock, released with the process, then tells readers the writer is gone)."""
    try:
        scanfile.set_status(out, Status.interrupted(reason), end=True)
    except (OSError, scanfile.ScanFileError):
        pass

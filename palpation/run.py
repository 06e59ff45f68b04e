"""The scan engine: executes a plan on a stage and load cells, estimates, records.

Per point: travel at safe height, a free-space baseline when ``probe.baseline`` asks
for one, indent to surface + depth, a first reading to check the force limit, settle,
average ``probe.samples`` readings, retract; then wrench, normal force and stiffness
through the estimator, and a durable write of the row.
"""
from __future__ import annotations

import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import estimator as est
import maps
from maps import scanfile
from stage.errors import HardwareError

from . import __version__
from . import config as config_mod
from .errors import BadInput, RunFailed
from .hardware import check_sensible, contact_prior, open_devices, probe_psi, robot_params, uses_sim
from .plan import GridPlan, Levels, check_limits, summarize


class _Terminate(Exception):
    """SIGTERM, handled like Ctrl+C."""


@dataclass
class ScanResult:
    path: Path
    points_done: int
    points_total: int
    measured_now: int
    duration_s: float
    inclusions: list
    status: str
    picture: Path | None = None


def make_plan(cfg) -> tuple[GridPlan, Levels]:
    s, p = cfg["scan"], cfg["probe"]
    plan = GridPlan(s["x_mm"], s["y_mm"], s["step_mm"], s["order"])
    return plan, Levels(s["surface_z_mm"], s["safe_z_mm"], p["depth_mm"])


def validate_job(cfg, stage_limits):
    """Everything that must hold before anything moves; BadInput otherwise."""
    plan, levels = make_plan(cfg)
    st, lc = cfg["stage"]["driver"], cfg["loadcells"]["driver"]
    if (st == "sim") != (lc == "sim"):
        raise BadInput(f"{cfg.source}: [stage] driver = '{st}' with [loadcells] driver = '{lc}': simulated load "
                       "cells can only read the simulated stage; set both to sim, or both to real devices")
    try:
        check_limits(plan, levels, stage_limits)
    except ValueError as exc:
        raise BadInput(f"{cfg.source}: {exc}") from None
    check_sensible(cfg)
    return plan, levels


class Progress:
    """A one-line progress bar on a terminal; silent otherwise."""

    def __init__(self, total: int, done: int, stream=None):
        self.stream = stream or sys.stderr
        self.enabled = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.total, self.done0, self.done = total, done, done
        self.t0 = time.monotonic()
        self._last = 0.0

    def update(self, done: int, stiffness: float):
        self.done = done
        now = time.monotonic()
        if not self.enabled or (now - self._last < 0.1 and done < self.total):
            return
        self._last = now
        rate = (done - self.done0) / max(now - self.t0, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        w = 30
        fill = int(w * done / max(self.total, 1))
        eta_s = "--:--" if not math.isfinite(eta) else f"{int(eta // 60):d}:{int(eta % 60):02d}"
        self.stream.write(f"\r[{'#' * fill}{'.' * (w - fill)}] {done}/{self.total} {rate:6.1f} pt/s "
                          f"ETA {eta_s}  k = {stiffness:.3f} N/mm ")
        self.stream.flush()

    def close(self):
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def _config_diff(a: dict, b: dict, prefix="") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: file has {va!r}, config has {vb!r}")
    return out


def _prepare_file(cfg, out: Path, plan: GridPlan, resume: bool, force: bool, rig):
    if resume:
        if not out.exists():
            raise BadInput(f"{out}: nothing to resume (no such file); run without --resume to start a scan")
        try:
            meta = scanfile.read_meta(out)
            samples = scanfile.read_samples(out)
        except scanfile.ScanFileError as exc:
            raise BadInput(str(exc)) from None
        if meta["status"] == "running" and scanfile.process_alive(meta):
            raise BadInput(f"{out}: is being written by a running scan (pid {meta['pid']}); wait for it or stop it")
        old = config_mod.parse(meta["config"], f"{out}:/entry/config")
        diff = _config_diff(old.comparable(), cfg.comparable())
        if diff:
            raise BadInput(f"{out}: cannot resume, the config differs: " + "; ".join(diff[:4])
                           + (f" (+{len(diff) - 4} more)" if len(diff) > 4 else ""))
        pts = plan.candidate_points()
        if len(samples.x) != len(pts) or not np.allclose(np.column_stack([samples.x, samples.y]), pts):
            raise BadInput(f"{out}: cannot resume, the file's grid differs from the config's")
        scanfile.set_status(out, "running", pid=__import__("os").getpid())
        return
    if out.exists() and not force:
        raise BadInput(f"{out}: already exists; use --force to overwrite it or --resume to complete it")
    if out.parent and not out.parent.exists():
        raise BadInput(f"{out}: directory {out.parent} does not exist")
    sim = rig.phantom.to_dict() if rig is not None and cfg["stage"]["driver"] == "sim" else None
    try:
        scanfile.create(out, plan.candidate_points(), config_text=cfg.text, program="palpation", version=__version__, sim=sim,
                        extra={"surface_normal": cfg["probe"]["surface_normal"]})
    except OSError as exc:
        raise BadInput(f"{out}: cannot create the scan file: {exc}") from None


def finish_map(out: Path, cfg, *, status="complete", end=True):
    """Build the map and detections from the file's samples and store them (atomically)."""
    samples = scanfile.read_samples(out)
    u = samples.usable
    m, found = None, []
    if u.sum() >= 4:
        smoothing = None if cfg["map"]["smoothing"] < 0 else cfg["map"]["smoothing"]
        m = maps.build_map(samples.x[u], samples.y[u], samples.stiffness[u], spacing_mm=cfg["map"]["spacing_mm"],
                           smoothing=smoothing, step_mm=cfg["scan"]["step_mm"])
        found = maps.detect_inclusions(m, maps.DetectParams(**cfg["detect"]), samples=(samples.x[u], samples.y[u], samples.stiffness[u]))

    def edit(f):
        from maps.detect import write_inclusions
        from maps.stiffness import write_map
        e = f["entry"]
        scanfile._str(e, "status", status)
        if end:
            scanfile._str(e, "end_time", scanfile.now_iso())
        if m is not None:
            write_map(f, m)
            write_inclusions(f, found, m.background_n_per_mm)
    scanfile.rewrite(out, edit)
    return m, found


def run_scan(cfg, out, *, resume=False, force=False, progress_stream=None, save_picture=True) -> ScanResult:
    out = Path(out)
    stage, loadcells, rig = open_devices(cfg)
    plan, levels = validate_job(cfg, stage.limits)
    if out.exists() and not (resume or force):   # before touching any hardware
        raise BadInput(f"{out}: already exists; use --force to overwrite it or --resume to complete it")
    try:
        stage.connect()
        loadcells.connect()
    except HardwareError as exc:
        for dev in (loadcells, stage):
            dev.close()
        raise RunFailed(f"cannot start the scan, nothing was written: {exc}") from None
    try:
        _prepare_file(cfg, out, plan, resume, force, rig)
    except BaseException:
        for dev in (loadcells, stage):
            dev.close()
        raise
    p = cfg["probe"]
    params = robot_params(cfg)
    psi = probe_psi(cfg)
    prior = contact_prior(cfg)
    depth = p["depth_mm"]
    feed = cfg["stage"]["feed_mm_min"]
    t_start = time.monotonic()
    # row times count from the file's start_time, across resumed runs too
    t_offset = _seconds_since(scanfile.read_meta(out)["start_time"])
    measured_now = 0
    reason = None

    def on_term(signum, frame):
        raise _Terminate()
    old_term = signal.signal(signal.SIGTERM, on_term) if _main_thread() else None
    rec = scanfile.Recorder(out)
    done = rec.done()
    history = {int(i): 0.0 for i in np.nonzero(done)[0]}
    bar = Progress(len(plan), int(done.sum()), progress_stream)
    baseline_once = None
    try:
        stage.move_to(z=levels.travel, feed=feed)
        if p["baseline"] == "once":
            baseline_once = loadcells.read(p["samples"]).mean(axis=0)
        while True:
            step = plan.next_step(history)
            if step is None:
                break
            stage.move_to(x=step.x, y=step.y, z=levels.travel, feed=feed)
            flags = 0
            if p["baseline"] == "each":
                tau_free = loadcells.read(p["samples"]).mean(axis=0)
            elif p["baseline"] == "once":
                tau_free, flags = baseline_once, scanfile.BASELINE_REUSED
            else:
                tau_free = None
            stage.move_to(z=levels.indent, feed=feed)
            first = loadcells.read(1)[0]
            fn_first = float(est.normal_force(psi, first, params, prior, tau_free=tau_free))
            if fn_first > p["max_force_n"]:
                stage.move_to(z=levels.travel, feed=feed)
                reason = (f"normal force {fn_first:.3f} N exceeded probe.max_force_n = {p['max_force_n']:g} N "
                          f"at point {step.index} (x = {step.x:g}, y = {step.y:g} mm); retracted")
                rec.record(step.index, time=t_offset + time.monotonic() - t_start, tau_free=_nan3(tau_free),
                           tau_contact=first, wrench=np.full(6, np.nan), normal_force=fn_first,
                           stiffness=np.nan, flags=flags | scanfile.FORCE_LIMIT)
                break
            stage.dwell(p["settle_s"])
            readings = loadcells.read(p["samples"])
            stage.move_to(z=levels.travel, feed=feed)
            tau = readings.mean(axis=0)
            w = est.sense_wrench(psi, tau, params, prior, tau_free=tau_free)
            fn = float(w[:3] @ prior.normal)
            k = fn / depth
            if fn <= 0:
                flags |= scanfile.NO_CONTACT
            if fn > p["max_force_n"]:
                flags |= scanfile.FORCE_LIMIT
                reason = (f"normal force {fn:.3f} N exceeded probe.max_force_n = {p['max_force_n']:g} N "
                          f"at point {step.index} (x = {step.x:g}, y = {step.y:g} mm); retracted")
            if _saturated(readings, rig):
                flags |= scanfile.SATURATED
            rec.record(step.index, time=t_offset + time.monotonic() - t_start, tau_free=_nan3(tau_free), tau_contact=tau,
                       wrench=w, normal_force=fn, stiffness=k, flags=flags)
            history[step.index] = k
            measured_now += 1
            bar.update(len(history), k)
            if reason:
                break
    except (KeyboardInterrupt, _Terminate) as exc:
        reason = "interrupted by Ctrl+C" if isinstance(exc, KeyboardInterrupt) else "terminated (SIGTERM)"
        _retract(stage, levels, feed)
    except HardwareError as exc:
        reason = f"hardware fault: {exc}"
        stage.stop()
        _retract(stage, levels, feed)
    finally:
        bar.close()
        rec.close()
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        for dev in (loadcells, stage):
            try:
                dev.close()
            except Exception:
                pass
    duration = time.monotonic() - t_start
    if reason:
        scanfile.set_status(out, f"interrupted: {reason}", end=True)
        raise RunFailed(f"scan stopped: {reason}. {len(history)} of {len(plan)} points kept in {out}; "
                        f"resume with: palpation scan {'' if cfg.source == '<defaults>' else cfg.source + ' '}-o {out} --resume")
    m, found = finish_map(out, cfg)
    picture = None
    if save_picture and m is not None:
        from maps.plots import plot_heatmap
        truth = rig.phantom.to_dict()["inclusions"] if rig is not None and uses_sim(cfg) else None
        picture = out.with_suffix(".png")
        plot_heatmap(m, picture, inclusions=found, truth=truth, title=f"{out.name}: stiffness and detections")
    return ScanResult(out, len(history), len(plan), measured_now, duration, found, "complete", picture)


def _seconds_since(iso: str) -> float:
    from datetime import datetime, timezone
    try:
        return max(0.0, (datetime.now(timezone.utc) - datetime.fromisoformat(iso)).total_seconds())
    except ValueError:
        return 0.0


def _nan3(v):
    return np.full(3, np.nan) if v is None else v


def _saturated(readings, rig):
    if rig is None:
        return False
    r = rig.loadcells.range_n
    return bool(np.any(np.abs(readings) >= r - 2 * rig.loadcells.quantum_n))


def _retract(stage, levels, feed):
    try:
        stage.move_to(z=levels.travel, feed=feed)
    except Exception:
        pass


def _main_thread():
    import threading
    return threading.current_thread() is threading.main_thread()


def dry_run(cfg):
    """Plan and check; return a summary dict. Nothing connects or moves."""
    from .hardware import make_stage
    stage = make_stage(cfg, None)
    plan, levels = validate_job(cfg, stage.limits)
    p = cfg["probe"]
    s = summarize(plan, levels, stage.motion, cfg["stage"]["feed_mm_min"], settle_s=p["settle_s"],
                  samples=p["samples"], read_s=0.005, baseline=p["baseline"])
    return {"points": s.points, "grid": f"{plan.shape[1]} x {plan.shape[0]}", "path_length_mm": s.path_length_mm,
            "predicted_duration_s": s.duration_s, "motion_s": s.motion_s, "limits": stage.limits.as_list(),
            "z_travel_mm": levels.travel, "z_indent_mm": levels.indent}

"""The scan engine: walks a plan's points on a stage and load cells, and records every
point durably.

``run_scan`` checks the job and its file (``planning``, ``runfile``), connects the
devices, and for each point the plan gives runs its procedure (``palpation.procedure``,
a generator of steps) through the ``Executor``, records the result as one journal row
and feeds the value back to the plan. It owns the failure handling: any exception,
expected or not, stops the stage (feed hold, reset), retracts the probe, marks the file
``interrupted: <reason>`` and leaves the scan resumable. The map phase is
``analysis.finish_map``, the same for ``palpation map``.
"""
from __future__ import annotations

import logging
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from maps import scanfile
from maps.scanfile import Status
from stage.errors import HardwareError

from .adaptive import AdaptivePlan
from .analysis import finish_map, is_imported
from .errors import BadInput, RunFailed
from .executor import Executor, point_context
from .factory import open_devices, uses_sim
from .jobs import Progress, Received, RecordingRun, Terminate, hms, rig_clock, shell_arg, signals_as_exceptions, writing
from .plan import GridPlan, Levels
from .planning import validate_job
from .pricing import adaptive_duration_bounds, predicted_per_point
from .procedure import PROCEDURES, Move, ProbeSettings
from .runfile import (check_output, check_resumable, check_room, mark_interrupted, prepare_file, resume_hint,
                      stored_complete)
from .sliding import SlidingPlan

log = logging.getLogger("palpation.run")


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
    predicted_s: float | None = None
    recoveries: dict | None = None   # per device: what its serial line needed (re-asks, re-sends, ...)
    traffic: dict | None = None      # per device: what went over its serial line (lines, replies, reports)


def _diagnose(s: scanfile.Samples, cfg) -> str:
    """The likeliest reason why the finished points are unusable."""
    done = s.done
    p = cfg.probe
    counts = {bit: int(((s.flags & bit) != 0)[done].sum())
              for bit in (scanfile.NO_CONTACT, scanfile.UNFIT, scanfile.SATURATED, scanfile.FORCE_LIMIT)}
    bit = max(counts, key=counts.get)
    n = counts[bit]
    if bit == scanfile.NO_CONTACT:
        sel = done & ((s.flags & scanfile.NO_CONTACT) != 0)
        felt = float(np.nanmedian(s.normal_force[sel])) if np.isfinite(s.normal_force[sel]).any() else 0.0
        if p.surface == "search" and felt > 0.5 * p.contact_force_n:
            return (f"the probe met no surface at {n} of them by the contact threshold, though the force rose to "
                    f"{felt:.3f} N (median): [probe] contact_force_n = {p.contact_force_n:g} N is too high for "
                    f"this sample")
        where = (f"[probe] search_range_mm = {p.search_range_mm:g} mm past it"
                 if p.surface == "search" else "[probe] surface = \"search\" finds it at each point")
        return (f"the probe met no surface at {n} of them: check [scan] surface_z_mm = {cfg.scan.surface_z_mm:g} "
                f"(the stage Z where the probe touches the sample), {where}, and that [scan] x_mm/y_mm lie on the sample")
    if bit == scanfile.UNFIT:
        return (f"the force-depth points gave no line at {n} of them (too few readings, a gap, or no rise over "
                f"depth_mm): check [probe] depth_mm = {p.depth_mm:g} mm, depth_steps = {p.depth_steps}, "
                f"approach_feed_mm_min = {p.approach_feed_mm_min:g}, and the serial lines")
    if bit == scanfile.SATURATED:
        return (f"a load cell was at full scale at {n} of them: check [loadcells] range_n = "
                f"{cfg.loadcells.range_n:g} N and the backbone preload")
    return (f"the force limit stopped {n} of them: [probe] max_force_n = {p.max_force_n:g} N, "
            f"depth_mm = {p.depth_mm:g} mm")


def recorded_history(samples: scanfile.Samples) -> dict[int, float]:
    """{index: stiffness} of the finished points (NaN where unusable): what a plan's
    ``next_step`` reads. The values as recorded, so an adaptive plan replays on them to
    the same next point."""
    use = samples.usable
    return {int(i): float(samples.stiffness[i]) if use[i] else math.nan for i in np.nonzero(samples.done)[0]}


class _Scan(RecordingRun):
    """One run of a scan job over an open file: probes every pending point and records
    it; any failure becomes ``self.reason`` after the stage was made safe."""

    def __init__(self, cfg, out: Path, plan: GridPlan, levels: Levels, stage, loadcells, settings: ProbeSettings,
                 term: "Received | None" = None):
        self.cfg, self.out, self.plan, self.levels, self.settings = cfg, out, plan, levels, settings
        self.term = term or Received()
        self.ctx = point_context(cfg, settings, loadcells, plan)
        self.ex = Executor(stage, loadcells, self.ctx.sensor)
        self.procedure = PROCEDURES[settings.surface]
        self.history: dict[int, float] = {}   # index: stiffness (NaN unusable), what the plan reads
        self.measured_now = 0

    def _load(self, rec):
        """Points already recorded (a resumed scan) are done, and seed the surface prediction."""
        done = rec.done()
        if done.any():
            prior = scanfile.read_samples(self.out)
            self.history.update(recorded_history(prior))
            for i in np.nonzero(done)[0]:
                self.ctx.predictor.add(float(prior.x[i]), float(prior.y[i]), float(prior.surface_z[i]))

    def _start(self, rec, progress_stream, predicted):
        self._load(rec)
        total = self.plan.max_probes
        adaptive = isinstance(self.plan, AdaptivePlan)
        bar = Progress(total, len(self.history), progress_stream, predicted, bound=adaptive)
        left = total - len(self.history)
        sim = " of the bench's time" if self.cfg.stage.driver == "sim" else ""
        if adaptive:   # the dry run's bounds: the probes, and the time, by the same rule
            lo, hi = self.plan.probe_bounds(len(self.history))
            when = ""
            if predicted:
                t_lo, t_hi = adaptive_duration_bounds(self.cfg, self.plan, self.ex.stage.motion, self.levels,
                                                      predicted, lo, hi)
                when = f"; predicted {hms(t_lo)} to {hms(t_hi)}{sim}"
            bar.say(f"Scanning {lo} to {hi} more probes (adaptive, of the {len(self.plan)}-point lattice) into "
                    f"{self.out}{when}")
        elif predicted:
            bar.say(f"Scanning {left} of {len(self.plan)} points into {self.out}; predicted {hms(left * predicted)}{sim}")
        return bar

    def _work(self, rec, bar):
        self._probe_all(rec, bar)

    def retract(self) -> str:
        return self.ex.retract()

    def _probe_all(self, rec, bar):
        s, cfg = self.settings, self.cfg
        # row times are the rig's clock (simulated seconds on the simulated rig), continued
        # across resumed runs from the last row recorded: a file's times say what the bench
        # takes, not how long the file waited between runs
        prior = scanfile.read_samples(self.out) if rec.done().any() else None
        t_offset = float(np.nanmax(prior.time[prior.done])) if prior is not None else 0.0
        t_start = rig_clock(self.ex.stage, self.ex.loadcells)
        self.ex.do(Move(z=self.levels.travel, feed=s.feed_mm_min, kind="travel"))
        while (step := self.plan.next_step(self.history)) is not None:
            self.term.check()
            res = self.ex.run(self.procedure(step.x, step.y, self.ctx))
            value = float(res.stiffness) if scanfile.is_usable(res.flags | scanfile.MEASURED, res.stiffness) else math.nan
            try:
                rec.record(step.index, time=t_offset + rig_clock(self.ex.stage, self.ex.loadcells) - t_start,
                           **res.fields())
            except scanfile.ScanFileMoved:   # recorded, in the file wherever it went
                self.history[step.index] = value
                raise
            self.history[step.index] = value
            self.ctx.predictor.add(step.x, step.y, res.surface_z)
            self.measured_now += 1
            bar.update(len(self.history), res.stiffness)
            if res.fatal or (res.flags & (scanfile.FORCE_LIMIT | scanfile.SATURATED) and res.note
                             and cfg.probe.on_force_limit == "stop"):
                self.reason = f"{res.note} at point {step.index} (x = {step.x:g}, y = {step.y:g} mm); retracted"
                self.limited = not res.fatal
                return


def run_scan(cfg, out, *, resume=False, force=False, progress_stream=None, save_picture=True) -> ScanResult:
    """Run (or ``resume``) the scan job ``cfg`` into the scan file ``out``.

    Raises BadInput before anything moves when the job or the file is wrong (or another
    process is writing the file); RunFailed when the run stops early (the file marked
    interrupted, every finished point kept, resumable), and after a complete run whose
    points are mostly unusable.
    """
    out = Path(out)
    picture = out.with_suffix(".png") if save_picture else None
    target = check_output(out, picture, {"the config": cfg.source})
    stage, loadcells, rig = open_devices(cfg)
    plan, levels = validate_job(cfg, stage.limits)
    with signals_as_exceptions() as term, writing(out, "palpation scan" + (" --resume" if resume else "")):
        if resume:
            meta, samples = check_resumable(cfg, out, plan)
            if meta["status"] == Status.COMPLETE and (samples.done.all() or isinstance(plan, AdaptivePlan)):
                return ScanResult(out, int(samples.done.sum()), len(plan), 0, 0.0, [], "already complete")
        elif out.exists() and not force:   # before touching any hardware
            try:
                imported = is_imported(scanfile.read_meta(out))
            except scanfile.ScanFileError:
                imported = False
            raise BadInput(f"{out}: already exists (imported probing records); use --force to overwrite it" if imported
                           else f"{out}: already exists; use --force to overwrite it or --resume to complete it")
        settings = ProbeSettings.from_config(cfg)
        check_room(cfg, out, plan, settings.depth_steps, resume)
        t0 = time.monotonic()
        scan = predicted = None
        # only the map phase was left (an adaptive plan replays to its end): no device is touched
        if resume and plan.next_step(recorded_history(samples)) is None:
            prepare_file(cfg, out, plan, resume, rig, settings.depth_steps)
        else:
            scan, predicted = _run_points(cfg, out, plan, levels, (stage, loadcells, rig), settings, resume,
                                          progress_stream, term)
        if scan is not None and scan.reason:
            kept = out if scan.moved is None else scan.moved.where
            if kept is not None and Path(os.path.realpath(kept)) == target:   # not a file moved out of our lock's name
                mark_interrupted(out, scan.reason)
            if scan.bug is not None:
                raise scan.bug
            hint = (" (or set [probe] on_force_limit = \"skip\" to flag such points and go on)" if scan.limited else "")
            if kept is None:
                raise RunFailed(f"scan stopped: {scan.reason}{_line_report(stage, loadcells)}")
            raise RunFailed(f"scan stopped: {scan.reason}. {len(scan.history)} of {len(plan)} points kept in {kept}; "
                            f"resume with: {resume_hint(cfg, kept)}{hint}{_line_report(stage, loadcells)}")
        done_map = _finish(out, cfg, len(plan), term)
        m, found = done_map.stiffness_map, done_map.detections
        if picture is not None and m is not None:
            from maps.plots import plot_heatmap
            truth = rig.phantom.to_dict()["inclusions"] if rig is not None and uses_sim(cfg) else None
            try:
                plot_heatmap(m, picture, inclusions=found, truth=truth, region=(*cfg.scan.x_mm, *cfg.scan.y_mm),
                             title=f"{out.name}: stiffness and detections")
            except (OSError, ValueError) as exc:   # the scan is done and stored: a picture is no reason to fail
                warnings.warn(f"{picture}: the map picture was not written ({getattr(exc, 'strerror', None) or exc}); "
                              f"draw it with: palpation show {shell_arg(out)}", stacklevel=1)
                picture = None
        else:
            picture = None
        _refuse_unusable(out, cfg)
    recoveries = {name: dict(dev.stats) for name, dev in (("stage", stage), ("load cells", loadcells))
                  if getattr(dev, "stats", None)}
    traffic = {name: dict(dev.traffic) for name, dev in (("stage", stage), ("load cells", loadcells))
               if getattr(dev, "traffic", None)}
    done, now = (len(scan.history), scan.measured_now) if scan is not None else (len(plan), 0)
    return ScanResult(out, done, len(plan), now, time.monotonic() - t0,
                      found if found is not None else [], Status.COMPLETE, picture,
                      None if predicted is None else predicted * len(plan), recoveries, traffic)


def _run_points(cfg, out, plan, levels, devices, settings, resume, progress_stream, term=None):
    """Connect, prepare the file and probe every pending point; the devices are closed
    however it ends. Returns the _Scan (its ``reason`` says why it stopped early) and
    the predicted seconds per point (None when it cannot be priced)."""
    stage, loadcells, rig = devices
    try:
        try:
            stage.connect()
            loadcells.connect()
        except HardwareError as exc:
            raise RunFailed(f"cannot start the scan, nothing was written: {exc}") from None
        prepare_file(cfg, out, plan, resume, rig, settings.depth_steps, (stage, loadcells))
        predicted = predicted_per_point(cfg, stage.motion)   # after the file: a scan refused is refused at once
        if isinstance(plan, SlidingPlan):
            from .slidejob import SlideScan
            scan = SlideScan(cfg, out, plan, levels, stage, loadcells, settings, term)
        else:
            scan = _Scan(cfg, out, plan, levels, stage, loadcells, settings, term)
        scan.run(progress_stream, predicted)
        return scan, predicted
    finally:
        for dev in (loadcells, stage):
            try:
                dev.close()
            except (HardwareError, OSError) as exc:   # a port that already failed: the first error stands
                log.info("closing %s after the run: %s", type(dev).__name__, exc)


def _finish(out: Path, cfg, n: int, term: "Received | None" = None):
    """The map phase of a finished scan: one rewrite with the maps, the detections and
    status "complete". Interrupted (Ctrl+C, SIGTERM) or failed, it leaves the file whole
    (no temporary file), marks why, and says how to build the map later."""
    try:
        try:
            if term is not None:
                term.check()
            return finish_map(out, cfg)
        except Exception:
            if term is not None and term.received:   # a SIGTERM that h5py wrapped in its own error
                raise Terminate() from None
            raise
    except (KeyboardInterrupt, Terminate) as exc:
        why = "interrupted by Ctrl+C" if isinstance(exc, KeyboardInterrupt) else "terminated (SIGTERM)"
        if stored_complete(out):   # the signal came after the map's rename: the scan is done, keep it so
            raise RunFailed(f"{why} after the map was stored: the scan is complete ({n} points and the map in "
                            f"{out})") from None
        mark_interrupted(out, f"{why} while building the map")
        raise RunFailed(f"{why} while building the map; all {n} points are kept in {out}; build the map with: "
                        f"palpation map {shell_arg(out)}") from None
    except OSError as exc:
        mark_interrupted(out, f"could not store the map ({exc.strerror or exc})")
        raise RunFailed(f"could not store the map in {out} ({exc.strerror or exc}); all {n} points are kept; "
                        f"build the map later with: palpation map {shell_arg(out)}") from None
    except Exception as exc:   # a bug in the map or the detector: the points are safe, say so
        mark_interrupted(out, f"internal error while building the map: {type(exc).__name__}: {exc}")
        raise


def _line_report(*devices) -> str:
    """What the serial lines needed, for a failure's message ("" when nothing)."""
    parts = [f"{name}: " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in sorted(dev.stats.items()))
             for name, dev in zip(("stage", "load cells"), devices) if getattr(dev, "stats", None)]
    return f" [serial lines: {'; '.join(parts)}]" if parts else ""


def _refuse_unusable(out: Path, cfg):
    """A finished scan with no usable point, or most points unusable, is a failed run."""
    s = scanfile.read_samples(out)
    n_done, n_use = int(s.done.sum()), int(s.usable.sum())
    if n_use == 0 or n_use < 0.5 * n_done:
        what = "no point is usable" if n_use == 0 else f"only {n_use} of {n_done} points are usable"
        raise RunFailed(f"scan finished but {what} ({out}): {_diagnose(s, cfg)}")



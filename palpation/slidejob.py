"""A sliding scan as a job: ``[scan] strategy = "sliding"`` run by ``palpation scan``.

The method (``palpation.sliding``) is driven here over a scan file as durable as a
discrete scan's: the file is created with one row per planned ramp (their places the
plan's ``candidate_points``) and the stream allocated; every ramp's readings and then its
row are written as it finishes (one fdatasync), so a kill -9 loses at most the ramps of
the line being slid, and ``--resume`` starts again at the first line not finished, with
the surface prediction rebuilt from the lines before it. Ctrl+C, SIGTERM and hardware
faults lift the probe, keep every finished ramp and leave the file resumable.
"""
from __future__ import annotations

import math
import re

import numpy as np

from maps import scanfile

from .factory import probe_psi, robot_params
from .jobs import Progress, Received, RecordingRun, hms
from .sliding import (NoSurface, SlidingPlan, SlidingSettings, SlipSensor, SurfaceFollower, flag_bits, slide,
                      slip_conditioning)


def settings_of(cfg, rate_hz: float | None = None) -> SlidingSettings:
    """The sliding settings a config gives ([scan] line_spacing_mm, speed_mm_s,
    modulation_mm, modulation_hz; [probe] depth_mm, max_force_n, contact_force_n,
    search_range_mm, approach_feed_mm_min; [scan] safe_z_mm as the lift between lines)."""
    s, p = cfg.scan, cfg.probe
    try:
        return SlidingSettings(line_spacing_mm=s.line_spacing_mm, speed_mm_s=s.speed_mm_s,
                               modulation_mm=s.modulation_mm, modulation_hz=s.modulation_hz, depth_mm=p.depth_mm,
                               rate_hz=SlidingSettings.rate_hz if rate_hz is None else rate_hz, lift_mm=s.safe_z_mm,
                               max_force_n=p.max_force_n, contact_force_n=p.contact_force_n,
                               search_range_mm=p.search_range_mm, approach_feed_mm_min=p.approach_feed_mm_min,
                               feed_mm_min=cfg.stage.feed_mm_min)
    except ValueError as exc:   # the settings' names as the config's keys
        names = re.compile(r"\b(" + "|".join(_KEYS) + r")\b")
        raise ValueError(names.sub(lambda m: _KEYS[m.group(1)], str(exc))) from None


#: SlidingSettings' fields as the config keys that set them
_KEYS = {"line_spacing_mm": "[scan] line_spacing_mm", "speed_mm_s": "[scan] speed_mm_s",
         "modulation_mm": "[scan] modulation_mm", "modulation_hz": "[scan] modulation_hz",
         "depth_mm": "[probe] depth_mm", "rate_hz": "1 / [stage] poll_s (the reading rate)",
         "lift_mm": "[scan] safe_z_mm"}


def reading_rate_hz(cfg) -> float | None:
    """The load cells' rate while sliding, Hz: the simulated rig's own (None), or on real
    devices one reading per stage status report, 1 / ``[stage] poll_s`` (at most the
    simulated rate: a ramp's stream keeps that many slots)."""
    if cfg.stage.driver == "sim":
        return None
    return min(SlidingSettings.rate_hz, 1.0 / cfg.stage.poll_s)


def make_sliding_plan(cfg) -> SlidingPlan:
    """The config's sliding plan, its lines along the stage axis whose slip the pose
    observes best (ValueError naming the keys when neither is observable)."""
    p = cfg.probe
    plan = SlidingPlan.for_pose(cfg.scan.x_mm, cfg.scan.y_mm, settings_of(cfg, reading_rate_hz(cfg)), probe_psi(cfg),
                                p.surface_normal, p.stage_x, robot_params(cfg).length_mm)
    if plan.ramps_per_line() < 1:
        s = plan.settings
        along = "xy"[plan.axis]
        raise ValueError(f"[scan] {along}_mm spans {plan.length_mm:g} mm along the sliding axis ({along.upper()}), less "
                         f"than one ramp ({s.speed_mm_s / (2 * s.modulation_hz):g} mm at speed_mm_s = "
                         f"{s.speed_mm_s:g} and modulation_hz = {s.modulation_hz:g}): widen it, slide slower or "
                         "modulate faster")
    return plan


def slip_conditioning_of(cfg) -> tuple[float, float]:
    """Eq (21)'s plane conditioning for slip along stage X and Y at the config's pose."""
    p = cfg.probe
    return slip_conditioning(probe_psi(cfg), p.surface_normal, p.stage_x, robot_params(cfg).length_mm)


def sensor_of(cfg) -> SlipSensor:
    p = cfg.probe
    return SlipSensor(probe_psi(cfg), robot_params(cfg), p.surface_normal, p.surface_tangent, p.stage_x)


class SlideScan(RecordingRun):
    """One run of a sliding scan over an open file (the interface of ``run._Scan``: after
    ``run``, ``reason`` says why it stopped early, ``history`` holds the finished rows)."""

    def __init__(self, cfg, out, plan: SlidingPlan, levels, stage, loadcells, settings=None,
                 term: Received | None = None):
        self.cfg, self.out, self.plan = cfg, out, plan
        self.stage, self.loadcells = stage, loadcells
        self.term = term or Received()
        self.history: dict[int, float] = {}
        self.measured_now = 0

    def _resume_point(self, rec):
        """(first line to slide, the follower rebuilt from the lines before it, the rig's
        clock at the last recorded reading)."""
        done = rec.done()
        per = self.plan.ramps_per_line()
        lines = len(self.plan.lines)
        finished = [all(done[i * per:(i + 1) * per]) for i in range(lines)]
        first = next((i for i, f in enumerate(finished) if not f), lines)
        if first == 0:
            return 0, None, 0.0
        prior = scanfile.read_samples(self.out)
        for i in np.nonzero(done[:first * per])[0]:
            self.history[int(i)] = float(prior.stiffness[i]) if prior.usable[i] else math.nan
        # the first line's surface search, which the follower falls back on: the Z the
        # first ramp followed (before any estimate the prediction is that surface)
        stream = scanfile.read_stream(self.out)
        z0 = float(stream["followed_z"][0]) if len(stream) and stream["ramp"][0] == 0 else self.cfg.scan.surface_z_mm
        rows = slice(0, first * per)
        line_of = np.repeat(np.arange(first), per)
        follow = SurfaceFollower.from_estimates(z0, line_of, prior.position[rows, self.plan.axis],
                                                prior.surface_z[rows], prior.usable[rows])
        clock = float(stream["t_s"].max()) if len(stream) else 0.0
        return first, follow, clock

    def _start(self, rec, progress_stream, predicted):
        first, follow, clock = self._resume_point(rec)
        self._from = (first, follow, clock)
        total = len(self.plan)
        bar = Progress(total, first * self.plan.ramps_per_line(), progress_stream, predicted)
        if predicted:
            left = total - first * self.plan.ramps_per_line()
            sim = " (of simulated stage time)" if self.cfg.stage.driver == "sim" else ""
            bar.say(f"Scanning by sliding {len(self.plan.lines) - first} of {len(self.plan.lines)} lines ({left} ramps) "
                    f"into {self.out}; predicted {hms(left * predicted)}{sim}")
        return bar

    def _work(self, rec, bar):
        try:
            self._slide(rec, bar, *self._from)
        except NoSurface as exc:   # a run that cannot start: the stage lifted, nothing lost
            self.reason = str(exc) + self.retract()

    def retract(self) -> str:
        """Stop and lift the probe clear of the sample; what went wrong, or ""."""
        try:
            self.stage.stop()
            z = float(self.stage.position()[2])
            s = self.plan.settings
            self.stage.move_to(z=z - s.modulation_mm - s.lift_mm, feed=s.feed_mm_min)
            return ""
        except Exception as exc:
            return f"; could not retract the probe ({exc}): raise Z by hand before touching the sample"

    def _slide(self, rec, bar, first, follow, clock):
        """Slide from line ``first``; rows and readings are timed on the rig's clock
        (simulated seconds on the simulated rig), continued from ``clock``, the last
        reading's time of the runs before, so a file's times say what the bench takes."""
        cfg, plan = self.cfg, self.plan
        m = plan.settings.readings_per_ramp
        sensor = sensor_of(cfg)

        def on_ramp(row, stream, est):
            x, y, k, k_std, z, z_std, flag, t_mid, line = est
            stream_rows = None
            vals = dict(tau_free=np.full(3, np.nan), tau_contact=np.full(3, np.nan), normal_force=math.nan)
            if stream is not None:
                rows = np.zeros(len(stream), scanfile.STREAM_DTYPE)
                for name in ("t_s", "position", "velocity", "tau", "tau_free", "followed_z", "noise_n", "line",
                             "ramp"):
                    rows[name] = getattr(stream, name)
                rows["t_s"] += clock
                stream_rows = (row * m, rows)
                deepest = int(np.argmax(stream.position[:, 2] - stream.followed_z))
                vals = dict(tau_free=stream.tau_free[0], tau_contact=stream.tau[deepest],
                            normal_force=float(sensor.normal_force(stream.tau[deepest:deepest + 1],
                                                                   stream.tau_free[0], plan.axis)[0]))
            bits = flag_bits(flag)
            rec.record(row, time=clock + t_mid, stiffness=k, flags=bits, surface_z=z,
                       position=np.array([x, y, z]), stiffness_std=k_std, surface_std=z_std, stream=stream_rows,
                       **vals)
            usable = scanfile.is_usable(bits | scanfile.MEASURED, k)
            self.history[row] = float(k) if usable else math.nan
            self.measured_now += 1
            bar.update(len(self.history), k)

        stop = cfg.probe.on_force_limit == "stop"
        res = slide(plan, self.stage, self.loadcells, sensor, surface_z_mm=cfg.scan.surface_z_mm, follow=follow,
                    first_line=first, on_ramp=on_ramp, check=self.term.check, stop_at_force_limit=stop)
        if res.pairing_s is not None:
            st, lc = res.pairing_s
            bar.say(f"pairing: each reading with the stage position at its own time; half round trips (median) "
                    f"{st * 1e3:.1f} ms of the stage's status queries, {lc * 1e3:.1f} ms of the load cells' "
                    f"readings: {(st + lc) * plan.settings.speed_mm_s * 1e3:.0f} um along the line at "
                    f"{plan.settings.speed_mm_s:g} mm/s")
        if res.stops and stop:
            self.reason = f"{res.stops[0]}; lifted"
            self.limited = True

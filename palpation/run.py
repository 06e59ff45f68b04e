"""The scan engine: executes a plan's per-point procedures on a stage and load cells,
and records every point durably.

The procedure of a point (``palpation.procedure``) is data: a generator of steps. The
``Executor`` is the only code that turns steps into device calls; ``run_scan`` walks the
plan, records each point's result and owns the failure handling: any exception, expected
or not, stops the stage (feed hold, reset), retracts the probe, marks the file
``interrupted: <reason>`` and leaves the scan resumable. ``price`` runs the same
procedures on a simulated rig to predict a plan's duration.
"""
from __future__ import annotations

import collections
import logging
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import maps
import maps.stiffness
from maps import scanfile
from maps.scanfile import Status
from stage.errors import HardwareError

from . import __version__
from . import config as config_mod
from .errors import BadInput, RunFailed
from .factory import (check_sensible, contact_prior, open_devices, pricing_devices, probe_psi, robot_params,
                       uses_sim)
from .adaptive import AdaptivePlan, auto_coarse_step
from .jobs import (Progress, Received, RecordingRun, Terminate, hms, rig_clock, shell_arg,
                   signals_as_exceptions, writing)
from .plan import GridPlan, Levels, Plan, check_limits
from .sliding import SlidingPlan
from .slidejob import slip_conditioning_of
from .procedure import PROCEDURES, Dwell, ForceSensor, Record, Move, MoveResult, PointContext, ProbeSettings, Read, \
    SurfacePredictor, WatchJudge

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


def make_plan(cfg) -> tuple[Plan, Levels]:
    """The scan's plan (a raster ``GridPlan`` or an ``AdaptivePlan`` over its lattice) and Z levels."""
    s, p = cfg.scan, cfg.probe
    if s.strategy == "sliding":
        from .slidejob import make_sliding_plan
        plan = make_sliding_plan(cfg)
    elif s.strategy == "adaptive":
        d = cfg.detect.min_diameter_mm
        shape = GridPlan(s.x_mm, s.y_mm, s.step_mm).shape
        plan = AdaptivePlan(s.x_mm, s.y_mm, s.step_mm, budget=s.budget, confidence=s.confidence,
                            coarse_step_mm=s.coarse_step_mm or auto_coarse_step(d, s.step_mm, shape),
                            level_sigma=cfg.detect.candidate_sigma)
        if plan.covering_radius_mm > max(d, s.step_mm):
            # a ball of the smallest diameter could sit with no probe within its diameter
            # the largest step whose covering radius stays within that diameter
            most = auto_coarse_step(2 * max(d, s.step_mm), s.step_mm, shape)
            raise ValueError(f"[scan] coarse_step_mm = {s.coarse_step_mm:g} leaves up to {plan.covering_radius_mm:g} mm "
                             f"between a point and its nearest probe, more than [detect] min_diameter_mm = {d:g}: a ball "
                             f"that size could be missed; use at most {most:g} mm (or 0: "
                             f"{auto_coarse_step(d, s.step_mm, shape):g} mm, from min_diameter_mm) or raise min_diameter_mm")
        if len(plan.coarse) < 9:
            raise ValueError(f"[scan] x_mm/y_mm: a coarse pass of {len(plan.coarse)} points (coarse step "
                             f"{plan.coarse_step_mm:g} mm) is too small a field for an adaptive scan; use strategy = \"raster\"")
    else:
        plan = GridPlan(s.x_mm, s.y_mm, s.step_mm, s.order)
    return plan, Levels(s.surface_z_mm, s.safe_z_mm, p.depth_mm,
                        p.search_range_mm if p.surface == "search" else 0.0)


def validate_job(cfg, stage_limits):
    """Everything that must hold before anything moves (the grid's and the map's size
    included, so that nothing fails after the scan); BadInput otherwise."""
    try:
        plan, levels = make_plan(cfg)
        s = cfg.scan
        maps.stiffness.map_shape(np.array(s.x_mm), np.array(s.y_mm), min(cfg.map.spacing_mm, s.step_mm), s.step_mm,
                                 layers=planned_layers(cfg))
    except ValueError as exc:
        raise BadInput(f"{cfg.source}: {exc}") from None
    st, lc = cfg.stage.driver, cfg.loadcells.driver
    if (st == "sim") != (lc == "sim"):
        raise BadInput(f"{cfg.source}: [stage] driver = '{st}' with [loadcells] driver = '{lc}': simulated load "
                       "cells can only read the simulated stage; set both to sim, or both to real devices")
    try:
        check_limits(plan, levels, stage_limits)
    except ValueError as exc:
        raise BadInput(f"{cfg.source}: {exc}") from None
    p = cfg.probe
    if p.surface == "search":
        # the ramp reads the load cells once a poll period: the depth must hold its steps
        readings = p.depth_mm / (p.approach_feed_mm_min / 60.0 * cfg.stage.poll_s)
        if readings < p.depth_steps:
            raise BadInput(f"{cfg.source}: [probe] depth_steps = {p.depth_steps} but the ramp takes about "
                           f"{int(readings)} readings over depth_mm = {p.depth_mm:g} mm at approach_feed_mm_min = "
                           f"{p.approach_feed_mm_min:g} ([stage] poll_s = {cfg.stage.poll_s:g} s): use at most "
                           f"{max(2, int(readings))} depth steps, a slower approach or a deeper indentation")
    check_sensible(cfg)
    return plan, levels


# -- executing steps ----------------------------------------------------------------------

class RiseAhead:
    """How much more the normal force will rise before the stage comes to rest ``reach`` mm
    further on, N: the least-squares slope of force over travel through the readings of
    the last ``window`` mm, times ``reach``; never negative. A window as long as the
    reach keeps the extrapolation's noise at about one reading's, whatever the speed.

    Travel is measured along the line from the first position fed toward ``target`` (a
    guarded move is straight): one scalar per reading, so a reading costs a few sums
    over the window, not a distance per reading held.
    """

    def __init__(self, target, window: float, reach: float):
        self.target = np.array([np.nan if v is None else float(v) for v in target])   # None: that axis stays
        self.window, self.reach = float(window), float(reach)
        self._origin = self._unit = None
        self._held: collections.deque = collections.deque()   # (travel mm, force N) over the window

    def __call__(self, pos, fn: float) -> float:
        pos = np.asarray(pos, float)
        if self._origin is None:
            d = np.where(np.isnan(self.target), pos, self.target) - pos
            n = float(np.sqrt(d @ d))
            self._origin, self._unit = pos, (d / n if n > 0 else np.zeros(3))
        s = float((pos - self._origin) @ self._unit)
        fn = float(fn)
        self._held.append((s, fn))
        while len(self._held) > 3 and s - self._held[0][0] > self.window:
            self._held.popleft()
        if len(self._held) < 3 or self.reach <= 0.0:
            return 0.0
        s0 = self._held[0][0]
        if s - s0 < 0.5 * self.window:   # too short a stretch (the move just began): noise, not a slope
            return 0.0
        # a few tens of readings: plain floats beat numpy's per-call cost here
        n = len(self._held)
        s_mean = sum(h[0] for h in self._held) / n
        f_mean = sum(h[1] for h in self._held) / n
        den = sum((h[0] - s_mean) ** 2 for h in self._held)
        if den <= 1e-12:
            return 0.0
        return max(0.0, sum((h[0] - s_mean) * (h[1] - f_mean) for h in self._held) / den) * self.reach


class Executor:
    """Executes a procedure's steps on a stage and load cells.

    A guarded ``Move`` reads one load-cell reading per position report and stops the
    stage when the watch says so: the force limit (or a saturated cell, which hides the
    force) first, then contact on ``consecutive`` readings above ``contact_n``.
    """

    def __init__(self, stage, loadcells, sensor: ForceSensor, clock=None):
        self.stage, self.loadcells, self.sensor = stage, loadcells, sensor
        self.travel_z = None     # the last travel height: where an emergency retract goes
        self.clock = clock       # with a clock: seconds spent per step kind, in ``spent``
        self.spent: dict[str, float] = {}

    def run(self, procedure):
        """Drive the generator ``procedure`` to its end; returns its value."""
        outcome = None
        while True:
            try:
                step = procedure.send(outcome)
            except StopIteration as done:
                return done.value
            if self.clock is None:
                outcome = self.do(step)
            else:
                t0 = self.clock()
                outcome = self.do(step)
                kind = step.kind if isinstance(step, Move) else type(step).__name__.lower()
                self.spent[kind] = self.spent.get(kind, 0.0) + self.clock() - t0

    def do(self, step):
        if isinstance(step, Move):
            if step.kind == "travel":
                self.travel_z = step.z
            if step.watch is None:
                return MoveResult(self.stage.move_to(step.x, step.y, step.z, step.feed))
            return self._guarded(step)
        if isinstance(step, Read):
            return self.loadcells.read(step.n)
        if isinstance(step, Dwell):
            self.stage.dwell(step.seconds)
            return None
        if isinstance(step, Record):
            return self._record(step.seconds)
        raise TypeError(f"unknown procedure step {step!r}")

    #: readings per request of a recorded hold: each chunk's readings are spaced evenly
    #: between the clock before and after it
    RECORD_CHUNK = 10

    def _record(self, seconds: float) -> np.ndarray:
        """Readings for ``seconds`` of the rig's clock, each with its time from the start:
        (m, 4) [t s, tau1, tau2, tau3 N]."""
        clock = (lambda: rig_clock(self.stage, self.loadcells))
        t0 = clock()
        rows, t = [], t0
        while True:   # at least one chunk, however short the hold
            r = np.asarray(self.loadcells.read(self.RECORD_CHUNK), float).reshape(-1, 3)
            t1 = clock()
            if not t1 > t:   # a hold that could never end
                raise RuntimeError("the rig's clock did not advance over a load-cell read: the hold cannot be timed")
            times = t + (t1 - t) * np.arange(1, len(r) + 1) / len(r)
            rows.append(np.column_stack([times - t0, r]))
            t = t1
            # a nanosecond short counts as done: a hold of whole chunks ends on the same
            # chunk whatever the clock's rounding (a resumed scan's clock starts elsewhere)
            if t - t0 >= seconds - 1e-9:
                break
        return np.vstack(rows)

    def _guarded(self, step: Move) -> MoveResult:
        w = step.watch
        lc, normal_force = self.loadcells, self.sensor.normal_force
        zs, taus = [], []
        out = MoveResult(position=None)
        # the stage comes to rest this far past where the monitor says stop (the controller's
        # prepared motion and its deceleration): the depth and the force limit are judged
        # at the rest position, so the probe stops at depth_mm, and under max_force_n
        reach = float(self.stage.reach_mm(step.x, step.y, step.z, step.feed))
        window = max(reach, 0.02)
        rise_ahead = RiseAhead((step.x, step.y, step.z), window, reach)
        judge = WatchJudge(w, reach)   # the watch's rules; the executor only reads and feeds it

        def monitor(pos):
            tau = lc.read(1)[0]
            fn = float(normal_force(tau, w.tau_free))
            out.last_force_n = fn
            if w.record:   # recorded while it comes to rest too
                zs.append(pos[2])
                taus.append(tau)
            stop = judge.feed(pos[2], fn, saturated=lc.saturated(tau), rise_n=rise_ahead(pos, fn))
            if judge.contact_now:
                out.contact = pos
            out.stopped = judge.stopped
            return stop

        res = self.stage.guarded_move(step.x, step.y, step.z, step.feed, monitor=monitor)
        out.position = res.position
        if w.record:
            out.trace = np.column_stack([np.array(zs, float), np.array(taus, float).reshape(-1, 3)])
        return out

    def retract(self):
        """After a fault: stop the stage, then raise the probe to the travel height.
        Returns what went wrong, or ""."""
        self.stage.stop()
        if self.travel_z is None:
            return ""
        try:
            self.stage.move_to(z=self.travel_z)
            return ""
        except Exception as exc:   # the stage may be the fault: say so, never hide the first error
            return f"; could not retract the probe ({exc}): raise Z by hand before touching the sample"


# -- pricing ------------------------------------------------------------------------------

@dataclass
class Pricing:
    """A plan's predicted cost: points, seconds in all and moving, stage path length."""

    points: int
    duration_s: float
    motion_s: float
    path_length_mm: float
    exact: bool           # every point was priced (else the first ``PRICE_POINTS`` and a mean)

    @property
    def per_point_s(self) -> float:
        return self.duration_s / max(self.points, 1)


#: a plan longer than this is priced on its first points and extrapolated
PRICE_POINTS = 200


def price(cfg, motion=None, *, points: int | None = None, path=None) -> Pricing:
    """Run the plan's procedures on a simulated rig (``factory.pricing_devices``) and add
    up the time with the stage's motion model ``motion`` (default: the config's stage's).

    ``path`` (k, 2) mm: the points in visiting order (default: a raster's points; an
    adaptive plan's coarse pass). The first ``PRICE_POINTS`` points (or ``points``) are
    executed; the rest of a longer path cost the mean probing time of those points plus
    their exact travel between points at travel height.
    """
    from .factory import make_stage
    plan, levels = make_plan(cfg)
    if motion is None:
        motion = make_stage(cfg, None).motion
    if isinstance(plan, SlidingPlan):   # priced whole, from its steps
        start = (cfg.scan.x_mm[0], cfg.scan.y_mm[0], levels.travel)
        total = plan.price(motion, surface_z_mm=cfg.scan.surface_z_mm, start=start)
        return Pricing(len(plan), total, total - len(plan.lines) * plan.settings.baseline_readings / plan.settings.rate_hz,
                       plan.path_length_mm(), True)
    if path is None:
        path = plan.grid.points[plan.coarse] if isinstance(plan, AdaptivePlan) else plan.points
    path = np.asarray(path, float).reshape(-1, 2)
    if motion is None:
        motion = make_stage(cfg, None).motion
    stage, loadcells = pricing_devices(cfg, motion)
    settings = ProbeSettings.from_config(cfg)
    ctx = _context(cfg, settings, loadcells, plan)
    ex = Executor(stage, loadcells, ctx.sensor, clock=lambda: stage.elapsed_s + loadcells.elapsed_s)
    stage.connect()
    loadcells.connect()
    n = len(path)
    m = min(n, PRICE_POINTS if points is None else int(points))
    procedure = PROCEDURES[settings.surface]
    ex.run(_steps(Move(z=levels.travel, feed=settings.feed_mm_min, kind="start")))
    for x, y in path[:m]:
        res = ex.run(procedure(float(x), float(y), ctx))
        ctx.predictor.add(float(x), float(y), res.surface_z)
    moving = sum(v for k, v in ex.spent.items() if k not in ("read", "dwell"))
    total = sum(ex.spent.values())
    length = stage.path_mm
    if m < n:
        travel = ex.spent.get("travel", 0.0)
        xy_prefix = float(np.sum(np.linalg.norm(np.diff(path[:m], axis=0), axis=1)))
        probe_s, probe_motion_s = (total - travel) / m, (moving - travel) / m
        probe_path = (length - xy_prefix) / m
        rest = path[m - 1:]
        z = np.full((len(rest) - 1, 1), levels.travel)
        starts, ends = np.hstack([rest[:-1], z]), np.hstack([rest[1:], z])
        t_rest = float(np.sum(motion.move_times(starts, ends, settings.feed_mm_min)))
        total += (n - m) * probe_s + t_rest
        moving += (n - m) * probe_motion_s + t_rest
        length += (n - m) * probe_path + float(np.sum(np.linalg.norm(ends - starts, axis=1)))
    return Pricing(n, total, moving, length, m == n)


def _steps(*steps):
    """A procedure of fixed steps."""
    for step in steps:
        yield step


def _context(cfg, settings: ProbeSettings, loadcells, plan: Plan) -> PointContext:
    sensor = ForceSensor(probe_psi(cfg), robot_params(cfg), contact_prior(cfg))
    return PointContext(settings, sensor, SurfacePredictor(cfg.scan.step_mm, settings, plan.surface_radius_steps),
                        loadcells.saturated)


# -- the scan -------------------------------------------------------------------------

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


def _check_resumable(cfg, out: Path, plan: GridPlan):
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


def _check_room(cfg, out: Path, plan: GridPlan, depth_steps: int, resume: bool):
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


def _prepare_file(cfg, out: Path, plan: GridPlan, resume: bool, rig, depth_steps: int, devices=(None, None)):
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


#: the /entry@source of a file imported from probing records (its points are scattered)
IMPORTED = "probing import"


def is_imported(meta: dict) -> bool:
    return meta.get("source") == IMPORTED


def build_results(samples: scanfile.Samples, cfg, *, scattered: bool = False):
    """The stiffness map, its detections and the surface height map of the samples (each
    None when there are too few usable points for it). ``scattered``: the points are not
    on a lattice (imported records), the maps are Gaussian-process posteriors
    (``maps.scattered``) in the surface's coordinates."""
    if scattered:
        return _scattered_results(samples, cfg)
    if samples.sliding:   # each ramp's estimate where it was taken
        u = samples.usable
        z = u & np.isfinite(samples.surface_z)
        x, y = samples.places
        return scattered_results((x[u], y[u], samples.stiffness[u]), (x[z], y[z], samples.surface_z[z]),
                                 cfg, {"strategy": "sliding", "estimates": int(u.sum())})
    if cfg.scan.strategy == "adaptive":
        return _adaptive_results(samples, cfg)
    u = samples.usable
    m = found = height = None
    # a map never coarser than its samples (a fine scan step refines the default spacing)
    spacing = min(cfg.map.spacing_mm, cfg.scan.step_mm)
    if u.sum() >= 4:
        smoothing = None if cfg.map.smoothing < 0 else cfg.map.smoothing
        m = maps.build_map(samples.x[u], samples.y[u], samples.stiffness[u], spacing_mm=spacing,
                           smoothing=smoothing, step_mm=cfg.scan.step_mm)
        modulus_layer(m, samples, u, cfg, step_mm=cfg.scan.step_mm)
        relaxation_layers(m, samples, u, step_mm=cfg.scan.step_mm)
        if min(m.stiffness.shape) == 1:     # a single row or column: a 1-D map, nothing to detect in
            m.metadata["detection"] = ("none: a one-row (or one-column) scan gives a profile; detection needs a "
                                       "field of at least 7 x 7 points")
        else:
            try:
                found = detect_on_signal(m, samples, cfg)
            except ValueError as exc:   # a scan too small, or too flat, to detect in: the map stands alone
                m.metadata["detection"] = f"none: {exc}"
        z = u & np.isfinite(samples.surface_z)
        if z.sum() >= 4:
            try:
                height = maps.build_map(samples.x[z], samples.y[z], samples.surface_z[z],
                                        spacing_mm=spacing, step_mm=cfg.scan.step_mm)
            except ValueError as exc:   # the stiffness map stands without its height map
                m.metadata["surface_note"] = f"no surface height map: {exc}"
    return m, found, height


def detect_on_signal(m, samples: scanfile.Samples, cfg, params=None, *, signal: str | None = None):
    """Detect on a lattice scan's map with its samples, on ``signal`` (default ``[detect]
    signal``): the stiffness, or the Hertz modulus (its layer, and the moduli of the
    usable points that have one)."""
    u = samples.usable
    signal = signal or cfg.detect.signal
    v = samples.modulus if signal == "modulus" else samples.stiffness
    ok = u & np.isfinite(v)
    return maps.detect_inclusions(m, params or cfg.detect_params(), samples=(samples.x[ok], samples.y[ok], v[ok]),
                                  signal=signal)


def modulus_layer(m, samples: scanfile.Samples, u, cfg, *, step_mm: float | None = None) -> None:
    """The Hertz modulus map on the stiffness map's grid, kPa, as ``m.metadata["modulus"]``
    (and a posterior's ``"modulus_std"``), from the points ``u`` that have one:
    ``mechanics_layer``'s rules; with a lattice's map (``step_mm`` given)
    ``"modulus_contact_mm"``, the tip's contact size at full indentation, sqrt(R D) mm
    (``maps.contact.contact_size_mm``), which carries the modulus bump table to this scan."""
    from maps.contact import contact_size_mm
    if m is None:
        return
    mechanics_layer(m, samples.x[u], samples.y[u], samples.modulus[u], name="modulus", what="a Hertz modulus",
                    step_mm=step_mm)
    if "modulus" in m.metadata and step_mm is not None:   # a lattice's map: what signal "modulus" detects on
        from .procedure import indentation_mm
        s = contact_size_mm(indentation_mm(samples, cfg.probe.depth_mm)[u], cfg.probe.tip_radius_mm)
        if np.isfinite(s):
            m.metadata["modulus_contact_mm"] = s


def relaxation_layers(m, samples: scanfile.Samples, u, *, step_mm: float | None = None) -> None:
    """The holds' relaxation time (s), relaxed-to-instant ratio and relaxed modulus (kPa)
    on the stiffness map's grid, where the scan held (``[probe] hold_s``)."""
    if m is None or not np.isfinite(samples.relax_time[u]).any() and not (samples.flags[u] & scanfile.RELAX_UNRESOLVED).any():
        return   # no hold: no layers, no notes
    for name, what in (("relax_time", "a resolved relaxation"), ("relaxed_ratio", "a relaxed ratio"),
                       ("relaxed_modulus", "a relaxed modulus")):
        mechanics_layer(m, samples.x[u], samples.y[u], getattr(samples, name)[u], name=name, what=what,
                        step_mm=step_mm, with_std=False)


def mechanics_layer(m, x, y, values, *, name: str, what: str, step_mm: float | None = None,
                    with_std: bool = True) -> None:
    """A per-point mechanical quantity (x, y mm; ``values`` NaN where a point has none)
    mapped on the stiffness map's grid as ``m.metadata[name]`` (and a posterior's
    ``name + "_std"`` when ``with_std``): built as the stiffness map was, a spline on a
    lattice (``step_mm``) or a Gaussian-process posterior (``step_mm`` None). Fewer than
    4 such points, or than half of the points: none, and ``name + "_note"`` says why."""
    from scipy.interpolate import RegularGridInterpolator

    from maps.scattered import build_scattered_map

    if m is None:
        return
    ok = np.isfinite(values)
    if ok.sum() < max(4, 0.5 * len(ok)):   # a sample that answers as a flat punch has a few moduli by chance
        m.metadata[f"{name}_note"] = (f"no {name} map: {int(ok.sum())} of {len(ok)} points have {what} (a map "
                                      f"needs 4 and half of them); see the samples' {name}")
        return
    x, y, v = np.asarray(x, float)[ok], np.asarray(y, float)[ok], np.asarray(values, float)[ok]
    try:
        if step_mm is None:
            e = build_scattered_map(x, y, v, spacing_mm=m.spacing_mm, grid=(m.x, m.y))
            m.metadata[name] = e.stiffness
            if with_std:
                m.metadata[f"{name}_std"] = e.metadata["std"]
            m.metadata.setdefault("fallbacks", []).extend(f"{name} layer: {s}" for s in e.metadata["fallbacks"])
            return
        e = maps.build_map(x, y, v, spacing_mm=m.spacing_mm, step_mm=step_mm)
    except ValueError as exc:   # too few, or too flat, to map: the samples keep their values
        m.metadata[f"{name}_note"] = f"no {name} map: {exc}"
        return
    if min(e.stiffness.shape) < 2:
        m.metadata[f"{name}_note"] = f"no {name} map: the points with {what} lie on one line"
        return
    m.metadata.setdefault("fallbacks", []).extend(f"{name} layer: {s}" for s in e.metadata["fallbacks"])
    if e.stiffness.shape == m.stiffness.shape and np.allclose(e.x, m.x) and np.allclose(e.y, m.y):
        m.metadata[name] = e.stiffness
        return
    # fewer points than the stiffness (some without a value): onto its grid
    X, Y = np.meshgrid(m.x, m.y)
    f = RegularGridInterpolator((e.y, e.x), e.stiffness, bounds_error=False, fill_value=np.nan)
    m.metadata[name] = f(np.column_stack([Y.ravel(), X.ravel()])).reshape(X.shape)


def _scattered_results(samples: scanfile.Samples, cfg):
    u = samples.usable
    z = samples.done & np.isfinite(samples.surface_z)
    m, found, height = scattered_results((samples.x[u], samples.y[u], samples.stiffness[u]),
                                         (samples.x[z], samples.y[z], samples.surface_z[z]), cfg)
    modulus_layer(m, samples, u, cfg)
    relaxation_layers(m, samples, u)
    return m, found, height


def scattered_results(stiffness, surface, cfg, metadata=None):
    """The maps of scattered points (an import's records, a sliding scan's estimates):
    the stiffness posterior and its detections from ``stiffness`` = (x, y, k) and the
    surface height's posterior from ``surface`` = (x, y, z), each None with fewer than 4
    points; mm and N/mm.

    The posterior varies on the points' scale: its grid is no finer than a tenth of their
    spacing (the map's cost grows with pixels x points), on a step that divides the 1 mm
    at which the detector reads it.
    """
    from maps.scattered import build_scattered_map, nearest_spacing

    x, y, k = (np.asarray(a, float) for a in stiffness)
    m = found = height = None
    h = nearest_spacing(np.column_stack([x, y])) if len(x) >= 2 else 1.0
    spacing = next((s for s in (0.1, 0.2, 0.25, 0.5, 1.0) if s >= min(max(cfg.map.spacing_mm, h / 10), 1.0)),
                   1.0)
    meta = {"coordinates": "surface", "spacing_requested_mm": float(cfg.map.spacing_mm)} if metadata is None else \
        {"spacing_requested_mm": float(cfg.map.spacing_mm), **metadata}
    if len(x) >= 4:
        m = build_scattered_map(x, y, k, spacing_mm=spacing, metadata=meta)
        try:   # found on the posterior map, the balls fitted to the points themselves
            found = maps.detect_inclusions(m, cfg.detect_params(), scattered=(x, y, k))
        except ValueError as exc:
            m.metadata["detection"] = f"none: {exc}"
    zx, zy, zz = (np.asarray(a, float) for a in surface)
    if len(zx) >= 4:
        height = build_scattered_map(zx, zy, zz, spacing_mm=spacing, std=False, metadata=meta)
    return m, found, height


def _adaptive_results(samples: scanfile.Samples, cfg):
    """An adaptive scan's maps: Gaussian-process posteriors on the raster's map grid (the
    stiffness's standard deviation beside it), detections found on the posterior map and
    fitted to the probes."""
    from maps.scattered import build_scattered_map
    from maps.stiffness import grid_axis

    s = cfg.scan
    spacing = min(cfg.map.spacing_mm, s.step_mm)
    grid = (grid_axis(s.x_mm[0], s.x_mm[1], spacing), grid_axis(s.y_mm[0], s.y_mm[1], spacing))
    meta = {"strategy": "adaptive", "probes": int(samples.done.sum()), "lattice_points": int(len(samples.x))}
    u = samples.usable
    m = found = height = None
    plan = make_plan(cfg)[0]
    silicone = plan.silicone(np.where(u, samples.stiffness, np.nan)[plan.coarse])
    if u.sum() >= 4 and silicone is not None:   # the plan's own model of the stiffness
        X = np.column_stack([samples.x[u], samples.y[u]])
        hyper = plan.hyperparameters(X, samples.stiffness[u], silicone[1])
        m = build_scattered_map(samples.x[u], samples.y[u], samples.stiffness[u], spacing_mm=spacing, grid=grid,
                                margin_mm=s.step_mm, hyper=hyper, metadata=meta)
        try:
            found = maps.detect_inclusions(m, cfg.detect_params(),
                                           scattered=(samples.x[u], samples.y[u], samples.stiffness[u]))
        except ValueError as exc:
            m.metadata["detection"] = f"none: {exc}"
        modulus_layer(m, samples, u, cfg)   # posteriors on its grid too
        relaxation_layers(m, samples, u)
    z = u & np.isfinite(samples.surface_z)
    if z.sum() >= 4:
        height = build_scattered_map(samples.x[z], samples.y[z], samples.surface_z[z], spacing_mm=spacing, grid=grid,
                                     margin_mm=s.step_mm, std=False, metadata=meta)
    return m, found, height


def finish_map(out: Path, cfg, *, status=Status.COMPLETE, end=True, stored_by="palpation scan"):
    """Build the map, the surface height map and the detections from the file's samples
    and store them with ``status`` in one atomic rewrite (``stored_by``: the command, kept
    with the detections). The caller holds the file's WriterLock."""
    scattered = is_imported(scanfile.read_meta(out))
    m, found, height = build_results(scanfile.read_samples(out), cfg, scattered=scattered)
    scanfile.store_results(out, status=status, end=end, stiffness_map=m, surface_map=height, detections=found,
                           stored_by=stored_by)
    return m, found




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
        self.ctx = _context(cfg, settings, loadcells, plan)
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


def planned_layers(cfg) -> int:
    """The layers a raster scan's map may carry beside the stiffness (``maps.stiffness.
    sample_layers``): the modulus and its standard deviation (a ramp may fit Hertz on any
    sample), and a hold's three relaxation maps."""
    return 2 + (3 if cfg.probe.hold_s > 0 else 0)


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
            meta, samples = _check_resumable(cfg, out, plan)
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
        _check_room(cfg, out, plan, settings.depth_steps, resume)
        t0 = time.monotonic()
        scan = predicted = None
        # only the map phase was left (an adaptive plan replays to its end): no device is touched
        if resume and plan.next_step(recorded_history(samples)) is None:
            _prepare_file(cfg, out, plan, resume, rig, settings.depth_steps)
        else:
            scan, predicted = _run_points(cfg, out, plan, levels, (stage, loadcells, rig), settings, resume,
                                          progress_stream, term)
        if scan is not None and scan.reason:
            kept = out if scan.moved is None else scan.moved.where
            if kept is not None and Path(os.path.realpath(kept)) == target:   # not a file moved out of our lock's name
                _mark_interrupted(out, scan.reason)
            if scan.bug is not None:
                raise scan.bug
            hint = (" (or set [probe] on_force_limit = \"skip\" to flag such points and go on)" if scan.limited else "")
            if kept is None:
                raise RunFailed(f"scan stopped: {scan.reason}{_line_report(stage, loadcells)}")
            raise RunFailed(f"scan stopped: {scan.reason}. {len(scan.history)} of {len(plan)} points kept in {kept}; "
                            f"resume with: {_resume_hint(cfg, kept)}{hint}{_line_report(stage, loadcells)}")
        m, found = _finish(out, cfg, len(plan), term)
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
        _prepare_file(cfg, out, plan, resume, rig, settings.depth_steps, (stage, loadcells))
        predicted = _prediction(cfg, stage.motion)   # after the file: a scan refused is refused at once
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
        if _stored_complete(out):   # the signal came after the map's rename: the scan is done, keep it so
            raise RunFailed(f"{why} after the map was stored: the scan is complete ({n} points and the map in "
                            f"{out})") from None
        _mark_interrupted(out, f"{why} while building the map")
        raise RunFailed(f"{why} while building the map; all {n} points are kept in {out}; build the map with: "
                        f"palpation map {shell_arg(out)}") from None
    except OSError as exc:
        _mark_interrupted(out, f"could not store the map ({exc.strerror or exc})")
        raise RunFailed(f"could not store the map in {out} ({exc.strerror or exc}); all {n} points are kept; "
                        f"build the map later with: palpation map {shell_arg(out)}") from None
    except Exception as exc:   # a bug in the map or the detector: the points are safe, say so
        _mark_interrupted(out, f"internal error while building the map: {type(exc).__name__}: {exc}")
        raise


def _line_report(*devices) -> str:
    """What the serial lines needed, for a failure's message ("" when nothing)."""
    parts = [f"{name}: " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in sorted(dev.stats.items()))
             for name, dev in zip(("stage", "load cells"), devices) if getattr(dev, "stats", None)]
    return f" [serial lines: {'; '.join(parts)}]" if parts else ""


def _resume_hint(cfg, out: Path) -> str:
    config = [] if cfg.source == "<defaults>" else [shell_arg(cfg.source)]
    return " ".join(["palpation", "scan", *config, "-o", shell_arg(out), "--resume"])


#: points the progress display's prediction executes (the dry run prices PRICE_POINTS):
#: the ETA it gives stands only until ten points of the run give a measured rate
PROGRESS_PRICE_POINTS = 20


def _prediction(cfg, motion) -> float | None:
    """Predicted seconds per point with the connected stage's motion model, from the
    plan's first PROGRESS_PRICE_POINTS points (a tenth of a second, not the dry run's
    seconds: it is paid at the start of every scan)."""
    try:
        return price(cfg, motion, points=PROGRESS_PRICE_POINTS).per_point_s
    except Exception:   # a prediction is a nicety; it never stops a scan
        return None


def _stored_complete(out: Path) -> bool:
    """The file's status on disk is "complete" (its map stored)."""
    try:
        return scanfile.read_meta(out)["status"] == Status.COMPLETE
    except (OSError, scanfile.ScanFileError):
        return False


def _mark_interrupted(out: Path, reason: str):
    """Best effort: the status says why the run ended (a full disk may refuse even that;
    the lock, released with the process, then tells readers the writer is gone)."""
    try:
        scanfile.set_status(out, Status.interrupted(reason), end=True)
    except (OSError, scanfile.ScanFileError):
        pass


def _refuse_unusable(out: Path, cfg):
    """A finished scan with no usable point, or most points unusable, is a failed run."""
    s = scanfile.read_samples(out)
    n_done, n_use = int(s.done.sum()), int(s.usable.sum())
    if n_use == 0 or n_use < 0.5 * n_done:
        what = "no point is usable" if n_use == 0 else f"only {n_use} of {n_done} points are usable"
        raise RunFailed(f"scan finished but {what} ({out}): {_diagnose(s, cfg)}")


def dry_run(cfg):
    """Plan, check and price; return a summary dict. Nothing connects or moves."""
    from .factory import make_stage
    stage = make_stage(cfg, None)
    plan, levels = validate_job(cfg, stage.limits)
    if isinstance(plan, SlidingPlan):
        pr = price(cfg, stage.motion)
        s = plan.settings
        return {"strategy": "sliding", "points": len(plan), "lines": len(plan.lines), "axis": "XY"[plan.axis],
                "line_spacing_mm": plan.lines[1].across_mm - plan.lines[0].across_mm if len(plan.lines) > 1 else 0.0,
                "ramps_per_line": plan.ramps_per_line(), "readings": plan.readings, "speed_mm_s": s.speed_mm_s,
                "modulation_mm": s.modulation_mm, "modulation_hz": s.modulation_hz, "depth_mm": s.depth_mm,
                "peak_z_acceleration": s.peak_z_acceleration(), "z_accel_limit": stage.motion.accel_mm_s2[2],
                "conditioning": slip_conditioning_of(cfg)[plan.axis], "path_length_mm": pr.path_length_mm,
                "predicted_duration_s": pr.duration_s, "motion_s": pr.motion_s, "limits": stage.limits.as_list(),
                "z_travel_mm": levels.travel, "exact": True, "surface": cfg.probe.surface}
    try:
        pr = price(cfg, stage.motion)
    except HardwareError as exc:   # a target the checks before could not foresee
        raise BadInput(f"{cfg.source}: the plan cannot run: {exc}") from None
    out = {"points": pr.points, "grid": f"{plan.shape[1]} x {plan.shape[0]}", "path_length_mm": pr.path_length_mm,
           "predicted_duration_s": pr.duration_s, "motion_s": pr.motion_s, "limits": stage.limits.as_list(),
           "z_travel_mm": levels.travel, "z_indent_mm": levels.indent, "exact": pr.exact,
           "priced": min(pr.points, PRICE_POINTS),
           "surface": cfg.probe.surface, "z_search_mm": levels.deepest, "strategy": cfg.scan.strategy}
    if isinstance(plan, AdaptivePlan):
        # bounds: the coarse pass alone (all classified after it), or every probe the
        # budget allows, each after a stage crossing of the whole field
        lo, hi = plan.probe_bounds(0)
        t_lo, t_hi = adaptive_duration_bounds(cfg, plan, stage.motion, levels, pr.per_point_s, lo, hi)
        out.update(lattice=len(plan), coarse_step_mm=plan.coarse_step_mm, min_probes=lo, max_probes=hi,
                   min_duration_s=t_lo, max_duration_s=t_hi)
    return out


def adaptive_duration_bounds(cfg, plan, motion, levels, per_point_s: float, lo: int, hi: int) -> tuple[float, float]:
    """The seconds an adaptive scan of ``lo`` to ``hi`` more probes takes, at
    ``per_point_s`` a probe: at least the ``lo`` still owed to its coarse pass, at most
    every probe the bound allows with a stage crossing of the whole field before each
    one past the coarse pass. The dry run and the run state these same bounds."""
    (x0, x1), (y0, y1) = cfg.scan.x_mm, cfg.scan.y_mm
    z = levels.travel
    cross = float(motion.move_times(np.array([[x0, y0, z]]), np.array([[x1, y1, z]]), cfg.stage.feed_mm_min)[0])
    return lo * per_point_s, lo * per_point_s + (hi - lo) * (per_point_s + cross)

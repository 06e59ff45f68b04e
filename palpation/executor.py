"""The executor: the only code that turns a procedure's steps into device calls.

A point's procedure (``palpation.procedure``) is a generator of steps; ``Executor.run``
drives it, doing each step on the stage and load cells: plain moves, guarded moves
(one load-cell reading per position report, judged by ``procedure.WatchJudge``), reads,
dwells and recorded holds. The scan engine (``palpation.run``) and the pricing
(``palpation.pricing``, on a simulated rig) execute the same steps through it.
"""
from __future__ import annotations

import collections

import numpy as np

from .factory import contact_prior, probe_psi, robot_params
from .jobs import rig_clock
from .plan import Plan
from .procedure import (Dwell, ForceSensor, Move, MoveResult, PointContext, ProbeSettings, Read, Record,
                        SurfacePredictor, WatchJudge)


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


def fixed_steps(*steps):
    """A procedure of fixed steps."""
    for step in steps:
        yield step


def point_context(cfg, settings: ProbeSettings, loadcells, plan: Plan) -> PointContext:
    sensor = ForceSensor(probe_psi(cfg), robot_params(cfg), contact_prior(cfg))
    return PointContext(settings, sensor, SurfacePredictor(cfg.scan.step_mm, settings, plan.surface_radius_steps),
                        loadcells.saturated)

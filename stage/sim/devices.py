"""Simulated stage and load cells: the same constructors and methods as ``GrblStage``
and ``Lc3LoadCells``. Simulation-only knobs are the keyword arguments named ``sim_*``.

Both keep a simulated clock (``elapsed_s``): the stage's moves and dwells by its motion
model, the load cells' readings at their sample rate, except readings taken while the
stage moves (a guarded move's monitor), which overlap the motion. ``sim_time_scale``
paces the same clock against the wall clock.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..base import DEFAULT_LIMITS, GuardedMoveResult, Limits, LoadCells, PathResult, Stage
from ..errors import LoadCellError, StageAlarm, StageDisconnected, StageTimeout
from ..motion import MotionModel


class SimStage(Stage):
    """A simulated GRBL stage.

    Parameters (shared with GrblStage)
    ----------------------------------
    port, baudrate : ignored (kept so a config switches driver without other changes).
    limits_mm : soft limits [[x0, x1], [y0, y1], [z0, z1]].
    feed_mm_min : default feed.
    home : "unlock" or "home", how connect() leaves the alarm state.
    timeout_s, tolerance_mm : as GrblStage.
    motion : MotionModel used for pacing and plan durations.
    poll_s : how often a guarded move reports its position to the monitor, s (on the
        bench: one GRBL status report and one LC3 reading, about 10 ms at 115200 baud).
    retries, status_wait_s : ignored (the serial line's; nothing to lose).

    Simulation only
    ---------------
    sim_rig : the SimRig whose position this stage drives (None: a bare stage).
    sim_time_scale : 0 = no sleeping; 1 = real time against the motion model.
    sim_faults : {"alarm_after_moves": N, "disconnect_after_moves": N,
                  "timeout_after_moves": N}: the fault is raised on move N+1.
    """

    def __init__(self, port="sim", baudrate=115200, *, limits_mm=DEFAULT_LIMITS, feed_mm_min=600.0,
                 home="unlock", timeout_s=5.0, tolerance_mm=0.01, motion: MotionModel | None = None, poll_s=0.01,
                 retries=3, status_wait_s=0.03, prepared_s=0.0, lookahead_s=0.05, sim_rig=None, sim_time_scale=0.0,
                 sim_faults=None):
        # prepared_s: motion run on after a stop before the deceleration, s (GRBL's segment
        # buffer; 0 here: the simulated controller prepares none); lookahead_s is the real
        # driver's jog queue, which the simulation has no need of
        self.prepared_s, self.lookahead_s = float(prepared_s), float(lookahead_s)
        self.port, self.baudrate = port, baudrate
        self.limits = limits_mm if isinstance(limits_mm, Limits) else Limits.from_list(limits_mm)
        self.feed_mm_min = float(feed_mm_min)
        self.home_mode = home
        self.timeout_s, self.tolerance_mm = timeout_s, tolerance_mm
        self.motion = motion or MotionModel()
        self.rig = sim_rig
        self.time_scale = float(sim_time_scale)
        self.faults = dict(sim_faults or {})
        self.poll_s = float(poll_s)
        self.moves = 0
        self.elapsed_s = 0.0   # simulated time spent moving and dwelling
        self.path_mm = 0.0     # distance travelled
        self._pos = np.zeros(3) if sim_rig is None else np.asarray(sim_rig.position, float).copy()
        self._connected = False
        self.stopped = False
        self.version = None    # as GrblStage: the firmware version, known once connected
        self.left_alarm = None  # as GrblStage; the simulated controller never starts in alarm

    def connect(self) -> str:
        self._connected = True
        self.stopped = False
        self.version = "1.1h (simulated)"
        return "Grbl 1.1h ['$' for help] (simulated)"

    def close(self) -> None:
        self._connected = False

    def _require(self):
        if not self._connected:
            raise StageDisconnected("simulated stage is not connected")

    def home(self) -> None:
        self.move_to(0.0, 0.0, 0.0)

    def _sleep(self, seconds):
        self.elapsed_s += seconds
        if self.rig is not None:   # the rig's clock, which a viscoelastic phantom relaxes on
            self.rig.time_s += seconds
        if self.time_scale > 0 and seconds > 0:
            time.sleep(seconds * self.time_scale)

    def dwell(self, seconds: float) -> None:
        """Wait ``seconds`` (scaled by sim_time_scale)."""
        self._sleep(float(seconds))

    def _begin_move(self, x, y, z) -> np.ndarray:
        """Checks and injected faults of one move; returns the target."""
        self._require()
        self.limits.check(x, y, z)
        n = self.moves
        f = self.faults
        if "disconnect_after_moves" in f and n >= f["disconnect_after_moves"]:
            self._connected = False
            raise StageDisconnected(f"simulated disconnect on move {n + 1} (sim_faults)")
        if "timeout_after_moves" in f and n >= f["timeout_after_moves"]:
            raise StageTimeout(f"simulated timeout on move {n + 1}: no 'ok' in {self.timeout_s:g} s (sim_faults)")
        if "alarm_after_moves" in f and n >= f["alarm_after_moves"]:
            raise StageAlarm(1, f"simulated on move {n + 1} (sim_faults)")
        target = self._pos.copy()
        for i, v in enumerate((x, y, z)):
            if v is not None:
                target[i] = float(v)
        self.moves += 1
        return target

    def _arrive(self, p):
        self.path_mm += float(np.linalg.norm(p - self._pos))
        self._pos = p
        if self.rig is not None:
            self.rig.moved(p)

    def move_to(self, x=None, y=None, z=None, feed=None) -> np.ndarray:
        target = self._begin_move(x, y, z)
        self._sleep(self.motion.move_time(self._pos, target, feed or self.feed_mm_min))
        self._arrive(target)
        return target.copy()

    def guarded_move(self, x=None, y=None, z=None, feed=None, *, monitor) -> GuardedMoveResult:
        """Move in increments of one monitor period at the move's cruise speed, calling
        ``monitor`` after each; once it says stop, the stage decelerates over v^2 / 2a
        (or reaches the target first), as a cancelled GRBL jog does."""
        target = self._begin_move(x, y, z)
        feed = feed or self.feed_mm_min
        start = self._pos.copy()
        d = float(np.linalg.norm(target - start))
        stopped = False
        end = target
        if d > 0:
            v, a = self.motion.cruise(start, target, feed)
            step = v * self.poll_s
            n = max(1, math.ceil(d / step))
            s = np.minimum(d, step * np.arange(1, n + 1))
            path = start + (target - start) * (s / d)[:, None]
            rig = self.rig
            t_start = rig.time_s if rig is not None else 0.0
            at = t_start + s / v          # when the stage passes each (a viscoelastic phantom's force depends on it)
            # the readings along the path, computed at once (bit for bit the ones read one by one)
            ahead = (rig.path_readings(path, moving_from=start, times=at)
                     if rig is not None and rig.external_wrench is None else None)
            if rig is not None:
                rig.in_motion = True
            try:
                for i in range(n):
                    self._pos = path[i]
                    if rig is not None:
                        rig.time_s = float(at[i])
                        rig.moved(path[i], None if ahead is None else ahead[i])
                    if monitor(path[i].copy()):
                        stopped = True
                        s_end = min(d, s[i] + v * self.prepared_s + v * v / (2 * a))
                        end = start + (target - start) * (s_end / d)
                        break
            finally:
                if rig is not None:
                    rig.in_motion = False
                    rig.time_s = t_start   # the whole move's time is added once, below
        self._sleep(self.motion.move_time(start, end, feed))
        self.path_mm += float(np.linalg.norm(end - start))
        self._pos = start
        self._arrive(end)
        self.path_mm -= float(np.linalg.norm(end - start))
        return GuardedMoveResult(end.copy(), stopped)

    def follow_path(self, batches, *, monitor, ahead_s: float = 0.25) -> PathResult:
        """As ``GrblStage.follow_path``: the path's straight segments run at their feeds on
        the simulated clock, a position report every ``poll_s`` to ``monitor(t_s,
        position, 0.0)`` (the simulated line times it exactly); True stops the path after
        the deceleration v^2 / 2a along the segment under way. ``ahead_s`` is the real
        driver's queue, which the simulation has no need of. The rig sees each position
        at rest (no tip friction: the sliding engine simulates that itself, with
        ``sim_slide`` and ``SimLoadCells.sim_stream``)."""
        self._require()
        track_t, track_p = [], []
        here = self._pos.copy()
        end = here
        stopped = False
        for points, feed in batches:
            points = np.asarray(points, float).reshape(-1, 3)
            feeds = np.broadcast_to(np.asarray(feed, float), (len(points),))
            for p, f in zip(points, feeds):
                self.limits.check(*p)
                end = p
                d = float(np.linalg.norm(p - here))
                v = float(f) / 60.0
                n = max(1, math.ceil(d / max(v * self.poll_s, 1e-9)))
                for i in range(1, n + 1):
                    q = here + (p - here) * (i / n)
                    self._sleep(d / n / v if v > 0 else 0.0)
                    self._arrive(q)
                    track_t.append(self.elapsed_s)
                    track_p.append(q.copy())
                    if monitor(self.elapsed_s, q.copy(), 0.0):
                        u = (p - here) / d if d > 0 else np.zeros(3)
                        a = float(np.min(self.motion.accel_mm_s2))
                        self._arrive(q + u * min(v * v / (2 * a), float(np.linalg.norm(p - q))))
                        return PathResult(self._pos.copy(), True, np.array(track_t), np.array(track_p), end)
                here = p
        return PathResult(self._pos.copy(), stopped, np.array(track_t), np.array(track_p).reshape(-1, 3), end)

    def sim_slide(self, positions, duration_s: float) -> None:
        """Simulation only: the stage has followed ``positions`` (m, 3) mm, a streamed
        path, over ``duration_s``; it stands at the last (the sliding engine's motion,
        which the real drivers stream as G1 blocks)."""
        p = np.asarray(positions, float).reshape(-1, 3)
        if len(p) == 0:
            return
        self.limits.check(*p[0])
        self._begin_move(*p[-1])   # the limits, and the injected faults, of one streamed move
        self.path_mm += float(np.linalg.norm(np.diff(np.vstack([self._pos, p]), axis=0), axis=1).sum())
        self._sleep(float(duration_s))
        self._pos = p[-1].copy()
        if self.rig is not None:
            self.rig.moved(self._pos)

    def reach_mm(self, x=None, y=None, z=None, feed=None) -> float:
        """How far past a stop the stage runs: ``prepared_s`` of travel, then the
        deceleration v^2 / 2a (``Stage.reach_mm``)."""
        return self._reach_from(self.position(), x, y, z, feed, self.prepared_s)

    def describe_settings(self) -> list[str]:
        """The simulated controller's motion settings, as ``GrblStage`` prints a real one's
        ($110-$112 max rates, $120-$122 accelerations: the motion model)."""
        from ..grbl import SETTING_NAMES
        m = self.motion
        vals = {110 + i: m.max_rate_mm_min[i] for i in range(3)} | {120 + i: m.accel_mm_s2[i] for i in range(3)}
        return [f"${k} = {v:g} ({SETTING_NAMES[k]}; simulated)" for k, v in vals.items()]

    def position(self) -> np.ndarray:
        self._require()
        return self._pos.copy()

    def stop(self) -> None:
        self.stopped = True


class SimLoadCells(LoadCells):
    """Simulated LC3 load cells reading the SimRig.

    Parameters (shared with Lc3LoadCells): port, baudrate, timeout_s, gains, range_n
    (full scale; None: the simulated chain's, from the rig's LoadCellModel), retries and
    reply_wait_s (ignored: the simulated line loses nothing).

    Simulation only
    ---------------
    sim_rig : the SimRig to read.
    sim_sample_rate_hz : readings per second (pacing with sim_time_scale).
    sim_time_scale : as SimStage.
    sim_fail_after_reads : raise LoadCellError on the read call after this many.
    """

    def __init__(self, port="sim", baudrate=115200, *, timeout_s=1.0, gains=(1.0, 1.0, 1.0), range_n=None, retries=3,
                 reply_wait_s=0.05, sim_rig=None, sim_sample_rate_hz=200.0, sim_time_scale=0.0, sim_fail_after_reads=None):
        if sim_rig is None:
            raise ValueError("SimLoadCells needs sim_rig")
        self.port, self.baudrate, self.timeout_s = port, baudrate, timeout_s
        self.gains = np.asarray(gains, float)
        self.rig = sim_rig
        self.range_n = float(sim_rig.loadcells.range_n if range_n is None else range_n)
        self.rate = float(sim_sample_rate_hz)
        self.time_scale = float(sim_time_scale)
        self.fail_after = sim_fail_after_reads
        self.calls = 0
        self.elapsed_s = 0.0   # simulated time spent reading with the stage at rest
        self._connected = False
        self.firmware = None   # as Lc3LoadCells: the ID reply's firmware, known once connected

    def connect(self) -> str:
        self._connected = True
        line = self.identify()
        self.firmware = line[4:]
        return line

    def close(self) -> None:
        self._connected = False

    def identify(self) -> str:
        return "LC3 sim-1.0"

    def read(self, n: int = 1) -> np.ndarray:
        if not self._connected:
            raise LoadCellError("simulated load cells are not connected")
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise LoadCellError(f"simulated load-cell timeout on read {self.calls + 1}: no reply to 'READ'")
        self.calls += 1
        if not getattr(self.rig, "in_motion", False):
            dt = n / self.rate
            self.elapsed_s += dt
            if self.time_scale > 0:
                time.sleep(dt * self.time_scale)
            return self.rig.read(int(n), period_s=1.0 / self.rate) * self.gains
        return self.rig.read(int(n)) * self.gains

    def sim_stream(self, positions, velocities, key: int, first: int = 0) -> np.ndarray:
        """Simulation only: the readings (m, 3) N streamed while the stage slides through
        ``positions`` (m, 3) mm at ``velocities`` (m, 3) mm/s, one per sample period
        (``SimRig.stream_readings``; the stream's time is the stage's)."""
        if not self._connected:
            raise LoadCellError("simulated load cells are not connected")
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise LoadCellError(f"simulated load-cell timeout on read {self.calls + 1}: no reply to 'READ'")
        self.calls += 1
        return self.rig.stream_readings(positions, velocities, key, first) * self.gains

    def tare(self) -> None:
        self.rig.tare_offset_n = self.rig.tare_offset_n + self.rig.read(16).mean(axis=0)

    # -- simulation only -------------------------------------------------------------------
    def sim_hang_weight(self, channel: int, newtons: float) -> None:
        """The simulated operator hangs a weight of ``newtons`` on actuator ``channel``
        (0-2), alone (``calibrate loadcells``); newtons = 0 takes it off."""
        load = np.zeros(3)
        load[int(channel)] = float(newtons)
        self.rig.extra_load_n = load
        self.rig.moved(self.rig.position)   # a new load: a new friction draw

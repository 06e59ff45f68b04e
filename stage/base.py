"""The Stage and LoadCells interfaces that the scan engine drives.

Both are context managers: ``with stage: ...`` connects and always closes. The stage
frame is the sample's: X/Y across the surface, Z along its normal, into the probe when
Z increases. Units: mm, mm/min for feeds, N for forces, s for time.
"""
from __future__ import annotations

import abc
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from estimator import well_scaled

from .errors import LimitError
from .motion import MotionModel

#: Soft limits of a stage whose config gives none, mm: [[x0, x1], [y0, y1], [z0, z1]].
DEFAULT_LIMITS = ((-5.0, 100.0), (-5.0, 100.0), (-20.0, 30.0))
#: how many of the latest exchanges' round trips a driver keeps (``round_trips_s``)
ROUND_TRIPS_KEPT = 4096
#: newtons per gram of weight (standard gravity): the paper states forces in grams
N_PER_GRAM = 9.80665e-3


def stage_axes_in_bds(normal, stage_x) -> np.ndarray:
    """The stage's axes in the robot's base-disk frame (BDS): rows X, Y, Z (3, 3).

    Stage +Z carries the sample toward the probe, along the tissue's outward normal n;
    stage +X is ``stage_x`` made perpendicular to n; +Y = n x X completes a right-handed
    frame. A stage velocity v (mm/s) is ``v @ stage_axes_in_bds(...)`` in BDS.
    """
    n = np.asarray(normal, float)
    if not (n.shape == (3,) and np.all(np.isfinite(n)) and np.any(n != 0)):
        raise ValueError(f"normal must be a finite non-zero 3-vector, got {np.asarray(normal).tolist()}")
    n = well_scaled(n)   # 1e-320 or 1e308 components: a norm that neither vanishes nor overflows
    n = n / np.linalg.norm(n)
    x = np.asarray(stage_x, float)
    if x.shape != (3,) or not np.all(np.isfinite(x)):
        raise ValueError(f"stage_x must be a finite 3-vector, got {np.asarray(stage_x).tolist()}")
    if np.any(x != 0):
        x = well_scaled(x)
    x = x - (x @ n) * n
    if not np.linalg.norm(x) > 1e-6:
        raise ValueError(f"stage_x {np.asarray(stage_x).tolist()} is parallel to the normal {n.tolist()}: "
                         "stage +Z is along the normal, give stage +X in the surface plane")
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(n, x), n])


@dataclass(frozen=True)
class Limits:
    """Soft limits, mm: ((x_min, x_max), (y_min, y_max), (z_min, z_max))."""

    x: tuple[float, float]
    y: tuple[float, float]
    z: tuple[float, float]

    @classmethod
    def from_list(cls, rows) -> "Limits":
        rows = [tuple(float(v) for v in r) for r in rows]
        if len(rows) != 3 or any(len(r) != 2 or not r[0] < r[1] for r in rows):
            raise ValueError(f"limits_mm must be [[x0, x1], [y0, y1], [z0, z1]] with x0 < x1 etc., got {rows}")
        return cls(*rows)

    def check(self, x=None, y=None, z=None):
        """Raise LimitError naming the axis if a target lies outside."""
        for axis, v, (lo, hi) in (("X", x, self.x), ("Y", y, self.y), ("Z", z, self.z)):
            if v is None:
                continue
            if not np.isfinite(v):
                raise LimitError(f"target {axis}={v} is not a finite number")
            if not (lo - 1e-9 <= v <= hi + 1e-9):
                raise LimitError(f"target {axis}={v:.3f} mm is outside the soft limits [{lo:g}, {hi:g}] mm")

    def as_list(self):
        return [list(self.x), list(self.y), list(self.z)]


@dataclass(frozen=True)
class GuardedMoveResult:
    """Where a guarded move ended: ``position`` [x, y, z] mm; ``stopped`` is True when the
    monitor stopped it before the target."""

    position: np.ndarray
    stopped: bool


@dataclass(frozen=True)
class PathResult:
    """Where a streamed path (``Stage.follow_path``) ended.

    position : where the stage came to rest [x, y, z], mm.
    stopped : True when the monitor stopped it before the path's end.
    track_t, track_position : every status report while it ran: its time (s, the
        driver's clock) (k,) and the stage position (k, 3) mm, the run-on after a stop
        included.
    end : the last point of the path that was sent, mm.
    """

    position: np.ndarray
    stopped: bool
    track_t: np.ndarray
    track_position: np.ndarray
    end: np.ndarray


#: A guarded move's monitor: called with the stage position [x, y, z] (mm) as often as
#: the stage can report it while moving; returns True to stop the move at once.
Monitor = Callable[[np.ndarray], bool]


class Device(abc.ABC):
    """A connectable device; ``with device:`` connects and always closes."""

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    @abc.abstractmethod
    def connect(self) -> str:
        """Open the port, bring the device to a ready state; return its banner/identity."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the port (idempotent)."""


class Stage(Device):
    """An XYZ stage. ``move_to`` returns only once the stage has arrived.

    ``motion`` is the stage's motion model (rates, accelerations): the controller's own
    settings once connected, where the controller reports them.
    """

    limits: Limits
    motion: MotionModel

    @abc.abstractmethod
    def home(self) -> None:
        """Run the homing cycle (or the configured home move)."""

    @abc.abstractmethod
    def move_to(self, x=None, y=None, z=None, feed=None) -> np.ndarray:
        """Move to the target (mm; None keeps an axis) at ``feed`` mm/min; return the arrived position."""

    @abc.abstractmethod
    def guarded_move(self, x=None, y=None, z=None, feed=None, *, monitor: Monitor) -> GuardedMoveResult:
        """Move toward the target calling ``monitor(position)`` while moving; stop as soon
        as it returns True (GRBL: a jog and its real-time cancel). The stage comes to rest
        up to ``reach_mm`` further on; a driver may go on calling the monitor until it does
        (its answer then no longer matters). Returns where the stage came to rest and
        whether the monitor stopped it."""

    def follow_path(self, batches, *, monitor, ahead_s: float = 0.25) -> PathResult:
        """Stream a path of straight segments (``batches``: an iterable of ``(points (k, 3)
        mm, feed mm/min)``, pulled as the stage needs them) and give every position report
        to ``monitor(t_s, position, uncertainty_s)``; True stops the path. A driver that cannot stream
        says so here; the simulated rig slides through its own model instead."""
        raise NotImplementedError(f"{type(self).__name__} cannot stream a path (follow_path): "
                                  "a sliding scan needs a GRBL stage or the simulated rig")

    def reach_mm(self, x=None, y=None, z=None, feed=None) -> float:
        """How far past the position a guarded move's monitor was given (toward the target
        ``x, y, z`` at ``feed``) the stage comes to rest once the monitor returns True, mm.
        Here: the deceleration from the move's cruise speed, v^2 / 2a; a controller that
        runs prepared motion first (GRBL) adds it. The scan engine stops that much early."""
        return self._reach_from(self.position(), x, y, z, feed)

    def _reach_from(self, start, x, y, z, feed, run_on_s: float = 0.0) -> float:
        """v * run_on_s + v^2 / 2a of the move from ``start`` toward ``x, y, z`` (None keeps
        an axis) at ``feed``, mm; 0 when it goes nowhere."""
        start = np.asarray(start, float)
        target = start.copy()
        for i, v in enumerate((x, y, z)):
            if v is not None:
                target[i] = float(v)
        if not np.any(target != start):
            return 0.0
        v, a = self.motion.cruise(start, target, feed or getattr(self, "feed_mm_min", 600.0))
        return v * run_on_s + v * v / (2.0 * a)

    @abc.abstractmethod
    def position(self) -> np.ndarray:
        """Current position [x, y, z], mm."""

    @abc.abstractmethod
    def dwell(self, seconds: float) -> None:
        """Wait ``seconds`` with the stage where it is (the simulation scales it)."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop at once: feed hold, then reset. Safe to call at any time; never raises."""


class LoadCells(Device):
    """Three actuator load cells with full scale +/- ``range_n`` N per channel."""

    range_n: float
    gains: np.ndarray
    #: a raw reading within this share of full scale counts as saturated
    saturation_fraction: float = 0.999

    @abc.abstractmethod
    def identify(self) -> str:
        """The device's identity string (``LC3 <firmware>``)."""

    @abc.abstractmethod
    def read(self, n: int = 1) -> np.ndarray:
        """``n`` consecutive readings, shape (n, 3), N (gains applied)."""

    def read_timed(self, n: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n`` readings (n, 3) N, the time each was taken (n,) s (``time.monotonic()``,
        the middle of its exchange, retries included) and how uncertain that time is (n,)
        s (half the exchange). ``round_trips_s`` keeps the latest exchanges' durations."""
        n = int(n)
        out, when, half = np.empty((n, 3)), np.empty(n), np.empty(n)
        trips = getattr(self, "round_trips_s", None)
        if trips is None:       # the drivers' base has no constructor to make it in
            trips = self.round_trips_s = deque(maxlen=ROUND_TRIPS_KEPT)
        for i in range(n):
            t0 = time.monotonic()
            out[i] = self.read(1)[0]
            t1 = time.monotonic()
            when[i], half[i] = 0.5 * (t0 + t1), 0.5 * (t1 - t0)
            trips.append(t1 - t0)
        return out, when, half

    @abc.abstractmethod
    def tare(self) -> None:
        """Zero the three channels at the present load."""

    def saturated(self, readings) -> bool:
        """Whether any of ``readings`` (n, 3) N, as ``read`` returns them (gains applied), is
        at full scale: |reading / gain| >= saturation_fraction * range_n."""
        limit = self.saturation_fraction * self.range_n * np.abs(self.gains)
        return bool((np.abs(np.asarray(readings, float)) >= limit).any())

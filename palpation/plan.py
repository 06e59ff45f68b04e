"""Scan plans are data: the sequence of probe steps, inspectable, checkable against the
stage's limits and drawable before anything moves (the engine is ``palpation.run``).

A plan yields ``ProbeStep``s. ``GridPlan`` knows all its points up front; an adaptive
plan implements ``next_step(history)`` to choose each point from the samples so far,
among its ``candidate_points()`` (the rows the scan file reserves).
"""
from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import numpy as np

from stage.base import Limits


#: the most points one scan (and one scan file) holds
MAX_POINTS = 1_000_000


@dataclass(frozen=True)
class ProbeStep:
    """Probe grid point ``index`` at stage (x, y), mm."""

    index: int
    x: float
    y: float


@dataclass(frozen=True)
class Levels:
    """Stage Z levels of a probe at the configured surface, mm: travel, indentation, and
    the deepest a surface search may go (``search_mm`` past the surface, then the depth)."""

    surface_z_mm: float
    safe_z_mm: float
    depth_mm: float
    search_mm: float = 0.0

    @property
    def travel(self) -> float:
        return self.surface_z_mm - self.safe_z_mm

    @property
    def indent(self) -> float:
        return self.surface_z_mm + self.depth_mm

    @property
    def deepest(self) -> float:
        return self.surface_z_mm + self.search_mm + self.depth_mm


class Plan(abc.ABC):
    """A scan plan: the points it may visit (rows reserved in the scan file) and the next
    one to probe."""

    @abc.abstractmethod
    def next_step(self, history: dict[int, float]) -> ProbeStep | None:
        """The next step given {index: stiffness} of the points finished so far; None when done."""

    @abc.abstractmethod
    def candidate_points(self) -> np.ndarray:
        """(n, 2) positions the plan may visit (for limit checks and preallocation)."""

    @property
    def max_probes(self) -> int:
        """The most points the plan probes."""
        return len(self.candidate_points())

    #: the surface prediction's neighbourhood, lattice steps each way (``SurfacePredictor``)
    surface_radius_steps = 2


class GridPlan(Plan):
    """A regular grid over x_mm x y_mm at step_mm, serpentine (boustrophedon along X) or raster.

    The grid includes both ends of each range when the range is a multiple of the step.
    """

    def __init__(self, x_mm, y_mm, step_mm: float = 1.0, order: str = "serpentine"):
        if order not in ("serpentine", "raster"):
            raise ValueError(f"order must be 'serpentine' or 'raster', got {order!r}")
        if not step_mm > 0:
            raise ValueError(f"step_mm must be > 0, got {step_mm}")
        self.x_mm, self.y_mm, self.step_mm, self.order = tuple(x_mm), tuple(y_mm), float(step_mm), order
        nx = int(math.floor((x_mm[1] - x_mm[0]) / step_mm + 1e-9)) + 1
        ny = int(math.floor((y_mm[1] - y_mm[0]) / step_mm + 1e-9)) + 1
        if nx * ny > MAX_POINTS:   # sized before anything is allocated
            raise ValueError(f"[scan] step_mm = {step_mm:g} over {x_mm[1] - x_mm[0]:g} x {y_mm[1] - y_mm[0]:g} mm is "
                             f"{nx} x {ny} = {nx * ny:.3g} points, over the limit of {MAX_POINTS:,} (a scan of "
                             f"weeks): use a larger step_mm or a smaller x_mm / y_mm")
        xs = x_mm[0] + step_mm * np.arange(nx)
        ys = y_mm[0] + step_mm * np.arange(ny)
        rows = []
        for j, yv in enumerate(ys):
            xr = xs[::-1] if (order == "serpentine" and j % 2) else xs
            rows.append(np.column_stack([xr, np.full(nx, yv)]))
        self.points = np.round(np.vstack(rows), 9)
        self.shape = (ny, nx)

    def __len__(self):
        return len(self.points)

    def next_step(self, history):
        # plan order; the cursor keeps a whole scan O(n) (points before it are done)
        i = getattr(self, "_cursor", 0)
        while i < len(self.points) and i in history:
            i += 1
        self._cursor = i
        if i == len(self.points):
            return None
        x, y = self.points[i]
        return ProbeStep(i, float(x), float(y))

    def candidate_points(self):
        return self.points


def check_limits(plan: Plan, levels: Levels, limits: Limits):
    """Raise ValueError naming the first target outside the stage's soft limits."""
    pts = plan.candidate_points()
    deepest = ((levels.deepest, "deepest search surface_z_mm + search_range_mm + depth_mm") if levels.search_mm > 0
               else (levels.indent, "indentation surface_z_mm + depth_mm"))
    for z, what in ((levels.travel, "travel height surface_z_mm - safe_z_mm"), deepest):
        try:
            limits.check(z=z)
        except ValueError as exc:
            raise ValueError(f"{what}: {exc}") from None
    for axis, col, (lo, hi) in (("X", 0, limits.x), ("Y", 1, limits.y)):
        bad = (pts[:, col] < lo - 1e-9) | (pts[:, col] > hi + 1e-9)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"grid point {i} at {axis}={pts[i, col]:g} mm is outside the stage's soft limits "
                             f"[{lo:g}, {hi:g}] mm ([scan] x_mm/y_mm vs [stage] limits_mm)")

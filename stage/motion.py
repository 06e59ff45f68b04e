"""Motion-time model of a Cartesian stage: straight moves with trapezoidal speed
profiles, limited per axis in speed and acceleration (as GRBL plans a single block)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MotionModel:
    """Per-axis maximum rate (mm/min) and acceleration (mm/s^2)."""

    max_rate_mm_min: tuple[float, float, float] = (1500.0, 1500.0, 600.0)
    accel_mm_s2: tuple[float, float, float] = (200.0, 200.0, 100.0)

    def move_time(self, start, end, feed_mm_min: float) -> float:
        """Seconds for a straight move from ``start`` to ``end`` at ``feed`` (mm/min).

        The path speed and acceleration are the largest that keep every axis within
        its limits; the profile is a trapezoid, or a triangle when the move is too
        short to reach speed: t = d/v + v/a, or 2 sqrt(d/a).
        """
        delta = np.asarray(end, float) - np.asarray(start, float)
        d = float(np.linalg.norm(delta))
        if d == 0.0:
            return 0.0
        u = np.abs(delta) / d
        with np.errstate(divide="ignore"):
            v = min(feed_mm_min / 60.0, float(np.min(np.where(u > 0, np.array(self.max_rate_mm_min) / 60.0 / u, np.inf))))
            a = float(np.min(np.where(u > 0, np.array(self.accel_mm_s2) / u, np.inf)))
        if d >= v * v / a:
            return d / v + v / a
        return 2.0 * math.sqrt(d / a)

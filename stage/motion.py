"""Motion-time model of a Cartesian stage: straight moves with trapezoidal speed
profiles, limited per axis in speed and acceleration (as GRBL plans a single block)."""
from __future__ import annotations

import math
from dataclasses import dataclass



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
        # plain floats: this runs several times per scan point
        delta = [float(e) - float(s) for s, e in zip(start, end)]
        d = math.sqrt(sum(c * c for c in delta))
        if d == 0.0:
            return 0.0
        v = feed_mm_min / 60.0
        a = math.inf
        for c, vmax, amax in zip(delta, self.max_rate_mm_min, self.accel_mm_s2):
            u = abs(c) / d
            if u > 0:
                v = min(v, vmax / 60.0 / u)
                a = min(a, amax / u)
        if d >= v * v / a:
            return d / v + v / a
        return 2.0 * math.sqrt(d / a)

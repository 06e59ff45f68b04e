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

    @classmethod
    def from_grbl_settings(cls, settings: dict[int, float], default: "MotionModel | None" = None) -> "MotionModel":
        """The model a GRBL controller reports: ``$110-$112`` max rates (mm/min) and
        ``$120-$122`` accelerations (mm/s^2); an axis the settings lack keeps ``default``'s."""
        d = default or cls()
        rate = tuple(float(settings.get(110 + i, d.max_rate_mm_min[i])) for i in range(3))
        acc = tuple(float(settings.get(120 + i, d.accel_mm_s2[i])) for i in range(3))
        return cls(rate, acc)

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
        v, a = self._limits(delta, d, feed_mm_min)
        if d >= v * v / a:
            return d / v + v / a
        return 2.0 * math.sqrt(d / a)

    def cruise(self, start, end, feed_mm_min: float) -> tuple[float, float]:
        """(path speed mm/s, path acceleration mm/s^2) of the move from ``start`` to ``end``."""
        delta = [float(e) - float(s) for s, e in zip(start, end)]
        d = math.sqrt(sum(c * c for c in delta))
        return self._limits(delta, d, feed_mm_min) if d > 0 else (feed_mm_min / 60.0, math.inf)

    def _limits(self, delta, d, feed_mm_min):
        v = feed_mm_min / 60.0
        a = math.inf
        for c, vmax, amax in zip(delta, self.max_rate_mm_min, self.accel_mm_s2):
            u = abs(c) / d
            if u > 0:
                v = min(v, vmax / 60.0 / u)
                a = min(a, amax / u)
        return v, a

    def move_times(self, starts, ends, feed_mm_min: float) -> np.ndarray:
        """``move_time`` of many moves at once: starts, ends (n, 3) mm -> (n,) s."""
        delta = np.asarray(ends, float) - np.asarray(starts, float)
        d = np.linalg.norm(delta, axis=-1)
        safe = np.where(d > 0, d, 1.0)
        u = np.abs(delta) / safe[:, None]
        with np.errstate(divide="ignore"):
            v = np.minimum(feed_mm_min / 60.0, np.min(np.where(u > 0, np.asarray(self.max_rate_mm_min) / 60.0 / u,
                                                               np.inf), axis=-1))
            a = np.min(np.where(u > 0, np.asarray(self.accel_mm_s2) / u, np.inf), axis=-1)
        cruise = d >= v * v / a
        t = np.where(cruise, d / v + v / a, 2.0 * np.sqrt(d / a))
        return np.where(d > 0, t, 0.0)

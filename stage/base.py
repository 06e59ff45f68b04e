"""The Stage and LoadCells interfaces that the scan runner drives.

Both are context managers: ``with stage: ...`` connects and always closes. The stage
frame is the sample's (DESIGN.md): X/Y across the surface, Z along its normal, into the
probe when Z increases. Units: mm, mm/min for feeds, N for forces, s for time.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from .errors import LimitError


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
    """An XYZ stage. ``move_to`` returns only once the stage has arrived."""

    limits: Limits

    @abc.abstractmethod
    def home(self) -> None:
        """Run the homing cycle (or the configured home move)."""

    @abc.abstractmethod
    def move_to(self, x=None, y=None, z=None, feed=None) -> np.ndarray:
        """Move to the target (mm; None keeps an axis) at ``feed`` mm/min; return the arrived position."""

    @abc.abstractmethod
    def position(self) -> np.ndarray:
        """Current machine position [x, y, z], mm."""

    @abc.abstractmethod
    def dwell(self, seconds: float) -> None:
        """Wait ``seconds`` with the stage where it is (the simulation scales it)."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop at once: feed hold, then reset. Safe to call at any time."""


class LoadCells(Device):
    """Three actuator load cells."""

    @abc.abstractmethod
    def identify(self) -> str:
        """The device's identity string (``LC3 <firmware>``)."""

    @abc.abstractmethod
    def read(self, n: int = 1) -> np.ndarray:
        """``n`` consecutive readings, shape (n, 3), N."""

    @abc.abstractmethod
    def tare(self) -> None:
        """Zero the three channels at the present load."""

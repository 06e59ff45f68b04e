"""A simulated other robot: force-depth probing records of a phantom on a curved surface.

SIMULATION ONLY. It stands in for the records a lab palpating with a dVRK or a Cartesian
robot would publish, to test the import (``palpation import probing``) against data with
a curved, tilted surface, probed along its normal at scattered places.

The sample is a ``Phantom`` (its stiffness field and inclusions in its own flat X, Y)
whose surface is bent into a dome, z = H(X, Y), then turned and moved as a whole by a
rigid motion (R, t): the records come out in the robot's frame. At each probed place
the probe starts ``lift_mm`` above the surface on its normal and steps along -n; the
tissue pushes back k(X, Y) times the indentation once in contact, plus white noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .phantom import Phantom


@dataclass(frozen=True)
class CurvedSample:
    """A phantom on a dome: H(X, Y) = bow_x (1 - u^2) + bow_y (1 - w^2), u and w the
    position across the phantom from its centre to its edges (-1..1), mm; then rotated
    by ``tilt_deg`` about the axis ``tilt_axis`` (through the origin) and moved by
    ``offset_mm``."""

    phantom: Phantom
    bow_x_mm: float = 10.0
    bow_y_mm: float = 3.0
    tilt_deg: float = 15.0
    tilt_axis: tuple = (1.0, 1.0, 0.0)
    offset_mm: tuple = (100.0, -40.0, 25.0)

    def _uw(self, X, Y):
        L, W, _ = self.phantom.size_mm
        return (X - L / 2) / (L / 2), (Y - W / 2) / (W / 2)

    def height(self, X, Y):
        u, w = self._uw(np.asarray(X, float), np.asarray(Y, float))
        return self.bow_x_mm * (1 - u * u) + self.bow_y_mm * (1 - w * w)

    def normal_flat(self, X, Y):
        """Outward unit normal (..., 3) of the dome before the rigid motion."""
        L, W, _ = self.phantom.size_mm
        u, w = self._uw(np.asarray(X, float), np.asarray(Y, float))
        hx = -2 * self.bow_x_mm * u / (L / 2)
        hy = -2 * self.bow_y_mm * w / (W / 2)
        n = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    @property
    def rotation(self) -> np.ndarray:
        a = np.asarray(self.tilt_axis, float)
        a = a / np.linalg.norm(a)
        t = np.radians(self.tilt_deg)
        K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K      # Rodrigues

    def to_robot(self, P):
        """Points (..., 3) of the flat-phantom frame in the robot's frame."""
        return np.asarray(P, float) @ self.rotation.T + np.asarray(self.offset_mm, float)

    def surface_point(self, X, Y):
        """The surface point (..., 3) over phantom place (X, Y), in the robot's frame."""
        X = np.asarray(X, float)
        Y = np.asarray(Y, float)
        return self.to_robot(np.stack([X, Y, self.height(X, Y)], axis=-1))


def scattered_places(sample: CurvedSample, spacing_mm: float, rng, *, jitter=0.25, edge_drop=0.3,
                     margin_mm: float = 2.0):
    """Probing places (n, 2) in phantom X, Y: a grid of ``spacing_mm`` moved at random by up
    to ``jitter`` spacings, with a share ``edge_drop`` of the outermost ring left out (an
    irregular edge), ``margin_mm`` inside the phantom's edges."""
    L, W, _ = sample.phantom.size_mm
    xs = np.arange(margin_mm, L - margin_mm + 1e-9, spacing_mm)
    ys = np.arange(margin_mm, W - margin_mm + 1e-9, spacing_mm)
    X, Y = np.meshgrid(xs, ys)
    edge = (X == xs[0]) | (X == xs[-1]) | (Y == ys[0]) | (Y == ys[-1])
    P = np.column_stack([X.ravel(), Y.ravel()])
    P = P + rng.uniform(-jitter, jitter, P.shape) * spacing_mm
    keep = ~(edge.ravel() & (rng.random(len(P)) < edge_drop))
    P = P[keep]
    return np.clip(P, 0.5, [L - 0.5, W - 0.5])


def probing_records(sample: CurvedSample, places, rng, *, lift_mm=0.3, depth_mm=1.0, step_mm=0.1,
                    noise_n=0.002, sign=-1.0):
    """The long-format rows (point, x, y, z, nx, ny, nz, fx, fy, fz) of probing each place.

    ``sign`` -1: the forces are the probe's push on the tissue (-F n), as a wrist sensor
    mounted behind the tip reads them; +1: the tissue's push on the probe."""
    R = sample.rotation
    rows = []
    steps = np.arange(0.0, lift_mm + depth_mm + 1e-9, step_mm)
    for i, (X, Y) in enumerate(places):
        n0 = sample.normal_flat(X, Y)
        s0 = np.array([X, Y, sample.height(X, Y)])
        c, h = sample.phantom.law(np.array([X]), np.array([Y]))   # the phantom's contact law (linear or Hertz)
        n = R @ n0
        for d in steps:
            p = sample.to_robot(s0 + (lift_mm - d) * n0)
            F = float(sample.phantom.force(c, h, max(0.0, d - lift_mm))[0]) + rng.normal(0.0, noise_n)
            f = sign * F * n + rng.normal(0.0, noise_n / 3, 3)     # a little tangential noise too
            rows.append((f"p{i:03d}", *p, *n, *f))
    return rows


def write_csv(rows, path):
    import csv
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("point", "x_mm", "y_mm", "z_mm", "nx", "ny", "nz", "fx_n", "fy_n", "fz_n"))
        for r in rows:
            w.writerow([r[0]] + [f"{v:.6f}" for v in r[1:]])

"""Stiffness from force-depth points: the least-squares line F = k (d - d0).

Fitting the slope, rather than dividing one force by one depth, makes the stiffness
independent of where exactly contact was declared: an error in the contact position
shifts every depth by the same amount and moves only the intercept d0, which in turn
says where the surface really is (zero force). Used for the robot's own surface-search
scans and for probing records imported from other robots.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ForceDepthFit:
    """The force-depth line of one probed point.

    stiffness : slope k, N/mm (NaN when fewer than two distinct depths).
    zero_depth_mm : d0, the depth at which the line's force is zero, mm (the surface).
    rms_n : rms residual of the force about the line, N.
    points : the number of points fitted.
    """

    stiffness: float
    zero_depth_mm: float
    rms_n: float
    points: int


def fit_force_depth(depth_mm, force_n) -> ForceDepthFit:
    """Least-squares line through force-depth points; non-finite points are skipped.

    Parameters
    ----------
    depth_mm : array_like, shape (m,)
        Indentation of each point, mm (any origin: the slope does not depend on it).
    force_n : array_like, shape (m,)
        Normal force of each point, N.

    Returns
    -------
    ForceDepthFit
    """
    d = np.asarray(depth_mm, float).ravel()
    f = np.asarray(force_n, float).ravel()
    if d.shape != f.shape:
        raise ValueError(f"depth_mm and force_n must have the same length, got {d.shape} and {f.shape}")
    ok = np.isfinite(d) & np.isfinite(f)
    d, f = d[ok], f[ok]
    n = len(d)
    if n < 2 or np.ptp(d) <= 0:
        return ForceDepthFit(np.nan, np.nan, np.nan, n)
    dm, fm = d.mean(), f.mean()
    sxx = float(np.sum((d - dm) ** 2))
    k = float(np.sum((d - dm) * (f - fm)) / sxx)
    a = fm - k * dm                       # force at depth 0
    rms = float(np.sqrt(np.mean((f - (a + k * d)) ** 2)))
    d0 = -a / k if k != 0 else np.nan
    return ForceDepthFit(k, float(d0), rms, n)


def bin_force_depth(depth_mm, force_n, depth_range_mm: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Reduce a force-depth ramp to ``steps`` points: the mean depth and force of the
    readings in each of ``steps`` equal intervals of [0, depth_range_mm].

    Returns
    -------
    depths, forces : ndarray, shape (steps,)
        mm and N; NaN for an interval without readings.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if not (np.isfinite(depth_range_mm) and depth_range_mm > 0):
        raise ValueError(f"depth_range_mm must be positive, got {depth_range_mm}")
    d = np.asarray(depth_mm, float).ravel()
    f = np.asarray(force_n, float).ravel()
    ok = np.isfinite(d) & np.isfinite(f) & (d >= 0) & (d <= depth_range_mm * (1 + 1e-9))
    d, f = d[ok], f[ok]
    b = np.minimum((d / depth_range_mm * steps).astype(int), steps - 1)
    count = np.bincount(b, minlength=steps).astype(float)
    with np.errstate(invalid="ignore"):
        depths = np.bincount(b, weights=d, minlength=steps) / count
        forces = np.bincount(b, weights=f, minlength=steps) / count
    return depths, forces

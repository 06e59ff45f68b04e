"""Input checks at the package edge: every message names the argument."""
from __future__ import annotations

import numpy as np


def as_last_dim(value, name: str, n: int) -> np.ndarray:
    """Return ``value`` as a finite float array whose last axis has length ``n``."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be numeric, shape (..., {n}): {exc}") from None
    if arr.ndim == 0 or arr.shape[-1] != n:
        raise ValueError(f"{name} must have shape (..., {n}), got {arr.shape}")
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)})")
    return arr


def as_unit_vector(value, name: str) -> np.ndarray:
    """Return ``value`` as a unit 3-vector; a non-unit vector is normalised, a zero one refused."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"{name} must be a 3-vector, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf: {arr.tolist()}")
    if not np.any(arr != 0):
        raise ValueError(f"{name} is the zero vector; give a direction such as [1, 0, 0]")
    arr = well_scaled(arr)
    return arr / np.linalg.norm(arr)


def well_scaled(arr) -> np.ndarray:
    """``arr`` (finite, not all zero) divided by its largest |component| when that is so
    small or so large that its norm would underflow to 0 (1e-320) or overflow to inf
    (1e308); otherwise ``arr`` itself, so ordinary vectors keep their bits."""
    arr = np.asarray(arr, float)
    big = float(np.max(np.abs(arr)))
    return arr / big if not 1e-150 < big < 1e150 else arr


def positive(value, name: str) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v

"""Robust statistics shared by the maps, the detector and the probe procedure."""
from __future__ import annotations

import numpy as np


def robust_sigma(x, axis=None) -> np.ndarray | float:
    """The standard deviation of normal noise estimated from its median absolute deviation
    (1.4826 MAD, ``scipy.stats.median_abs_deviation(scale="normal")``); non-finite values
    are left out, NaN when none is left."""
    from scipy.stats import median_abs_deviation
    return median_abs_deviation(np.asarray(x, float), axis=axis, scale="normal", nan_policy="omit")

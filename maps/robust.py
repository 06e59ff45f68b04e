"""Robust statistics shared by the maps, the detector and the probe procedure."""
from __future__ import annotations

import numpy as np


def robust_sigma(x, axis=None) -> np.ndarray | float:
    """The standard deviation of normal noise estimated from its median absolute deviation:
    1.4826 MAD (``scipy.stats.median_abs_deviation`` with the conventional four-digit
    1 / Phi^-1(3/4); scipy's ``scale="normal"`` is 1.482602...). Non-finite values are
    left out; NaN when none is left.

    The four digits are kept on purpose: the detector's thresholds were tuned with them,
    and a faint ball at the threshold (one of 111 in the crowded benchmark) turns on the
    1.5e-6 relative difference."""
    from scipy.stats import median_abs_deviation
    return median_abs_deviation(np.asarray(x, float), axis=axis, scale=1 / MAD_SCALE, nan_policy="omit")


#: sigma / MAD for normal noise, to four digits (see robust_sigma)
MAD_SCALE = 1.4826

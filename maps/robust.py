"""Robust statistics shared by the maps, the detector and the probe procedure."""
from __future__ import annotations

import warnings

import numpy as np

#: sigma / MAD for normal noise, to four digits (see robust_sigma)
MAD_SCALE = 1.4826


def robust_sigma(x, axis=None) -> np.ndarray | float:
    """The standard deviation of normal noise estimated from its median absolute deviation:
    1.4826 MAD, which is ``scipy.stats.median_abs_deviation(x, scale=1 / 1.4826,
    nan_policy="omit")`` (a test holds them equal). Non-finite values are left out; NaN
    when none is left.

    Written as the product 1.4826 * MAD, bit for bit the form the detector's thresholds
    were tuned with: a faint ball at the threshold (one of 111 in the crowded benchmark)
    turns on the last bits, and on scipy's exact ``scale="normal"`` (1.482602...)."""
    x = np.asarray(x, float)
    if axis is None:   # the finite values' median: numpy's nanmedian takes masked arrays for small ones (slow)
        x = x[np.isfinite(x)]
        if x.size == 0:
            return float("nan")
        return MAD_SCALE * float(np.median(np.abs(x - np.median(x))))
    finite = np.isfinite(x)
    if finite.all():   # nothing to leave out: np.median, which is nanmedian's value
        return MAD_SCALE * np.median(np.abs(x - np.median(x, axis=axis, keepdims=True)), axis=axis)
    x = np.where(finite, x, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # an all-NaN slice is NaN, as documented
        med = np.nanmedian(x, axis=axis, keepdims=True)
        return MAD_SCALE * np.nanmedian(np.abs(x - med), axis=axis)

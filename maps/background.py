"""The tissue's background for the detector: the silicone's stiffness as a low-order
Legendre trend fitted with sigma clipping to the nodes outside the candidates (as
photutils estimates a background: sources masked, the rest clipped), times the smooth
drift beyond it; and the mask of what stands out of it, iterated (``tissue_background``).
"""
from __future__ import annotations

import math

import numpy as np

from .robust import robust_sigma


CLIP_SIGMA = 3.0           # sigma clipping of the background fit (above it)
LOW_CLIP_SIGMA = 5.0       # ... and below it (only the silicone's own dips are there)
MASK_DILATE_MM = 1.5       # candidate regions are masked this far beyond their size


class Trend:
    """The background: a 2-D Legendre polynomial B(x, y) in N/mm over a box (mm)."""

    def __init__(self, coef: np.ndarray, box: tuple[float, float, float, float]):
        self.coef = np.asarray(coef, float)
        self.box = box

    def _uv(self, x, y):
        x0, x1, y0, y1 = self.box
        u = 2 * (np.asarray(x, float) - x0) / max(x1 - x0, 1e-9) - 1
        v = 2 * (np.asarray(y, float) - y0) / max(y1 - y0, 1e-9) - 1
        return u, v

    def __call__(self, x, y) -> np.ndarray:
        """B at points (x, y) (mm, any matching shapes), N/mm."""
        from numpy.polynomial import legendre
        u, v = self._uv(x, y)
        return legendre.legval2d(u, v, self.coef)

    @classmethod
    def fit(cls, x, y, k, degrees, box, clip=CLIP_SIGMA, rounds=5, start=None) -> "Trend":
        """Least squares with iterative sigma clipping (robust MAD sigma): ``clip`` sigmas
        above, LOW_CLIP_SIGMA below; ``start`` the points kept in the first round."""
        from numpy.polynomial import legendre
        t = cls(np.zeros((degrees[0] + 1, degrees[1] + 1)), box)
        u, v = t._uv(x, y)
        A = legendre.legvander2d(u, v, degrees)
        keep = np.ones(len(k), bool) if start is None else np.asarray(start, bool).copy()
        for _ in range(rounds):
            c, *_ = np.linalg.lstsq(A[keep], k[keep], rcond=None)
            r = k - A @ c
            s = robust_sigma(r[keep])
            # inclusions only raise the stiffness: clip the high side harder than the low
            new = (r <= clip * max(s, 1e-12)) & (r >= -LOW_CLIP_SIGMA * max(s, 1e-12))
            if np.array_equal(new, keep):
                break
            if not np.isfinite(s) or new.sum() < A.shape[1]:
                # a sigma of 0 (most values equal: a flat stretch of a partial map) or none
                # would clip away all but a few: the fit would be of nothing (a zero trend)
                break
            keep = new
        t.coef = c.reshape(degrees[0] + 1, degrees[1] + 1)
        return t


class Background:
    """The background B(x, y) = trend(x, y) * (1 + correction(x, y)), N/mm: the
    low-order trend and the smooth drift beyond it (on the lattice, interpolated
    bilinearly between nodes)."""

    def __init__(self, trend: Trend, xs, ys, correction):
        from scipy.interpolate import RegularGridInterpolator
        self.trend = trend
        self.correction = np.asarray(correction, float)
        self._interp = RegularGridInterpolator((np.asarray(ys, float), np.asarray(xs, float)), self.correction,
                                               bounds_error=False, fill_value=None) if min(self.correction.shape) > 1 else None

    def __call__(self, x, y) -> np.ndarray:
        """B at points (x, y) (mm, matching shapes), N/mm."""
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        c = self._interp(np.column_stack([y.ravel(), x.ravel()])).reshape(x.shape) if self._interp else 0.0
        return self.trend(x, y) * (1 + c)


def clipped_median(v, rounds=10) -> float:
    """The tissue's level: median of ``v`` after iterative clipping, CLIP_SIGMA above and
    LOW_CLIP_SIGMA below (robust sigma), so that a field a third covered by inclusions
    does not lift it (sigma-clipped statistics, as photutils estimates a background)."""
    keep = np.isfinite(v)
    med = float(np.median(v[keep]))
    for _ in range(rounds):
        s = float(robust_sigma(v[keep]))   # about med, the median of v[keep]
        new = np.isfinite(v) & (v <= med + CLIP_SIGMA * s) & (v >= med - LOW_CLIP_SIGMA * s)
        med = float(np.median(v[new]))
        if np.array_equal(new, keep):
            break
        keep = new
    return med


def smooth_residual(R, free, sigma_c, scale_px):
    """Masked Gaussian smoothing (normalised convolution) of the relative residual R
    over the free nodes, spikes (beyond CLIP_SIGMA) left out: the drift under and
    around the masked candidates is interpolated from the tissue around them."""
    from scipy import ndimage
    # beyond twice the field a wider Gaussian is the same weighted mean (and its
    # kernel, 4 sigma each way, only costs memory and time)
    scale_px = min(scale_px, 2.0 * max(R.shape))
    use = free & (np.abs(R) <= CLIP_SIGMA * sigma_c)
    w = ndimage.gaussian_filter(use.astype(float), scale_px, mode="constant")
    num = ndimage.gaussian_filter(np.where(use, R, 0.0), scale_px, mode="constant")
    # far from any free node the weight vanishes: no correction there
    return np.where(w > 1e-3, num / np.maximum(w, 1e-3), 0.0) * np.clip(w / 0.05, 0, 1)


def tissue_background(lat, degrees, sigma: float, extra, background_mm: float, rounds: int = 4):
    """(Background, mask): the tissue's stiffness B(x, y), and the nodes that stand out of
    it (and ``extra``), iterated: B from the free nodes (a clipped low-order trend and
    the masked smoothing of the drift beyond it), then the mask: the relative excess
    above 2 noise sigmas where it reaches 4 somewhere (hysteresis thresholding, so the
    faint rim of a ball goes with its peak), dilated by MASK_DILATE_MM.

    ``lat``: the ``maps.matched.Lattice``; ``degrees``: the trend's (x, y) degrees;
    ``sigma``: the nodes' noise (the values' units); ``extra``: (ny, nx) bool, nodes
    masked whatever their excess (balls already found), or None; ``background_mm``: the
    drift's smoothing scale."""
    from scipy import ndimage
    from skimage.filters import apply_hysteresis_threshold

    Z, valid, X, Y, xs, ys, box, h = lat.Z, lat.valid, lat.X, lat.Y, lat.xs, lat.ys, lat.box, lat.h

    trend = Trend(np.array([[clipped_median(Z[valid])]]), box)
    background = Background(trend, xs, ys, np.zeros(Z.shape))
    mask = np.zeros(Z.shape, bool) if extra is None else extra.copy()
    r = max(1, int(round(MASK_DILATE_MM / h)))
    for it in range(rounds):
        B = background(X, Y)
        C = np.where(valid, Z / B - 1, 0.0)
        sigma_c = sigma / B
        stands = apply_hysteresis_threshold(np.where(valid, C / sigma_c, 0.0), 2.0, 4.0)
        mask = ndimage.binary_dilation(stands, iterations=r) | (extra if extra is not None else False)
        free = valid & ~mask
        deg = degrees
        while deg != (0, 0) and free.sum() < 4 * (deg[0] + 1) * (deg[1] + 1):
            deg = (max(0, deg[0] - 1), max(0, deg[1] - 1))   # too little tissue left for this trend
        if free.sum() < 3:
            break
        fitted = Trend.fit(X[free], Y[free], Z[free], deg, box, start=np.ones(int(free.sum()), bool))
        bref = float(np.median(fitted(X[free], Y[free])))
        if not (math.isfinite(bref) and bref > 0.0):   # no tissue level to be relative to: keep the last
            break
        trend = fitted
        corr = smooth_residual(Z / trend(X, Y) - 1, free, sigma / bref, background_mm / h)
        background = Background(trend, xs, ys, corr)
    return background, mask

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


#: why a ramp is unfit when the force after its contact does not rise above the noise
NO_RISE = "the force did not rise with depth above the noise"


@dataclass(frozen=True)
class ContactLineFit:
    """A force-position ramp fitted with its contact point free: F = b + k max(z - z_c, 0).

    stiffness, stiffness_std : k and its standard deviation, N/mm.
    contact_mm, contact_std : z_c, where the force starts to rise, in the positions'
        coordinate (a stage Z: the surface), and its standard deviation, mm; NaN when
        the ramp was in contact throughout (z_c is then not bracketed).
    offset_n : b, the force out of contact, N.
    rms_n : rms residual, N.
    points, in_contact : readings fitted, and those beyond z_c.
    flag : "" for a usable fit, else why not (the stiffness is then NaN, never dropped
        silently: the caller records the reason).
    """

    stiffness: float
    stiffness_std: float
    contact_mm: float
    contact_std: float
    offset_n: float
    rms_n: float
    points: int
    in_contact: int
    flag: str


def _hinge_fit(z, f, s, zc):
    """Least squares of F = b + (k + g s) max(z - zc, 0) for each candidate zc (G,):
    coefficients (G, p) = (b, k[, g]) and SSE (G,); ``s`` None fits no g."""
    h = np.maximum(z[None, :] - zc[:, None], 0.0)                       # (G, n)
    cols = [np.ones_like(h), h] + ([h * s[None, :]] if s is not None else [])
    A = np.stack(cols, axis=-1)                                          # (G, n, p)
    ata = np.einsum("gni,gnj->gij", A, A)
    atf = np.einsum("gni,n->gi", A, f)
    with np.errstate(invalid="ignore", divide="ignore"):
        coef = np.linalg.pinv(ata, hermitian=True) @ atf[..., None]
    coef = coef[..., 0]
    r = f[None, :] - np.einsum("gni,gi->gn", A, coef)
    rank_ok = np.linalg.matrix_rank(ata, hermitian=True) == A.shape[-1]
    return coef, np.where(rank_ok, (r * r).sum(1), np.inf)


def fit_contact_line(position_mm, force_n, *, noise_n: float | None = None, min_in_contact: int = 5,
                     rms_factor: float = 3.0, along_mm=None) -> ContactLineFit:
    """Fit one force-position ramp with the contact point free (a hinge at z_c).

    The stiffness of a linear contact is the slope beyond contact; where contact began is
    a parameter of the fit, not a threshold on the force (a threshold declares contact
    late by the noise over the slope, and the slope then depends on it). The profile of
    the least-squares error over z_c is searched on a grid over the ramp and refined
    twice; the standard deviations are Gauss-Newton's at the optimum, with the residual
    variance SSE / (n - p), p the parameters.

    A ramp taken while sliding (``along_mm``: each reading's place along the slide, mm,
    0 where the estimate is placed) crosses a stiffness that changes under it (over an
    inclusion's flank, by half within a millimetre): the slope is fitted as k + g s, and
    k is the stiffness at s = 0. Without g, such a ramp is a curve no line explains.

    Parameters
    ----------
    position_mm : array_like, shape (m,)
        Where each reading was taken along the indentation axis, mm (larger = deeper).
    force_n : array_like, shape (m,)
        Normal force of each reading, N.
    noise_n : float, optional
        The readings' noise (std), N: a fit whose rms exceeds ``rms_factor`` times it is
        flagged (the model does not explain the ramp).
    min_in_contact : int
        Fewer readings beyond z_c than this: no contact to fit.

    Returns
    -------
    ContactLineFit
    """
    z = np.asarray(position_mm, float).ravel()
    f = np.asarray(force_n, float).ravel()
    if z.shape != f.shape:
        raise ValueError(f"position_mm and force_n must have the same length, got {z.shape} and {f.shape}")
    ok = np.isfinite(z) & np.isfinite(f)
    z, f = z[ok], f[ok]
    n = z.size
    nan = float("nan")

    def unfit(why, rms=nan, inside=0):
        return ContactLineFit(nan, nan, nan, nan, nan, rms, n, inside, why)

    if n < max(min_in_contact, 4) or np.ptp(z) <= 0:
        return unfit("too few distinct positions to fit")
    sl = None if along_mm is None else np.asarray(along_mm, float).ravel()
    if sl is not None:
        if sl.shape != ok.shape:
            raise ValueError(f"along_mm must have one value per reading, got {sl.shape} for {ok.shape}")
        sl = sl[ok]
    zs = np.sort(z)
    lo, hi = zs[0], zs[-min_in_contact]          # z_c beyond hi leaves too few in contact
    if hi <= lo:
        return unfit("too few distinct positions to fit")
    grid = np.linspace(lo, hi, 48)
    for _ in range(2):   # refine around the best candidate
        coef, sse = _hinge_fit(z, f, sl, grid)
        i = int(np.argmin(sse))
        step = grid[1] - grid[0]
        grid = np.linspace(max(lo, grid[i] - step), min(hi, grid[i] + step), 24)
    coef, sse = _hinge_fit(z, f, sl, grid)
    i = int(np.argmin(sse))
    zc, sse = float(grid[i]), float(sse[i])
    b, k = float(coef[i, 0]), float(coef[i, 1])
    g = float(coef[i, 2]) if sl is not None else 0.0
    rms = float(np.sqrt(sse / n)) if np.isfinite(sse) else nan
    inside = int(np.sum(z > zc))
    if not (np.isfinite(k) and np.isfinite(sse)):
        return unfit("too few distinct positions to fit", rms, inside)
    npar = 3 + (sl is not None)
    s2 = sse / max(n - npar, 1)
    bracketed = zc > lo + 1e-12 * max(1.0, abs(lo))
    h = np.maximum(z - zc, 0.0)
    extra = [h * sl] if sl is not None else []
    if bracketed:
        slope = k + (g * sl if sl is not None else 0.0)
        J = np.column_stack([np.ones(n), h] + extra + [-slope * (z > zc)])
    else:   # in contact throughout: a line, whose intercept cannot be split into b and z_c
        d0 = z - zs[0]
        J = np.column_stack([np.ones(n), d0] + ([d0 * sl] if sl is not None else []))
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return unfit("the fit is singular", rms, inside)
    k_std = float(np.sqrt(max(cov[1, 1], 0.0)))
    c, c_std = (zc, float(np.sqrt(max(cov[-1, -1], 0.0)))) if bracketed else (nan, nan)
    if noise_n is not None and rms > rms_factor * noise_n:
        return ContactLineFit(nan, nan, c, c_std, b, rms, n, inside,
                              f"rms {rms:.3g} N beyond {rms_factor:g} x the noise {noise_n:.3g} N")
    if not k > 2.0 * k_std:
        return ContactLineFit(nan, nan, c, c_std, b, rms, n, inside, NO_RISE)
    return ContactLineFit(k, k_std, c, c_std, b, rms, n, inside, "")

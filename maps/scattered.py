"""Maps from scattered points: the Gaussian-process posterior.

Probing records from other robots (and adaptive scans) do not lie on a lattice, so the
lattice spline of ``maps.stiffness`` does not apply. Here the values are modelled as a
Gaussian process with a constant mean (profiled out by generalised least squares), a
Matern 5/2 covariance (twice differentiable: a stiffness bump is smooth, but not as
smooth as the squared exponential assumes) and white measurement noise:

    y_i = mu + g(x_i) + e_i,   cov g = a^2 (1 + s + s^2/3) exp(-s),  s = sqrt(5) r / l,
    e_i ~ N(0, sigma_n^2).

The three hyperparameters (a, l, sigma_n) maximise the log marginal likelihood
(Rasmussen & Williams 2006, eq. 2.30; its gradient eq. 5.9, exact here); the map is
the posterior mean on a regular grid (eq. 2.25), its standard deviation beside it
(eq. 2.26), masked outside the probed area: the points' convex hull grown by a margin.

Up to ``EXACT_POINTS`` points the posterior is exact (an n x n Cholesky factor, O(n^3)).
Beyond, it is local: the map is cut into square tiles about two point spacings wide, and
each tile's pixels are predicted from the ``neighbours`` points nearest the tile's centre
alone (kriging in a moving neighbourhood). Dense points screen the far ones off, so
the nearest few tens carry almost all the weight (Stein's screening effect); a tile's
solve costs O(k^3) whatever n is, and the map costs O(n k^3) time and O(k^2) memory per
tile in a batch. Leave-one-out residuals are local the same way (each point from its
nearest others). ``benchmarks/scattered`` measures both against the exact posterior.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .robust import robust_sigma
from .stiffness import StiffnessMap, available_memory, grid_axis

#: the most points whose posterior is exact (an n x n Cholesky factor); beyond, local
EXACT_POINTS = 2000
#: points each tile of a local posterior is predicted from
NEIGHBOURS = 256
#: points each leave-one-out residual of a local posterior is predicted from
LOO_NEIGHBOURS = 32
#: tiles solved at once by the local posterior, at most
_TILE_BATCH = 512
#: numbers a batch of tiles' largest matrix holds, at most (16 MB)
_BATCH_ELEMENTS = 2_000_000
#: points used to choose the hyperparameters (a deterministic, evenly spread subset beyond it)
FIT_POINTS = 400


@dataclass(frozen=True)
class GPHyper:
    """Hyperparameters of the stiffness process.

    mean : the constant mean mu, in the values' units (N/mm for stiffness).
    amplitude : a, the process's standard deviation about the mean, same units.
    length_mm : l, the Matern 5/2 length scale, mm.
    noise : sigma_n, the measurement noise standard deviation, same units.
    log_likelihood : the log marginal likelihood at these values.
    rejected, evaluations : of the fit's likelihood evaluations (``evaluations``), how
        many met a covariance that was not positive definite (-inf, rejected); 0 and 0
        for hyperparameters given rather than fitted.
    """

    mean: float
    amplitude: float
    length_mm: float
    noise: float
    log_likelihood: float
    #: likelihood evaluations of the fit at which K was not positive definite (its
    #: Cholesky factor failed: those hyperparameters were rejected), and how many were made
    rejected: int = 0
    evaluations: int = 0


def matern52(r, length_mm: float):
    """The Matern 5/2 correlation (1 + s + s^2/3) exp(-s), s = sqrt(5) r / l; r, l in mm."""
    s = np.sqrt(5.0) * np.asarray(r, float) / length_mm
    e = np.exp(-s)
    s *= (1.0 + s / 3.0)   # in place: these are the map's largest arrays
    s += 1.0
    s *= e
    return s


def _dist(a, b):
    from scipy.spatial.distance import cdist
    return cdist(a, b)


def _batched_dist(A, B):
    """Distances between the points of A (..., p, 2) and B (..., q, 2): (..., p, q), mm
    (one hypot, not a norm's reduction over a (..., p, q, 2) array)."""
    return np.hypot(A[..., :, None, 0] - B[..., None, :, 0], A[..., :, None, 1] - B[..., None, :, 1])


def log_marginal_likelihood(log_theta, X, y, *, R=None):
    """Log marginal likelihood of the values ``y`` (n,) at ``X`` (n, 2) mm and its gradient
    with respect to ``log_theta = log([a, l, sigma_n])``, the mean profiled out.

    With K = a^2 C(l) + sigma_n^2 I, r = y - mu_hat (mu_hat the GLS mean),
    alpha = K^-1 r:  L = -r.alpha/2 - log|K|/2 - n log(2 pi)/2  (Rasmussen & Williams
    eq. 2.30), dL/dtheta_j = tr((alpha alpha^T - K^-1) dK/dtheta_j)/2 (eq. 5.9). The
    gradient at fixed mu is the gradient of the profiled L, since dL/dmu = 0 at mu_hat.

    Returns
    -------
    L : float
    grad : ndarray, shape (3,)
    mu : float
        The GLS mean.
    """
    from scipy.linalg import cho_factor, cho_solve

    a, l, sn = np.exp(np.asarray(log_theta, float))
    R = _dist(X, X) if R is None else R
    n = len(y)
    C = matern52(R, l)
    K = a * a * C + sn * sn * np.eye(n)
    try:
        cf = cho_factor(K, lower=True, check_finite=False)
    except np.linalg.LinAlgError:   # K not positive definite at these values: no likelihood (the fit rejects them)
        return -np.inf, np.zeros(3), float(np.mean(y))
    one = np.ones(n)
    Ki1 = cho_solve(cf, one, check_finite=False)
    mu = float(Ki1 @ y / (Ki1 @ one))
    r = y - mu
    alpha = cho_solve(cf, r, check_finite=False)
    logdet = 2.0 * np.sum(np.log(np.diag(cf[0])))
    L = -0.5 * r @ alpha - 0.5 * logdet - 0.5 * n * np.log(2 * np.pi)
    Kinv = cho_solve(cf, np.eye(n), check_finite=False)
    W = np.outer(alpha, alpha) - Kinv
    s = np.sqrt(5.0) * R / l
    dK = (2 * a * a * C,                                     # d/dlog a
          a * a * s * s * (1 + s) / 3.0 * np.exp(-s),        # d/dlog l
          2 * sn * sn * np.eye(n))                            # d/dlog sigma_n
    grad = np.array([0.5 * np.sum(W * d) for d in dK])
    return float(L), grad, mu


def _spread_subset(X, m):
    """Indices of ``m`` points of ``X`` spread evenly over it (farthest-point order from
    the first point): deterministic, so a resumed or repeated build picks the same."""
    n = len(X)
    if n <= m:
        return np.arange(n)
    idx = [0]
    d = np.linalg.norm(X - X[0], axis=1)
    for _ in range(m - 1):
        j = int(np.argmax(d))
        idx.append(j)
        d = np.minimum(d, np.linalg.norm(X - X[j], axis=1))
    return np.array(sorted(idx))


def nearest_spacing(X) -> float:
    """Median distance from each point to its nearest neighbour, mm."""
    from scipy.spatial import cKDTree
    if len(X) < 2:
        return float("nan")
    d, _ = cKDTree(X).query(X, k=2)
    return float(np.median(d[:, 1]))


def fit_hyperparameters(X, y, *, noise_max: float | None = None, length_min_mm: float | None = None) -> GPHyper:
    """Maximise the log marginal likelihood over (a, l, sigma_n), from three starts of the
    length scale (1, 2 and 4 point spacings); l is bounded by half a spacing and the
    field's size, sigma_n below by 1e-4 of the values' spread (a numerically safe floor)
    and above by twice the spread, or by ``noise_max`` (the values' units) when given: a
    noise known from elsewhere, which a lone outstanding value must not be explained by.
    ``length_min_mm`` raises the length scale's lower bound (the scale of the smallest
    feature of interest), mm."""
    from scipy.optimize import minimize

    X = np.asarray(X, float)
    y = np.asarray(y, float)
    sub = _spread_subset(X, FIT_POINTS)
    Xs, ys = X[sub], y[sub]
    R = _dist(Xs, Xs)
    h = nearest_spacing(Xs)
    span = float(max(np.ptp(Xs[:, 0]), np.ptp(Xs[:, 1]), h))
    sd = float(np.std(ys)) or 1.0
    top = 2 * sd if noise_max is None else min(2 * sd, max(float(noise_max), 2e-4 * sd))
    low = 0.5 * h if length_min_mm is None else min(max(0.5 * h, float(length_min_mm)), 2 * span)
    bounds = [(np.log(1e-3 * sd), np.log(10 * sd)), (np.log(low), np.log(2 * span)),
              (np.log(1e-4 * sd), np.log(top))]

    calls = [0, 0]   # evaluations, rejected (K not positive definite)

    def neg(t):
        L, g, _ = log_marginal_likelihood(t, Xs, ys, R=R)
        calls[0] += 1
        calls[1] += not np.isfinite(L)
        return (1e300, np.zeros(3)) if not np.isfinite(L) else (-L, -g)

    best = None
    for f in (1.0, 2.0, 4.0):
        t0 = np.clip(np.log([0.7 * sd, f * h, 0.3 * sd]), [b[0] for b in bounds], [b[1] for b in bounds])
        res = minimize(neg, t0, jac=True, method="L-BFGS-B", bounds=bounds)
        if best is None or res.fun < best.fun:
            best = res
    L, _, mu = log_marginal_likelihood(best.x, Xs, ys, R=R)
    a, l, sn = np.exp(best.x)
    return GPHyper(float(mu), float(a), float(l), float(sn), float(L), calls[1], calls[0])


def _factor(hyper: GPHyper, X):
    """The lower Cholesky factor (scipy ``cho_factor``) of K = a^2 C(l) + sigma_n^2 I at ``X``."""
    from scipy.linalg import cho_factor
    K = hyper.amplitude ** 2 * matern52(_dist(X, X), hyper.length_mm) + hyper.noise ** 2 * np.eye(len(X))
    return cho_factor(K, lower=True, check_finite=False)


def posterior(hyper: GPHyper, X, y, Xstar, *, std: bool = True, chunk: int = 4096):
    """Posterior mean (and standard deviation) at ``Xstar`` (m, 2) mm given ``y`` at ``X``
    (Rasmussen & Williams eqs. 2.25-2.26; the mean as fitted, not integrated over).

    Returns
    -------
    mean, sd : ndarray, shape (m,)
        In the values' units; sd is None when ``std`` is False.
    """
    from scipy.linalg import cho_solve, solve_triangular

    X = np.asarray(X, float)
    y = np.asarray(y, float)
    Xstar = np.asarray(Xstar, float)
    cf = _factor(hyper, X)
    alpha = cho_solve(cf, y - hyper.mean, check_finite=False)
    mean = np.empty(len(Xstar))
    sd = np.empty(len(Xstar)) if std else None
    for i in range(0, len(Xstar), chunk):
        Ks = hyper.amplitude ** 2 * matern52(_dist(X, Xstar[i:i + chunk]), hyper.length_mm)   # (n, c)
        mean[i:i + chunk] = hyper.mean + Ks.T @ alpha
        if std:
            v = solve_triangular(cf[0], Ks, lower=True, check_finite=False)
            sd[i:i + chunk] = np.sqrt(np.maximum(hyper.amplitude ** 2 - np.einsum("ij,ij->j", v, v), 0.0))
    return mean, sd


def posterior_covariance(hyper: GPHyper, X, y, C):
    """Posterior mean and variance of the latent values at ``C`` (m, 2) mm given ``y`` at
    ``X`` (Rasmussen & Williams eqs. 2.25-2.26), and a function of j giving the posterior
    covariance between every point of ``C`` and its point j (eq. 2.24), for batch design."""
    from scipy.linalg import cho_solve, solve_triangular

    a2 = hyper.amplitude ** 2
    cf = _factor(hyper, X)
    Ks = a2 * matern52(_dist(X, C), hyper.length_mm)                  # (n, m)
    mu = hyper.mean + Ks.T @ cho_solve(cf, y - hyper.mean, check_finite=False)
    V = solve_triangular(cf[0], Ks, lower=True, check_finite=False)   # (n, m)
    var = np.maximum(a2 - np.einsum("ij,ij->j", V, V), 0.0)

    def cross(j):
        return a2 * matern52(_dist(C, C[j:j + 1])[:, 0], hyper.length_mm) - V.T @ V[:, j]
    return mu, var, cross


def loo_residuals(hyper: GPHyper, X, y) -> np.ndarray:
    """Leave-one-out residuals y_i - E[y_i | y_-i] = [K^-1 r]_i / [K^-1]_ii (Rasmussen &
    Williams eq. 5.12), r = y - mu."""
    from scipy.linalg import cho_solve

    n = len(X)
    cf = _factor(hyper, X)
    Kinv = cho_solve(cf, np.eye(n), check_finite=False)
    return (Kinv @ (np.asarray(y, float) - hyper.mean)) / np.diag(Kinv)


def hull_area(X) -> float:
    """The area of the convex hull of ``X`` (n, 2) mm, mm^2; 0 for points on a line."""
    from scipy.spatial import ConvexHull, QhullError
    try:
        return float(ConvexHull(X).volume)
    except QhullError:
        return 0.0


def tile_side(X, neighbours: int = NEIGHBOURS) -> float:
    """The side of a local posterior's tiles, mm: a square holding about 1/8 of the
    ``neighbours`` points at the points' mean density (their convex hull's area over n),
    so that the nearest points to a tile's centre surround its every pixel."""
    area = hull_area(X)
    if not area > 0:   # points on a line (no hull, see gp_fallbacks): their length times the spacing along it
        area = float(np.ptp(X, axis=0).max()) * max(nearest_spacing(X), 1e-3)
    return float(np.sqrt(neighbours / 8.0 * area / len(X)))


def local_posterior(hyper: GPHyper, X, y, Xstar, *, neighbours: int = NEIGHBOURS, tile_mm: float | None = None,
                    std: bool = True):
    """The posterior mean (and standard deviation) at ``Xstar`` (m, 2) mm given ``y`` at
    ``X`` (n, 2) mm, each tile of ``tile_mm`` (default ``tile_side``) predicted from the
    ``neighbours`` points nearest its centre: eqs. 2.25-2.26 of Rasmussen & Williams on
    that subset. Equal to ``posterior`` when ``neighbours`` >= n.

    Returns
    -------
    mean, sd : ndarray, shape (m,)
        In the values' units; sd is None when ``std`` is False.
    """
    X = np.asarray(X, float)
    y = np.asarray(y, float)
    Xstar = np.asarray(Xstar, float).reshape(-1, 2)
    k = int(min(neighbours, len(X)))
    if k < 1:
        raise ValueError(f"neighbours must be at least 1, got {neighbours}")
    t = tile_side(X, k) if tile_mm is None else float(tile_mm)
    if not (np.isfinite(t) and t > 0):
        t = 1.0
    if len(Xstar) == 0:
        return np.empty(0), (np.empty(0) if std else None)
    with _one_blas_thread():
        return _tiles(hyper, X, y, Xstar, k, t, std)


def _one_blas_thread():
    """BLAS on one thread: thousands of small factorisations lose tens of times their
    time to the threads' start and sync (more on a loaded machine)."""
    from threadpoolctl import threadpool_limits
    return threadpool_limits(limits=1, user_api="blas")


def _tiles(hyper, X, y, Xstar, k, t, std):
    from scipy.spatial import cKDTree

    a2, sn2, l = hyper.amplitude ** 2, hyper.noise ** 2, hyper.length_mm
    mean = np.empty(len(Xstar))
    sd = np.empty(len(Xstar)) if std else None
    # tiles: the prediction points grouped by the square they fall in
    cell = np.floor((Xstar - Xstar.min(axis=0)) / t).astype(np.int64)
    key = cell[:, 0] * (int(cell[:, 1].max()) + 1) + cell[:, 1]
    order = np.argsort(key, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(key[order]) != 0])
    bounds = np.r_[starts, len(order)]
    centres = np.array([Xstar[order[bounds[j]:bounds[j + 1]]].mean(axis=0) for j in range(len(starts))])
    _, nbr = cKDTree(X).query(centres, k=k)
    nbr = np.asarray(nbr).reshape(len(starts), k)
    eye = np.eye(k)
    # tiles per batch: their (k, pixels) matrices within about 16 MB
    batch = int(max(1, min(_TILE_BATCH, _BATCH_ELEMENTS // (k * (int(np.diff(bounds).max()) + k + 1)))))
    for b0 in range(0, len(starts), batch):
        tiles = range(b0, min(b0 + batch, len(starts)))
        idx = nbr[b0:b0 + len(tiles)]                                    # (T, k)
        P = X[idx]                                                       # (T, k, 2)
        K = a2 * matern52(_batched_dist(P, P), l) + sn2 * eye
        width = max(bounds[j + 1] - bounds[j] for j in tiles)
        Q = np.zeros((len(tiles), width, 2))    # a tile's pixels, padded to the batch's widest
        for r, j in enumerate(tiles):
            pts = order[bounds[j]:bounds[j + 1]]
            Q[r, :len(pts)] = Xstar[pts]
        Ks = a2 * matern52(_batched_dist(P, Q), l)                       # (T, k, w)
        res = (y[idx] - hyper.mean)[:, :, None]
        sol = np.linalg.solve(K, np.concatenate([res, Ks], axis=2) if std else res)   # alpha (, K^-1 Ks)
        m_t = hyper.mean + np.einsum("tkw,tk->tw", Ks, sol[:, :, 0])
        if std:
            v_t = np.sqrt(np.maximum(a2 - np.einsum("tkw,tkw->tw", Ks, sol[:, :, 1:]), 0.0))
        for r, j in enumerate(tiles):
            pts = order[bounds[j]:bounds[j + 1]]
            mean[pts] = m_t[r, :len(pts)]
            if std:
                sd[pts] = v_t[r, :len(pts)]
    return mean, sd


def local_loo_residuals(hyper: GPHyper, X, y, *, neighbours: int = LOO_NEIGHBOURS) -> np.ndarray:
    """Leave-one-out residuals y_i - E[y_i | its ``neighbours`` nearest others] (the local
    form of Rasmussen & Williams eq. 5.12), r = y - mu."""
    from scipy.spatial import cKDTree

    X = np.asarray(X, float)
    r = np.asarray(y, float) - hyper.mean
    k = int(min(neighbours, len(X) - 1))
    _, nbr = cKDTree(X).query(X, k=k + 1)
    nbr = np.asarray(nbr).reshape(len(X), k + 1)[:, 1:]     # itself first (distance 0), left out
    a2, sn2, l = hyper.amplitude ** 2, hyper.noise ** 2, hyper.length_mm
    out = np.empty(len(X))
    eye = np.eye(k)
    batch = max(1, _BATCH_ELEMENTS // (k * k))   # points whose k x k matrices fit the batch
    with _one_blas_thread():
        for i in range(0, len(X), batch):
            idx = nbr[i:i + batch]
            P = X[idx]
            K = a2 * matern52(_batched_dist(P, P), l) + sn2 * eye
            ks = a2 * matern52(_batched_dist(X[i:i + len(idx), None, :], P)[:, 0, :], l)   # (c, k)
            alpha = np.linalg.solve(K, r[idx][:, :, None])[:, :, 0]
            out[i:i + len(idx)] = r[i:i + len(idx)] - np.einsum("ck,ck->c", ks, alpha)
    return out


def _coarse_std(hyper, X, y, gx, gy, h):
    """The posterior standard deviation on a grid of half the point spacing (it varies on
    that scale, not the map's), interpolated linearly: (m, 2) points -> (m,)."""
    from scipy.interpolate import RegularGridInterpolator

    step = max(float(gx[1] - gx[0]) if len(gx) > 1 else h, 0.5 * h)
    cx = grid_axis(gx[0], gx[-1] + step * 0.999, step)
    cy = grid_axis(gy[0], gy[-1] + step * 0.999, step)
    CX, CY = np.meshgrid(cx, cy)
    sd = posterior(hyper, X, y, np.column_stack([CX.ravel(), CY.ravel()]), std=True)[1].reshape(CX.shape)
    if len(cx) < 2 or len(cy) < 2:
        return lambda P: np.full(len(P), float(sd.mean()))
    f = RegularGridInterpolator((cy, cx), sd, bounds_error=False, fill_value=None)
    return lambda P: f(np.asarray(P)[:, ::-1])


def hull_mask(X, gx, gy, margin_mm: float) -> np.ndarray:
    """(ny, nx) bool: the grid points within ``margin_mm`` of the convex hull of ``X``
    (n, 2) mm (inside it, or beyond each edge by at most the margin)."""
    from scipy.spatial import ConvexHull, QhullError

    GX, GY = np.meshgrid(gx, gy)
    P = np.column_stack([GX.ravel(), GY.ravel()])
    try:
        eq = ConvexHull(X).equations                 # rows (nx, ny, c): n . p + c <= 0 inside
    except QhullError:   # collinear points (no hull; gp_fallbacks records it): a band along their line
        from scipy.spatial import cKDTree
        d, _ = cKDTree(X).query(P)
        return (d <= max(margin_mm, 1e-9)).reshape(GX.shape)
    inside = np.max(P @ eq[:, :2].T + eq[:, 2], axis=1) <= margin_mm
    return inside.reshape(GX.shape)


def effective_noise(noise: float, X, lattice_step_mm: float) -> float:
    """The per-node noise a detector reading the posterior mean at ``lattice_step_mm``
    should assume: a footprint of area A holds A / s^2 samples but A / h^2 nodes, so for
    the same standard error of a footprint's mean the nodes count as noise sigma_n s / h
    (s the samples' mean spacing, from the hull's area; never below sigma_n)."""
    area = hull_area(X)
    if not area > 0:   # points on a line (no hull's area to measure their spacing from; gp_fallbacks says so)
        return float(noise)
    s = np.sqrt(area / len(X))
    return float(noise * max(1.0, s / lattice_step_mm))


def gp_fallbacks(X, values, hyper: GPHyper, margin_mm: float) -> list[str]:
    """The fallbacks a map of ``values`` at the points ``X`` (n, 2) mm with ``hyper``
    takes, one line of text each (``build_scattered_map``'s ``metadata["fallbacks"]``):
    points on one line (no convex hull: the map is a band about them and the detector's
    noise unscaled), values all equal (no process fitted), likelihood evaluations
    rejected in the fit."""
    out = []
    if not hull_area(X) > 0:
        out.append(f"the {len(X)} points lie on one line (no convex hull): the map is the band within "
                   f"{max(margin_mm, 1e-9):.3g} mm of them, and the noise a detector assumes is the samples' own, "
                   "not scaled to the lattice step")
    if hyper.amplitude == 0 and np.ptp(values) == 0:
        out.append(f"all {len(X)} values equal ({hyper.mean:.6g}): no process fitted, the map is that value")
    if hyper.rejected and hyper.rejected >= hyper.evaluations:
        out.append(f"Gaussian-process fit: the covariance was not positive definite (its Cholesky factor failed) "
                   f"at all {hyper.evaluations} likelihood evaluations: the hyperparameters are the fit's start "
                   f"(a = {hyper.amplitude:.4g}, l = {hyper.length_mm:.4g} mm, sigma_n = {hyper.noise:.4g}), not fitted")
    elif hyper.rejected:
        out.append(f"Gaussian-process fit: the covariance was not positive definite (its Cholesky factor failed) "
                   f"at {hyper.rejected} of {hyper.evaluations} likelihood evaluations; those hyperparameters "
                   "were rejected")
    return out


def build_scattered_map(x, y, values, *, spacing_mm: float = 0.1, margin_mm: float | None = None,
                        lattice_step_mm: float = 1.0, std: bool = True, hyper: GPHyper | None = None,
                        grid: tuple | None = None, metadata: dict | None = None) -> StiffnessMap:
    """A map from values at scattered points: the Gaussian-process posterior mean.

    Parameters
    ----------
    x, y : array_like, shape (n,)
        Point positions, mm (any layout; non-finite values are skipped).
    values : array_like, shape (n,)
        The values there (stiffness, N/mm; or a height, mm).
    spacing_mm : float
        Map grid spacing, mm.
    margin_mm : float, optional
        How far beyond the points' convex hull the map reaches, mm; default half the
        median nearest-neighbour spacing.
    lattice_step_mm : float
        The step at which a detector reads the map (``metadata["lattice_step_mm"]``);
        ``metadata["noise_sigma_n_per_mm"]`` is the noise it should assume there
        (``effective_noise``).
    std : bool
        Also compute the posterior standard deviation (``metadata["std"]``, (ny, nx)).
    hyper : GPHyper, optional
        Hyperparameters; default fitted by maximum marginal likelihood.
    grid : (gx, gy), optional
        The map's axes, mm, increasing at ``spacing_mm`` (an adaptive scan's map grid);
        default the points' extent grown by the margin.

    Returns
    -------
    StiffnessMap
        NaN outside the probed area. ``metadata`` holds the hyperparameters, the sample
        noise (``sample_noise``), the method, and ``fallbacks``: a list of str, one line
        for each fallback taken (``gp_fallbacks``), empty when none was.

    Raises
    ------
    ValueError
        Bad inputs, fewer than 4 usable points, or a map too large for the memory.
    """
    x = np.asarray(x, float).ravel()
    y = np.asarray(y, float).ravel()
    v = np.asarray(values, float).ravel()
    if not (x.shape == y.shape == v.shape):
        raise ValueError(f"x, y and values must have the same length, got {x.shape}, {y.shape}, {v.shape}")
    if not (np.isfinite(spacing_mm) and spacing_mm > 0):
        raise ValueError(f"spacing_mm must be positive, got {spacing_mm}")
    if margin_mm is not None and not (np.isfinite(margin_mm) and margin_mm >= 0):
        raise ValueError(f"margin_mm must be >= 0, got {margin_mm}")
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(v)
    if ok.sum() < 4:
        raise ValueError(f"need at least 4 usable points for a map, got {int(ok.sum())}")
    X = np.column_stack([x[ok], y[ok]])
    vals = v[ok]
    h = nearest_spacing(X)
    margin = 0.5 * h if margin_mm is None else float(margin_mm)
    if grid is None:
        gx = grid_axis(X[:, 0].min() - margin, X[:, 0].max() + margin, spacing_mm)
        gy = grid_axis(X[:, 1].min() - margin, X[:, 1].max() + margin, spacing_mm)
    else:
        gx, gy = (np.asarray(g, float) for g in grid)
    px = len(gx) * len(gy)
    exact = len(X) <= EXACT_POINTS
    need = px * 8 * 6 + (len(X) ** 2 * 8 * 4 if exact else len(X) * 8 * (LOO_NEIGHBOURS + 8) + 3 * 8 * _BATCH_ELEMENTS)
    if need > 0.5 * available_memory():
        raise ValueError(f"a {len(gx)} x {len(gy)} map at {spacing_mm:g} mm (a probed area of {np.ptp(X[:, 0]):.4g} x "
                         f"{np.ptp(X[:, 1]):.4g} mm) needs {need / 2**30:.1f} GiB, more than half the memory available; "
                         "map a region at a time")
    if hyper is None:
        if np.ptp(vals) == 0:
            hyper = GPHyper(float(vals[0]), 0.0, max(h, 1e-3), 0.0, float("nan"))
        else:
            hyper = fit_hyperparameters(X, vals)
    inside = hull_mask(X, gx, gy, margin)
    GX, GY = np.meshgrid(gx, gy)
    M = np.full(GX.shape, np.nan)
    S = np.full(GX.shape, np.nan) if std else None
    P = np.column_stack([GX[inside], GY[inside]])
    if hyper.amplitude == 0:
        M[inside] = hyper.mean
        if std:
            S[inside] = 0.0
        resid = vals - hyper.mean
    elif exact:
        M[inside] = posterior(hyper, X, vals, P, std=False)[0]
        if std:
            S[inside] = _coarse_std(hyper, X, vals, gx, gy, h)(P)
        resid = loo_residuals(hyper, X, vals)
    else:
        M[inside], sd = local_posterior(hyper, X, vals, P, std=std)
        if std:
            S[inside] = sd
        resid = local_loo_residuals(hyper, X, vals)
    # the samples' noise about the map, as a detector sees it: the robust spread of the
    # leave-one-out residuals (the silicone's own texture included, as on a lattice scan)
    sample_noise = float(robust_sigma(resid))
    meta = dict(metadata or {})
    how = "exact" if exact else f"local: each {2 * h:.3g} mm tile from its {min(NEIGHBOURS, len(X))} nearest points"
    meta.update(method=f"Gaussian-process posterior mean (Matern 5/2, constant mean, ML hyperparameters; {how})",
                gp_posterior="exact" if exact else "local", gp_neighbours=len(X) if exact else min(NEIGHBOURS, len(X)),
                gp_mean=hyper.mean, gp_amplitude=hyper.amplitude, gp_length_mm=hyper.length_mm,
                gp_noise=hyper.noise, sample_noise=sample_noise, gp_log_likelihood=hyper.log_likelihood,
                samples_used=int(len(X)), point_spacing_mm=h, margin_mm=margin, lattice_step_mm=float(lattice_step_mm),
                noise_sigma_n_per_mm=effective_noise(sample_noise, X, lattice_step_mm), smoothing=float("nan"),
                fallbacks=gp_fallbacks(X, vals, hyper, margin))
    if std:
        meta["std"] = S
    return StiffnessMap(gx, gy, M, meta)

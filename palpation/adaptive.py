"""Adaptive palpation: which lattice points to probe, chosen from the stiffness so far.

The plan is data, like the raster's: ``AdaptivePlan.next_step(history)`` is a pure
function of the measurements recorded so far, so a scan resumed after a crash replays
to the same next point and ends with the same probes as one never interrupted.

The strategy
------------
1. **Coarse pass.** A staggered pattern over the raster's lattice: rows ``c`` apart,
   points ``c`` apart along each row, every other row shifted by ``c/2``. Its covering
   radius (the farthest any field point lies from a probe) is ``5c/8``; with the default
   ``c`` of 0.8 times ``[detect] min_diameter_mm`` it is half that diameter, so every
   ball of the minimum size has a probe over it: no hole where one could hide.
2. **Level-set batches.** The stiffness is modelled as a Gaussian process
   (``maps.scattered``: Matern 5/2, hyperparameters by maximum marginal likelihood)
   fitted to every usable probe. The detection level is the silicone's level plus
   ``[detect] candidate_sigma`` of its spread, both from the coarse pass alone (median and
   robust sigma): the significance from which the detector calls a peak a candidate.
   A lattice point is *classified* when the posterior puts it on one side of the level
   with the configured confidence, to within ``eps`` (the eps-accurate level sets of
   Gotovos et al., IJCAI 2013), eps being the silicone's own spread: the level is not
   known better than that::

       z sigma(x) <= |mu(x) - h| + eps,   z = Phi^-1(confidence)

   Each batch takes the unprobed points of largest straddle score
   ``z sigma(x) - |mu(x) - h|`` (Bryan et al., NIPS 2005), one at a time, conditioning
   the posterior variance on each choice (it does not depend on the value to come), so
   a batch spreads along the level instead of piling on one spot.
3. **Short travel.** Each batch is ordered from the previous probe by nearest neighbour
   and 2-opt: the cost of a scan is stage time, not probe count.
   Only points within two covering radii of a probe that is not surely silicone (above
   ``h - eps``) are candidates: anywhere else the coarse pass has settled that no
   inclusion of the minimum size or larger lies (it would have raised a probe), however
   uncertain a stationary model is between the probes.
4. **Stop** when every unprobed lattice point is classified, or at the budget.
"""
from __future__ import annotations

import math

import numpy as np

from maps.robust import robust_sigma
from maps.scattered import posterior_covariance

from .plan import GridPlan, Plan, ProbeStep

#: probes chosen per Gaussian-process fit
BATCH = 8
#: the largest lattice an adaptive plan chooses from (each batch weighs every unprobed
#: point against every probe)
MAX_LATTICE = 100_000


def coarse_covering_radius(shape: tuple[int, int], c: int) -> float:
    """The farthest any point of an (ny, nx) lattice lies from the coarse pass of step
    ``c`` (``coarse_pattern``), in lattice steps: its covering radius on that lattice,
    edges and the rounding of an odd step's half-shift included."""
    from scipy.spatial import cKDTree
    ny, nx = shape
    J, I = np.mgrid[0:ny, 0:nx]
    return float(cKDTree(np.array(coarse_pattern(shape, c), float)).query(
        np.column_stack([J.ravel(), I.ravel()]).astype(float))[0].max())


def auto_coarse_step(min_diameter_mm: float, step_mm: float, shape: tuple[int, int] | None = None) -> float:
    """The coarse pass's step: the largest multiple of ``step_mm`` (at least two steps)
    whose pattern leaves no lattice point farther than half the smallest inclusion of
    interest from a probe, mm (a ball of that diameter anywhere has a probe over it).

    On the (ny, nx) lattice ``shape`` the covering radius is measured
    (``coarse_covering_radius``); without one, on a lattice of 8 x 8 coarse steps, away
    from edges. The staggered pattern's covering radius is about 5c/8, so the step is
    near 0.8 ``min_diameter_mm``; an odd step is allowed where it holds (a 4.5 mm ball
    gets a 3 mm pass on a 1 mm lattice, not the even 2 mm one).
    """
    half = 0.5 * min_diameter_mm / step_mm
    for c in range(max(2, int(math.floor(0.8 * min_diameter_mm / step_mm)) + 2), 2, -1):
        probe = shape if shape is not None else (8 * c + 1, 8 * c + 1)
        if coarse_covering_radius(probe, c) <= half + 1e-9:
            return step_mm * c
    return step_mm * 2


def coarse_pattern(shape: tuple[int, int], c: int) -> list[tuple[int, int]]:
    """The staggered coarse pass on an (ny, nx) lattice, as (row, column) in serpentine
    order: rows every ``c`` lattice steps (the last row kept on the far edge), columns
    every ``c`` on even rows (both ends kept) and midway between them on odd rows (the
    last row's ends kept as well)."""
    ny, nx = shape

    def spread(n):   # about every c from 0 to n - 1, both ends included
        m = max(1, int(math.ceil((n - 1) / c))) + 1 if n > 1 else 1
        return sorted(set(np.round(np.linspace(0, n - 1, m)).astype(int).tolist()))

    rows, base = spread(ny), spread(nx)
    mid = sorted(set(((np.array(base[:-1]) + np.array(base[1:])) // 2).tolist())) if len(base) > 1 else base
    out = []
    for r, j in enumerate(rows):
        cols = base if r % 2 == 0 else list(mid)
        if j == rows[-1] and r % 2:   # a shifted last row: its two corners too (the map reaches them)
            cols = sorted({0, *cols, nx - 1})
        out += [(j, i) for i in (cols if r % 2 == 0 else cols[::-1])]
    return out


class AdaptivePlan(Plan):
    """Adaptive palpation over the lattice of a raster ``GridPlan``.

    Parameters
    ----------
    x_mm, y_mm : (low, high)
        The scan region, mm (the raster's).
    step_mm : float
        The lattice step, mm; every probe lies on it.
    coarse_step_mm : float
        Step of the coarse pass, mm (a multiple of ``step_mm``; see ``auto_coarse_step``).
    budget : int
        The most probes, coarse pass included; 0 = the stopping rule alone.
    confidence : float
        Probability, in (0.5, 1), with which each unprobed point must be classified.
    level_sigma : float
        The detection level in robust sigmas of the coarse pass above its median.
    batch : int
        Probes chosen per Gaussian-process fit.
    """

    def __init__(self, x_mm, y_mm, step_mm: float, *, coarse_step_mm: float, budget: int = 0,
                 confidence: float = 0.95, level_sigma: float = 3.5, batch: int = BATCH):
        from scipy.stats import norm

        self.grid = GridPlan(x_mm, y_mm, step_mm, "raster")
        ny, nx = self.grid.shape
        if len(self.grid) > MAX_LATTICE:
            raise ValueError(f"[scan] strategy = \"adaptive\" on a {nx} x {ny} lattice ({len(self.grid):,} points) is over "
                             f"the {MAX_LATTICE:,} an adaptive plan chooses from: use a larger step_mm or a smaller region")
        c = int(round(coarse_step_mm / step_mm))
        if c < 1 or abs(c * step_mm - coarse_step_mm) > 1e-6 * step_mm:
            raise ValueError(f"[scan] coarse_step_mm = {coarse_step_mm:g} must be a whole multiple of step_mm = {step_mm:g}")
        if not 0.5 < confidence < 1:
            raise ValueError(f"[scan] confidence must be in (0.5, 1), got {confidence:g}")
        self.step_mm, self.coarse_step_mm = float(step_mm), float(coarse_step_mm)
        self.budget, self.confidence, self.level_sigma, self.batch = int(budget), float(confidence), float(level_sigma), int(batch)
        self.z = float(norm.ppf(confidence))
        self.coarse = [j * nx + i for j, i in coarse_pattern((ny, nx), c)]
        if self.budget and self.budget < len(self.coarse):
            raise ValueError(f"[scan] budget = {self.budget} is below the {len(self.coarse)} probes of the coarse pass "
                             f"(coarse_step_mm = {coarse_step_mm:g}): raise the budget or the coarse step")
        self.shape = self.grid.shape
        self._batches: list[list[int]] = [self.coarse]
        self._level: tuple[float, float, float] | None = None   # (h, eps, spread) from the coarse pass
        self._finished = False
        self.fits = 0          # Gaussian-process fits so far (replays on resume included)

    def __len__(self):
        return len(self.grid)

    def candidate_points(self):
        return self.grid.points

    @property
    def covering_radius_mm(self) -> float:
        """The coarse pass's covering radius on this lattice (``coarse_covering_radius``),
        mm: with the default step, at most half the smallest inclusion of interest."""
        if getattr(self, "_covering", None) is None:
            self._covering = coarse_covering_radius(self.shape, int(round(self.coarse_step_mm / self.step_mm)))
        return self._covering * self.step_mm

    @property
    def surface_radius_steps(self) -> int:
        """The surface is predicted from the probes within 1.25 coarse steps: a coarse
        probe's neighbours are a coarse step away (a raster's are one lattice step)."""
        return int(math.ceil(1.25 * self.coarse_step_mm / self.step_mm))

    @property
    def max_probes(self) -> int:
        """The most probes this plan can take: the budget, else the whole lattice."""
        return self.budget or len(self.grid)

    def probe_bounds(self, done: int) -> tuple[int, int]:
        """(fewest, most) probes still to take after ``done`` (the coarse pass comes
        first): the rest of the coarse pass, and the rest of ``max_probes``."""
        hi = max(self.max_probes - int(done), 0)
        return min(max(len(self.coarse) - int(done), 0), hi), hi

    @property
    def batches(self) -> list[list[int]]:
        """The batches chosen so far (the coarse pass first), lattice indices in probing order."""
        return [list(b) for b in self._batches]

    def level(self) -> tuple[float, float] | None:
        """(h, eps): the detection level and the classification tolerance, N/mm (None
        before the coarse pass is done)."""
        return None if self._level is None else self._level[:2]

    # -- the model -------------------------------------------------------------------

    @staticmethod
    def silicone(coarse_values) -> tuple[float, float] | None:
        """(b, spread): the silicone's stiffness and its robust spread (1.4826 MAD), N/mm,
        from the coarse pass's values (NaN where unusable); None with fewer than 4."""
        cv = np.asarray(coarse_values, float)
        cv = cv[np.isfinite(cv)]
        if len(cv) < 4:
            return None
        b = float(np.median(cv))
        return b, float(robust_sigma(cv - b)) or 1e-3 * abs(b) or 1e-12

    def hyperparameters(self, X, y, spread: float):
        """The stiffness process's hyperparameters (``maps.scattered``), by maximum marginal
        likelihood with two bounds a stationary fit needs when inclusions are rare: the
        noise at most the silicone's ``spread`` (else a lone stiff probe is explained as
        noise), the length scale at least the coarse pass's covering radius (the smallest
        inclusion's scale: a bump seen by one probe spreads its uncertainty around it)."""
        from maps.scattered import fit_hyperparameters
        return fit_hyperparameters(X, y, noise_max=spread, length_min_mm=self.covering_radius_mm)

    # -- the plan --------------------------------------------------------------------

    def next_step(self, history):
        """The next point given {index: stiffness (NaN when unusable)} of the points done."""
        while True:
            for b in self._batches:
                for i in b:
                    if i not in history:
                        x, y = self.grid.points[i]
                        return ProbeStep(int(i), float(x), float(y))
            if self._finished:
                return None
            new = self._choose(history)
            if not new:
                self._finished = True
                return None
            self._batches.append(new)

    def _choose(self, history) -> list[int]:
        """The next batch from the values of every batch so far (all in ``history``)."""
        known = [i for b in self._batches for i in b]
        vals = np.array([history[i] for i in known], float)
        P = self.grid.points
        if self._level is None:
            silicone = self.silicone(vals[: len(self.coarse)])
            if silicone is None:
                return []   # the coarse pass measured (almost) nothing: no model to plan on
            b, spread = silicone
            self._level = (b + self.level_sigma * spread, spread, spread)
        h, eps, spread = self._level
        room = (self.budget - len(known)) if self.budget else len(P)
        done = np.zeros(len(P), bool)
        done[known] = True
        cand = np.nonzero(~done)[0]
        ok = np.isfinite(vals)
        if room <= 0 or not len(cand) or ok.sum() < 4:
            return []
        X, y = P[np.array(known)[ok]], vals[ok]
        hyper = self.hyperparameters(X, y, spread)
        self.fits += 1
        # the coarse pass's guarantee settles the rest: a point farther than two covering
        # radii from every probe that is not surely silicone (above h - eps) lies on no
        # inclusion of the minimum size or larger (that one would have raised a probe)
        from scipy.spatial import cKDTree
        raised = X[y > h - eps]
        if not len(raised):
            return []
        near = np.isfinite(cKDTree(raised).query(P[cand], distance_upper_bound=2 * self.covering_radius_mm)[0])
        cand = cand[near]
        if not len(cand):
            return []
        mu, var, cross = posterior_covariance(hyper, X, y, P[cand])
        score = self.z * np.sqrt(var) - np.abs(mu - h)
        if not (score > eps).any():
            return []   # every unprobed point is classified
        chosen: list[int] = []
        U: list[np.ndarray] = []
        for _ in range(min(self.batch, room, len(cand))):
            score = self.z * np.sqrt(np.maximum(var, 0.0)) - np.abs(mu - h)
            score[chosen] = -np.inf
            j = int(np.argmax(score))
            if score[j] <= eps:
                break
            chosen.append(j)
            # condition the variance on a probe at j (no value needed): rank-one downdate
            c = cross(j)
            for u in U:
                c = c - u * u[j]
            u = c / math.sqrt(max(var[j], 0.0) + hyper.noise ** 2)
            U.append(u)
            var = var - u * u
        start = P[self._batches[-1][-1]]
        return [int(cand[j]) for j in _short_path(P[cand[chosen]], start, chosen)]


def _short_path(Q, start, labels) -> list[int]:
    """The order of ``labels`` (one per row of ``Q``, (k, 2) mm) for a short open path from
    ``start``: nearest neighbour, then 2-opt until no reversal shortens it. Deterministic
    (ties go to the lower position)."""
    k = len(Q)
    if k == 0:
        return []
    pts = np.vstack([np.asarray(start, float)[None, :], Q])
    D = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=-1)
    order, left = [0], set(range(1, k + 1))
    while left:
        last = order[-1]
        nxt = min(left, key=lambda q: (D[last, q], q))
        order.append(nxt)
        left.remove(nxt)
    improved = True
    while improved:
        improved = False
        for i in range(1, k):
            for j in range(i + 1, k + 1):
                a, b = order[i - 1], order[i]
                c = order[j]
                d = order[j + 1] if j + 1 <= k else None
                old = D[a, b] + (D[c, d] if d is not None else 0.0)
                new = D[a, c] + (D[b, d] if d is not None else 0.0)
                if new < old - 1e-12:
                    order[i:j + 1] = order[i:j + 1][::-1]
                    improved = True
    return [labels[q - 1] for q in order[1:]]

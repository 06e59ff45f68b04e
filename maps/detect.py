"""Inclusion detection in a stiffness scan, and scoring against simulation truth.

Method
------
Everything happens on the sample lattice (the scan grid), where the noise is the
measurement's own and independent from point to point; the smoothed map is used only
when no samples are given.

1. Background from the tissue alone. The silicone's stiffness is a smooth trend
   B(x, y) (a low-order Legendre polynomial, one degree per ``trend_mm`` of field,
   at most cubic) fitted with iterative 3-sigma clipping to the samples outside the
   candidate regions, which are masked and dilated (the approach of photutils'
   background estimation); four rounds of mask and fit (``_tissue``'s ``rounds``).
   The noise sigma is the robust spread of each sample's difference from its four
   neighbours, on the unmasked lattice (``maps.stiffness.noise_sigma``). Single-node
   stiff spots (the silicone's spikes: no neighbour shares their excess) are left out
   first.
2. Detection on significance. The relative excess C = k / B - 1 is matched-filtered
   with a bank of bump templates (``maps.bump``: balls of 3 to 13 mm at 0.5 to 3 mm
   depth), normalised for gaps; each template's output is its least-squares
   amplitude over its standard error, so the significance map S (best template) is
   in sigmas of the sample noise. Local maxima of S (``skimage.feature.peak_local_max``)
   are candidates; close ones are split by a watershed of the lightly smoothed excess
   from markers at those maxima (``skimage.segmentation.watershed``), and each segment
   is measured with ``skimage.measure.regionprops``.
3. Size and depth. The balls of each cluster of touching segments are fitted jointly
   with the bump model to the samples around them (``maps.bump.fit_balls``), giving
   centre, diameter and depth with standard errors.
4. A candidate whose significance reaches ``threshold_sigma`` and whose fitted
   diameter reaches ``min_diameter_mm`` (smaller ones are the silicone's stiff spots)
   is an inclusion; the rest are listed as candidates.

The signal is the stiffness map, or (``signal="modulus"``) the map's Hertz modulus
layer with the moduli of the samples. The detector works on the relative excess over
the tissue's background either way, but the two excesses differ in shape: a flat
probe's slope rises with its footprint over the thinned layer, a sphere's fitted
modulus with the thin-layer factor of its growing contact, f(sqrt(R d) / h), averaged
over the ramp's depths d. Each signal has its own calibrated bump table
(``BumpModel.stored(signal)``), so sizes and depths hold on either; the peak stays the
stiffness map's (N/mm), and the modulus's peak and background are given in kPa beside
it.

The thresholds and the bump model were tuned and calibrated on phantom seeds
1000-1099 (``benchmarks.calibrate_bump``); the benchmark and the tests score on
seeds 0-99 and on hand-placed phantoms.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from .bump import BumpModel, fit_balls
from .robust import robust_sigma
from .stiffness import StiffnessMap, layer_map, noise_sigma

CLIP_SIGMA = 3.0           # sigma clipping of the background fit (above it)
LOW_CLIP_SIGMA = 5.0       # ... and below it (only the silicone's own dips are there)
MASK_DILATE_MM = 1.5       # candidate regions are masked this far beyond their size
WINDOW_RING_MM = 3.0       # the matched filter fits a local constant this far beyond each template
TEMPLATE_DIAMETERS_MM = (3.0, 4.5, 6.5, 9.0, 13.0)
MIN_LATTICE = 7            # the smallest field (points a side) with tissue enough around a ball
TEMPLATE_DEPTHS_MM = (0.5, 1.0, 2.0, 3.0)


@dataclass(frozen=True)
class Inclusion:
    """A detected hard inclusion.

    center_mm : (x, y), the fitted ball centre, mm.
    diameter_mm, diameter_std_mm : the fitted ball diameter and its standard error, mm.
    peak_n_per_mm : highest stiffness over the ball, N/mm.
    contrast : peak / background there.
    area_mm2 : area of the fitted ball's outline, pi diameter^2 / 4, mm^2.
    snr : matched-filter significance, sigmas of the sample noise.
    depth_mm, depth_std_mm : the fitted depth (surface to the ball's top) and its
        standard error, mm.
    peak_kpa : highest Hertz modulus over the ball, kPa, when detected on the modulus
        (``contrast`` is then the modulus's); NaN otherwise.
    x_std_mm, y_std_mm : the standard errors of the fitted centre's x and y, mm (NaN in
        detections stored before they were).
    """

    center_mm: tuple[float, float]
    diameter_mm: float
    peak_n_per_mm: float
    contrast: float
    area_mm2: float
    snr: float = float("nan")
    diameter_std_mm: float = float("nan")
    depth_mm: float = float("nan")
    depth_std_mm: float = float("nan")
    peak_kpa: float = float("nan")
    x_std_mm: float = float("nan")
    y_std_mm: float = float("nan")

    def __repr__(self) -> str:
        d = "" if not math.isfinite(self.depth_mm) else f", depth {self.depth_mm:.2f} mm"
        e = "" if not math.isfinite(self.peak_kpa) else f", peak modulus {self.peak_kpa:.4g} kPa"
        return (f"Inclusion(centre ({self.center_mm[0]:.2f}, {self.center_mm[1]:.2f}) mm, "
                f"diameter {self.diameter_mm:.2f} mm{d}, peak {self.peak_n_per_mm:.3f} N/mm{e}, "
                f"contrast {self.contrast:.2f}, SNR {self.snr:.1f})")

    def to_dict(self) -> dict:
        d = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}
        d["center_mm"] = [float(v) for v in self.center_mm]
        return d


@dataclass(frozen=True)
class Candidate:
    """A peak that is not reported as an inclusion: centre (mm), significance (sigmas),
    fitted diameter and depth (mm) and why it was not kept."""

    center_mm: tuple[float, float]
    snr: float
    diameter_mm: float
    depth_mm: float
    reason: str

    def to_dict(self) -> dict:
        d = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}
        d["center_mm"] = [float(v) for v in self.center_mm]
        return d


@dataclass(frozen=True)
class DetectParams:
    """[detect] parameters.

    threshold_sigma : an inclusion's matched-filter significance must reach this many
        sigmas of the sample noise.
    candidate_sigma : peaks from this significance on are candidates (masked from the
        background, listed by ``palpation detect --candidates``); a threshold_sigma
        below it lowers it too.
    min_diameter_mm : a smaller fitted ball is a stiff spot of the silicone (the bump model is
        calibrated on balls from 3 mm), mm.
    max_diameter_mm, max_depth_mm : a fitted ball larger or deeper than these is the
        silicone's slow variation (the bump model is calibrated on balls of 3-15 mm
        at 0.5-3 mm), mm.
    trend_mm : the background trend gains one polynomial degree per this length of
        field (at most cubic), mm.
    background_mm : scale of the masked smoothing that follows the drift the trend
        cannot, mm.
    layer_mm : the sample's thickness over its rigid support, mm, for the bump model's
        thin-layer law (``BumpModel.with_layer``); 0 = not known, the model's own
        (``[sample] thickness_mm`` in a config).
    """

    threshold_sigma: float = 5.0
    candidate_sigma: float = 3.5
    min_diameter_mm: float = 3.0
    max_diameter_mm: float = 16.0
    max_depth_mm: float = 4.0
    trend_mm: float = 15.0
    background_mm: float = 5.0
    layer_mm: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{f.name} must be a finite number, got {v!r}")
        if self.threshold_sigma <= 0 or self.candidate_sigma <= 0:
            raise ValueError("threshold_sigma and candidate_sigma must be > 0")
        if self.min_diameter_mm < 0:
            raise ValueError(f"min_diameter_mm must be >= 0, got {self.min_diameter_mm}")
        if self.layer_mm < 0:
            raise ValueError(f"layer_mm must be a thickness >= 0 mm (0 = not known), got {self.layer_mm}")
        for name in ("trend_mm", "background_mm", "max_diameter_mm", "max_depth_mm"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.min_diameter_mm >= self.max_diameter_mm:
            raise ValueError(f"min_diameter_mm ({self.min_diameter_mm:g}) must be below max_diameter_mm "
                             f"({self.max_diameter_mm:g}), or nothing can ever be detected")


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


def _smooth_residual(R, free, sigma_c, scale_px):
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


def reading_order(incs: list) -> list:
    """Inclusions numbered as a picture of the map is read (maps are drawn with larger Y
    at the top): rows from the top down, each left to right. A row is the topmost ball
    not yet placed and every other one whose centre lies within half the larger of the
    two diameters (mm) below it, so balls at a slightly different Y still share a row.
    Deterministic: ties in Y go by X, in X by Y."""
    left = sorted(incs, key=lambda i: (-i.center_mm[1], i.center_mm[0]))
    out = []
    while left:
        top = left[0]

        def tol(i):
            d = max(top.diameter_mm, i.diameter_mm)
            return d / 2 if math.isfinite(d) else 0.0
        row = [i for i in left if top.center_mm[1] - i.center_mm[1] <= tol(i)]
        out += sorted(row, key=lambda i: (i.center_mm[0], -i.center_mm[1]))
        left = [i for i in left if all(i is not r for r in row)]
    return out


@dataclass
class DetectionResult:
    """What ``detect_inclusions`` found. Iterating, ``len`` and indexing go over the
    inclusions (in reading order, ``reading_order``), so it reads like the list it used to be.

    inclusions : list of Inclusion.
    candidates : list of Candidate (peaks not reported as inclusions, strongest first).
    background_n_per_mm : median of the background over the field, N/mm (NaN when
        detected on the modulus).
    noise_n_per_mm : sample noise sigma, N/mm (NaN when detected on the modulus).
    params : the DetectParams used.
    background : Background, callable B(x, y) (mm), in the signal's units.
    signal : "stiffness" or "modulus", what the balls were found in.
    background_kpa, noise_kpa : the modulus's background and noise, kPa (NaN when
        detected on the stiffness).
    fallbacks : list of str, each fallback the detection took, one line (a ball fitted
        to the lattice's values for want of probes under it); empty when none.
    """

    inclusions: list
    candidates: list
    background_n_per_mm: float
    noise_n_per_mm: float
    params: DetectParams
    background: Background | None = field(default=None, repr=False)
    signal: str = "stiffness"
    background_kpa: float = float("nan")
    noise_kpa: float = float("nan")
    fallbacks: list = field(default_factory=list)

    def __repr__(self) -> str:
        incs = "".join(f"\n  #{k + 1} {inc!r}" for k, inc in enumerate(self.inclusions))
        bg = (f"background {self.background_kpa:.4g} kPa, noise {self.noise_kpa:.3g} kPa (the modulus)"
              if self.signal == "modulus" else
              f"background {self.background_n_per_mm:.3f} N/mm, noise {self.noise_n_per_mm:.4f} N/mm")
        return f"DetectionResult({len(self.inclusions)} inclusion(s), {len(self.candidates)} candidate(s), {bg}){incs}"

    def __iter__(self):
        return iter(self.inclusions)

    def __len__(self):
        return len(self.inclusions)

    def __getitem__(self, i):
        return self.inclusions[i]

    def to_dict(self, candidates: bool = False) -> dict:
        def num(v):
            return None if not math.isfinite(v) else v
        out = {"background_n_per_mm": num(self.background_n_per_mm), "noise_n_per_mm": num(self.noise_n_per_mm),
               "signal": self.signal, "inclusions": [i.to_dict() for i in self.inclusions],
               "parameters": asdict(self.params)}
        if self.signal == "modulus":
            out.update(background_kpa=num(self.background_kpa), noise_kpa=num(self.noise_kpa))
        if candidates:
            out["candidates"] = [c.to_dict() for c in self.candidates]
        return out


# -- the lattice ---------------------------------------------------------------------

def lattice_from_samples(x, y, k, step):
    """Samples (n,) on a lattice of ``step`` mm (default their own) as a field: its x
    (nx,) and y (ny,) mm, the mean stiffness per node (ny, nx) N/mm (NaN where none)
    and the step, mm."""
    x = np.asarray(x, float).ravel()
    y = np.asarray(y, float).ravel()
    k = np.asarray(k, float).ravel()
    if not (x.shape == y.shape == k.shape):
        raise ValueError(f"samples: x, y and stiffness must have the same length, got {x.shape}, {y.shape}, {k.shape}")
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(k)
    if ok.sum() < 9:
        raise ValueError(f"samples: need at least 9 usable samples, got {int(ok.sum())}")
    x, y, k = x[ok], y[ok], k[ok]
    if step is None:
        from .stiffness import lattice_step
        step = min(lattice_step(x), lattice_step(y))
    x0, y0 = x.min(), y.min()
    ix = np.rint((x - x0) / step).astype(int)
    iy = np.rint((y - y0) / step).astype(int)
    acc = np.zeros((iy.max() + 1, ix.max() + 1))
    cnt = np.zeros_like(acc)
    np.add.at(acc, (iy, ix), k)
    np.add.at(cnt, (iy, ix), 1)
    Z = np.where(cnt > 0, acc / np.maximum(cnt, 1), np.nan)
    return x0 + step * np.arange(Z.shape[1]), y0 + step * np.arange(Z.shape[0]), Z, float(step)


def _lattice_from_map(m: StiffnessMap):
    h = float(m.metadata.get("lattice_step_mm", 1.0))
    sp = m.spacing_mm if len(m.x) > 1 else h
    n = max(1, int(round(h / sp)))
    return m.x[::n], m.y[::n], np.asarray(m.stiffness, float)[::n, ::n], float(sp * n)


# -- matched filter ------------------------------------------------------------------

def _templates(model: BumpModel, h: float):
    """(diameter, depth, g, window): each template on lattice offsets, and the window
    (template plus a ring of WINDOW_RING_MM) over which a local constant is fitted."""
    out = []
    for d in TEMPLATE_DIAMETERS_MM:
        for z in TEMPLATE_DEPTHS_MM:
            r = int(np.ceil((d / 2 + model.rho_mm + WINDOW_RING_MM) / h))
            o = h * np.arange(-r, r + 1)
            X, Y = np.meshgrid(o, o)
            g = model.excess(X.ravel(), Y.ravel(), [[0.0, 0.0, d, z]]).reshape(X.shape)
            win = (np.hypot(X, Y) <= r * h).astype(float)
            out.append((d, z, g * win, win))
    return out


def _filter(C, valid, sigma_c, templates):
    """Matched filter bank with a local background: at each node, each template and a
    constant are fitted by least squares to the valid nodes of its window. Returns the
    template amplitudes A (T, ny, nx) and their white-noise std W (from sigma_c).

    The local constant makes the filter blind to what the background trend left over
    (an offset across the window), at a small cost in noise."""
    from scipy import ndimage
    Cv = np.where(valid, C, 0.0)
    v = valid.astype(float)
    A = np.empty((len(templates),) + C.shape)
    W = np.empty_like(A)
    for t, (_, _, g, win) in enumerate(templates):
        s_gg = ndimage.correlate(v, g * g, mode="constant")
        s_g1 = ndimage.correlate(v, g, mode="constant")
        s_11 = ndimage.correlate(v, win, mode="constant")
        b_g = ndimage.correlate(Cv, g, mode="constant")
        b_1 = ndimage.correlate(Cv, win, mode="constant")
        det = s_11 * s_gg - s_g1 ** 2
        # the template must differ from a constant over the window (else its amplitude is
        # the constant's, and its significance a ratio of two vanishing numbers)
        ok = det > 0.05 * np.maximum(s_11 * s_gg, 1e-300)
        det = np.where(ok, det, np.inf)
        # the template's core must lie mostly on measured nodes (not off a corner)
        ok &= s_gg >= 0.5 * float(np.sum(g * g))
        A[t] = np.where(ok, (s_11 * b_g - s_g1 * b_1) / det, 0.0)
        W[t] = np.where(ok, sigma_c * np.sqrt(np.maximum(s_11, 0) / det), np.inf)
    return A, W


def _structure(A, W, valid, cores, templates):
    """The tissue's own fluctuation of each filter's output beyond the white noise.

    Inclusions only ever raise the stiffness, while the silicone's drift raises and
    lowers it alike; so the spread is measured on the lower half of each filter's
    output (robustly: 1.4826 x the median distance below the median), over nodes whose
    window does not touch a candidate's core, and the white part is taken out in
    quadrature. A filter with too few such nodes takes the largest value found."""
    from scipy import ndimage
    out = np.full(len(templates), np.nan)
    for t, (_, _, _, win) in enumerate(templates):
        touch = ndimage.correlate(cores.astype(float), win, mode="constant") / win.sum()
        clean = valid & (touch < 0.1)
        if clean.sum() < max(20, 2 * int(win.sum())):
            continue
        a = A[t][clean]
        med = np.median(a)
        low = med - a[a < med]
        spread = 1.4826 * float(np.median(low)) if len(low) else 0.0
        out[t] = np.sqrt(max(0.0, spread ** 2 - float(np.median(W[t][clean] ** 2))))
    return np.where(np.isfinite(out), out, np.nanmax(out) if np.isfinite(out).any() else 0.0)


def _significance(A, W, struct, valid):
    """(S, best): the best template's significance (sigmas of the white noise and the
    tissue's structure in quadrature) and its index."""
    Sall = A / np.sqrt(W ** 2 + struct[:, None, None] ** 2)
    best = np.argmax(Sall, axis=0)
    S = np.take_along_axis(Sall, best[None], 0)[0]
    S[~valid] = -np.inf
    return S, best


def _peaks(S, floor):
    from skimage.feature import peak_local_max
    img = np.where(np.isfinite(S), S, floor - 1)
    return peak_local_max(img, min_distance=1, threshold_abs=floor, exclude_border=False)


def _smoothed(C, valid):
    """C smoothed by a unit-node Gaussian over the valid nodes (normalised
    convolution), and the white-noise std factor of that mean."""
    from scipy import ndimage
    w = ndimage.gaussian_filter(valid.astype(float), 1.0, mode="constant")
    Cs = ndimage.gaussian_filter(np.where(valid, C, 0.0), 1.0, mode="constant") / np.maximum(w, 1e-9)
    return np.where(valid, Cs, 0.0), 1 / (2 * np.sqrt(np.pi))


def _disk_mask(shape, xs, ys, centres):
    """True within radius of each (x, y, radius) centre."""
    X, Y = np.meshgrid(xs, ys)
    m = np.zeros(shape, bool)
    for cx, cy, r in centres:
        m |= (X - cx) ** 2 + (Y - cy) ** 2 <= r * r
    return m


def _spikes(Z, valid, sigma):
    """Single-node stiff spots of the silicone: a node far (6 sigma) above its 5 x 5
    median whose four neighbours all stay below 15 % of its excess. The bump of a
    ball, even a small shallow one, spreads over its neighbours; these nodes are left
    out as if unmeasured."""
    from scipy import ndimage
    if not sigma > 0:
        return np.zeros(Z.shape, bool)
    F = np.where(valid, Z, np.median(Z[valid]))
    e = F - ndimage.median_filter(F, size=5, mode="nearest")
    nb = ndimage.maximum_filter(e, footprint=np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], bool), mode="nearest")
    return valid & (e > 6 * sigma) & (nb < 0.15 * e)


#: how far beyond the scanned area a fitted centre may lie (and at most a quarter diameter), mm
EDGE_MM = 1.0
#: the share of a fitted ball's disc that must lie in the scanned area: a ball centred on
#: the scan's corner has a quarter. With less, the fit extrapolates into the corner, where
#: the background's trend is least held; on inclusion-free calibration phantoms (seeds
#: 1060-1099) the only false detections were corner fits with 0.20-0.23 of their disc
#: inside, and every true one had all of it
MIN_INSIDE_SHARE = 0.25
#: ... and a ball fitted deeper than the model was calibrated for must have this share in
#: the scan (its centre inside): there the fit extrapolates the model in depth and the
#: background past the edge at once (on a crowded evaluation field a 3.7 mm ball fitted
#: 3.2 mm deep with 28 % of its disc inside was a corner's; no true ball of the
#: calibration phantoms came near: all had the whole disc inside)
MIN_INSIDE_SHARE_DEEP = 0.5


def inside_share(x0: float, y0: float, diameter: float, box) -> float:
    """The share of the disc of ``diameter`` centred at (x0, y0) that lies in ``box`` =
    (x_min, x_max, y_min, y_max), all mm: the disc sampled on a 64 x 64 midpoint grid."""
    r = diameter / 2.0
    u = (np.arange(64) + 0.5) / 64 * 2.0 - 1.0
    U, V = np.meshgrid(u, u)
    disc = U * U + V * V <= 1.0
    X, Y = x0 + r * U[disc], y0 + r * V[disc]
    return float(np.mean((X >= box[0]) & (X <= box[1]) & (Y >= box[2]) & (Y <= box[3])))


def _implausible(ball, p: DetectParams, box, model: BumpModel) -> str | None:
    """Why a fitted (x0, y0, diameter, depth) is no inclusion the model can vouch for."""
    x0, y0, d, z = ball
    if d > p.max_diameter_mm:
        return f"larger than max_diameter_mm: {d:.2f} mm > {p.max_diameter_mm:g} mm"
    if z > p.max_depth_mm:
        return f"deeper than max_depth_mm: {z:.2f} mm > {p.max_depth_mm:g} mm"
    # a ball centred on the scan's edge or corner shows enough of its bump to fit, and
    # fits within a fraction of a millimetre of it; a wide fit further out is the
    # background's edge
    m = min(d / 4, EDGE_MM)
    if not (box[0] - m <= x0 <= box[1] + m and box[2] - m <= y0 <= box[3] + m):
        return f"centre outside the scan: ({x0:.2f}, {y0:.2f}) mm"
    share = inside_share(x0, y0, d, box)
    if share < MIN_INSIDE_SHARE:
        return f"{share:.0%} of its disc in the scan, less than {MIN_INSIDE_SHARE:.0%} (a corner's fit)"
    if z > model.depth_range_mm[1] and share < MIN_INSIDE_SHARE_DEEP:
        return (f"deeper than the model's calibration: {z:.2f} mm > {model.depth_range_mm[1]:g} mm, with "
                f"{share:.0%} of its disc in the scan, less than {MIN_INSIDE_SHARE_DEEP:.0%} (an edge's fit)")
    return None


# -- the detector --------------------------------------------------------------------

#: what detection can run on
SIGNALS = ("stiffness", "modulus")


def detect_inclusions(m: StiffnessMap, params: DetectParams | None = None, *, samples=None, scattered=None,
                      model: BumpModel | None = None, signal: str = "stiffness", **overrides) -> DetectionResult:
    """Find hard inclusions in a stiffness scan (see the module docstring).

    Parameters
    ----------
    m : StiffnessMap
        The map (x (nx,), y (ny,) mm; stiffness (ny, nx) N/mm). Not modified.
    params : DetectParams, optional
        Keyword overrides of its fields are accepted (``threshold_sigma=6``).
    samples : (x, y, stiffness), optional
        The measured samples, each (n,) in mm, mm, N/mm (usable ones; non-finite are
        ignored). Strongly recommended: without them the map is read at its lattice
        nodes, and the map's smoothing flattens the faint bumps of deep balls.
    scattered : (x, y, stiffness), optional
        Samples off any lattice (imported probing records), each (n,): the candidates are
        found on the map (read at its ``lattice_step_mm`` with its
        ``noise_sigma_n_per_mm``, as ``maps.scattered`` sets them), and the balls are
        fitted to these samples, with the noise ``m.metadata["sample_noise"]``: the
        bump model describes the stiffness at a probed point, not a posterior's blur of
        it. Not with ``samples``.
    model : BumpModel, optional
        Bump model; default the stored calibration of the signal. ``params.layer_mm``, when given,
        sets its thickness; the result's parameters name the thickness used.
    signal : {"stiffness", "modulus"}
        What the balls are found in: the stiffness map, or its Hertz modulus layer
        (``m.metadata["modulus"]``, kPa, on its grid), ``samples`` then giving the moduli
        (kPa) of the points that have one. Not with ``scattered``. Its default model is the
        stored modulus table carried to the map's ``metadata["modulus_contact_mm"]``
        (``BumpModel.at_contact``) when the map has one.

    Returns
    -------
    DetectionResult
        Inclusions in reading order (reading_order: rows top to bottom, each left to right), sub-threshold candidates, the background and
        noise, and the parameters used.
    """
    if not isinstance(m, StiffnessMap):
        raise TypeError(f"m must be a StiffnessMap, got {type(m).__name__}")
    if signal not in SIGNALS:
        raise ValueError(f"signal must be one of {', '.join(map(repr, SIGNALS))}, got {signal!r}")
    if signal == "modulus":
        return _on_modulus(m, params, samples, scattered, model, overrides)
    p = params or DetectParams()
    if not isinstance(p, DetectParams):
        raise TypeError(f"params must be a DetectParams, got {type(p).__name__}")
    if overrides:
        unknown = set(overrides) - {f.name for f in fields(DetectParams)}
        if unknown:
            raise TypeError(f"unknown detection parameter(s): {', '.join(sorted(unknown))}")
        p = DetectParams(**{**asdict(p), **overrides})
    model = model or BumpModel.stored()
    if p.layer_mm > 0:
        model = model.with_layer(p.layer_mm)
    if math.isfinite(model.layer_mm):   # the result names the thickness it assumed
        p = replace(p, layer_mm=float(model.layer_mm))
    pts = None
    if scattered is not None:
        if samples is not None:
            raise ValueError("give samples (on a lattice) or scattered (off one), not both")
        if len(scattered) != 3:
            raise ValueError("scattered must be (x, y, stiffness)")
        px, py, pk = (np.asarray(v, float).ravel() for v in scattered)
        if not (px.shape == py.shape == pk.shape):
            raise ValueError(f"scattered: x, y and stiffness must have the same length, got {px.shape}, {py.shape}, "
                             f"{pk.shape}")
        ok = np.isfinite(px) & np.isfinite(py) & np.isfinite(pk)
        noise = float(m.metadata.get("sample_noise", float("nan")))
        if not np.isfinite(noise):
            raise ValueError("scattered samples need the map's sample noise (metadata['sample_noise']): build the "
                             "map with maps.scattered.build_scattered_map")
        if not noise > 0:
            raise ValueError("the samples show no noise about the map to measure a significance against (every "
                             "sample exactly on it: rounded or synthetic data?)")
        pts = (px[ok], py[ok], pk[ok], noise)
    elif samples is None and m.metadata.get("coordinates") == "surface":
        import warnings
        warnings.warn("a map of scattered points: give scattered=(x, y, stiffness) of its samples, so that the balls "
                      "are fitted to the probes (read_samples(path), its usable rows)", stacklevel=2)
    if samples is not None:
        if len(samples) != 3:
            raise ValueError("samples must be (x, y, stiffness)")
        xs, ys, Z, h = lattice_from_samples(*samples, m.metadata.get("lattice_step_mm"))
        sigma0 = None
    else:
        xs, ys, Z, h = _lattice_from_map(m)
        sigma0 = m.metadata.get("noise_sigma_n_per_mm")
    valid = np.isfinite(Z)
    if valid.sum() >= 9:
        valid &= ~_spikes(Z, valid, sigma0 or noise_sigma(Z))
    if valid.sum() < 9:
        raise ValueError(f"the map has only {int(valid.sum())} finite lattice values; need at least 9")
    X, Y = np.meshgrid(xs, ys)
    box = (float(xs[0]), float(xs[-1]), float(ys[0]), float(ys[-1]))
    degrees = tuple(int(min(3, (hi - lo) // p.trend_mm)) for lo, hi in ((box[0], box[1]), (box[2], box[3])))
    templates = _templates(model, h)
    floor = min(p.candidate_sigma, p.threshold_sigma)

    if min(Z.shape) < MIN_LATTICE:
        raise ValueError(f"a scan of {Z.shape[1]} x {Z.shape[0]} points is too small to tell an inclusion from the "
                         f"tissue around it: detection needs at least {MIN_LATTICE} x {MIN_LATTICE}")
    # 1. the tissue alone: mask what stands out of it, fit the background to the rest
    sigma = sigma0 or noise_sigma(Z)
    if not sigma > 0:
        raise ValueError("the samples' noise cannot be measured (no two neighbours differ): no significance to "
                         "detect on")
    background, mask = _tissue(Z, valid, X, Y, xs, ys, box, degrees, sigma, None, p, h)
    if not sigma0:   # the noise, now from the tissue's own nodes
        sigma = noise_sigma(np.where(mask, np.nan, Z)) or sigma
    notes = []   # the fallbacks of the last pass (DetectionResult.fallbacks)
    found = _find(Z, valid, X, Y, xs, ys, background, sigma, mask, templates, model, p, h, box, floor, pts, notes)
    # 2. again, with every ball found masked to its fitted edge (its faint rim included)
    discs = _disk_mask(Z.shape, xs, ys, [(f["ball"][0], f["ball"][1], f["ball"][2] / 2 + MASK_DILATE_MM)
                                         for f in found if f["reason"] is None])
    if discs.any():
        background, mask = _tissue(Z, valid, X, Y, xs, ys, box, degrees, sigma, discs, p, h)
        notes = []
        found = _find(Z, valid, X, Y, xs, ys, background, sigma, mask, templates, model, p, h, box, floor, pts, notes)
    B = background(X, Y)
    bref = float(np.median(B[valid]))

    # 3. classify and measure
    inclusions, candidates = [], []
    finite_map = np.isfinite(m.stiffness)
    MX, MY = np.meshgrid(m.x, m.y)
    for f in found:
        (x0, y0, d, z), std, snr = f["ball"], f["std"], f["snr"]
        if f["reason"]:
            candidates.append(Candidate((float(x0), float(y0)), snr, float(d), float(z), f["reason"]))
            continue
        near = finite_map & ((MX - x0) ** 2 + (MY - y0) ** 2 <= max(d / 2, h) ** 2)
        peak = float(np.max(m.stiffness[near])) if near.any() else float(np.nanmax(np.where(f["segment"], Z, np.nan)))
        b0 = float(background(x0, y0))
        inclusions.append(Inclusion((float(x0), float(y0)), float(d), peak, peak / b0 if b0 > 0 else float("inf"),
                                    float(np.pi * d * d / 4), snr, float(std[2]), float(z), float(std[3]),
                                    x_std_mm=float(std[0]), y_std_mm=float(std[1])))
    inclusions = reading_order(inclusions)
    candidates.sort(key=lambda c: -c.snr)
    return DetectionResult(inclusions, candidates, bref, float(sigma), p, background, fallbacks=notes)


def _on_modulus(m: StiffnessMap, params, samples, scattered, model, overrides) -> DetectionResult:
    """``detect_inclusions`` on the map's modulus layer: found and measured there, the
    peak also read on the stiffness map."""
    if scattered is not None:
        raise ValueError("signal 'modulus' is detected on a lattice of ramps (a raster scan): scattered points "
                         "(an import, an adaptive or sliding scan) are detected on their stiffness")
    try:
        field_map = layer_map(m, "modulus")   # its noise is measured, not the stiffness's
    except ValueError as exc:
        why = (" (the file has no stored map yet: palpation map builds it with its layers)"
               if m.metadata.get("map_source") == "samples" else "")
        raise ValueError(f"{exc}{why}; detect on the stiffness ([detect] signal = \"stiffness\", or --signal "
                         "stiffness)") from None
    field_map.metadata.pop("std", None)      # a lattice's samples: the detector measures the noise
    if model is None:   # the stored table, carried to this scan's contact size where the map says it
        model = BumpModel.stored("modulus")
        s = m.metadata.get("modulus_contact_mm")
        if isinstance(s, (int, float)) and math.isfinite(s) and s > 0:
            model = model.at_contact(float(s))
    res = detect_inclusions(field_map, params, samples=samples, model=model, **overrides)
    finite = np.isfinite(m.stiffness)
    MX, MY = np.meshgrid(m.x, m.y)
    incs = []
    for inc in res.inclusions:
        x0, y0 = inc.center_mm
        near = finite & ((MX - x0) ** 2 + (MY - y0) ** 2 <= (inc.diameter_mm / 2) ** 2)
        peak = float(np.max(m.stiffness[near])) if near.any() else float("nan")
        incs.append(replace(inc, peak_n_per_mm=peak, peak_kpa=inc.peak_n_per_mm))
    return replace(res, inclusions=incs, background_n_per_mm=float("nan"), noise_n_per_mm=float("nan"),
                   signal="modulus", background_kpa=res.background_n_per_mm, noise_kpa=res.noise_n_per_mm)


def _tissue(Z, valid, X, Y, xs, ys, box, degrees, sigma, extra, p: DetectParams, h: float, rounds: int = 4):
    """(Background, mask): the tissue's stiffness B(x, y), and the nodes that stand out of
    it (and ``extra``), iterated: B from the free nodes (a clipped low-order trend and
    the masked smoothing of the drift beyond it), then the mask: the relative excess
    above 2 noise sigmas where it reaches 4 somewhere (hysteresis thresholding, so the
    faint rim of a ball goes with its peak), dilated by MASK_DILATE_MM."""
    from scipy import ndimage
    from skimage.filters import apply_hysteresis_threshold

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
        corr = _smooth_residual(Z / trend(X, Y) - 1, free, sigma / bref, p.background_mm / h)
        background = Background(trend, xs, ys, corr)
    return background, mask


def _find(Z, valid, X, Y, xs, ys, background, sigma, mask, templates, model, p: DetectParams, h, box, floor,
          pts=None, notes=None):
    """The candidate balls: significance peaks of the matched filter, split by a watershed
    of the excess, each cluster of touching segments fitted jointly with the bump model
    (to the lattice's values, or to the scattered samples ``pts`` = (x, y, k, sigma)
    whose nearest node lies in the cluster's support).
    A list of dicts: ball (x0, y0, diameter, depth) mm, std, snr, segment (bool lattice
    mask), reason (None for an inclusion, else why not)."""
    from scipy import ndimage
    from skimage.measure import regionprops
    from skimage.segmentation import watershed

    B = background(X, Y)
    bref = float(np.median(B[valid]))
    sigma_c = sigma / bref
    C = Z / B - 1
    A, W = _filter(C, valid, sigma_c, templates)
    struct = _structure(A, W, valid, mask, templates)
    S, best = _significance(A, W, struct, valid)
    # strongest first; a weaker maximum within a quarter of a stronger one's template
    # diameter is the same bump (a broad template straddling two small balls must not
    # hide them: the fit sorts them out)
    pk = sorted(_peaks(S, floor).tolist(), key=lambda rc: -S[rc[0], rc[1]])
    kept = []
    for r, c in pk:
        if all(np.hypot(xs[c] - xs[c2], ys[r] - ys[r2]) > 0.25 * min(templates[best[r2, c2]][0], templates[best[r, c]][0])
               for r2, c2 in kept):
            kept.append((r, c))
    if not kept:
        return []
    Cs, f = _smoothed(C, valid)
    markers = np.zeros(Z.shape, int)
    for i, (r, c) in enumerate(kept):
        markers[r, c] = i + 1
    seg_mask = ((Cs > 2 * f * sigma_c) & valid) | mask & valid | (ndimage.binary_dilation(markers > 0) & valid)
    labels = watershed(-Cs, markers, mask=seg_mask)
    # each segment's excess-weighted centroid (as regionprops measures it) starts its fit;
    # when that lies beyond the template's radius of the peak (on a wide field a segment
    # reaches far over the silicone's own structure, whose excess pulls the centroid off
    # the ball, beyond the fit's reach), the centroid within that radius does
    R, Cc = np.mgrid[0:Z.shape[0], 0:Z.shape[1]]
    near = np.zeros(Z.shape, int)
    rad = {}
    for i, (r, c) in enumerate(kept):
        rad[i + 1] = 0.5 * templates[best[r, c]][0] / h
        near[(labels == i + 1) & ((R - r) ** 2 + (Cc - c) ** 2 <= rad[i + 1] ** 2)] = i + 1
    with np.errstate(invalid="ignore", divide="ignore"):
        excess = np.clip(Cs, 0, None)
        start = {rp.label: rp.centroid_weighted for rp in regionprops(labels, intensity_image=excess)}
        local = {rp.label: rp.centroid_weighted for rp in regionprops(near, intensity_image=excess)}
    for lab, (r, c) in list(start.items()):
        pr, pc = kept[lab - 1]
        if np.hypot(r - pr, c - pc) > rad[lab] and lab in local:
            start[lab] = local[lab]
    start = {k: v for k, v in start.items() if np.all(np.isfinite(v))}   # a segment with no excess: its marker
    clusters, n_cl = ndimage.label(labels > 0, structure=np.ones((3, 3)))
    fitted = {}
    groups, split = [], []
    for cl in range(1, n_cl + 1):
        members = [i for i in range(len(kept)) if clusters[kept[i][0], kept[i][1]] == cl]
        if members:
            parts = _split_cluster(members, kept)
            if len(parts) > 1:
                split.append(members)
            groups += [(part, clusters == cl if len(part) == len(members) else np.isin(labels, [i + 1 for i in part]))
                       for part in parts]
    for members, region in groups:
        support = ndimage.binary_dilation(region, iterations=max(1, int(round(2.0 / h)))) & valid
        data = _fit_data(support, X, Y, Z, B, sigma, xs, ys, h, background, pts, notes)
        guess = []
        for i in members:
            r, c = start.get(i + 1, kept[i])
            guess.append([xs[0] + h * float(c), ys[0] + h * float(r), *templates[best[kept[i]]][:2]])
        # a lone ball also starts from its segment's size (the disc of equal area): where
        # the map has a hole over the ball's top (a modulus map over a shallow ball, whose
        # ramps no Hertz contact explains) the templates, matched to the rim, come out small
        seg_d = [2.0 * h * math.sqrt(float((labels == members[0] + 1).sum()) / math.pi)] if len(members) == 1 else []
        fit = _fit_cluster(model, data, guess, seg_d)
        if len(members) > 1:
            # or one ball under the whole cluster: a ring of peaks around a hole is one
            # ball's rim, and one ball that explains the cluster about as well as several
            # is the simpler answer (Bayesian information criterion)
            one, d_one = _one_ball(model, data, [guess[j] for j in range(len(members))],
                                   np.isin(labels, [i + 1 for i in members]), excess, X, Y, h)
            if _bic(one, len(data[0])) < _bic(fit, len(data[0])):
                members, guess, fit, seg_d = members[:1], [list(one.params[0])], one, [d_one]
        for _ in range(3):
            # refit without the markers that converged on a stronger one's ball (members
            # are strongest first) and without fits no ball explains (they would bend
            # their neighbours'); the latter stay candidates. A fit no ball explains
            # absorbs no plausible one beside it: the plausible one stays, and the other
            # goes (on a modulus map's ring a deep misfit sat 2.8 mm from a 12.7 mm ball)
            P = fit.params
            bad = {j for j in range(len(members)) if _implausible(P[j], p, box, model)}
            drop = set()
            for a in range(len(members)):
                for b in range(a + 1, len(members)):
                    if np.hypot(*(P[a, :2] - P[b, :2])) < 0.25 * max(P[a, 2], P[b, 2]):
                        drop.add(a if a in bad and b not in bad else b)
            for j, i in enumerate(members):
                if j not in drop and j in bad:
                    fitted[i] = (P[j], fit.std[j], fit.ok)
                    drop.add(j)
            if not drop:
                break
            # the refit starts where this fit left each kept ball, a ball whose weaker
            # duplicates converged on it from the widest of them (the duplicates of one
            # ball come out smaller the further their marker sits from its centre)
            warm = {}
            for a in range(len(members)):
                if a in drop:
                    continue
                same = [a] + [b for b in drop - bad
                              if b > a and np.hypot(*(P[a, :2] - P[b, :2])) < 0.25 * max(P[a, 2], P[b, 2])]
                warm[a] = list(P[max(same, key=lambda j: P[j, 2])])
            members = [i for j, i in enumerate(members) if j not in drop]
            guess = [warm[j] for j in sorted(warm)]
            if not members:
                break
            fit = _fit_cluster(model, data, guess, seg_d if len(members) == 1 else ())
        for j, i in enumerate(members):
            fitted[i] = (fit.params[j], fit.std[j], fit.ok)
    for whole in split:   # markers of one ball fitted in two parts: the weaker goes, as within one fit
        alive = [i for i in sorted(whole) if i in fitted]   # (the markers are strongest first)
        for k, a in enumerate(alive):
            for b in alive[k + 1:]:
                if a in fitted and b in fitted:
                    pa, pb = np.asarray(fitted[a][0]), np.asarray(fitted[b][0])
                    if np.hypot(*(pa[:2] - pb[:2])) < 0.25 * max(pa[2], pb[2]):
                        del fitted[b]
    out = []
    for i, (r, c) in enumerate(kept):
        if i not in fitted:
            continue
        ball, std, ok = fitted[i]
        snr = float(S[r, c])
        reason = None
        # each reason names the limit and the value it rejected (the CLI and JSON show them)
        if snr < p.threshold_sigma:
            reason = f"below threshold_sigma: SNR {snr:.1f} < {p.threshold_sigma:g}"
        elif ball[2] < p.min_diameter_mm:
            reason = f"smaller than min_diameter_mm: {ball[2]:.2f} mm < {p.min_diameter_mm:g} mm"
        elif why := _implausible(ball, p, box, model):
            reason = why
        elif not ok:
            reason = "bump model fit failed"
        out.append({"ball": ball, "std": std, "snr": snr, "segment": labels == i + 1, "reason": reason})
    return out


#: a lone ball's fit also starts from these multiples of its template's diameter: the
#: templates are few (3-13 mm), and from the nearest one alone a fit on a sparse field (an
#: import every 4 mm, tests/test_import.py's seed 4) settled 0.8 mm off a 12.7 mm ball's centre
LONE_STARTS = (1.35, 0.75)


def _bic(fit, n: int) -> float:
    """The Bayesian information criterion of a fit to ``n`` samples: its chi-square plus
    ln(n) per parameter (four a ball and the background's scale); inf for a failed fit."""
    if not (fit.ok and np.isfinite(fit.chi2_red)):
        return math.inf
    k = 4 * len(fit.params) + 1
    return fit.chi2_red * max(1, n - k) + k * math.log(max(n, 2))


#: the most balls fitted jointly: a joint fit's cost grows with the cube of its balls (a
#: 36-ball cluster took 95 s, a 225-ball one over half an hour); a larger cluster of
#: touching segments (a crowded field) is fitted in parts of at most this many
MAX_JOINT_BALLS = 16


def _split_cluster(members: list, kept) -> list[list]:
    """``members`` (indices into the markers ``kept``, (row, col) each) in parts of at
    most ``MAX_JOINT_BALLS``, split across the longer side of their spread at its median
    until each part fits (a ball at a part's edge is then fitted without its neighbour
    over the edge: the price of finishing on a field of hundreds of touching balls)."""
    if len(members) <= MAX_JOINT_BALLS:
        return [members]
    rc = np.array([kept[i] for i in members], float)
    axis = int(np.argmax(np.ptp(rc, axis=0)))
    order = np.argsort(rc[:, axis], kind="stable")
    half = len(members) // 2
    return (_split_cluster([members[j] for j in order[:half]], kept)
            + _split_cluster([members[j] for j in order[half:]], kept))


def _one_ball(model, data, guess, segment, excess, X, Y, h: float):
    """(fit, start diameter): one ball fitted under a cluster of several markers, from
    the excess-weighted centroid of the cluster's segments (a ring's is its centre, where
    the markers on it are not), the disc of their area as its diameter, and the
    shallowest or the deepest of the markers' depths, whichever fits better."""
    w = np.where(segment, excess, 0.0)
    if not w.sum() > 0:
        w = segment.astype(float)
    cx, cy = float((w * X).sum() / w.sum()), float((w * Y).sum() / w.sum())
    d0 = 2.0 * h * math.sqrt(float(segment.sum()) / math.pi)
    z = np.asarray(guess, float)[:, 3]
    fits = [_fit_cluster(model, data, [[cx, cy, d0, float(z0)]], [d0]) for z0 in sorted({z.min(), z.max()})]
    return min(fits, key=lambda f: _bic(f, len(data[0]))), d0


def _fit_cluster(model, data, guess, sizes=()):
    """``fit_balls`` of a cluster; a lone ball from several starting diameters (multiples
    of its template's, and ``sizes`` mm), the best chi-square kept among the fits that
    land in the range the model was calibrated on (touching balls start from their own
    segments' sizes). Beyond that range a better chi-square is the background's slow
    variation fitted as a broad deep ball: on the inclusion-free calibration phantoms an
    unbounded choice added a 15.7 mm ball 3.7 mm deep at a field's edge."""
    fit = fit_balls(model, *data, guess)
    if len(guess) != 1:
        return fit
    (d_lo, d_hi), (_, z_hi) = model.diameter_range_mm, model.depth_range_mm
    starts = [guess[0][2] * f for f in LONE_STARTS] + [d for d in sizes if d_lo <= d <= d_hi]
    for d0 in starts:
        g = [list(guess[0][:2]) + [d0, guess[0][3]]]
        alt = fit_balls(model, *data, g)
        d, z = alt.params[0, 2], alt.params[0, 3]
        if alt.ok and d_lo <= d <= d_hi and z <= z_hi and (not fit.ok or alt.chi2_red < fit.chi2_red):
            fit = alt
    return fit


def _fit_data(support, X, Y, Z, B, sigma, xs, ys, h, background, pts, notes=None):
    """(x, y, k, background, sigma) the bump model is fitted to over ``support`` (the
    lattice's values where fewer than 6 probes lie under it: appended to ``notes``)."""
    if pts is None:
        return X[support], Y[support], Z[support], B[support], sigma
    px, py, pk, noise = pts
    c = np.rint((px - xs[0]) / h).astype(int)
    r = np.rint((py - ys[0]) / h).astype(int)
    on = (c >= 0) & (c < support.shape[1]) & (r >= 0) & (r < support.shape[0])
    sel = np.zeros(len(px), bool)
    sel[on] = support[r[on], c[on]]
    if sel.sum() < 6:   # too few probes under it to fit four numbers: the lattice's values
        if notes is not None:
            notes.append(f"the cluster near ({X[support].mean():.1f}, {Y[support].mean():.1f}) mm: {int(sel.sum())} "
                         f"probes under it (6 needed): fitted to the map's {int(support.sum())} lattice values")
        return X[support], Y[support], Z[support], B[support], sigma
    return px[sel], py[sel], pk[sel], background(px[sel], py[sel]), noise


# -- scoring -------------------------------------------------------------------------

def score(found, truth: list[dict], *, match_mm: float | None = None, region=None) -> dict:
    """Recall, precision, centre and diameter errors of detections against truth.

    A detection matches a true inclusion when its centre lies within that ball's radius
    (or ``match_mm``); each true ball matches at most one detection (greedy, nearest
    first). ``missed`` names each true ball without a detection, ``false`` each
    detection without a ball. Precision is None when nothing was detected, recall None
    when there is no true ball.

    Parameters
    ----------
    found : iterable of Inclusion (a DetectionResult is one)
    truth : list of dict with ``center_mm`` [x, y] and ``diameter_mm`` (``depth_mm``
        optional), mm.
    region : (x0, x1, y0, y1), optional
        The scanned area, mm: true balls centred outside it (beyond what the detector
        allows, ``EDGE_MM``) are not counted; ``outside`` says how many.
    """
    found = list(found)
    outside = 0
    if region is not None:
        x0, x1, y0, y1 = region
        def near(t):
            m = min(t["diameter_mm"] / 4, EDGE_MM)
            return x0 - m <= t["center_mm"][0] <= x1 + m and y0 - m <= t["center_mm"][1] <= y1 + m
        keep = [t for t in truth if near(t)]
        outside, truth = len(truth) - len(keep), keep
    pairs = []
    for i, t in enumerate(truth):
        for j, d in enumerate(found):
            dist = float(np.hypot(d.center_mm[0] - t["center_mm"][0], d.center_mm[1] - t["center_mm"][1]))
            lim = match_mm if match_mm is not None else t["diameter_mm"] / 2
            if dist <= lim:
                pairs.append((dist, i, j))
    pairs.sort()
    used_t, used_d, matches = set(), set(), []
    for dist, i, j in pairs:
        if i in used_t or j in used_d:
            continue
        used_t.add(i)
        used_d.add(j)
        mt = {"truth": i, "detection": j, "center_error_mm": dist,
              "diameter_error_mm": found[j].diameter_mm - truth[i]["diameter_mm"]}
        if "depth_mm" in truth[i] and math.isfinite(getattr(found[j], "depth_mm", float("nan"))):
            mt["depth_error_mm"] = found[j].depth_mm - truth[i]["depth_mm"]
        matches.append(mt)
    nt, nd, nm = len(truth), len(found), len(matches)

    def mean(key, f=lambda v: v):
        vals = [f(x[key]) for x in matches if key in x]
        return float(np.mean(vals)) if vals else None
    return {
        "recall": nm / nt if nt else None,
        "precision": nm / nd if nd else None,
        "true": nt, "detected": nd, "matched": nm, "outside": outside,
        "mean_center_error_mm": mean("center_error_mm"),
        "mean_diameter_error_mm": mean("diameter_error_mm"),
        "mean_abs_diameter_error_mm": mean("diameter_error_mm", abs),
        "matches": matches,
        "missed": [{"truth": i, **{k: truth[i][k] for k in ("center_mm", "diameter_mm", "depth_mm") if k in truth[i]}}
                   for i in range(nt) if i not in used_t],
        "false": [{"detection": j, "center_mm": [float(v) for v in found[j].center_mm],
                   "diameter_mm": float(found[j].diameter_mm)} for j in range(nd) if j not in used_d],
    }


# -- the scan file -------------------------------------------------------------------

#: the fields stored per detected inclusion, and their units (None: a pure number)
DETECTION_FIELDS = {"diameter_mm": "mm", "peak_n_per_mm": "N/mm", "contrast": None, "area_mm2": "mm^2", "snr": None,
                    "diameter_std_mm": "mm", "depth_mm": "mm", "depth_std_mm": "mm", "peak_kpa": "kPa",
                    "x_std_mm": "mm", "y_std_mm": "mm"}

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
   background estimation); four rounds of mask and fit (``tissue_background``'s ``rounds``).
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

Where each step lives: the background in ``maps.background``, the lattice and its
matched filter in ``maps.matched``, the candidates' segmentation, fits and
plausibility in ``maps.ballfit``; ``detect_inclusions`` here runs them (the fourth
step, the classification, is its own), and ``maps.scoring`` scores the result.

The thresholds and the bump model were tuned and calibrated on phantom seeds
1000-1099 (``benchmarks.calibrate_bump``); the benchmark and the tests score on
seeds 0-99 and on hand-placed phantoms.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from .background import MASK_DILATE_MM, Background, tissue_background
from .ballfit import Search, find_balls
from .bump import BumpModel
from .matched import Lattice, bump_templates, disk_mask, lattice_from_map, lattice_from_samples, spikes
from .scoring import score
from .stiffness import StiffnessMap, layer_map, noise_sigma

__all__ = ["Candidate", "DetectParams", "DetectionResult", "Inclusion", "detect_inclusions", "reading_order",
           "score", "SIGNALS", "DETECTION_FIELDS", "MIN_LATTICE"]

MIN_LATTICE = 7            # the smallest field (points a side) with tissue enough around a ball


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
        xs, ys, Z, h = lattice_from_map(m)
        sigma0 = m.metadata.get("noise_sigma_n_per_mm")
    valid = np.isfinite(Z)
    if valid.sum() >= 9:
        valid &= ~spikes(Z, valid, sigma0 or noise_sigma(Z))
    if valid.sum() < 9:
        raise ValueError(f"the map has only {int(valid.sum())} finite lattice values; need at least 9")
    lat = Lattice(Z, valid, xs, ys, h)
    X, Y, box = lat.X, lat.Y, lat.box
    degrees = tuple(int(min(3, (hi - lo) // p.trend_mm)) for lo, hi in ((box[0], box[1]), (box[2], box[3])))
    templates = bump_templates(model, h)
    floor = min(p.candidate_sigma, p.threshold_sigma)

    if min(Z.shape) < MIN_LATTICE:
        raise ValueError(f"a scan of {Z.shape[1]} x {Z.shape[0]} points is too small to tell an inclusion from the "
                         f"tissue around it: detection needs at least {MIN_LATTICE} x {MIN_LATTICE}")
    # 1. the tissue alone: mask what stands out of it, fit the background to the rest
    sigma = sigma0 or noise_sigma(Z)
    if not sigma > 0:
        raise ValueError("the samples' noise cannot be measured (no two neighbours differ): no significance to "
                         "detect on")
    background, mask = tissue_background(lat, degrees, sigma, None, p.background_mm)
    if not sigma0:   # the noise, now from the tissue's own nodes
        sigma = noise_sigma(np.where(mask, np.nan, Z)) or sigma
    search = Search(sigma, templates, model, p, floor, pts)
    notes = []   # the fallbacks of the last pass (DetectionResult.fallbacks)
    found = find_balls(lat, search, background, mask, notes)
    # 2. again, with every ball found masked to its fitted edge (its faint rim included)
    discs = disk_mask(Z.shape, xs, ys, [(f["ball"][0], f["ball"][1], f["ball"][2] / 2 + MASK_DILATE_MM)
                                         for f in found if f["reason"] is None])
    if discs.any():
        background, mask = tissue_background(lat, degrees, sigma, discs, p.background_mm)
        notes = []
        found = find_balls(lat, search, background, mask, notes)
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


# -- the scan file -------------------------------------------------------------------

#: the fields stored per detected inclusion, and their units (None: a pure number)
DETECTION_FIELDS = {"diameter_mm": "mm", "peak_n_per_mm": "N/mm", "contrast": None, "area_mm2": "mm^2", "snr": None,
                    "diameter_std_mm": "mm", "depth_mm": "mm", "depth_std_mm": "mm", "peak_kpa": "kPa",
                    "x_std_mm": "mm", "y_std_mm": "mm"}

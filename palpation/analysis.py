"""How a scan file's samples become its maps and inclusions: one place for the scan
engine, the import and every command.

A file's samples are of one ``SampleKind``, decided once (``sample_kind``) from the
file itself (an import's ``/entry@source``) and the strategy of the config it was made
with:

- ``LATTICE``, a raster scan: a smoothing spline on the sample lattice, detected on its
  samples (the stiffness, or the Hertz modulus of each ramp that has one);
- ``ADAPTIVE``, an adaptive scan's probes on its lattice; ``SLIDING``, a sliding scan's
  ramp estimates where each ramp was taken; ``IMPORTED``, probing records in the
  surface's own coordinates. These are scattered: the maps are Gaussian-process
  posteriors, candidates come from the posterior map and the balls are fitted to the
  points themselves; the modulus is not offered on them.

``analyse`` turns samples into an ``Analysis`` (the stiffness map, the surface height
map, the detections, and why there are none when there are none); ``finish_map`` stores
it in the file. ``detect_file`` runs the same detection on a file with other
parameters (``palpation detect``); ``file_detections`` gives what a picture or a report
shows: the detections the file stores, else those ``detect_file`` finds, else none and
why. Nothing here raises for a field too small to detect in: that is ``Analysis.reason``
(the map's ``no_detection`` attribute in the file), or ``BadInput`` from ``detect_file``.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

import maps
from maps import scanfile
from maps.scanfile import Status

from .errors import BadInput

#: the /entry@source of a file imported from probing records (its points are scattered)
IMPORTED = "probing import"


def is_imported(meta: dict) -> bool:
    """The file (its ``scanfile.read_meta``) was imported from probing records."""
    return meta.get("source") == IMPORTED


class SampleKind(str, Enum):
    """What a scan file's rows are, which decides how they are mapped and detected in."""

    LATTICE = "lattice"     # a raster scan's points on its grid
    ADAPTIVE = "adaptive"   # an adaptive scan's probes on its lattice
    SLIDING = "sliding"     # a sliding scan's ramps, each where it was taken
    IMPORTED = "imported"   # probing records, in the surface's coordinates

    @property
    def scattered(self) -> bool:
        """Mapped as a Gaussian-process posterior, balls fitted to the points."""
        return self is not SampleKind.LATTICE

    def describe(self) -> str:
        """Its rows in words, for messages ("the points of an adaptive scan")."""
        return {SampleKind.LATTICE: "a raster scan's lattice", SampleKind.ADAPTIVE: "the points of an adaptive scan",
                SampleKind.SLIDING: "the ramps of a sliding scan", SampleKind.IMPORTED: "an import's records"}[self]


def sample_kind(meta: dict, strategy: str) -> SampleKind:
    """The kind of a file's rows: its metadata (``scanfile.read_meta``) and the
    ``[scan] strategy`` of the config it was made with."""
    if is_imported(meta):
        return SampleKind.IMPORTED
    return {"adaptive": SampleKind.ADAPTIVE, "sliding": SampleKind.SLIDING}.get(strategy, SampleKind.LATTICE)


def file_kind(path, meta: dict | None = None) -> SampleKind:
    """``sample_kind`` of scan file ``path``: its own config's strategy, whatever config
    later gives the parameters."""
    from .stored import file_config
    meta = scanfile.read_meta(path) if meta is None else meta
    return sample_kind(meta, "raster" if is_imported(meta) else file_config(path, strict=False).scan.strategy)


def sample_points(samples: scanfile.Samples, kind: SampleKind) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) mm where each row's value belongs on the map: a sliding scan's ramps where
    they were taken (``Samples.places``); an import's rows are in the surface's own
    coordinates (their ``position`` is in the records' frame), every other row its
    planned point."""
    return samples.places if kind is SampleKind.SLIDING else (samples.x, samples.y)


@dataclass
class Analysis:
    """A file's samples analysed (``analyse``).

    stiffness_map : maps.StiffnessMap or None (fewer than 4 usable samples), N/mm.
    surface_map : the surface height's map, mm, or None.
    detections : maps.DetectionResult, or None when none could be looked for.
    reason : why there are no detections (``detections`` None), else None.
    """

    stiffness_map: object
    surface_map: object
    detections: object
    reason: str | None = None


def analyse(samples: scanfile.Samples, cfg, kind: SampleKind) -> Analysis:
    """The maps and detections of ``samples`` of ``kind`` with ``cfg``'s ``[map]`` and
    ``[detect]``: what the scan engine, ``palpation map`` and the import store."""
    if kind is SampleKind.LATTICE:
        return _lattice_analysis(samples, cfg)
    if kind is SampleKind.ADAPTIVE:
        return _adaptive_analysis(samples, cfg)
    u = samples.usable
    x, y = sample_points(samples, kind)
    imported = kind is SampleKind.IMPORTED
    # an import's surface: every finished point's height (a flagged one still touched it)
    z = (samples.done if imported else u) & np.isfinite(samples.surface_z)
    a = scattered_analysis((x[u], y[u], samples.stiffness[u]), (x[z], y[z], samples.surface_z[z]), cfg,
                           None if imported else {"strategy": "sliding", "estimates": int(u.sum())})
    if imported:   # a sliding scan's ramps carry no Hertz fit or hold
        modulus_layer(a.stiffness_map, samples, u, cfg)
        relaxation_layers(a.stiffness_map, samples, u)
    return a


def detect_samples(m, samples: scanfile.Samples, kind: SampleKind, cfg, params=None, *,
                   signal: str | None = None):
    """Detect in map ``m`` of ``samples`` of ``kind`` with ``params`` (default ``cfg``'s
    ``[detect]``) on ``signal`` (default ``[detect] signal``): on a lattice, the
    stiffness or the Hertz modulus (its layer, and the moduli of the usable points that
    have one); on scattered points, the stiffness, the balls fitted to the points.

    Returns a ``maps.DetectionResult``. ValueError (its message the reason) when the
    field cannot be detected in: a field too small or too flat (a partial scan's first
    rows too), the modulus asked of scattered points."""
    params = cfg.detect_params() if params is None else params
    signal = signal or cfg.detect.signal
    u = samples.usable
    if kind.scattered:
        if signal == "modulus":
            raise ValueError(f"detection on the modulus needs a raster scan's lattice of ramps; {kind.describe()} "
                             "are scattered and detected on their stiffness: use --signal stiffness")
        x, y = sample_points(samples, kind)
        return maps.detect_inclusions(m, params, scattered=(x[u], y[u], samples.stiffness[u]))
    v = samples.modulus if signal == "modulus" else samples.stiffness
    ok = u & np.isfinite(v)
    return maps.detect_inclusions(m, params, samples=(samples.x[ok], samples.y[ok], v[ok]), signal=signal)


def _detected(m, samples, kind, cfg) -> tuple[object, str | None]:
    """(detections, None), or (None, why there are none)."""
    try:
        return detect_samples(m, samples, kind, cfg), None
    except ValueError as exc:   # a scan too small, or too flat, to detect in: the map stands alone
        return None, str(exc)


def _lattice_analysis(samples: scanfile.Samples, cfg) -> Analysis:
    u = samples.usable
    m = found = height = why = None
    # a map never coarser than its samples (a fine scan step refines the default spacing)
    spacing = min(cfg.map.spacing_mm, cfg.scan.step_mm)
    if u.sum() >= 4:
        smoothing = None if cfg.map.smoothing < 0 else cfg.map.smoothing
        m = maps.build_map(samples.x[u], samples.y[u], samples.stiffness[u], spacing_mm=spacing,
                           smoothing=smoothing, step_mm=cfg.scan.step_mm)
        modulus_layer(m, samples, u, cfg, step_mm=cfg.scan.step_mm)
        relaxation_layers(m, samples, u, step_mm=cfg.scan.step_mm)
        if min(m.stiffness.shape) == 1:   # a finished single row or column: a profile, nothing to detect in
            why = ("a one-row (or one-column) scan gives a profile; detection needs a field of at least 7 x 7 "
                   "points")
        else:
            found, why = _detected(m, samples, SampleKind.LATTICE, cfg)
        z = u & np.isfinite(samples.surface_z)
        if z.sum() >= 4:
            try:
                height = maps.build_map(samples.x[z], samples.y[z], samples.surface_z[z],
                                        spacing_mm=spacing, step_mm=cfg.scan.step_mm)
            except ValueError as exc:   # the stiffness map stands without its height map
                m.metadata["surface_note"] = f"no surface height map: {exc}"
    else:
        why = f"{int(u.sum())} usable samples; a map needs 4"
    return _noted(Analysis(m, height, found, why))


def _noted(a: Analysis) -> Analysis:
    """The reason for no detections also on the map, where the file keeps it."""
    if a.reason is not None and a.stiffness_map is not None:
        a.stiffness_map.metadata["no_detection"] = a.reason
    return a


def scattered_analysis(stiffness, surface, cfg, metadata=None) -> Analysis:
    """The maps of scattered points (an import's records, a sliding scan's estimates):
    the stiffness posterior and its detections from ``stiffness`` = (x, y, k) and the
    surface height's posterior from ``surface`` = (x, y, z), each None with fewer than 4
    points; mm and N/mm.

    The posterior varies on the points' scale: its grid is no finer than a tenth of their
    spacing (the map's cost grows with pixels x points), on a step that divides the 1 mm
    at which the detector reads it.
    """
    from maps.scattered import build_scattered_map, nearest_spacing

    x, y, k = (np.asarray(a, float) for a in stiffness)
    m = found = height = None
    why = f"{len(x)} usable points; a map needs 4"
    h = nearest_spacing(np.column_stack([x, y])) if len(x) >= 2 else 1.0
    spacing = next((s for s in (0.1, 0.2, 0.25, 0.5, 1.0) if s >= min(max(cfg.map.spacing_mm, h / 10), 1.0)),
                   1.0)
    meta = {"coordinates": "surface", "spacing_requested_mm": float(cfg.map.spacing_mm)} if metadata is None else \
        {"spacing_requested_mm": float(cfg.map.spacing_mm), **metadata}
    if len(x) >= 4:
        m = build_scattered_map(x, y, k, spacing_mm=spacing, metadata=meta)
        try:   # found on the posterior map, the balls fitted to the points themselves
            found, why = maps.detect_inclusions(m, cfg.detect_params(), scattered=(x, y, k)), None
        except ValueError as exc:
            why = str(exc)
    zx, zy, zz = (np.asarray(a, float) for a in surface)
    if len(zx) >= 4:
        height = build_scattered_map(zx, zy, zz, spacing_mm=spacing, std=False, metadata=meta)
    return _noted(Analysis(m, height, found, why))


def _adaptive_analysis(samples: scanfile.Samples, cfg) -> Analysis:
    """An adaptive scan's maps: Gaussian-process posteriors on the raster's map grid (the
    stiffness's standard deviation beside it), with the hyperparameters the plan chose
    its probes by; detections found on the posterior map and fitted to the probes."""
    from maps.scattered import build_scattered_map
    from maps.stiffness import grid_axis

    from .planning import make_plan

    s = cfg.scan
    spacing = min(cfg.map.spacing_mm, s.step_mm)
    grid = (grid_axis(s.x_mm[0], s.x_mm[1], spacing), grid_axis(s.y_mm[0], s.y_mm[1], spacing))
    meta = {"strategy": "adaptive", "probes": int(samples.done.sum()), "lattice_points": int(len(samples.x))}
    u = samples.usable
    m = found = height = None
    why = f"{int(u.sum())} usable probes; a map needs 4 and the tissue's level"
    plan = make_plan(cfg)[0]
    silicone = plan.silicone(np.where(u, samples.stiffness, np.nan)[plan.coarse])
    if u.sum() >= 4 and silicone is not None:   # the plan's own model of the stiffness
        X = np.column_stack([samples.x[u], samples.y[u]])
        hyper = plan.hyperparameters(X, samples.stiffness[u], silicone[1])
        m = build_scattered_map(samples.x[u], samples.y[u], samples.stiffness[u], spacing_mm=spacing, grid=grid,
                                margin_mm=s.step_mm, hyper=hyper, metadata=meta)
        found, why = _detected(m, samples, SampleKind.ADAPTIVE, cfg)
        modulus_layer(m, samples, u, cfg)   # posteriors on its grid too
        relaxation_layers(m, samples, u)
    z = u & np.isfinite(samples.surface_z)
    if z.sum() >= 4:
        height = build_scattered_map(samples.x[z], samples.y[z], samples.surface_z[z], spacing_mm=spacing, grid=grid,
                                     margin_mm=s.step_mm, std=False, metadata=meta)
    return _noted(Analysis(m, height, found, why))


def map_config(path, cfg, kind: SampleKind, *, spacing_mm: float | None = None, smoothing: float | None = None):
    """``cfg`` with the map's spacing (mm) and smoothing (FITPACK s, (N/mm)^2) given for
    a rebuild of file ``path``'s map (``palpation map --spacing-mm, --smoothing``), each
    checked against what its samples of ``kind`` allow: a lattice's spacing no coarser
    than its step, a scattered map's no coarser than the detector's 1 mm, and smoothing
    for a lattice's spline only (a posterior's noise is fitted to the points). BadInput
    naming the flag otherwise."""
    import math
    if spacing_mm is not None:
        if not (math.isfinite(spacing_mm) and spacing_mm > 0):
            raise BadInput(f"--spacing-mm must be a positive spacing in mm, got {spacing_mm}")
        if kind is SampleKind.IMPORTED and spacing_mm > 1.0:
            raise BadInput(f"--spacing-mm {spacing_mm:g} is coarser than the 1 mm at which inclusions are "
                           "detected; use 1 or less")
        if kind is not SampleKind.IMPORTED and spacing_mm > cfg.scan.step_mm:
            raise BadInput(f"--spacing-mm {spacing_mm:g} is coarser than the scan's {cfg.scan.step_mm:g} mm "
                           f"step: the map would fall between measured points; use {cfg.scan.step_mm:g} or less")
        cfg = cfg.updated(map={"spacing_mm": spacing_mm})
    if smoothing is not None and kind.scattered:
        what = {SampleKind.IMPORTED: "an imported file's", SampleKind.ADAPTIVE: "an adaptive scan's",
                SampleKind.SLIDING: "a sliding scan's"}[kind]
        raise BadInput(f"{path}: --smoothing is for raster scans; {what} map is a Gaussian-process "
                       "posterior whose noise is fitted to the points")
    if smoothing is not None:
        if not (math.isfinite(smoothing) and smoothing >= 0):
            raise BadInput(f"--smoothing must be >= 0, got {smoothing}")
        cfg = cfg.updated(map={"smoothing": smoothing})
    return cfg


def check_map_size(samples: scanfile.Samples, cfg, path) -> None:
    """BadInput (naming ``path``) when the map of ``samples`` with ``cfg``'s spacing and
    every layer its samples would give is too large to build (``maps.stiffness.
    map_shape``): refused before anything is written."""
    from maps.stiffness import map_shape, sample_layers
    u = samples.usable
    if u.sum() >= 4:
        try:
            map_shape(samples.x[u], samples.y[u], min(cfg.map.spacing_mm, cfg.scan.step_mm), cfg.scan.step_mm,
                      layers=sample_layers(samples.modulus[u], samples.relax_time[u]))
        except ValueError as exc:
            raise BadInput(f"{path}: {exc}") from None


def modulus_layer(m, samples: scanfile.Samples, u, cfg, *, step_mm: float | None = None) -> None:
    """The Hertz modulus map on the stiffness map's grid, kPa, as ``m.metadata["modulus"]``
    (and a posterior's ``"modulus_std"``), from the points ``u`` that have one:
    ``mechanics_layer``'s rules; with a lattice's map (``step_mm`` given)
    ``"modulus_contact_mm"``, the tip's contact size at full indentation, sqrt(R D) mm
    (``maps.contact.contact_size_mm``), which carries the modulus bump table to this scan."""
    from maps.contact import contact_size_mm
    if m is None:
        return
    mechanics_layer(m, samples.x[u], samples.y[u], samples.modulus[u], name="modulus", what="a Hertz modulus",
                    step_mm=step_mm)
    if "modulus" in m.metadata and step_mm is not None:   # a lattice's map: what signal "modulus" detects on
        from .procedure import indentation_mm
        s = contact_size_mm(indentation_mm(samples, cfg.probe.depth_mm)[u], cfg.probe.tip_radius_mm)
        if np.isfinite(s):
            m.metadata["modulus_contact_mm"] = s


def relaxation_layers(m, samples: scanfile.Samples, u, *, step_mm: float | None = None) -> None:
    """The holds' relaxation time (s), relaxed-to-instant ratio and relaxed modulus (kPa)
    on the stiffness map's grid, where the scan held (``[probe] hold_s``)."""
    if m is None or not np.isfinite(samples.relax_time[u]).any() and not (samples.flags[u] & scanfile.RELAX_UNRESOLVED).any():
        return   # no hold: no layers, no notes
    for name, what in (("relax_time", "a resolved relaxation"), ("relaxed_ratio", "a relaxed ratio"),
                       ("relaxed_modulus", "a relaxed modulus")):
        mechanics_layer(m, samples.x[u], samples.y[u], getattr(samples, name)[u], name=name, what=what,
                        step_mm=step_mm, with_std=False)


def mechanics_layer(m, x, y, values, *, name: str, what: str, step_mm: float | None = None,
                    with_std: bool = True) -> None:
    """A per-point mechanical quantity (x, y mm; ``values`` NaN where a point has none)
    mapped on the stiffness map's grid as ``m.metadata[name]`` (and a posterior's
    ``name + "_std"`` when ``with_std``): built as the stiffness map was, a spline on a
    lattice (``step_mm``) or a Gaussian-process posterior (``step_mm`` None). Fewer than
    4 such points, or than half of the points: none, and ``name + "_note"`` says why."""
    from scipy.interpolate import RegularGridInterpolator

    from maps.scattered import build_scattered_map

    if m is None:
        return
    ok = np.isfinite(values)
    if ok.sum() < max(4, 0.5 * len(ok)):   # a sample that answers as a flat punch has a few moduli by chance
        m.metadata[f"{name}_note"] = (f"no {name} map: {int(ok.sum())} of {len(ok)} points have {what} (a map "
                                      f"needs 4 and half of them); see the samples' {name}")
        return
    x, y, v = np.asarray(x, float)[ok], np.asarray(y, float)[ok], np.asarray(values, float)[ok]
    try:
        if step_mm is None:
            e = build_scattered_map(x, y, v, spacing_mm=m.spacing_mm, grid=(m.x, m.y))
            m.metadata[name] = e.stiffness
            if with_std:
                m.metadata[f"{name}_std"] = e.metadata["std"]
            m.metadata.setdefault("fallbacks", []).extend(f"{name} layer: {s}" for s in e.metadata["fallbacks"])
            return
        e = maps.build_map(x, y, v, spacing_mm=m.spacing_mm, step_mm=step_mm)
    except ValueError as exc:   # too few, or too flat, to map: the samples keep their values
        m.metadata[f"{name}_note"] = f"no {name} map: {exc}"
        return
    if min(e.stiffness.shape) < 2:
        m.metadata[f"{name}_note"] = f"no {name} map: the points with {what} lie on one line"
        return
    m.metadata.setdefault("fallbacks", []).extend(f"{name} layer: {s}" for s in e.metadata["fallbacks"])
    if e.stiffness.shape == m.stiffness.shape and np.allclose(e.x, m.x) and np.allclose(e.y, m.y):
        m.metadata[name] = e.stiffness
        return
    # fewer points than the stiffness (some without a value): onto its grid
    X, Y = np.meshgrid(m.x, m.y)
    f = RegularGridInterpolator((e.y, e.x), e.stiffness, bounds_error=False, fill_value=np.nan)
    m.metadata[name] = f(np.column_stack([Y.ravel(), X.ravel()])).reshape(X.shape)


def finish_map(out, cfg, *, status=Status.COMPLETE, end=True, stored_by="palpation scan") -> Analysis:
    """Analyse scan file ``out``'s samples (``analyse``, their kind from the file and
    ``cfg``) and store the maps and detections with ``status`` in one atomic rewrite
    (``stored_by``: the command, kept with the detections). The caller holds the file's
    WriterLock."""
    kind = sample_kind(scanfile.read_meta(out), cfg.scan.strategy)
    a = analyse(scanfile.read_samples(out), cfg, kind)
    scanfile.store_results(out, status=status, end=end, stiffness_map=a.stiffness_map, surface_map=a.surface_map,
                           detections=a.detections, stored_by=stored_by)
    return a


@dataclass
class Detections:
    """What a file's map shows as its inclusions.

    found : the inclusions (a ``maps.DetectionResult`` when just detected, a list when
        read from the file), or None when none could be looked for.
    source : "stored" (the file's own ``/entry/inclusions``), "detected" (found now, as
        the engine finds them), or "none".
    reason : why there are none (``found`` is None), else None.
    """

    found: object
    source: str
    reason: str | None = None


def detect_file(path, cfg, params=None, *, signal: str | None = None, m=None, samples=None, meta=None):
    """Detect the inclusions of scan file ``path`` from its samples, with ``cfg``'s
    ``[detect]`` (``params`` overriding them) on ``signal`` (default ``[detect] signal``),
    as the scan engine detects them (``detect_samples``, the file's own kind).
    ``m``, ``samples``, ``meta``: the file's map, samples and metadata when the caller
    has them.

    Returns a ``maps.DetectionResult``. BadInput (one line, naming the file) when the
    file cannot be detected in: too few usable samples, the modulus asked of scattered
    points, or a field too small to tell an inclusion from the tissue."""
    meta = scanfile.read_meta(path) if meta is None else meta
    s = scanfile.read_samples(path) if samples is None else samples
    m = maps.load(path) if m is None else m
    u = s.usable
    if u.sum() < 9:
        raise BadInput(f"{path}: only {int(u.sum())} usable samples; detection needs at least 9")
    kind = file_kind(path, meta)
    try:
        if kind.scattered and m.metadata.get("map_source") == "samples":
            # no stored map (a scan stopped before its map phase): maps.load's stand-in is a
            # lattice spline, but scattered points are detected on their posterior, the map
            # the engine would store
            m = analyse(s, cfg, kind).stiffness_map
            if m is None:
                raise ValueError(f"{int(u.sum())} usable points give no map yet (a map needs 4 and the tissue's "
                                 "level); finish the scan with --resume")
        return detect_samples(m, s, kind, cfg, params, signal=signal)
    except ValueError as exc:   # a field too small, or too flat, to detect in
        raise BadInput(f"{path}: {exc}") from None


def file_detections(path, m=None, *, signal: str | None = None) -> Detections:
    """The inclusions a picture, a report or a comparison of ``path`` shows: those the
    file stores (``source`` "stored"); else found now by ``detect_file`` with the file's
    own ``[detect]`` (an import's: the defaults), on ``signal`` ("detected"); else none,
    with the reason ("none")."""
    from . import config
    from .stored import file_config
    m = maps.load(path) if m is None else m
    if m.inclusions is not None:
        return Detections(list(m.inclusions), "stored")
    meta = maps.read_meta(path)
    cfg = config.defaults() if is_imported(meta) else file_config(path, strict=False)
    try:
        return Detections(detect_file(path, cfg, signal=signal, m=m, meta=meta), "detected")
    except BadInput as exc:
        return Detections(None, "none", str(exc).split(": ", 1)[-1])

"""Spline stiffness maps from scattered samples (paper Fig. 15).

Method, against scipy's guidance: ``RectBivariateSpline`` (FITPACK ``regrid``) is the
fast smoothing spline but needs values on a full rectangular grid, and cannot take
gaps; ``RBFInterpolator`` takes scattered points, gaps and smoothing, but its cost
grows quadratically in the number of points unless ``neighbors`` is set. So: samples
are put on their lattice (the scan grid); lattice nodes without a usable sample, and
samples off any lattice, are filled by a local ``RBFInterpolator`` (thin-plate spline,
``neighbors=16``); then a smoothing ``RectBivariateSpline`` with s = m sigma^2 (m
values of noise sigma, FITPACK's own recommendation) is evaluated on the map grid.
sigma is measured from the data: the robust spread of each node's difference from the
mean of its four neighbours. Map points are NaN unless their nearest lattice node was
measured, or is a single gap between measured nodes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class StiffnessMap:
    """A stiffness map: x (nx,), y (ny,) in mm; stiffness (ny, nx) in N/mm, NaN where unmeasured."""

    x: np.ndarray
    y: np.ndarray
    stiffness: np.ndarray
    metadata: dict = field(default_factory=dict)
    inclusions: list | None = None
    background_n_per_mm: float | None = None

    @property
    def spacing_mm(self) -> float:
        return float(self.x[1] - self.x[0]) if len(self.x) > 1 else float("nan")


def _lattice_step(v):
    u = np.unique(np.round(v, 6))
    d = np.diff(u)
    d = d[d > 1e-6]
    return float(np.median(d)) if len(d) else 1.0


def noise_sigma(Z: np.ndarray) -> float:
    """Robust noise std of lattice values: 1.4826 MAD of z - mean(4 neighbours), scaled
    by 1/sqrt(1 + 1/4) (the residual's variance for white noise)."""
    c = Z[1:-1, 1:-1]
    nb = (Z[:-2, 1:-1] + Z[2:, 1:-1] + Z[1:-1, :-2] + Z[1:-1, 2:]) / 4
    r = (c - nb)[np.isfinite(c - nb)]
    if len(r) < 8:
        return 0.0
    return float(1.4826 * np.median(np.abs(r - np.median(r))) / np.sqrt(1.25))


def build_map(x, y, stiffness, *, spacing_mm: float = 0.1, smoothing: float | None = None,
              step_mm: float | None = None, metadata: dict | None = None) -> StiffnessMap:
    """Interpolate stiffness samples onto a regular map grid.

    Parameters
    ----------
    x, y : array_like, shape (n,)
        Sample positions, mm. Non-finite stiffness marks a gap.
    stiffness : array_like, shape (n,)
        N/mm.
    spacing_mm : float
        Map grid spacing, mm.
    smoothing : float, optional
        FITPACK s (sum of squared residuals allowed, (N/mm)^2). None: m sigma^2.
    step_mm : float, optional
        The sample lattice pitch; None infers it from the positions.

    Returns
    -------
    StiffnessMap
        With ``metadata["noise_sigma_n_per_mm"]`` and ``metadata["smoothing"]``.
    """
    from scipy.interpolate import RBFInterpolator, RectBivariateSpline

    x = np.asarray(x, float).ravel()
    y = np.asarray(y, float).ravel()
    k = np.asarray(stiffness, float).ravel()
    if not (x.shape == y.shape == k.shape):
        raise ValueError(f"x, y and stiffness must have the same length, got {x.shape}, {y.shape}, {k.shape}")
    if not (np.isfinite(spacing_mm) and spacing_mm > 0):
        raise ValueError(f"spacing_mm must be positive, got {spacing_mm}")
    if smoothing is not None and not (np.isfinite(smoothing) and smoothing >= 0):
        raise ValueError(f"smoothing must be >= 0, got {smoothing}")
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(k)
    if ok.sum() < 4:
        raise ValueError(f"need at least 4 usable samples for a map, got {int(ok.sum())}")
    xv, yv, kv = x[ok], y[ok], k[ok]
    h = float(step_mm) if step_mm else min(_lattice_step(xv), _lattice_step(yv))
    x0, y0 = xv.min(), yv.min()
    nx = int(round((xv.max() - x0) / h)) + 1
    ny = int(round((yv.max() - y0) / h)) + 1
    ix = np.rint((xv - x0) / h).astype(int)
    iy = np.rint((yv - y0) / h).astype(int)
    on_lattice = np.all(np.abs(xv - x0 - ix * h) < 1e-6 * h) and np.all(np.abs(yv - y0 - iy * h) < 1e-6 * h)
    xs = x0 + h * np.arange(nx)
    ys = y0 + h * np.arange(ny)
    Z = np.full((ny, nx), np.nan)
    measured = np.zeros((ny, nx), bool)
    if on_lattice:
        acc = np.zeros((ny, nx))
        cnt = np.zeros((ny, nx))
        np.add.at(acc, (iy, ix), kv)
        np.add.at(cnt, (iy, ix), 1)
        measured = cnt > 0
        Z[measured] = acc[measured] / cnt[measured]
    else:
        measured[iy.clip(0, ny - 1), ix.clip(0, nx - 1)] = True
    todo = ~measured if on_lattice else np.ones_like(measured)
    if todo.any():
        src = np.column_stack([xv, yv]) if not on_lattice else np.column_stack(
            [xs[np.nonzero(measured)[1]], ys[np.nonzero(measured)[0]]])
        vals = kv if not on_lattice else Z[measured]
        rbf = RBFInterpolator(src, vals, neighbors=min(16, len(vals)), kernel="thin_plate_spline",
                              smoothing=0.0 if on_lattice else 1e-3)
        jj, ii = np.nonzero(todo)
        Z[jj, ii] = rbf(np.column_stack([xs[ii], ys[jj]]))
    sigma = noise_sigma(np.where(measured, Z, np.nan))
    m = int(measured.sum())
    s = m * sigma ** 2 if smoothing is None else float(smoothing)
    kx, ky = min(3, nx - 1), min(3, ny - 1)
    spline = RectBivariateSpline(ys, xs, Z, kx=ky, ky=kx, s=s)
    xf = x0 + spacing_mm * np.arange(int(np.floor((xs[-1] - x0) / spacing_mm + 1e-9)) + 1)
    yf = y0 + spacing_mm * np.arange(int(np.floor((ys[-1] - y0) / spacing_mm + 1e-9)) + 1)
    M = spline(yf, xf)
    # inside: measured nodes, and single gaps with measured nodes on both sides (an
    # interior flagged point); never beyond the measured area's edge
    pad = np.pad(measured, 1)
    lr = pad[1:-1, :-2] & pad[1:-1, 2:]
    ud = pad[:-2, 1:-1] & pad[2:, 1:-1]
    inside_node = measured | lr | ud
    jn = np.rint((yf - y0) / h).astype(int).clip(0, ny - 1)
    inn = np.rint((xf - x0) / h).astype(int).clip(0, nx - 1)
    inside = inside_node[np.ix_(jn, inn)]
    M[~inside] = np.nan
    meta = dict(metadata or {})
    meta.update(noise_sigma_n_per_mm=sigma, smoothing=s, lattice_step_mm=h, samples_used=int(ok.sum()),
                method="RectBivariateSpline on the sample lattice (RBF gap fill)")
    return StiffnessMap(xf, yf, M, meta)


def _write_nxdata(f, group: str, signal: str, m: StiffnessMap, units: str, long_name: str):
    """/entry/<group> as NXdata: @signal, @axes, @*_indices, @units on every dataset."""
    e = f["entry"]
    if group in e:
        del e[group]
    g = e.create_group(group)
    g.attrs["NX_class"] = "NXdata"
    g.attrs["signal"] = signal
    g.attrs["axes"] = ["y", "x"]
    g.attrs["y_indices"] = 0
    g.attrs["x_indices"] = 1
    d = g.create_dataset(signal, data=m.stiffness, compression="gzip", shuffle=True)
    d.attrs["units"] = units
    d.attrs["long_name"] = long_name
    g.create_dataset("x", data=m.x).attrs.update({"units": "mm", "long_name": "stage X (mm)"})
    g.create_dataset("y", data=m.y).attrs.update({"units": "mm", "long_name": "stage Y (mm)"})
    for k, v in m.metadata.items():
        if isinstance(v, (int, float, str, np.integer, np.floating)):
            g.attrs[k] = v


def write_map(f, m: StiffnessMap):
    """/entry/map: the stiffness map (N/mm), the file's default plot."""
    _write_nxdata(f, "map", "stiffness", m, "N/mm", "stiffness (N/mm)")
    f["entry"].attrs["default"] = "map"
    f.attrs["default"] = "entry"


def write_surface(f, m: StiffnessMap):
    """/entry/surface: the measured surface height, as the stage Z of contact (mm), a map
    built like the stiffness map (its values in ``m.stiffness``)."""
    _write_nxdata(f, "surface", "surface_z", m, "mm", "stage Z of the surface (mm)")


def _read_nxdata(f, path, group: str, signal: str) -> StiffnessMap:
    from .scanfile import ScanFileError
    g = f[f"entry/{group}"]
    for name in (signal, "x", "y"):
        if name not in g:
            raise ScanFileError(f"{path}: /entry/{group}/{name} is missing")
    k, x, y = g[signal][...], g["x"][...], g["y"][...]
    if x.ndim != 1 or y.ndim != 1 or k.shape != (len(y), len(x)):
        raise ScanFileError(f"{path}: /entry/{group}/{signal} has shape {k.shape}, expected (ny, nx) = "
                            f"({len(y)}, {len(x)})")
    meta = {k_: (v.tolist() if hasattr(v, "tolist") else v) for k_, v in g.attrs.items()
            if k_ not in ("NX_class", "signal", "axes", "x_indices", "y_indices")}
    return StiffnessMap(x, y, k, meta)


def read_map(f, path) -> StiffnessMap:
    return _read_nxdata(f, path, "map", "stiffness")


def read_surface(f, path) -> StiffnessMap:
    """/entry/surface as a StiffnessMap whose values are surface Z, mm."""
    return _read_nxdata(f, path, "surface", "surface_z")

"""What a map hides, as arrays: its uncertainty, a line through it, the height's departure
from its plane, and the exact edge of a scattered map's probed area.

``map_std`` gives a map's standard deviation: a Gaussian-process map's posterior standard
deviation as stored, or a lattice spline's fit uncertainty, rebuilt from the samples
(``maps.stiffness.spline_std``). ``section`` cuts a map (and its standard deviation)
along one line. ``fit_plane`` and ``plane_departure`` take the least-squares plane out of
a height map. ``probed_outline`` is the polygon a scattered map is masked to (the points'
convex hull grown by the margin, ``maps.scattered.hull_mask``), so that a picture can clip
the map to it instead of to its pixels. :mod:`maps.plots` draws them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .stiffness import StiffnessMap, build_map

#: the map layers ``map_std`` knows, with their sample field and standard deviation layer
_STD_LAYERS = {"stiffness": "std", "modulus": "modulus_std"}


def is_scattered(m: StiffnessMap) -> bool:
    """Whether ``m`` is a Gaussian-process map of scattered points (an import, an adaptive
    or sliding scan: ``maps.scattered``), not a lattice spline."""
    return str(m.metadata.get("method", "")).startswith("Gaussian-process")


def map_std(m: StiffnessMap, samples=None, quantity: str = "stiffness") -> tuple[np.ndarray, str]:
    """The standard deviation of map ``m``'s ``quantity`` ("stiffness", N/mm, or "modulus",
    kPa) on its grid, and how it was found (one line).

    A Gaussian-process map carries its posterior standard deviation (``metadata["std"]``,
    ``"modulus_std"``). A lattice spline map stores none; given the file's ``samples``
    (``maps.read_samples``) it is rebuilt as the map was built (same points, spacing,
    lattice step and smoothing) with ``build_map(..., std=True)``: the noise measured
    from the data carried through the fit (``maps.stiffness.spline_std``, an upper bound).
    NaN where the map is.

    Raises
    ------
    ValueError
        One line saying why there is none (no samples given, no such layer, a rebuild
        that does not reproduce the stored map's grid) and what carries one.
    """
    if quantity not in _STD_LAYERS:
        raise ValueError(f"quantity must be one of {', '.join(_STD_LAYERS)}, got {quantity!r}")
    values = m.stiffness if quantity == "stiffness" else m.metadata.get("modulus")
    if not (isinstance(values, np.ndarray) and values.shape == m.stiffness.shape):
        raise ValueError(m.metadata.get("modulus_note") or "the map has no modulus layer")
    S = m.metadata.get(_STD_LAYERS[quantity])
    if isinstance(S, np.ndarray) and S.shape == m.stiffness.shape:
        how = ("posterior standard deviation of the Gaussian-process map" if is_scattered(m)
               else m.metadata.get("std_method", "the map's standard deviation as stored"))
        return np.where(np.isfinite(values), S, np.nan), how
    if is_scattered(m):
        raise ValueError(f"the Gaussian-process map holds no {quantity} standard deviation (built without it)")
    if samples is None:
        raise ValueError("a lattice spline map stores no standard deviation: give its samples to rebuild it")
    u = samples.usable
    step = m.metadata.get("lattice_step_mm")
    if quantity == "stiffness":
        x, y, v = samples.x[u], samples.y[u], samples.stiffness[u]
        smoothing = m.metadata.get("smoothing")
        smoothing = float(smoothing) if smoothing is not None and np.isfinite(smoothing) else None
    else:   # the modulus layer is built with the default smoothing (palpation.analysis.mechanics_layer)
        ok = u & np.isfinite(samples.modulus)
        x, y, v, smoothing = samples.x[ok], samples.y[ok], samples.modulus[ok], None
    spacing = m.spacing_mm if np.isfinite(m.spacing_mm) else 0.1
    e = build_map(x, y, v, spacing_mm=spacing, smoothing=smoothing, step_mm=step, std=True)
    S = e.metadata["std"]
    if e.stiffness.shape != m.stiffness.shape or not (np.allclose(e.x, m.x) and np.allclose(e.y, m.y)):
        if quantity == "stiffness":
            raise ValueError(f"the spline rebuilt from the samples is on a {e.stiffness.shape[1]} x "
                             f"{e.stiffness.shape[0]} grid, not the stored map's {len(m.x)} x {len(m.y)}: "
                             "rebuild the map (palpation map) first")
        from scipy.interpolate import RegularGridInterpolator   # fewer points: onto the stiffness's grid
        X, Y = np.meshgrid(m.x, m.y)
        f = RegularGridInterpolator((e.y, e.x), S, bounds_error=False, fill_value=np.nan)
        S = f(np.column_stack([Y.ravel(), X.ravel()])).reshape(X.shape)
    return np.where(np.isfinite(values), S, np.nan), e.metadata["std_method"]


def std_map(m: StiffnessMap, samples=None, quantity: str = "stiffness") -> StiffnessMap:
    """``map_std`` as a map of its own (the values' units; ``metadata["quantity"]`` says
    which, ``"std_method"`` how it was found), on ``m``'s grid."""
    S, how = map_std(m, samples, quantity)
    keep = {k: v for k, v in m.metadata.items() if k in ("lattice_step_mm", "coordinates", "axes")}
    keep.update(quantity=quantity, std_method=how)
    return StiffnessMap(m.x, m.y, S, keep)


def section(m: StiffnessMap, *, x: float | None = None, y: float | None = None) -> StiffnessMap:
    """The line through map ``m`` at stage ``x`` (a column, along Y) or ``y`` (a row, along
    X), mm: a one-column or one-row map of its values, linear between the two grid lines
    either side of it (exactly the grid line's values on one), NaN where either is. Its
    standard deviation (``metadata["std"]``, when ``m`` has one) is cut the same way.

    Raises ValueError (naming the value and the map's range) when the line misses the
    map, or when not exactly one of ``x``, ``y`` is given."""
    if (x is None) == (y is None):
        raise ValueError("give exactly one of x (a line along Y) or y (a line along X)")
    along_x = y is not None
    axis, name, at = (m.y, "Y", y) if along_x else (m.x, "X", x)
    at = float(at)
    lo, hi = float(axis[0]), float(axis[-1])
    tol = 1e-9 * max(1.0, abs(lo), abs(hi))
    if not (np.isfinite(at) and lo - tol <= at <= hi + tol):
        raise ValueError(f"{name} = {at:.10g} mm is outside the map ({name} {lo:g} to {hi:g} mm)")
    at = float(np.clip(at, lo, hi))
    j = int(np.clip(np.searchsorted(axis, at, side="right") - 1, 0, max(len(axis) - 2, 0)))
    if len(axis) == 1:
        j, w = 0, 0.0
    else:
        w = (at - axis[j]) / (axis[j + 1] - axis[j])
        if abs(w) < 1e-9:
            w = 0.0
        elif abs(w - 1) < 1e-9:
            j, w = j + 1, 0.0
        if j == len(axis) - 1:   # on the last line
            j, w = j - 1, 1.0

    def cut(A):
        A = np.asarray(A, float) if along_x else np.asarray(A, float).T
        if len(axis) == 1:
            return A[0]
        if w == 0.0:
            return A[j].copy()
        if w == 1.0:
            return A[j + 1].copy()
        return (1 - w) * A[j] + w * A[j + 1]

    keep = {k: v for k, v in m.metadata.items() if k in ("lattice_step_mm", "coordinates", "axes", "quantity",
                                                         "std_method")}
    S = m.metadata.get("std")
    if isinstance(S, np.ndarray) and S.shape == m.stiffness.shape:
        # the two lines' errors are correlated over the fit's length: (1 - w) s0 + w s1, their
        # fully correlated combination, bounds the interpolated value's
        keep["std"] = cut(S)[None, :] if along_x else cut(S)[:, None]
    v = cut(m.stiffness)
    if along_x:
        return StiffnessMap(np.asarray(m.x, float), np.array([at]), v[None, :], keep)
    return StiffnessMap(np.array([at]), np.asarray(m.y, float), v[:, None], keep)


@dataclass(frozen=True)
class Plane:
    """A least-squares plane z = slope_x x + slope_y y + offset (x, y mm; z in the heights'
    units, mm), fitted to ``points`` heights."""

    slope_x: float
    slope_y: float
    offset: float
    points: int

    def __call__(self, x, y):
        return self.slope_x * np.asarray(x, float) + self.slope_y * np.asarray(y, float) + self.offset

    @property
    def tilt_deg(self) -> float:
        """The angle between the plane and the XY plane, degrees (heights in mm)."""
        return float(np.degrees(np.arctan(np.hypot(self.slope_x, self.slope_y))))


def fit_plane(x, y, z) -> Plane:
    """The least-squares plane through the heights ``z`` at ``x``, ``y`` (mm; non-finite
    values skipped). Points on one line (a one-row scan) determine its slope along the
    line only: the plane through the least-squares line, level across it. ValueError
    with fewer than 2 distinct places."""
    x, y, z = (np.asarray(a, float).ravel() for a in (x, y, z))
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    n = int(ok.sum())
    x0, y0 = (float(x[ok].mean()), float(y[ok].mean())) if n else (0.0, 0.0)
    D = np.column_stack([x[ok] - x0, y[ok] - y0])
    if n < 2 or not np.abs(D).max() > 0:
        raise ValueError(f"a plane needs heights at 2 places at least, got {n} height(s) at "
                         f"{len(np.unique(D, axis=0)) if n else 0}")
    if np.linalg.matrix_rank(D, tol=1e-9 * np.abs(D).max()) < 2:   # on one line: its slope along it
        d = np.linalg.svd(D, full_matrices=False)[2][0]
        (a, c), *_ = np.linalg.lstsq(np.column_stack([D @ d, np.ones(n)]), z[ok], rcond=None)
        sx, sy = a * d[0], a * d[1]
    else:
        (sx, sy, c), *_ = np.linalg.lstsq(np.column_stack([D, np.ones(n)]), z[ok], rcond=None)
    return Plane(float(sx), float(sy), float(c - sx * x0 - sy * y0), n)


def plane_departure(h: StiffnessMap, plane: Plane | None = None) -> tuple[np.ndarray, Plane]:
    """The height map ``h`` (``h.stiffness``, mm) less its plane: (ny, nx) mm, NaN where
    ``h`` is, and the plane (default the least-squares plane over its valid values)."""
    X, Y = np.meshgrid(h.x, h.y)
    Z = np.asarray(h.stiffness, float)
    plane = fit_plane(X, Y, Z) if plane is None else plane
    return Z - plane(X, Y), plane


def probed_outline(x, y, margin_mm: float, *, arc_points: int = 16) -> np.ndarray:
    """The edge of the area a scattered map covers (``maps.scattered.hull_mask``): the
    convex hull of the points (x, y mm) with each side moved out by ``margin_mm``; for
    points on one line the band within the margin of it, its ends rounded. A closed
    polygon (k, 2) mm, counter-clockwise, its first vertex repeated last."""
    from scipy.spatial import ConvexHull, QhullError
    P = np.column_stack([np.asarray(x, float).ravel(), np.asarray(y, float).ravel()])
    P = P[np.isfinite(P).all(axis=1)]
    if len(P) == 0:
        raise ValueError("no points to outline")
    margin = float(margin_mm)
    try:
        hull = ConvexHull(P)
    except QhullError:   # collinear (or one point): a stadium about the segment
        c = P.mean(axis=0)
        d = P - c
        u, _, _ = np.linalg.svd(d.T @ d)
        axis = u[:, 0]
        t = d @ axis
        a, b = c + t.min() * axis, c + t.max() * axis
        r = max(margin, 1e-9)
        ang = np.arctan2(axis[1], axis[0])
        cap1 = b + r * np.column_stack([np.cos(th := np.linspace(ang - np.pi / 2, ang + np.pi / 2, arc_points)),
                                        np.sin(th)])
        cap0 = a + r * np.column_stack([np.cos(th + np.pi), np.sin(th + np.pi)])
        poly = np.vstack([cap1, cap0])
        return np.vstack([poly, poly[:1]])
    V = P[hull.vertices]                 # counter-clockwise in 2-D
    E = np.roll(V, -1, axis=0) - V       # side i: V[i] -> V[i + 1]
    n = np.column_stack([E[:, 1], -E[:, 0]]) / np.hypot(E[:, 0], E[:, 1])[:, None]   # outward
    n_prev = np.roll(n, 1, axis=0)       # the side arriving at V[i]
    # each corner where its two sides, moved out, meet: n . d = margin for both normals
    d = margin * (n_prev + n) / (1 + np.einsum("ij,ij->i", n_prev, n))[:, None]
    poly = V + d
    return np.vstack([poly, poly[:1]])


def fill_nearest(Z) -> np.ndarray:
    """``Z`` (ny, nx) with each NaN replaced by its nearest finite pixel's value: a map
    drawn clipped to a polygon that cuts its edge pixels keeps no blank stair within it
    (for drawing only)."""
    from scipy import ndimage
    Z = np.asarray(Z, float)
    bad = ~np.isfinite(Z)
    if not bad.any() or bad.all():
        return Z.copy()
    idx = ndimage.distance_transform_edt(bad, return_distances=False, return_indices=True)
    return Z[tuple(idx)]

"""Two maps of one sample compared: the difference map B - A on their common region,
how much of it the maps' uncertainty explains, and their detections matched one to one.

B is resampled onto A's grid: A's nodes inside the overlap of the two maps' extents get
B's map there by bilinear interpolation of its grid (``RegularGridInterpolator``, the
evaluation ``palpation.run`` puts one layer onto another map's grid with); a node whose
neighbours in B include an unmeasured (NaN) one is unmeasured in B. The detections are
paired by the Hungarian assignment (``scipy.optimize.linear_sum_assignment``) on their
centre distance, within a gate (``match_gate_mm``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .stiffness import StiffnessMap

#: the smallest gate of a match, mm: the detector's smallest ball (3 mm across) has a
#: radius of 1.5 mm while its centre may be off by up to about 1 mm in each scan
MIN_GATE_MM = 3.0
#: the coverage factor of the uncertainty: |B - A| within K_SIGMA sqrt(sA^2 + sB^2)
K_SIGMA = 2.0


def match_gate_mm(diameter_a_mm: float, diameter_b_mm: float) -> float:
    """The largest centre distance (mm) at which two detections are the same ball: the
    larger of ``MIN_GATE_MM`` and the larger ball's radius.

    Why: two detections of one ball in two scans lie a fraction of its radius apart
    (the detector's centre errors are 0.1-1 mm), while two different balls, which do
    not overlap, lie at least the sum of their radii apart, more than the larger
    radius: within the gate the smaller ball's centre lies inside the larger's disc.
    A whole diameter (the gate a touching pair would pass) would pair a ball missed in
    one scan with its neighbour 2 mm away in the other. The 3 mm floor keeps the
    smallest balls, whose radius is near the centre error, matchable; two 3 mm balls
    2 mm apart still lie 5 mm apart, beyond it."""
    d = max(v for v in (diameter_a_mm, diameter_b_mm, 0.0) if math.isfinite(v))
    return max(MIN_GATE_MM, 0.5 * d)


@dataclass(frozen=True)
class Match:
    """One detection of A paired with one of B.

    a, b : indices into the comparison's ``inclusions_a`` and ``inclusions_b``.
    dx_mm, dy_mm : B's centre minus A's, mm.
    distance_mm : their centre distance, mm.
    diameter_difference_mm : B's fitted diameter minus A's, mm.
    gate_mm : the gate the pair was within (``match_gate_mm``), mm.
    """

    a: int
    b: int
    dx_mm: float
    dy_mm: float
    distance_mm: float
    diameter_difference_mm: float
    gate_mm: float

    def to_dict(self) -> dict:
        return {"a": self.a, "b": self.b, "dx_mm": self.dx_mm, "dy_mm": self.dy_mm, "distance_mm": self.distance_mm,
                "diameter_difference_mm": _num(self.diameter_difference_mm), "gate_mm": self.gate_mm}


@dataclass
class Comparison:
    """Map B against map A on their common region.

    Attributes
    ----------
    region_mm : tuple of float
        (x0, x1, y0, y1), the overlap of the two maps' extents (their first and last
        grid nodes), mm.
    x, y : ndarray, shapes (nx,), (ny,)
        A's grid nodes inside the region, mm.
    difference : ndarray, shape (ny, nx)
        B - A, in the maps' unit (N/mm; kPa for two modulus maps); NaN where either map
        is unmeasured.
    sigma : ndarray, shape (ny, nx), or None
        The combined standard uncertainty sqrt(sA^2 + sB^2) per pixel, same unit; None
        when a map carries no uncertainty at all.
    k : float
        The coverage factor: a pixel is within the uncertainty when |B - A| <= k sigma.
    pixels : int
        Pixels measured in both maps (finite ``difference``).
    mean_difference, rms_difference : float
        Mean and root mean square of the difference over those pixels, same unit.
    within_share : float or None
        Share (0..1) of those pixels within k sigma; None when ``sigma`` is None.
    uncertainty : str
        What sA and sB are (a per-pixel posterior std, or a map's stored sample noise).
    sigma_a, sigma_b : float or None
        The scalar standard deviation used for a map without a per-pixel std (its sample
        noise), same unit; None where a per-pixel std was used or none is known.
    inclusions_a, inclusions_b : list of Inclusion
        The detections compared.
    matches : list of Match
        Pairs of one detection of A and one of B (the Hungarian assignment within the
        gate), in A's order.
    unmatched_a, unmatched_b : list of int
        Indices (from 0) of the detections without a partner inside the common region.
    outside_a, outside_b : list of int
        Indices of those outside it, which the other scan could not have seen.
    unit : str
        The maps' unit ("N/mm", or "kPa").
    notes : list of str
        What a reader should know (coordinates that differ between the maps).
    """

    region_mm: tuple
    x: np.ndarray
    y: np.ndarray
    difference: np.ndarray
    sigma: np.ndarray | None
    k: float
    pixels: int
    mean_difference: float
    rms_difference: float
    within_share: float | None
    uncertainty: str
    sigma_a: float | None
    sigma_b: float | None
    inclusions_a: list
    inclusions_b: list
    matches: list
    unmatched_a: list
    unmatched_b: list
    unit: str = "N/mm"
    notes: list = field(default_factory=list)
    outside_a: list = field(default_factory=list)
    outside_b: list = field(default_factory=list)

    @property
    def spacing_mm(self) -> float:
        """The grid spacing of the difference map (A's), mm."""
        return _spacing(self.x, self.y)

    def to_dict(self) -> dict:
        """JSON-ready: the figures, the matches and the unmatched detections (the arrays
        left out)."""
        return {"region_mm": [float(v) for v in self.region_mm], "pixels": self.pixels,
                "grid": {"nx": len(self.x), "ny": len(self.y), "spacing_mm": self.spacing_mm},
                "unit": self.unit, "mean_difference": self.mean_difference, "rms_difference": self.rms_difference,
                "k": self.k, "within_share": self.within_share, "uncertainty": self.uncertainty,
                "sigma_a": self.sigma_a, "sigma_b": self.sigma_b,
                "inclusions_a": [i.to_dict() for i in self.inclusions_a],
                "inclusions_b": [i.to_dict() for i in self.inclusions_b],
                "matches": [m.to_dict() for m in self.matches],
                "unmatched_a": list(self.unmatched_a), "unmatched_b": list(self.unmatched_b),
                "outside_a": list(self.outside_a), "outside_b": list(self.outside_b), "notes": list(self.notes)}


def _num(v):
    return float(v) if math.isfinite(v) else None


def _spacing(x, y) -> float:
    for axis in (x, y):
        if len(axis) > 1:
            return float(axis[1] - axis[0])
    return float("nan")


def _unit(m) -> str:
    return "kPa" if m.metadata.get("quantity") == "modulus" else "N/mm"


def _per_pixel_std(m) -> np.ndarray | None:
    s = m.metadata.get("std")
    return s if isinstance(s, np.ndarray) and s.shape == m.stiffness.shape else None


def _sample_noise(m) -> float | None:
    """The map's stored noise of one sample: a posterior's fitted ``sample_noise``, a
    lattice spline's ``noise_sigma_n_per_mm``; None when it has neither."""
    for key in ("sample_noise", "noise_sigma_n_per_mm"):
        v = m.metadata.get(key)
        if isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v >= 0:
            return float(v)
    return None


def _extent(m) -> tuple[float, float, float, float]:
    return float(m.x[0]), float(m.x[-1]), float(m.y[0]), float(m.y[-1])


def _check(m, name: str) -> None:
    K = np.asarray(m.stiffness)
    if K.ndim != 2 or K.shape != (len(m.y), len(m.x)):
        raise ValueError(f"{name}: the map's values have shape {K.shape}, not (ny, nx) = ({len(m.y)}, {len(m.x)})")
    if min(K.shape) < 2:
        raise ValueError(f"{name}: is a line scan (a map of one {'row' if K.shape[0] == 1 else 'column'}); compare "
                         "needs two maps of an area")


def compare_maps(a: StiffnessMap, b: StiffnessMap, *, inclusions_a=None, inclusions_b=None, k: float = K_SIGMA,
                 gate_mm: float | None = None, names=("A", "B")) -> Comparison:
    """Compare map ``b`` with map ``a`` of the same sample: the difference B - A on A's
    grid inside their common region, and their detections matched one to one.

    Parameters
    ----------
    a, b : StiffnessMap
        Two 2-D maps of one quantity (stiffness, N/mm; or two modulus maps, kPa) in one
        frame, mm. Their grids may differ: B is interpolated onto A's nodes.
    inclusions_a, inclusions_b : list of Inclusion, optional
        The detections to match; default each map's own ``inclusions`` (none: ``[]``).
    k : float
        Coverage factor of the uncertainty (default 2).
    gate_mm : float, optional
        The largest centre distance of a match, mm; default per pair
        ``match_gate_mm`` (the larger of 3 mm and the larger ball's radius).
    names : (str, str)
        What the error messages call the two maps (their files).

    Returns
    -------
    Comparison
        ``difference`` (ny, nx) on A's nodes in the region, its mean and rms, the share
        within ``k`` sqrt(sA^2 + sB^2) where sA, sB are each map's per-pixel ``std``
        (``metadata["std"]``: a Gaussian-process posterior's), or, for a map without
        one, its stored sample noise (``uncertainty`` says which); the matches.

    Raises
    ------
    ValueError
        A line map, maps of different quantities, no common region (the extents do not
        overlap, or no node is measured in both), a bad ``k`` or ``gate_mm``; the
        message names the map(s) by ``names``.
    """
    from scipy.interpolate import RegularGridInterpolator

    na, nb = names
    _check(a, na)
    _check(b, nb)
    qa, qb = a.metadata.get("quantity", "stiffness"), b.metadata.get("quantity", "stiffness")
    if qa != qb:
        raise ValueError(f"{na} is a {qa} map ({_unit(a)}) and {nb} a {qb} map ({_unit(b)}): compare needs two maps "
                         "of one quantity")
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"k must be a positive coverage factor, got {k}")
    if gate_mm is not None and not (math.isfinite(gate_mm) and gate_mm > 0):
        raise ValueError(f"gate_mm must be a positive distance in mm, got {gate_mm}")
    ea, eb = _extent(a), _extent(b)
    region = (max(ea[0], eb[0]), min(ea[1], eb[1]), max(ea[2], eb[2]), min(ea[3], eb[3]))
    spans = (f"{na} spans X {ea[0]:g}..{ea[1]:g}, Y {ea[2]:g}..{ea[3]:g} mm and {nb} X {eb[0]:g}..{eb[1]:g}, "
             f"Y {eb[2]:g}..{eb[3]:g} mm")
    tol = 1e-9 * max(1.0, *map(abs, ea + eb))
    ix = np.nonzero((a.x >= region[0] - tol) & (a.x <= region[1] + tol))[0]
    iy = np.nonzero((a.y >= region[2] - tol) & (a.y <= region[3] + tol))[0]
    if region[0] > region[1] + tol or region[2] > region[3] + tol or len(ix) < 1 or len(iy) < 1:
        raise ValueError(f"{na} and {nb} have no common region: {spans}; compare two scans of one area")
    x, y = a.x[ix], a.y[iy]
    A = np.asarray(a.stiffness, float)[np.ix_(iy, ix)]
    Y, X = np.meshgrid(y, x, indexing="ij")
    at = np.column_stack([np.clip(Y.ravel(), b.y[0], b.y[-1]), np.clip(X.ravel(), b.x[0], b.x[-1])])

    def on_a(values):   # a layer of B at A's nodes (the clip: A's nodes within rounding of B's edge)
        f = RegularGridInterpolator((np.asarray(b.y, float), np.asarray(b.x, float)), np.asarray(values, float),
                                    method="linear", bounds_error=False, fill_value=np.nan)
        return f(at).reshape(Y.shape)

    B = on_a(b.stiffness)
    D = B - A
    ok = np.isfinite(D)
    D[~ok] = np.nan
    pixels = int(ok.sum())
    if pixels == 0:
        raise ValueError(f"{na} and {nb} have no common region: their extents overlap in X {region[0]:g}..{region[1]:g}, "
                         f"Y {region[2]:g}..{region[3]:g} mm, but no point there is measured in both; compare two "
                         "scans of one area")
    d = D[ok]
    unit = _unit(a)
    # the uncertainty of each map: its per-pixel std, else its sample noise
    sa_px, sb_px = _per_pixel_std(a), _per_pixel_std(b)
    sa = sa_px[np.ix_(iy, ix)] if sa_px is not None else None
    sb = on_a(sb_px) if sb_px is not None else None
    noise_a = None if sa is not None else _sample_noise(a)
    noise_b = None if sb is not None else _sample_noise(b)
    parts = []
    for name, px, noise in ((na, sa, noise_a), (nb, sb, noise_b)):
        if px is not None:
            parts.append(f"{name}: its per-pixel posterior std")
        elif noise is not None:
            parts.append(f"{name}: its sample noise {noise:.3g} {unit} (the map carries no per-pixel std)")
        else:
            parts.append(f"{name}: none (the map carries no std and no noise figure)")
    sigma = within = None
    if (sa is not None or noise_a is not None) and (sb is not None or noise_b is not None):
        va = sa ** 2 if sa is not None else noise_a ** 2
        vb = sb ** 2 if sb is not None else noise_b ** 2
        sigma = np.sqrt(va + vb) * np.ones_like(D)
        s = sigma[ok]
        good = np.isfinite(s)
        within = float(np.mean(np.abs(d[good]) <= k * s[good])) if good.any() else None
        how = "; ".join(parts)
    else:
        how = "; ".join(parts) + ": no share within the uncertainty"
    notes = []
    ca, cb = a.metadata.get("coordinates"), b.metadata.get("coordinates")
    if (ca == "surface") != (cb == "surface"):
        which, other = (na, nb) if ca == "surface" else (nb, na)
        notes.append(f"{which}'s map is in the surface's own u, v (imported records), {other}'s in stage X, Y: "
                     "they coincide only where the fitted surface frame does")
    incs_a = list(a.inclusions or []) if inclusions_a is None else list(inclusions_a)
    incs_b = list(b.inclusions or []) if inclusions_b is None else list(inclusions_b)
    matches, un_a, un_b = match_detections(incs_a, incs_b, gate_mm=gate_mm)

    def seen(inc):   # in the common region: where the other scan could have found it too
        cx, cy = inc.center_mm
        return region[0] <= cx <= region[1] and region[2] <= cy <= region[3]
    out_a = [i for i in un_a if not seen(incs_a[i])]
    out_b = [i for i in un_b if not seen(incs_b[i])]
    un_a = [i for i in un_a if i not in out_a]
    un_b = [i for i in un_b if i not in out_b]
    return Comparison(region, x, y, D, sigma, float(k), pixels, float(d.mean()), float(np.sqrt(np.mean(d ** 2))),
                      within, how, noise_a, noise_b, incs_a, incs_b, matches, un_a, un_b, unit, notes, out_a, out_b)


def match_detections(inclusions_a, inclusions_b, *, gate_mm: float | None = None):
    """Pair detections of two scans one to one.

    The Hungarian assignment (``scipy.optimize.linear_sum_assignment``) on the centre
    distances, with pairs beyond their gate priced out: the most pairs within the
    gates, and of those the least total distance.

    Parameters
    ----------
    inclusions_a, inclusions_b : sequence of Inclusion
        Each with ``center_mm`` (x, y) and ``diameter_mm``, mm.
    gate_mm : float, optional
        The largest centre distance of a pair, mm; default per pair ``match_gate_mm``.

    Returns
    -------
    matches : list of Match
        In the order of ``inclusions_a``.
    unmatched_a, unmatched_b : list of int
        Indices without a partner.
    """
    from scipy.optimize import linear_sum_assignment

    ca = np.array([i.center_mm for i in inclusions_a], float).reshape(-1, 2)
    cb = np.array([i.center_mm for i in inclusions_b], float).reshape(-1, 2)
    if not len(ca) or not len(cb):
        return [], list(range(len(ca))), list(range(len(cb)))
    dist = np.hypot(ca[:, None, 0] - cb[None, :, 0], ca[:, None, 1] - cb[None, :, 1])
    gates = np.array([[gate_mm if gate_mm is not None else match_gate_mm(ia.diameter_mm, ib.diameter_mm)
                       for ib in inclusions_b] for ia in inclusions_a], float)
    inside = dist <= gates
    # a pair beyond its gate costs more than all pairs within gates together: the
    # assignment takes as many pairs within their gates as there can be, then the nearest
    big = 1.0 + float(dist[inside].sum()) if inside.any() else 1.0
    cost = np.where(inside, dist, big)
    rows, cols = linear_sum_assignment(cost)
    matches = []
    for r, c in zip(rows, cols):
        if inside[r, c]:
            ia, ib = inclusions_a[r], inclusions_b[c]
            matches.append(Match(int(r), int(c), float(cb[c, 0] - ca[r, 0]), float(cb[c, 1] - ca[r, 1]),
                                 float(dist[r, c]), float(ib.diameter_mm - ia.diameter_mm), float(gates[r, c])))
    matches.sort(key=lambda m: m.a)
    paired_a, paired_b = {m.a for m in matches}, {m.b for m in matches}
    return (matches, [i for i in range(len(ca)) if i not in paired_a], [j for j in range(len(cb)) if j not in paired_b])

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

Where a step cannot be taken as described, the build falls back (a linear RBF where a
gap's nearest samples lie on one line, a larger s where FITPACK misorders its knots or
runs out of iterations, the interpolating spline through the smoothing spline's node
values where it swings between them, s = 0 where the noise cannot be measured), and
says so: ``metadata["fallbacks"]`` is a list of one line of text per fallback taken,
naming what happened, where or why, and its figures; empty when none was.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from .robust import robust_sigma


@dataclass
class StiffnessMap:
    """A stiffness map: x (nx,), y (ny,) in mm; stiffness (ny, nx) in N/mm, NaN where unmeasured.

    ``metadata`` holds how the map was made: its ``method``, and ``fallbacks`` (list of
    str): each fallback its build took, one line naming what happened, where or why, and
    its figures (``FALLBACKS``); empty for a map built as its method says. A map of a
    file written before it was recorded has no such key.
    """

    x: np.ndarray
    y: np.ndarray
    stiffness: np.ndarray
    metadata: dict = field(default_factory=dict)
    inclusions: list | None = None
    background_n_per_mm: float | None = None

    def __repr__(self) -> str:
        """One line: the grid, its extent and the value range (the arrays are attributes)."""
        K = np.asarray(self.stiffness, float)
        fin = np.isfinite(K)
        unit = "kPa" if self.metadata.get("quantity") == "modulus" else "N/mm"   # a modulus layer's map
        rng = f"{np.nanmin(K):.3g} to {np.nanmax(K):.3g} {unit}" if fin.any() else "no values"
        holes = f", {int((~fin).sum())} unmeasured" if (~fin).any() and fin.any() else ""
        inc = "" if self.inclusions is None else f", {len(self.inclusions)} inclusion(s)"
        return (f"StiffnessMap({len(self.x)} x {len(self.y)} nodes, x {self.x[0]:g}..{self.x[-1]:g} mm, "
                f"y {self.y[0]:g}..{self.y[-1]:g} mm, spacing {self.spacing_mm:g} mm, {rng}{holes}{inc})")

    @property
    def spacing_mm(self) -> float:
        for axis in (self.x, self.y):   # a one-column map has its spacing along y
            if len(axis) > 1:
                return float(axis[1] - axis[0])
        return float("nan")


#: ``StiffnessMap.metadata`` key of the fallbacks a map's build took: a list of str, one
#: line each (what happened, where or why, the figures); stored as /entry/map/fallbacks
FALLBACKS = "fallbacks"


def layer_map(m: StiffnessMap, name: str = "modulus") -> StiffnessMap:
    """Map ``m``'s layer ``name`` (``m.metadata[name]``, on its grid: the Hertz modulus,
    kPa) as a map of its own, ``metadata["quantity"]`` naming it; its standard deviation
    (``name + "_std"``) as the map's ``std`` when there is one. ``m`` is not changed.

    Raises ValueError (naming why) when the map has no such layer."""
    layer = m.metadata.get(name)
    if not (isinstance(layer, np.ndarray) and layer.shape == m.stiffness.shape):
        note = m.metadata.get(f"{name}_note")
        raise ValueError(str(note) if note else f"no {name} map (the map has no {name} layer)")
    keep = {k: v for k, v in m.metadata.items() if k in ("lattice_step_mm", "coordinates", "axes")}
    keep["quantity"] = name
    std = m.metadata.get(f"{name}_std")
    if isinstance(std, np.ndarray) and std.shape == layer.shape:
        keep["std"] = std
    return StiffnessMap(m.x, m.y, np.asarray(layer, float), keep)


def lattice_step(v):
    """The smallest spacing between distinct values of ``v`` (to 1 um), mm: a lattice's step."""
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
    return float(robust_sigma(r) / np.sqrt(1.25))


#: the largest map a scan file holds (pixels); beyond it the spacing is too fine to be useful
MAX_MAP_PIXELS = 10 ** 8
#: the largest sample lattice (nodes) a map is built on
MAX_LATTICE_NODES = 10 ** 7


def available_memory() -> float:
    """Bytes of memory available to a new allocation (inf where the system does not say)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return float("inf")


def grid_axis(lo: float, hi: float, spacing: float) -> np.ndarray:
    """Points from ``lo`` by ``spacing`` up to ``hi`` (within 1e-9 of a step), mm."""
    return lo + spacing * np.arange(int(np.floor((hi - lo) / spacing + 1e-9)) + 1)


#: peak bytes of memory a raster map's build takes per map pixel (the spline's evaluation,
#: the map, its mask and the surface map, the detector's filtered copies), and per further
#: layer beside them (the modulus and its standard deviation; a hold's three relaxation
#: maps): measured by ``python -m benchmarks memory`` (40-41 bytes, and about 10 a layer, there), with margin
MAP_BYTES_PER_PIXEL = 48
LAYER_BYTES_PER_PIXEL = 12


def map_memory(pixels: int, layers: int = 0) -> int:
    """Bytes a raster map of ``pixels`` with ``layers`` further layers takes to build, at
    its peak (``MAP_BYTES_PER_PIXEL``, ``LAYER_BYTES_PER_PIXEL``)."""
    return int(pixels) * (MAP_BYTES_PER_PIXEL + int(layers) * LAYER_BYTES_PER_PIXEL)


def sample_layers(modulus=None, relax_time=None) -> int:
    """The layers a map of these samples carries beside the stiffness: 2 where any has a
    modulus (the map and its standard deviation), 3 more where any hold relaxed."""
    has = lambda v: v is not None and bool(np.isfinite(np.asarray(v, float)).any())   # noqa: E731
    return 2 * has(modulus) + 3 * has(relax_time)


def map_shape(x, y, spacing_mm: float, step_mm: float | None = None, layers: int = 0) -> tuple[int, int]:
    """(ny, nx) of the map ``build_map`` makes of samples at x, y (mm), with ``layers``
    further layers (``sample_layers``); ValueError, with the figures and what to change,
    when it or its sample lattice is too large to build, or its build (``map_memory``)
    would take more than half the memory this machine has free."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if not (np.isfinite(spacing_mm) and spacing_mm > 0):
        raise ValueError(f"spacing_mm must be positive, got {spacing_mm}")
    span_x, span_y = float(np.ptp(x)), float(np.ptp(y))
    nx = int(np.floor(span_x / spacing_mm + 1e-9)) + 1
    ny = int(np.floor(span_y / spacing_mm + 1e-9)) + 1
    pixels = nx * ny
    if pixels > MAX_MAP_PIXELS:
        fits = spacing_mm * np.sqrt(pixels / (MAX_MAP_PIXELS / 4))   # a quarter of the limit
        raise ValueError(f"a map of {span_x:g} x {span_y:g} mm at spacing {spacing_mm:g} mm is {nx:,} x {ny:,} = {pixels:,} "
                         f"pixels, over the limit of {MAX_MAP_PIXELS:,}: use a larger [map] spacing_mm "
                         f"(or palpation map --spacing-mm), e.g. {float(f'{fits:.2g}'):g}")
    need = map_memory(pixels, layers)
    avail = available_memory()
    if need > 0.5 * avail:
        raise ValueError(f"a map of {nx} x {ny} pixels needs about {need / 2**30:.1f} GiB, more than half the "
                         f"{avail / 2**30:.1f} GiB this machine has free: use a larger [map] spacing_mm")
    if step_mm:
        nodes = (int(round(span_x / step_mm)) + 1) * (int(round(span_y / step_mm)) + 1)
        if nodes > MAX_LATTICE_NODES:
            raise ValueError(f"the samples span {span_x:g} x {span_y:g} mm at a {step_mm:g} mm step: {nodes:.3g} lattice "
                             f"nodes, over the limit of {MAX_LATTICE_NODES:.0e}")
    return ny, nx


def build_map(x, y, stiffness, *, spacing_mm: float = 0.1, smoothing: float | None = None,
              step_mm: float | None = None, metadata: dict | None = None, std: bool = False) -> StiffnessMap:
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
    std : bool
        Also give the fit's standard deviation on the map grid (``metadata["std"]``,
        (ny, nx), the values' units, NaN where the map is): ``spline_std``'s bound.

    Returns
    -------
    StiffnessMap
        With ``metadata["noise_sigma_n_per_mm"]`` and ``metadata["smoothing"]`` (the s
        used), and ``metadata["fallbacks"]``: a list of str, one line for each fallback
        the build took (a linear RBF gap fill, a raised or zero s, the interpolating
        spline through the node values), empty when it took none. Samples on one line
        (a one-row or one-column scan) give a map of one row or column: a 1-D smoothing
        spline along it.

    Raises
    ------
    ValueError
        Bad inputs, fewer than 4 usable samples, or a map too large to build
        (``map_shape``), each message naming the figure and what to change.
    """
    from scipy.interpolate import RectBivariateSpline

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
    h = float(step_mm) if step_mm else min(lattice_step(xv), lattice_step(yv))
    if spacing_mm > h * (1 + 1e-9):
        raise ValueError(f"spacing_mm = {spacing_mm:g} is coarser than the samples' {h:g} mm step: the map would "
                         f"fall between measured points; use {h:g} mm or less")
    map_shape(xv, yv, spacing_mm, h)
    x0, y0 = xv.min(), yv.min()
    nx = int(round((xv.max() - x0) / h)) + 1
    ny = int(round((yv.max() - y0) / h)) + 1
    ix = np.rint((xv - x0) / h).astype(int)
    iy = np.rint((yv - y0) / h).astype(int)
    on_lattice = np.all(np.abs(xv - x0 - ix * h) < 1e-6 * h) and np.all(np.abs(yv - y0 - iy * h) < 1e-6 * h)
    xs = x0 + h * np.arange(nx)
    ys = y0 + h * np.arange(ny)
    if ny == 1 or nx == 1:
        return _build_line(xv, yv, kv, xs, ys, h, spacing_mm, smoothing, metadata, std)
    notes: list[str] = []   # the fallbacks taken (metadata["fallbacks"])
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
        jj, ii = np.nonzero(todo)
        Z[jj, ii] = _gap_fill(src, vals, np.column_stack([xs[ii], ys[jj]]), 0.0 if on_lattice else 1e-3, notes)
    sigma = noise_sigma(np.where(measured, Z, np.nan))
    m = int(measured.sum())
    s = m * sigma ** 2 if smoothing is None else float(smoothing)
    if smoothing is None and _noise_residuals(np.where(measured, Z, np.nan)) < 8:
        notes.append(f"noise not measurable ({_noise_residuals(np.where(measured, Z, np.nan))} measured nodes with "
                     "four measured neighbours, 8 needed): s = 0, the spline interpolates the nodes")
    kx, ky = min(3, nx - 1), min(3, ny - 1)
    spline, s = _smoothing_spline(ys, xs, Z, ky, kx, s, notes)
    xf, yf = grid_axis(x0, xs[-1], spacing_mm), grid_axis(y0, ys[-1], spacing_mm)
    jn = np.rint((yf - y0) / h).astype(int).clip(0, ny - 1)
    inn = np.rint((xf - x0) / h).astype(int).clip(0, nx - 1)
    M = spline(yf, xf)
    method = "RectBivariateSpline on the sample lattice (RBF gap fill)"
    nodes = spline(ys, xs)
    through_nodes = False
    swing = _swing(M, nodes, jn, inn, sigma)
    if swing > 0:
        # FITPACK's regrid can put a knot at every node near an edge, where the
        # spline then has more freedom than data and swings between the nodes
        # (seen: +-10 N/mm over samples of 0.13-0.41). Its values at the nodes are
        # sound; the interpolating spline through them is well posed.
        notes.append(_swing_note(M, nodes, swing))
        M = RectBivariateSpline(ys, xs, nodes, kx=ky, ky=kx, s=0)(yf, xf)
        through_nodes = True
        method = "RectBivariateSpline on the sample lattice (RBF gap fill), interpolated through its node values"
        if _swing(M, nodes, jn, inn, sigma) > 0:
            raise ValueError("the spline through the samples is unstable (it swings far beyond them between "
                             "the nodes); try a larger smoothing")
    # inside: measured nodes, and single gaps with measured nodes on both sides (an
    # interior flagged point); never beyond the measured area's edge
    pad = np.pad(measured, 1)
    lr = pad[1:-1, :-2] & pad[1:-1, 2:]
    ud = pad[:-2, 1:-1] & pad[2:, 1:-1]
    inside_node = measured | lr | ud
    inside = inside_node[np.ix_(jn, inn)]
    M[~inside] = np.nan
    meta = dict(metadata or {})
    meta.update(noise_sigma_n_per_mm=sigma, smoothing=s, lattice_step_mm=h, samples_used=int(ok.sum()),
                method=method, fallbacks=notes)
    if std:
        ty, tx = spline.get_knots()   # the spline's first axis is y
        qx = _hat_row_norms(xs, xf, tx, kx, through=xs if through_nodes else None)
        qy = _hat_row_norms(ys, yf, ty, ky, through=ys if through_nodes else None)
        S = sigma * np.sqrt(np.outer(qy, qx))
        S[~inside] = np.nan
        meta.update(std=S, std_method=SPLINE_STD_METHOD)
    return StiffnessMap(xf, yf, M, meta)


#: how ``build_map``'s standard deviation is found (``metadata["std_method"]``)
SPLINE_STD_METHOD = ("spline fit: the sample noise through the least-squares spline on the fitted knots "
                     "(an upper bound: the smoothing only lowers it)")


def _hat_row_norms(data_at, at, knots, k: int, through=None, chunk: int = 4096) -> np.ndarray:
    """The squared norm of each row of the linear map from values at ``data_at`` to the
    spline's values ``at``, along one axis: the least-squares spline of degree ``k`` on
    ``knots`` (and, given ``through``, then the interpolating spline through its values
    at those nodes). See ``spline_std``."""
    from scipy.interpolate import BSpline, make_interp_spline
    lo, hi = knots[k], knots[-k - 1]
    basis = lambda t: BSpline.design_matrix(np.clip(np.asarray(t, float), lo, hi), knots, k).toarray()   # noqa: E731
    B = basis(data_at)                                               # (n, nb)
    G = np.linalg.pinv(B.T @ B)                                      # (nb, nb)
    if through is not None:
        through = np.asarray(through, float)
        P = make_interp_spline(through, np.eye(len(through)), k=min(k, len(through) - 1))
        Bt = basis(through)
    at = np.asarray(at, float)
    out = np.empty(len(at))
    for i in range(0, len(at), chunk):
        E = P(at[i:i + chunk]) @ Bt if through is not None else basis(at[i:i + chunk])
        out[i:i + chunk] = np.einsum("ij,ij->i", E @ G, E)
    return out


def spline_std(m: StiffnessMap) -> np.ndarray:
    """The standard deviation (the values' units) of a lattice spline map ``m`` built
    with ``std=True`` (``metadata["std"]``).

    How: with its knots fixed, the spline is linear in the node values, and on a full
    lattice the tensor product's least-squares fit is separable: the value at (x, y) is
    e_y^T G_y B_y^T Z B_x G_x e_x (B the B-spline basis at the nodes, G = (B^T B)^-1, e
    the basis at the point). With independent node noise sigma
    (``metadata["noise_sigma_n_per_mm"]``, measured from the data) its variance is
    sigma^2 (e_y^T G_y e_y)(e_x^T G_x e_x). FITPACK's smoothing adds a penalty to that
    least-squares problem, which only shrinks the variance, so this is an upper bound on
    the fit's (the knots' own dependence on the data, and the gap fill's nodes counted as
    measured, aside). It is sigma at the nodes of an interpolating spline (s = 0), and
    larger at the lattice's edges and corners, where the fit has one-sided support.

    Raises ValueError when the map carries none (built without ``std``)."""
    S = m.metadata.get("std")
    if not (isinstance(S, np.ndarray) and S.shape == m.stiffness.shape):
        raise ValueError("the map carries no standard deviation (build_map(..., std=True) gives it)")
    return S


def _gap_fill(src, vals, at, smoothing: float, notes: list | None = None) -> np.ndarray:
    """Values at ``at`` (m, 2) mm from the samples ``src`` (n, 2), ``vals`` (n,): a local
    thin-plate RBF over the 16 nearest samples. Where those all lie on one line (a scan
    stopped early in its second row: the rest of that row's nearest samples are all in
    the first), the thin plate's linear term is not determined; at those points alone the
    RBF is linear with a constant term, which any set of distinct points determines (each
    point's value depends on its own 16 nearest samples only, so the others are the thin
    plate's as before). Each such fallback is appended to ``notes`` as a line of text."""
    from scipy.interpolate import RBFInterpolator
    k = min(16, len(vals))
    tps = lambda p: RBFInterpolator(src, vals, neighbors=k, kernel="thin_plate_spline", smoothing=smoothing)(p)  # noqa: E731
    lin = lambda p: RBFInterpolator(src, vals, neighbors=k, kernel="linear", degree=0, smoothing=smoothing)(p)  # noqa: E731
    notes = [] if notes is None else notes
    try:
        return tps(at)
    except np.linalg.LinAlgError:   # some point's k nearest samples lie on one line (its system is singular)
        pass
    line = _on_one_line(src, at, k)
    span = lambda v: f"{v.min():g}" if v.min() == v.max() else f"{v.min():g}..{v.max():g}"   # noqa: E731
    where = f"x {span(at[line, 0])}, y {span(at[line, 1])} mm" if line.any() else ""
    out = np.empty(len(at))
    try:
        if (~line).any():
            out[~line] = tps(at[~line])
    except np.linalg.LinAlgError:   # a neighbourhood the line test did not see as one: linear everywhere
        notes.append(f"gap fill: the thin-plate spline is not determined at some of the {len(at)} filled nodes "
                     f"(their {k} nearest samples on one line, or nearly): a linear RBF at all of them")
        return lin(at)
    out[line] = lin(at[line])
    notes.append(f"gap fill: the {k} nearest samples of {int(line.sum())} of the {len(at)} filled nodes lie on one "
                 f"line ({where}): a linear RBF there, the thin-plate spline elsewhere")
    return out


def _on_one_line(src, at, k: int, chunk: int = 65536) -> np.ndarray:
    """(m,) bool: whether the ``k`` samples of ``src`` nearest each point of ``at`` (as
    ``RBFInterpolator`` chooses them: a ``KDTree`` query) lie on one line (the smaller
    singular value of their centred coordinates below 1e-8 of the larger)."""
    from scipy.spatial import KDTree
    tree = KDTree(src)
    out = np.empty(len(at), bool)
    for i in range(0, len(at), chunk):
        _, idx = tree.query(at[i:i + chunk], k)
        P = src[np.asarray(idx).reshape(-1, k)]
        sv = np.linalg.svd(P - P.mean(axis=1, keepdims=True), compute_uv=False)
        out[i:i + chunk] = sv[:, -1] <= 1e-8 * sv[:, 0]
    return out


#: the multiples of s tried in turn where FITPACK misorders its knots or stops at an s
S_FACTORS = (1.0, 1.001, 1.01, 1.1, 1.5)


def _fitpack_stopped(exc: ValueError) -> bool:
    """Whether ``RectBivariateSpline``'s ValueError is FITPACK's giving up at this s (its
    ier 1-5: out of storage, of iterations or of knots, each message saying "s too
    small"), not an error in its input (which the next s would meet again)."""
    text = str(exc)
    return "s too small" in text or "s or m too small" in text or "maxit" in text


def _smoothing_spline(ys, xs, Z, ky, kx, s, notes: list | None = None):
    """RectBivariateSpline(ys, xs, Z, s) with its knots in order, and the s it used.

    FITPACK's regrid can return knots out of order (seen on a scan stopped in its eighth
    row: 37 knots along X as 2, 20, 24, 28, 3, 32, ...). The spline is then a different
    function on each side of every break, and the map steps by several noise sigmas
    there. A slightly larger s moves the knot placement off the fault (an s at which
    FITPACK runs out of iterations is passed over): ``S_FACTORS``; the interpolating
    spline (s = 0, knots at the nodes) is the last resort. Each s passed over, and why,
    is appended to ``notes`` as one line of text."""
    from scipy.interpolate import RectBivariateSpline
    notes = [] if notes is None else notes
    why: dict[str, list[str]] = {}   # each reason an s was passed over: those s
    for factor in S_FACTORS:
        try:
            spline = RectBivariateSpline(ys, xs, Z, kx=ky, ky=kx, s=s * factor)
        except ValueError as exc:   # FITPACK out of iterations at this s (ier = 3): the next s
            if not _fitpack_stopped(exc):
                raise
            why.setdefault(f"FITPACK stopped ({' '.join(str(exc).split(':')[0].split())})", []).append(f"{s * factor:.4g}")
            continue
        bad = [axis for axis, t in zip("YX", spline.get_knots()) if not np.all(np.diff(t) >= 0)]
        if not bad:
            if why:
                notes.append(f"smoothing spline: {_reasons(why)}: s raised to {s * factor:.4g} (x{factor:g})")
            return spline, s * factor
        why.setdefault(f"knots along {' and '.join(bad)} out of order", []).append(f"{s * factor:.4g}")
    notes.append(f"smoothing spline: {_reasons(why)}: the interpolating spline (s = 0) instead")
    return RectBivariateSpline(ys, xs, Z, kx=ky, ky=kx, s=0), 0.0


def _reasons(why: dict) -> str:
    """``{reason: [s, ...]}`` as "reason at s = a, b; other at s = c"."""
    return "; ".join(f"{r} at s = {', '.join(v)}" for r, v in why.items())


def _noise_residuals(Z: np.ndarray) -> int:
    """How many residuals ``noise_sigma`` measures the noise from (finite nodes with four
    finite neighbours); it needs 8."""
    c = Z[1:-1, 1:-1]
    nb = Z[:-2, 1:-1] + Z[2:, 1:-1] + Z[1:-1, :-2] + Z[1:-1, 2:]
    return int(np.isfinite(c + nb).sum())


def _swing(M, nodes, jn, inn, sigma) -> float:
    """How far the map goes beyond the values of the nodes around its pixels (the 5 x 5
    nodes about each pixel's nearest), widened by their range and 3 sigma: a cubic
    through the nodes overshoots by a fraction of their range, an unstable fit by far
    more. 0 when every pixel lies within, else the largest excess (the values' units;
    inf where a pixel or node is NaN)."""
    from scipy import ndimage
    lo = ndimage.minimum_filter(nodes, size=5, mode="nearest")
    hi = ndimage.maximum_filter(nodes, size=5, mode="nearest")
    pad = (hi - lo) + 3 * (sigma if np.isfinite(sigma) else 0.0)
    lo, hi = (lo - pad)[np.ix_(jn, inn)], (hi + pad)[np.ix_(jn, inn)]
    with np.errstate(invalid="ignore"):
        excess = np.maximum(lo - M, M - hi)
    if np.isnan(excess).any():   # a NaN pixel or node is within nothing
        return float("inf")
    return float(max(0.0, excess.max())) if excess.size else 0.0


def _swing_note(M, nodes, swing: float) -> str:
    """The fallback's line when the smoothing spline swung beyond its nodes."""
    return (f"smoothing spline swung beyond its nodes (map {np.nanmin(M):.4g} to {np.nanmax(M):.4g} over node "
            f"values of {np.nanmin(nodes):.4g} to {np.nanmax(nodes):.4g}, up to {swing:.3g} beyond the 5 x 5 nodes "
            "about a pixel): interpolated through its node values")


def _build_line(xv, yv, kv, xs, ys, h, spacing_mm, smoothing, metadata, std=False) -> StiffnessMap:
    """The map of samples on one line (along X when ``ys`` has one value, else along Y):
    a 1-D smoothing spline with s = m sigma^2, sigma from second differences; the map is
    one row (or column), NaN beyond the measured nodes and across gaps of more than one."""
    from scipy.interpolate import UnivariateSpline

    along_x = len(ys) == 1
    t, grid = (xv, xs) if along_x else (yv, ys)
    idx = np.rint((t - grid[0]) / h).astype(int)
    acc = np.bincount(idx, weights=kv, minlength=len(grid))
    cnt = np.bincount(idx, minlength=len(grid))
    measured = cnt > 0
    tz, z = grid[measured], acc[measured] / cnt[measured]
    if len(z) < 4:
        raise ValueError(f"need at least 4 measured points along the line for a map, got {len(z)}")
    notes: list[str] = []   # the fallbacks taken (metadata["fallbacks"])
    r = z[1:-1] - 0.5 * (z[:-2] + z[2:])   # white noise: var(r) = 1.5 sigma^2
    sigma = float(robust_sigma(r) / np.sqrt(1.5)) if len(r) >= 8 else 0.0
    s = len(z) * sigma ** 2 if smoothing is None else float(smoothing)
    if smoothing is None and len(r) < 8:
        notes.append(f"noise not measurable ({len(r)} second differences along the line, 8 needed): s = 0, the "
                     "spline interpolates the nodes")
    with warnings.catch_warnings(record=True) as said:   # FITPACK's ier > 0 is a warning here, not an error
        warnings.simplefilter("always")
        spline = UnivariateSpline(tz, z, k=3, s=s)
    for w in said:
        if w.category is UserWarning:   # FITPACK's ier >= 1 (the one warning this call gives)
            notes.append(f"smoothing spline along the line: FITPACK stopped short of s = {s:.6g} "
                         f"({' '.join(str(w.message).split(':')[0].split())}): its last spline kept")
        else:   # not FITPACK's: the caller sees it, as without the record
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    fine = grid_axis(grid[0], grid[-1], spacing_mm)
    values = spline(fine)
    near = np.rint((fine - grid[0]) / h).astype(int).clip(0, len(grid) - 1)
    nodes = spline(grid)[None, :]
    through_nodes = False
    method = "UnivariateSpline along the one line of samples"
    swing = _swing(values[None, :], nodes, [0], near, sigma)   # as in build_map
    if swing > 0:
        from scipy.interpolate import make_interp_spline
        notes.append(_swing_note(values, nodes, swing))
        values = make_interp_spline(grid, nodes[0], k=3)(fine)
        through_nodes = True
        method += ", interpolated through its node values"
    pad = np.pad(measured, 1)
    inside_node = measured | (pad[:-2] & pad[2:])
    values[~inside_node[near]] = np.nan
    meta = dict(metadata or {})
    meta.update(noise_sigma_n_per_mm=sigma, smoothing=s, lattice_step_mm=h, samples_used=len(kv),
                method=method, fallbacks=notes)
    if std:   # spline_std's formula along the one axis (the data at the measured nodes)
        knots = spline.get_knots()   # FITPACK's ends, each k + 1 times in the full vector
        t = np.concatenate([[knots[0]] * 3, knots, [knots[-1]] * 3])
        S = sigma * np.sqrt(_hat_row_norms(tz, fine, t, 3, through=grid if through_nodes else None))
        S[~inside_node[near]] = np.nan
        meta.update(std=S[None, :] if along_x else S[:, None], std_method=SPLINE_STD_METHOD)
    if along_x:
        return StiffnessMap(fine, ys[:1].copy(), values[None, :], meta)
    return StiffnessMap(xs[:1].copy(), fine, values[:, None], meta)

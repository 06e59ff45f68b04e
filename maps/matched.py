"""The detector's lattice and its matched filter: the samples (or a map read at its
nodes) on the scan lattice, the bank of bump templates, each template's least-squares
amplitude with a local constant over its significance, the tissue's own structure in
the filter's output, and the single-node spikes left out first."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .bump import BumpModel
from .stiffness import StiffnessMap


@dataclass
class Lattice:
    """The field the detector works on: values ``Z`` (ny, nx) on the nodes ``xs`` (nx,)
    and ``ys`` (ny,) mm of step ``h`` mm, ``valid`` (ny, nx) the nodes it uses."""

    Z: np.ndarray
    valid: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    h: float

    @cached_property
    def X(self) -> np.ndarray:
        return np.meshgrid(self.xs, self.ys)[0]

    @cached_property
    def Y(self) -> np.ndarray:
        return np.meshgrid(self.xs, self.ys)[1]

    @property
    def box(self) -> tuple[float, float, float, float]:
        """(x0, x1, y0, y1) mm: the lattice's extent."""
        return float(self.xs[0]), float(self.xs[-1]), float(self.ys[0]), float(self.ys[-1])


WINDOW_RING_MM = 3.0       # the matched filter fits a local constant this far beyond each template
TEMPLATE_DIAMETERS_MM = (3.0, 4.5, 6.5, 9.0, 13.0)
TEMPLATE_DEPTHS_MM = (0.5, 1.0, 2.0, 3.0)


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


def lattice_from_map(m: StiffnessMap):
    h = float(m.metadata.get("lattice_step_mm", 1.0))
    sp = m.spacing_mm if len(m.x) > 1 else h
    n = max(1, int(round(h / sp)))
    return m.x[::n], m.y[::n], np.asarray(m.stiffness, float)[::n, ::n], float(sp * n)


def bump_templates(model: BumpModel, h: float):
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


def matched_filter(C, valid, sigma_c, templates):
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


def filter_structure(A, W, valid, cores, templates):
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


def significance(A, W, struct, valid):
    """(S, best): the best template's significance (sigmas of the white noise and the
    tissue's structure in quadrature) and its index."""
    Sall = A / np.sqrt(W ** 2 + struct[:, None, None] ** 2)
    best = np.argmax(Sall, axis=0)
    S = np.take_along_axis(Sall, best[None], 0)[0]
    S[~valid] = -np.inf
    return S, best


def significance_peaks(S, floor):
    from skimage.feature import peak_local_max
    img = np.where(np.isfinite(S), S, floor - 1)
    return peak_local_max(img, min_distance=1, threshold_abs=floor, exclude_border=False)


def smoothed_excess(C, valid):
    """C smoothed by a unit-node Gaussian over the valid nodes (normalised
    convolution), and the white-noise std factor of that mean."""
    from scipy import ndimage
    w = ndimage.gaussian_filter(valid.astype(float), 1.0, mode="constant")
    Cs = ndimage.gaussian_filter(np.where(valid, C, 0.0), 1.0, mode="constant") / np.maximum(w, 1e-9)
    return np.where(valid, Cs, 0.0), 1 / (2 * np.sqrt(np.pi))


def disk_mask(shape, xs, ys, centres):
    """True within radius of each (x, y, radius) centre."""
    X, Y = np.meshgrid(xs, ys)
    m = np.zeros(shape, bool)
    for cx, cy, r in centres:
        m |= (X - cx) ** 2 + (Y - cy) ** 2 <= r * r
    return m


def spikes(Z, valid, sigma):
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

"""Inclusion detection in a stiffness map, and scoring against simulation truth."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .stiffness import StiffnessMap


@dataclass(frozen=True)
class Inclusion:
    """A detected hard inclusion.

    center_mm : (x, y), stiffness-weighted centre of the region, mm.
    diameter_mm : equivalent diameter 2 sqrt(area / pi), mm.
    peak_n_per_mm : highest stiffness in the region, N/mm.
    contrast : peak / background.
    area_mm2 : region area, mm^2.
    """

    center_mm: tuple[float, float]
    diameter_mm: float
    peak_n_per_mm: float
    contrast: float
    area_mm2: float

    def to_dict(self):
        d = asdict(self)
        d["center_mm"] = list(self.center_mm)
        return d


@dataclass(frozen=True)
class DetectParams:
    """[detect] thresholds. A point is stiff when it exceeds background + threshold_mad
    robust sigmas *and* min_contrast x background; a stiff region is an inclusion when
    its equivalent diameter is at least min_diameter_mm (smaller ones are the
    silicone's spikes). Regions closer than merge_mm are joined. The size of an inclusion
    is measured on its extent: the connected area around its peak where the stiffness
    exceeds the background by size_fraction of the peak's excess (limited to the part
    nearer this peak than any other). A threshold at a fixed stiffness would make deeper
    balls look smaller (their peaks are lower); near the foot of the peak the width
    follows the ball's radius much more closely."""

    threshold_mad: float = 8.0
    min_contrast: float = 1.5
    min_diameter_mm: float = 2.5
    merge_mm: float = 0.0
    size_fraction: float = 0.05


def background(m: StiffnessMap) -> tuple[float, float]:
    """Robust background (median) and spread (1.4826 MAD) of the map, N/mm."""
    v = m.stiffness[np.isfinite(m.stiffness)]
    if not len(v):
        raise ValueError("the map has no finite values")
    med = float(np.median(v))
    return med, float(1.4826 * np.median(np.abs(v - med)))


def detect_inclusions(m: StiffnessMap, params: DetectParams | None = None, **overrides) -> list[Inclusion]:
    """Find hard inclusions: robust background, threshold, connected regions.

    Parameters
    ----------
    m : StiffnessMap
    params : DetectParams, optional; keyword overrides of its fields are accepted.

    Returns
    -------
    list of Inclusion, largest peak first. ``m.background_n_per_mm`` is set.
    """
    from scipy import ndimage

    p = params or DetectParams()
    if overrides:
        p = DetectParams(**{**asdict(p), **overrides})
    bg, spread = background(m)
    m.background_n_per_mm = bg
    level = max(bg + p.threshold_mad * spread, p.min_contrast * bg)
    K = np.where(np.isfinite(m.stiffness), m.stiffness, -np.inf)
    mask = K > level
    dx = m.spacing_mm if len(m.x) > 1 else 1.0
    dy = float(m.y[1] - m.y[0]) if len(m.y) > 1 else dx
    if p.merge_mm > 0:
        r = max(1, int(round(p.merge_mm / 2 / dx)))
        joined = ndimage.binary_dilation(mask, iterations=r)
        labels, n = ndimage.label(joined, structure=np.ones((3, 3)))
        labels = np.where(mask, labels, 0)
    else:
        labels, n = ndimage.label(mask, structure=np.ones((3, 3)))
    X, Y = np.meshgrid(m.x, m.y)
    cores = []
    for lab in range(1, n + 1):
        sel = labels == lab
        if 2 * np.sqrt(float(sel.sum()) * dx * dy / np.pi) < p.min_diameter_mm:
            continue   # a spike
        w = K[sel] - bg
        cx = float(np.sum(w * X[sel]) / np.sum(w))
        cy = float(np.sum(w * Y[sel]) / np.sum(w))
        flat = np.flatnonzero(sel)[np.argmax(K[sel])]
        cores.append((cx, cy, float(K.flat[flat]), np.unravel_index(flat, K.shape)))
    out = []
    if cores:
        # each map point belongs to its nearest core (so neighbouring extents do not merge)
        d2 = np.stack([(X - c[0]) ** 2 + (Y - c[1]) ** 2 for c in cores])
        owner = np.argmin(d2, axis=0)
    for i, (cx, cy, peak, at) in enumerate(cores):
        level_i = bg + max(p.size_fraction * (peak - bg), 3 * spread)
        lab_i, _ = ndimage.label((K > level_i) & (owner == i), structure=np.ones((3, 3)))
        ext = lab_i == lab_i[at]
        area = float(ext.sum()) * dx * dy
        out.append(Inclusion((cx, cy), float(2 * np.sqrt(area / np.pi)), peak,
                             peak / bg if bg > 0 else float("inf"), area))
    out.sort(key=lambda i: -i.peak_n_per_mm)
    m.inclusions = out
    return out


def score(found: list[Inclusion], truth: list[dict], *, match_mm: float | None = None) -> dict:
    """Recall, precision, centre error and diameter error of detections against truth.

    A detection matches a true inclusion when its centre lies within that ball's
    radius (or ``match_mm``); each true ball matches at most one detection (greedy,
    nearest first).
    """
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
        matches.append({"truth": i, "detection": j, "center_error_mm": dist,
                        "diameter_error_mm": found[j].diameter_mm - truth[i]["diameter_mm"]})
    nt, nd, nm = len(truth), len(found), len(matches)
    return {
        "recall": nm / nt if nt else 1.0,
        "precision": nm / nd if nd else 1.0,
        "true": nt, "detected": nd, "matched": nm,
        "mean_center_error_mm": float(np.mean([x["center_error_mm"] for x in matches])) if matches else None,
        "mean_diameter_error_mm": float(np.mean([x["diameter_error_mm"] for x in matches])) if matches else None,
        "matches": matches,
    }


def write_inclusions(f, found: list[Inclusion], bg: float):
    e = f["entry"]
    if "inclusions" in e:
        del e["inclusions"]
    g = e.create_group("inclusions")
    g.attrs["NX_class"] = "NXcollection"
    g.create_dataset("background_n_per_mm", data=bg).attrs["units"] = "N/mm"
    g.create_dataset("center_mm", data=np.array([i.center_mm for i in found], float).reshape(-1, 2)).attrs["units"] = "mm"
    g.create_dataset("diameter_mm", data=np.array([i.diameter_mm for i in found], float)).attrs["units"] = "mm"
    g.create_dataset("peak_n_per_mm", data=np.array([i.peak_n_per_mm for i in found], float)).attrs["units"] = "N/mm"
    g.create_dataset("contrast", data=np.array([i.contrast for i in found], float))
    g.create_dataset("area_mm2", data=np.array([i.area_mm2 for i in found], float)).attrs["units"] = "mm^2"


def read_inclusions(f) -> tuple[list[Inclusion], float]:
    g = f["entry/inclusions"]
    c = g["center_mm"][...].reshape(-1, 2)
    out = [Inclusion((float(c[i, 0]), float(c[i, 1])), float(g["diameter_mm"][i]), float(g["peak_n_per_mm"][i]),
                     float(g["contrast"][i]), float(g["area_mm2"][i])) for i in range(len(c))]
    return out, float(g["background_n_per_mm"][()])

"""Detections scored against a simulation's true balls: recall, precision, centre and
diameter errors, the missed and the false named."""
from __future__ import annotations

import math

import numpy as np

from .ballfit import EDGE_MM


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

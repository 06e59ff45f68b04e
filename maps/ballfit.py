"""The detector's candidates and their fits: significance peaks of the matched filter,
split by a watershed of the excess, each cluster of touching segments fitted jointly
with the bump model (one ball against several by the information criterion, a crowded
cluster in parts), and each fit judged plausible or not, with the reason."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .bump import BumpModel, fit_balls
from .matched import filter_structure, matched_filter, significance, significance_peaks, smoothed_excess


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


def implausible(ball, p, box, model: BumpModel) -> str | None:
    """Why a fitted (x0, y0, diameter, depth) mm is no inclusion the model can vouch
    for, with the ``DetectParams`` ``p`` in the scan's ``box`` (x0, x1, y0, y1) mm; None
    when it is one."""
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


@dataclass(frozen=True)
class Search:
    """What the candidates are searched for and fitted with (``find_balls``).

    sigma : the lattice nodes' noise, the values' units.
    templates : ``maps.matched.bump_templates`` of the model on the lattice.
    model : the bump model the balls are fitted with.
    params : the ``DetectParams`` (thresholds and plausibility limits).
    floor : the significance from which a peak is a candidate, sigmas.
    points : scattered samples (x, y, k, noise) the balls are fitted to, or None (the
        lattice's values).
    """

    sigma: float
    templates: list
    model: BumpModel
    params: object
    floor: float
    points: tuple | None = None


def find_balls(lat, search: Search, background, mask, notes: list | None = None):
    """The candidate balls: significance peaks of the matched filter, split by a watershed
    of the excess, each cluster of touching segments fitted jointly with the bump model
    (to the lattice's values, or to the scattered samples ``pts`` = (x, y, k, sigma)
    whose nearest node lies in the cluster's support).
    A list of dicts: ball (x0, y0, diameter, depth) mm, std, snr, segment (bool lattice
    mask), reason (None for an inclusion, else why not).

    ``lat``: the ``maps.matched.Lattice``; ``background``: the tissue's
    ``maps.background.Background``; ``mask``: (ny, nx) bool, the nodes that stand out
    of the tissue; ``notes``: where each fallback taken is appended (a ball fitted to
    the lattice's values for want of probes)."""
    from scipy import ndimage
    from skimage.measure import regionprops
    from skimage.segmentation import watershed

    Z, valid, X, Y, xs, ys, h, box = lat.Z, lat.valid, lat.X, lat.Y, lat.xs, lat.ys, lat.h, lat.box
    sigma, templates, model, p = search.sigma, search.templates, search.model, search.params
    floor, pts = search.floor, search.points

    B = background(X, Y)
    bref = float(np.median(B[valid]))
    sigma_c = sigma / bref
    C = Z / B - 1
    A, W = matched_filter(C, valid, sigma_c, templates)
    struct = filter_structure(A, W, valid, mask, templates)
    S, best = significance(A, W, struct, valid)
    # strongest first; a weaker maximum within a quarter of a stronger one's template
    # diameter is the same bump (a broad template straddling two small balls must not
    # hide them: the fit sorts them out)
    pk = sorted(significance_peaks(S, floor).tolist(), key=lambda rc: -S[rc[0], rc[1]])
    kept = []
    for r, c in pk:
        if all(np.hypot(xs[c] - xs[c2], ys[r] - ys[r2]) > 0.25 * min(templates[best[r2, c2]][0], templates[best[r, c]][0])
               for r2, c2 in kept):
            kept.append((r, c))
    if not kept:
        return []
    Cs, f = smoothed_excess(C, valid)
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
            parts = split_cluster(members, kept)
            if len(parts) > 1:
                split.append(members)
            groups += [(part, clusters == cl if len(part) == len(members) else np.isin(labels, [i + 1 for i in part]))
                       for part in parts]
    for members, region in groups:
        support = ndimage.binary_dilation(region, iterations=max(1, int(round(2.0 / h)))) & valid
        data = fit_data(support, X, Y, Z, B, sigma, xs, ys, h, background, pts, notes)
        guess = []
        for i in members:
            r, c = start.get(i + 1, kept[i])
            guess.append([xs[0] + h * float(c), ys[0] + h * float(r), *templates[best[kept[i]]][:2]])
        # a lone ball also starts from its segment's size (the disc of equal area): where
        # the map has a hole over the ball's top (a modulus map over a shallow ball, whose
        # ramps no Hertz contact explains) the templates, matched to the rim, come out small
        seg_d = [2.0 * h * math.sqrt(float((labels == members[0] + 1).sum()) / math.pi)] if len(members) == 1 else []
        fit = fit_cluster(model, data, guess, seg_d)
        if len(members) > 1:
            # or one ball under the whole cluster: a ring of peaks around a hole is one
            # ball's rim, and one ball that explains the cluster about as well as several
            # is the simpler answer (Bayesian information criterion)
            one, d_one = one_ball(model, data, [guess[j] for j in range(len(members))],
                                   np.isin(labels, [i + 1 for i in members]), excess, X, Y, h)
            if bic(one, len(data[0])) < bic(fit, len(data[0])):
                members, guess, fit, seg_d = members[:1], [list(one.params[0])], one, [d_one]
        for _ in range(3):
            # refit without the markers that converged on a stronger one's ball (members
            # are strongest first) and without fits no ball explains (they would bend
            # their neighbours'); the latter stay candidates. A fit no ball explains
            # absorbs no plausible one beside it: the plausible one stays, and the other
            # goes (on a modulus map's ring a deep misfit sat 2.8 mm from a 12.7 mm ball)
            P = fit.params
            bad = {j for j in range(len(members)) if implausible(P[j], p, box, model)}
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
            fit = fit_cluster(model, data, guess, seg_d if len(members) == 1 else ())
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
        elif why := implausible(ball, p, box, model):
            reason = why
        elif not ok:
            reason = "bump model fit failed"
        out.append({"ball": ball, "std": std, "snr": snr, "segment": labels == i + 1, "reason": reason})
    return out


#: a lone ball's fit also starts from these multiples of its template's diameter: the
#: templates are few (3-13 mm), and from the nearest one alone a fit on a sparse field (an
#: import every 4 mm, tests/test_import.py's seed 4) settled 0.8 mm off a 12.7 mm ball's centre
LONE_STARTS = (1.35, 0.75)


def bic(fit, n: int) -> float:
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


def split_cluster(members: list, kept) -> list[list]:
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
    return (split_cluster([members[j] for j in order[:half]], kept)
            + split_cluster([members[j] for j in order[half:]], kept))


def one_ball(model, data, guess, segment, excess, X, Y, h: float):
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
    fits = [fit_cluster(model, data, [[cx, cy, d0, float(z0)]], [d0]) for z0 in sorted({z.min(), z.max()})]
    return min(fits, key=lambda f: bic(f, len(data[0]))), d0


def fit_cluster(model, data, guess, sizes=()):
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


def fit_data(support, X, Y, Z, B, sigma, xs, ys, h, background, pts, notes=None):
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

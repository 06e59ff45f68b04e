"""Continuous-palpation records: another robot's stream of readings while it slides and
indents, read and reduced to one estimate per indentation ramp.

The record is a CSV with the columns ``t_s,x_mm,y_mm,z_mm,fx_n,fy_n,fz_n`` (time; the
probe's position; the force on the probe from the sample, in the positions' frame) and
optionally ``nx,ny,nz`` (the sample's outward normal at each reading). Without normals,
the surface is the plane through the probe's path (its smallest principal direction),
turned toward the force: a sliding probe's path lies on the surface to within its
indentation.

Reduction: the depth is the probe's position into the sample along the plane's normal;
the record is cut into ramps where the depth turns (a periodic indentation's half
cycles, on the depth smoothed over a few readings so position noise does not cut it);
each ramp is fitted with its contact point free (``forcedepth.fit_contact_line``): the
stiffness, the contact depth (the surface there) and their standard deviations. The
noise that judges a fit is the records' own: the median rms of the ramps' fits; a ramp
a line does not explain is fitted again with its slope free along its travel (the
stiffness under a sliding probe changes over an inclusion's flank).
"""
from __future__ import annotations

import csv
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import scanfile
from .forcedepth import NO_RISE, fit_contact_line
from .probing import SurfaceFrame, out_of_bounds, unit_rows

COLUMNS = ("t_s", "x_mm", "y_mm", "z_mm", "fx_n", "fy_n", "fz_n")
NORMAL_COLUMNS = ("nx", "ny", "nz")
#: readings a ramp needs to be fitted (a line with its contact point free: 3 parameters)
MIN_RAMP_READINGS = 8
#: readings over which the depth is smoothed to find where it turns
SMOOTH_READINGS = 5


class RecordError(ValueError):
    """A continuous-palpation record that cannot be read: the message names the file,
    the line and the column."""


@dataclass
class SlidingRecords:
    """The readings of a record: t (m,) s; positions, forces (m, 3) mm, N; normals (m, 3)
    unit, or None when the record gives none; source: name, sha256, rows."""

    t: np.ndarray
    positions: np.ndarray
    forces: np.ndarray
    normals: np.ndarray | None
    source: dict

    def __len__(self):
        return len(self.t)


def read_sliding_csv(path) -> SlidingRecords:
    """Read a continuous-palpation CSV (``COLUMNS``, optionally ``NORMAL_COLUMNS``).

    Raises ``RecordError`` naming the line and column of the first bad value (not a
    number, not finite, a zero normal), a missing column, time that does not increase, or
    fewer readings than one ramp needs.
    """
    from .textinput import read_input
    p = Path(path)
    raw, text = read_input(p, what=f"a continuous-palpation CSV (columns {','.join(COLUMNS)})", error=RecordError)
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        raise RecordError(f"{p}: is empty; expected a header {','.join(COLUMNS)}")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise RecordError(f"{p}:1: missing column(s) {', '.join(missing)}; the header must name "
                          f"{','.join(COLUMNS)} (optionally {','.join(NORMAL_COLUMNS)})")
    has_n = all(c in header for c in NORMAL_COLUMNS)
    if any(c in header for c in NORMAL_COLUMNS) and not has_n:
        raise RecordError(f"{p}:1: give all of {','.join(NORMAL_COLUMNS)} or none")
    cols = list(COLUMNS) + (list(NORMAL_COLUMNS) if has_n else [])
    idx = [header.index(c) for c in cols]
    body = [(i + 2, r) for i, r in enumerate(rows[1:]) if any(x.strip() for x in r)]
    data = np.empty((len(body), len(cols)))
    for k, (line, r) in enumerate(body):
        if len(r) < len(header):
            raise RecordError(f"{p}:{line}: {len(r)} values where the header has {len(header)} columns")
        for j, (c, i) in enumerate(zip(cols, idx)):
            try:
                v = float(r[i])
            except ValueError:
                raise RecordError(f"{p}:{line}: column {c}: {r[i].strip()!r} is not a number") from None
            if not math.isfinite(v):
                raise RecordError(f"{p}:{line}: column {c}: {r[i].strip()} is not a finite number")
            why = out_of_bounds(c, v)
            if why:
                raise RecordError(f"{p}:{line}: column {c}: {why}")
            data[k, j] = v
    if len(data) < MIN_RAMP_READINGS:
        raise RecordError(f"{p}: {len(data)} readings; a continuous-palpation record needs at least "
                          f"{MIN_RAMP_READINGS} (one indentation ramp)")
    back = np.nonzero(np.diff(data[:, 0]) <= 0)[0]
    if len(back):
        line = body[int(back[0]) + 1][0]
        raise RecordError(f"{p}:{line}: column t_s: {data[back[0] + 1, 0]:g} s does not come after "
                          f"{data[back[0], 0]:g} s on the line before (readings in time order)")
    normals = None
    if has_n:
        normals = unit_rows(data[:, 7:10])   # any length but zero (1e-320 and 1e308 too) is a direction
        bad = np.nonzero(~np.all(np.isfinite(normals), axis=1))[0]
        if len(bad):
            raise RecordError(f"{p}:{body[int(bad[0])][0]}: columns nx,ny,nz: the normal is zero")
    source = {"name": p.name, "sha256": hashlib.sha256(raw).hexdigest(), "rows": len(data),
              "normals": "recorded" if has_n else "estimated: the plane through the probe's path"}
    return SlidingRecords(data[:, 0], data[:, 1:4], data[:, 4:7], normals, source)


@dataclass
class RampEstimates:
    """One row per ramp (n): ``u, v`` in the plane fitted to the path (mm, as the map's
    x, y); ``position`` (n, 3) where it was taken in the records' frame (its readings'
    mean weighted by the squared indentation, or the middle of a ramp fitted with a
    changing slope), mm; ``stiffness``, ``stiffness_std`` N/mm; ``surface_h``,
    ``surface_std``: the contact point's height above the plane, mm; ``flags`` scan-file
    bits; ``fit_rms`` N; ``time`` the ramp's middle, s; ``first``, ``last`` its readings;
    the plane ``frame`` and the records' ``noise_n``."""

    u: np.ndarray
    v: np.ndarray
    position: np.ndarray
    stiffness: np.ndarray
    stiffness_std: np.ndarray
    surface_h: np.ndarray
    surface_std: np.ndarray
    flags: np.ndarray
    fit_rms: np.ndarray
    time: np.ndarray
    first: np.ndarray
    last: np.ndarray
    frame: SurfaceFrame
    noise_n: float

    @property
    def usable(self) -> np.ndarray:
        return scanfile.is_usable(self.flags | scanfile.MEASURED, self.stiffness)

    def __len__(self):
        return len(self.u)


def ramp_bounds(depth, smooth: int = SMOOTH_READINGS, min_readings: int = MIN_RAMP_READINGS):
    """[(first, last + 1), ...] of the monotone runs of ``depth`` (m,) (after a moving
    average over ``smooth`` readings), each at least ``min_readings`` long."""
    d = np.asarray(depth, float)
    if len(d) >= smooth > 1:
        k = np.ones(smooth) / smooth
        pad = smooth // 2
        ds = np.convolve(np.pad(d, pad, mode="edge"), k, mode="valid")[:len(d)]
    else:
        ds = d
    step = np.sign(np.diff(ds))
    # a flat step keeps the direction before it
    for i in range(1, len(step)):
        if step[i] == 0:
            step[i] = step[i - 1]
    turns = np.nonzero(step[1:] != step[:-1])[0] + 1
    edges = [0] + [int(t) for t in turns] + [len(d) - 1]
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        if b + 1 - a >= min_readings:
            out.append((a, b + 1))
    return out


def _along(positions, frame: SurfaceFrame):
    """Each reading's place along a ramp's travel in the surface plane, mm, 0 at its
    middle (None for a ramp that does not travel: an indentation in place)."""
    u, v, _ = frame.coordinates(positions)
    uv = np.column_stack([u, v])
    d = uv - uv.mean(axis=0)
    _, sv, vt = np.linalg.svd(d, full_matrices=False)
    if sv[0] <= 1e-6 * max(1.0, float(np.abs(uv).max())):
        return None
    return d @ vt[0]


def reduce_stream(rec: SlidingRecords, *, rms_factor: float = 3.0) -> RampEstimates:
    """Cut the record into ramps and fit each (see the module docstring)."""
    f = rec.forces
    if rec.normals is not None:
        toward = rec.normals
    else:   # the surface's normal is along the mean push
        toward = np.broadcast_to(np.mean(f, axis=0), f.shape)
    frame = SurfaceFrame.fit(rec.positions, toward)
    n = rec.normals if rec.normals is not None else frame.e3[None, :]
    fn = np.einsum("ij,ij->i", f, np.broadcast_to(n, f.shape))       # the push along the outward normal
    depth = -(rec.positions - frame.origin) @ frame.e3                  # into the sample
    fits = [(a, b, fit_contact_line(depth[a:b], fn[a:b])) for a, b in ramp_bounds(depth)]
    if not fits:
        raise RecordError(f"{rec.source.get('name', 'record')}: no indentation ramp of {MIN_RAMP_READINGS} readings "
                          "or more: the depth along the surface normal does not go up and down")
    rms = np.array([ft.rms_n for _, _, ft in fits])
    noise = float(np.nanmedian(rms)) if np.isfinite(rms).any() else float("nan")
    rows = []
    for a, b, ft in fits:
        centred, unexplained = False, False
        if not ft.flag and np.isfinite(noise) and ft.rms_n > rms_factor * noise:
            # a line does not explain it: the stiffness may change under the sliding probe
            # (an inclusion's flank); fitted again with the slope free along its travel
            along = _along(rec.positions[a:b], frame)
            graded = None if along is None else fit_contact_line(depth[a:b], fn[a:b], noise_n=noise,
                                                                rms_factor=rms_factor, along_mm=along)
            if graded is not None and not graded.flag:
                ft, centred = graded, True
            else:
                unexplained = True
        k, ks = (np.nan, np.nan) if unexplained else (ft.stiffness, ft.stiffness_std)
        bits = 0
        if unexplained or (ft.flag and ft.flag != NO_RISE):
            bits = scanfile.UNFIT
        elif ft.flag == NO_RISE:
            bits = scanfile.NO_CONTACT
        d = depth[a:b]
        h = np.maximum(d - ft.contact_mm, 0.0) if np.isfinite(ft.contact_mm) else d - d.min()
        # where the slope applies: the least-squares slope of F = k(s) h weighs k by h^2
        w = np.ones(b - a) if centred or not (h > 0).any() else h * h
        pos = np.average(rec.positions[a:b], axis=0, weights=w)
        u, v, _ = frame.coordinates(pos)
        rows.append((u, v, pos, k, ks, -ft.contact_mm, ft.contact_std, bits, ft.rms_n,
                     float(rec.t[a:b].mean()), a, b - 1))
    u, v, pos, k, ks, h, hs, bits, r, t, first, last = zip(*rows)
    return RampEstimates(np.array(u), np.array(v), np.array(pos), np.array(k), np.array(ks), np.array(h),
                         np.array(hs), np.array(bits, np.uint32), np.array(r), np.array(t), np.array(first),
                         np.array(last), frame, noise)

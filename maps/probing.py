"""Force-depth probing records from any robot: read, check, reduce to stiffness samples.

A record is a long-format CSV, one row per depth step of each probed point::

    point,x_mm,y_mm,z_mm,nx,ny,nz,fx_n,fy_n,fz_n

the probe position (mm) and the measured force vector (N) at that step, with the point's
outward surface normal (repeated on each of its rows; any length but zero). For each
point:

- the indentation of step j is the displacement along -n from the point's first step,
  d_j = (p_0 - p_j) . n / |n|;
- the normal force is F_j = s f_j . n / |n|, with s = +1 when the forces are the
  tissue's push on the probe and -1 when they are the probe's push on the tissue
  (``sign="auto"`` takes the one under which the force rises with depth at most points);
- the noise sigma of F is measured from all points at once: the robust spread of each
  step's deviation from the straight line through its two neighbours (exact zero for a
  noiseless straight ramp, and a kink at contact is one outlier among many);
- contact is the first step whose force exceeds the free-space level by
  ``contact_sigma`` noise sigmas; the free-space level is the first step's force when
  that is within those sigmas of zero (the probe starts in the air: its reading is the
  sensor's zero), else zero (the record starts in contact: forces as tared, and the
  first step is in contact); the stiffness is the least-squares slope of F over d
  on the steps from contact on (``maps.forcedepth.fit_force_depth``, the one used for
  the robot's own surface-search scans), and the surface point is where that line meets
  zero force;
- the whole ramp is also fitted with a spherical Hertz contact whose contact point is
  free (``maps.contact``): Young's modulus with its error, unless a flat punch's line
  explains the ramp decisively better. Where Hertz explains it decisively better than
  the line (a record has few steps: weaker evidence than a scan's dense ramp), contact is
  its contact point instead of the threshold's (a threshold declares contact late on a
  curve that starts flat, and a record that begins in contact has its contact before
  the first step), and the stiffness's steps are those it puts in contact.

Points are mapped in the surface's own coordinates (``SurfaceFrame``): a plane fitted
to the surface points gives in-surface u, v (u along the data's x as seen in the plane)
and the height h above it.
"""
from __future__ import annotations

import csv
import hashlib
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .contact import assess_ramp
from .forcedepth import fit_force_depth
from .robust import robust_sigma

COLUMNS = ("point", "x_mm", "y_mm", "z_mm", "nx", "ny", "nz", "fx_n", "fy_n", "fz_n")
#: sign conventions of the force columns: name -> s in F = s f . n
SIGNS = {"plus": 1.0, "minus": -1.0}
SIGN_TEXT = {1.0: "f . n (the tissue's push on the probe)", -1.0: "-f . n (the probe's push on the tissue)"}
#: points closer than this (mm) are the same point probed twice
SAME_POINT_MM = 1e-6
#: a depth may go back this far (mm) before it counts as a reversal (float round-off)
DEPTH_TOL_MM = 1e-6

# What a record may hold, checked while it is read and before any array is sized from it:
# a finite but absurd cell (1e300 mm, 1e305 N) overflows the fits' squares, and the
# reduced records are dense (points x longest ramp) arrays, as is the scan file's copy.
#: the largest |coordinate| of a probe position, mm (10 m)
MAX_POSITION_MM = 1e4
#: the largest |component| of a force, N
MAX_FORCE_N = 1e4
#: the largest |time| of a reading, s (about 30 years)
MAX_TIME_S = 1e9
#: the longest point id, characters (stored as a fixed-width string: each id costs the
#: longest one's width)
MAX_ID_CHARS = 256
#: the most depth steps of one point (a rig's surface-search ramp has 5, an export 13)
MAX_STEPS = 10_000
#: the most cells of the dense (points x longest ramp) arrays, about 50 MB per 3-vector
MAX_CELLS = 2_000_000
#: the magnitude bound and unit of each numeric column (normals: any length but zero)
BOUNDS = {"x_mm": (MAX_POSITION_MM, "mm"), "y_mm": (MAX_POSITION_MM, "mm"), "z_mm": (MAX_POSITION_MM, "mm"),
          "fx_n": (MAX_FORCE_N, "N"), "fy_n": (MAX_FORCE_N, "N"), "fz_n": (MAX_FORCE_N, "N"),
          "t_s": (MAX_TIME_S, "s")}


def out_of_bounds(column: str, v: float) -> str | None:
    """Why the value ``v`` of ``column`` is beyond what a record may hold (None: it is
    not), as the end of a message naming the file, line and column."""
    bound = BOUNDS.get(column)
    if bound is None or abs(v) <= bound[0]:
        return None
    return f"{v:g} is beyond +/-{bound[0]:g} {bound[1]}; check the units (mm, N, s) or drop the row"


class ProbingError(ValueError):
    """A probing record that cannot be read; the message names the file, line and column."""


@dataclass
class ProbingRecords:
    """The rows of a probing record, grouped by point (in order of appearance).

    ids : list of str, (n,)
    positions : list of ndarray (m_i, 3), mm, each point's probe positions
    forces : list of ndarray (m_i, 3), N
    normals : ndarray (n, 3), unit outward normals
    lines : list of int, (n,), the CSV line of each point's first row
    source : the file's path, sha256 and row count
    recorded_normals : ndarray (n, 3), the normals as the file gives them
    """

    ids: list
    positions: list
    forces: list
    normals: np.ndarray
    lines: list
    source: dict = field(default_factory=dict)
    recorded_normals: np.ndarray | None = None

    def __len__(self):
        return len(self.ids)


def read_probing_csv(path) -> ProbingRecords:
    """Read and check a probing CSV (see the module docstring).

    Raises
    ------
    ProbingError
        One line naming the file, line and column: a missing column, a value that is not
        a finite number, a zero normal or one that changes within a point, a point with
        one step, a depth that goes back, a point whose rows are not together, two
        points at the same place.
    """
    from .textinput import read_input
    path = Path(path)
    raw, text = read_input(path, what="a probing CSV", error=ProbingError)
    # the csv module's own line splitting: a quoted field may hold a line break, and the
    # line numbers stay those of the file
    rows = csv.reader(io.StringIO(text, newline=""))
    header = next(rows, None)
    if header is None:
        raise ProbingError(f"{path}: is empty; a probing CSV starts with the header {','.join(COLUMNS)}")
    header = [h.strip() for h in header]
    twice = sorted({c for c in header if c in COLUMNS and header.count(c) > 1})
    if twice:
        raise ProbingError(f"{path} line 1: column(s) {', '.join(twice)} appear twice; give each column once")
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        sep = next((f" (the columns look separated by {name}: use commas, and a point for decimals)"
                    for ch, name in ((";", "';'"), ("\t", "tabs")) if len(header) == 1 and ch in header[0]), "")
        raise ProbingError(f"{path} line 1: missing column(s) {', '.join(missing)}; the header must hold "
                           f"{','.join(COLUMNS)}{sep}")
    col = {c: header.index(c) for c in COLUMNS}
    ids, lines, blocks = [], [], []
    seen: dict[str, int] = {}
    nrows = 0
    while True:
        try:
            row = next(rows)
        except StopIteration:
            break
        except csv.Error as exc:
            raise ProbingError(f"{path} line {rows.line_num}: {exc}") from None
        lineno = rows.line_num
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise ProbingError(f"{path} line {lineno}: {len(row)} values, the header has {len(header)} columns; "
                               "give one value per column (no trailing comma)")
        pid = row[col["point"]].strip()
        if not pid:
            raise ProbingError(f"{path} line {lineno}, column 'point': empty; every row names its point")
        if len(pid) > MAX_ID_CHARS:
            raise ProbingError(f"{path} line {lineno}, column 'point': an id of {len(pid):,} characters, over the "
                               f"limit of {MAX_ID_CHARS}; give each point a shorter id")
        vals = []
        for c in COLUMNS[1:]:
            s = row[col[c]].strip()
            try:
                if "_" in s:   # float() reads "1_0" as 10
                    raise ValueError
                v = float(s)
            except ValueError:
                raise ProbingError(f"{path} line {lineno}, column '{c}': {s!r} is not a number") from None
            if not math.isfinite(v):
                raise ProbingError(f"{path} line {lineno}, column '{c}': {s} is not a finite number; drop the row "
                                   "or the point")
            why = out_of_bounds(c, v)
            if why:
                raise ProbingError(f"{path} line {lineno}, column '{c}': {why}")
            vals.append(v)
        nrows += 1
        if not ids or ids[-1] != pid:
            if pid in seen:
                raise ProbingError(f"{path} line {lineno}, column 'point': point {pid!r} again (its rows began on "
                                   f"line {seen[pid]}); a point's rows must be together, each point once")
            seen[pid] = lineno
            ids.append(pid)
            lines.append(lineno)
            blocks.append([])
        blocks[-1].append((lineno, vals))
        if len(blocks[-1]) > MAX_STEPS:
            raise ProbingError(f"{path} line {lineno}: point {pid!r} has more than {MAX_STEPS:,} depth steps, the "
                               f"limit of a point (its rows began on line {lines[-1]}); thin its ramp or split the record")
    if not ids:
        raise ProbingError(f"{path}: has a header but no rows")
    longest = max(range(len(blocks)), key=lambda i: len(blocks[i]))
    if len(ids) * len(blocks[longest]) > MAX_CELLS:
        # the reduced records are (points x longest ramp) arrays: refused before they are made
        raise ProbingError(f"{path}: {len(ids):,} points x {len(blocks[longest]):,} steps (point {ids[longest]!r}, "
                           f"line {lines[longest]}, has the longest ramp) = {len(ids) * len(blocks[longest]):,} "
                           f"force-depth cells, over the limit of {MAX_CELLS:,}; thin the ramps or split the record")
    positions, forces, normals, recorded = [], [], [], []
    units = []
    for pid, first, block in zip(ids, lines, blocks):
        a = np.array([v for _, v in block])
        if len(a) < 2:
            raise ProbingError(f"{path} line {first}: point {pid!r} has one step; a stiffness needs a force-depth "
                               "ramp of at least two steps")
        n = a[:, 3:6]
        u = unit_rows(n)
        if not np.all(np.isfinite(u[0])):
            raise ProbingError(f"{path} line {first}, columns nx,ny,nz: point {pid!r} has a zero normal; give its "
                               "outward surface normal")
        bad = np.nonzero(~(np.linalg.norm(u - u[0], axis=1) <= 1e-6))[0]
        if len(bad):
            ln = block[bad[0]][0]
            raise ProbingError(f"{path} line {ln}, columns nx,ny,nz: the normal of point {pid!r} differs from its "
                               f"first row's (line {first}); a point has one normal")
        units.append((a, u[0]))
    # a probe pressing in moves along -n; along +n at most points, the normals point inward
    outward = sum(1 for a, nu in units if (a[-1, 0:3] - a[0, 0:3]) @ nu > DEPTH_TOL_MM)
    if outward > len(units) / 2:
        raise ProbingError(f"{path}: at {outward} of {len(units)} points the probe moves along +n, away from the "
                           "sample: the normals point into it; give outward normals (or negate nx,ny,nz)")
    for pid, first, block, (a, nu) in zip(ids, lines, blocks, units):
        p = a[:, 0:3]
        d = (p[0] - p) @ nu
        back = np.nonzero(np.diff(d) < -DEPTH_TOL_MM)[0]
        if len(back):
            ln = block[back[0] + 1][0]
            raise ProbingError(f"{path} line {ln}, columns x_mm,y_mm,z_mm: the depth of point {pid!r} goes back "
                               f"({d[back[0]]:.4g} -> {d[back[0] + 1]:.4g} mm along -n); a point's steps go deeper, "
                               "one after another")
        positions.append(p)
        forces.append(a[:, 6:9])
        normals.append(nu)
        recorded.append(a[0, 3:6])
    first_p = np.array([p[0] for p in positions])
    from scipy.spatial import cKDTree
    pairs = sorted(cKDTree(first_p).query_pairs(SAME_POINT_MM))
    if pairs:
        i, j = pairs[0]
        raise ProbingError(f"{path} line {lines[j]}: point {ids[j]!r} starts where point {ids[i]!r} (line {lines[i]}) "
                           "does; a place is probed once (merge or drop one)")
    source = {"file": str(path), "name": path.name, "sha256": hashlib.sha256(raw).hexdigest(), "rows": nrows}
    return ProbingRecords(ids, positions, forces, np.array(normals), lines, source, np.array(recorded))


def unit_rows(n):
    """Rows of ``n`` (m, 3) scaled to unit length without over- or underflow (any length
    but zero is a direction); NaN rows for zero vectors."""
    n = np.asarray(n, float)
    big = np.max(np.abs(n), axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = n / big
        return u / np.linalg.norm(u, axis=1, keepdims=True)


def step_noise(depths, forces) -> float:
    """Robust noise sigma of normal forces along force-depth ramps, N: each interior
    step's deviation from the line through its two neighbours, divided by its standard
    deviation under white noise (sqrt(1 + w1^2 + w2^2) sigma), then 1.4826 MAD.

    depths, forces : sequences of (m_i,) arrays, mm and N.
    """
    dev = []
    for d, f in zip(depths, forces):
        d = np.asarray(d, float)
        f = np.asarray(f, float)
        if len(d) < 3:
            continue
        span = d[2:] - d[:-2]
        ok = span > 0
        w1 = np.where(ok, (d[2:] - d[1:-1]) / np.where(ok, span, 1), 0.5)
        w2 = 1 - w1
        e = f[1:-1] - (w1 * f[:-2] + w2 * f[2:])
        dev.append((e / np.sqrt(1 + w1 ** 2 + w2 ** 2))[ok])
    if not dev:
        return float("nan")
    e = np.concatenate(dev)
    if len(e) < 3:
        return float("nan")
    return float(robust_sigma(e))


@dataclass(frozen=True)
class SurfaceFrame:
    """A plane fitted to surface points: origin (3,), in-plane axes e1, e2 and the
    outward normal e3 (each (3,), unit, right-handed), all in the data's frame, mm.
    In-surface coordinates of p: u = (p - origin) . e1 + origin_x, v = (p - origin) . e2
    + origin_y (anchored at the points' centroid, so for a level plane u = x, v = y, and a
    slight tilt shifts nothing there); its height h = (p - origin) . e3."""

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    e3: np.ndarray

    @classmethod
    def fit(cls, points, normals) -> "SurfaceFrame":
        """Least-squares plane through ``points`` (n, 3) (SVD of the centred points),
        its normal turned to agree with the mean of ``normals`` (n, 3); e1 is the data's
        x axis projected into the plane (its y axis when x is nearly normal to it)."""
        P = np.asarray(points, float)
        c = P.mean(axis=0)
        if len(P) >= 3:
            _, sv, vt = np.linalg.svd(P - c, full_matrices=False)
            e3 = vt[2] if sv[1] > 1e-9 * max(sv[0], 1e-300) else np.mean(normals, axis=0)
        else:
            e3 = np.mean(normals, axis=0)
        e3 = e3 / np.linalg.norm(e3)
        if e3 @ np.mean(normals, axis=0) < 0:
            e3 = -e3
        ref = np.array([1.0, 0.0, 0.0]) if abs(e3[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = ref - (ref @ e3) * e3
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(e3, e1)
        return cls(c, e1, e2, e3)

    def coordinates(self, points):
        """(u, v, h) of ``points`` (..., 3), mm."""
        P = np.asarray(points, float) - self.origin
        return P @ self.e1 + self.origin[0], P @ self.e2 + self.origin[1], P @ self.e3

    @property
    def tilt_deg(self) -> float:
        """The angle between the plane's normal and the data's z axis, degrees."""
        return float(np.degrees(np.arccos(np.clip(abs(self.e3[2]), 0, 1))))

    def to_dict(self) -> dict:
        return {k: [float(v) for v in getattr(self, k)] for k in ("origin", "e1", "e2", "e3")}


def check_layout(pts: "ProbedPoints", path) -> None:
    """ProbingError when the probed places cannot make a map: fewer than 4, all on one
    line, or so close together that the positions are surely not in mm."""
    from .scattered import nearest_spacing
    n = len(pts.u)
    if n < 4:
        raise ProbingError(f"{path}: has {n} probed point(s); a map needs at least 4")
    X = np.column_stack([pts.u, pts.v])
    sv = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    h = nearest_spacing(X)
    if h < 0.01:
        raise ProbingError(f"{path}: the probed points are a median {h:.3g} mm apart: are the positions in mm "
                           "(x_mm, y_mm, z_mm)?")
    if sv[1] < 1e-3 * sv[0] or sv[1] < h:
        raise ProbingError(f"{path}: the probed points lie on one line (across it they span "
                           f"{2 * sv[1] / np.sqrt(n):.3g} mm); a map needs them spread over an area")


def diagnose(pts: "ProbedPoints", min_contact_steps: int) -> str:
    """Why few points gave a stiffness, for the user."""
    from .scanfile import NO_CONTACT, UNFIT
    n = len(pts.u)
    if not np.nanmax(pts.depths) > DEPTH_TOL_MM:
        return "no point's probe moves along -n (every depth is 0): check the positions and the normals"
    none = int(((pts.flags & NO_CONTACT) != 0).sum())
    unfit = int(((pts.flags & UNFIT) != 0).sum())
    longest = int(np.max(np.sum(np.isfinite(pts.depths), axis=1)))
    if unfit >= none:
        return (f"{unfit} of {n} points have fewer than {min_contact_steps} steps in contact, or no rising line "
                f"(--min-contact-steps; the longest ramp has {longest} steps)")
    return (f"at {none} of {n} points the force never rises out of the noise (sigma {pts.noise_n:.3g} N) above the "
            f"free-space level: check the force sign (--force-sign; used {SIGN_TEXT[pts.sign]}) and that the ramps reach "
            "into the tissue")


@dataclass
class ProbedPoints:
    """Probing records reduced to stiffness samples (one row per point).

    u, v : (n,) in-surface coordinates, mm; h : (n,) height above the fitted plane, mm
    stiffness : (n,) N/mm (NaN where flagged); fit_rms : (n,) N; flags : (n,) uint32
    (``maps.scanfile`` bits: NO_CONTACT, UNFIT); contact_step : (n,) int (-1: none)
    depths, normal_forces : (n, K) mm and N, NaN-padded to the longest ramp
    surface_points : (n, 3) mm, where each point's force-depth line meets zero force
    (its first step where there is no line)
    sign : s of F = s f . n; sign_how : how it was chosen; noise_n : the force noise, N
    frame : SurfaceFrame; records : the ProbingRecords
    modulus, modulus_std : (n,) kPa, the Hertz fit's (NaN where it gives none);
    contact_depth : (n,) mm, its contact point from the first step; stiffness_span : (n,)
    mm, the depth span the stiffness was fitted over; modulus_why : (n,) why a point has
    no modulus ("" where it has one)
    """

    u: np.ndarray
    v: np.ndarray
    h: np.ndarray
    stiffness: np.ndarray
    fit_rms: np.ndarray
    flags: np.ndarray
    contact_step: np.ndarray
    depths: np.ndarray
    normal_forces: np.ndarray
    surface_points: np.ndarray
    sign: float
    sign_how: str
    noise_n: float
    frame: SurfaceFrame
    records: ProbingRecords
    modulus: np.ndarray = None
    modulus_std: np.ndarray = None
    contact_depth: np.ndarray = None
    stiffness_span: np.ndarray = None
    modulus_why: list = None

    @property
    def usable(self) -> np.ndarray:
        return np.isfinite(self.stiffness)


def _choose_sign(depths, fdotn):
    """+1 or -1: the sign under which the force rises with depth at most points."""
    slopes = np.array([fit_force_depth(d, f).stiffness for d, f in zip(depths, fdotn)])
    slopes = slopes[np.isfinite(slopes)]
    rising = int((slopes > 0).sum())
    falling = int((slopes < 0).sum())
    if rising >= falling:
        return 1.0, f"detected: f . n rises with depth at {rising} of {len(slopes)} points"
    return -1.0, f"detected: f . n falls with depth at {falling} of {len(slopes)} points"


def reduce_records(rec: ProbingRecords, *, sign: str = "auto", contact_sigma: float = 5.0,
                   min_contact_steps: int = 3, tip_radius_mm: float = 0.75, poisson: float = 0.5,
                   thickness_mm: float | None = None) -> ProbedPoints:
    """Indentation, normal force, contact and stiffness of each point, and the surface
    frame (see the module docstring).

    Parameters
    ----------
    sign : "auto", "plus" (F = f . n) or "minus" (F = -f . n)
    contact_sigma : contact when the force exceeds the free-space level by this many noise
        sigmas (see the module docstring)
    min_contact_steps : a point with fewer steps in contact is flagged UNFIT (NO_CONTACT
        when its force never rises), its stiffness NaN
    tip_radius_mm, poisson, thickness_mm : the Hertz fit's tip radius R (mm), the
        sample's Poisson ratio and its thickness over a rigid support (mm; None: a
        half-space), see ``maps.contact.fit_hertz``
    """
    from .scanfile import NO_CONTACT, UNFIT

    if sign not in ("auto", *SIGNS):
        raise ValueError(f"sign must be auto, plus or minus, got {sign!r}")
    if not (math.isfinite(contact_sigma) and contact_sigma > 0):
        raise ValueError(f"contact_sigma must be a positive number of sigmas, got {contact_sigma}")
    if int(min_contact_steps) != min_contact_steps or min_contact_steps < 2:
        raise ValueError(f"min_contact_steps must be an integer >= 2, got {min_contact_steps}")
    n = len(rec)
    depths = [(p[0] - p) @ nu for p, nu in zip(rec.positions, rec.normals)]
    fdotn = [f @ nu for f, nu in zip(rec.forces, rec.normals)]
    # a ramp whose probe does not move (a sub-micrometre span, whose squares underflow
    # the fits) tells neither the sign nor the noise, and is flagged below
    moving = [bool(np.ptp(d) > DEPTH_TOL_MM) for d in depths]
    ramps = [(d, f) for d, f, m in zip(depths, fdotn, moving) if m]
    if sign == "auto":
        s, how = _choose_sign([d for d, _ in ramps], [f for _, f in ramps])
    else:
        s, how = SIGNS[sign], "as given (--force-sign " + sign + ")"
    F = [s * f for f in fdotn]
    noise = step_noise([d for d, _ in ramps], [s * f for _, f in ramps])
    K = max(len(d) for d in depths)
    D = np.full((n, K), np.nan)
    FF = np.full((n, K), np.nan)
    k = np.full(n, np.nan)
    rms = np.full(n, np.nan)
    flags = np.zeros(n, np.uint32)
    contact = np.full(n, -1, int)
    surf = np.array([p[0] for p in rec.positions], float)
    level = contact_sigma * noise if math.isfinite(noise) and noise > 0 else 0.0
    E, E_sd, dc, span = (np.full(n, np.nan) for _ in range(4))
    why = [""] * n
    sig = noise if math.isfinite(noise) and noise > 0 else None
    for i, (d, f) in enumerate(zip(depths, F)):
        D[i, :len(d)] = d
        FF[i, :len(f)] = f
        if not moving[i]:
            flags[i] |= UNFIT
            why[i] = f"the probe moves {np.ptp(d):.3g} mm along -n: no ramp to fit"
            continue
        mech = assess_ramp(d, f, tip_radius_mm=tip_radius_mm, poisson=poisson, noise_n=sig, thickness_mm=thickness_mm)
        hz = mech.hertz
        c_fit = None
        if not hz.ok:
            why[i] = hz.flag
        elif not mech.has_modulus:
            why[i] = "a flat punch's line explains the ramp decisively better than the Hertz contact"
        else:
            E[i], E_sd[i], dc[i] = hz.modulus_kpa, hz.modulus_std_kpa, hz.contact_mm
            # a record's few steps are weak evidence (the rig's own export has five): its
            # contact moves only where Hertz explains it decisively better than a line
            if mech.law == "hertz":
                c_fit = int(np.searchsorted(d, hz.contact_mm, side="right"))   # the first step beyond it
        free = f[0] if abs(f[0]) <= level else 0.0
        above = np.nonzero(f - free > level)[0]
        if c_fit is None and not len(above):
            flags[i] |= NO_CONTACT
            continue
        c = c_fit if c_fit is not None else int(above[0])
        contact[i] = c
        if len(d) - c < min_contact_steps:
            flags[i] |= UNFIT
            continue
        fit = fit_force_depth(d[c:], f[c:])
        if not (math.isfinite(fit.stiffness) and fit.stiffness > 0):
            flags[i] |= UNFIT
            continue
        k[i], rms[i] = fit.stiffness, fit.rms_n
        span[i] = float(d[-1] - (dc[i] if c_fit is not None else d[c]))
        surf[i] = rec.positions[i][0] - fit.zero_depth_mm * rec.normals[i]
    frame = SurfaceFrame.fit(surf, rec.normals)
    u, v, h = frame.coordinates(surf)
    return ProbedPoints(u, v, h, k, rms, flags, contact, D, FF, surf, s, how, noise, frame, rec,
                        modulus=E, modulus_std=E_sd, contact_depth=dc, stiffness_span=span, modulus_why=why)

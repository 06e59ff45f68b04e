"""Continuous palpation: the sample slides under the probe along raster lines while the
indentation oscillates, and stiffness and surface height come from the stream.

The method
----------
The stage carries the sample at constant speed along lines ``line_spacing_mm`` apart
(serpentine). Z follows the surface predicted so far, plus a raised-cosine indentation
whose every half period (a *ramp*) runs from ``depth_mm - modulation_mm`` below the
predicted surface (just above it, by default) to ``depth_mm`` below it, or back. Each
ramp is one force-depth record: its readings, sensed into normal forces, are fitted with
the contact point free (``maps.forcedepth.fit_contact_line``), which gives the stiffness
(N/mm) and the surface's stage Z where it was taken, each with its standard deviation.
The surface estimates update the prediction the next ramps follow.

Friction. A sliding tip feels Coulomb friction along the sample's motion as well as the
normal push. Eq (21)'s point contact with friction admits exactly that: the force lies in
the plane of the normal n_n and a tangent n_t, and the stage's own motion gives n_t (the
slip direction, in BDS through ``[probe] stage_x``). Three actuator forces observe the
plane only when its two directions enter the two sensible combinations independently
(``estimator.contact_plane_conditioning``); the lines run along the stage axis whose
slip the pose observes best, and a plan whose both axes are unobservable is refused.

Plans are data (``SlidingPlan``: lines, ramps, price), apart from the engine that runs
them on devices (``slide``), so a plan is checked against the soft limits and priced
before anything moves. The engine runs on the simulated rig (its streamed path and
readings, ``SimStage.sim_slide`` and ``SimLoadCells.sim_stream``) and on real devices
(the path streamed with ``Stage.follow_path``, each reading paired with the stage
position at its own time); the stream it keeps
(readings, positions, the slip direction of each) can be sensed again with another prior
(``estimate_stream``), which is how the fixed-tangent baseline is measured.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

import estimator as est
from maps.forcedepth import NO_RISE, fit_contact_line
from stage.base import stage_axes_in_bds
from stage.motion import MotionModel

from .jobs import rig_clock
from .procedure import ForceSensor

#: below this conditioning of eq (21)'s plane (``estimator.contact_plane_conditioning``) a
#: slip direction counts as unobservable: the friction would leak into the sensed normal
#: force amplified 20-fold or more over the readings' noise
MIN_CONDITIONING = 0.05


@dataclass(frozen=True)
class SlidingSettings:
    """How a sliding scan moves and reads; mm, mm/s, Hz, N.

    line_spacing_mm : distance between lines (a ball of 5 mm is crossed by three).
    speed_mm_s : sliding speed along a line.
    modulation_mm : depth span of each ramp (peak to peak).
    modulation_hz : indentation cycles per second (two ramps each).
    depth_mm : deepest indentation below the predicted surface; the shallowest is
        depth_mm - modulation_mm (negative: above the surface, so every ramp brackets
        its contact point and the fit finds the surface).
    rate_hz : load-cell readings per second while sliding.
    lift_mm : height above the predicted surface for the moves between lines.
    baseline_readings : free-space readings averaged before each line (tau_free).
    max_force_n, contact_force_n : the force limit, and the force that means contact
        in the first line's surface search (``[probe]``'s).
    search_range_mm, approach_feed_mm_min, feed_mm_min : the first line's surface search
        and the travel moves (``[probe]``, ``[stage]``).
    """

    line_spacing_mm: float = 1.5
    speed_mm_s: float = 6.0
    modulation_mm: float = 0.6
    modulation_hz: float = 2.5
    depth_mm: float = 0.5
    rate_hz: float = 200.0
    lift_mm: float = 1.0
    baseline_readings: int = 20
    max_force_n: float = 2.0
    contact_force_n: float = 0.02
    search_range_mm: float = 2.0
    approach_feed_mm_min: float = 150.0
    feed_mm_min: float = 600.0

    def __post_init__(self):
        for name in ("line_spacing_mm", "speed_mm_s", "modulation_mm", "modulation_hz", "depth_mm", "rate_hz",
                     "lift_mm", "max_force_n", "contact_force_n", "search_range_mm", "approach_feed_mm_min",
                     "feed_mm_min"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if self.modulation_mm <= 0 or self.depth_mm <= self.modulation_mm / 2:
            raise ValueError(f"depth_mm = {self.depth_mm:g} must exceed half of modulation_mm = "
                             f"{self.modulation_mm:g}: most of every ramp must be in contact")
        if self.rate_hz < 8 * 2 * self.modulation_hz:
            raise ValueError(f"rate_hz = {self.rate_hz:g} gives fewer than 8 readings per ramp at modulation_hz = "
                             f"{self.modulation_hz:g}; raise rate_hz or lower modulation_hz")
        if int(self.baseline_readings) < 1:
            raise ValueError(f"baseline_readings must be >= 1, got {self.baseline_readings}")

    @property
    def readings_per_ramp(self) -> int:
        return int(round(self.rate_hz / (2 * self.modulation_hz)))

    def peak_z_acceleration(self) -> float:
        """The raised cosine's largest Z acceleration, mm/s^2: (span / 2) (2 pi f)^2."""
        return self.modulation_mm / 2 * (2 * math.pi * self.modulation_hz) ** 2


@dataclass(frozen=True)
class SlideLine:
    """One line of a sliding scan: along stage axis ``axis`` (0 = X, 1 = Y) from
    ``start_mm`` to ``end_mm`` (in travel order) at ``across_mm`` on the other axis."""

    index: int
    axis: int
    across_mm: float
    start_mm: float
    end_mm: float

    @property
    def direction(self) -> float:
        return 1.0 if self.end_mm >= self.start_mm else -1.0

    def point(self, along, z):
        """Stage positions (m, 3) at ``along`` (m,) on the line, Z ``z`` (m,)."""
        along = np.asarray(along, float)
        p = np.empty(along.shape + (3,))
        p[..., self.axis] = along
        p[..., 1 - self.axis] = self.across_mm
        p[..., 2] = z
        return p


def slip_conditioning(psi, normal, stage_x, length_mm) -> tuple[float, float]:
    """Eq (21)'s plane conditioning for sliding along stage X and along stage Y (the slip
    directions of each in BDS through ``stage_axes_in_bds``)."""
    axes = stage_axes_in_bds(normal, stage_x)
    return tuple(float(est.contact_plane_conditioning(psi, axes[2], axes[i], length_mm)) for i in (0, 1))


@dataclass(frozen=True)
class SlidingPlan:
    """The lines of a sliding scan over the region, and their timing.

    Parameters
    ----------
    x_mm, y_mm : (lo, hi) of the region, stage mm.
    settings : SlidingSettings.
    axis : 0 (lines along X) or 1 (along Y); ``SlidingPlan.for_pose`` chooses it from
        the pose's sensibility.
    """

    x_mm: tuple[float, float]
    y_mm: tuple[float, float]
    settings: SlidingSettings = field(default_factory=SlidingSettings)
    axis: int = 0

    def __post_init__(self):
        for name in ("x_mm", "y_mm"):
            lo, hi = (float(v) for v in getattr(self, name))
            if not hi > lo:
                raise ValueError(f"{name} must be [lo, hi] with lo < hi, got {list(getattr(self, name))}")
        if self.axis not in (0, 1):
            raise ValueError(f"axis must be 0 (X) or 1 (Y), got {self.axis!r}")

    @classmethod
    def for_pose(cls, x_mm, y_mm, settings, psi, normal, stage_x, length_mm) -> "SlidingPlan":
        """The plan whose lines run along the stage axis with the better-observed slip."""
        cx, cy = slip_conditioning(psi, normal, stage_x, length_mm)
        if max(cx, cy) < MIN_CONDITIONING:
            raise ValueError(
                f"neither stage axis can slide at this pose: eq (21)'s plane is unobservable for slip along X "
                f"(conditioning {cx:.3f}) and along Y ({cy:.3f}); set [probe] stage_x to the stage's real mounting, "
                "or change theta_l_deg / delta_deg")
        return cls(tuple(x_mm), tuple(y_mm), settings, 0 if cx >= cy else 1)

    @property
    def lines(self) -> tuple[SlideLine, ...]:
        along = (self.x_mm, self.y_mm)[self.axis]
        across = (self.x_mm, self.y_mm)[1 - self.axis]
        span = across[1] - across[0]
        n = int(math.ceil(span / self.settings.line_spacing_mm - 1e-9)) + 1
        cs = np.linspace(across[0], across[1], n)
        return tuple(SlideLine(i, self.axis, float(c), *((along[0], along[1]) if i % 2 == 0 else (along[1], along[0])))
                     for i, c in enumerate(cs))

    @property
    def length_mm(self) -> float:
        """A line's length, mm."""
        along = (self.x_mm, self.y_mm)[self.axis]
        return float(along[1] - along[0])

    def ramps_per_line(self) -> int:
        """Whole ramps a line holds at the sliding speed."""
        s = self.settings
        along = (self.x_mm, self.y_mm)[self.axis]
        return int(math.floor((along[1] - along[0]) / s.speed_mm_s * 2 * s.modulation_hz + 1e-9))

    def candidate_points(self) -> np.ndarray:
        """The planned ramps' places (n, 2) mm, line by line in travel order: where each
        ramp's middle slides. Row r is line r // ramps_per_line's ramp r % ramps_per_line."""
        s = self.settings
        half = 1.0 / (2 * s.modulation_hz)
        k = self.ramps_per_line()
        out = []
        for ln in self.lines:
            along = ln.start_mm + ln.direction * s.speed_mm_s * (np.arange(k) + 0.5) * half
            out.append(ln.point(along, np.zeros(k))[:, :2])
        return np.concatenate(out) if out else np.zeros((0, 2))

    def __len__(self) -> int:
        return len(self.lines) * self.ramps_per_line()

    def next_step(self, history):
        """The first planned ramp not in ``history`` ({row: value}), or None when every one
        is (the engine slides whole lines; this says whether anything is left)."""
        return next((i for i in range(len(self)) if i not in history), None)

    @property
    def readings(self) -> int:
        """Readings the stream holds when every ramp is slid whole."""
        return len(self) * self.settings.readings_per_ramp

    def price(self, motion: MotionModel | None = None, *, surface_z_mm: float = 0.0, start=None) -> float:
        """Predicted duration of the scan on a flat surface at ``surface_z_mm``, s: the steps
        of ``slide``. Per line the travel ``lift_mm`` above the surface to its start, the
        baseline, the descent to the shallowest depth at the approach feed, the ramps with
        the speed-up before them (v / a), and the lift at its end; the first line's
        surface search as an approach over ``lift_mm`` and the return. ``start``: where
        the stage stands before the scan (None: the first line's travel is not priced).
        """
        m = motion or MotionModel()
        s = self.settings
        half = 1.0 / (2 * s.modulation_hz)
        clear, shallow = surface_z_mm - s.lift_mm, surface_z_mm + s.depth_mm - s.modulation_mm
        ends_deep = self.ramps_per_line() % 2 == 1
        total, here = 0.0, None if start is None else np.asarray(start, float)
        for i, ln in enumerate(self.lines):
            at = ln.point([ln.start_mm], [clear])[0]
            if here is not None:
                if here[2] > clear:
                    up = np.array([here[0], here[1], clear])
                    total += m.move_time(here, up, s.feed_mm_min)
                    here = up
                total += m.move_time(here, at, s.feed_mm_min)
            total += s.baseline_readings / s.rate_hz
            if i == 0:
                touch = at + [0, 0, s.lift_mm]
                total += m.move_time(at, touch, s.approach_feed_mm_min) + m.move_time(touch, at, s.feed_mm_min)
            total += m.move_time(at, at + [0, 0, shallow - clear], s.approach_feed_mm_min)
            total += self.ramps_per_line() * half + s.speed_mm_s / m.accel_mm_s2[self.axis]
            end = ln.point([ln.start_mm + ln.direction * s.speed_mm_s * self.ramps_per_line() * half],
                           [surface_z_mm + (s.depth_mm if ends_deep else s.depth_mm - s.modulation_mm)])[0]
            here = end + [0, 0, clear - end[2]]
            total += m.move_time(end, here, s.feed_mm_min)
        return total

    def path_length_mm(self) -> float:
        """The stage's path, mm: the lines, the moves across between them and each line's
        lift and descent (the modulation's own Z travel not counted)."""
        s = self.settings
        along = (self.x_mm, self.y_mm)[self.axis]
        ls = self.lines
        across = abs(ls[-1].across_mm - ls[0].across_mm)
        return len(ls) * (along[1] - along[0] + 2 * (s.lift_mm + s.depth_mm)) + across

    def check(self, limits, surface_z_mm: float) -> None:
        """Raise ``LimitError`` if a line's ends, lifted or at full depth, leave the soft
        limits (the path is straight between them)."""
        s = self.settings
        for ln in self.lines:
            for a in (ln.start_mm, ln.end_mm):
                for dz in (-s.lift_mm, s.depth_mm):
                    limits.check(*ln.point([a], [surface_z_mm + dz])[0])


@dataclass
class Stream:
    """What a sliding scan read, one row per reading (m rows).

    t_s : time of each reading on the rig's clock, s.
    position : stage position of each reading (m, 3), mm.
    velocity : stage velocity (m, 3), mm/s.
    tau : raw readings (m, 3), N.
    tau_free : the line's free-space baseline (m, 3), N.
    followed_z : the surface's stage Z the path followed at each reading (the prediction
        then), mm: a ramp's depth is measured from it, so that a surface that slopes under
        the sliding tip does not tilt the force-depth line (over one ramp a 1.5 degree
        slope moves 0.03 mm, 5 % of the ramp's span, with the ramp's sign).
    line, ramp : which line and which ramp of it (ramps counted over the scan).
    noise_n : the line's normal-force noise (std of its baseline's sensed forces), N.
    """

    t_s: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    tau: np.ndarray
    tau_free: np.ndarray
    followed_z: np.ndarray
    line: np.ndarray
    ramp: np.ndarray
    noise_n: np.ndarray

    @classmethod
    def concatenate(cls, parts) -> "Stream":
        parts = list(parts)
        if not parts:
            z3 = np.zeros((0, 3))
            return cls(np.zeros(0), z3, z3, z3, z3, np.zeros(0), np.zeros(0, int), np.zeros(0, int), np.zeros(0))
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("t_s", "position", "velocity", "tau", "tau_free", "followed_z", "line", "ramp", "noise_n")))

    def __len__(self):
        return len(self.t_s)


@dataclass
class Estimates:
    """One row per ramp (n rows): where it was taken and what its fit says.

    x, y : mean stage X, Y of the ramp's readings in contact, mm.
    position : (n, 3): x, y and the surface's stage Z there, mm.
    stiffness, stiffness_std : N/mm (NaN where flagged).
    surface_z, surface_std : stage Z of the contact point, mm (NaN where not bracketed).
    time : the ramp's middle on the rig's clock, s.
    line : the line of each.
    flags : "" for a usable estimate, else why not.
    """

    x: np.ndarray
    y: np.ndarray
    position: np.ndarray
    stiffness: np.ndarray
    stiffness_std: np.ndarray
    surface_z: np.ndarray
    surface_std: np.ndarray
    time: np.ndarray
    line: np.ndarray
    flags: list

    @property
    def usable(self) -> np.ndarray:
        return np.array([f == "" for f in self.flags], bool) & np.isfinite(self.stiffness)

    def __len__(self):
        return len(self.x)


@dataclass
class SlidingResult:
    plan: SlidingPlan
    estimates: Estimates
    stream: Stream
    duration_s: float
    stops: list = field(default_factory=list)     # why lines were cut short
    conditioning: float = float("nan")             # eq (21)'s plane along the slip (MIN_CONDITIONING)
    #: real devices: the median half round trip of the stage's status queries and of the
    #: load cells' readings, s (how uncertain each one's time, and so the pairing, is)
    pairing_s: tuple | None = None


class SlipSensor:
    """Normal forces of readings sensed with eq (21)'s plane through each reading's slip
    direction (``slip=True``), or through one fixed tangent (the baseline that ignores
    the slip). One ``ForceSensor`` per slip axis: a line and its reverse share a plane."""

    def __init__(self, psi, params: est.RobotParams, normal, tangent, stage_x, *, slip: bool = True):
        self.axes = stage_axes_in_bds(normal, stage_x)
        self.normal = self.axes[2]
        self.slip = slip
        self.length_mm = params.length_mm
        self.psi = np.asarray(psi, float)
        self._fixed = ForceSensor(psi, params, est.ContactPrior.point_contact(self.normal, tangent))
        self._per_axis = {}
        for i in (0, 1):
            if est.contact_plane_conditioning(psi, self.normal, self.axes[i], params.length_mm) >= MIN_CONDITIONING:
                self._per_axis[i] = ForceSensor(psi, params, est.ContactPrior.point_contact(self.normal, self.axes[i]))

    def at_rest(self, tau, tau_free):
        """f . n_n (m,), N, of readings taken with the stage at rest or moving along the
        normal (no slip: the configured tangent's plane, as a discrete scan senses)."""
        return self._fixed.normal_force(tau, tau_free)

    def force(self, tau, tau_free, axis: int):
        """The sensed contact force f (m, 3) in BDS, N (eq 21's plane through the slip)."""
        sensor = self._fixed if not self.slip else self._per_axis.get(axis)
        if sensor is None:
            raise est.InsensibleError(f"slip along stage {'XY'[axis]} is not observable at this pose")
        return sensor.wrench(tau, tau_free)[..., :3]

    def normal_force(self, tau, tau_free, axis: int):
        """f . n_n (m,), N, for readings taken while sliding along stage ``axis``."""
        if not self.slip:
            return self._fixed.normal_force(tau, tau_free)
        if axis not in self._per_axis:
            raise est.InsensibleError(f"slip along stage {'XY'[axis]} is not observable at this pose")
        return self._per_axis[axis].normal_force(tau, tau_free)


def flag_bits(flag: str) -> int:
    """A ramp's flag as the scan file's row flags (``maps.scanfile``): the force limit
    (the ramp that met it and the rest of its line), no rise of the force (no contact),
    any other failed fit (unfit)."""
    from maps import scanfile
    if not flag:
        return 0
    if flag.startswith(("force limit", "skipped")):
        return scanfile.FORCE_LIMIT
    if flag == NO_RISE:
        return scanfile.NO_CONTACT
    return scanfile.UNFIT


def estimate_ramp(position, followed_z, force, noise_n: float, axis: int, min_in_contact: int = 5):
    """One ramp's estimate: (x, y, stiffness, stiffness_std, surface_z, surface_std,
    flag) from its stage positions (m, 3) mm, the surface Z the path followed (m,) mm
    and the normal forces (m,) N, slid along stage ``axis``.

    The fit is of force against the depth below the followed surface; the contact depth,
    added to the followed surface there, is the surface's stage Z. A ramp the line
    explains (rms within ``fit_contact_line``'s bound) gives its slope, placed where the
    slope applies: its readings' X, Y weighted by the squared indentation (the least-squares
    slope of F = k(s) h is the h^2-weighted mean of k along the ramp). One it does not,
    because the stiffness under the sliding tip changes within the ramp (an inclusion's
    flank), is fitted again with the slope free to change along the slide (``along_mm``),
    and gives the stiffness at the ramp's middle, placed there. The plain line first: the
    changing slope costs it about 2.5 times the noise where the tissue is uniform.
    """
    depth = position[:, 2] - followed_z
    fit = fit_contact_line(depth, force, noise_n=noise_n, min_in_contact=min_in_contact)
    centred = False
    if fit.flag.startswith("rms"):
        along = position[:, axis] - position[:, axis].mean()
        graded = fit_contact_line(depth, force, noise_n=noise_n, min_in_contact=min_in_contact, along_mm=along)
        if not graded.flag:
            fit, centred = graded, True
    if np.isfinite(fit.contact_mm):
        at = int(np.argmin(np.abs(depth - fit.contact_mm)))
        surface = float(followed_z[at] + fit.contact_mm)
        h = np.maximum(depth - fit.contact_mm, 0.0)
    else:
        surface = float("nan")
        h = depth - depth.min()
    # where the slope applies: a slope fitted to F = k(s) h weighs each reading's k by h^2
    w = np.ones(len(position)) if centred or not (h > 0).any() else h * h
    x, y = np.average(position[:, 0], weights=w), np.average(position[:, 1], weights=w)
    return x, y, fit.stiffness, fit.stiffness_std, surface, fit.contact_std, fit.flag


def estimate_stream(stream: Stream, sensor: SlipSensor, axis: int) -> Estimates:
    """The estimates of every ramp of ``stream``, sensed by ``sensor``."""
    rows = []
    if len(stream):
        force = sensor.normal_force(stream.tau, stream.tau_free, axis)
        ramps, first = np.unique(stream.ramp, return_index=True)
        bounds = list(first[np.argsort(first)]) + [len(stream)]
        for a, b in zip(bounds[:-1], bounds[1:]):
            sl = slice(a, b)
            r = estimate_ramp(stream.position[sl], stream.followed_z[sl], force[sl], float(stream.noise_n[a]), axis)
            rows.append(r + (float(stream.t_s[sl].mean()), int(stream.line[a])))
    return _estimates(rows)


def _estimates(rows) -> Estimates:
    if not rows:
        e = np.zeros(0)
        return Estimates(e, e, np.zeros((0, 3)), e, e, e, e, e, np.zeros(0, int), [])
    x, y, k, ks, z, zs, flag, t, line = zip(*rows)
    x, y, z = np.array(x), np.array(y), np.array(z)
    return Estimates(x, y, np.column_stack([x, y, z]), np.array(k), np.array(ks), z, np.array(zs), np.array(t),
                     np.array(line, int), list(flag))


#: surface estimates a prediction averages
RECENT = 8
#: neighbouring estimates a finished line's surface profile is smoothed over
SMOOTH = 5


class SurfaceFollower:
    """The surface's stage Z predicted along a line from the estimates so far.

    Along the current line: the previous line's profile shifted by how far this line's
    last estimates lie from it; on the first line, a straight line through its last
    estimates; before any estimate, the previous line's profile (extrapolated across
    from the two lines before it), or the first line's surface search.
    """

    def __init__(self, z0: float):
        self.z0 = float(z0)
        self.lines: list[tuple[np.ndarray, np.ndarray]] = []   # finished lines: (along, z), sorted
        self.cur_a: list[float] = []
        self.cur_z: list[float] = []

    @classmethod
    def from_estimates(cls, z0: float, lines, along, surface_z, usable) -> "SurfaceFollower":
        """The follower as it stood after ``lines`` (the line indices finished, in order),
        rebuilt from their recorded estimates: ``along`` (each estimate's place along its
        line, mm), ``surface_z`` (mm), ``usable`` and its line (``lines`` per estimate)
        given as arrays of one length; exactly the one that slid them, as the estimates
        are added in the order they were taken."""
        f = cls(z0)
        line_of, along, surface_z, usable = (np.asarray(a) for a in (lines, along, surface_z, usable))
        for ln in list(dict.fromkeys(line_of.tolist())):
            sel = (line_of == ln) & usable & np.isfinite(surface_z)
            for a, z in zip(along[sel], surface_z[sel]):
                f.add(float(a), float(z))
            f.end_line()
        return f

    def add(self, along: float, z: float) -> None:
        self.cur_a.append(float(along))
        self.cur_z.append(float(z))

    def end_line(self) -> None:
        """The line's estimates become its profile, smoothed over ``SMOOTH`` neighbours: the
        next line follows the profile's slope within each ramp, and the slope between two
        single noisy estimates would tilt the ramps' depth axes by their noise."""
        a, z = np.array(self.cur_a), np.array(self.cur_z)
        o = np.argsort(a)
        a, z = a[o], z[o]
        if len(z) >= SMOOTH:
            k = SMOOTH // 2
            zp = np.pad(z, k, mode="edge")
            z = np.convolve(zp, np.ones(SMOOTH) / SMOOTH, mode="valid")
        self.lines.append((a, z) if len(a) else self.lines[-1] if self.lines else (np.array([0.0]),
                                                                                np.array([self.z0])))
        self.cur_a, self.cur_z = [], []

    def _profile(self, k: int, along):
        a, z = self.lines[k]
        return np.interp(along, a, z)

    def predict(self, along: float) -> float:
        if self.lines:
            base = self._profile(-1, along)
            if len(self.lines) >= 2 and not self.cur_a:      # across the lines: the tilt so far
                base = base + (base - self._profile(-2, along))
            if self.cur_a:
                prev = self._profile(-1, np.array(self.cur_a[-RECENT:]))
                base = self._profile(-1, along) + float(np.median(np.array(self.cur_z[-RECENT:]) - prev))
            return float(base)
        if len(self.cur_a) >= RECENT:   # a slope from fewer would tilt the ramps by its noise
            a, z = np.array(self.cur_a[-RECENT:]), np.array(self.cur_z[-RECENT:])
            slope, icpt = np.polyfit(a, z, 1)
            return float(icpt + slope * along)
        if self.cur_a:
            return float(np.median(self.cur_z[-RECENT:]))
        return self.z0


class NoSurface(Exception):
    """The first line's approach met no surface within its range."""


#: readings at the start of the first line's approach that set its reference force (the
#: probe is still ``lift_mm`` above the expected surface; 8 readings cover 0.2 mm at the
#: default approach)
SEARCH_REFERENCE_READINGS = 8


def _search_surface(stage, loadcells, sensor: SlipSensor, tau_free, s: SlidingSettings) -> float:
    """The first line's surface: a guarded approach from where the stage stands (``lift_mm``
    above the expected surface) until the normal force rises ``contact_force_n`` and five
    noise sigmas above the approach's own first readings, over ``lift_mm +
    search_range_mm`` at most; the stage Z where it did.

    The reference is the moving probe's, not the baseline at rest: the actuation lines'
    friction takes another value once the probe moves (Coulomb's, one way), which offsets
    every reading of the approach alike (up to the friction's +/-5 g a line)."""
    top = float(stage.position()[2])
    first, hit = [], {}

    def monitor(pos):
        f = float(sensor.at_rest(loadcells.read(1), tau_free)[0])
        if len(first) < SEARCH_REFERENCE_READINGS:
            first.append(f)
            return False
        ref, sigma = float(np.median(first)), float(np.std(first, ddof=1))
        if f - ref > max(s.contact_force_n, 5.0 * sigma):
            hit["z"] = float(pos[2])
            return True
        return False

    stage.guarded_move(z=top + s.lift_mm + s.search_range_mm, feed=s.approach_feed_mm_min, monitor=monitor)
    if "z" not in hit:
        raise NoSurface(f"no surface found within {s.search_range_mm:g} mm past Z = {top + s.lift_mm:g} mm at "
                        "the first line's start (check [scan] surface_z_mm); lifted")
    return hit["z"]


def slide(plan: SlidingPlan, stage, loadcells, sensor: SlipSensor, *, surface_z_mm: float,
          follow: "SurfaceFollower | None" = None, first_line: int = 0, on_ramp=None, check=None,
          stop_at_force_limit: bool = False) -> SlidingResult:
    """Run ``plan`` on the devices and return its estimates and stream: on the simulated
    rig through its model of the sliding contact (``_slide_simulated``), on real devices
    by streaming the path and pairing readings with the stage's reports
    (``_slide_streamed``).

    Per line (``SlidingPlan.price`` prices the same steps): travel at ``lift_mm`` above
    the predicted surface to its start, read the free-space baseline, (first line: find
    the surface), descend to the ramps' shallowest depth and slide, one ramp at a time:
    the ramp's path (Z on the surface predicted so far), its readings, their normal
    forces (checked against the force limit: past it the line stops and the ramp is
    flagged), the ramp's fit, and the prediction updated from it; then lift.

    A resumed scan starts at ``first_line`` with ``follow`` rebuilt from the lines before
    it (``SurfaceFollower.from_estimates``). ``on_ramp(row, stream, estimate)`` is called
    after every planned ramp, in order: ``row`` is the ramp's index in the plan
    (``SlidingPlan.candidate_points``), ``stream`` its readings (None for the ramps a
    force stop skipped) and ``estimate`` the row of ``Estimates``' fields. ``check()`` is
    called before each ramp (Ctrl+C, SIGTERM: it raises, the caller makes the stage safe).
    ``stop_at_force_limit``: after a line the force limit cut short (its rest recorded as
    skipped), lift and slide no further line.
    """
    s = plan.settings
    shallow = s.depth_mm - s.modulation_mm
    clock0 = rig_clock(stage, loadcells)
    parts, rows, stops = [], [], []
    for ln in plan.lines[first_line:]:
        a0 = ln.start_mm
        z_pred = follow.predict(a0) if follow is not None else surface_z_mm
        clear = ln.point([a0], [z_pred - s.lift_mm])[0]
        if stage.position()[2] > clear[2]:
            stage.move_to(z=clear[2], feed=s.feed_mm_min)
        stage.move_to(*clear, feed=s.feed_mm_min)
        base = loadcells.read(int(s.baseline_readings))
        tau_free = base.mean(axis=0)
        noise = max(float(np.std(sensor.at_rest(base, tau_free), ddof=1)) if len(base) > 1 else 0.0, 1e-6)
        if follow is None:
            follow = SurfaceFollower(_search_surface(stage, loadcells, sensor, tau_free, s))
            z_pred = follow.z0
            stage.move_to(z=z_pred - s.lift_mm, feed=s.feed_mm_min)
        stopped = None
        # the descent is guarded as a discrete scan's approach is: a surface nearer than
        # predicted stops it at the force limit, and the line is skipped
        limit = s.max_force_n

        over = [0]

        def over_limit(_pos):
            # two readings in a row: a reading garbled on the line is not the tissue
            over[0] = over[0] + 1 if float(sensor.at_rest(loadcells.read(1), tau_free)[0]) > limit else 0
            return over[0] >= 2

        if stage.guarded_move(z=z_pred + shallow, feed=s.approach_feed_mm_min, monitor=over_limit).stopped:
            stopped = f"force limit {limit:g} N reached descending to the line"
            stops.append(f"line {ln.index}: the force limit {limit:g} N was reached descending to its start at "
                         f"{np.round(stage.position(), 3).tolist()}; the line was skipped")
        line = _Line(ln, plan, follow, tau_free, noise, clock0, rows, parts, stops, on_ramp)
        if stopped is None:
            if hasattr(loadcells, "sim_stream"):
                stopped = _slide_simulated(line, stage, loadcells, sensor, check)
            else:
                stopped = _slide_streamed(line, stage, loadcells, sensor, check)
        line.skip_rest(stopped)
        follow.end_line()
        here = stage.position()
        stage.move_to(z=follow.predict((here[0], here[1])[ln.axis]) - s.lift_mm, feed=s.feed_mm_min)
        if stopped is not None and stop_at_force_limit:
            break
    pairing = None
    if not hasattr(loadcells, "sim_stream") and getattr(stage, "round_trips_s", None) \
            and getattr(loadcells, "round_trips_s", None):
        pairing = (0.5 * float(np.median(stage.round_trips_s)), 0.5 * float(np.median(loadcells.round_trips_s)))
    return SlidingResult(plan, _estimates(rows), Stream.concatenate(parts), rig_clock(stage, loadcells) - clock0,
                         stops, slip_conditioning(sensor.psi, sensor.normal, sensor.axes[0], sensor.length_mm)[plan.axis], pairing)


class _Line:
    """One line's bookkeeping, shared by the simulated and the streamed engines: the ramps
    finished (their rows, readings, the callbacks, the surface prediction updated), and the
    rest of a line the force limit stopped."""

    def __init__(self, ln, plan, follow, tau_free, noise, clock0, rows, parts, stops, on_ramp):
        self.ln, self.plan, self.s, self.follow = ln, plan, plan.settings, follow
        self.tau_free, self.noise, self.clock0 = tau_free, noise, clock0
        self.rows, self.parts, self.stops, self.on_ramp = rows, parts, stops, on_ramp
        self.per_line = plan.ramps_per_line()
        self.half = 1.0 / (2 * self.s.modulation_hz)
        self.done = 0            # ramps of the line finished

    def ramp_start(self, j: int) -> float:
        """Where ramp ``j`` of the line begins, mm along its axis."""
        return self.ln.start_mm + self.ln.direction * self.s.speed_mm_s * j * self.half

    def surface_of(self, j: int, t):
        """The surface ramp ``j``'s path follows at its times ``t`` (s since the line
        began): the prediction as it stands when the ramp is planned, from its start to
        its end, linear across the ramp (its updates land between ramps, so their jitter
        never enters a ramp's depth axis)."""
        a, b = self.follow.predict(self.ramp_start(j)), self.follow.predict(self.ramp_start(j + 1))
        return a + (b - a) * (np.asarray(t, float) - j * self.half) / self.half, (b - a) / self.half

    def path_of(self, j: int, t):
        """Ramp ``j``'s stage positions (m, 3) and velocities (m, 3) at times ``t`` (m,)
        since the line began, and the surface they follow (m,): along the line at the
        sliding speed, Z on the surface plus the raised-cosine indentation."""
        s, ln = self.s, self.ln
        surf, dz = self.surface_of(j, t)
        phase = 2 * math.pi * s.modulation_hz * np.asarray(t, float)
        z = surf + s.depth_mm - s.modulation_mm + s.modulation_mm * (1 - np.cos(phase)) / 2
        pos = ln.point(self.ln.start_mm + ln.direction * s.speed_mm_s * np.asarray(t, float), z)
        vel = np.zeros_like(pos)
        vel[:, ln.axis] = ln.direction * s.speed_mm_s
        vel[:, 2] = dz + s.modulation_mm * math.pi * s.modulation_hz * np.sin(phase)
        return pos, vel, surf

    def finish(self, part: "Stream", force, stopped: str | None):
        """Ramp ``self.done``'s readings ``part`` with their normal forces: its fit, its row
        and callback, and the prediction updated from a usable one."""
        ln = self.ln
        j = self.done
        row_no = ln.index * self.per_line + j
        if len(part) == 0:
            # no reading paired on its stretch (a line held up for the whole ramp): flagged
            nan = float("nan")
            mid = ln.point([self.ramp_start(j) + ln.direction * self.s.speed_mm_s * 0.5 * self.half], [nan])[0]
            r = (mid[0], mid[1], nan, nan, nan, nan, stopped or "unfit: no reading was paired with the stage's "
                 "reports on this ramp (a serial line held up)")
        else:
            r = estimate_ramp(part.position, part.followed_z, force, self.noise, ln.axis)
            if stopped is not None:
                r = r[:6] + (stopped,)
        r = r + (float(part.t_s.mean()) if len(part) else float("nan"), ln.index)
        if len(part):
            self.parts.append(part)
        self.rows.append(r)
        self.done += 1
        if self.on_ramp is not None:
            self.on_ramp(row_no, part if len(part) else None, r)
        if stopped is None and r[6] == "" and np.isfinite(r[4]):
            self.follow.add((r[0], r[1])[ln.axis], r[4])

    def force_stop(self, reason: str, where) -> str:
        self.stops.append(f"line {self.ln.index}: the force limit {self.s.max_force_n:g} N was reached at "
                          f"{np.round(where, 3).tolist()}; the rest of the line was skipped")
        return reason

    def skip_rest(self, stopped: str | None):
        """The ramps of a line the force limit stopped: rows flagged skipped, no readings."""
        if stopped is None:
            return
        nan = float("nan")
        ln = self.ln
        for j in range(self.done, self.per_line):
            skipped = ln.point([self.ramp_start(j) + ln.direction * self.s.speed_mm_s * 0.5 * self.half], [nan])[0]
            r = (skipped[0], skipped[1], nan, nan, nan, nan, f"skipped: {stopped}", nan, ln.index)
            self.rows.append(r)
            if self.on_ramp is not None:
                self.on_ramp(ln.index * self.per_line + j, None, r)
        self.done = self.per_line

    def stream(self, t_s, pos, vel, tau, surf, j) -> "Stream":
        k = len(t_s)
        return Stream(np.asarray(t_s, float), pos, vel, tau, np.broadcast_to(self.tau_free, (k, 3)).copy(), surf,
                      np.full(k, self.ln.index), np.full(k, self.ln.index * self.per_line + j), np.full(k, self.noise))


def _slide_simulated(line: _Line, stage, loadcells, sensor, check) -> str | None:
    """The line's ramps on the simulated rig: each ramp's path computed, its readings
    streamed from the rig's physics at once (``SimLoadCells.sim_stream``), the stage moved
    along it (``SimStage.sim_slide``); the readings past the force limit are cut. Returns
    why the line stopped early, or None."""
    s, ln = line.s, line.ln
    m = s.readings_per_ramp
    half = line.half
    accel = stage.motion.accel_mm_s2[ln.axis]
    for j in range(line.per_line):
        if check is not None:
            check()
        t = (np.arange(m) + 0.5) * (half / m) + j * half          # time since the line began
        pos, vel, surf = line.path_of(j, t)
        tau = loadcells.sim_stream(pos, vel, key=ln.index, first=j * m)
        force = sensor.normal_force(tau, line.tau_free, ln.axis)
        over = np.nonzero(force > s.max_force_n)[0]
        cut = int(over[0]) + 1 if len(over) else m
        now = rig_clock(stage, loadcells) - line.clock0
        part = line.stream(now + (t[:cut] - j * half), pos[:cut], vel[:cut], tau[:cut], surf[:cut], j)
        # the line's speed-up (v / a, a trapezoid's extra) is spent before its first ramp
        stage.sim_slide(pos[:cut], cut * half / m + (s.speed_mm_s / accel if j == 0 else 0.0))
        stopped = None
        if len(over):
            stopped = line.force_stop(f"force limit {s.max_force_n:g} N reached ({force[over[0]]:.2f} N)", pos[over[0]])
        line.finish(part, force[:cut], stopped)
        if stopped is not None:
            return stopped
    return None


#: a report or reading whose time is less certain than this (half its exchange), s, is
#: not paired (0.1 mm of travel at 6 mm/s): one that came late behind a held-up line
PAIRING_MAX_S = 0.015

#: straight segments a streamed ramp's path is cut into (the raised cosine's chord error
#: is then span / 2 (pi / 16)^2 / 2, 6 um at the default 0.6 mm span)
SEGMENTS_PER_RAMP = 8


def _spikes(force, noise_n: float) -> np.ndarray:
    """Readings (m,) that stand alone off their neighbours' chord by more than ten noise
    sigmas and half the neighbours' own step: a reading garbled on the serial line into
    a valid-looking number (a digit changed), never a tissue, whose force changes by a few
    hundredths of a newton from one reading to the next. (m,) bool."""
    f = np.asarray(force, float)
    out = np.zeros(len(f), bool)
    if len(f) >= 3:
        chord = 0.5 * (f[:-2] + f[2:])
        out[1:-1] = np.abs(f[1:-1] - chord) > 10.0 * noise_n + 0.5 * np.abs(f[2:] - f[:-2])
    return out


def _slide_streamed(line: _Line, stage, loadcells, sensor, check) -> str | None:
    """The line's ramps on real devices: the path streamed to the stage
    (``Stage.follow_path``), ramp by ramp as the stage needs it, each ramp's Z on the
    prediction as it stands when the ramp is sent; one load-cell reading after every
    status report, stamped with the middle of its exchange (``LoadCells.read_timed``).

    The pairing: each reading's stage position is the reports' track interpolated at the
    reading's own time. Both are stamped at the middle of their round trips, when the
    devices took them, so the latency between a reading and the report it is paired with
    is measured on every exchange, not assumed; half of each round trip is what remains
    unknown (``pairing_s`` gives their medians). A ramp is the readings whose paired
    position lies within its stretch of the line, fitted once the stage has passed its
    end. The force limit stops the path where the force, run on at its present rate over
    the stage's stopping time (``prepared_s`` and one report), would pass it, on two
    readings in a row. Returns why the line stopped early, or None.
    """
    s, ln = line.s, line.ln
    half, m, k = line.half, s.readings_per_ramp, SEGMENTS_PER_RAMP
    ramp_len = s.speed_mm_s * half
    run_on_s = float(getattr(stage, "prepared_s", 0.0)) + float(getattr(stage, "poll_s", 0.0))
    followed = {}                       # ramp -> (surface at its start, slope per s)
    rt, rtau, rf, track_t, track_p = [], [], [], [], []
    stop = {"reason": None, "at": None}
    last_f = [0.0, -math.inf]           # the last reading's force and time, for its rate
    over = [0]                          # readings in a row past the force limit

    def along(p):
        return (np.asarray(p, float)[..., ln.axis] - ln.start_mm) * ln.direction

    def batches():
        prev = stage.position()
        for j in range(line.per_line):
            if check is not None:
                check()
            t = (np.arange(1, k + 1) / k) * half + j * half
            surf, slope = line.surface_of(j, t)
            followed[j] = (float(surf[-1] - slope * half), float(slope))
            pos, _, _ = line.path_of(j, t)
            seg = np.linalg.norm(np.diff(np.vstack([prev, pos]), axis=0), axis=1)
            prev = pos[-1]
            yield pos, np.maximum(seg / (half / k) * 60.0, 1.0)

    def finish_ramps(upto_mm: float, final: bool = False):
        """Fit the ramps whose stretch ends before ``upto_mm`` along the line (``final``:
        every ramp the line reached)."""
        last = line.per_line - 1
        if stop["reason"] is not None:
            last = min(last, max(0, int(along(stop["at"]) // ramp_len)))
        if line.done > last or not (final or (line.done + 1) * ramp_len < upto_mm):
            return
        if len(track_t) < 2:     # nothing to pair with: the ramps reached are flagged so
            if final:
                while line.done <= last:
                    line.finish(line.stream([], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0),
                                            line.done), np.zeros(0), stop["reason"] if line.done == last else None)
            return
        tt, tp = np.array(track_t), np.array(track_p)
        t_read = np.array(rt)
        paired = np.nonzero(t_read <= tt[-1])[0]          # later ones wait for the next report
        pos = np.column_stack([np.interp(t_read[paired], tt, tp[:, i]) for i in range(3)])
        speed = np.gradient(tp, tt, axis=0)      # the track's times increase strictly (plausible())
        a = along(pos)
        while line.done <= last and (final or (line.done + 1) * ramp_len < upto_mm):
            j = line.done
            inside = (a >= j * ramp_len) | (j == 0)
            if j < line.per_line - 1:
                inside &= a < (j + 1) * ramp_len
            idx = np.nonzero(inside)[0]
            if len(idx) > m:    # the stream keeps readings_per_ramp slots a ramp: kept evenly
                idx = idx[np.round(np.linspace(0, len(idx) - 1, m)).astype(int)]
            rows = paired[idx]
            keep = ~_spikes(np.array(rf)[rows], line.noise)
            idx, rows = idx[keep], rows[keep]
            z0, slope = followed.get(j, (float("nan"), 0.0))
            surf = z0 + slope * (a[idx] - j * ramp_len) / s.speed_mm_s     # the surface the path followed there
            vel = np.column_stack([np.interp(t_read[rows], tt, speed[:, i]) for i in range(3)])
            part = line.stream(t_read[rows] - line.clock0, pos[idx], vel, np.array(rtau).reshape(-1, 3)[rows], surf, j)
            line.finish(part, np.array(rf)[rows], stop["reason"] if j == last and stop["reason"] else None)

    def plausible(t_rep, pos) -> bool:
        """A report the stage could have made: it moved from the last one trusted no
        faster than the path goes (with the reports' 1 um resolution). A report garbled
        into a valid-looking one (a digit changed on the line) would pair readings with a
        place the stage never was, and finish ramps it has not reached."""
        t_last, p_last = (track_t[-1], track_p[-1]) if track_t else (t_started, start)
        dt = t_rep - t_last
        return dt > 0 and float(np.linalg.norm(np.asarray(pos) - p_last)) <= 2.0 * top_speed * dt + 0.005

    def monitor(t_rep, pos, unc):
        # only what is well timed and plausible is paired: a report or a reading that came
        # late (a line held up, a reply asked again) still counts for the force limit
        trusted = unc <= PAIRING_MAX_S and plausible(t_rep, pos)
        if trusted:
            track_t.append(float(t_rep))
            track_p.append(np.asarray(pos, float))
        tau, t_read, t_unc = loadcells.read_timed(1)
        f = float(sensor.normal_force(tau, line.tau_free, ln.axis)[0])
        if t_unc[0] <= PAIRING_MAX_S:
            rt.append(float(t_read[0]))
            rtau.append(tau[0])
            rf.append(f)
        if stop["reason"] is not None:
            return True
        rate = (f - last_f[0]) / (t_read[0] - last_f[1]) if t_read[0] > last_f[1] else 0.0
        last_f[:] = f, float(t_read[0])
        # two readings in a row: one garbled into a valid-looking number (a digit changed on
        # the line) is not the tissue; the run-on covers the reading this waits for
        over[0] = over[0] + 1 if f + max(rate, 0.0) * run_on_s > s.max_force_n else 0
        if over[0] >= 2:
            stop["at"] = np.asarray(pos, float)
            stop["reason"] = line.force_stop(f"force limit {s.max_force_n:g} N reached ({f:.2f} N)", pos)
            return True
        if trusted:
            finish_ramps(float(along(pos)))
        return False

    start, t_started = stage.position(), time.monotonic()
    # the path's fastest: the sliding speed with the modulation's Z speed and a surface
    # sloping up to 1 in 10
    top_speed = math.hypot(s.speed_mm_s, s.modulation_mm * math.pi * s.modulation_hz + s.speed_mm_s * 0.1)
    stage.follow_path(batches(), monitor=monitor)
    finish_ramps(math.inf, final=True)
    return stop["reason"]

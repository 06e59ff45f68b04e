"""The per-point probing procedure, as data.

A procedure is a generator that yields steps (``Move``, ``Read``, ``Dwell``) and receives
each step's outcome; it returns the point's ``PointResult``. It touches no device: the
engine (``palpation.run``) executes the steps on a stage and load cells, a dry run
executes the same steps on a nominal simulated rig to price them with the motion model,
and tests drive it step by step. So there is one definition of what a probe does.

Two procedures ([probe] surface):

``fixed``: travel at ``surface_z - safe_z``, a free-space baseline, a guarded descent to
``surface_z + depth`` (the force limit is checked at every reading on the way), settle,
average the readings, retract; stiffness = force / depth (the paper's Experiment II).

``search``: the surface is found at each point. The approach starts just above the
surface predicted from the points already probed (a plane through the neighbours'
contacts) and moves slowly toward it, reading the load cells all the way; contact is
declared when the normal force exceeds both ``contact_force_n`` and 5 noise sigmas of
the point's own baseline on two readings in a row. From there the probe indents
``depth_mm`` more at the same slow feed, recording force and depth; the readings are
reduced to ``depth_steps`` equally spaced force-depth points and the stiffness is the
least-squares slope through them (which cancels the contact-threshold offset), and the
surface Z where that line meets zero force. The whole ramp, the readings before contact
included, is also fitted with a spherical Hertz contact whose contact point is free
(``maps.contact``): Young's modulus with its error, and the contact point, unless a
flat punch's line explains the ramp decisively better. Where Hertz fits better than the
line, the stiffness's force-depth points start at its contact point, not at the
threshold's (which declares contact late on a curve that starts flat), and their span is
recorded beside the stiffness, and the surface is that contact point (the next points'
approach starts from it), not where the line meets zero force. Then it holds (settle,
averaged readings: the static force at full depth) and retracts. With ``[probe] hold_s``
> 0 the hold is a record instead: every reading for that long, each with its time, and
the force's relaxation is fitted (``maps.relaxation``: a standard linear solid's
relaxation time, relaxed-to-instant modulus ratio and relaxed modulus); the static
force is then the hold's last readings'. No contact within ``search_range_mm`` past the
prediction: the point is flagged ``no_contact`` and the scan goes on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

import estimator as est
from maps import scanfile
from maps.contact import assess_ramp, fit_hertz, hertz_force, ramp_noise
from maps.forcedepth import NO_RISE, bin_force_depth, fit_force_depth
from maps.relaxation import fit_relaxation, recent_load_share, relaxed_ratio
from maps.robust import robust_sigma

NAN3 = np.full(3, np.nan)


class ForceSensor:
    """Contact wrench and normal force from actuator forces at one probing configuration.

    At a fixed configuration psi, eqs (16)-(20) are linear in tau: with a free-space
    reading, W = A (tau - tau_free); without one, W = b + A tau, b carrying the elastic
    model's grad E (eq 16). A and b are found once from ``estimator.sense_wrench`` (four
    solves), so a reading costs one 6x3 product: a guarded move reads the load cells
    hundreds of times per point.
    """

    def __init__(self, psi, params: est.RobotParams, prior: est.ContactPrior):
        z = np.zeros(3)
        self.b = est.sense_wrench(psi, z, params, prior)
        self.A = np.stack([est.sense_wrench(psi, e, params, prior, tau_free=z) for e in np.eye(3)], axis=-1)
        self.normal = prior.normal
        self._an = self.normal @ self.A[:3]      # normal force per N of tau
        self._bn = float(self.normal @ self.b[:3])

    def wrench(self, tau, tau_free=None) -> np.ndarray:
        """Sensed wrench [f; m] (..., 6), N and N mm, for readings tau (..., 3) N."""
        tau = np.asarray(tau, float)
        if tau_free is None:
            return tau @ self.A.T + self.b
        return (tau - tau_free) @ self.A.T

    def normal_force(self, tau, tau_free=None):
        """f . n_n (...), N: positive when the tissue pushes back."""
        tau = np.asarray(tau, float)
        if tau_free is None:
            return tau @ self._an + self._bn
        return (tau - tau_free) @ self._an


@dataclass(frozen=True)
class ProbeSettings:
    """What a procedure needs of the config, in mm, mm/min, N and s."""

    surface: str                 # "search" | "fixed"
    surface_z_mm: float
    safe_z_mm: float
    depth_mm: float
    depth_steps: int
    readings: int                # load-cell readings averaged at full depth ([probe] samples)
    settle_s: float
    max_force_n: float
    contact_force_n: float
    search_range_mm: float
    approach_margin_mm: float
    feed_mm_min: float
    approach_feed_mm_min: float
    baseline: str                # "each" | "once" | "none"
    free_force_n: float = 0.2    # the most a free-space baseline may read by the model alone
    z_limits_mm: tuple[float, float] = (-np.inf, np.inf)   # the stage's Z soft limits
    tip_radius_mm: float = 0.75  # the Hertz fit's tip radius R
    poisson: float = 0.5         # and the sample's Poisson ratio
    layer_mm: float | None = None   # the sample's thickness over its support (thin-layer correction), None: half-space
    hold_s: float = 0.0          # a recorded hold at full depth for the relaxation fit (surface search), s; 0: none

    @classmethod
    def from_config(cls, cfg) -> "ProbeSettings":
        p, s = cfg.probe, cfg.scan
        return cls(surface=p.surface, surface_z_mm=s.surface_z_mm, safe_z_mm=s.safe_z_mm,
                   depth_mm=p.depth_mm, depth_steps=p.depth_steps if p.surface == "search" else 1,
                   readings=p.samples, settle_s=p.settle_s, max_force_n=p.max_force_n,
                   contact_force_n=p.contact_force_n, search_range_mm=p.search_range_mm,
                   approach_margin_mm=p.approach_margin_mm, feed_mm_min=cfg.stage.feed_mm_min,
                   approach_feed_mm_min=p.approach_feed_mm_min, baseline=p.baseline,
                   free_force_n=p.free_force_n, z_limits_mm=tuple(cfg.stage.limits_mm[2]),
                   tip_radius_mm=p.tip_radius_mm, poisson=p.poisson_ratio, layer_mm=cfg.layer_mm() or None,
                   hold_s=p.hold_s if p.surface == "search" else 0.0)


# -- steps ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Watch:
    """Conditions that stop a guarded move, judged on every reading taken while it moves.

    tau_free : the free-space reading forces are measured against (None: the model's).
    limit_n : stop when the normal force exceeds this (the safety limit), N.
    contact_n : contact is the normal force rising more than this above the median of the
        move's first ``reference`` readings (taken in free space), on ``consecutive``
        readings in a row, N. Measuring the rise, not the level, makes contact immune to
        the offset a moving actuation line's friction adds to every reading of the move.
    then_mm : after contact, go on this much deeper and stop there ("depth"); None: stop
        at contact ("contact").
    record : keep every reading with its stage Z (the force-depth ramp).
    """

    tau_free: np.ndarray | None
    limit_n: float
    contact_n: float | None = None
    consecutive: int = 2
    reference: int = 3
    then_mm: float | None = None
    record: bool = False


class WatchJudge:
    """A guarded move's judgement of its ``Watch``, reading by reading: a pure state
    machine fed each reading's stage Z (mm), normal force (N), whether a load cell is
    saturated, and the force still to come while the stage comes to rest (``rise_n``, N);
    it touches no device (the executor reads them and feeds it).

    The limits hold on two readings in a row: a reading garbled on the line (the LC3
    protocol has no checksum) does not stop a scan, an overload stops it one reading
    later; a saturated cell hides the force, so it stops the move too. Contact is the
    force rising ``contact_n`` above the median of the move's first ``reference`` readings
    on ``consecutive`` readings in a row. After contact the move goes ``then_mm`` deeper,
    judged at the rest position (``reach_mm`` past where the judge says stop).

    ``stopped``: None while the move goes on, else "saturated", "limit", "contact" or
    "depth". ``contact_now``: contact was declared at the last reading fed."""

    def __init__(self, watch: Watch, reach_mm: float = 0.0):
        self.watch, self.reach_mm = watch, float(reach_mm)
        self.stopped: str | None = None
        self.contact_now = False
        self._ref: list[float] = []
        self._above = 0
        self._deep_at: float | None = None
        self._over = {"saturated": 0, "limit": 0}

    def feed(self, z: float, force_n: float, *, saturated: bool = False, rise_n: float = 0.0) -> bool:
        """Judge one reading; True when the move must stop (``stopped`` says why)."""
        w = self.watch
        self.contact_now = False
        self._over["saturated"] = self._over["saturated"] + 1 if saturated else 0
        self._over["limit"] = self._over["limit"] + 1 if force_n + rise_n > w.limit_n else 0
        if self._over["saturated"] >= 2:
            self.stopped = "saturated"
        elif self._over["limit"] >= 2:
            self.stopped = "limit"
        elif self.stopped is not None:
            pass        # coming to rest after a stop: judged only against the limits
        elif self._deep_at is not None:
            if z >= self._deep_at - self.reach_mm:
                self.stopped = "depth"
        elif w.contact_n is not None:
            if len(self._ref) < w.reference:
                self._ref.append(force_n)
                if len(self._ref) == w.reference:   # the median: one garbled reading must not hide the contact
                    self._ref.append(float(np.median(self._ref)))
                return False
            base = self._ref[-1] if self._ref else 0.0   # (reference = 0: the rise from zero)
            self._above = self._above + 1 if force_n - base > w.contact_n else 0
            if self._above >= w.consecutive:
                self.contact_now = True
                if w.then_mm is None:
                    self.stopped = "contact"
                else:
                    self._deep_at = z + w.then_mm
        return self.stopped is not None


@dataclass(frozen=True)
class Move:
    """Move the stage (None keeps an axis) at ``feed`` mm/min; guarded when ``watch`` is given.
    ``kind`` names the move for pricing and logs: travel, descend, approach, indent, retract."""

    x: float | None = None
    y: float | None = None
    z: float | None = None
    feed: float = 600.0
    watch: Watch | None = None
    kind: str = "move"


@dataclass(frozen=True)
class Read:
    """Take ``n`` load-cell readings; the outcome is an (n, 3) array, N."""

    n: int


@dataclass(frozen=True)
class Dwell:
    seconds: float


@dataclass(frozen=True)
class Record:
    """Read the load cells continuously for ``seconds``, each reading with its time on
    the rig's clock; the outcome is an (m, 4) array [t s from the step's start, tau1,
    tau2, tau3 N]."""

    seconds: float


@dataclass
class MoveResult:
    """Outcome of a Move: where it came to rest (mm); why it stopped early (None,
    "contact", "depth", "limit" or "saturated"); the normal force of the last reading (N);
    where contact was declared (mm, or None); and with ``record`` the readings as (m, 4)
    [z mm, tau1, tau2, tau3 N]."""

    position: np.ndarray
    stopped: str | None = None
    last_force_n: float = np.nan
    contact: np.ndarray | None = None
    trace: np.ndarray | None = None


@dataclass
class PointResult:
    """One probed point as the scan file records it (units as ``maps.scanfile``)."""

    tau_free: np.ndarray = field(default_factory=lambda: NAN3.copy())
    tau_contact: np.ndarray = field(default_factory=lambda: NAN3.copy())
    wrench: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    normal_force: float = np.nan
    stiffness: float = np.nan
    flags: int = 0
    surface_z: float = np.nan
    depths: np.ndarray | None = None
    forces: np.ndarray | None = None
    fit_rms: float = np.nan
    modulus: float = np.nan         # kPa, the Hertz fit's (surface search)
    modulus_std: float = np.nan     # kPa
    contact_z: float = np.nan       # mm, stage Z of the Hertz fit's contact point
    stiffness_span: float = np.nan  # mm, the depth span after contact the stiffness was fitted over
    relax_time: float = np.nan      # s, the hold's relaxation time (hold_s > 0)
    relax_time_std: float = np.nan  # s
    relaxed_ratio: float = np.nan   # E_inf / E_0
    relaxed_modulus: float = np.nan  # kPa, E_inf
    note: str = ""            # why a point is flagged, for the run's message
    fatal: bool = False       # the scan must stop whatever on_force_limit says (the probe touches at travel)
    #: stage Z of a contact the indentation after it did not confirm (no rise), or None
    unconfirmed_z: float | None = None
    silent: bool = False      # the ramp had a gap: a line went quiet for a moment

    def fields(self) -> dict:
        """The values ``scanfile.Recorder.record`` takes (the wrench as force, N, and moment, N*mm)."""
        out = {k: getattr(self, k) for k in ("tau_free", "tau_contact", "normal_force", "stiffness",
                                             "flags", "surface_z", "depths", "forces", "fit_rms", "modulus",
                                             "modulus_std", "contact_z", "stiffness_span", "relax_time",
                                             "relax_time_std", "relaxed_ratio", "relaxed_modulus")}
        w = np.asarray(self.wrench, float).reshape(6)
        out["force"], out["moment"] = w[:3], w[3:]
        return out


# -- surface prediction ----------------------------------------------------------------------

class SurfacePredictor:
    """Predicts the stage Z of the surface at a grid point from the contacts found so far.

    A least-squares plane through the contacts within ``radius_steps`` lattice steps (three
    or more, not on one line), whose rms residual sets the approach margin; one or two
    neighbours give their mean; none, the configured ``surface_z_mm`` with the whole
    ``search_range_mm`` as margin. Points enter in lattice order, so the prediction is a
    pure function of the set of contacts: a resumed scan predicts what the uninterrupted
    one did.
    """

    def __init__(self, step_mm: float, settings: ProbeSettings, radius_steps: int = 2):
        self.step = float(step_mm)
        self.s = settings
        self.r = int(radius_steps)
        self._z: dict[tuple[int, int], tuple[float, float, float]] = {}

    def _key(self, x, y):
        return (int(round(x / self.step)), int(round(y / self.step)))

    def add(self, x: float, y: float, surface_z: float) -> None:
        if math.isfinite(surface_z):
            self._z[self._key(x, y)] = (float(x), float(y), float(surface_z))

    def predict(self, x: float, y: float) -> tuple[float, float]:
        """(predicted surface Z, approach margin above it), mm."""
        s = self.s
        ix, iy = self._key(x, y)
        near = [self._z[k] for k in ((ix + i, iy + j) for j in range(-self.r, self.r + 1)
                                     for i in range(-self.r, self.r + 1)) if k in self._z]
        if not near:
            return s.surface_z_mm, s.search_range_mm
        p = np.array(near)
        if len(p) >= 3:
            # the plane z = c0 + c1 (x' - x) + c2 (y' - y) by its normal equations; collinear
            # points (one row of neighbours) leave them singular
            a = np.column_stack([np.ones(len(p)), p[:, 0] - x, p[:, 1] - y])
            ata = a.T @ a
            if np.linalg.cond(ata) < 1e8:
                coef = np.linalg.solve(ata, a.T @ p[:, 2])
                rms = float(np.sqrt(np.mean((a @ coef - p[:, 2]) ** 2))) if len(p) > 3 else s.approach_margin_mm
                return float(coef[0]), s.approach_margin_mm + 4.0 * rms
        return float(p[:, 2].mean()), 2.0 * s.approach_margin_mm


# -- procedures ---------------------------------------------------------------------------

@dataclass
class PointContext:
    """What a procedure reads besides its settings: the force sensor, the predictor, and
    the run's single baseline (``baseline = "once"``)."""

    settings: ProbeSettings
    sensor: ForceSensor
    predictor: SurfacePredictor
    saturated: callable          # readings (n, 3) -> bool
    baseline_once: tuple | None = None


def robust_mean(readings) -> np.ndarray:
    """The mean of load-cell readings (n, 3) N, without the ones more than 5 robust sigmas
    (1.4826 MAD) from a channel's median: the LC3 protocol has no checksum, and one
    reading garbled into another number must not move a point's force. Readings with
    nothing to reject give exactly their mean; when every reading is off in some channel
    (a few quantised readings: a channel's MAD is 0 and each channel rejects another
    reading) the channels' medians."""
    r = np.asarray(readings, float)
    if len(r) < 3:
        return r.mean(axis=0)
    med = np.median(r, axis=0)
    mad = robust_sigma(r, axis=0)
    bad = np.any(np.abs(r - med) > 5.0 * np.maximum(mad, 1e-12) + 1e-12, axis=1)
    if bad.all():
        return med
    return r.mean(axis=0) if not bad.any() else r[~bad].mean(axis=0)


def _ramp_outliers(depth, fn) -> np.ndarray:
    """Readings of a force-depth ramp more than 5 robust sigmas off its straight line (a
    garbled reading), as a mask."""
    ok = np.isfinite(depth) & np.isfinite(fn)
    if ok.sum() < 4:
        return np.zeros(len(fn), bool)
    k, b = np.polyfit(depth[ok], fn[ok], 1)
    res = fn - (k * depth + b)
    mad = float(robust_sigma(res[ok]))
    return ok & (np.abs(res) > 5.0 * max(mad, 1e-12) + 1e-12)


def _baseline(ctx: PointContext):
    """(tau_free, reading noise of the normal force N, flags, the model's normal force of
    the baseline N) by ``settings.baseline``."""
    s = ctx.settings
    if s.baseline == "once" and ctx.baseline_once is not None:
        tau, sigma, model = ctx.baseline_once
        return tau, sigma, scanfile.BASELINE_REUSED, model
    r = yield Read(s.readings)
    tau = robust_mean(r)
    # by the model alone (eq 16 with grad E) a reading in free space is no force; one that
    # is, is the probe touching the sample at travel height
    model = float(ctx.sensor.normal_force(tau))
    flags = scanfile.SATURATED if ctx.saturated(r) else 0
    if s.baseline == "none":
        return None, 0.0, flags, model
    fn = ctx.sensor.normal_force(r, tau)
    # robust: a garbled reading would widen the contact threshold
    sigma = float(robust_sigma(fn)) if len(fn) > 2 else 0.0
    if s.baseline == "once":
        ctx.baseline_once = (tau, sigma, model)
    return tau, sigma, flags, model


def _touching(res: PointResult, model_n: float, s: ProbeSettings) -> PointResult | None:
    """The point's result when its free-space baseline is no such thing, else None."""
    if not math.isfinite(model_n):   # never read as contact: the cells gave no number
        res.flags |= scanfile.SATURATED
        res.fatal = True
        res.note = "the load cells gave no usable free-space reading (not a number); check the load-cell device"
        return res
    if abs(model_n) <= s.free_force_n:
        return None
    res.flags |= scanfile.FORCE_LIMIT
    res.normal_force = model_n
    res.fatal = True
    res.note = (f"the free-space reading at travel height already shows {model_n:.3f} N (robot model): the probe "
                "touches the sample there; check [scan] surface_z_mm and safe_z_mm (or raise [probe] free_force_n = "
                f"{s.free_force_n:g} N if the robot model is off)")
    return res


def _blocked(move: MoveResult, s: ProbeSettings) -> PointResult:
    """A travel move stopped by the force: something stands higher than the travel height."""
    res = _limited(PointResult(), move, "travel", s)
    res.fatal = True
    res.note += ("; the sample stands higher than the travel height (the surface less [scan] safe_z_mm): check "
                 "[scan] surface_z_mm")
    return res


def _travel(x, y, z, s: ProbeSettings) -> Move:
    """The move to a point at travel height, guarded by the model's force (moving over
    a sample that stands higher than thought must not drag the probe through it)."""
    return Move(x, y, z, s.feed_mm_min, kind="travel", watch=Watch(None, s.max_force_n))


def _limited(res: PointResult, move: MoveResult, where: str, s: ProbeSettings) -> PointResult:
    if move.stopped == "saturated":
        res.flags |= scanfile.SATURATED
        res.note = (f"a load cell reached its full scale ([loadcells] range_n) during the {where}: the force "
                    "cannot be measured")
    else:
        res.flags |= scanfile.FORCE_LIMIT
        res.note = (f"normal force {move.last_force_n:.3f} N exceeded probe.max_force_n = {s.max_force_n:g} N "
                    f"during the {where}")
    res.normal_force = move.last_force_n
    return res


def _hold(ctx: PointContext, res: PointResult, tau_free, travel: float):
    """At full depth: settle, average ``readings`` load-cell readings ([probe] samples: the static force, as
    the paper measures it), retract. Fills the result's tau_contact, wrench and normal
    force; returns the readings."""
    s = ctx.settings
    if s.hold_s > 0:   # recorded from the ramp's end on: the relaxation starts there
        rec = yield Record(s.hold_s)
        r = rec[:, 1:]
        static = r[-s.readings:]    # the static force: the hold's last readings, the most relaxed
    else:
        yield Dwell(s.settle_s)
        rec = None
        static = r = yield Read(s.readings)
    yield Move(z=travel, feed=s.feed_mm_min, kind="retract")
    res.tau_contact = robust_mean(static)
    res.wrench = ctx.sensor.wrench(res.tau_contact, tau_free)
    res.normal_force = float(res.wrench[:3] @ ctx.sensor.normal)
    return r if rec is None else rec


def probe_fixed(x: float, y: float, ctx: PointContext):
    """The fixed-surface procedure (see the module docstring); returns a PointResult."""
    s = ctx.settings
    travel = s.surface_z_mm - s.safe_z_mm
    move = yield _travel(x, y, travel, s)
    if move.stopped:
        return _blocked(move, s)
    tau_free, sigma, flags, model = yield from _baseline(ctx)
    res = PointResult(tau_free=NAN3.copy() if tau_free is None else tau_free, flags=flags)
    if _touching(res, model, s):
        return res
    down = yield Move(z=s.surface_z_mm + s.depth_mm, feed=s.feed_mm_min, kind="descend",
                      watch=Watch(tau_free, s.max_force_n))
    if down.stopped:
        yield Move(z=travel, feed=s.feed_mm_min, kind="retract")
        return _limited(res, down, "descent", s)
    r = yield from _hold(ctx, res, tau_free, travel)
    fn = res.normal_force
    res.stiffness, res.stiffness_span = fn / s.depth_mm, s.depth_mm
    res.depths, res.forces = np.array([s.depth_mm]), np.array([fn])
    if ctx.saturated(r):
        res.flags |= scanfile.SATURATED
    if fn < max(s.contact_force_n, 5.0 * sigma):
        res.flags |= scanfile.NO_CONTACT
    if fn > s.max_force_n:
        res.flags |= scanfile.FORCE_LIMIT
        res.note = f"normal force {fn:.3f} N exceeded probe.max_force_n = {s.max_force_n:g} N"
    return res


def probe_search(x: float, y: float, ctx: PointContext):
    """The surface-search procedure (see the module docstring); returns a PointResult.

    A contact after which the force does not rise with depth was no surface: a spike of
    the readings (vibration, a late line) or a baseline taken while the robot still
    moved. The point is searched once more, with a new baseline, from just above where
    that contact was; a second unconfirmed contact is flagged ``unfit``. A ramp with a
    gap (the stage or the load cells went quiet for a moment: a late status report, a
    host that did not run the driver) is probed once more too; a second gap is flagged
    ``unfit``."""
    res = yield from _search_once(x, y, ctx)
    if res.unconfirmed_z is not None:
        z_false = res.unconfirmed_z
        res = yield from _search_once(x, y, ctx, after_z=z_false)
        note = f"searched twice: the first contact, at Z {z_false:.3f} mm, had no rise after it"
        res.note = f"{res.note}; {note}" if res.note else note
    if res.silent:
        first = res.note
        res = yield from _search_once(x, y, ctx)
        note = f"probed twice: {first}"
        res.note = f"{res.note}; {note}" if res.note else note
    return res


def _search_once(x: float, y: float, ctx: PointContext, after_z: float | None = None):
    """One surface search and indentation; ``after_z``: the stage Z of an unconfirmed
    contact, the search resumes from just above it (a second attempt)."""
    s = ctx.settings
    z_lo, z_hi = s.z_limits_mm
    z_pred, margin = ctx.predictor.predict(x, y)
    # every target within the Z soft limits: a search that would pass them ends there
    travel = max(z_lo, z_pred - s.safe_z_mm)
    move = yield _travel(x, y, travel, s)
    if move.stopped:
        return _blocked(move, s)
    tau_free, sigma, flags, model = yield from _baseline(ctx)
    res = PointResult(tau_free=NAN3.copy() if tau_free is None else tau_free, flags=flags)
    if _touching(res, model, s):
        return res
    threshold = max(s.contact_force_n, 5.0 * sigma)
    start = min(z_hi, max(travel, z_pred - margin))
    if after_z is not None:   # not again through the spike's place: from just above it
        start = min(z_hi, max(start, after_z - s.approach_margin_mm))
    # fast to just above the predicted surface, watching for a surface that is higher
    down = yield Move(z=start, feed=s.feed_mm_min, kind="descend",
                      watch=Watch(tau_free, s.max_force_n, contact_n=threshold))
    if down.stopped in ("limit", "saturated"):
        yield Move(z=travel, feed=s.feed_mm_min, kind="retract")
        return _limited(res, down, "descent", s)
    if down.stopped == "contact":
        # touched early: back off well above where it touched, and approach from there
        start = max(travel, float(down.contact[2]) - 4.0 * s.approach_margin_mm)
        yield Move(z=start, feed=s.feed_mm_min, kind="backoff")
    # one slow continuous ramp: approach until contact, then depth_mm deeper, recording
    end = min(z_hi, z_pred + s.search_range_mm + s.depth_mm)
    ramp = yield Move(z=end, feed=s.approach_feed_mm_min, kind="ramp",
                      watch=Watch(tau_free, s.max_force_n, contact_n=threshold, then_mm=s.depth_mm, record=True))
    if ramp.stopped in ("limit", "saturated"):
        yield Move(z=travel, feed=s.feed_mm_min, kind="retract")
        return _limited(res, ramp, "indentation" if ramp.contact is not None else "approach", s)
    trace = ramp.trace
    fn = ctx.sensor.normal_force(trace[:, 1:], tau_free)
    if ramp.contact is None or float(ramp.contact[2]) > z_pred + s.search_range_mm:
        yield Move(z=travel, feed=s.feed_mm_min, kind="retract")
        res.flags |= scanfile.NO_CONTACT
        res.normal_force = float(np.max(fn)) if len(fn) else np.nan   # the most it felt
        limit = " (the Z soft limit)" if end < z_pred + s.search_range_mm + s.depth_mm else ""
        res.note = (f"no contact (a rise above {threshold:.3f} N) from Z {start:.3f} to {end:.3f} mm{limit}; the force "
                    f"reached {res.normal_force:.3f} N")
        return res
    z_c = float(ramp.contact[2])
    # the contact mechanics, over the whole ramp: Hertz with the contact point free. A
    # modulus unless a flat punch's line explains the ramp decisively better (at low
    # signal the two fit alike, and soft tissue would lose its moduli); the stiffness
    # from the Hertz contact point on where Hertz fits better than the line (on a line,
    # Hertz's contact comes early and the slope over its flat start reads low), else as
    # before, from the threshold's contact. "Better", not "decisively": where the two are
    # close, a decisive rule would mix the two spans from point to point, and a curved
    # ramp's slope depends on its span
    noise = ramp_noise(trace[:, 0], fn)          # the moving probe's own noise, not the still baseline's
    noise = noise if noise > 0 else None
    mech = assess_ramp(trace[:, 0] - z_c, fn, tip_radius_mm=s.tip_radius_mm, poisson=s.poisson, noise_n=noise,
                       thickness_mm=s.layer_mm)
    hz = mech.hertz
    span, hertzian = s.depth_mm, False
    if mech.has_modulus:
        res.modulus, res.modulus_std = hz.modulus_kpa, hz.modulus_std_kpa
        res.contact_z = z_c + hz.contact_mm
        if mech.hertz_better and -s.depth_mm < hz.contact_mm < 0.5 * s.depth_mm:
            span = s.depth_mm - hz.contact_mm      # from the fitted contact point to the ramp's end
            z_c, hertzian = res.contact_z, True
    depth = trace[:, 0] - z_c
    inside = (depth >= 0) & (depth <= span)
    odd = np.zeros(len(fn), bool)
    odd[inside] = _ramp_outliers(depth[inside], fn[inside])
    res.depths, res.forces = bin_force_depth(depth[~odd], fn[~odd], span, s.depth_steps)
    res.stiffness_span = span
    z_ramp = z_c    # where the ramp's load began: the Hertz contact of a Hertzian ramp, else the threshold's
    hold = yield from _hold(ctx, res, tau_free, travel)
    if s.hold_s > 0:
        _relaxation(ctx, res, hold, tau_free, trace[:, 0], fn, z_ramp, float(ramp.position[2]), mech, noise)
        hold = hold[:, 1:]
    fit = fit_force_depth(res.depths, res.forces)
    res.stiffness, res.fit_rms = fit.stiffness, fit.rms_n
    if hertzian:   # its surface is where contact began, not where a line through a curve meets zero
        res.surface_z = res.contact_z
    elif math.isfinite(fit.zero_depth_mm):
        # where the line meets zero force; never deeper than where the force already stood
        # above the threshold (a line that meets zero beyond it, nearly flat or falling,
        # would send the next points' approach deep into the sample)
        res.surface_z = min(z_c + fit.zero_depth_mm, z_c)
    if ctx.saturated(hold) or ctx.saturated(trace[:, 1:]):
        res.flags |= scanfile.SATURATED
    why = _unfit(res.depths, depth[inside & ~odd], fit, threshold, s, span)
    if why:
        res.flags |= scanfile.UNFIT
        res.note = why
        res.silent = why.startswith(GAP)
        if after_z is None and why == NO_RISE and not res.flags & (scanfile.SATURATED | scanfile.FORCE_LIMIT):
            res.unconfirmed_z = z_c
    if res.normal_force > s.max_force_n:
        res.flags |= scanfile.FORCE_LIMIT
        res.note = f"normal force {res.normal_force:.3f} N exceeded probe.max_force_n = {s.max_force_n:g} N"
    return res


def _relaxation(ctx: PointContext, res: PointResult, rec, tau_free, ramp_z, ramp_f, z_load: float, z_rest: float,
                mech, noise) -> None:
    """The hold's stress relaxation (``maps.relaxation``) into ``res``: the relaxation time
    from the recorded hold ``rec`` (m, 4) [t s, tau N]; the relaxed-to-instant ratio with
    the ramp's own history (stage Z ``ramp_z`` (k,) mm and normal force ``ramp_f`` (k,) N,
    its load from ``z_load`` on, at the approach feed until the stage came to rest at
    ``z_rest``); where the ramp has a Hertz modulus, the ramp fitted again as the solid
    answers it (its contact point, which the elastic fit puts early on a ramp that relaxed
    while it rose) and the relaxed modulus E_inf, that fit's. Unresolved: NaN and the
    ``relax_unresolved`` flag."""
    s = ctx.settings
    # the hold's noise from its own residual (hundreds of readings at rest: not the moving ramp's)
    fit = fit_relaxation(rec[:, 0], ctx.sensor.normal_force(rec[:, 1:], tau_free))
    if not fit.ok:
        res.flags |= scanfile.RELAX_UNRESOLVED
        return
    res.relax_time, res.relax_time_std = fit.time_s, fit.time_std_s
    v = s.approach_feed_mm_min / 60.0   # the ramp's readings are at this speed: their times before the hold
    hertz = mech.has_modulus
    power = 1.5 if hertz else 1.0

    def ratio_from(contact, offset, peak=None):
        d = ramp_z - contact
        depth = np.concatenate([[0.0], d[d > 0], [z_rest - contact]])
        if not depth[-1] > 0:
            return np.nan
        t = -(depth[-1] - depth) / v
        return relaxed_ratio(fit, recent_load_share(t, depth ** power, fit.time_s), offset, peak_force_n=peak)[0]

    contact, offset = (res.contact_z, mech.hertz.offset_n) if hertz else (z_load, 0.0)
    peak = None
    # F_inf as the push at the ramp's end (the ramp's own fit, net of its own offset) less
    # the decay's amplitude, not the hold's level: that carries the actuation lines'
    # friction at rest, a draw of its own (on the mechanics benchmark's softest phantom,
    # 5 kPa, the ratio erred 0.039 from the level, 0.010 this way)
    if hertz:
        peak = float(hertz_force(np.array([z_rest - contact]), mech.hertz.modulus_kpa, 0.0, tip_radius_mm=s.tip_radius_mm,
                                 poisson=s.poisson, thickness_mm=s.layer_mm)[0])
    ratio = ratio_from(contact, offset, peak)
    ve = None
    if hertz:
        for _ in range(2):   # the ratio and the contact each follow from the other: two rounds settle them
            if not 0 < ratio < 1:
                break
            # the ramp alone: with the hold's readings as points too, the hold (ten times as
            # many readings, at rest, with their own noise) outweighs the ramp's shape, and
            # the fit's E_inf came out worse (11-22 % on the softest phantoms, against 2-5 %)
            again = fit_hertz(ramp_z - z_rest, ramp_f, tip_radius_mm=s.tip_radius_mm, poisson=s.poisson,
                              noise_n=noise, thickness_mm=s.layer_mm, relaxation=(fit.time_s, 1.0 / ratio - 1.0, v))
            if not again.ok:
                break
            ve = again
            contact, offset = z_rest + ve.contact_mm, ve.offset_n
            order = np.sort(ramp_z - z_rest)
            peak = float(hertz_force(np.append(order[order < 0], 0.0), ve.modulus_kpa, ve.contact_mm,
                                     tip_radius_mm=s.tip_radius_mm, poisson=s.poisson, thickness_mm=s.layer_mm,
                                     relaxation=(fit.time_s, 1.0 / ratio - 1.0, v))[-1])
            ratio = ratio_from(contact, offset, peak)
    res.relaxed_ratio = ratio
    if ve is not None:
        # E_inf from the ramp as the solid answers it: through the hold's relaxed force
        # alone it carries the elastic contact point's error at the hold's depth 1.5-fold
        # (on the mechanics benchmark's three softest viscoelastic phantoms 6-14 %)
        res.relaxed_modulus = ve.modulus_kpa


def indentation_mm(samples, depth_mm: float) -> np.ndarray:
    """Each surface-search ramp's indentation from its Hertz contact point to its end, mm
    (NaN where it has no modulus), from what the scan file keeps: the ramp ends
    ``depth_mm`` past its threshold contact; a ramp whose stiffness starts at the Hertz
    contact has that as its surface and its span as the indentation, the others have the
    threshold contact back from where their line meets zero force (``fit_force_depth``
    of the stored points, as the procedure placed their surface)."""
    out = np.full(len(samples.x), np.nan)
    has = np.isfinite(samples.modulus) & np.isfinite(samples.contact_z) & np.isfinite(samples.surface_z)
    for i in np.nonzero(has)[0]:
        if samples.surface_z[i] == samples.contact_z[i]:   # hertzian: its span starts at the contact
            out[i] = samples.stiffness_span[i]
            continue
        zero = fit_force_depth(samples.depths[i], samples.forces[i]).zero_depth_mm
        z_c = samples.surface_z[i] - min(zero, 0.0) if math.isfinite(zero) else samples.surface_z[i]
        out[i] = z_c + depth_mm - samples.contact_z[i]
    return out


#: how an unfit ramp's note begins when its readings have a gap
GAP = "the ramp's readings have a gap"


def _unfit(depths, ramp_depths, fit, threshold: float, s: ProbeSettings, span: float | None = None) -> str:
    """Why a ramp's force-depth points are no line to trust ("" when they are one); ``span``:
    the depth after contact they cover, mm (default depth_mm)."""
    span = s.depth_mm if span is None else span
    filled = np.isfinite(depths)
    if filled.sum() < 2:
        return (f"only {int(filled.sum())} of {s.depth_steps} depth steps had readings: raise depth_mm or lower "
                "approach_feed_mm_min (or depth_steps)")
    d = np.sort(ramp_depths)
    gap = float(np.max(np.diff(np.concatenate([[0.0], d, [span]])))) if len(d) else span
    if gap > 1.5 * span / s.depth_steps:
        return (f"{GAP} of {gap:.3f} mm (the load cells or the stage went silent): the slope over it is not "
                "trusted")
    if not (fit.stiffness * s.depth_mm > threshold):
        return NO_RISE
    return ""


PROCEDURES = {"fixed": probe_fixed, "search": probe_search}

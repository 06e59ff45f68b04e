"""Scan-job configuration: TOML with a default for every key (the paper's setup).

Each TOML table is a frozen dataclass (``ProbeSection``, ``ScanSection``, ...) whose
fields hold each key's type, default, documentation and single-value check; a
``Config`` holds one of each, read as ``cfg.probe.depth_mm``. The defaults come from
the domain objects (``RobotParams.paper``, ``DetectParams``, ``Phantom``,
``LoadCellModel``, ``DEFAULT_LIMITS``), and ``RobotParams`` and ``DetectParams`` make
their own checks. Unknown keys, wrong types and impossible values are ``BadInput``
errors naming the file and the key. ``default_toml()`` is the commented default config
(``palpation config``); it loads back to the defaults unchanged.
"""
from __future__ import annotations

import difflib
import math
import tomllib
from dataclasses import MISSING, Field, asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable

import estimator as est
from estimator.params import RobotParams
from maps.detect import SIGNALS, DetectParams
from stage.base import DEFAULT_LIMITS
from stage.sim import phantom as _phantom
from stage.sim.phantom import Inclusion
from stage.sim.rig import LoadCellModel

from .errors import BadInput


def _defaults_of(cls) -> dict:
    """The field defaults of a domain dataclass: the one source of each default below."""
    return {f.name: f.default for f in fields(cls) if f.default is not MISSING}


# the domain objects own their defaults; the schema adds docs, units and checks
_ROBOT = RobotParams.paper()
_DETECT = _defaults_of(DetectParams)
_PHANTOM = _defaults_of(_phantom.Phantom)
_CELLS = _defaults_of(LoadCellModel)


Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Limits = tuple[Vec2, Vec2, Vec2]

# a field's annotation names its TOML kind
_KINDS = {"float": "float", "int": "int", "str": "str", "Vec2": "vec2", "Vec3": "vec3", "Limits": "limits"}


# Every number a config holds has a range: a finite but absurd value (1e300 mm, 1e11
# spikes) is refused at load, naming the key, the value and the range, instead of
# overflowing or allocating far into the run. The ranges are generous (ten times any
# bench rig) but finite; lengths in mm, forces in N, times in s, angles in degrees.

#: the largest length or coordinate a config takes, mm (10 m: any stage, any sample)
MAX_MM = 10_000.0
#: the largest force a config takes, N
MAX_N = 1_000.0
#: the most small stiff spots of a simulated phantom: each is evaluated at every probe
#: position (points x spikes floats), so their count bounds the simulation's memory and time
MAX_SPIKES = 10_000
#: the tip radii a Hertz fit takes, mm: from 1 um (below it the fit's R^-1/2 overflows
#: what the contact size can be) to 100 mm
TIP_RADIUS_MM = (1e-3, 100.0)
#: the largest integer a count or seed takes (int64, as the scan file stores integers)
MAX_INT = 2 ** 63 - 1


def _within(lo, hi, open_low=False):
    """``lo <= v <= hi`` (``lo < v`` with ``open_low``), its message naming the range."""
    def check(v):
        if (v > lo if open_low else v >= lo) and v <= hi:
            return None
        return f"must be {'>' if open_low else '>='} {lo:g} and <= {hi:g}"
    return check


def _pos(hi):
    """A positive number up to ``hi`` (in the key's unit)."""
    return _within(0.0, hi, open_low=True)


def _nonneg(hi):
    """A number from 0 to ``hi`` (in the key's unit)."""
    return _within(0.0, hi)


def _signed(hi):
    """A number from -``hi`` to ``hi`` (in the key's unit)."""
    return _within(-hi, hi)


def _ints(lo, hi):
    """An integer from ``lo`` to ``hi``."""
    return lambda v: None if lo <= v <= hi else f"must be an integer from {lo:,} to {hi:,}"


def _upto(hi):
    return lambda v: None if 1 <= v <= hi else f"must be 1 to {hi:,}"


def _range(v):
    if not all(abs(x) <= MAX_MM for x in v):
        return f"must be [low, high] within +/-{MAX_MM:g} mm"
    return None if v[0] < v[1] else "must be [low, high] with low < high (one row or column: a span " \
                                    "shorter than step_mm, such as [10.0, 10.5])"


def _nonzero3(v):
    # any length but zero is a direction, 1e-320 and 1e308 too (``estimator.unit_vector``
    # scales by the largest component before it normalises)
    return None if any(abs(x) > 0 for x in v) else "is the zero vector; give a direction such as [1, 0, 0]"


def _positive3(lo, hi):
    """Three positive numbers, each from ``lo`` to ``hi``."""
    return lambda v: None if all(lo <= x <= hi for x in v) else f"must be three numbers, each >= {lo:g} and <= {hi:g}"


def _center(v):
    return None if all(abs(x) <= MAX_MM for x in v) else f"must be two numbers within +/-{MAX_MM:g} mm"


def _limits(v):
    if len(v) != 3 or any(len(r) != 2 or not r[0] < r[1] for r in v):
        return "must be [[x0, x1], [y0, y1], [z0, z1]] with x0 < x1, y0 < y1, z0 < z1"
    if not all(abs(x) <= MAX_MM for r in v for x in r):
        return f"must be [[x0, x1], [y0, y1], [z0, z1]] within +/-{MAX_MM:g} mm"
    return None


def _freeze(v):
    return tuple(_freeze(x) for x in v) if isinstance(v, (list, tuple)) else v


def key(default, doc: str, check: Callable[[Any], str | None] | None = None, choices: tuple = ()):
    """A config key: its default, its documentation (the comment ``palpation config``
    prints), and the check of a single value (a message, or None when it is fine)."""
    return field(default=_freeze(default), metadata={"doc": doc, "check": check, "choices": choices})


@dataclass(frozen=True)
class RobotSection:
    """[robot]: the continuum robot (Table II, eq 32); ``params()`` is its model."""

    length_mm: float = key(_ROBOT.length_mm, "primary backbone length L, mm (Table II)", _pos(1000.0))
    pitch_radius_mm: float = key(_ROBOT.pitch_radius_mm, "pitch-circle radius r of the secondary backbones, mm", _pos(100.0))
    youngs_modulus_mpa: float = key(_ROBOT.youngs_modulus_mpa, "NiTi Young's modulus E, MPa (62 GPa)", _pos(1e6))
    tube_outer_mm: float = key(_ROBOT.tube_outer_mm, "backbone tube outer diameter, mm", _pos(100.0))
    tube_inner_mm: float = key(_ROBOT.tube_inner_mm, "backbone tube inner diameter, mm", _nonneg(100.0))
    kappa: float = key(_ROBOT.kappa, "eq (32) correction slope (palpation calibrate kinematics)", _pos(10.0))
    theta_c_deg: float = key(round(math.degrees(_ROBOT.theta_c), 9), "eq (32) correction offset, degrees", _signed(180.0))

    def params(self) -> RobotParams:
        """The robot model; raises ValueError from RobotParams' own checks (tubes, r pi < L)."""
        return RobotParams.from_tubes(self.length_mm, self.pitch_radius_mm, self.youngs_modulus_mpa,
                                      self.tube_outer_mm, self.tube_inner_mm, self.kappa, math.radians(self.theta_c_deg))


@dataclass(frozen=True)
class ProbeSection:
    """[probe]: the probing configuration and the per-point procedure."""

    theta_l_deg: float = key(60.0, "probing configuration theta_L, degrees (90 = straight)",
                             lambda v: None if 0 < v < 90 else "must be in (0, 90): the straight robot cannot sense a 2-D contact force")
    delta_deg: float = key(0.0, "probing configuration delta, degrees", _signed(360.0))
    depth_mm: float = key(0.5, "indentation depth below the surface, mm", _pos(100.0))
    surface_normal: Vec3 = key([-1.0, 0.0, 0.0], "tissue's outward normal in BDS (normal force = f . n > 0 when it pushes back)", _nonzero3)
    surface_tangent: Vec3 = key([0.0, 1.0, 0.0], "a surface tangent in BDS (with the normal: the plane of the contact force, eq 21)", _nonzero3)
    stage_x: Vec3 = key([0.0, 1.0, 0.0], "BDS direction of stage +X (stage +Z is along the normal): a sliding scan's slip direction in BDS", _nonzero3)
    samples: int = key(10, "load-cell readings averaged per point", _upto(10_000))
    settle_s: float = key(0.2, "wait after indenting before reading, s", _within(0.0, 600.0))
    hold_s: float = key(0.0, "surface search: record the force this long at full depth and fit its relaxation (a "
                        "standard linear solid's time constant and relaxed/instant modulus ratio; hold 3 time "
                        "constants for a 10 % error), s; 0 = no hold, the settle and averaged readings",
                        _within(0.0, 600.0))
    max_force_n: float = key(2.0, "normal force limit, checked at every reading while the probe moves in (safety), N", _pos(MAX_N))
    on_force_limit: str = key("stop", "at the force limit: retract and stop the scan (resumable), or retract, flag the point and go on",
                              choices=("stop", "skip"))
    baseline: str = key("each", "free-space reading for tau_free: each point, once per run, or none (model only)",
                        choices=("each", "once", "none"))
    surface: str = key("search", "find the surface at each point (force-depth slope), or trust [scan] surface_z_mm (force / depth)",
                       choices=("search", "fixed"))
    contact_force_n: float = key(0.02, "contact is a normal force above this and 5 noise sigmas of the point's baseline, N", _pos(MAX_N))
    free_force_n: float = key(0.2, "a free-space baseline the robot model reads above this means the probe touches at travel height, N", _pos(MAX_N))
    search_range_mm: float = key(2.0, "how far past the predicted surface to search for contact, mm", _pos(1000.0))
    depth_steps: int = key(5, "force-depth points from contact to depth_mm (surface search)",
                           lambda v: None if 2 <= v <= 100 else "must be 2 to 100 (a slope needs two depths)")
    approach_feed_mm_min: float = key(150.0, "feed of the guarded approach and indentation (surface search), mm/min", _within(1.0, 6000.0))
    approach_margin_mm: float = key(0.1, "the slow approach starts this far above the predicted surface, mm", _pos(100.0))
    tip_radius_mm: float = key(0.75, "radius R of the probe's spherical tip, mm: the Hertz fit of each surface-search ramp",
                               _within(TIP_RADIUS_MM[0], TIP_RADIUS_MM[1]))
    poisson_ratio: float = key(0.5, "Poisson's ratio of the sample (0.5: incompressible tissue, silicone), for the Hertz fit",
                               lambda v: None if -1 < v <= 0.5 else "must be > -1 and <= 0.5")


@dataclass(frozen=True)
class ScanSection:
    """[scan]: the region and the lattice of probes."""

    x_mm: Vec2 = key([0.0, 62.0], "scan region along stage X, mm", _range)
    y_mm: Vec2 = key([0.0, 20.0], "scan region along stage Y, mm", _range)
    step_mm: float = key(1.0, "grid step, mm", _within(0.01, 1000.0))
    order: str = key("serpentine", "visiting order of a raster", choices=("serpentine", "raster"))
    strategy: str = key("raster", "probe every lattice point, choose them adaptively from the stiffness so far, "
                        "or slide over the sample along lines (continuous palpation)",
                        choices=("raster", "adaptive", "sliding"))
    budget: int = key(0, "adaptive: the most probes, coarse pass included (0 = until every point is classified)", _ints(0, 1_000_000))
    coarse_step_mm: float = key(0.0, "adaptive: step of the staggered coarse pass, a multiple of step_mm "
                                "(0 = the largest that leaves no point farther than half [detect] min_diameter_mm from a probe: 2 mm for 3 mm)", _nonneg(1000.0))
    confidence: float = key(0.95, "adaptive: stop when each unprobed point is above or below the detection level "
                            "with this probability", lambda v: None if 0.5 < v < 1 else "must be in (0.5, 1)")
    safe_z_mm: float = key(2.0, "retract height above the surface for travel, mm", _pos(1000.0))
    line_spacing_mm: float = key(1.5, "sliding: distance between lines, mm", _within(0.05, 100.0))
    speed_mm_s: float = key(6.0, "sliding: speed along a line, mm/s", _within(0.01, 100.0))
    modulation_mm: float = key(0.6, "sliding: depth span of each indentation ramp (peak to peak); the deepest is [probe] depth_mm below the surface, mm", _within(0.01, 10.0))
    modulation_hz: float = key(2.5, "sliding: indentation cycles per second (two ramps each), Hz", _within(0.01, 50.0))
    surface_z_mm: float = key(10.0, "stage Z at which the probe just touches the surface, mm", _signed(MAX_MM))


@dataclass(frozen=True)
class StageSection:
    """[stage]: the XYZ stage and its port."""

    driver: str = key("sim", "sim or grbl", choices=("sim", "grbl"))
    port: str = key("", "pyserial URL: /dev/ttyUSB0, socket://host:port, loop://")
    baudrate: int = key(115200, "serial baud rate", _ints(1, 10_000_000))
    feed_mm_min: float = key(600.0, "feed for moves, mm/min", _within(10.0, 60000.0))
    limits_mm: Limits = key(DEFAULT_LIMITS, "soft limits [[x0, x1], [y0, y1], [z0, z1]], mm", _limits)
    home: str = key("unlock", "leave alarm on connect with $X (unlock) or $H (home)", choices=("unlock", "home"))
    timeout_s: float = key(5.0, "reply timeout, s", _within(0.0, 3600.0, open_low=True))
    tolerance_mm: float = key(0.01, "arrival tolerance, mm", _pos(10.0))
    # from 1 ms: a shorter period sizes the simulated readings' buffers beyond memory
    poll_s: float = key(0.01, "status polling and load-cell reading period while moving, s", _within(0.001, 0.05))


@dataclass(frozen=True)
class LoadCellsSection:
    """[loadcells]: the three actuator load cells and their port."""

    driver: str = key("sim", "sim or lc3", choices=("sim", "lc3"))
    port: str = key("", "pyserial URL of the LC3 interface")
    baudrate: int = key(115200, "serial baud rate", _ints(1, 10_000_000))
    timeout_s: float = key(1.0, "reply timeout, s", _within(0.0, 3600.0, open_low=True))
    gains: Vec3 = key([1.0, 1.0, 1.0], "per-channel gains (palpation calibrate loadcells)", _positive3(1e-3, 1000.0))
    range_n: float = key(_CELLS["range_n"], "full scale of each channel, +/- N (a reading there is flagged saturated)", _pos(10 * MAX_N))


@dataclass(frozen=True)
class SimSection:
    """[sim]: the simulated rig (simulation only)."""

    seed: int = key(0, "seed of every simulated draw", _ints(0, MAX_INT))
    time_scale: float = key(0.0, "0 = as fast as possible, 1 = real time", _within(0.0, 100.0))
    loadcell_noise_n: float = key(round(_CELLS["noise_n"], 7), "white noise per reading, N (std; 2 g)", _nonneg(100.0))
    friction_n: float = key(round(_CELLS["friction_n"], 7), "friction per dwell, N (uniform +/-; 5 g)", _nonneg(100.0))
    preload_n: float = key(_CELLS["preload_n"], "common-mode backbone preload, N", _signed(MAX_N))
    loadcell_gains: Vec3 = key([1.0, 1.0, 1.0], "raw gain of each simulated channel (calibrate loadcells undoes it)", _positive3(1e-3, 1000.0))
    stiffness_scale: float = key(1.0, "real robot's E relative to the model (robot mismatch)", _pos(100.0))
    kappa_offset: float = key(0.0, "real robot's kappa minus the model's", _signed(10.0))
    theta_c_offset_deg: float = key(0.0, "real robot's theta_c minus the model's, degrees", _signed(180.0))
    tip_friction_mu: float = key(0.3, "Coulomb friction of the probe tip on the sample (a sliding scan drags it)", _nonneg(10.0))


@dataclass(frozen=True)
class SimFaultsSection:
    """[sim.faults]: faults the simulated devices inject (simulation only; -1 = never)."""

    alarm_after_moves: int = key(-1, "stage ALARM:1 on move N+1 (-1: never)", _ints(-1, MAX_INT))
    disconnect_after_moves: int = key(-1, "stage port vanishes on move N+1 (-1: never)", _ints(-1, MAX_INT))
    timeout_after_moves: int = key(-1, "stage stops answering on move N+1 (-1: never)", _ints(-1, MAX_INT))
    loadcell_fail_after_reads: int = key(-1, "load cells fail on read call N+1 (-1: never)", _ints(-1, MAX_INT))

    def stage_faults(self) -> dict[str, int]:
        """The armed stage faults, as SimStage's ``sim_faults``."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name != "loadcell_fail_after_reads" and getattr(self, f.name) >= 0}


@dataclass(frozen=True)
class PhantomSection:
    """[sim.phantom]: the simulated sample (simulation only; its balls are ``Config.inclusions``)."""

    size_mm: Vec3 = key(_PHANTOM["size_mm"], "strip [length, width, thickness], mm; corner at stage X = Y = 0", _positive3(0.1, MAX_MM))
    youngs_modulus_mpa: float = key(_PHANTOM["youngs_modulus_mpa"], "silicone Young's modulus, MPa", _pos(1e4))
    nonuniformity: float = key(_PHANTOM["nonuniformity"], "smooth relative modulus variation", _nonneg(10.0))
    spikes: int = key(_PHANTOM["spikes"], "number of small stiff spots (hand-mixed silicone)", _ints(0, MAX_SPIKES))
    spike_amplitude: float = key(_PHANTOM["spike_amplitude"], "relative height of the spots", _nonneg(100.0))
    probe_radius_mm: float = key(_PHANTOM["probe_radius_mm"], "contact radius of the probe tip, mm", _pos(100.0))
    surface_tilt_deg: Vec2 = key(_PHANTOM["surface_tilt_deg"], "the real surface's tilt [about X, about Y], degrees (not told to the scan)",
                                 lambda v: None if all(abs(a) < 45 for a in v) else "must be two angles within +/-45 degrees")
    surface_bow_mm: float = key(_PHANTOM["surface_bow_mm"], "the strip's centre stands this much nearer the probe than its ends, mm", _signed(100.0))
    surface_offset_mm: float = key(0.0, "the real surface lies this much further (stage +Z) than [scan] surface_z_mm says, mm", _signed(1000.0))
    contact: str = key(_PHANTOM["contact"], "the tip's contact law: \"linear\" (a flat punch, force = stiffness x depth) "
                       "or \"hertz\" (a sphere of probe_radius_mm, force ~ depth^1.5: tissue's nonlinear answer)",
                       choices=_phantom.CONTACT_LAWS)
    relaxation_time_s: float = key(_PHANTOM["relaxation_time_s"], "viscoelastic silicone: the relaxation time tau of a "
                                   "standard linear solid, s (0: elastic); youngs_modulus_mpa is then the relaxed modulus",
                                   _nonneg(1e20))   # to 1e20 s: a solid that never relaxes within a scan, a limit case
    relaxed_ratio: float = key(_PHANTOM["relaxed_ratio"], "viscoelastic silicone: relaxed over instantaneous modulus, "
                               "E_inf / E_0 (1: elastic)",
                               lambda v: None if 0 < v <= 1 else "must be in (0, 1] (1: elastic)")


@dataclass(frozen=True)
class MapSection:
    """[map]: the stiffness map built from the samples."""

    # from 1 nm: the map-size check names a finer spacing's pixels (1e-300 overflowed their count)
    spacing_mm: float = key(0.1, "map grid spacing, mm (a finer [scan] step_mm refines it)", _within(1e-6, 100.0))
    smoothing: float = key(-1.0, "spline smoothing; -1 = from the measured noise",
                           lambda v: None if 0 <= v <= 1e9 or v == -1 else "must be >= 0 and <= 1e+09, or -1 for automatic")


@dataclass(frozen=True)
class SampleSection:
    """[sample]: what is being scanned."""

    thickness_mm: float = key(0.0, "the sample's thickness over its rigid support (the table, a dish), mm: the Hertz fit's "
                              "thin-layer correction and the thin-layer law of the detector's bump model; 0 = not "
                              "given (the simulated phantom's on the simulated rig, else a half-space for the Hertz "
                              "fit and the model's reference, 15 mm, for the detector)",
                              lambda v: None if v == 0 or 0.01 <= v <= 1000 else "must be 0 (not given) or >= 0.01 and <= 1000")
    name: str = key("", "a name for the sample, kept in the scan file")
    description: str = key("", "what the sample is, kept in the scan file")


@dataclass(frozen=True)
class DetectSection:
    """[detect]: the inclusion detector; ``params()`` is maps.DetectParams, whose checks these
    are, and ``signal`` what it runs on."""

    signal: str = key("stiffness", "what inclusions are found in: \"stiffness\" (the map) or \"modulus\" (the Hertz "
                      "modulus map of a raster scan with surface search, with its own bump table)",
                      choices=SIGNALS)
    threshold_sigma: float = key(_DETECT["threshold_sigma"], "an inclusion's matched-filter significance, in sigmas of the sample noise", _pos(1000.0))
    candidate_sigma: float = key(_DETECT["candidate_sigma"], "peaks from this significance on are candidates (masked from the background; detect --candidates)", _pos(1000.0))
    min_diameter_mm: float = key(_DETECT["min_diameter_mm"], "a smaller fitted ball is a stiff spot of the silicone, not an inclusion (the bump model is calibrated from 3 mm), mm", _nonneg(1000.0))
    max_diameter_mm: float = key(_DETECT["max_diameter_mm"], "a larger fitted ball is the silicone's slow variation (model calibrated on 3-15 mm balls), mm", _pos(1000.0))
    max_depth_mm: float = key(_DETECT["max_depth_mm"], "a deeper fitted ball is the silicone's slow variation (model calibrated to 3 mm depth), mm", _pos(1000.0))
    trend_mm: float = key(_DETECT["trend_mm"], "the background trend gains one polynomial degree per this length of field (at most cubic), mm", _pos(MAX_MM))
    background_mm: float = key(_DETECT["background_mm"], "scale of the masked smoothing that follows the drift the trend cannot, mm", _pos(MAX_MM))

    def params(self) -> DetectParams:
        return DetectParams(**{f.name: getattr(self, f.name) for f in fields(self) if f.name != "signal"})


#: (TOML table, Config attribute, section class), in the order ``palpation config`` prints them
SECTIONS = (("robot", "robot", RobotSection), ("probe", "probe", ProbeSection), ("scan", "scan", ScanSection),
            ("stage", "stage", StageSection), ("loadcells", "loadcells", LoadCellsSection), ("sim", "sim", SimSection),
            ("sim.faults", "sim_faults", SimFaultsSection), ("sim.phantom", "sim_phantom", PhantomSection),
            ("sample", "sample", SampleSection), ("map", "map", MapSection), ("detect", "detect", DetectSection))
_BY_TABLE = {table: cls for table, _, cls in SECTIONS}
_ATTR = {table: attr for table, attr, _ in SECTIONS}

#: keys of earlier versions, and where they live now
MOVED = {("sim", "range_n"): "[loadcells] range_n (the simulated load cells use it too)"}

#: [[sim.phantom.inclusions]] tables: stage.sim.phantom.Inclusion's fields
INCLUSION_DOCS = {"center_mm": ("vec2", "inclusion centre [x, y] in stage mm", _center),
                  "diameter_mm": ("float", "ball diameter, mm", _pos(1000.0)),
                  "depth_mm": ("float", "surface to top of the ball, mm", _pos(1000.0))}

_TYPE_NAMES = {"float": "a number", "int": "an integer", "str": "a string", "bool": "true or false",
               "vec2": "a list of 2 numbers", "vec3": "a list of 3 numbers", "limits": "a list of 3 [low, high] pairs"}


def keys_of(cls) -> dict[str, Field]:
    """The config keys of a section class, by name."""
    return {f.name: f for f in fields(cls)}


def _kind(f: Field) -> str:
    return _KINDS[f.type if isinstance(f.type, str) else f.type.__name__]


def _coerce(kind, v):
    """Return the value in canonical (immutable) form, or raise TypeError."""
    num = (int, float)
    if kind == "float":
        if isinstance(v, bool) or not isinstance(v, num):
            raise TypeError
        v = float(v)
        if not math.isfinite(v):
            raise TypeError
        return v
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise TypeError
        return v
    if kind == "str":
        if not isinstance(v, str):
            raise TypeError
        return v
    if kind in ("vec2", "vec3"):
        n = 2 if kind == "vec2" else 3
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise TypeError
        return tuple(_coerce("float", x) for x in v)
    if kind == "limits":
        if not isinstance(v, (list, tuple)) or len(v) != 3:
            raise TypeError
        return tuple(_coerce("vec2", r) for r in v)
    raise TypeError


def _plain(v):
    """A value as TOML and JSON write it (tuples as lists)."""
    return [_plain(x) for x in v] if isinstance(v, tuple) else v


@dataclass(frozen=True)
class Config:
    """A validated scan-job configuration: one typed, immutable section per TOML table
    (``cfg.probe.depth_mm``, ``cfg.sim_phantom.size_mm``), the simulated balls
    (``cfg.inclusions``), and the TOML ``text`` and ``source`` it came from.

    Build one with ``load``, ``parse`` or ``defaults``; derive a changed one with
    ``updated``, which runs the same checks and renders its own text.
    """

    robot: RobotSection = field(default_factory=RobotSection)
    probe: ProbeSection = field(default_factory=ProbeSection)
    scan: ScanSection = field(default_factory=ScanSection)
    stage: StageSection = field(default_factory=StageSection)
    loadcells: LoadCellsSection = field(default_factory=LoadCellsSection)
    sim: SimSection = field(default_factory=SimSection)
    sim_faults: SimFaultsSection = field(default_factory=SimFaultsSection)
    sim_phantom: PhantomSection = field(default_factory=PhantomSection)
    sample: SampleSection = field(default_factory=SampleSection)
    map: MapSection = field(default_factory=MapSection)
    detect: DetectSection = field(default_factory=DetectSection)
    inclusions: tuple[Inclusion, ...] = _phantom.PAPER_INCLUSIONS
    source: str = field(default="<defaults>", compare=False)
    text: str = field(default="", compare=False, repr=False)

    def __repr__(self) -> str:
        """One line: where it came from and what it scans (every key: ``to_dict()``)."""
        sc = self.scan
        return (f"Config({self.source}: {sc.strategy} scan x {sc.x_mm[0]:g}..{sc.x_mm[1]:g} mm, "
                f"y {sc.y_mm[0]:g}..{sc.y_mm[1]:g} mm, step {sc.step_mm:g} mm; stage {self.stage.driver}, "
                f"load cells {self.loadcells.driver}; {len(self.inclusions)} simulated ball(s))")

    def section(self, table: str):
        """The section of a TOML table name (``"sim.phantom"``)."""
        return getattr(self, _ATTR[table])

    def to_dict(self) -> dict:
        """{table: {key: value}} with lists for vectors, plus ``"sim.phantom.inclusions"``."""
        out = {table: {k: _plain(v) for k, v in asdict(getattr(self, attr)).items()} for table, attr, _ in SECTIONS}
        out["sim.phantom.inclusions"] = [{"center_mm": list(i.center_mm), "diameter_mm": i.diameter_mm,
                                          "depth_mm": i.depth_mm} for i in self.inclusions]
        return out

    def resolved_text(self) -> str:
        """The config as TOML with every key, defaults included: what ran, whatever the
        user's text left out (the scan file keeps it as /entry/config_resolved)."""
        head = f"# the configuration that ran, every key ({self.source}, with the defaults of what it left out)\n"
        return head + to_toml(self.to_dict(), comments=False)

    def updated(self, **changes) -> "Config":
        """A new config with some keys changed, checked as a file would be, e.g.
        ``cfg.updated(scan={"step_mm": 2.0}, inclusions=[...])``; sections are named by
        attribute, inclusions are Inclusions or {center_mm, diameter_mm, depth_mm} tables."""
        data = self.to_dict()
        for attr, values in changes.items():
            if attr == "inclusions":
                data["sim.phantom.inclusions"] = [
                    {"center_mm": list(i.center_mm), "diameter_mm": i.diameter_mm, "depth_mm": i.depth_mm}
                    if isinstance(i, Inclusion) else dict(i) for i in values]
                continue
            table = next((t for t, a, _ in SECTIONS if a == attr), None)
            if table is None:
                raise TypeError(f"Config has no section {attr!r}")
            for k, v in values.items():
                if k not in data[table]:
                    raise BadInput(f"{self.source}: [{table}] unknown key '{k}'{_suggest(k, data[table])}")
                data[table][k] = _plain(_freeze(v))
        return parse(to_toml(data), f"{self.source} (updated)")

    def layer_mm(self) -> float:
        """The sample's thickness over its support, mm, as the Hertz fit's thin-layer
        correction and the detector's bump model take it: [sample] thickness_mm, else the
        simulated phantom's on the simulated rig, else 0 (not known: a half-space for the
        Hertz fit, the bump model's reference thickness for the detector)."""
        if self.sample.thickness_mm > 0:
            return self.sample.thickness_mm
        return float(self.sim_phantom.size_mm[2]) if self.stage.driver == "sim" else 0.0

    def detect_params(self) -> DetectParams:
        """[detect] as maps.DetectParams, with the sample's thickness (``layer_mm``)."""
        return replace(self.detect.params(), layer_mm=self.layer_mm())

    def comparable(self) -> dict:
        """What must be equal for --resume to continue a scan: everything that decides
        the grid, the motion and the readings (not pacing, faults, transport, what to do
        at the force limit, or the post-processing sections)."""
        out = self.to_dict()
        for sec in ("map", "sim.faults"):
            out.pop(sec, None)
        # [sample]: notes, and the thickness each ramp's Hertz fit uses
        out["sample"] = {"thickness_mm": out["sample"]["thickness_mm"]}
        # [detect] is post-processing, but for two keys that choose an adaptive scan's points
        out["detect"] = ({k: out["detect"][k] for k in ("min_diameter_mm", "candidate_sigma")}
                         if self.scan.strategy == "adaptive" else {})
        out["sim"].pop("time_scale", None)
        out["probe"].pop("on_force_limit", None)   # resuming past a stiff point with "skip" is the way on
        for sec in ("stage", "loadcells"):
            for k in ("port", "baudrate", "timeout_s", "poll_s"):
                out[sec].pop(k, None)
        return out


def defaults() -> Config:
    return Config(text=default_toml())


def _flatten(data: dict, prefix="") -> dict[str, dict]:
    """TOML tables -> {"section.sub": {key: value}}."""
    out: dict[str, dict] = {}
    for k, v in data.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, name + "."))
            out.setdefault(name, {})
        else:
            out.setdefault(prefix[:-1], {})[k] = v
    return out


def _suggest(word, options):
    m = difflib.get_close_matches(word, list(options), n=1)
    return f" (did you mean '{m[0]}'?)" if m else ""


def parse(text: str, source: str = "<string>") -> Config:
    """Parse TOML text into a validated Config. Raises BadInput naming source and key."""
    text = text.removeprefix("\ufeff")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"{source}: not valid TOML: {exc}") from None
    except ValueError as exc:   # valid TOML Python will not hold: an integer of thousands of digits
        raise BadInput(f"{source}: a value is out of range ({str(exc).splitlines()[0]}); no key takes such a "
                       "number") from None
    except RecursionError:
        raise BadInput(f"{source}: arrays or tables nested too deep to read; no key takes more than two "
                       "levels") from None
    incl = None
    sim = data.get("sim")
    if isinstance(sim, dict) and isinstance(sim.get("phantom"), dict) and "inclusions" in sim["phantom"]:
        incl = sim["phantom"].pop("inclusions")
    given: dict[str, dict] = {table: {} for table in _BY_TABLE}
    for sec, values in _flatten(data).items():
        if sec == "":
            for k in values:
                raise BadInput(f"{source}: key '{k}' is outside any section; put it under [robot], [probe], [scan], ...")
        if sec not in _BY_TABLE:
            if not values and any(s.startswith(sec + ".") for s in _BY_TABLE):
                continue
            raise BadInput(f"{source}: unknown section [{sec}]{_suggest(sec, _BY_TABLE)}")
        known = keys_of(_BY_TABLE[sec])
        for k, v in values.items():
            if k not in known:
                if (sec, k) in MOVED:
                    raise BadInput(f"{source}: [{sec}] {k} has moved: set it as {MOVED[sec, k]}")
                raise BadInput(f"{source}: [{sec}] unknown key '{k}'{_suggest(k, known)}")
            f = known[k]
            given[sec][k] = _check_value(source, f"[{sec}] {k}", _kind(f), v, f.metadata["check"], f.metadata["choices"])
    sections = {_ATTR[table]: _BY_TABLE[table](**values) for table, values in given.items()}
    if incl is not None:
        sections["inclusions"] = _parse_inclusions(source, incl)
    cfg = Config(**sections, source=source, text=text)
    _cross_checks(cfg, source)
    return cfg


def _parse_inclusions(source, incl) -> tuple[Inclusion, ...]:
    if not isinstance(incl, list) or not all(isinstance(t, dict) for t in incl):
        raise BadInput(f"{source}: sim.phantom.inclusions must be [[sim.phantom.inclusions]] tables")
    out = []
    for i, t in enumerate(incl):
        where = f"[[sim.phantom.inclusions]] #{i + 1}"
        for k in t:
            if k not in INCLUSION_DOCS:
                raise BadInput(f"{source}: {where} unknown key '{k}'{_suggest(k, INCLUSION_DOCS)}")
        for k in INCLUSION_DOCS:
            if k not in t:
                raise BadInput(f"{source}: {where} is missing '{k}'")
        out.append(Inclusion(**{k: _check_value(source, f"{where} {k}", kind, t[k], check)
                                for k, (kind, _, check) in INCLUSION_DOCS.items()}))
    return tuple(out)


def _check_value(source, where, kind, v, check=None, choices=()):
    try:
        v = _coerce(kind, v)
    except TypeError:
        raise BadInput(f"{source}: {where} must be {_TYPE_NAMES[kind]}, got {v!r}") from None
    if choices and v not in choices:
        raise BadInput(f"{source}: {where} must be one of {', '.join(map(repr, choices))}, got {v!r}")
    if check:
        msg = check(v)
        if msg:
            raise BadInput(f"{source}: {where} {msg} (got {_plain(v)!r})")
    return v


#: the shortest hold a relaxation is fitted from, s (a few dozen readings)
MIN_HOLD_S = 0.1


def _cross_checks(cfg: Config, source: str):
    """The checks that span keys; the domain objects make their own (RobotParams, DetectParams)."""
    try:
        cfg.robot.params()
    except ValueError as exc:
        raise BadInput(f"{source}: [robot] {exc}") from None
    p = cfg.probe
    # unit vectors: products of 1e-320 or 1e308 components neither vanish nor overflow
    n = est.unit_vector(p.surface_normal, "surface_normal")
    for name, what in (("surface_tangent", "a tangent in the surface plane"),
                       ("stage_x", "stage +X in the surface plane (stage +Z is along the normal)")):
        t = est.unit_vector(getattr(p, name), name)
        cross = [n[1] * t[2] - n[2] * t[1], n[2] * t[0] - n[0] * t[2], n[0] * t[1] - n[1] * t[0]]
        if math.hypot(*cross) <= 1e-6:
            raise BadInput(f"{source}: [probe] {name} {list(getattr(p, name))} is parallel to surface_normal "
                           f"{list(p.surface_normal)}; give {what}")
    for name in ("contact_force_n", "free_force_n"):
        if getattr(p, name) >= p.max_force_n:
            raise BadInput(f"{source}: [probe] {name} = {getattr(p, name):g} N must be below max_force_n = {p.max_force_n:g} N "
                           "(the force limit would stop the probe before it could tell)")
    if p.hold_s > 0 and p.surface != "search":
        raise BadInput(f"{source}: [probe] hold_s = {p.hold_s:g} s needs surface = \"search\" (the relaxation is fitted "
                       "from the ramp's contact on); set hold_s = 0 or surface = \"search\"")
    if p.hold_s > 0 and cfg.scan.strategy == "sliding":
        raise BadInput(f"{source}: [probe] hold_s = {p.hold_s:g} s: a sliding scan does not hold; set hold_s = 0 or "
                       "[scan] strategy = \"raster\" (or \"adaptive\")")
    if cfg.detect.signal == "modulus" and (p.surface != "search" or cfg.scan.strategy != "raster"):
        raise BadInput(f"{source}: [detect] signal = \"modulus\" needs a raster scan with [probe] surface = \"search\" "
                       "(a Hertz modulus for every ramp, on a lattice); set signal = \"stiffness\"")
    if 0 < p.hold_s < MIN_HOLD_S:
        raise BadInput(f"{source}: [probe] hold_s = {p.hold_s:g} s is too short to fit a relaxation; set 0 (no hold) "
                       f"or at least {MIN_HOLD_S:g} s (3 time constants of the sample for a 10 % error)")
    ph = cfg.sim_phantom
    if (ph.relaxation_time_s > 0) != (ph.relaxed_ratio < 1):
        raise BadInput(f"{source}: [sim.phantom] relaxation_time_s = {ph.relaxation_time_s:g} s and relaxed_ratio = "
                       f"{ph.relaxed_ratio:g}: a viscoelastic phantom needs both (a time > 0 and a ratio < 1), an "
                       "elastic one neither (0 and 1)")
    if cfg.scan.strategy == "sliding" and ph.relaxation_time_s > 0 and ph.relaxed_ratio < 1:
        raise BadInput(f"{source}: [sim.phantom] relaxation_time_s = {ph.relaxation_time_s:g} s: a sliding scan on a "
                       "viscoelastic phantom is not simulated; set relaxation_time_s = 0 or a raster or adaptive strategy")
    for table, lc in (("stage", "grbl"), ("loadcells", "lc3")):
        sec = cfg.section(table)
        if sec.driver == lc and not sec.port:
            raise BadInput(f"{source}: [{table}] port is empty but driver = '{lc}'; set port = \"/dev/ttyUSB0\" (or socket://host:port)")
    try:
        cfg.detect_params()
    except ValueError as exc:
        raise BadInput(f"{source}: [detect] {exc}") from None
    size = cfg.sim_phantom.size_mm
    for i, inc in enumerate(cfg.inclusions):
        x, y = inc.center_mm
        where = f"[[sim.phantom.inclusions]] #{i + 1}"
        if not (0 <= x <= size[0] and 0 <= y <= size[1]):
            raise BadInput(f"{source}: {where} center_mm {list(inc.center_mm)} is outside the {size[0]:g} x {size[1]:g} mm phantom "
                           "([sim.phantom] size_mm; the strip's corner is at X = Y = 0)")
        if inc.depth_mm + inc.diameter_mm > size[2]:
            raise BadInput(f"{source}: {where} depth_mm + diameter_mm = {inc.depth_mm + inc.diameter_mm:g} mm exceeds "
                           f"the phantom thickness {size[2]:g} mm ([sim.phantom] size_mm)")


def load(path: str | Path | None) -> Config:
    """Load a config file (None: the defaults). Raises BadInput for a missing or bad file."""
    if path is None:
        return defaults()
    from maps.textinput import read_input
    p = Path(path)
    if not p.exists() and not p.is_symlink():
        raise BadInput(f"{p}: config file not found (palpation config > {p.name} writes the defaults)")
    # once, bounded, a pipe too; a BOM (some Windows editors write one) is no error
    _, text = read_input(p, what="a config TOML", error=BadInput, max_bytes=MAX_CONFIG_BYTES)
    return parse(text, str(p))


#: the largest config file read, bytes (the default config is 10 kB; a thousand
#: inclusions listed take about 100 kB)
MAX_CONFIG_BYTES = 4 << 20


# -- TOML output --------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def to_toml(data: dict, comments: bool = True) -> str:
    """Render ``Config.to_dict()`` as TOML (with each key's documentation as a comment)."""
    lines = ["# palpation scan configuration. Every key is optional; these are the defaults",
             "# (the paper's setup). Units: mm, N, s, MPa; angles in degrees where a key ends _deg.", ""] if comments else []
    for table, _, cls in SECTIONS:
        lines.append(f"[{table}]")
        for k, f in keys_of(cls).items():
            val = _toml_value(_plain(data[table][k]))
            if comments:
                choices = f" ({' | '.join(f.metadata['choices'])})" if f.metadata["choices"] else ""
                lines.append(f"{k + ' = ' + val:<44} # {f.metadata['doc']}{choices}")
            else:
                lines.append(f"{k} = {val}")
        if table == "sim.phantom" and not data["sim.phantom.inclusions"]:
            # no tables would read back as the default balls: say "none" explicitly
            lines.append(f"{'inclusions = []':<44} # no rigid balls" if comments else "inclusions = []")
        lines.append("")
        if table == "sim.phantom":
            for inc in data["sim.phantom.inclusions"]:
                lines.append("[[sim.phantom.inclusions]]" + ("   # a rigid ball: centre [x, y] mm, diameter mm, depth mm (surface to top)" if comments else ""))
                for k in INCLUSION_DOCS:
                    lines.append(f"{k} = {_toml_value(_plain(inc[k]))}")
                lines.append("")
    return "\n".join(lines)


def default_toml() -> str:
    return to_toml(Config().to_dict())

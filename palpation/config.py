"""Scan-job configuration: TOML with a default for every key (the paper's setup).

Unknown keys, wrong types and impossible values are ``BadInput`` errors naming the file
and the key. ``default_toml()`` is the commented default config; it loads back to the
defaults unchanged.
"""
from __future__ import annotations

import copy
import difflib
import math
import tomllib
from dataclasses import MISSING, dataclass
from dataclasses import fields as _fields
from pathlib import Path
from typing import Any, Callable

from estimator.params import RobotParams
from maps.detect import DetectParams
from stage.base import DEFAULT_LIMITS
from stage.sim import phantom as _phantom
from stage.sim.rig import LoadCellModel

from .errors import BadInput


def _defaults_of(cls) -> dict:
    """The field defaults of a domain dataclass: the one source of each default below."""
    return {f.name: f.default for f in _fields(cls) if f.default is not MISSING}


# the domain objects own their defaults; the schema adds docs, units and checks
_ROBOT = RobotParams.paper()
_DETECT = _defaults_of(DetectParams)
_PHANTOM = _defaults_of(_phantom.Phantom)
_CELLS = _defaults_of(LoadCellModel)


@dataclass(frozen=True)
class Key:
    default: Any
    doc: str
    kind: str            # "float", "int", "str", "bool", "vec2", "vec3", "limits", "any"
    check: Callable[[Any], str | None] | None = None
    choices: tuple = ()


def _pos(v):
    return None if v > 0 else "must be > 0"


def _nonneg(v):
    return None if v >= 0 else "must be >= 0"


def _within(lo, hi, open_low=False):
    def check(v):
        if (v > lo if open_low else v >= lo) and v <= hi:
            return None
        return f"must be {'>' if open_low else '>='} {lo:g} and <= {hi:g}"
    return check


def _upto(hi):
    return lambda v: None if 1 <= v <= hi else f"must be 1 to {hi:,}"


def _range(v):
    return None if v[0] < v[1] else "must be [low, high] with low < high (one row or column: a span " \
                                    "shorter than step_mm, such as [10.0, 10.5])"


def _nonzero3(v):
    return None if any(abs(x) > 0 for x in v) else "is the zero vector; give a direction such as [1, 0, 0]"


def _positive3(v):
    return None if all(x > 0 for x in v) else "must be three positive numbers"


def _limits(v):
    if len(v) != 3 or any(len(r) != 2 or not r[0] < r[1] for r in v):
        return "must be [[x0, x1], [y0, y1], [z0, z1]] with x0 < x1, y0 < y1, z0 < z1"
    return None


SCHEMA: dict[str, dict[str, Key]] = {
    "robot": {
        "length_mm": Key(_ROBOT.length_mm, "primary backbone length L, mm (Table II)", "float", _pos),
        "pitch_radius_mm": Key(_ROBOT.pitch_radius_mm, "pitch-circle radius r of the secondary backbones, mm", "float",
                               _pos),
        "youngs_modulus_mpa": Key(_ROBOT.youngs_modulus_mpa, "NiTi Young's modulus E, MPa (62 GPa)", "float", _pos),
        "tube_outer_mm": Key(_ROBOT.tube_outer_mm, "backbone tube outer diameter, mm", "float", _pos),
        "tube_inner_mm": Key(_ROBOT.tube_inner_mm, "backbone tube inner diameter, mm", "float", _nonneg),
        "kappa": Key(_ROBOT.kappa, "eq (32) correction slope (palpation calibrate kinematics)", "float", _pos),
        "theta_c_deg": Key(round(math.degrees(_ROBOT.theta_c), 9), "eq (32) correction offset, degrees", "float"),
    },
    "probe": {
        "theta_l_deg": Key(60.0, "probing configuration theta_L, degrees (90 = straight)", "float",
                           lambda v: None if 0 < v < 90 else "must be in (0, 90): the straight robot cannot sense a 2-D contact force"),
        "delta_deg": Key(0.0, "probing configuration delta, degrees", "float"),
        "depth_mm": Key(0.5, "indentation depth below the surface, mm", "float", _pos),
        "surface_normal": Key([-1.0, 0.0, 0.0], "tissue's outward normal in BDS (normal force = f . n > 0 when it pushes back)", "vec3", _nonzero3),
        "surface_tangent": Key([0.0, 1.0, 0.0], "a surface tangent in BDS (with the normal: the plane of the contact force, eq 21)", "vec3", _nonzero3),
        "samples": Key(10, "load-cell readings averaged per point", "int", _upto(10_000)),
        "settle_s": Key(0.2, "wait after indenting before reading, s", "float", _within(0.0, 600.0)),
        "max_force_n": Key(2.0, "normal force limit, checked at every reading while the probe moves in (safety), N", "float", _pos),
        "on_force_limit": Key("stop", "at the force limit: retract and stop the scan (resumable), or retract, flag the point and go on", "str",
                              choices=("stop", "skip")),
        "baseline": Key("each", "free-space reading for tau_free: each point, once per run, or none (model only)", "str",
                        choices=("each", "once", "none")),
        "surface": Key("search", "find the surface at each point (force-depth slope), or trust [scan] surface_z_mm (force / depth)", "str",
                       choices=("search", "fixed")),
        "contact_force_n": Key(0.02, "contact is a normal force above this and 5 noise sigmas of the point's baseline, N", "float", _pos),
        "free_force_n": Key(0.2, "a free-space baseline the robot model reads above this means the probe touches at travel height, N", "float", _pos),
        "search_range_mm": Key(2.0, "how far past the predicted surface to search for contact, mm", "float", _pos),
        "depth_steps": Key(5, "force-depth points from contact to depth_mm (surface search)", "int",
                           lambda v: None if 2 <= v <= 100 else "must be 2 to 100 (a slope needs two depths)"),
        "approach_feed_mm_min": Key(150.0, "feed of the guarded approach and indentation (surface search), mm/min", "float",
                                    _within(1.0, 6000.0)),
        "approach_margin_mm": Key(0.1, "the slow approach starts this far above the predicted surface, mm", "float", _pos),
    },
    "scan": {
        "x_mm": Key([0.0, 62.0], "scan region along stage X, mm", "vec2", _range),
        "y_mm": Key([0.0, 20.0], "scan region along stage Y, mm", "vec2", _range),
        "step_mm": Key(1.0, "grid step, mm", "float", _within(0.01, 1000.0)),
        "order": Key("serpentine", "visiting order", "str", choices=("serpentine", "raster")),
        "safe_z_mm": Key(2.0, "retract height above the surface for travel, mm", "float", _pos),
        "surface_z_mm": Key(10.0, "stage Z at which the probe just touches the surface, mm", "float"),
    },
    "stage": {
        "driver": Key("sim", "sim or grbl", "str", choices=("sim", "grbl")),
        "port": Key("", "pyserial URL: /dev/ttyUSB0, socket://host:port, loop://", "str"),
        "baudrate": Key(115200, "serial baud rate", "int", _pos),
        "feed_mm_min": Key(600.0, "feed for moves, mm/min", "float", _within(10.0, 60000.0)),
        "limits_mm": Key([list(r) for r in DEFAULT_LIMITS], "soft limits [[x0, x1], [y0, y1], [z0, z1]], mm", "limits", _limits),
        "home": Key("unlock", "leave alarm on connect with $X (unlock) or $H (home)", "str", choices=("unlock", "home")),
        "timeout_s": Key(5.0, "reply timeout, s", "float", _within(0.0, 3600.0, open_low=True)),
        "tolerance_mm": Key(0.01, "arrival tolerance, mm", "float", _pos),
        "poll_s": Key(0.01, "status polling and load-cell reading period while moving, s", "float",
                      _within(0.0, 0.05, open_low=True)),
    },
    "loadcells": {
        "driver": Key("sim", "sim or lc3", "str", choices=("sim", "lc3")),
        "port": Key("", "pyserial URL of the LC3 interface", "str"),
        "baudrate": Key(115200, "serial baud rate", "int", _pos),
        "timeout_s": Key(1.0, "reply timeout, s", "float", _within(0.0, 3600.0, open_low=True)),
        "gains": Key([1.0, 1.0, 1.0], "per-channel gains (palpation calibrate loadcells)", "vec3", _positive3),
        "range_n": Key(_CELLS["range_n"], "full scale of each channel, +/- N (a reading there is flagged saturated)", "float", _pos),
    },
    "sim": {
        "seed": Key(0, "seed of every simulated draw", "int", _nonneg),
        "time_scale": Key(0.0, "0 = as fast as possible, 1 = real time", "float", _within(0.0, 100.0)),
        "loadcell_noise_n": Key(round(_CELLS["noise_n"], 7), "white noise per reading, N (std; 2 g)", "float", _nonneg),
        "friction_n": Key(round(_CELLS["friction_n"], 7), "friction per dwell, N (uniform +/-; 5 g)", "float", _nonneg),
        "preload_n": Key(_CELLS["preload_n"], "common-mode backbone preload, N", "float"),
        "loadcell_gains": Key([1.0, 1.0, 1.0], "raw gain of each simulated channel (calibrate loadcells undoes it)", "vec3", _positive3),
        "stiffness_scale": Key(1.0, "real robot's E relative to the model (robot mismatch)", "float", _pos),
        "kappa_offset": Key(0.0, "real robot's kappa minus the model's", "float"),
        "theta_c_offset_deg": Key(0.0, "real robot's theta_c minus the model's, degrees", "float"),
    },
    "sim.faults": {
        "alarm_after_moves": Key(-1, "stage ALARM:1 on move N+1 (-1: never)", "int"),
        "disconnect_after_moves": Key(-1, "stage port vanishes on move N+1 (-1: never)", "int"),
        "timeout_after_moves": Key(-1, "stage stops answering on move N+1 (-1: never)", "int"),
        "loadcell_fail_after_reads": Key(-1, "load cells fail on read call N+1 (-1: never)", "int"),
    },
    "sim.phantom": {
        "size_mm": Key(list(_PHANTOM["size_mm"]), "strip [length, width, thickness], mm; corner at stage X = Y = 0", "vec3", _positive3),
        "youngs_modulus_mpa": Key(_PHANTOM["youngs_modulus_mpa"], "silicone Young's modulus, MPa", "float", _pos),
        "nonuniformity": Key(_PHANTOM["nonuniformity"], "smooth relative modulus variation", "float", _nonneg),
        "spikes": Key(_PHANTOM["spikes"], "number of small stiff spots (hand-mixed silicone)", "int", _nonneg),
        "spike_amplitude": Key(_PHANTOM["spike_amplitude"], "relative height of the spots", "float", _nonneg),
        "probe_radius_mm": Key(_PHANTOM["probe_radius_mm"], "contact radius of the probe tip, mm", "float", _pos),
        "surface_tilt_deg": Key(list(_PHANTOM["surface_tilt_deg"]), "the real surface's tilt [about X, about Y], degrees (not told to the scan)", "vec2",
                                lambda v: None if all(abs(a) < 45 for a in v) else "must be two angles within +/-45 degrees"),
        "surface_bow_mm": Key(_PHANTOM["surface_bow_mm"], "the strip's centre stands this much nearer the probe than its ends, mm", "float"),
        "surface_offset_mm": Key(0.0, "the real surface lies this much further (stage +Z) than [scan] surface_z_mm says, mm", "float"),
    },
    "map": {
        "spacing_mm": Key(0.1, "map grid spacing, mm (a finer [scan] step_mm refines it)", "float", _pos),
        "smoothing": Key(-1.0, "spline smoothing; -1 = from the measured noise", "float",
                         lambda v: None if v >= 0 or v == -1 else "must be >= 0, or -1 for automatic"),
    },
    "detect": {
        "threshold_sigma": Key(_DETECT["threshold_sigma"], "an inclusion's matched-filter significance, in sigmas of the sample noise", "float", _pos),
        "candidate_sigma": Key(_DETECT["candidate_sigma"], "peaks from this significance on are candidates (masked from the background; detect --candidates)", "float", _pos),
        "min_diameter_mm": Key(_DETECT["min_diameter_mm"], "a smaller fitted ball is a stiff spot of the silicone, not an inclusion (the bump model is calibrated from 3 mm), mm", "float", _nonneg),
        "max_diameter_mm": Key(_DETECT["max_diameter_mm"], "a larger fitted ball is the silicone's slow variation (model calibrated on 3-13 mm balls), mm", "float", _pos),
        "max_depth_mm": Key(_DETECT["max_depth_mm"], "a deeper fitted ball is the silicone's slow variation (model calibrated to 3 mm depth), mm", "float", _pos),
        "trend_mm": Key(_DETECT["trend_mm"], "the background trend gains one polynomial degree per this length of field (at most cubic), mm", "float", _pos),
        "background_mm": Key(_DETECT["background_mm"], "scale of the masked smoothing that follows the drift the trend cannot, mm", "float", _pos),
    },
}

#: keys of earlier versions, and where they live now
MOVED = {("sim", "range_n"): "[loadcells] range_n (the simulated load cells use it too)"}

INCLUSION_KEYS = {
    "center_mm": Key(None, "inclusion centre [x, y] in stage mm", "vec2"),
    "diameter_mm": Key(None, "ball diameter, mm", "float", _pos),
    "depth_mm": Key(None, "surface to top of the ball, mm", "float", _pos),
}

#: the paper's three balls (stage.sim.phantom's, as config tables)
PAPER_INCLUSIONS = [{"center_mm": list(i.center_mm), "diameter_mm": i.diameter_mm, "depth_mm": i.depth_mm}
                    for i in _phantom.PAPER_INCLUSIONS]

_TYPE_NAMES = {"float": "a number", "int": "an integer", "str": "a string", "bool": "true or false",
               "vec2": "a list of 2 numbers", "vec3": "a list of 3 numbers", "limits": "a list of 3 [low, high] pairs"}


def _coerce(kind, v):
    """Return the value in canonical form, or raise TypeError."""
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
        if not isinstance(v, list) or len(v) != n:
            raise TypeError
        return [_coerce("float", x) for x in v]
    if kind == "limits":
        if not isinstance(v, list) or len(v) != 3:
            raise TypeError
        return [_coerce("vec2", r) for r in v]
    raise TypeError


class Config(dict):
    """Nested dict of sections (``cfg["probe"]["depth_mm"]``) plus ``inclusions``, and the
    TOML ``text`` and ``source`` it came from."""

    text: str = ""
    source: str = "<defaults>"

    @property
    def inclusions(self) -> list[dict]:
        return self["sim.phantom.inclusions"]

    def comparable(self) -> dict:
        """What must be equal for --resume to continue a scan: everything that decides
        the grid, the motion and the readings (not pacing, faults, transport, what to do
        at the force limit, or the post-processing sections)."""
        out = copy.deepcopy(dict(self))
        for sec in ("map", "detect", "sim.faults"):
            out.pop(sec, None)
        out["sim"].pop("time_scale", None)
        out["probe"].pop("on_force_limit", None)   # resuming past a stiff point with "skip" is the way on
        for sec in ("stage", "loadcells"):
            for k in ("port", "baudrate", "timeout_s", "poll_s"):
                out[sec].pop(k, None)
        return out


def defaults() -> Config:
    cfg = Config({sec: {k: copy.deepcopy(key.default) for k, key in keys.items()} for sec, keys in SCHEMA.items()})
    cfg["sim.phantom.inclusions"] = copy.deepcopy(PAPER_INCLUSIONS)
    cfg.text = default_toml()
    return cfg


def _flatten(data: dict, where: str, prefix="") -> dict[str, dict]:
    """TOML tables -> {"section.sub": {key: value}}; keeps inclusions as a list."""
    out: dict[str, dict] = {}
    for k, v in data.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            sub = _flatten(v, where, name + ".")
            out.update(sub)
            out.setdefault(name, {})
        else:
            sec = prefix[:-1]
            out.setdefault(sec, {})[k] = v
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
    cfg = defaults()
    cfg.text = text
    cfg.source = source
    incl = None
    sim = data.get("sim")
    if isinstance(sim, dict) and isinstance(sim.get("phantom"), dict) and "inclusions" in sim["phantom"]:
        incl = sim["phantom"].pop("inclusions")
    for sec, values in _flatten(data, source).items():
        if sec == "":
            for k in values:
                raise BadInput(f"{source}: key '{k}' is outside any section; put it under [robot], [probe], [scan], ...")
        if sec not in SCHEMA:
            if not values and any(s.startswith(sec + ".") for s in SCHEMA):
                continue
            raise BadInput(f"{source}: unknown section [{sec}]{_suggest(sec, SCHEMA)}")
        for k, v in values.items():
            if k not in SCHEMA[sec]:
                if (sec, k) in MOVED:
                    raise BadInput(f"{source}: [{sec}] {k} has moved: set it as {MOVED[sec, k]}")
                raise BadInput(f"{source}: [{sec}] unknown key '{k}'{_suggest(k, SCHEMA[sec])}")
            cfg[sec][k] = _check_value(source, f"[{sec}] {k}", SCHEMA[sec][k], v)
    if incl is not None:
        if not isinstance(incl, list) or not all(isinstance(t, dict) for t in incl):
            raise BadInput(f"{source}: sim.phantom.inclusions must be [[sim.phantom.inclusions]] tables")
        out = []
        for i, t in enumerate(incl):
            where = f"[[sim.phantom.inclusions]] #{i + 1}"
            for k in t:
                if k not in INCLUSION_KEYS:
                    raise BadInput(f"{source}: {where} unknown key '{k}'{_suggest(k, INCLUSION_KEYS)}")
            for k in INCLUSION_KEYS:
                if k not in t:
                    raise BadInput(f"{source}: {where} is missing '{k}'")
            out.append({k: _check_value(source, f"{where} {k}", INCLUSION_KEYS[k], t[k]) for k in INCLUSION_KEYS})
        cfg["sim.phantom.inclusions"] = out
    _cross_checks(cfg, source)
    return cfg


def _check_value(source, where, key: Key, v):
    try:
        v = _coerce(key.kind, v)
    except TypeError:
        raise BadInput(f"{source}: {where} must be {_TYPE_NAMES[key.kind]}, got {v!r}") from None
    if key.choices and v not in key.choices:
        raise BadInput(f"{source}: {where} must be one of {', '.join(map(repr, key.choices))}, got {v!r}")
    if key.check:
        msg = key.check(v)
        if msg:
            raise BadInput(f"{source}: {where} {msg} (got {v!r})")
    return v


def _cross_checks(cfg: Config, source: str):
    r = cfg["robot"]
    try:   # the robot's own checks (tubes, r pi < L)
        RobotParams(r["length_mm"], r["pitch_radius_mm"], r["youngs_modulus_mpa"], r["tube_outer_mm"],
                    r["tube_inner_mm"], r["kappa"], math.radians(r["theta_c_deg"]))
    except ValueError as exc:
        raise BadInput(f"{source}: [robot] {exc}") from None
    p = cfg["probe"]
    n, t = p["surface_normal"], p["surface_tangent"]
    cross = [n[1] * t[2] - n[2] * t[1], n[2] * t[0] - n[0] * t[2], n[0] * t[1] - n[1] * t[0]]
    if math.hypot(*cross) <= 1e-6 * math.hypot(*n) * math.hypot(*t):
        raise BadInput(f"{source}: [probe] surface_tangent {t} is parallel to surface_normal {n}; give a tangent in the surface plane")
    for key in ("contact_force_n", "free_force_n"):
        if p[key] >= p["max_force_n"]:
            raise BadInput(f"{source}: [probe] {key} = {p[key]:g} N must be below max_force_n = {p['max_force_n']:g} N "
                           "(the force limit would stop the probe before it could tell)")
    for st, lc in (("stage", "grbl"), ("loadcells", "lc3")):
        if cfg[st]["driver"] == lc and not cfg[st]["port"]:
            raise BadInput(f"{source}: [{st}] port is empty but driver = '{lc}'; set port = \"/dev/ttyUSB0\" (or socket://host:port)")
    try:   # the detector's own checks
        DetectParams(**cfg["detect"])
    except ValueError as exc:
        raise BadInput(f"{source}: [detect] {exc}") from None
    size = cfg["sim.phantom"]["size_mm"]
    for i, inc in enumerate(cfg.inclusions):
        x, y = inc["center_mm"]
        where = f"[[sim.phantom.inclusions]] #{i + 1}"
        if not (0 <= x <= size[0] and 0 <= y <= size[1]):
            raise BadInput(f"{source}: {where} center_mm {inc['center_mm']} is outside the {size[0]:g} x {size[1]:g} mm phantom "
                           "([sim.phantom] size_mm; the strip's corner is at X = Y = 0)")
        if inc["depth_mm"] + inc["diameter_mm"] > size[2]:
            raise BadInput(f"{source}: {where} depth_mm + diameter_mm = {inc['depth_mm'] + inc['diameter_mm']:g} mm exceeds "
                           f"the phantom thickness {size[2]:g} mm ([sim.phantom] size_mm)")


def load(path: str | Path | None) -> Config:
    """Load a config file (None: the defaults). Raises BadInput for a missing or bad file."""
    if path is None:
        return defaults()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")   # a BOM (some Windows editors write one) is no error
    except FileNotFoundError:
        raise BadInput(f"{p}: config file not found (palpation config > {p.name} writes the defaults)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInput(f"{p}: cannot read config: {exc}") from None
    return parse(text, str(p))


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


def to_toml(cfg: dict, comments: bool = True) -> str:
    """Render a config dict as TOML (with each key's documentation as a comment)."""
    lines = ["# palpation scan configuration. Every key is optional; these are the defaults",
             "# (the paper's setup). Units: mm, N, s, MPa; angles in degrees where a key ends _deg.", ""] if comments else []
    for sec, keys in SCHEMA.items():
        lines.append(f"[{sec}]")
        for k, key in keys.items():
            val = _toml_value(cfg[sec][k])
            if comments:
                choices = f" ({' | '.join(key.choices)})" if key.choices else ""
                lines.append(f"{k + ' = ' + val:<44} # {key.doc}{choices}")
            else:
                lines.append(f"{k} = {val}")
        lines.append("")
        if sec == "sim.phantom":
            for inc in cfg["sim.phantom.inclusions"]:
                lines.append("[[sim.phantom.inclusions]]" + ("   # a rigid ball: centre [x, y] mm, diameter mm, depth mm (surface to top)" if comments else ""))
                for k in INCLUSION_KEYS:
                    lines.append(f"{k} = {_toml_value(inc[k])}")
                lines.append("")
    return "\n".join(lines)


def default_toml() -> str:
    base = {sec: {k: key.default for k, key in keys.items()} for sec, keys in SCHEMA.items()}
    base["sim.phantom.inclusions"] = PAPER_INCLUSIONS
    return to_toml(base)

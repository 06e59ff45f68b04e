"""GRBL 1.1 stage driver (gnea/grbl doc/markdown/interface.md, jogging.md).

Protocol used: wake with ``\\r\\n\\r\\n`` and wait for ``Grbl 1.1x ['$' for help]`` (or
provoke it with a soft reset, 0x18); confirm a ``?`` status report before any command;
leave alarm with ``$X`` or ``$H``; read the settings (``$$``); ``G21 G90``. Moves are
``G1 X.. Y.. Z.. F..``; guarded moves are jogs (``$J=G90 G21 ...``) stopped by the
real-time jog cancel 0x85. Every line answers ``ok`` or ``error:N``; ``ok`` means
accepted, not arrived, so arrival is confirmed only by status reports ``<Idle|MPos:...>``
at the target, two in a row. Positions and limits are in work coordinates
(WPos = MPos - WCO), the frame of the G-code targets.

The serial line is not trusted. A status report arrives with a byte lost or changed now
and then (the firmware under rapid polling, electrical noise on a bench): a report that
does not parse is asked for again, never waited out, and a report that parses but is
wrong in a digit cannot fool an arrival check that needs two agreeing reports. A line's
reply that is lost or garbled is re-sent (every line this driver sends is idempotent:
absolute moves, modes, unlock, settings), within bounded retries and the timeout.
``stats`` counts every recovery.

The controller is the firmware, not an ideal machine, and the driver models it as GRBL
1.1 defines it:

- A jog cancel (0x85) is a feed hold of the jog: the steps already prepared (the
  segment buffer, up to ``prepared_s`` of motion) still run, then the axes decelerate,
  then the planner is flushed and the state becomes Idle. The driver sends nothing after
  a cancel until two reports agree the stage is Idle and still: a ``$J=`` sent during
  the cancel would be held until it completes and then run.
- How far a guarded move goes after its monitor says stop (``reach_mm``) is the travel
  during the host's reading, the prepared segments and the deceleration; the scan
  engine stops that much early, so the stage comes to rest where it was meant to.
- Status reports carry ``WCO:`` and ``Ov:`` only every few reports (10-30): the last
  value seen holds until the next. Every field is parsed (``GrblStatus``).
- Deadlines follow progress, not a stopwatch: a stage that keeps getting closer to its
  target is never a fault, however slowly it moves (a feed override, or a firmware
  build whose clock is the host's). A stage that makes no progress for ``timeout_s``,
  that stands idle short of its target, or that moves away from it, is a fault; the
  message gives the time the motion model expected, scaled by the feed override.
"""
from __future__ import annotations

import functools
import itertools
import logging
import math
import re
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from ._serial import LineReader, close_port, open_port
from .base import DEFAULT_LIMITS, ROUND_TRIPS_KEPT, GuardedMoveResult, Limits, PathResult, Stage
from .errors import GrblError, StageAlarm, StageDisconnected, StageError, StageTimeout
from .motion import MotionModel

log = logging.getLogger("stage.grbl")

BANNER = re.compile(r"^Grbl (1\.1\w*) \['\$' for help\]$")
# GRBL prints positions with 3 decimals in mm (4 in inches): anything else is garbled
_NUM = r"-?\d+\.\d{3,4}"
_VEC = _NUM + "," + _NUM + "," + _NUM
STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")
STATUS = re.compile(r"^<(?P<state>" + "|".join(STATES) + r")(?::(?P<sub>\d))?\|(?P<kind>MPos|WPos):(?P<pos>" + _VEC
                    + r")(?P<rest>(?:\|[A-Za-z]+:[-0-9.,A-Za-z]*)*)>$")
# the fields a GRBL 1.1 report may carry after the position (interface.md, "Status Reports"):
# each must be well formed, or the report is garbled
_INT = r"\d+"
FIELDS = {"WCO": re.compile(_VEC), "Bf": re.compile(_INT + "," + _INT), "Ln": re.compile(_INT),
          "F": re.compile(r"\d+(?:\.\d+)?"), "FS": re.compile(r"\d+(?:\.\d+)?,\d+(?:\.\d+)?"),
          "Pn": re.compile(r"[XYZPDHRS]+"), "Ov": re.compile(_INT + "," + _INT + "," + _INT),
          "A": re.compile(r"[SCFM]+")}
SETTING = re.compile(r"^\$(\d+)=(-?\d+(?:\.\d+)?)$")
JOG_CANCEL = b"\x85"

# settings shown by ``describe_settings`` (GRBL 1.1 numbering)
SETTING_NAMES = {100: "X steps/mm", 101: "Y steps/mm", 102: "Z steps/mm",
                 110: "X max rate mm/min", 111: "Y max rate mm/min", 112: "Z max rate mm/min",
                 120: "X accel mm/s^2", 121: "Y accel mm/s^2", 122: "Z accel mm/s^2",
                 130: "X max travel mm", 131: "Y max travel mm", 132: "Z max travel mm",
                 20: "soft limits", 21: "hard limits", 22: "homing cycle"}


#: error codes that say a line was garbled on its way to the controller (interface.md):
#: a bad command letter or number format, which no line this driver sends has; and 9
#: (G-code lock) only for a jog line, which GRBL takes for G-code when its '$' is lost
#: and rejects while it jogs. Everything else (an unsupported command, a limit) is the
#: controller's own answer
_GARBLED_LINE_ERRORS = {1, 2}


def _misread(code: int, line: str) -> bool:
    return code in _GARBLED_LINE_ERRORS or (code == 9 and line.startswith("$J="))


def _exclusive(method):
    """A public operation: it holds the stage's operation lock while it runs, so that a
    stop() from another thread knows not to read the port under it."""
    @functools.wraps(method)
    def run(self, *args, **kwargs):
        with self._op:
            return method(self, *args, **kwargs)
    return run


@dataclass
class GrblStatus:
    """One status report, every field parsed (GRBL 1.1 interface.md, "Status Reports").

    state, substate : "Idle", "Run", "Hold" (substate 0 complete, 1 in progress), "Jog", ...
    position : [x, y, z] mm, work coordinates (MPos - WCO).
    feed_mm_min, spindle : the ``FS:`` (or ``F:``) field's values, None when absent.
    wco : the work coordinate offset, the last one reported (it comes every 10-30 reports).
    override : (feed, rapid, spindle) %, the last one reported (``Ov:``, as intermittent).
    pins : the ``Pn:`` letters (a PC build of the firmware reports every pin: "PXYZRHS").
    buffer : (planner blocks free, serial RX bytes free) from ``Bf:``, when enabled ($10).
    line : the ``Ln:`` line number, when enabled.
    accessories : the ``A:`` letters.
    """

    state: str
    substate: int | None
    position: np.ndarray
    feed_mm_min: float | None = None
    spindle: float | None = None
    wco: np.ndarray | None = None
    override: tuple[int, int, int] = (100, 100, 100)
    pins: str = ""
    buffer: tuple[int, int] | None = None
    line: int | None = None
    accessories: str = ""


def parse_status(text: str, wco=None, override=(100, 100, 100)) -> GrblStatus | None:
    """A ``<...>`` report as GrblStatus, or None when it is not one well-formed report.
    ``wco`` and ``override`` are the values in force (the fields are intermittent); a report
    in MPos is given in work coordinates, WPos = MPos - WCO."""
    m = STATUS.match(text)
    if not m:
        return None
    fields = {}
    for part in (m.group("rest") or "").split("|")[1:]:
        name, _, value = part.partition(":")
        pattern = FIELDS.get(name)
        if pattern is None or not pattern.fullmatch(value) or name in fields:
            return None     # a field GRBL does not send, malformed or twice: the line is garbled
        fields[name] = value
    wco = np.zeros(3) if wco is None else np.asarray(wco, float)
    if "WCO" in fields:
        wco = np.array([float(v) for v in fields["WCO"].split(",")])
    if "Ov" in fields:
        override = tuple(int(v) for v in fields["Ov"].split(","))
        if not all(10 <= v <= 200 for v in override):
            return None
    pos = np.array([float(v) for v in m.group("pos").split(",")])
    if m.group("kind") == "MPos":
        pos = pos - wco
    feed = spindle = None
    if "FS" in fields:
        feed, spindle = (float(v) for v in fields["FS"].split(","))
    elif "F" in fields:
        feed = float(fields["F"])
    sub = m.group("sub")
    return GrblStatus(m.group("state"), None if sub is None else int(sub), pos, feed, spindle, wco, override,
                      fields.get("Pn", ""), tuple(int(v) for v in fields["Bf"].split(",")) if "Bf" in fields else None,
                      int(fields["Ln"]) if "Ln" in fields else None, fields.get("A", ""))


class _Progress:
    """Judges a motion by its progress toward ``target``, never by a stopwatch.

    ``update(pos, now)`` raises StageTimeout when the distance to the target has not
    shrunk for ``window_s`` (the stage stopped short, or never started), and StageError
    when it has grown by more than ``away_mm`` over the closest the stage came (moving
    away). ``what`` and ``expected_s`` word the error.
    """

    def __init__(self, target, window_s: float, away_mm: float, what: str, expected_s: float, now: float):
        self.target = np.asarray(target, float)
        self.window_s, self.away_mm, self.what, self.expected_s = window_s, away_mm, what, expected_s
        self.t0 = self.t_best = now
        self.best = math.inf
        self._prev = None

    queued_mm = 0.0     # a streamed path's length sent so far (``_jog_path``)

    def extend(self, target, mm: float):
        """The path was extended by ``mm`` to a new end ``target``: the distance left grows
        by as much without the stage moving away."""
        self.target = np.asarray(target, float)
        self.best += mm
        if self._prev is not None:
            self._prev += mm

    def update(self, pos, state: str, override: int, now: float, remaining: float | None = None):
        # judged on two reports in a row: one garbled into a valid-looking position (a
        # digit changed, a sign lost) is neither progress nor a move away. ``remaining``:
        # the distance left along a path, where the straight distance is not the measure
        d_now = float(np.linalg.norm(np.asarray(pos, float) - self.target)) if remaining is None else float(remaining)
        prev, self._prev = self._prev, d_now
        if prev is None:
            return
        d, d_away = max(prev, d_now), min(prev, d_now)
        if d < self.best - 5e-4:     # half the reports' resolution (3 decimals)
            self.best, self.t_best = d, now
        elif d_away > self.best + self.away_mm:
            raise StageError(f"stage moving away from the target {self.what}: state {state}, at "
                             f"{np.round(pos, 3).tolist()}, {d:.3f} mm from the target after {self.best:.3f} mm")
        if now - self.t_best > self.window_s:
            d = d_now
            raise StageTimeout(f"stage made no progress {self.what} for {now - self.t_best:.1f} s: state {state}, at "
                               f"{np.round(pos, 3).tolist()}, {d:.3f} mm short of the target "
                               f"({now - self.t0:.1f} s since it started; the motion model expected "
                               f"{self.expected_s * 100.0 / max(override, 1):.1f} s at feed override {override} %)")


class GrblStage(Stage):
    """An XYZ stage behind a GRBL 1.1 controller.

    Parameters
    ----------
    port : str or serial-like
        pyserial URL: ``/dev/ttyUSB0``, ``socket://host:port``, ``loop://``; or an open
        serial-like object.
    baudrate : int
    limits_mm : soft limits [[x0, x1], [y0, y1], [z0, z1]], checked before sending.
    feed_mm_min : default feed for moves.
    home : "unlock" ($X) or "home" ($H), how connect() leaves an alarm.
    timeout_s : budget for one line's reply (all its retries) and for the banner, s.
    tolerance_mm : arrival tolerance on every axis.
    motion : MotionModel for arrival deadlines until the controller's settings are read.
    poll_s : status polling period while waiting for arrival, and of a guarded move's
        monitor calls, s (100 Hz: a report every 10 ms keeps half the 115200-baud line free).
    retries : re-sends of a line whose reply is lost or garbled.
    status_wait_s : how long one ``?`` may take before it is asked again, s.
    prepared_s : motion the controller has already prepared when a jog cancel arrives,
        s (GRBL 1.1: its segment buffer, six segments of 1/100 s; about 60 ms seen on the
        firmware), part of ``reach_mm``.
    lookahead_s : how much travel a guarded move keeps queued ahead of the position last
        reported, s at the move's speed, over the stopping distance v^2 / 2a (the planner
        plans to a stop at the end of what is queued); what the stage would travel blind
        if the host stopped hearing it.

    ``timeout_s`` is also the longest a motion may go without getting closer to its
    target before it is a fault.
    """

    def __init__(self, port, baudrate=115200, *, limits_mm=DEFAULT_LIMITS, feed_mm_min=600.0, home="unlock",
                 timeout_s=5.0, tolerance_mm=0.01, motion: MotionModel | None = None, poll_s=0.01, retries=3,
                 status_wait_s=0.03, prepared_s=0.06, lookahead_s=0.05):
        if home not in ("unlock", "home"):
            raise ValueError(f"home must be 'unlock' or 'home', got {home!r}")
        self.port, self.baudrate = port, int(baudrate)
        self.limits = limits_mm if isinstance(limits_mm, Limits) else Limits.from_list(limits_mm)
        self.feed_mm_min = float(feed_mm_min)
        self.home_mode = home
        self.timeout_s, self.tolerance_mm, self.poll_s = float(timeout_s), float(tolerance_mm), float(poll_s)
        self.retries, self.status_wait_s = int(retries), float(status_wait_s)
        self.prepared_s, self.lookahead_s = float(prepared_s), float(lookahead_s)
        self.motion = motion or MotionModel()
        self.settings: dict[int, float] = {}
        self.stats: Counter = Counter()      # recoveries: re-asks, re-sends, garbled lines
        self.traffic: Counter = Counter()    # every exchange: lines sent, replies, reports, real-time bytes
        self.version = None
        self.left_alarm = None      # how connect() left an alarm ("unlocked with $X", "homed with $H"), or None
        self.state = None
        self.status: GrblStatus | None = None    # the last well-formed report
        self._pos = None
        self._wco = np.zeros(3)
        self._override = (100, 100, 100)
        self._io = None
        self._ser = None
        self._awaiting = None       # the line whose reply is outstanding
        self._unanswered = 0        # lines given up on whose reply may still come
        self._t_report = 0.0        # when the last status report was made (time.monotonic)
        self._t_report_unc = 0.0    # ... known to within this, s (half its query's round trip)
        self._open_queries = deque()   # when each ``?`` not yet answered was sent
        self.round_trips_s = deque(maxlen=ROUND_TRIPS_KEPT)   # the latest status queries' round trips, s
        self._stops = 0             # stop() count: an operation in flight when it changes fails
        self._reset_sent = False    # stop() reset the controller: its banner is still to come
        self._reinit = False        # ... and it must be brought back before the next command
        self._hold_sent = False     # stop() held the motion; the reset is still to be sent
        self._op = threading.RLock()   # held by the operation in flight (stop() reads only when free)

    # -- connection ---------------------------------------------------------------
    def connect(self) -> str:
        self._ser = open_port(self.port, self.baudrate, StageDisconnected, "stage")
        self._io = LineReader(self._ser, StageError, StageDisconnected, log)
        self._io.write(b"\r\n\r\n")
        banner = self._wait_banner()
        if banner is None:
            log.info("no banner after wake-up; sending a soft reset")
            self._io.write(b"\x18")
            banner = self._wait_banner()
        if banner is None:
            self.close()
            raise StageTimeout(f"no GRBL banner from {self.port!r} at {self.baudrate} baud within "
                               f"{self.timeout_s:g} s: check [stage] port and baudrate, and that the controller is powered")
        self.version = banner
        self._ready()
        return f"Grbl {banner}"

    def _ready(self, allow_home: bool = True):
        """After a banner: confirm status, leave alarm, read the settings, set the modes.
        ``allow_home=False`` (a recovery mid-scan): an alarm that wants homing is a fault,
        since the homing cycle would sweep the probe across the sample."""
        self._io.drain()
        self._awaiting = None
        if self._status(self.timeout_s) is None:
            raise StageTimeout(f"GRBL on {self.port!r} printed its banner but answers no status query '?'")
        if self.state == "Alarm":
            if self.home_mode == "home" and not allow_home:
                raise StageAlarm(0, "after a recovery reset the controller wants homing, which would sweep the "
                                    "probe across the sample; lift the probe and home by hand")
            if self.home_mode == "home":
                self._command("$H", timeout=120.0, retries=0)
                self.left_alarm = "homed with $H"
            else:
                self._command("$X")
                self.left_alarm = "unlocked with $X"
        self.settings = self._read_settings()
        self.motion = MotionModel.from_grbl_settings(self.settings, self.motion)
        self._command("G21 G90")
        self._status(self.timeout_s)

    def _wait_banner(self):
        deadline = time.monotonic() + self.timeout_s
        while True:
            line = self._io.readline(deadline)
            if line is None:
                return None
            m = BANNER.match(line.strip())
            if m:
                return m.group(1)
            if line.strip():
                log.debug("before banner: %r", line)

    def close(self) -> None:
        close_port(self._ser)
        self._ser = None

    def _read_settings(self) -> dict[int, float]:
        """``$$``: the ``$N=value`` lines up to its ``ok``, read until every setting the
        motion model needs has come the same twice (a line garbled into another number
        must not become a setting), at most ``retries + 2`` times. A value seen once only
        is kept when nothing contradicts it; a missing one leaves the default model's."""
        need = {110, 111, 112, 120, 121, 122}
        reads: list[dict[int, float]] = []
        per_try = self.timeout_s / (self.retries + 1)
        for _ in range(self.retries + 2):
            reads.append(self._settings_once(per_try))
            agreed = {k: v for k, v in reads[-1].items() if any(r.get(k) == v for r in reads[:-1])}
            if len(reads) >= 2 and need <= set(agreed):
                break
            self.stats["settings_reread"] += 1
        settings = {}
        for k in sorted(set().union(*reads)):
            values = [r[k] for r in reads if k in r]
            twice = [v for v in values if values.count(v) >= 2]
            if twice:
                settings[k] = twice[-1]
            elif len(set(values)) == 1:
                settings[k] = values[0]
        missing = need - set(settings)
        if missing:
            log.warning("GRBL did not report settings %s consistently; using the default motion model for them",
                        sorted(missing))
        return settings

    def _settings_once(self, timeout: float) -> dict[int, float]:
        """One ``$$``: the settings that came, whatever became of the rest (garbled lines are
        skipped, a lost ``ok`` ends the read at the deadline)."""
        self._collect = {}
        try:
            self._io.write(b"$$\n")
            self.traffic["lines sent"] += 1
            deadline = time.monotonic() + timeout
            while True:
                raw = self._io.readline(deadline)
                if raw is None:
                    break
                kind = self._line(raw)
                if kind == "ok":
                    break
                if kind == "error":
                    raise GrblError(int(raw.strip()[6:]), "$$")
            return dict(self._collect)
        finally:
            self._collect = None

    _collect = None

    def describe_settings(self) -> list[str]:
        """The settings that matter for a scan, one ``$N = value (meaning)`` line each."""
        return [f"${k} = {self.settings[k]:g} ({name})" for k, name in SETTING_NAMES.items() if k in self.settings]

    # -- line handling ----------------------------------------------------------------
    def _line(self, raw: str) -> str:
        """Classify and handle one received line; returns its kind: "ok", "error", "status",
        "garbled_status", "garbled", "message", "setting" or "blank". Alarms and an
        unexpected reset raise."""
        s = raw.strip()
        if not s:
            return "blank"
        if s == "ok":
            self.traffic["ok replies"] += 1
            return "ok"
        if s.startswith("error:") and s[6:].isdigit():
            self.traffic["error replies"] += 1
            return "error"
        if s.startswith("ALARM:") and s[6:].isdigit():
            self.state = "Alarm"
            raise StageAlarm(int(s[6:]))
        if s.startswith("<") or s.endswith(">") or "Pos:" in s:
            if self._parse_status(s):
                self.traffic["status reports"] += 1
                return "status"
            self.stats["garbled_status"] += 1
            log.warning("garbled status report skipped: %r", raw)
            return "garbled_status"
        if s.startswith("[") and s.endswith("]"):
            log.info("GRBL message: %s", s)
            return "message"
        m = SETTING.match(s)
        if m:
            if self._collect is not None:
                self._collect[int(m.group(1))] = float(m.group(2))
            return "setting"
        if BANNER.match(s):
            if self._reset_sent:     # the banner of stop()'s own reset
                self._reset_sent = False
                self._reinit = True
                return "blank"
            self.state = "Alarm"
            raise StageError("GRBL reset unexpectedly (banner mid-session); position may be lost, re-home")
        self.stats["garbled_line"] += 1
        log.warning("garbled line from GRBL: %r", raw)
        return "garbled"

    def _parse_status(self, s: str) -> bool:
        st = parse_status(s, self._wco, self._override)
        if st is None:
            return False
        self._wco, self._override = st.wco, st.override
        self.status, self.state, self._pos = st, st.state, st.position
        return True

    @property
    def feed_override(self) -> int:
        """The feed override in force, % (``Ov:``; 100 until the controller reports one)."""
        return int(self._override[0])

    def _command(self, line: str, timeout: float | None = None, retries: int | None = None) -> None:
        """Send one line and wait for its ``ok``; ``error:N`` raises GrblError. A reply that
        is lost or garbled gets the line re-sent, ``retries`` times within ``timeout``.

        Replies are accounted per line: GRBL answers every line, in order. A line given up
        on (no reply in its time) may still be answered late, and that answer must not be
        taken for the next line's: before the next line goes, the late answers are waited
        for a little (``status_wait_s``, the time a reply already under way needs) and
        taken as strays; one that never comes was lost."""
        self._require()
        total = self.timeout_s if timeout is None else float(timeout)
        retries = self.retries if retries is None else retries
        per_try = total / (retries + 1)
        gen = self._stops
        self._take_late_replies()
        misread = False
        for attempt in range(retries + 1):
            self._io.write(line.encode("ascii") + b"\n")
            self.traffic["lines sent"] += 1
            self._awaiting = line
            try:
                outcome = self._await_reply(time.monotonic() + per_try)
            except GrblError as exc:
                # an error that says the line arrived other than it was sent (a byte lost
                # on the way: '$J=...' without its '$' is G-code, locked out while jogging,
                # error:9): every line here is idempotent, so once more; the same answer
                # twice is the controller's own
                if misread or not _misread(exc.code, line) or attempt >= retries:
                    raise
                misread = True
                self.stats["resent_after_error"] += 1
                log.warning("%s: the line may have arrived garbled; sending it again", exc)
                outcome = "garbled"
            finally:
                self._awaiting = None
            self._check_stops(gen, line)   # never re-send a line across a stop
            if outcome == "ok":
                return
            if outcome is None:
                self._unanswered += 1
            if attempt < retries:
                self.stats["resent"] += 1
                log.warning("%s reply to %r; sending it again", "no" if outcome is None else "a garbled", line)
        raise StageTimeout(f"no reply from GRBL to {line!r} within {total:g} s ({retries + 1} attempts)")

    def _take_late_replies(self):
        """Take the late answers of lines given up on as strays (see ``_command``)."""
        deadline = time.monotonic() + self.status_wait_s
        while self._unanswered > 0:
            raw = self._io.readline(deadline)
            if raw is None:
                break
            if self._line(raw) in ("ok", "error"):
                self._unanswered -= 1
                self.stats["late_reply_taken"] += 1
                log.info("late reply %r taken for a line given up on", raw)
        self._unanswered = 0

    def _await_reply(self, deadline: float):
        """"ok", "garbled" (a reply that might have been either), or None at the deadline."""
        while True:
            raw = self._io.readline(deadline)
            if raw is None:
                return None
            kind = self._line(raw)
            if kind == "ok":
                return "ok"
            if kind == "error":
                raise GrblError(int(raw.strip()[6:]), self._awaiting or "?")
            if kind == "garbled":
                return "garbled"

    def _status(self, timeout: float):
        """Send ``?`` until a well-formed report comes (re-asking after ``status_wait_s`` or
        a garbled report); returns the state, or None after ``timeout``. Replies to lines
        that arrive meanwhile are strays (their line was given up on) and are skipped."""
        self._require()
        deadline = time.monotonic() + timeout
        first = True
        while True:
            now = time.monotonic()
            if now >= deadline:
                return None
            self._io.write(b"?")
            self.traffic["status queries"] += 1
            self._asked(now, first)
            first = False
            ask_deadline = min(deadline, now + self.status_wait_s)
            while True:
                raw = self._io.readline(ask_deadline)
                if raw is None:
                    self.stats["status_reasked"] += 1
                    break
                kind = self._line(raw)
                if kind == "status":
                    # the report was made between the question and its arrival; reports
                    # already queued behind it (a line held up, then a burst) are newer
                    self._answered(time.monotonic())
                    self._catch_up()
                    return self.state
                if kind == "garbled_status":
                    self._answered(time.monotonic(), stamp=False)    # a query answered, garbled
                    self.stats["status_reasked"] += 1
                    break
                if kind in ("ok", "error", "garbled"):
                    if kind != "garbled" and self._unanswered > 0:   # the late answer of a line given up on
                        self._unanswered -= 1
                        self.stats["late_reply_taken"] += 1
                    log.debug("stray reply while polling status: %r", raw)

    def _asked(self, now: float, first: bool):
        """A ``?`` went at ``now``. Queries not yet answered are kept in order: GRBL answers
        them in order, so a report answers the oldest. At the first query of a status
        poll, the older ones still open whose answer has not come within three typical
        round trips are taken as lost (a report dropped on the line): kept, they would
        make every later report look late. Should such an answer come after all, it
        arrives in a burst with the next, and the burst's last report is the one used."""
        q = self._open_queries
        if first and q:
            # the last 64 round trips are typical enough, and cheap at every poll
            recent = list(itertools.islice(reversed(self.round_trips_s), 64))
            typical = float(np.median(recent)) if recent else self.status_wait_s
            while q and now - q[0] > min(self.status_wait_s, 3.0 * typical):
                q.popleft()
        q.append(now)

    def _answered(self, t_back: float, stamp: bool = True):
        """A report (or a garbled one) arrived at ``t_back``: it answers the oldest open
        query, so it was made between that query's sending and now. Its time is the middle
        of that span, uncertain by half of it: a report that came late behind a line held
        up, while the query was asked again, is not taken for a fresh answer."""
        asked = self._open_queries.popleft() if self._open_queries else t_back
        if not stamp:     # garbled: the position it carried is not known, nor is its time
            return
        self._t_report = 0.5 * (asked + t_back)
        self._t_report_unc = 0.5 * (t_back - asked)
        self.round_trips_s.append(t_back - asked)

    def _catch_up(self):
        """Handle every line that has already arrived, without waiting: after a late
        report, the ones behind it are fresher, and the last one is the state now."""
        while (raw := self._io.ready_line()) is not None:
            kind = self._line(raw)
            if kind in ("status", "garbled_status"):
                self._answered(time.monotonic(), stamp=kind == "status")
            if kind == "status":
                self.stats["status_caught_up"] += 1

    def _require(self):
        if self._io is None or self._ser is None:
            raise StageDisconnected("stage is not connected (call connect() or use 'with stage:')")

    def _begin(self) -> int:
        """Start of a public operation: connected, and re-initialised after a stop().
        Returns the stop count, which the operation's waits check."""
        self._require()
        self._reset_after_hold()     # a stop() from another thread left its reset to us
        if self._reset_sent:
            self._reset_sent = False
            if self._wait_banner() is None:
                raise StageTimeout(f"GRBL printed no banner within {self.timeout_s:g} s after the stop's reset")
            self._reinit = True
        if self._reinit:
            self._reinit = False
            log.warning("re-initialising GRBL after the stop")
            self._ready()
        return self._stops

    def _check_stops(self, gen: int, cmd: str):
        if self._stops != gen:
            raise StageError(f"the stage was stopped (feed hold and reset) during {cmd!r}")

    # -- motion -----------------------------------------------------------------------
    @_exclusive
    def home(self) -> None:
        self._begin()
        self._command("$H", timeout=120.0, retries=0)
        self._status(self.timeout_s)

    def _target(self, x, y, z):
        self.limits.check(x, y, z)
        start = self.position()
        target = start.copy()
        words = []
        for i, (axis, v) in enumerate((("X", x), ("Y", y), ("Z", z))):
            if v is not None:
                target[i] = float(v)
                words.append(f"{axis}{float(v):.3f}")
        return start, target, " ".join(words)

    def _at(self, target) -> bool:
        return bool(np.all(np.abs(self._pos - target) <= self.tolerance_mm))

    def _progress(self, target, what: str, expected_s: float) -> _Progress:
        # moving away: more than a report's jitter and the arrival tolerance past the closest
        return _Progress(target, self.timeout_s, max(0.05, 5 * self.tolerance_mm), what, expected_s,
                         time.monotonic())

    @_exclusive
    def move_to(self, x=None, y=None, z=None, feed=None) -> np.ndarray:
        feed = float(feed or self.feed_mm_min)
        start, target, words = self._target(x, y, z)
        if not words or self._at(target):
            return start
        self._move(f"G1 {words} F{feed:.0f}", start, target, feed)
        return self._pos.copy()

    def _move(self, cmd, start, target, feed):
        """Send a move line and wait until it has arrived; a move that leaves the stage idle
        elsewhere (never executed) is sent once more."""
        gen = self._stops
        for attempt in range(3):
            self._command(cmd)
            if self._wait_arrival(target, cmd, gen, self.motion.move_time(start, target, feed)):
                return
            if attempt == 0:
                self.stats["move_resent"] += 1
                log.warning("stage idle at %s, not at the target of %r: sending it again",
                            np.round(self._pos, 3).tolist(), cmd)
            elif attempt == 1:   # accepted twice and never run: the controller is stuck (see _jog_path)
                self._recover_by_reset(f"after {cmd!r}")
        raise StageError(f"stage not at target after {cmd!r}, sent again and again after a soft reset: state "
                         f"{self.state}, at {np.round(self._pos, 3).tolist()}, target {np.round(target, 3).tolist()}")

    def _wait_arrival(self, target, cmd, gen, expected_s: float) -> bool:
        """Poll until two reports in a row say Idle at ``target`` (True); False when the
        stage stays idle away from it (the move was never executed). A stage still getting
        closer is waited for however long it takes (``_Progress``)."""
        agree, seen = 0, None
        idle_since = None
        progress = self._progress(target, f"after {cmd!r}", expected_s)
        while True:
            t_loop = time.monotonic()
            if self._status(self.timeout_s) is None:
                self._check_stops(gen, cmd)
                raise StageTimeout(f"no status report from GRBL while waiting for {cmd!r}")
            self._check_stops(gen, cmd)
            if self.state == "Alarm":
                raise StageAlarm(0, f"controller in alarm after {cmd!r}")
            idle = self.state == "Idle"
            if idle and self._at(target):
                agree = agree + 1 if agree and np.array_equal(self._pos, seen) else 1
                seen = self._pos.copy()
                if agree >= 2:   # two reports to the digit: a garbled one cannot be the answer
                    return True
                continue   # confirm at once
            agree = 0
            now = time.monotonic()
            # a move is planned within ms of its 'ok' and the state leaves Idle at once:
            # idle away from the target for several polls means it was lost (or refused in a
            # garbled reply). Held ('Hold') is not idle: someone paused the machine.
            idle_since = (idle_since or now) if idle else None
            if idle_since is not None and now - idle_since > max(0.25, 25 * self.poll_s):
                return False
            if not idle:
                progress.update(self._pos, self.state, self.feed_override, now)
            time.sleep(max(0.0, self.poll_s - (time.monotonic() - t_loop)))

    def reach_mm(self, x=None, y=None, z=None, feed=None) -> float:
        """How far past the position a guarded move's monitor was given the stage comes to
        rest once the monitor returns True, mm: the travel while the monitor reads (one
        poll period), the segments the controller has prepared (``prepared_s``, which a
        jog cancel still runs), and the deceleration v^2 / 2a. Jogs run at their own feed
        whatever the feed override (GRBL 1.1 exempts them)."""
        start = self._pos if self._pos is not None else np.zeros(3)   # no query: the last report
        return self._reach_from(start, x, y, z, feed, self.poll_s + self.prepared_s)

    @_exclusive
    def guarded_move(self, x=None, y=None, z=None, feed=None, *, monitor) -> GuardedMoveResult:
        """Jogs toward the target in short segments, calling ``monitor(position)`` on every
        status report; when it returns True the jogs are cancelled (0x85) and the driver
        waits until the stage is still (the prepared segments run, then it decelerates).

        The segments are ``poll_s``-independent: each about 20 ms of travel (GRBL's
        jogging.md advises 10-60 ms per jog), sent so that no more than ``lookahead_s``
        of travel plus the stopping distance is ever queued ahead of the position last
        reported: a host that stops hearing the load cells finds the stage stopped within
        that distance, and the planner, which plans to a stop at the end of its queue,
        still runs at the programmed feed.
        """
        feed = float(feed or self.feed_mm_min)
        start, target, words = self._target(x, y, z)
        if not words or self._at(target):
            return GuardedMoveResult(start, bool(monitor(start.copy())))
        d = float(np.linalg.norm(target - start))
        v, a = self.motion.cruise(start, target, feed)
        seg = max(0.02 * v, 0.005)
        n = max(1, round(d / seg))    # no sliver of a last segment
        points = start + (target - start) * (np.arange(1, n + 1) / n)[:, None]

        def call(t_rep, pos, vel, call_s):
            # the monitor reads the load cells after this report: give it the position
            # predicted for the middle of that reading (at 2.5 mm/s a 10 ms lag is 0.025 mm)
            return monitor(pos + vel * (time.monotonic() - t_rep + 0.5 * call_s) if self.state != "Idle" else pos)

        stopped, _ = self._jog_path(start, [(points, feed)], call, lambda pos: monitor(pos),
                                    ahead_mm=max(v * self.lookahead_s + v * v / (2.0 * a), 2.0 * d / n),
                                    what=f"jogging to {np.round(target, 3).tolist()}",
                                    expected_s=self.motion.move_time(start, target, feed),
                                    axes=[i for i, c in enumerate((x, y, z)) if c is not None])
        return GuardedMoveResult(self._pos.copy(), stopped)

    @_exclusive
    def follow_path(self, batches, *, monitor, ahead_s: float = 0.25) -> PathResult:
        """Stream a path and report every status report to ``monitor(t_s, position)``.

        ``batches`` is an iterable of ``(points (k, 3) mm, feed_mm_min (k,) or scalar)``:
        each point is the end of one straight segment, run at its feed. The driver pulls
        batches lazily, so a caller may plan the rest of the path from what the stage has
        done so far. The segments go as jogs (``$J=``), each answered ``ok`` before the
        next (GRBL's send-response streaming, which keeps the RX buffer from overflowing),
        and are kept ``ahead_s`` of travel plus the stopping distance ahead of the position
        last reported, so the planner never starves (it plans to a stop at the end of its
        queue) and a host that stops hearing the controller leaves the stage stopped on the
        planned path. Jogs run at their own feed whatever the feed override (GRBL 1.1).

        ``monitor(t_s, position, uncertainty_s)`` gets each report's time
        (``time.monotonic()``, s: the middle of its query's round trip, when the controller
        made it), the stage position, and how uncertain that time is (half the round trip;
        a report that came late, behind a line held up, has the re-ask wait); True
        cancels the path (0x85) and the driver waits until the stage is still, reporting
        the positions of the run-on too (their answers no longer matter). Returns where the
        stage came to rest, whether the monitor stopped it, and the track of reports.
        """
        start = self.position()
        track_t, track_p = [], []

        def call(t_rep, pos, vel, call_s):
            track_t.append(t_rep)
            track_p.append(pos.copy())
            return monitor(t_rep, pos.copy(), self._t_report_unc)

        def after(pos):
            track_t.append(self._t_report)
            track_p.append(pos.copy())
            monitor(self._t_report, pos.copy(), self._t_report_unc)

        def checked():
            for points, feed in batches:
                points = np.asarray(points, float).reshape(-1, 3)
                for p in points:
                    self.limits.check(*p)
                yield points, feed

        stopped, end = self._jog_path(start, checked(), call, after, ahead_s=float(ahead_s),
                                      what="following a streamed path", expected_s=0.0,
                                      reply_wait_s=self.status_wait_s)
        return PathResult(self._pos.copy(), stopped, np.array(track_t), np.array(track_p).reshape(-1, 3), end)

    def _jog_path(self, start, batches, call, after, *, what: str, expected_s: float, ahead_mm: float | None = None,
                  ahead_s: float | None = None, axes=(0, 1, 2), reply_wait_s: float | None = None):
        """The jog engine of ``guarded_move`` and ``follow_path``.

        ``batches`` yields ``(points (k, 3), feed)``; each point is sent as one absolute jog
        once the queue (path length sent, less the progress last reported) is shorter than
        ``ahead_mm``, or (``ahead_s``) once the queue's travel time at its feeds is shorter
        than ``ahead_s`` plus the time to stop from the feed of its last jog. ``call(t_report, position, velocity, call_s)`` is given every report
        while moving; True cancels the jogs. ``after(position)`` is given the reports of the
        run-on after a cancel. ``axes``: the axes each jog names (a guarded move names
        those it moves). ``reply_wait_s``: how long a jog's ``ok`` is waited for before the
        jog is sent again (None: the timeout shared among the retries); a streamed path
        waits no longer for an ``ok`` than for a status report (``status_wait_s``), so a
        lost one neither starves the planner nor leaves the readings a gap (a jog sent
        twice is a second, empty block to the same place, which GRBL's planner drops; the
        late ``ok`` of the first is taken as a stray). Returns (stopped, the path's last
        point).

        Progress is measured along the path (the projection of the reported position on
        the segments near the last one it was on), so a path that oscillates in Z while it
        advances is judged by how far along it the stage has come, never by a stopwatch."""
        gen = self._stops
        pts = [np.asarray(start, float)]
        cum = [0.0]              # path length at each point sent
        cum_t = [0.0]            # travel time at the jogs' feeds to each point sent, s
        a_min = float(np.min(self.motion.accel_mm_s2))

        def queue_short(done: float) -> bool:
            if ahead_mm is not None:
                return cum[-1] - done < ahead_mm
            t_done = float(np.interp(done, cum, cum_t))
            v_end = feeds_sent[-1] / 60.0 if feeds_sent else 0.0
            return cum_t[-1] - t_done < ahead_s + v_end / (2.0 * a_min)

        feeds_sent: list[float] = []
        source = iter(batches)
        exhausted = False
        k_on = 0                 # the segment the stage was last seen on
        pending: list = []

        def along(pos) -> tuple[float, float]:
            """(path length up to the point nearest ``pos``, the distance off the path)"""
            nonlocal k_on
            best, best_s = math.inf, cum[k_on]
            for i in range(k_on, min(len(pts) - 1, k_on + 64)):
                p0, p1 = pts[i], pts[i + 1]
                seg = p1 - p0
                ll = float(seg @ seg)
                t = 0.0 if ll == 0 else min(1.0, max(0.0, float((pos - p0) @ seg) / ll))
                dist = float(np.linalg.norm(p0 + t * seg - pos))
                if dist < best - 1e-12:
                    best, best_s, k_best = dist, cum[i] + t * math.sqrt(ll), i
            if not math.isfinite(best):     # nothing queued yet
                return 0.0, float(np.linalg.norm(pos - pts[0]))
            k_on = k_best
            return best_s, best

        def jog(p, f):
            return "$J=G90 G21 " + " ".join(f"{'XYZ'[i]}{p[i]:.3f}" for i in axes) + f" F{f:.0f}"

        last_cmd = None
        agree, seen, last, call_s, idle_since = 0, None, None, 0.0, None
        progress = None
        resent, resent_from = 0, 0.0     # resends of the last jog since the stage last moved on
        reset_done = False
        while True:
            t_loop = time.monotonic()
            done = along(self._pos)[0]
            while queue_short(done) and not (exhausted and not pending):
                if not pending:
                    try:
                        points, feed = next(source)
                    except StopIteration:
                        exhausted = True
                        break
                    fs = np.broadcast_to(np.asarray(feed, float), (len(points),))
                    pending = [(p, f) for p, f in zip(points, fs)]
                    continue
                p, f = pending.pop(0)
                if not (math.isfinite(f) and f > 0):
                    raise ValueError(f"a streamed segment's feed must be a positive number of mm/min, got {f!r}")
                pts.append(np.asarray(p, float))
                cum.append(cum[-1] + float(np.linalg.norm(pts[-1] - pts[-2])))
                cum_t.append(cum_t[-1] + (cum[-1] - cum[-2]) / (f / 60.0))
                feeds_sent.append(float(f))
                last_cmd = jog(pts[-1], f)
                if reply_wait_s is None:
                    self._command(last_cmd)
                else:
                    self._command(last_cmd, retries=max(self.retries, math.ceil(self.timeout_s / reply_wait_s) - 1))
            end = pts[-1]
            if progress is None:
                progress = self._progress(end, what, expected_s)
            elif cum[-1] > progress.queued_mm:   # the path grew: the distance left with it
                progress.extend(end, cum[-1] - progress.queued_mm)
            progress.queued_mm = cum[-1]
            if self._status(self.timeout_s) is None:
                self._check_stops(gen, last_cmd)
                raise StageTimeout(f"no status report from GRBL while {what}")
            self._check_stops(gen, last_cmd)
            if self.state == "Alarm":
                raise StageAlarm(0, f"controller in alarm while {what}")
            t_rep = self._t_report
            vel = (self._pos - last[1]) / (t_rep - last[0]) if last is not None and t_rep > last[0] else 0.0
            last = (t_rep, self._pos.copy())
            t0 = time.monotonic()
            stop = call(t_rep, self._pos.copy(), vel, call_s)
            call_s = time.monotonic() - t0
            if stop:
                self._io.write(JOG_CANCEL)
                self.traffic["jog cancels"] += 1
                self._wait_still(last_cmd, gen, after)
                return True, end
            idle = self.state == "Idle"
            if idle and exhausted and not pending and self._at(end):
                agree = agree + 1 if agree and np.array_equal(self._pos, seen) else 1
                seen = self._pos.copy()
                if agree >= 2:
                    return False, end
                continue
            agree = 0
            now = time.monotonic()
            # off the path counts as left to go: a stage behind the start, or beside the
            # path, is moving away, not progressing
            s_on, off = along(self._pos)
            remaining = cum[-1] - s_on + off
            # idle short of the end of the queue: the last jogs were lost (a line garbled
            # into another accepted one): the last one again, absolute, takes the stage there.
            # Re-sent twice and still idle where it was: the controller accepts jogs but does
            # not move (steppers disabled, a firmware fault), which no resend mends
            idle_since = (idle_since or now) if idle and remaining > self.tolerance_mm else None
            if s_on > resent_from + self.tolerance_mm:
                resent, resent_from = 0, s_on
            if idle_since is not None and now - idle_since > max(0.25, 25 * self.poll_s):
                if resent >= 2 and not reset_done:
                    # a soft reset while idle keeps the position and clears whatever state
                    # the controller is stuck in; then the rest of the path again
                    reset_done = True
                    self._recover_by_reset(what)
                    for i in range(k_on + 1, len(pts)):
                        self._command(jog(pts[i], feeds_sent[i - 1]))
                    resent, resent_from, idle_since = 0, s_on, None
                    continue
                if resent >= 2:
                    raise StageError(f"stage idle at {np.round(self._pos, 3).tolist()}, {remaining:.3f} mm short, "
                                     f"while {what}: the controller accepted {last_cmd!r} twice more, and again "
                                     "after a soft reset, and did not move (its steppers disabled or its firmware "
                                     "stuck); check the controller")
                resent += 1
                resent_from = s_on
                self.stats["move_resent"] += 1
                log.warning("stage idle at %s while %s: sending %r again", np.round(self._pos, 3).tolist(), what,
                            last_cmd)
                self._command(last_cmd)
                idle_since = None
            if not idle:
                progress.update(self._pos, self.state, self.feed_override, now, remaining=remaining)
            time.sleep(max(0.0, self.poll_s - (time.monotonic() - t_loop)))

    def _recover_by_reset(self, what: str):
        """The controller stands idle short of its target and ignores the motion sent
        again. GRBL 1.1 is known to do this after a jog cancel (gnea/grbl issues 195 and
        837: Idle, status reports as usual, every line answered ``ok``, no motor driven
        until a soft reset), and its PC build did it here at 50 % feed override. A soft
        reset (0x18) while idle keeps the position and clears the planner and the segment
        buffer; then the same initialisation as after connecting (never a homing cycle:
        the probe may be over the sample), and the feed override restored, since GRBL
        resets it to 100 % with the system."""
        ov = self.feed_override
        self.stats["reset_recovery"] += 1
        log.warning("stage stuck idle at %s while %s: soft reset to recover", np.round(self._pos, 3).tolist(), what)
        self._io.write(b"\x18")
        if self._wait_banner() is None:
            raise StageTimeout(f"GRBL printed no banner within {self.timeout_s:g} s after a recovery reset")
        self._ready(allow_home=False)
        if ov != 100:
            self._restore_override(ov)

    def _restore_override(self, percent: int):
        """Bring the feed override back to ``percent`` with the real-time commands (0x90,
        then +/-10 and +/-1 steps, one at a time: the firmware keeps a flag per command,
        not a count), and wait for a report that shows it."""
        steps = [b"\x90"] + [b"\x91" if percent > 100 else b"\x92"] * (abs(percent - 100) // 10) \
            + [b"\x93" if percent > 100 else b"\x94"] * (abs(percent - 100) % 10)
        for b in steps:
            self._io.write(b)
            self.traffic["override commands"] += 1
            time.sleep(0.02)
        self._override = (0, 0, 0)     # unknown until a report carries Ov: (intermittent)
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            self._status(self.timeout_s)
            if self.feed_override == percent:
                return
            time.sleep(self.poll_s)
        log.warning("the feed override was not seen back at %d %% after the recovery reset", percent)

    def _wait_still(self, cmd, gen, monitor=None):
        """After a jog cancel: two reports in a row Idle at the same place. The cancel runs
        the prepared segments and decelerates first; a stage whose position stops
        changing while it is not Idle, for ``timeout_s``, is a fault. ``monitor`` is
        given every report of the stage still moving (a ramp's readings go on to where it
        rests); what it answers no longer matters."""
        last, t_moved, pos_moved = None, time.monotonic(), None
        while True:
            got = self._status(self.timeout_s)
            self._check_stops(gen, cmd)
            if got is None:
                raise StageTimeout(f"no status report from GRBL after cancelling {cmd!r}")
            if self.state == "Alarm":
                raise StageAlarm(0, f"controller in alarm after cancelling {cmd!r}")
            now = time.monotonic()
            if pos_moved is None or not np.array_equal(self._pos, pos_moved):
                pos_moved, t_moved = self._pos.copy(), now
                if monitor is not None and self.state != "Idle":
                    monitor(self._pos.copy())
            if self.state == "Idle":
                if last is not None and np.array_equal(self._pos, last):
                    return
                last = self._pos.copy()
                continue
            last = None
            if now - t_moved > self.timeout_s:
                raise StageTimeout(f"stage did not come to rest after cancelling {cmd!r}: state {self.state} at "
                                   f"{np.round(self._pos, 3).tolist()} for {now - t_moved:.1f} s")
            time.sleep(self.poll_s)

    def dwell(self, seconds: float) -> None:
        time.sleep(max(0.0, float(seconds)))

    @_exclusive
    def position(self) -> np.ndarray:
        """Where the stage is: two status reports in a row that agree (a report garbled into
        a valid-looking one, "18.000" read as "1.000", must not become a move's start)."""
        self._begin()
        deadline = time.monotonic() + self.timeout_s
        last = None
        while time.monotonic() < deadline:
            if self._status(max(0.0, deadline - time.monotonic())) is None:
                break
            if self.state in ("Run", "Jog", "Home") or (last is not None and np.array_equal(self._pos, last)):
                return self._pos.copy()   # still, and confirmed; or moving (no one place to confirm)
            last = self._pos.copy()
        raise StageTimeout(f"no two agreeing status reports from GRBL within {self.timeout_s:g} s")

    def stop(self) -> None:
        """Jog cancel (0x85) and feed hold (``!``) at once; then, once the hold is complete
        (``Hold:0``, or Idle: the axes have decelerated, whatever the feed override or the
        controller's clock), a soft reset (0x18), which then keeps the position and
        flushes what was queued. Called while another thread is inside an operation on
        this stage (which then fails), it only sends the cancel and the hold, never
        reading the port under that thread: the reset waits for the next operation.
        Never raises; the next command re-initialises the controller."""
        if self._io is None:
            return
        self._stops += 1
        try:
            self._io.write(JOG_CANCEL + b"!")
            self.traffic["feed holds"] += 1
            self._hold_sent = True
            if self._op.acquire(blocking=False):
                try:
                    self._reset_after_hold()
                finally:
                    self._op.release()
        except StageError as exc:
            log.warning("stop could not reach the controller: %s", exc)

    def _reset_after_hold(self):
        if self._hold_sent:
            self._hold_sent = False
            self._await_hold()
            self._io.write(b"\x18")
            self._reset_sent = True

    def _await_hold(self):
        """After a feed hold: wait until a report says it is complete (Hold:0 or Idle), or
        the position has not changed for ``timeout_s``."""
        still_since, last = time.monotonic(), None
        while time.monotonic() - still_since < self.timeout_s:
            if self._status(min(self.timeout_s, 1.0)) is None:
                continue
            if self.state in ("Idle", "Alarm", "Door", "Sleep") or (self.state == "Hold" and self.status.substate == 0):
                return
            if last is None or not np.array_equal(self._pos, last):
                last, still_since = self._pos.copy(), time.monotonic()
            time.sleep(self.poll_s)
        log.warning("the feed hold did not complete within %g s of the last motion; resetting", self.timeout_s)

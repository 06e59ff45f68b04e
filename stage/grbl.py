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
"""
from __future__ import annotations

import logging
import re
import time
from collections import Counter

import numpy as np

from ._serial import LineReader, close_port, open_port
from .base import DEFAULT_LIMITS, GuardedMoveResult, Limits, Stage
from .errors import GrblError, StageAlarm, StageDisconnected, StageError, StageTimeout
from .motion import MotionModel

log = logging.getLogger("stage.grbl")

BANNER = re.compile(r"^Grbl (1\.1\w*) \['\$' for help\]$")
# GRBL prints positions with 3 decimals in mm (4 in inches): anything else is garbled
_NUM = r"-?\d+\.\d{3,4}"
_VEC = _NUM + "," + _NUM + "," + _NUM
STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")
STATUS = re.compile(r"^<(?P<state>" + "|".join(STATES) + r")(?::\d)?\|(?P<kind>MPos|WPos):(?P<pos>" + _VEC
                    + r")(?P<rest>(?:\|[A-Za-z]+:[-0-9.,A-Za-z]*)*)>$")
WCO = re.compile(r"\|WCO:(" + _VEC + r")(?:\||$)")
SETTING = re.compile(r"^\$(\d+)=(-?\d+(?:\.\d+)?)$")
JOG_CANCEL = b"\x85"

# settings shown by ``describe_settings`` (GRBL 1.1 numbering)
SETTING_NAMES = {100: "X steps/mm", 101: "Y steps/mm", 102: "Z steps/mm",
                 110: "X max rate mm/min", 111: "Y max rate mm/min", 112: "Z max rate mm/min",
                 120: "X accel mm/s^2", 121: "Y accel mm/s^2", 122: "Z accel mm/s^2",
                 130: "X max travel mm", 131: "Y max travel mm", 132: "Z max travel mm",
                 20: "soft limits", 21: "hard limits", 22: "homing cycle"}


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
    """

    def __init__(self, port, baudrate=115200, *, limits_mm=DEFAULT_LIMITS, feed_mm_min=600.0, home="unlock",
                 timeout_s=5.0, tolerance_mm=0.01, motion: MotionModel | None = None, poll_s=0.01, retries=3,
                 status_wait_s=0.03):
        if home not in ("unlock", "home"):
            raise ValueError(f"home must be 'unlock' or 'home', got {home!r}")
        self.port, self.baudrate = port, int(baudrate)
        self.limits = limits_mm if isinstance(limits_mm, Limits) else Limits.from_list(limits_mm)
        self.feed_mm_min = float(feed_mm_min)
        self.home_mode = home
        self.timeout_s, self.tolerance_mm, self.poll_s = float(timeout_s), float(tolerance_mm), float(poll_s)
        self.retries, self.status_wait_s = int(retries), float(status_wait_s)
        self.motion = motion or MotionModel()
        self.settings: dict[int, float] = {}
        self.stats: Counter = Counter()
        self.version = None
        self.left_alarm = None      # how connect() left an alarm ("unlocked with $X", "homed with $H"), or None
        self.state = None
        self._pos = None
        self._wco = np.zeros(3)
        self._io = None
        self._ser = None
        self._awaiting = None       # the line whose reply is outstanding
        self._t_report = 0.0        # when the last status report was made (time.monotonic)
        self._stops = 0             # stop() count: an operation in flight when it changes fails
        self._reset_sent = False    # stop() reset the controller: its banner is still to come
        self._reinit = False        # ... and it must be brought back before the next command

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

    def _ready(self):
        """After a banner: confirm status, leave alarm, read the settings, set the modes."""
        self._io.drain()
        self._awaiting = None
        if self._status(self.timeout_s) is None:
            raise StageTimeout(f"GRBL on {self.port!r} printed its banner but answers no status query '?'")
        if self.state == "Alarm":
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
            return "ok"
        if s.startswith("error:") and s[6:].isdigit():
            return "error"
        if s.startswith("ALARM:") and s[6:].isdigit():
            self.state = "Alarm"
            raise StageAlarm(int(s[6:]))
        if s.startswith("<") or s.endswith(">") or "Pos:" in s:
            if self._parse_status(s):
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
        m = STATUS.match(s)
        if not m:
            return False
        pos = np.array([float(v) for v in m.group("pos").split(",")])
        w = WCO.search(m.group("rest") or "")
        if w:
            self._wco = np.array([float(v) for v in w.group(1).split(",")])
        # positions are kept in work coordinates, the frame G-code targets are in
        # (G90): WPos = MPos - WCO; GRBL sends WCO every few reports, and it is 0 until set
        if m.group("kind") == "MPos":
            pos = pos - self._wco
        self.state = m.group("state")
        self._pos = pos
        return True

    def _command(self, line: str, timeout: float | None = None, retries: int | None = None) -> None:
        """Send one line and wait for its ``ok``; ``error:N`` raises GrblError. A reply that
        is lost or garbled gets the line re-sent, ``retries`` times within ``timeout``."""
        self._require()
        total = self.timeout_s if timeout is None else float(timeout)
        retries = self.retries if retries is None else retries
        per_try = total / (retries + 1)
        gen = self._stops
        for attempt in range(retries + 1):
            self._io.write(line.encode("ascii") + b"\n")
            self._awaiting = line
            outcome = self._await_reply(time.monotonic() + per_try)
            self._awaiting = None
            self._check_stops(gen, line)   # never re-send a line across a stop
            if outcome == "ok":
                return
            if attempt < retries:
                self.stats["resent"] += 1
                log.warning("%s reply to %r; sending it again", "no" if outcome is None else "a garbled", line)
        raise StageTimeout(f"no reply from GRBL to {line!r} within {total:g} s ({retries + 1} attempts)")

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
        while True:
            now = time.monotonic()
            if now >= deadline:
                return None
            self._io.write(b"?")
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
                    self._t_report = 0.5 * (now + time.monotonic())
                    self._catch_up()
                    return self.state
                if kind == "garbled_status":
                    self.stats["status_reasked"] += 1
                    break
                if kind in ("ok", "error", "garbled"):
                    log.debug("stray reply while polling status: %r", raw)

    def _catch_up(self):
        """Handle every line that has already arrived, without waiting: after a late
        report, the ones behind it are fresher, and the last one is the state now."""
        while (raw := self._io.ready_line()) is not None:
            if self._line(raw) == "status":
                self._t_report = time.monotonic()
                self.stats["status_caught_up"] += 1

    def _require(self):
        if self._io is None or self._ser is None:
            raise StageDisconnected("stage is not connected (call connect() or use 'with stage:')")

    def _begin(self) -> int:
        """Start of a public operation: connected, and re-initialised after a stop().
        Returns the stop count, which the operation's waits check."""
        self._require()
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

    def _deadline(self, start, target, feed) -> float:
        return time.monotonic() + 2.0 * self.motion.move_time(start, target, feed) + self.timeout_s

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
        for attempt in range(2):
            self._command(cmd)
            if self._wait_arrival(target, self._deadline(start, target, feed), cmd, gen):
                return
            if attempt == 0:
                self.stats["move_resent"] += 1
                log.warning("stage idle at %s, not at the target of %r: sending it again",
                            np.round(self._pos, 3).tolist(), cmd)
        raise StageError(f"stage not at target after {cmd!r}: state {self.state}, at "
                         f"{np.round(self._pos, 3).tolist()}, target {np.round(target, 3).tolist()}")

    def _wait_arrival(self, target, deadline, cmd, gen) -> bool:
        """Poll until two reports in a row say Idle at ``target`` (True); False when the
        stage stays idle away from it (the move was never executed)."""
        agree, seen = 0, None
        idle_since = None
        while True:
            t_loop = time.monotonic()
            got = self._status(min(self.timeout_s, max(0.0, deadline - time.monotonic()) + self.status_wait_s))
            self._check_stops(gen, cmd)
            if got is None:
                raise StageTimeout(f"no status report from GRBL while waiting for {cmd!r}")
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
            # a move is planned within ms of its 'ok': idle away from the target for a
            # quarter second means it was lost (or refused in a garbled reply)
            now = time.monotonic()
            idle_since = (idle_since or now) if idle else None
            if idle_since is not None and now - idle_since > 0.25:
                return False
            if time.monotonic() > deadline:
                raise StageTimeout(f"stage did not arrive after {cmd!r} in time: state {self.state}, at "
                                   f"{np.round(self._pos, 3).tolist()}, target {np.round(target, 3).tolist()}")
            time.sleep(max(0.0, self.poll_s - (time.monotonic() - t_loop)))

    def guarded_move(self, x=None, y=None, z=None, feed=None, *, monitor) -> GuardedMoveResult:
        """Jogs toward the target in short segments, calling ``monitor(position)`` on every
        status report; when it returns True the jogs are cancelled (0x85: decelerate,
        flush, Idle).

        No more than two segments are ever queued ahead of the report the monitor last
        saw, each of the larger of two polling periods' travel and the stopping distance
        v^2 / 2a: a host that stops hearing the load cells (a reply lost and asked again)
        finds the stage stopped within two segments, not jogging on blind.
        """
        feed = float(feed or self.feed_mm_min)
        start, target, words = self._target(x, y, z)
        if not words or self._at(target):
            return GuardedMoveResult(start, bool(monitor(start.copy())))
        gen = self._stops
        axes = [i for i, v in enumerate((x, y, z)) if v is not None]
        d = float(np.linalg.norm(target - start))
        u = (target - start) / d
        v, a = self.motion.cruise(start, target, feed)
        seg = max(2.0 * v * self.poll_s, v * v / (2.0 * a), 0.005)
        ends = [start + u * min(d, k * seg) for k in range(1, int(np.ceil(d / seg - 1e-9)) + 1)]
        cmds = ["$J=G90 G21 " + " ".join(f"{'XYZ'[i]}{e[i]:.3f}" for i in axes) + f" F{feed:.0f}" for e in ends]
        sent = 0
        deadline = self._deadline(start, target, feed)
        agree, seen, last, call_s, idle_since = 0, None, None, 0.0, None
        while True:
            t_loop = time.monotonic()
            if sent < len(cmds) and (sent < 2 or float((self._pos - start) @ u) >= (sent - 1) * seg - 1e-9):
                # keep two segments queued ahead of where the stage is
                self._command(cmds[sent])
                sent += 1
                if sent < 2 and sent < len(cmds):
                    continue
            got = self._status(self.timeout_s)
            self._check_stops(gen, cmds[sent - 1])
            if got is None:
                raise StageTimeout(f"no status report from GRBL while jogging to {np.round(target, 3).tolist()}")
            if self.state == "Alarm":
                raise StageAlarm(0, f"controller in alarm while jogging to {np.round(target, 3).tolist()}")
            t_rep = self._t_report
            vel = (self._pos - last[1]) / (t_rep - last[0]) if last is not None and t_rep > last[0] else 0.0
            last = (t_rep, self._pos.copy())
            t0 = time.monotonic()
            # the monitor reads the load cells after this report: give it the position
            # predicted for the middle of that reading (at 2.5 mm/s a 10 ms lag is 0.025 mm)
            stop = monitor(self._pos + vel * (t0 - t_rep + 0.5 * call_s) if self.state != "Idle" else self._pos.copy())
            call_s = time.monotonic() - t0
            deadline += call_s     # the stage waits at its queue's end while the monitor reads
            if stop:
                self._io.write(JOG_CANCEL)
                self._wait_still(cmds[sent - 1], gen)
                return GuardedMoveResult(self._pos.copy(), True)
            idle = self.state == "Idle"
            if idle and sent == len(cmds) and self._at(target):
                agree = agree + 1 if agree and np.array_equal(self._pos, seen) else 1
                seen = self._pos.copy()
                if agree >= 2:
                    return GuardedMoveResult(self._pos.copy(), False)
                continue
            agree = 0
            now = time.monotonic()
            idle_since = (idle_since or now) if idle and sent == len(cmds) else None
            if idle_since is not None and now - idle_since > 0.25:   # the last jog was lost: once more
                self.stats["move_resent"] += 1
                self._command(cmds[-1])
                idle_since = None
            if now > deadline:
                raise StageTimeout(f"stage did not arrive jogging to {np.round(target, 3).tolist()} in time: state "
                                   f"{self.state}, at {np.round(self._pos, 3).tolist()}")
            time.sleep(max(0.0, self.poll_s - (time.monotonic() - t_loop)))

    def _wait_still(self, cmd, gen):
        """After a jog cancel: two reports in a row Idle at the same place."""
        deadline = time.monotonic() + self.timeout_s
        last = None
        while time.monotonic() < deadline:
            got = self._status(self.timeout_s)
            self._check_stops(gen, cmd)
            if got is None:
                break
            if self.state == "Idle":
                if last is not None and np.array_equal(self._pos, last):
                    return
                last = self._pos.copy()
                continue
            last = None
            time.sleep(self.poll_s)
        raise StageTimeout(f"stage did not come to rest after cancelling {cmd!r}")

    def dwell(self, seconds: float) -> None:
        time.sleep(max(0.0, float(seconds)))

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
        """Jog cancel (0x85), feed hold (``!``), and once the hold has had time to
        decelerate the axes, soft reset (0x18): a reset after the hold keeps the position.
        Never raises; the next command re-initialises the controller."""
        if self._io is None:
            return
        self._stops += 1
        try:
            self._io.write(JOG_CANCEL + b"!")
            # the longest deceleration from full speed on any axis
            hold = max(r / 60.0 / a for r, a in zip(self.motion.max_rate_mm_min, self.motion.accel_mm_s2))
            time.sleep(min(hold, 2.0) + 0.05)
            self._io.write(b"\x18")
            self._reset_sent = True
        except StageError as exc:
            log.warning("stop could not reach the controller: %s", exc)

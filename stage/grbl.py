"""GRBL 1.1 stage driver (gnea/grbl doc/markdown/interface.md).

Protocol used: wake with ``\\r\\n\\r\\n`` and wait for ``Grbl 1.1x ['$' for help]`` (or
provoke it with a soft reset, 0x18); confirm a ``?`` status report before any command;
leave alarm with ``$X`` or ``$H``; ``G21 G90``; moves ``G1 X.. Y.. Z.. F..``. Every line
answers ``ok`` or ``error:N``; ``ok`` means accepted, not arrived, so arrival is confirmed
only by a status report ``<Idle|MPos:...>`` at the target within tolerance. Positions
and limits are in work coordinates (WPos = MPos - WCO), the frame of the G-code targets.
"""
from __future__ import annotations

import logging
import re
import time

import numpy as np

from ._serial import LineReader, close_port, open_port
from .base import Limits, Stage
from .errors import GrblError, StageAlarm, StageDisconnected, StageError, StageTimeout
from .motion import MotionModel
from .sim import DEFAULT_LIMITS

log = logging.getLogger("stage.grbl")

BANNER = re.compile(r"^Grbl (1\.1\w*) \['\$' for help\]$")
_NUM = r"[-+]?\d+(?:\.\d*)?"
STATUS = re.compile(r"^<(?P<state>[A-Za-z]+)(?::\d)?\|(?P<kind>MPos|WPos):(?P<pos>" + _NUM + "," + _NUM + "," + _NUM
                    + r")(?P<rest>(?:\|[^|<>]*)*)>$")
WCO = re.compile(r"\|WCO:(" + _NUM + "," + _NUM + "," + _NUM + r")")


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
    timeout_s : wait for a line's ``ok`` and for the banner.
    tolerance_mm : arrival tolerance on every axis.
    motion : MotionModel, to size the arrival deadline of each move.
    poll_s : status polling period while waiting for arrival.
    """

    def __init__(self, port, baudrate=115200, *, limits_mm=DEFAULT_LIMITS, feed_mm_min=600.0, home="unlock",
                 timeout_s=5.0, tolerance_mm=0.01, motion: MotionModel | None = None, poll_s=0.02):
        if home not in ("unlock", "home"):
            raise ValueError(f"home must be 'unlock' or 'home', got {home!r}")
        self.port, self.baudrate = port, int(baudrate)
        self.limits = limits_mm if isinstance(limits_mm, Limits) else Limits.from_list(limits_mm)
        self.feed_mm_min = float(feed_mm_min)
        self.home_mode = home
        self.timeout_s, self.tolerance_mm, self.poll_s = float(timeout_s), float(tolerance_mm), float(poll_s)
        self.motion = motion or MotionModel()
        self.version = None
        self.state = None
        self._pos = None
        self._wco = np.zeros(3)
        self._io = None
        self._ser = None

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
        self._io.drain()
        state = self._status(self.timeout_s)
        if state is None:
            self.close()
            raise StageTimeout(f"GRBL on {self.port!r} printed its banner but answers no status query '?'")
        if self.state == "Alarm":
            self._command("$H" if self.home_mode == "home" else "$X", timeout=120.0 if self.home_mode == "home" else None)
        self._command("G21 G90")
        self._status(self.timeout_s)
        return f"Grbl {banner}"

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

    # -- line handling ----------------------------------------------------------------
    def _handle_async(self, line: str) -> bool:
        """Handle a line that is not the reply awaited. Returns True if consumed."""
        s = line.strip()
        if not s:
            return True
        if s.startswith("ALARM:"):
            try:
                code = int(s[6:])
            except ValueError:
                log.warning("garbled alarm line skipped: %r", line)
                return True
            self.state = "Alarm"
            raise StageAlarm(code)
        if s.startswith("<"):
            self._parse_status(s)
            return True
        if s.startswith("[") and s.endswith("]"):
            log.info("GRBL message: %s", s)
            return True
        if BANNER.match(s):
            self.state = "Alarm"
            raise StageError("GRBL reset unexpectedly (banner mid-session); position may be lost, re-home")
        log.warning("unexpected line from GRBL skipped: %r", line)
        return True

    def _parse_status(self, s: str) -> bool:
        m = STATUS.match(s)
        if not m:
            log.warning("garbled status report skipped: %r", s)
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

    def _command(self, line: str, timeout: float | None = None) -> None:
        """Send one line and wait for its ``ok``; ``error:N`` raises GrblError."""
        self._require()
        self._io.write(line.encode("ascii") + b"\n")
        deadline = time.monotonic() + (self.timeout_s if timeout is None else timeout)
        while True:
            reply = self._io.readline(deadline)
            if reply is None:
                raise StageTimeout(f"no reply from GRBL to {line!r} within {timeout or self.timeout_s:g} s")
            s = reply.strip()
            if s == "ok":
                return
            if s.startswith("error:"):
                try:
                    code = int(s[6:])
                except ValueError:
                    log.warning("garbled error line skipped: %r", reply)
                    continue
                raise GrblError(code, line)
            self._handle_async(reply)

    def _status(self, timeout: float):
        """Send ``?`` and wait for a well-formed report; returns the state or None."""
        self._require()
        self._io.write(b"?")
        deadline = time.monotonic() + timeout
        while True:
            reply = self._io.readline(deadline)
            if reply is None:
                return None
            s = reply.strip()
            if s.startswith("<"):
                if self._parse_status(s):
                    return self.state
                continue
            if s == "ok":
                log.debug("stray 'ok' while waiting for status")
                continue
            self._handle_async(reply)

    def _require(self):
        if self._io is None or self._ser is None:
            raise StageDisconnected("stage is not connected (call connect() or use 'with stage:')")

    # -- motion -----------------------------------------------------------------------
    def home(self) -> None:
        self._command("$H", timeout=120.0)
        self._status(self.timeout_s)

    def move_to(self, x=None, y=None, z=None, feed=None) -> np.ndarray:
        self.limits.check(x, y, z)
        self._require()
        feed = float(feed or self.feed_mm_min)
        start = self.position()
        target = start.copy()
        words = []
        for i, (axis, v) in enumerate((("X", x), ("Y", y), ("Z", z))):
            if v is not None:
                target[i] = float(v)
                words.append(f"{axis}{float(v):.3f}")
        if not words:
            return start
        cmd = "G1 " + " ".join(words) + f" F{feed:.0f}"
        self._command(cmd)
        budget = 2.0 * self.motion.move_time(start, target, feed) + self.timeout_s
        # 'ok' means accepted; G4 P0's 'ok' comes only once the planner has emptied.
        self._command("G4 P0", timeout=budget)
        state = self._status(self.timeout_s)
        if state is None:
            raise StageTimeout(f"no status report from GRBL after {cmd!r}")
        if state == "Alarm":
            raise StageAlarm(0, f"controller in alarm after {cmd!r}")
        if state != "Idle" or np.any(np.abs(self._pos - target) > self.tolerance_mm):
            raise StageError(f"stage not at target after {cmd!r}: state {state}, at "
                             f"{np.round(self._pos, 3).tolist()}, target {np.round(target, 3).tolist()}")
        return self._pos.copy()

    def dwell(self, seconds: float) -> None:
        time.sleep(max(0.0, float(seconds)))

    def position(self) -> np.ndarray:
        if self._status(self.timeout_s) is None:
            raise StageTimeout("no status report from GRBL to '?'")
        return self._pos.copy()

    def stop(self) -> None:
        """Feed hold (``!``), then soft reset (0x18). Never raises."""
        if self._io is None:
            return
        try:
            self._io.write(b"!")
            time.sleep(0.05)
            self._io.write(b"\x18")
        except StageError as exc:
            log.warning("stop could not reach the controller: %s", exc)

"""Protocol-faithful fakes of a GRBL 1.1 controller and an LC3 load-cell interface, for
tests and for trying the drivers without hardware (``serve_pty`` gives a device path,
``serve_tcp`` a ``socket://`` URL)."""
from __future__ import annotations

import os
import re
import select
import socket
import threading
import time
import tty

import numpy as np

BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")


class _Link:
    """Byte pipe to one client: a pty master fd, or an accepted socket."""

    def __init__(self):
        self.fd = None
        self.sock = None
        self.path = None
        self._listener = None
        self.closed = False

    def pty(self):
        master, slave = os.openpty()
        tty.setraw(slave)
        self.fd, self._slave = master, slave
        self.path = os.ttyname(slave)
        return self.path

    def tcp(self):
        self._listener = socket.socket()
        self._listener.bind(("127.0.0.1", 0))
        self._listener.listen(1)
        return f"socket://127.0.0.1:{self._listener.getsockname()[1]}"

    def poll(self, timeout):
        if self.closed:
            return b""
        if self._listener is not None and self.sock is None:
            r, _, _ = select.select([self._listener], [], [], timeout)
            if r:
                self.sock, _ = self._listener.accept()
            return b""
        src = self.fd if self.fd is not None else self.sock
        r, _, _ = select.select([src], [], [], timeout)
        if not r:
            return b""
        try:
            data = os.read(self.fd, 4096) if self.fd is not None else self.sock.recv(4096)
        except OSError:
            return b""
        if self.sock is not None and data == b"":
            self.sock = None  # client went away; accept the next one
        return data

    def send(self, data: bytes):
        if self.closed:
            return
        try:
            if self.fd is not None:
                os.write(self.fd, data)
            elif self.sock is not None:
                self.sock.sendall(data)
        except OSError:
            pass

    def close(self):
        self.closed = True
        for closer in (lambda: os.close(self.fd) if self.fd is not None else None,
                       lambda: os.close(self._slave) if self.fd is not None else None,
                       lambda: self.sock.close() if self.sock else None,
                       lambda: self._listener.close() if self._listener else None):
            try:
                closer()
            except OSError:
                pass


class _FakeDevice:
    def __init__(self):
        self.link = _Link()
        self.rx = bytearray()     # every byte received
        self.tx = bytearray()     # every byte sent
        self._stop = threading.Event()
        self._thread = None
        self.silent = False

    def serve_pty(self) -> str:
        path = self.link.pty()
        self._start()
        return path

    def serve_tcp(self) -> str:
        url = self.link.tcp()
        self._start()
        return url

    def _start(self):
        self._thread = threading.Thread(target=self._run, daemon=True, name=type(self).__name__)
        self._thread.start()

    def _out(self, text: str | bytes):
        data = text.encode() if isinstance(text, str) else text
        if self.silent:
            return
        self.tx += data
        self.link.send(data)

    def _run(self):
        while not self._stop.is_set():
            data = self.link.poll(0.002)
            if data:
                self.rx += data
                self.feed(data)
            self.tick()

    def feed(self, data: bytes):  # pragma: no cover - overridden
        raise NotImplementedError

    def tick(self):
        pass

    def disconnect(self):
        self.link.close()

    def close(self):
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2)
        self.link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class FakeGrbl(_FakeDevice):
    """A GRBL 1.1 that keeps position, moves in time, answers status, alarms and errors.

    Parameters
    ----------
    start_in_alarm : report Alarm after the banner until $X or $H.
    banner_on_wake : print the banner when the first bytes arrive (a board that resets
        on open); False: only after a soft reset (0x18).
    speed_scale : multiplies the feed, so tests need not wait for real motion.
    travel_mm : machine travel; a target outside raises ALARM:2.
    Fault injection: ``alarm_after_moves``, ``silent_after_moves``,
    ``disconnect_after_moves`` (on move N+1), ``garble_status`` (the next N status
    reports are preceded by a garbled line and one corrupt report).
    """

    def __init__(self, *, start_in_alarm=False, banner_on_wake=True, speed_scale=20.0,
                 travel_mm=((-10, 200), (-10, 200), (-50, 50)), alarm_after_moves=None,
                 silent_after_moves=None, disconnect_after_moves=None, garble_status=0):
        super().__init__()
        self.pos = np.zeros(3)
        self.state = "Alarm" if start_in_alarm else "Idle"
        self._alarm_at_start = start_in_alarm
        self.banner_on_wake = banner_on_wake
        self.speed_scale = speed_scale
        self.travel = np.array(travel_mm, float)
        self.alarm_after_moves = alarm_after_moves
        self.silent_after_moves = silent_after_moves
        self.disconnect_after_moves = disconnect_after_moves
        self.garble_status = garble_status
        self.moves = 0
        self.lines: list[str] = []        # every line received
        self._line = bytearray()
        self._queue: list[str] = []       # lines waiting to execute (G4 blocks)
        self._motion: list[tuple[np.ndarray, float]] = []
        self._hold = False
        self._woke = False
        self._last = time.monotonic()
        self.feed_rate = 0.0
        self.modal_g = None

    # realtime and line input
    def feed(self, data: bytes):
        for b in data:
            c = bytes([b])
            if c == b"?":
                self._report()
            elif c == b"!":
                if self.state in ("Run", "Idle") and self._motion:
                    self._hold = True
                    self.state = "Hold:0"
            elif c == b"~":
                if self._hold:
                    self._hold = False
                    self.state = "Run" if self._motion else "Idle"
            elif c == b"\x18":
                self._reset()
            elif c in (b"\n", b"\r"):
                if not self._woke and self.banner_on_wake:
                    self._woke = True
                    self._banner()
                line = self._line.decode("ascii", errors="replace")
                self._line = bytearray()
                if line.strip() or self._woke:
                    self._queue.append(line)
            else:
                self._line += c
        self._execute()

    def _banner(self):
        self._out(BANNER)
        if self.state == "Alarm":
            self._out("[MSG:'$H'|'$X' to unlock]\r\n")

    def _reset(self):
        moving = bool(self._motion) and not self._hold or self.state == "Run"
        self._motion.clear()
        self._queue.clear()
        self._hold = False
        self._line = bytearray()
        self._woke = True
        if moving:   # reset in motion loses position (GRBL: ALARM:3); after a hold it does not
            self._out("ALARM:3\r\n")
            self.state = "Alarm"
        elif self.state != "Alarm":
            self.state = "Idle"
        self._banner()

    def _report(self):
        if self.garble_status > 0:
            self.garble_status -= 1
            self._out(b"<Idle|MPos:\xff\xfe1.0\r\n")
            self._out("<Idle|MPos:999.000,abc,0.000|FS:0,0>\r\n")
        p = self.pos
        self._out(f"<{self.state}|MPos:{p[0]:.3f},{p[1]:.3f},{p[2]:.3f}|FS:{self.feed_rate:.0f},0>\r\n")

    def _execute(self):
        while self._queue:
            line = self._queue[0].strip().upper().replace(" ", "")
            if re.match(r"G4(?![0-9])", line):
                if self._motion:
                    return       # dwell: its 'ok' after the planner empties
            self._queue.pop(0)
            self.lines.append(line)
            self._out(self._line_reply(line) + "\r\n")

    def _line_reply(self, line: str) -> str:
        if not line:
            return "ok"
        if line.startswith("$"):
            if line == "$X":
                if self.state == "Alarm":
                    self.state = "Idle"
                    self._out("[MSG:Caution: Unlocked]\r\n")
                return "ok"
            if line == "$H":
                self.pos = np.zeros(3)
                self.state = "Idle"
                return "ok"
            return "error:3"
        if self.state == "Alarm":
            return "error:9"
        words = _WORD.findall(line)
        if "".join(a + b for a, b in words) != line:
            return "error:1" if not line[0].isalpha() else "error:2"
        vals = {}
        gcodes = []
        for letter, num in words:
            if letter == "G":
                gcodes.append(float(num))
            elif letter in vals:
                return "error:25"
            else:
                vals[letter] = float(num)
        for g in gcodes:
            if g not in (0, 1, 4, 21, 90):
                return "error:20"
        if 4 in gcodes:
            return "ok"
        if "F" in vals:
            self.feed_rate = vals["F"]
        motion = [g for g in gcodes if g in (0, 1)]
        if motion:
            self.modal_g = motion[-1]
        axes = {k: vals[k] for k in "XYZ" if k in vals}
        if axes:
            if self.modal_g is None:
                return "error:20"
            if self.modal_g == 1 and self.feed_rate <= 0:
                return "error:22"
            target = (self._motion[-1][0] if self._motion else self.pos).copy()
            for i, k in enumerate("XYZ"):
                if k in axes:
                    target[i] = axes[k]
            if np.any(target < self.travel[:, 0]) or np.any(target > self.travel[:, 1]):
                self._motion.clear()
                self.state = "Alarm"
                self._out("ALARM:2\r\n")
                return "ok"
            self.moves += 1
            n = self.moves - 1
            if self.disconnect_after_moves is not None and n >= self.disconnect_after_moves:
                self.disconnect()
                return ""
            if self.silent_after_moves is not None and n >= self.silent_after_moves:
                self.silent = True
                return ""
            rate = self.feed_rate if self.modal_g == 1 else 1500.0
            self._motion.append((target, rate))
            self.state = "Run"
            if self.alarm_after_moves is not None and n >= self.alarm_after_moves:
                self._motion.clear()
                self.state = "Alarm"
                self._out("ok\r\n")
                return "ALARM:1"
        return "ok"

    def tick(self):
        now = time.monotonic()
        dt, self._last = now - self._last, now
        if self._hold or not self._motion or self.state == "Alarm":
            return
        target, rate = self._motion[0]
        step = rate / 60.0 * self.speed_scale * dt
        d = target - self.pos
        dist = float(np.linalg.norm(d))
        if dist <= step:
            self.pos = target.copy()
            self._motion.pop(0)
            if not self._motion:
                self.state = "Idle"
                self._execute()
        else:
            self.pos = self.pos + d / dist * step


class FakeLc3(_FakeDevice):
    """An LC3 load-cell interface.

    Parameters
    ----------
    source : callable returning the three forces (N) for each READ, or a fixed 3-vector.
    firmware : the version in the ``ID`` reply.
    reply_override : a dict of command -> raw reply line, for malformed-reply tests.
    silent_after_reads : stop answering after this many READs.
    """

    def __init__(self, source=(0.0, 0.0, 0.0), firmware="2.1", reply_override=None, silent_after_reads=None):
        super().__init__()
        self.source = source if callable(source) else (lambda v=np.asarray(source, float): v)
        self.firmware = firmware
        self.override = dict(reply_override or {})
        self.silent_after_reads = silent_after_reads
        self.reads = 0
        self.offset = np.zeros(3)
        self._line = bytearray()
        self.lines: list[str] = []

    def feed(self, data: bytes):
        for b in data:
            if b == 0x0A:
                line = self._line.decode("ascii", errors="replace").strip()
                self._line = bytearray()
                self.lines.append(line)
                self._out(self._reply(line) + "\n")
            else:
                self._line.append(b)

    def _reply(self, line: str) -> str:
        if line in self.override:
            return self.override[line]
        if line == "ID":
            return f"LC3 {self.firmware}"
        if line == "READ":
            self.reads += 1
            if self.silent_after_reads is not None and self.reads > self.silent_after_reads:
                self.silent = True
                return ""
            v = np.asarray(self.source(), float) - self.offset
            return " ".join(f"{x:.5f}" for x in v)
        if line == "TARE":
            self.offset = self.offset + np.asarray(self.source(), float)
            return "OK"
        return f"ERR unknown command {line!r}"

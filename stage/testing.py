"""Protocol-faithful fakes of a GRBL 1.1 controller and an LC3 load-cell interface, for
tests and for trying the drivers without hardware (``serve_pty`` gives a device path,
``serve_tcp`` a ``socket://`` URL).

Both inject the faults a real serial line has, seeded (``LineFaults``): lines garbled (a
byte lost, changed or added; now and then the line end itself, which merges two lines),
dropped, or late (held back, and everything after it, since a line keeps its order).

Simulation only, for tests that must not depend on the host's timing: ``serve_inline``
gives a serial-like object (pyserial's read/write/in_waiting) that runs the fake in the
caller's thread, and ``clock`` (a ``VirtualClock``) its time; a driver whose ``time`` is
the same clock's then talks to the fake in simulated time: a read with nothing waiting
takes the port's timeout of it, a sleep takes its length, and nothing else takes any.
"""
from __future__ import annotations

import os
import re
import select
import socket
import threading
import time
import tty
from dataclasses import dataclass

import numpy as np

BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")

#: a GRBL 1.1 ``$$`` listing (the settings a scan uses, and a few more)
GRBL_SETTINGS = {0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0, 20: 0, 21: 0,
                 22: 1, 23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0, 30: 1000, 31: 0, 32: 0,
                 100: 800.0, 101: 800.0, 102: 1600.0, 110: 1500.0, 111: 1500.0, 112: 600.0,
                 120: 200.0, 121: 200.0, 122: 100.0, 130: 200.0, 131: 200.0, 132: 100.0}


@dataclass
class LineFaults:
    """Seeded faults on the lines a fake sends.

    garble, drop, late : probability per line of each fault.
    late_s : how long a late line (and all after it) is held back, s.
    kinds : which lines are affected: "status" (GRBL ``<...>`` reports), "reply" (``ok``,
        ``error:N``, LC3 answers), "all".
    seed : seeds the fault generator (its own; nothing global).
    """

    garble: float = 0.0
    drop: float = 0.0
    late: float = 0.0
    late_s: float = 0.3
    kinds: tuple[str, ...] = ("all",)
    seed: int = 0

    def __post_init__(self):
        self._rng = np.random.default_rng([int(self.seed), 0xFA17])
        self.counts = {"garbled": 0, "dropped": 0, "late": 0, "lines": 0}

    def applies(self, kind: str) -> bool:
        return "all" in self.kinds or kind in self.kinds

    def apply(self, line: bytes) -> tuple[bytes | None, float]:
        """(the bytes to send or None, extra delay s) for one line (ending in \\r\\n or \\n)."""
        self.counts["lines"] += 1
        u = self._rng.random(3)
        if u[0] < self.drop:
            self.counts["dropped"] += 1
            return None, 0.0
        delay = 0.0
        if u[1] < self.late:
            self.counts["late"] += 1
            delay = self.late_s
        if u[2] < self.garble:
            self.counts["garbled"] += 1
            line = self._garble(line)
        return line, delay

    def _garble(self, line: bytes) -> bytes:
        b = bytearray(line)
        body = len(b.rstrip(b"\r\n"))
        r = self._rng.random()
        if r < 0.1 or body == 0:          # the line end is hit: the next line is glued on
            return bytes(b[:body])
        i = int(self._rng.integers(0, body))
        if r < 0.5:
            del b[i]                        # a byte lost
        elif r < 0.9:
            b[i] = int(self._rng.integers(0x20, 0x100))   # a byte changed
        else:
            b.insert(i, int(self._rng.integers(0x20, 0x7F)))  # a byte added
        return bytes(b)


class VirtualClock:
    """Simulation only: a monotonic clock that moves only when told (``sleep``, and an
    inline port's read with nothing waiting). ``module()`` is a stand-in for the ``time``
    module of the code that should run on it."""

    def __init__(self, start: float = 1000.0):
        self.now = float(start)
        self._wall0 = time.time() - self.now

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(0.0, float(seconds))

    def module(self):
        """A ``time`` module on this clock: monotonic, perf_counter, sleep and time (the
        wall clock moved on as this clock has); anything else is the real module's."""
        clock = self

        class _Time:
            def __getattr__(self, name):
                return getattr(time, name)

            monotonic = perf_counter = staticmethod(clock.__call__)
            sleep = staticmethod(clock.sleep)

            @staticmethod
            def time():
                return clock._wall0 + clock.now
        return _Time()


class InlinePort:
    """Simulation only: a serial-like port (pyserial's ``read``, ``write``, ``in_waiting``,
    ``flush``, ``close``) joined to a fake in the caller's thread: writing feeds it, and
    every access first runs it up to its clock's now. A read with nothing waiting sleeps on
    the device's clock (a VirtualClock) until the next byte the fake holds back is due, or
    for the port's ``timeout`` if that comes first, as pyserial's read blocks. ``devices``: the fakes it also runs up to now (another device whose state a
    reading depends on, e.g. the stage under a load cell)."""

    def __init__(self, device, timeout: float = 0.02, devices=()):
        self.device, self.timeout, self.devices = device, float(timeout), tuple(devices)
        self.port = f"inline:{type(device).__name__}"
        self._rx = bytearray()

    def _run(self):
        for d in (*self.devices, self.device):
            d.tick()
            d._pump()

    @property
    def in_waiting(self) -> int:
        self._run()
        return len(self._rx)

    def read(self, n: int = 1) -> bytes:
        self._run()
        if not self._rx:   # as pyserial's read: until the next byte is due, or the timeout
            clock, q = self.device.clock, self.device._outq
            clock.sleep(min(self.timeout, max(0.0, q[0][0] - clock())) if q else self.timeout)
            self._run()
        out = bytes(self._rx[:n])
        del self._rx[:n]
        return out

    def write(self, data: bytes) -> int:
        self._run()
        if not self.device.link.closed:
            self.device.rx += data
            self.device.feed(bytes(data))
            self.device._pump()
        return len(data)

    def flush(self):
        pass

    def close(self):
        pass


class _Link:
    """Byte pipe to one client: a pty master fd, or an accepted socket."""

    def __init__(self):
        self.fd = None
        self.sock = None
        self.path = None
        self._listener = None
        self.closed = False
        self.inline = None        # an InlinePort: bytes sent go to it, in the caller's thread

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
        if self.inline is not None:
            self.inline._rx += data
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
    def __init__(self, faults: LineFaults | None = None, clock=None):
        self.clock = clock if clock is not None else time.monotonic   # simulation only: a VirtualClock
        self.link = _Link()
        self.rx = bytearray()     # every byte received
        self.tx = bytearray()     # every byte sent
        self._stop = threading.Event()
        self._thread = None
        self.silent = False
        self.faults = faults
        self._outq: list[tuple[float, bytes]] = []   # (when due, bytes), in order

    def serve_pty(self) -> str:
        path = self.link.pty()
        self._start()
        return path

    def serve_tcp(self) -> str:
        url = self.link.tcp()
        self._start()
        return url

    def serve_inline(self, devices=()) -> InlinePort:
        """Simulation only: an InlinePort on this fake (no thread, no pty); ``devices``:
        other fakes its reads run up to now too."""
        self.link.inline = InlinePort(self, devices=devices)
        return self.link.inline

    def _start(self):
        self._thread = threading.Thread(target=self._run, daemon=True, name=type(self).__name__)
        self._thread.start()

    def _out(self, text: str | bytes, kind: str = "reply"):
        """Queue one line (or bytes) for sending, through the fault injector."""
        data = text.encode() if isinstance(text, str) else text
        if self.silent:
            return
        delay = 0.0
        if self.faults is not None and self.faults.applies(kind) and data.strip():
            data, delay = self.faults.apply(data)
            if data is None:
                return
        now = self.clock()
        due = max(now + delay, self._outq[-1][0] if self._outq else now)
        self._outq.append((due, data))
        self._pump()

    def _pump(self):
        now = self.clock()
        while self._outq and self._outq[0][0] <= now:
            data = self._outq.pop(0)[1]
            self.tx += data
            self.link.send(data)

    def _run(self):
        while not self._stop.is_set():
            data = self.link.poll(0.001 if self._outq else 0.002)
            if data:
                self.rx += data
                self.feed(data)
            self.tick()
            self._pump()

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
    settings : the ``$$`` listing, {number: value} (default ``GRBL_SETTINGS``).
    What the firmware does that an ideal machine would not (each checked against the
    firmware's PC build in tests/test_firmware.py):
    prepared_s : a jog cancel (0x85) or a feed hold (``!``) lets the motion run on this
        long (firmware seconds; the fake's are divided by ``speed_scale``) before it
        stops: GRBL's prepared step segments. Meanwhile a cancelled jog reports ``Jog``
        and a hold ``Hold:1``; a ``$J=`` line received during a cancel is held, and its
        ``ok`` sent, only once the cancel completes (and then it runs).
    wco_every, ov_every : ``WCO:`` and ``Ov:`` come only in every Nth report.
    pins : the ``Pn:`` field's letters ("" leaves it out; the PC build: "PXYZRHS").
    The feed override real-time commands (0x90 100 %, 0x91/0x92 +/-10 %, 0x93/0x94
    +/-1 %, 10-200 %) scale G0/G1 motion and never jogs, as in GRBL 1.1.
    Fault injection: ``alarm_after_moves``, ``silent_after_moves``,
    ``disconnect_after_moves``, ``freeze_after_moves`` (on move N+1; frozen: every line is
    answered ``ok`` and the stage stays Idle where it stopped, as the firmware's PC build
    did at 50 % feed override, its steppers dead mid-jog, until a soft reset, or for good
    with ``freeze_survives_reset``), ``garble_status`` (the next N status
    reports are preceded by a garbled line and one corrupt report), ``faults``
    (a LineFaults on the lines it sends).
    Simulation only: ``clock``, its time (default ``time.monotonic``; a VirtualClock with
    ``serve_inline``).
    """

    def __init__(self, *, start_in_alarm=False, banner_on_wake=True, speed_scale=20.0,
                 travel_mm=((-10, 200), (-10, 200), (-50, 50)), alarm_after_moves=None,
                 silent_after_moves=None, disconnect_after_moves=None, freeze_after_moves=None,
                 freeze_survives_reset=False, garble_status=0,
                 settings=None, faults: LineFaults | None = None, prepared_s=0.06, wco_every=10, ov_every=10,
                 pins="", clock=None):
        super().__init__(faults, clock)
        self.prepared_s, self.wco_every, self.ov_every, self.pins = float(prepared_s), wco_every, ov_every, pins
        self.feed_override = 100
        self.reports = 0
        self._stopping_until = None    # a cancel or hold runs the prepared motion until then
        self._stopping = None          # "cancel" or "hold"
        self.settings = dict(GRBL_SETTINGS if settings is None else settings)
        self.jogging = False
        self.pos = np.zeros(3)
        self.state = "Alarm" if start_in_alarm else "Idle"
        self._alarm_at_start = start_in_alarm
        self.banner_on_wake = banner_on_wake
        self.speed_scale = speed_scale
        self.travel = np.array(travel_mm, float)
        self.alarm_after_moves = alarm_after_moves
        self.silent_after_moves = silent_after_moves
        self.freeze_after_moves = freeze_after_moves
        self.freeze_survives_reset = freeze_survives_reset
        self.frozen = False
        self.disconnect_after_moves = disconnect_after_moves
        self.garble_status = garble_status
        self.moves = 0
        self.lines: list[str] = []        # every line received
        self._line = bytearray()
        self._queue: list[str] = []       # lines waiting to execute (G4 blocks)
        self._motion: list[tuple[np.ndarray, float]] = []
        self._hold = False
        self._woke = False
        self._last = self.clock()
        self.feed_rate = 0.0
        self.modal_g = None

    # realtime and line input
    def feed(self, data: bytes):
        for b in data:
            c = bytes([b])
            if c == b"?":
                self._report()
            elif c == b"!":
                if self.state in ("Run", "Jog") and self._motion and self._stopping is None:
                    self._begin_stop("cancel" if self.state == "Jog" else "hold")
            elif c == b"~":
                if self._hold:
                    self._hold = False
                    self.state = "Run" if self._motion else "Idle"
            elif c == b"\x18":
                self._reset()
            elif c == b"\x85":
                if self.jogging and self._stopping is None:   # jog cancel: the prepared motion, then Idle
                    self._begin_stop("cancel")
            elif 0x90 <= b <= 0x94:
                step = {0x91: 10, 0x92: -10, 0x93: 1, 0x94: -1}.get(b)
                self.feed_override = 100 if step is None else min(200, max(10, self.feed_override + step))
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
        self._out(BANNER, "banner")
        if self.state == "Alarm":
            self._out("[MSG:'$H'|'$X' to unlock]\r\n", "message")

    def _begin_stop(self, kind):
        self._stopping = kind
        self._stopping_until = self.clock() + self.prepared_s / self.speed_scale
        if kind == "hold":
            self.state = "Hold:1"

    def _finish_stop(self):
        if self._stopping == "cancel":   # flush the jogs; Idle; a jog held meanwhile now runs
            self._motion.clear()
            self.jogging = False
            self.state = "Idle"
        else:
            self._hold = True
            self.state = "Hold:0"
        self._stopping = self._stopping_until = None
        self._execute()

    def _reset(self):
        moving = (bool(self._motion) and not self._hold) or self.state in ("Run", "Jog", "Hold:1")
        self._stopping = self._stopping_until = None
        self.jogging = False
        self._motion.clear()
        self._queue.clear()
        self._hold = False
        self._line = bytearray()
        self._woke = True
        self.feed_override = 100          # GRBL 1.1 resets its overrides with the system
        if self.frozen and not self.freeze_survives_reset:
            self.frozen, self.freeze_after_moves = False, None
        if moving:   # reset in motion loses position (GRBL: ALARM:3); after a hold it does not
            self._out("ALARM:3\r\n", "alarm")
            self.state = "Alarm"
        elif self.state != "Alarm":
            self.state = "Idle"
        self._banner()

    def _report(self):
        if self.garble_status > 0:
            self.garble_status -= 1
            self._out(b"<Idle|MPos:\xff\xfe1.0\r\n", "status")
            self._out("<Idle|MPos:999.000,abc,0.000|FS:0,0>\r\n", "status")
        p = self.pos
        self.reports += 1
        extra = f"|Pn:{self.pins}" if self.pins else ""
        if self.wco_every and self.reports % self.wco_every == 1:
            extra += "|WCO:0.000,0.000,0.000"
        elif self.ov_every and self.reports % self.ov_every == 2:
            extra += f"|Ov:{self.feed_override},100,100"
        moving = bool(self._motion) and not self._hold and self.state != "Alarm"
        rate = 0.0 if not moving else self._motion[0][1] * (1.0 if self.jogging else self.feed_override / 100.0)
        self._out(f"<{self.state}|MPos:{p[0]:.3f},{p[1]:.3f},{p[2]:.3f}|FS:{rate:.0f},0{extra}>\r\n",
                  "status")

    def _execute(self):
        while self._queue:
            line = self._queue[0].strip().upper().replace(" ", "")
            if re.match(r"G4(?![0-9])", line):
                if self._motion:
                    return       # dwell: its 'ok' after the planner empties
            if line.startswith("$J=") and self._stopping == "cancel":
                return           # a jog during a cancel: held, its 'ok' once the cancel completes
            self._queue.pop(0)
            self.lines.append(line)
            self._out(self._line_reply(line) + "\r\n")

    def _line_reply(self, line: str) -> str:
        if not line:
            return "ok"
        if line.startswith("$J="):
            return self._jog(line[3:])
        if line.startswith("$"):
            if line == "$$":
                for k, v in sorted(self.settings.items()):
                    self._out(f"${k}={v:.3f}\r\n" if isinstance(v, float) else f"${k}={v}\r\n", "setting")
                return "ok"
            if line == "$X":
                if self.state == "Alarm":
                    self.state = "Idle"
                    self._out("[MSG:Caution: Unlocked]\r\n", "message")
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
                self._out("ALARM:2\r\n", "alarm")
                return "ok"
            return self._plan(target, self.feed_rate if self.modal_g == 1 else 1500.0, "Run")
        return "ok"

    def _plan(self, target, rate, state) -> str:
        """Count one move and plan it, or inject the fault configured for it; the reply."""
        self.moves += 1
        n = self.moves - 1
        if self.disconnect_after_moves is not None and n >= self.disconnect_after_moves:
            self.disconnect()
            return ""
        if self.silent_after_moves is not None and n >= self.silent_after_moves:
            self.silent = True
            return ""
        if self.frozen or (self.freeze_after_moves is not None and n >= self.freeze_after_moves):
            self.frozen = True
            self._motion.clear()     # accepted, never run: the stage stays Idle where it is
            self.state, self.jogging = "Idle", False
            return "ok"
        self._motion.append((target, rate))
        self.state = state
        self.jogging = state == "Jog"
        if self.alarm_after_moves is not None and n >= self.alarm_after_moves:
            self._motion.clear()
            self.state = "Alarm"
            self.jogging = False
            self._out("ok\r\n")
            return "ALARM:1"
        return "ok"

    def _jog(self, body: str) -> str:
        """``$J=``: like G1 (G90/G91, G20/G21 allowed for this line only), F required;
        accepted only when Idle or jogging."""
        if self.state == "Alarm":
            return "error:9"
        if self.state not in ("Idle", "Jog"):
            return "error:8"
        words = _WORD.findall(body)
        if "".join(a + b for a, b in words) != body:
            return "error:2"
        vals, absolute = {}, True
        for letter, num in words:
            if letter == "G":
                g = float(num)
                if g == 91:
                    absolute = False
                elif g not in (90, 21):
                    return "error:16"
            elif letter in vals:
                return "error:25"
            else:
                vals[letter] = float(num)
        if "F" not in vals or vals["F"] <= 0:
            return "error:16"
        target = (self._motion[-1][0] if self._motion else self.pos).copy()
        for i, k in enumerate("XYZ"):
            if k in vals:
                target[i] = vals[k] if absolute else target[i] + vals[k]
        if np.any(target < self.travel[:, 0]) or np.any(target > self.travel[:, 1]):
            return "error:15"   # a jog beyond travel is refused, not an alarm
        return self._plan(target, vals["F"], "Jog")

    def velocity_mm_s(self) -> np.ndarray:
        """The stage's velocity now (3,), mm/s of the fake's own time (``speed_scale``
        times the programmed feed): what a bench that simulates the sample's friction on
        the probe needs."""
        if self._hold or not self._motion or self.state == "Alarm":
            return np.zeros(3)
        target, rate = self._motion[0]
        d = target - self.pos
        dist = float(np.linalg.norm(d))
        if dist == 0:
            return np.zeros(3)
        if not self.jogging:
            rate = rate * self.feed_override / 100.0
        return d / dist * rate / 60.0 * self.speed_scale

    def tick(self):
        now = self.clock()
        dt, self._last = now - self._last, now
        if self._stopping_until is not None and now >= self._stopping_until:
            self._finish_stop()
        if self._hold or not self._motion or self.state == "Alarm":
            return
        target, rate = self._motion[0]
        if not self.jogging:      # the feed override scales G-code motion, never jogs
            rate = rate * self.feed_override / 100.0
        step = rate / 60.0 * self.speed_scale * dt
        d = target - self.pos
        dist = float(np.linalg.norm(d))
        if dist <= step:
            self.pos = target.copy()
            self._motion.pop(0)
            if not self._motion:
                if self._stopping is not None:    # the prepared motion ended with the queue
                    self._finish_stop()
                else:
                    self.state = "Idle"
                    self.jogging = False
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
    faults : a LineFaults on its replies.
    clock : simulation only: its time (default ``time.monotonic``; a VirtualClock with
        ``serve_inline``).
    """

    def __init__(self, source=(0.0, 0.0, 0.0), firmware="2.1", reply_override=None, silent_after_reads=None,
                 faults: LineFaults | None = None, clock=None):
        super().__init__(faults, clock)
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

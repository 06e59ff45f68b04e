"""LC3 load-cell interface: one ASCII line per message, '\\n'-terminated, 115200 baud.

ID -> ``LC3 <firmware>``; READ -> ``<t1> <t2> <t3>`` (N); TARE -> ``OK``; anything else
-> ``ERR <text>``.

The protocol has no sequence numbers, so a reply that comes after its command was given
up on would be taken as the answer to the next command. The driver therefore never
takes a reply it is unsure of: after any anomaly (a lost, late or garbled reply) it
resynchronises with an ``ID`` exchange, and since the line keeps its order, every late
reply arrives before that ``LC3 ...`` answer and is discarded with it. Then the command
is asked again, within bounded retries and ``timeout_s``. ``stats`` counts the recoveries.
"""
from __future__ import annotations

import logging
import math
import time
from collections import Counter

import numpy as np

from ._serial import LineReader, close_port, open_port
from .base import LoadCells
from .errors import LoadCellError

log = logging.getLogger("stage.lc3")


class _Garbled(Exception):
    """A reply that is not a well-formed answer to the command."""


class Lc3LoadCells(LoadCells):
    """Three load cells behind an LC3 interface.

    Parameters
    ----------
    port : str or serial-like   pyserial URL or an open serial-like object.
    baudrate : int
    timeout_s : budget for one command, all its retries and resynchronisations, s.
    gains : per-channel gains applied to every reading (from ``palpation calibrate loadcells``).
    range_n : full scale of each channel, N: raw readings at +/- range_n are saturated.
    retries : how many times a command whose reply was garbled is asked again.
    reply_wait_s : how long one reply is waited for before it counts as lost, s: the LC3
        answers within a few ms, so a lost reply costs this, not the whole timeout (while
        sliding, a quarter of a second without readings is a ramp lost). A lost reply is
        asked again with twice the wait each time, as often as fits in ``timeout_s``.
    """

    def __init__(self, port, baudrate=115200, *, timeout_s=1.0, gains=(1.0, 1.0, 1.0), range_n=20.0, retries=3,
                 reply_wait_s=0.05):
        self.port, self.baudrate, self.timeout_s = port, int(baudrate), float(timeout_s)
        self.gains = np.asarray(gains, float)
        if self.gains.shape != (3,) or not np.all(np.isfinite(self.gains)) or np.any(self.gains == 0):
            raise ValueError(f"gains must be three finite non-zero numbers, got {list(gains)}")
        if not (math.isfinite(range_n) and range_n > 0):
            raise ValueError(f"range_n must be a positive full scale in N, got {range_n}")
        self.range_n = float(range_n)
        self.retries = int(retries)
        self.reply_wait_s = float(reply_wait_s)
        if not (math.isfinite(self.reply_wait_s) and self.reply_wait_s > 0):
            raise ValueError(f"reply_wait_s must be a positive time in s, got {reply_wait_s}")
        self.firmware = None
        self.stats: Counter = Counter()      # recoveries
        self.traffic: Counter = Counter()    # every exchange: commands sent, replies
        self._ser = self._io = None
        self._dirty = False      # an anomaly happened: resynchronise before the next command

    def connect(self) -> str:
        self._ser = open_port(self.port, self.baudrate, LoadCellError, "load-cell")
        self._io = LineReader(self._ser, LoadCellError, LoadCellError, log)
        self._io.drain(0.02)
        return self.identify()

    def close(self) -> None:
        close_port(self._ser)
        self._ser = self._io = None

    # -- exchanges --------------------------------------------------------------------
    def _ask(self, cmd: str, parse):
        """Send ``cmd`` and return ``parse(reply)``; ``ERR`` raises at once (the device's own
        answer), a lost or garbled reply is asked again after a resynchronisation."""
        if self._io is None:
            raise LoadCellError("load cells are not connected (call connect() or use 'with loadcells:')")
        deadline = time.monotonic() + self.timeout_s
        per_try = min(self.reply_wait_s, self.timeout_s / (self.retries + 1))
        last = line = None
        garbled = 0
        attempt = 0
        while garbled <= self.retries and time.monotonic() < deadline:
            attempt += 1
            if attempt > 1 and line is None:
                per_try *= 2.0    # lost: a slow device (a loaded host) gets a longer wait each time
            if self._dirty and not self._resync(deadline, per_try):
                break
            self._io.write(cmd.encode("ascii") + b"\n")
            self.traffic["commands sent"] += 1
            until = min(deadline, time.monotonic() + per_try)
            line = self._io.readline(until)
            if line is not None:
                self.traffic["replies"] += 1
            while line is not None and cmd != "ID" and line.startswith("LC3 "):
                # the answer to a resynchronisation's extra ID (one sent while the first
                # was still on its way): stale, and before our reply on the line
                self.stats["late_discarded"] += 1
                line = self._io.readline(until)
            if line is None:
                self.stats["lost"] += 1
                log.warning("no reply from LC3 to %r (attempt %d)", cmd, attempt)
                self._dirty = True
                continue
            if line.startswith("ERR"):
                raise LoadCellError(f"LC3 refused {cmd!r}: {line[3:].strip() or 'no reason given'} (raw {line!r})")
            try:
                return parse(line)
            except _Garbled as exc:
                last = f"{exc} (raw {line!r})"
                garbled += 1
                self.stats["garbled"] += 1
                log.warning("garbled reply from LC3 to %r: %s", cmd, last)
                self._dirty = True
        if last is None:
            raise LoadCellError(f"no reply from LC3 on {self.port!r} to {cmd!r} within {self.timeout_s:g} s "
                                "(check [loadcells] port and baudrate)")
        raise LoadCellError(f"no valid reply from LC3 to {cmd!r} in {attempt} attempts; last: {last}")

    def _resync(self, deadline, per_try) -> bool:
        """``ID`` until its ``LC3 ...`` answer comes; every line before it is a late reply."""
        while time.monotonic() < deadline:
            self.stats["resync"] += 1
            self._io.write(b"ID\n")
            until = min(deadline, time.monotonic() + per_try)
            while True:
                line = self._io.readline(until)
                if line is None:
                    break
                if line.startswith("LC3 "):
                    self._dirty = False
                    return True
                self.stats["late_discarded"] += 1
                log.info("LC3 late reply discarded: %r", line)
        return False

    def identify(self) -> str:
        def parse(line):
            line = line.strip()
            if not line.startswith("LC3 ") or len(line) < 5:
                raise LoadCellError(f"device on {self.port!r} answered {line!r} to 'ID', not an LC3 identity "
                                    "(such as 'LC3 2.1'): "
                                    "wrong port or baud rate?")
            return line
        line = self._ask("ID", parse)
        self.firmware = line[4:].strip()
        return line

    @staticmethod
    def _parse_reading(line: str) -> np.ndarray:
        fields = line.split()
        if len(fields) != 3:
            raise _Garbled(f"a reading must have 3 fields, got {len(fields)}")
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            raise _Garbled("the reading has a non-number") from None
        if not all(math.isfinite(v) for v in vals):
            raise _Garbled("the reading is not finite")
        return np.array(vals)

    def read(self, n: int = 1) -> np.ndarray:
        n = int(n)
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        out = np.empty((n, 3))
        for i in range(n):
            out[i] = self._ask("READ", self._parse_reading)
        return out * self.gains

    def tare(self) -> None:
        def parse(line):
            if line.strip() != "OK":
                raise _Garbled(f"expected 'OK' to 'TARE', got {line.strip()!r}")
        self._ask("TARE", parse)

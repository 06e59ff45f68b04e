"""LC3 load-cell interface: one ASCII line per message, '\\n'-terminated, 115200 baud.

ID -> ``LC3 <firmware>``; READ -> ``<t1> <t2> <t3>`` (N); TARE -> ``OK``; anything else
-> ``ERR <text>``.
"""
from __future__ import annotations

import logging
import math
import time

import numpy as np

from ._serial import LineReader, close_port, open_port
from .base import LoadCells
from .errors import LoadCellError

log = logging.getLogger("stage.lc3")


class Lc3LoadCells(LoadCells):
    """Three load cells behind an LC3 interface.

    Parameters
    ----------
    port : str or serial-like   pyserial URL or an open serial-like object.
    baudrate : int
    timeout_s : reply timeout per line.
    gains : per-channel gains applied to every reading (from ``palpation calibrate loadcells``).
    """

    def __init__(self, port, baudrate=115200, *, timeout_s=1.0, gains=(1.0, 1.0, 1.0)):
        self.port, self.baudrate, self.timeout_s = port, int(baudrate), float(timeout_s)
        self.gains = np.asarray(gains, float)
        if self.gains.shape != (3,) or not np.all(np.isfinite(self.gains)) or np.any(self.gains == 0):
            raise ValueError(f"gains must be three finite non-zero numbers, got {list(gains)}")
        self.firmware = None
        self._ser = self._io = None

    def connect(self) -> str:
        self._ser = open_port(self.port, self.baudrate, LoadCellError, "load-cell")
        self._io = LineReader(self._ser, LoadCellError, LoadCellError, log)
        self._io.drain(0.02)
        ident = self.identify()
        return ident

    def close(self) -> None:
        close_port(self._ser)
        self._ser = self._io = None

    def _ask(self, cmd: str) -> str:
        if self._io is None:
            raise LoadCellError("load cells are not connected (call connect() or use 'with loadcells:')")
        self._io.write(cmd.encode("ascii") + b"\n")
        line = self._io.readline(time.monotonic() + self.timeout_s)
        if line is None:
            raise LoadCellError(f"no reply from LC3 on {self.port!r} to {cmd!r} within {self.timeout_s:g} s "
                                "(check [loadcells] port and baudrate)")
        if line.startswith("ERR"):
            raise LoadCellError(f"LC3 refused {cmd!r}: {line[3:].strip() or 'no reason given'} (raw {line!r})")
        return line

    def identify(self) -> str:
        line = self._ask("ID").strip()
        if not line.startswith("LC3 ") or len(line) < 5:
            raise LoadCellError(f"device on {self.port!r} answered {line!r} to 'ID', not 'LC3 <firmware>': "
                                "wrong port or baud rate?")
        self.firmware = line[4:].strip()
        return line

    def _parse(self, line: str) -> np.ndarray:
        fields = line.split()
        if len(fields) != 3:
            raise LoadCellError(f"LC3 reading must have 3 fields, got {len(fields)}: raw {line!r}")
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            raise LoadCellError(f"LC3 reading has a non-number: raw {line!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise LoadCellError(f"LC3 reading is not finite: raw {line!r}")
        return np.array(vals)

    def read(self, n: int = 1) -> np.ndarray:
        n = int(n)
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        out = np.empty((n, 3))
        for i in range(n):
            out[i] = self._parse(self._ask("READ").strip())
        return out * self.gains

    def tare(self) -> None:
        line = self._ask("TARE").strip()
        if line != "OK":
            raise LoadCellError(f"LC3 answered {line!r} to 'TARE', expected 'OK'")

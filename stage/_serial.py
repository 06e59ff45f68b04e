"""Line-oriented serial transport shared by the drivers."""
from __future__ import annotations

import logging
import time

from .errors import HardwareError

log = logging.getLogger("stage.serial")
#: what a vanished port raises: pyserial's SerialException is an OSError (IOError), as
#: are the socket errors of socket:// ports; a pseudo-terminal whose other end closed
#: raises termios.error (EIO) from pyserial's flush. Anything else is a bug, not a
#: disconnect.
try:
    import termios
    PORT_ERRORS: tuple = (OSError, termios.error)
except ImportError:   # no termios (Windows)
    PORT_ERRORS = (OSError,)


def open_port(port, baudrate: int, error_cls: type[HardwareError], what: str):
    """Open a pyserial URL (device path, socket://host:port, loop://), or take an
    already-open serial-like object (read/write/close) as it is, for tests and custom
    transports."""
    if not isinstance(port, str):
        return port
    import serial

    try:
        return serial.serial_for_url(port, baudrate=baudrate, timeout=0.02, write_timeout=2.0)
    except (serial.SerialException, OSError, ValueError) as exc:
        section = {"stage": "[stage]", "load-cell": "[loadcells]"}.get(what, f"the {what}")
        raise error_cls(f"cannot open {what} port {port!r}: {exc}; check {section} port "
                        "(a device such as /dev/ttyUSB0, or socket://host:port)") from None


class LineReader:
    """Reads '\\n'-terminated lines with a deadline; maps transport faults to ``error_cls``."""

    def __init__(self, ser, error_cls, disconnect_cls, log: logging.Logger):
        self.ser, self.error_cls, self.disconnect_cls, self.log = ser, error_cls, disconnect_cls, log
        self._buf = b""

    def write(self, data: bytes):
        try:
            self.ser.write(data)
            flush = getattr(self.ser, "flush", None)
            if flush:
                flush()
        except PORT_ERRORS as exc:
            raise self.disconnect_cls(f"port {getattr(self.ser, 'port', '?')} vanished while writing: {exc}") from None

    def readline(self, deadline: float) -> str | None:
        """One line without its terminator, or None when ``deadline`` (time.monotonic)
        passes with no whole line in the port."""
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                raw, self._buf = self._buf[:i], self._buf[i + 1:]
                return raw.rstrip(b"\r").decode("ascii", errors="replace")
            if time.monotonic() >= deadline:
                # what has arrived by now still counts: a process woken late (a loaded
                # host) finds the reply waiting in the port, and it was not lost
                return self.ready_line()
            try:
                chunk = self.ser.read(max(1, getattr(self.ser, "in_waiting", 0) or 1))
            except PORT_ERRORS as exc:
                raise self.disconnect_cls(f"port {getattr(self.ser, 'port', '?')} vanished while reading: {exc}") from None
            if chunk:
                self._buf += chunk
                if len(self._buf) > 4096 and b"\n" not in self._buf:
                    self.log.warning("discarding %d bytes without a line end", len(self._buf))
                    self._buf = b""

    def ready_line(self) -> str | None:
        """A line that has already arrived (complete in the buffer or waiting in the port),
        without waiting; None if there is none."""
        if b"\n" not in self._buf:
            try:
                waiting = getattr(self.ser, "in_waiting", 0) or 0
                if waiting:
                    self._buf += self.ser.read(waiting)
            except PORT_ERRORS as exc:
                raise self.disconnect_cls(f"port {getattr(self.ser, 'port', '?')} vanished while reading: {exc}") from None
        i = self._buf.find(b"\n")
        if i < 0:
            return None
        raw, self._buf = self._buf[:i], self._buf[i + 1:]
        return raw.rstrip(b"\r").decode("ascii", errors="replace")

    def drain(self, quiet_s: float = 0.05):
        """Discard whatever arrives until the line is quiet for ``quiet_s``."""
        while self.readline(time.monotonic() + quiet_s) is not None:
            pass
        self._buf = b""


def close_port(ser) -> None:
    """Close a port; a transport that is already gone is logged, not raised (closing is
    the last thing done after a fault, which is the error to report)."""
    if ser is not None:
        try:
            ser.close()
        except PORT_ERRORS as exc:
            log.info("closing port %s: %s (already gone)", getattr(ser, "port", "?"), exc)

"""A serial-like object that checks the exact bytes a driver writes and plays replies."""
from __future__ import annotations

import time


class ScriptedSerial:
    """``script`` is a list of (bytes the driver must write, bytes the device answers)."""

    def __init__(self, script, greeting=b""):
        self.script = list(script)
        self.written = bytearray()
        self._pending = bytearray(greeting)
        self.port = "scripted"
        self.closed = False

    def write(self, data):
        self.written += data
        if not self.script:
            raise AssertionError(f"unexpected write {bytes(data)!r}: script finished")
        want, reply = self.script[0]
        if not bytes(self.written).endswith(want) and bytes(self.written) != want:
            if len(data) and want.startswith(bytes(data)):
                # the driver may write one exchange in pieces
                self.script[0] = (want[len(data):], reply)
                return len(data)
            raise AssertionError(f"driver wrote {bytes(data)!r}, expected {want!r}")
        self.script.pop(0)
        self.written.clear()
        self._pending += reply
        return len(data)

    def read(self, n=1):
        if not self._pending:
            time.sleep(0.001)
            return b""
        out = bytes(self._pending[:n])
        del self._pending[:n]
        return out

    @property
    def in_waiting(self):
        return len(self._pending)

    def flush(self):
        pass

    def close(self):
        self.closed = True

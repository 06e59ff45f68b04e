"""A serial-like object that checks the exact bytes a driver writes and plays replies."""
from __future__ import annotations

import time


class ScriptedSerial:
    """``script`` is a list of (bytes the driver must write, bytes the device answers).

    Each exchange's bytes must be written exactly (in one write or in pieces that add up
    to them); anything else fails at once. ``unused()`` is what the driver never wrote:
    the tests' fixture fails a test that leaves exchanges unused, unless the script says
    so with ``may_stop_early=True`` (a driver that gives up on purpose)."""

    instances: list = []

    def __init__(self, script, greeting=b"", *, may_stop_early=False):
        self.script = list(script)
        self.written = bytearray()
        self._pending = bytearray(greeting)
        self.port = "scripted"
        self.closed = False
        self.may_stop_early = may_stop_early
        ScriptedSerial.instances.append(self)

    def write(self, data):
        data = bytes(data)
        if not self.script:
            raise AssertionError(f"unexpected write {data!r}: script finished")
        want, reply = self.script[0]
        self.written += data
        got = bytes(self.written)
        if not want.startswith(got):
            raise AssertionError(f"driver wrote {got!r}, expected {want!r}")
        if got == want:
            self.script.pop(0)
            self.written.clear()
            self._pending += reply
        return len(data)

    def unused(self) -> list:
        return list(self.script)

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

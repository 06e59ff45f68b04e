"""What every command that writes a file shares: the file's writer lock held for the
command (a busy file is bad input naming its writer), SIGTERM taken like Ctrl+C, shell
words for the commands a message suggests, and durations as h:mm:ss."""
from __future__ import annotations

import contextlib
import math
import shlex
import signal
import sys
import threading
import time
from dataclasses import dataclass

from .errors import BadInput


class Terminate(BaseException):
    """SIGTERM, handled like Ctrl+C: a BaseException as KeyboardInterrupt is, so no
    ``except Exception`` that turns a library's failure into a message takes it."""


@dataclass
class Received:
    """The signals that came while a ``signals_as_exceptions`` block ran."""
    received: bool = False    # a SIGTERM came
    interrupted: bool = False  # a SIGINT (Ctrl+C) came
    lost: type | None = None   # the exception of a signal Python swallowed (raised in a __del__)

    def check_lost(self):
        """Raise the exception of a signal whose handler's exception reached nobody (it
        landed in a __del__ or a weakref callback); one a command caught and acted on (a
        watch stopped by Ctrl+C) was not lost."""
        if self.lost is not None:
            raise self.lost()

    def check(self):
        """Raise Terminate (or KeyboardInterrupt) when a SIGTERM (or a SIGINT) came: the
        handler's exception is lost when the signal lands in a weakref callback or a
        __del__ (Python can only print it there)."""
        if self.received:
            raise Terminate()
        if self.interrupted:
            raise KeyboardInterrupt()


@contextlib.contextmanager
def signals_as_exceptions():
    """SIGTERM raises Terminate and SIGINT KeyboardInterrupt in the main thread while the
    block runs, so both take the same clean path (temporary files removed, locks released,
    a scan marked interrupted). Yields a ``Received`` saying which came: raised inside h5py,
    the exception may reach us as another error, and raised in a __del__ or a weakref
    callback it reaches nobody; there Python's "Exception ignored" report is silenced (the
    record keeps the signal, and the caller's ``check`` raises it where it can act)."""
    term = Received()
    if threading.current_thread() is not threading.main_thread():   # signals reach the main thread only
        yield term
        return

    def on_term(signum, frame):
        term.received = True
        raise Terminate()

    def on_int(signum, frame):
        term.interrupted = True
        raise KeyboardInterrupt()

    def unraisable(info, _old=sys.unraisablehook):
        if isinstance(info.exc_value, (Terminate, KeyboardInterrupt)):
            term.lost = type(info.exc_value)   # the caller's check() or check_lost() raises it again
            return
        _old(info)
    old_int = signal.getsignal(signal.SIGINT)
    # a job started with Ctrl+C ignored (nohup, &) keeps it ignored; None: not Python's to restore
    take_int = old_int is not signal.SIG_IGN and old_int is not None
    old = signal.signal(signal.SIGTERM, on_term)
    if take_int:
        signal.signal(signal.SIGINT, on_int)
    old_hook, sys.unraisablehook = sys.unraisablehook, unraisable
    try:
        yield term
    finally:
        sys.unraisablehook = old_hook
        signal.signal(signal.SIGTERM, old)
        if take_int:
            signal.signal(signal.SIGINT, old_int)


@contextlib.contextmanager
def writing(path, command: str):
    """Hold the file's WriterLock for the block; a busy file is BadInput naming its writer."""
    from maps import scanfile   # here: a command that writes nothing starts without h5py
    try:
        lock = scanfile.WriterLock(path, command)
    except scanfile.ScanFileError as exc:
        raise BadInput(str(exc)) from None
    try:
        lock.__enter__()
    except scanfile.ScanFileError as exc:
        raise BadInput(str(exc)) from None
    except BaseException:   # a signal delivered as the lock was taken: released, its file removed
        lock.__exit__(None, None, None)
        raise
    try:
        yield lock
    finally:
        lock.__exit__(None, None, None)


def shell_arg(path) -> str:
    """``path`` as one shell word that no command reads as an option."""
    p = str(path)
    return shlex.quote("./" + p if p.startswith("-") else p)


def hms(s: float) -> str:
    """``s`` seconds as h:mm:ss."""
    s = int(round(s))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"


def rig_clock(stage, loadcells) -> float:
    """The rig's clock, s, which every recorded time is on: the simulated stage's and load
    cells' time (simulated seconds: what the bench would take), or on real devices the
    host's monotonic clock."""
    if not hasattr(stage, "elapsed_s"):
        return time.monotonic()
    return float(stage.elapsed_s) + float(getattr(loadcells, "elapsed_s", 0.0))


def is_terminal(stream) -> bool:
    stream = stream or sys.stderr
    return hasattr(stream, "isatty") and stream.isatty()


class Progress:
    """Progress of a scan on ``stream`` (default stderr). On a terminal, a one-line bar
    redrawn in place; otherwise (a log file, a pipe, a batch job) one plain line at each
    tenth of the points and at least every ``line_every_s`` seconds, so a log shows the
    scan is alive. The ETA is the predicted time per point until ten points of this run
    give a measured rate. ``clock``: seconds, monotonic (a test's own clock). ``bound``:
    ``total`` is an upper bound (an adaptive scan's most probes), so the count is of
    probes against it and the ETA is "at most"."""

    def __init__(self, total: int, done: int, stream=None, predicted_s_per_point: float | None = None, *,
                 line_every_s: float = 30.0, clock=time.monotonic, bound: bool = False):
        self.bound = bool(bound)
        self.unit = "probes" if bound else "points"
        self.stream = stream or sys.stderr
        self.bar = is_terminal(self.stream)
        self.total, self.done0, self.done = total, done, done
        self.predicted = predicted_s_per_point
        self.clock = clock
        self.t0 = clock()
        self._last = -math.inf if self.bar else self.t0
        self.line_every_s = line_every_s
        self._tenth = self._tenths(done)

    def _tenths(self, done: int) -> int:
        return (10 * done) // max(self.total, 1)

    def say(self, text: str):
        self.stream.write(text + "\n")
        self.stream.flush()

    def _figures(self, done: int, now: float) -> tuple[float, str]:
        n = done - self.done0
        rate = n / max(now - self.t0, 1e-9)
        per = 1.0 / rate if n >= 10 and rate > 0 else self.predicted
        eta = (self.total - done) * per if per else float("inf")
        return rate, "--:--" if not math.isfinite(eta) else ("<= " if self.bound else "") + hms(eta)

    def update(self, done: int, stiffness: float):
        self.done = done
        now = self.clock()
        k = "  -  " if not math.isfinite(stiffness) else f"{stiffness:.3f}"
        if self.bar:
            if now - self._last < 0.1 and done < self.total:
                return
            self._last = now
            rate, eta = self._figures(done, now)
            w = 30
            fill = int(w * done / max(self.total, 1))
            self.stream.write(f"\r[{'#' * fill}{'.' * (w - fill)}] {done}/{self.total} {rate:6.1f} pt/s "
                              f"ETA {eta}  k = {k} N/mm ")
            self.stream.flush()
            return
        tenth = self._tenths(done)
        if tenth == self._tenth and now - self._last < self.line_every_s:
            return
        self._tenth, self._last = tenth, now
        rate, eta = self._figures(done, now)
        count = f"{done} of at most {self.total}" if self.bound else f"{done}/{self.total}"
        self.say(f"progress: {count} {self.unit} ({100 * done / max(self.total, 1):.0f} %), "
                 f"{rate:.2f} pt/s, ETA {eta}, last k = {k.strip()} N/mm")

    def close(self):
        if self.bar:
            self.stream.write("\n")
            self.stream.flush()


class RecordingRun:
    """One run of a scan job over its open file (a discrete scan's or a sliding one's):
    ``run`` records through a ``maps.scanfile.Recorder``; any failure becomes ``reason``
    once ``retract`` has made the stage safe: Ctrl+C and SIGTERM, a hardware fault, the
    file unwritable or moved away (``moved``), a bug (``bug``, re-raised by the caller
    after the file is marked). Subclasses give ``_start(rec, stream, predicted)`` (the
    progress display, after loading what the file holds), ``_work(rec, bar)`` and
    ``retract()`` ("" or what went wrong lifting the probe)."""

    reason = None     # why the run stopped early (None: it did not)
    bug = None        # the exception of a bug, re-raised once the file is marked
    moved = None      # the file was renamed or deleted under the scan (ScanFileMoved)
    limited = False   # stopped at the force limit (on_force_limit = "stop")

    def run(self, progress_stream, predicted):
        from maps import scanfile
        from stage.errors import HardwareError
        rec = scanfile.Recorder(self.out)
        bar = None
        try:
            bar = self._start(rec, progress_stream, predicted)
            self._work(rec, bar)
        except (KeyboardInterrupt, Terminate) as exc:
            self.reason = ("interrupted by Ctrl+C" if isinstance(exc, KeyboardInterrupt) else "terminated (SIGTERM)")
            self.reason += self.retract()
        except HardwareError as exc:
            self.reason = f"hardware fault: {exc}" + self.retract()
        except OSError as exc:   # the scan file (disk full, gone): the points before are on disk
            self.reason = f"cannot write the scan file ({exc.strerror or exc})" + self.retract()
        except scanfile.ScanFileMoved as exc:
            self.moved = exc
            self.reason = str(exc) + self.retract()
        except Exception as exc:   # a bug: the stage is still made safe and the file marked
            self.bug = exc
            self.reason = f"internal error: {type(exc).__name__}: {exc}" + self.retract()
        finally:
            if bar is not None:
                bar.close()
            try:
                rec.close()
            except OSError as exc:
                self.reason = self.reason or f"cannot write the scan file ({exc.strerror or exc})"


"""What every command that writes a file shares: the file's writer lock held for the
command (a busy file is bad input naming its writer), SIGTERM taken like Ctrl+C, shell
words for the commands a message suggests, and durations as h:mm:ss."""
from __future__ import annotations

import contextlib
import shlex
import signal
import threading
from dataclasses import dataclass

from .errors import BadInput


class Terminate(Exception):
    """SIGTERM, handled like Ctrl+C."""


@dataclass
class Received:
    received: bool = False

    def check(self):
        """Raise Terminate when a SIGTERM came: the handler's exception is lost when the
        signal lands in a weakref callback or a __del__ (Python prints and drops it)."""
        if self.received:
            raise Terminate()


@contextlib.contextmanager
def sigterm_as_exception():
    """SIGTERM raises Terminate in the main thread while the block runs (then Ctrl+C and
    SIGTERM take the same clean path). Yields a record whose ``received`` says a SIGTERM
    came: raised inside h5py, the exception may reach us as another error."""
    term = Received()
    if threading.current_thread() is not threading.main_thread():   # signals reach the main thread only
        yield term
        return

    def on_term(signum, frame):
        term.received = True
        raise Terminate()
    old = signal.signal(signal.SIGTERM, on_term)
    try:
        yield term
    finally:
        signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def writing(path, command: str):
    """Hold the file's WriterLock for the block; a busy file is BadInput naming its writer."""
    from maps import scanfile   # here: a command that writes nothing starts without h5py
    try:
        lock = scanfile.WriterLock(path, command)
        lock.__enter__()
    except scanfile.ScanFileError as exc:
        raise BadInput(str(exc)) from None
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

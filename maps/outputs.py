"""One policy for every file the product writes other than a scan file's own rows (CSV,
PNG, PDF; the scan file's new versions follow it through ``scanfile``):

- ``-`` is standard output (for what can be a stream: CSV, PNG, PDF);
- a FIFO, a terminal or another character device, and the names of the process's own
  descriptors (``/dev/stdout``, ``>(gzip)``'s /dev/fd/63) are written as streams: opened
  (a descriptor: duplicated, keeping the shell's offset and append mode), written, never
  replaced, never read first; a FIFO that nobody reads is refused at once rather than
  waited on;
- a socket, a block device or a directory is refused;
- anything else is a file, reached through its symlinks (the target is written, as the
  scan files' are), written whole or not at all: a temporary file beside it made with
  O_EXCL and O_NOFOLLOW (``tempfile.mkstemp``) and a name no other writer shares,
  fsync'd and renamed over the target, removed on every way out (an error, Ctrl+C,
  SIGTERM);
- an output is never one of the command's inputs (the config it runs, the data it reads).

Errors are ``OutputError`` (a ValueError), one line naming the path.
"""
from __future__ import annotations

import contextlib
import errno
import os
import re
import stat
import sys
import tempfile
from pathlib import Path


def current_umask() -> int:
    """This process's umask, read without changing it (/proc; else set and restored)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    m = os.umask(0o022)   # no /proc: read it by setting it (and put it back at once)
    os.umask(m)
    return m


class OutputError(ValueError):
    """An output path that cannot be written (one line naming it)."""


#: names of this process's own descriptors: written through the descriptor itself (its
#: offset and append mode, as the shell opened it), never replaced by a file
_DESCRIPTOR = re.compile(r"^/(?:dev/fd|proc/self/fd)/(\d+)$")
_STD = {"/dev/stdin": 0, "/dev/stdout": 1, "/dev/stderr": 2}


def _descriptor(path) -> int | None:
    """The descriptor ``path`` names (/dev/stdout, /dev/fd/N, /proc/self/fd/N), or None."""
    text = str(path)
    if text in _STD:
        return _STD[text]
    m = _DESCRIPTOR.match(text)
    return int(m.group(1)) if m else None


@contextlib.contextmanager
def signals_deferred():
    """SIGINT and SIGTERM held back while the block runs, in the main thread: a step that
    must happen whole (a lock taken and recorded, released and its file removed; a
    temporary file made and known) is never cut in two; a signal that came meanwhile is
    delivered at the end.

    Blocking them in this thread is not enough: a signal sent to the process may land in
    another thread (numpy's BLAS pool), whose C handler still has Python run the
    handler in this one. So the Python handlers are swapped for one that only notes the
    signal too, and each signal noted is raised again once the old handlers are back."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = (signal.SIGINT, signal.SIGTERM)
    came = []
    swapped = {s: h for s in held if (h := signal.getsignal(s)) is not None}   # None: not set from Python
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    for s in swapped:
        signal.signal(s, lambda signum, frame: came.append(signum))
    try:
        yield
    finally:
        for s, h in swapped.items():
            signal.signal(s, h)
        signal.pthread_sigmask(signal.SIG_SETMASK, old)   # one that waited on this thread: delivered here
        for s in dict.fromkeys(came):
            signal.raise_signal(s)


def kind(path) -> str:
    """How ``path`` is written: "stdout" (``-``), "stream" (a FIFO, pipe or character
    device, or a name under /dev or /proc) or "file"; OutputError for what cannot be
    written at all (a socket, a block device, a directory)."""
    if str(path) == "-":
        return "stdout"
    if _descriptor(path) is not None:
        return "stream"
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise OutputError(f"{p}: cannot be written ({exc.strerror or exc})") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{p}: is a directory; give the path of the file to write")
        if stat.S_ISSOCK(st.st_mode) or stat.S_ISBLK(st.st_mode):
            what = "a socket" if stat.S_ISSOCK(st.st_mode) else "a block device"
            raise OutputError(f"{p}: is {what}; give a file name, or - for standard output")
        if stat.S_ISFIFO(st.st_mode) or stat.S_ISCHR(st.st_mode):
            return "stream"
    return "file"


def target(path) -> Path:
    """The file a write to ``path`` replaces (its symlinks followed), checked: its
    directory exists and is writable. For a stream or ``-``, ``path`` itself."""
    k = kind(path)
    if k != "file":
        return Path(path)
    t = Path(os.path.realpath(path))
    if not t.parent.is_dir():
        raise OutputError(f"{path}: directory {t.parent} does not exist")
    if not os.access(t.parent, os.W_OK):
        raise OutputError(f"{path}: cannot write in {t.parent} (read-only); write it elsewhere")
    return t


def same_file(a, b) -> bool:
    """Whether ``a`` and ``b`` name one existing file (symlinks and hard links too)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _identity(path):
    """(st_dev, st_ino) of what a write to ``path`` reaches: the file, or for ``-`` and a
    descriptor's name the open file behind the descriptor; None when there is none yet."""
    try:
        if str(path) == "-":
            return _key(os.fstat(sys.stdout.fileno()))
        fd = _descriptor(path)
        return _key(os.fstat(fd) if fd is not None else os.stat(path))
    except (OSError, ValueError, AttributeError):   # nothing there yet; a stdout without a descriptor
        return None


def _key(st):
    return (st.st_dev, st.st_ino)


def refuse_inputs(path, inputs: dict) -> None:
    """OutputError when the output ``path`` is one of ``inputs`` ({what: path or None}):
    a command never writes over what it reads (``scan cfg.toml -o cfg.toml --force``, a
    hard link to it, or ``report s.h5 -o - 1<>s.h5``: standard output or a descriptor
    opened on the input)."""
    out = _identity(path)
    for what, p in inputs.items():
        if p is None or str(p) == "-":
            continue
        same = out is not None and out == _identity(p)
        if same or (str(path) != "-" and Path(os.path.realpath(path)) == Path(os.path.realpath(p))):
            raise OutputError(f"{path}: is {what}, which this command reads; give the output another name")


def _open_stream(path):
    """A FIFO or device opened for writing (O_NONBLOCK first: a FIFO nobody reads is
    ENXIO at once, not a wait forever; then blocking, as a writer expects); a name of
    one of this process's descriptors, that descriptor (duplicated)."""
    fd = _descriptor(path)
    if fd is not None:
        try:
            return os.fdopen(os.dup(fd), "wb")
        except OSError as exc:
            raise OutputError(f"{path}: cannot be written ({exc.strerror or exc})") from None
    try:
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK | os.O_NOCTTY)
    except OSError as exc:
        if exc.errno == errno.ENXIO:
            raise OutputError(f"{path}: is a FIFO that no process is reading; start its reader first") from None
        raise OutputError(f"{path}: cannot be written ({exc.strerror or exc})") from None
    os.set_blocking(fd, True)
    return os.fdopen(fd, "wb")


@contextlib.contextmanager
def open_output(path, *, mode_of=None):
    """A binary file object to write ``path``'s new content to; on a clean exit of the
    block it is in place (a file renamed over the target atomically; a stream flushed);
    on any other exit a file's temporary is removed and the target is as it was.

    ``mode_of``: keep this existing file's permission bits (default the target's own, or
    0666 less the umask for a new file)."""
    k = kind(path)
    if k == "stdout":
        out = sys.stdout.buffer if hasattr(sys.stdout, "buffer") else None
        if out is None:   # a text stream (a test's capture): bytes as latin-1 round-trip
            yield _TextBytes(sys.stdout)
        else:
            yield out
            out.flush()
        return
    if k == "stream":
        fh = _open_stream(path)
        try:
            yield fh
        finally:
            try:
                fh.close()
            except BrokenPipeError:
                pass
        return
    t = target(path)
    for stale in stale_temps(t.parent, f".{t.name}."):
        with contextlib.suppress(OSError):
            stale.unlink()
    with atomic_file(t, prefix=f".{t.name}.palpation-{os.getpid()}-", mode_of=mode_of) as tmp:
        with open(tmp, "wb") as fh:
            yield fh


@contextlib.contextmanager
def atomic_file(target: Path, *, prefix: str, mode_of=None, keep_owner: bool = False, before_rename=None):
    """The one way a file is replaced whole: yields a new, empty, unique temporary file
    beside ``target`` (``prefix`` + random, made with O_EXCL and O_NOFOLLOW by mkstemp)
    for the caller to fill; on a clean exit of the block it is ``install``-ed over
    ``target``; on any other exit (an error, Ctrl+C, SIGTERM) it is removed and
    ``target`` is as it was. Every writer of a figure, a CSV, a PDF and the scan file
    goes through here, so each has the same guarantees."""
    tmp = None
    try:
        with signals_deferred():   # made and named together: a signal never strands it
            fd, name = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=target.parent)
            os.close(fd)
            tmp = Path(name)
        yield tmp
        install(tmp, target, mode_of=mode_of, keep_owner=keep_owner, before_rename=before_rename)
    finally:
        if tmp is not None and os.path.lexists(tmp):
            os.unlink(tmp)


def install(tmp: Path, target: Path, *, mode_of=None, keep_owner: bool = False, before_rename=None) -> None:
    """Give the finished file ``tmp`` the name ``target``: the permission bits of
    ``mode_of`` (default the target's own; 0666 less the umask for a new file) and, with
    ``keep_owner``, its owner where allowed; its data fsync'd; then renamed over the
    target with SIGINT and SIGTERM held back (``before_rename(tmp)`` first, in the same
    window: the scan file's lock moves with its name), and the directory fsync'd."""
    try:
        st = os.stat(mode_of or target)
    except OSError:
        st = None
    os.chmod(tmp, stat.S_IMODE(st.st_mode) if st is not None else 0o666 & ~current_umask())
    if keep_owner and st is not None:
        with contextlib.suppress(PermissionError):
            os.chown(tmp, st.st_uid, st.st_gid)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    with signals_deferred():
        if before_rename is not None:
            before_rename(tmp)
        os.replace(tmp, target)
    fsync_directory(target)


def fsync_directory(path: Path) -> None:
    """fsync the directory holding ``path`` (a rename is durable once its directory is);
    best effort: some file systems refuse it."""
    with contextlib.suppress(OSError):
        fd = os.open(Path(path).parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def stale_temps(directory: Path, prefix: str):
    """Temporary files ``<prefix>palpation-<pid>-<random>.tmp`` in ``directory`` whose
    writer (a process of this host) is gone: a kill -9's leftovers, nobody else's."""
    for tmp in Path(directory).glob(f"{prefix}palpation-*-*.tmp"):
        pid = tmp.name[len(prefix) + len("palpation-"):].split("-", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            yield tmp
        except OSError:   # alive, someone else's
            pass


class _TextBytes:
    """Bytes written to a text stream that has no buffer (an in-process test's stdout)."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, b):
        self.stream.write(bytes(b).decode("utf-8", "replace"))
        return len(b)

    def flush(self):
        self.stream.flush()

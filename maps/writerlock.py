"""Ownership of a scan file: ``WriterLock``, the exclusive right to write one for a
command's whole run, held as two kernel locks that die with their process (a POSIX lock
on ``<file>.lock``, which names the holder, and an open-file-description lock on the
file itself, moved to each new version of it); ``writer`` says who holds one, asked
without taking it."""
from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import stat
import struct
from datetime import datetime, timezone
from pathlib import Path

from . import outputs
from .scanerrors import FileBusy, ScanFileError
from .outputs import current_umask
from .scanpath import resolve, stale_temps, write_hint


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def relock(target: Path, tmp) -> None:
    """The lock this process holds on ``target`` moves to the new inode before it takes
    the name (never one without the other)."""
    held = _HELD.get(target)
    if held is not None:
        held.relock(tmp)


def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


#: struct flock (Linux, 64-bit off_t): l_type, l_whence, l_start, l_len, l_pid
_FLOCK = "hhqqi4x"
#: open-file-description locks (Linux): owned by one open file, so h5py or a Recorder
#: opening and closing the same file in this process never drops them
_OFD_SETLK = getattr(fcntl, "F_OFD_SETLK", None)
_OFD_GETLK = getattr(fcntl, "F_OFD_GETLK", None)
#: this process's WriterLocks by target (the kernel's locks are per process too)
_HELD: dict = {}


def _flock(kind) -> bytes:
    return struct.pack(_FLOCK, kind, os.SEEK_SET, 0, 0, 0)


def _write_locked_elsewhere(fd, ofd: bool) -> bool:
    """Whether another process (another open file, for ``ofd``) holds a lock on ``fd``'s
    file: asked, not taken, so a look never blocks a writer, and read-only will do."""
    cmd = _OFD_GETLK if ofd else fcntl.F_GETLK
    if cmd is None:
        return False
    got = fcntl.fcntl(fd, cmd, _flock(fcntl.F_WRLCK))
    return struct.unpack(_FLOCK, got)[0] != fcntl.F_UNLCK


class WriterLock:
    """Exclusive right to write a scan file, for one command's whole run.

    Two locks, both released by the kernel when their process ends, however it ends (so
    a lock left by a dead writer, a previous boot or a crashed host is no lock at all):

    - a POSIX record lock (``fcntl.lockf``, which NFS passes between hosts too) on
      ``<target>.lock``, which holds who took it (pid, host, command, since when);
    - a lock on the scan file itself (an open-file-description lock, on Linux), which
      goes with the file when it is renamed or reached by a hard link: a second writer
      under another name is refused too. It is moved to each new version of the file
      (``relock``) before that version takes the name.

    Entering also removes the temporary files this file's dead writers left beside it.
    """

    def __init__(self, path, command: str):
        self.target = resolve(path)
        self.lock_path = self.target.with_name(self.target.name + ".lock")
        self.command = command
        self._fd = None
        self._data_fd = None

    def __enter__(self):
        with outputs.signals_deferred():   # taken whole or not at all: no lock file a signal strands
            return self._enter()

    def _enter(self):
        if self.target in _HELD:
            raise FileBusy(f"{self.target}: is already being written by this process")
        for _ in range(10):
            try:   # never through a symlink, never waiting on a FIFO
                fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK,
                             0o666 & ~current_umask())
            except OSError as exc:
                if exc.errno == errno.ELOOP:
                    raise ScanFileError(f"{self.lock_path}: is a symlink; palpation's lock file is never followed: "
                                        "remove it (no palpation command makes one)") from None
                raise ScanFileError(f"{self.target}: cannot write beside it ({self.lock_path}: "
                                    f"{exc.strerror}); write the scan file somewhere writable") from None
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                os.close(fd)
                raise ScanFileError(f"{self.lock_path}: is not a regular file (a FIFO, socket or device); "
                                    "palpation keeps its lock there: move it away")
            try:
                fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EACCES, errno.EAGAIN):
                    os.close(fd)
                    raise
                holder = _read_holder(fd)
                os.close(fd)
                raise FileBusy(f"{self.target}: is being written by {holder}; wait for it to finish "
                               "or stop it (Ctrl+C) first") from None
            try:   # the lock file may have been removed and made anew while we waited
                same = os.fstat(fd).st_ino == os.stat(self.lock_path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        else:
            raise FileBusy(f"{self.target}: its lock file keeps changing; another writer is starting")
        if not _is_holder_record(os.pread(fd, 4096, 0)):
            os.close(fd)
            raise ScanFileError(f"{self.lock_path}: exists and is not a palpation lock file; move it away "
                                "(palpation keeps the name of who writes the scan file there)")
        self._fd = fd
        try:
            if self.target.exists():
                self.relock(self.target)
        except BaseException:
            self._release()
            raise
        info = {"pid": os.getpid(), "host": socket.gethostname(), "boot_id": _boot_id(), "since": now_iso(),
                "command": self.command}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode(), 0)
        except OSError as exc:   # a full disk: no lock file is left behind (empty, it would name nobody)
            self._release()
            raise ScanFileError(f"{self.target}: cannot write its lock file {self.lock_path.name} "
                                f"({exc.strerror or exc}); {write_hint(exc)}") from None
        _HELD[self.target] = self
        for stale in stale_temps(self.target):
            try:
                stale.unlink()
            except OSError:
                pass
        return self

    def relock(self, path) -> None:
        """Hold the file-identity lock on ``path`` (the file, or its next version) instead."""
        try:
            fd = os.open(path, os.O_RDWR)
            kind = fcntl.F_WRLCK
        except PermissionError:   # a read-only file, replaced (not written) by a rewrite
            fd = os.open(path, os.O_RDONLY)
            kind = fcntl.F_RDLCK
        if _OFD_SETLK is not None:
            try:
                fcntl.fcntl(fd, _OFD_SETLK, _flock(kind))
            except OSError as exc:
                os.close(fd)
                if exc.errno not in (errno.EACCES, errno.EAGAIN):
                    raise
                raise FileBusy(f"{self.target}: is being written by another process under another name "
                               "(the file was renamed while scanning, or is a hard link); wait for it to "
                               "finish or stop it first") from None
        if self._data_fd is not None:
            os.close(self._data_fd)
        self._data_fd = fd

    def _release(self):
        for attr in ("_data_fd", "_fd"):
            fd = getattr(self, attr)
            if fd is not None:
                if attr == "_fd":
                    try:
                        os.unlink(self.lock_path)   # while still holding it; waiters check the inode
                    except OSError:
                        pass
                os.close(fd)
                setattr(self, attr, None)

    def __exit__(self, *exc):
        with outputs.signals_deferred():
            if _HELD.get(self.target) is self:
                del _HELD[self.target]
            self._release()
        return False


def _is_holder_record(raw: bytes) -> bool:
    """Empty (new) or a holder record of ours."""
    if not raw.strip():
        return True
    try:
        info = json.loads(raw.decode())
    except (UnicodeDecodeError, ValueError):
        return False
    return isinstance(info, dict) and {"pid", "command"} <= set(info)


def _read_holder(fd) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
        return (f"pid {info.get('pid', '?')} on {info.get('host', '?')} ({info.get('command', '?')}, "
                f"since {info.get('since', '?')})")
    except (OSError, ValueError, AttributeError):
        return "another process"


def writer(path) -> str | None:
    """Who holds the write lock of ``path`` now (a description), or None. Only asks the
    kernel (F_GETLK): a read-only look, which never holds up a writer."""
    try:
        target = Path(os.path.realpath(path))
    except OSError:
        return None
    lock_path = target.with_name(target.name + ".lock")
    for where, ofd in ((lock_path, False), (target, True)):
        try:
            fd = os.open(where, os.O_RDONLY)
        except OSError:
            continue          # no lock file: no writer by this name (every writer makes one)
        try:
            if _write_locked_elsewhere(fd, ofd):
                return _read_holder(fd) if not ofd else "another process, under another name"
        except OSError:
            pass
        finally:
            os.close(fd)
    return None

"""Where a scan file is written: the path resolved to the regular file a write
replaces (a symlink's target), the disk's room and the file-size limit checked before
anything is written, how to fix a failed write, and the names of the writers'
temporary files."""
from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

from . import outputs
from .scanerrors import ScanFileError


def resolve(path) -> Path:
    """The file a write to ``path`` replaces: the symlink's target, checked to be a
    regular file or not yet there, in a directory that exists."""
    p = Path(path)
    if str(path) == "":
        raise ScanFileError("the output path is empty: give a file name such as scan.h5")
    try:
        k = outputs.kind(path)
    except outputs.OutputError as exc:
        raise ScanFileError(str(exc)) from None
    if k != "file":   # - , /dev/stdout, a FIFO: a scan file is written in place as it grows
        raise ScanFileError(f"{p}: is {'standard output' if k == 'stdout' else 'not a regular file (a device or pipe)'}; "
                            "a scan file is HDF5, written in place as it grows: give a file name such as scan.h5")
    target = Path(os.path.realpath(p))
    if target.exists() and not target.is_file():
        kind = "a directory" if target.is_dir() else "not a regular file (a device, pipe or socket)"
        raise ScanFileError(f"{p}: is {kind}; give the path of a scan file")
    if not target.parent.is_dir():
        raise ScanFileError(f"{p}: directory {target.parent} does not exist")
    return target


def check_space(path, need_bytes: int, *, file_bytes: int | None = None) -> None:
    """Refuse (OSError ENOSPC / EFBIG) writes of ``need_bytes`` that the file system's
    free space cannot hold, or a file of ``file_bytes`` (default: all of it) over the
    file-size limit (``ulimit -f``)."""
    import resource
    target = Path(path)
    file_bytes = need_bytes if file_bytes is None else file_bytes
    free = shutil.disk_usage(target.parent).free
    if need_bytes > free:
        raise OSError(errno.ENOSPC, f"needs {need_bytes / 1e6:.1f} MB, {free / 1e6:.1f} MB free on "
                                    f"{target.parent}: free some space or write elsewhere")
    soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if soft != resource.RLIM_INFINITY and file_bytes > soft:
        raise OSError(errno.EFBIG, f"needs a {file_bytes / 1e6:.1f} MB file, over the file-size limit "
                                   f"of {soft / 1e6:.1f} MB (ulimit -f)")


def write_hint(exc: OSError) -> str:
    """How to fix a failed write, by its errno (nothing was changed: every write here is
    a temporary file renamed into place)."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return "free some space on that disk, or write elsewhere; nothing was changed"
    if exc.errno == errno.EFBIG:
        return "raise the file-size limit (ulimit -f), or write elsewhere; nothing was changed"
    if exc.errno == errno.EROFS:
        return "the file system is read-only: write elsewhere; nothing was changed"
    return "nothing was changed"


def temp_prefix(target: Path) -> str:
    return f"{target.name}.palpation-{os.getpid()}-"


def stale_temps(target: Path):
    """Temporary files of ``target`` left by writers of this host that are gone (named
    ``<file>.palpation-<pid>-<random>.tmp``: nobody else's file matches)."""
    return outputs.stale_temps(target.parent, f"{target.name}.")

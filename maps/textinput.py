"""Reading a user's text input (a CSV) once, whatever the path is: a regular file, a
pipe (``<(zcat records.csv.gz)``), a FIFO or /dev/stdin. Nothing is sniffed and read
again (a pipe gives its bytes once), the size is bounded before it is held, and every
way the bytes can be wrong is one error naming the file."""
from __future__ import annotations

import os
import stat
from pathlib import Path

#: the largest text input read, bytes: far above any probing record (a 1 mm raster of a
#: 100 x 100 mm field at 100 steps a point is ~60 MB), far below this machine's memory
MAX_TEXT_BYTES = 1 << 30

#: the first bytes of every HDF5 file (a scan file given where a CSV belongs)
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def read_input(path, *, what: str = "a CSV", error=ValueError, max_bytes: int = MAX_TEXT_BYTES) -> tuple[bytes, str]:
    """The bytes of ``path`` and their text (UTF-8, a leading BOM dropped), read in one pass.

    Parameters
    ----------
    path : str or Path
        A regular file, or a stream (FIFO, pipe, character device) read to its end.
    what : str
        What the file should be, for the messages ("a probing CSV").
    error : type
        The exception raised (a ValueError subclass), with one line naming ``path``.
    max_bytes : int
        Refused above this size, before more than it is read.
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise error(f"{p}: no such file") from None
    except OSError as exc:
        raise error(f"{p}: cannot read it ({exc.strerror or exc})") from None
    if stat.S_ISDIR(st.st_mode):
        raise error(f"{p}: is a directory, not {what}")
    if stat.S_ISSOCK(st.st_mode) or stat.S_ISBLK(st.st_mode):
        raise error(f"{p}: is a {'socket' if stat.S_ISSOCK(st.st_mode) else 'block device'}, not {what}")
    if stat.S_ISREG(st.st_mode) and st.st_size > max_bytes:
        raise error(f"{p}: is {st.st_size / 2**20:.0f} MiB, over the {max_bytes / 2**20:.0f} MiB a text input "
                    "may be; split it")
    try:
        with open(p, "rb") as fh:
            raw = fh.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"{p}: cannot read it ({exc.strerror or exc})") from None
    if len(raw) > max_bytes:
        raise error(f"{p}: holds more than the {max_bytes / 2**20:.0f} MiB a text input may be; split it")
    if raw.startswith(HDF5_SIGNATURE):
        raise error(f"{p}: is an HDF5 file (a scan file?), not {what}")
    try:
        return raw, raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise error(f"{p}: is not UTF-8 text (line {line}, byte {exc.start}); re-save it as UTF-8") from None

"""What can be wrong with a scan file, as exceptions: each message names the file and
the problem (``ScanFileError`` and its kinds), and ``ScanFileWarning`` for damage worked
around."""
from __future__ import annotations

from pathlib import Path


class ScanFileError(ValueError):
    """A file that is not a readable scan file; the message names the file and the problem."""


class FileBusy(ScanFileError):
    """Another live process is writing the file."""


class ScanFileMoved(ScanFileError):
    """The scan file was renamed or deleted under a running scan. ``where`` is the file
    that now holds every finished point (its new name, or the copy restored in its
    place), or None."""

    def __init__(self, message: str, where: Path | None):
        super().__init__(message)
        self.where = where


class ScanFileWarning(UserWarning):
    """Something in the file was damaged and has been worked around (the message says how)."""

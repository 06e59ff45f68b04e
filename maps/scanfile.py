"""The scan file: one NeXus-compatible HDF5 file per scan, and every read and write of it.

Layout (``/entry@format_version`` = 4): ``/entry`` (NXentry: status, start_time,
end_time, program_name, config), ``/entry/instrument`` (NXinstrument: the robot, the
probing configuration, the stage and the load cells), ``/entry/sample`` (NXsample),
``/entry/samples`` (one row per planned point, and the ``journal``), ``/entry/map`` and
``/entry/surface`` (NXdata), ``/entry/inclusions`` (the current detections) and
``/entry/detection_runs`` (the earlier ones), ``/entry/sim``. Nothing else in the
project touches HDF5.

Every dataset with a physical unit has ``@units``, one unit a parser (pint, UDUNITS)
reads: "N", "N*mm", "N/mm", "mm", "mm^2", "N*mm^2", "s", "MPa", "kPa", "degree", "mm/min", "Bd".
Counts, indices, flags, modes and unit vectors carry none.

Format 2 (before the instrument and sample groups) stored the sensed wrench as one
(n, 6) dataset ``wrench`` with units "N; N*mm"; format 3 stores ``force`` (n, 3) N and
``moment`` (n, 3) N*mm. Format 2 files are still read (their wrench split into the
two), resumed (their rows written in their own layout), mapped and exported. Format 4
adds each ramp's contact mechanics (``MECHANICS_FIELDS``: the Hertz modulus, its error,
the fitted contact point, the stiffness's span); a format 2 or 3 file reads them as NaN
and is resumed in its own layout. Format 5 adds each hold's stress relaxation
(``RELAXATION_FIELDS``: the relaxation time, its error, the relaxed-to-instant modulus
ratio and the relaxed modulus); older files read them as NaN the same way.

Every dataset has a ``description`` (``maps.schema``); strings are variable-length
UTF-8; ``/entry/config_resolved`` holds every key of the config that ran beside the
user's ``/entry/config``; ``/entry/detection_runs`` keeps every earlier detection. These
add to format 5 (a reader that knows none of them reads the file as before).

Durability. The file is created whole, with every planned grid point's row already
allocated (contiguous datasets, flags = 0 "pending"), in a temporary file that is
fsync'd and renamed into place. While the scan runs the HDF5 structure is never
touched: each finished point is written with one ``os.pwrite`` as one row of
``/entry/samples/journal`` (a structured row: all its values and a CRC-32 of them), then
``fdatasync``; the per-field datasets are filled from the same values every few dozen
points. A ``kill -9`` or power cut at any moment therefore leaves a valid HDF5 file in
which every finished point is in the journal; readers and ``--resume`` fill the fields
from it. Changes of structure (status, the map, detections) are made on a copy that
replaces the file atomically. (A plain h5py resize + flush + fsync per point is about as
fast, but it rewrites HDF5 metadata on every point, so a crash in the middle of one can
leave the whole file unreadable; the journal never can.)

Ownership. Every command that writes holds ``WriterLock`` for its whole run: a POSIX
lock on ``<file>.lock`` beside it, which the kernel releases when its process ends (or
the machine reboots), so a writer that is gone can never block the next one, and a live
one is named (pid, host, command, since when).

Integrity. Metadata is written in the HDF5 1.10 format, whose superblock, object headers
and B-trees carry checksums: a flipped byte there is an error, not a crash. The datasets
written whole (strings, the maps, the detections, the grid) carry a ``crc32`` attribute
of their bytes; journal rows carry their own. Readers check every dataset's type, shape
and checksum and report the first damaged one (``ScanFileError``, one line); a field
value that disagrees with its journal row is replaced by the journal's, with a warning.

The path. Only regular files are replaced (a symlink's target is what gets replaced);
an existing file keeps its mode and owner, a new one honours the umask; the space (and
the file-size limit) a write needs is checked before anything is written.
"""
from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import stat
import tempfile
import warnings
import zlib
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np

from . import outputs
from .outputs import current_umask
# the file's errors, its path and its writer's lock have modules of their own; they are
# part of this module's interface too (__all__: scanfile.ScanFileError, scanfile.WriterLock)
from .scanerrors import FileBusy, ScanFileError, ScanFileMoved, ScanFileWarning
from .scanpath import check_space, resolve, temp_prefix, write_hint
from .schema import attr_text, describe
from .writerlock import WriterLock, now_iso, relock, writer

__all__ = ["MEASURED", "BASELINE_REUSED", "FORCE_LIMIT", "SATURATED", "NO_CONTACT", "UNFIT", "RELAX_UNRESOLVED",
           "FLAG_NAMES", "FORMAT_VERSION", "READABLE_VERSIONS", "SLIDING_FIELDS", "MECHANICS_FIELDS",
           "RELAXATION_FIELDS", "STREAM_DTYPE", "sample_fields", "WRITTEN", "written_fields", "journal_dtype",
           "Status", "new_temp", "publish", "estimated_size", "create", "write_description", "read_description",
           "journal_row", "journal_valid", "Recorder", "rewrite", "copy", "set_status", "store_results",
           "MAP_LAYERS", "write_map", "write_surface", "write_inclusions", "DETECTION_RUNS", "retire_inclusions",
           "detection_runs", "read_inclusions", "detection_signal", "read_parameters", "read_detection_noise",
           "load_map", "load_surface", "Samples", "is_usable", "open_checked", "read_samples", "read_stream",
           "read_meta", "RECORD_FIELDS", "is_hdf5", "write_records", "SLIDING_RECORD_FIELDS",
           "write_sliding_records", "read_sliding_records", "read_source", "read_records", "describe_status",
           # from its neighbours
           "FileBusy", "ScanFileError", "ScanFileMoved", "ScanFileWarning", "check_space", "resolve", "write_hint",
           "WriterLock", "now_iso", "writer"]

# Row flags
MEASURED = 1          # the row holds a finished point
BASELINE_REUSED = 2   # tau_free is the run's single baseline, not this point's own
FORCE_LIMIT = 4       # the normal force exceeded probe.max_force_n; the probe retracted
SATURATED = 8         # a load-cell reading hit full scale
NO_CONTACT = 16       # the normal force never rose above the noise: the probe met no surface
UNFIT = 32            # the force-depth points give no line: too few, a gap (a silent line), or no rise
RELAX_UNRESOLVED = 64  # the hold's relaxation was not resolved (too short to tell, no decay above the noise)

FLAG_NAMES = {MEASURED: "measured", BASELINE_REUSED: "baseline_reused", FORCE_LIMIT: "force_limit",
              SATURATED: "saturated", NO_CONTACT: "no_contact", UNFIT: "unfit",
              RELAX_UNRESOLVED: "relax_unresolved"}

#: the layout version written to /entry@format_version
FORMAT_VERSION = 5
#: the layout versions read (2: the wrench as one (n, 6) dataset; 3: no mechanics fields;
#: 4: no relaxation fields)
READABLE_VERSIONS = (2, 3, 4, 5)
#: HDF5 1.10 file format: checksummed superblock, object headers and B-trees
_LIBVER = ("v110", "latest")


#: /entry/samples datasets of a sliding scan beyond a discrete scan's (one row per ramp)
SLIDING_FIELDS = {
    "position": ((3,), "<f8", "mm", "where the estimate was taken: stage X, Y of its readings in contact, and the "
                                    "surface's stage Z there"),
    "stiffness_std": ((), "<f8", "N/mm", "standard deviation of the stiffness (the contact-point fit's)"),
    "surface_std": ((), "<f8", "mm", "standard deviation of surface_z (the contact-point fit's)"),
}

#: /entry/samples datasets of layout 4 on, of every strategy: the contact mechanics of each
#: force-depth ramp (``maps.contact``); NaN where a point has none (a fixed-surface probe,
#: a sliding estimate, a ramp the contact model does not explain: see ``flags``)
MECHANICS_FIELDS = {
    "modulus": ((), "<f8", "kPa", "Young's modulus E of the Hertz fit with the contact point free"),
    "modulus_std": ((), "<f8", "kPa", "standard error of the modulus"),
    "contact_z": ((), "<f8", "mm", "stage Z of the Hertz fit's contact point"),
    "stiffness_span": ((), "<f8", "mm", "the depth span after contact that the stiffness slope was fitted over"),
}

#: /entry/samples datasets of layout 5 on: the stress relaxation of each hold at full depth
#: (``maps.relaxation``, with ``[probe] hold_s`` > 0); NaN where a point has none (no hold,
#: or a relaxation not resolved: flag ``relax_unresolved``)
RELAXATION_FIELDS = {
    "relax_time": ((), "<f8", "s", "relaxation time tau of the standard linear solid fitted to the hold"),
    "relax_time_std": ((), "<f8", "s", "standard error of the relaxation time"),
    "relaxed_ratio": ((), "<f8", None, "relaxed over instantaneous modulus, E_inf / E_0, of the standard linear solid"),
    "relaxed_modulus": ((), "<f8", "kPa", "relaxed Young's modulus E_inf: the ramp's Hertz fit as the standard linear "
                                          "solid of the hold answers it"),
}

#: one reading of a sliding scan's stream (/entry/stream/readings), with a CRC-32 of the
#: bytes before it: each ramp's readings are written with one pwrite before its row
STREAM_DTYPE = np.dtype([("t_s", "<f8"), ("position", "<f8", (3,)), ("velocity", "<f8", (3,)), ("tau", "<f8", (3,)),
                         ("tau_free", "<f8", (3,)), ("followed_z", "<f8"), ("noise_n", "<f8"), ("line", "<i4"),
                         ("ramp", "<i4"), ("crc32", "<u4")])


def sample_fields(depth_steps: int = 1, version: int = FORMAT_VERSION, sliding: bool = False) -> dict:
    """The /entry/samples datasets of a file (layout ``version``) whose points have
    ``depth_steps`` force-depth points each (``sliding``: a sliding scan's, one row per
    ramp, with ``SLIDING_FIELDS``): {name: (trailing shape, dtype, units, description)}."""
    k = int(depth_steps)
    if version == 2:
        wrench = {"wrench": ((6,), "<f8", "N; N*mm", "sensed wrench [f; m] in BDS at full indentation")}
    else:
        wrench = {"force": ((3,), "<f8", "N", "sensed force f in BDS at full indentation"),
                  "moment": ((3,), "<f8", "N*mm", "sensed moment m in BDS at full indentation")}
    return {
        "index": ((), "<i8", None, "grid index in plan order"),
        "x": ((), "<f8", "mm", "stage X of the point"),
        "y": ((), "<f8", "mm", "stage Y of the point"),
        "time": ((), "<f8", "s", "when the point finished, s on the rig's clock (simulated seconds on the simulated rig), continued across resumed runs: what the bench takes"),
        "tau_free": ((3,), "<f8", "N", "free-space actuator forces (mean)"),
        "tau_contact": ((3,), "<f8", "N", "actuator forces at full indentation (mean)"),
        **wrench,
        "normal_force": ((), "<f8", "N", "f . n at full indentation, positive when the tissue pushes back"),
        "stiffness": ((), "<f8", "N/mm", "slope of normal force over indentation (fixed surface: force / depth)"),
        "flags": ((), "<u4", None, "bit 0 measured, 1 baseline reused, 2 force limit, 3 saturated, 4 no contact, "
                                   "5 unfit" + (", 6 relaxation unresolved" if version >= 5 else "")),
        "surface_z": ((), "<f8", "mm", "stage Z of the surface (surface search): where the force-depth line meets zero "
                                       "force, or the Hertz fit's contact point where Hertz explains the ramp better"),
        "depths": ((k,), "<f8", "mm", "indentation of each force-depth point, from the contact"),
        "forces": ((k,), "<f8", "N", "normal force of each force-depth point"),
        "fit_rms": ((), "<f8", "N", "rms residual of the force-depth line"),
        **(MECHANICS_FIELDS if version >= 4 else {}),
        **(RELAXATION_FIELDS if version >= 5 else {}),
        **(SLIDING_FIELDS if sliding else {}),
    }


#: the fields a finished point writes (index, x and y are fixed at creation)
WRITTEN = ("time", "tau_free", "tau_contact", "force", "moment", "normal_force", "stiffness", "flags", "surface_z",
           "depths", "forces", "fit_rms")
_FIXED = ("index", "x", "y")


def written_fields(version: int = FORMAT_VERSION, sliding: bool = False) -> tuple:
    """The fields a finished point writes in a file of layout ``version``, in journal order."""
    if version == 2:   # the wrench where force and moment are now
        return ("time", "tau_free", "tau_contact", "wrench") + WRITTEN[WRITTEN.index("moment") + 1:]
    mech = (tuple(MECHANICS_FIELDS) if version >= 4 else ()) + (tuple(RELAXATION_FIELDS) if version >= 5 else ())
    return WRITTEN + mech + (tuple(SLIDING_FIELDS) if sliding else ())


def journal_dtype(depth_steps: int = 1, version: int = FORMAT_VERSION, sliding: bool = False) -> np.dtype:
    """One journal row: the point's position, every written field, and a CRC-32 of the
    bytes before it (packed, little-endian: the row is the unit of a durable write)."""
    f = sample_fields(depth_steps, version, sliding)
    cols = [("x", "<f8"), ("y", "<f8")] + [(n, f[n][1], f[n][0]) for n in written_fields(version, sliding)] + \
        [("crc32", "<u4")]
    return np.dtype(cols)


def _to_version(vals: dict, version: int) -> dict:
    """A point's values (force and moment) in the field names of layout ``version``."""
    if version != 2:
        return vals
    out = {k: v for k, v in vals.items() if k not in ("force", "moment")}
    out["wrench"] = np.concatenate([np.asarray(vals["force"], float).reshape(3),
                                    np.asarray(vals["moment"], float).reshape(3)])
    return out


def _layout_version(dtype: np.dtype) -> int:
    """The layout version whose journal rows have ``dtype``'s fields."""
    if "wrench" in dtype.names:
        return 2
    return 5 if "relax_time" in dtype.names else 4 if "modulus" in dtype.names else 3


def _from_version(data: dict, version: int) -> dict:
    """Per-field arrays of a layout ``version`` file in the current names (a format 2
    wrench split into force and moment; before format 4, NaN mechanics; before 5, NaN
    relaxation)."""
    out = dict(data)
    if version == 2 and "wrench" in out:
        w = out.pop("wrench")
        out["force"], out["moment"] = w[..., :3].copy(), w[..., 3:].copy()
    if version < 4:
        n = len(out["flags"])
        for name in MECHANICS_FIELDS:
            out[name] = np.full(n, np.nan)
    if version < 5:
        n = len(out["flags"])
        for name in RELAXATION_FIELDS:
            out[name] = np.full(n, np.nan)
    return out


class Status(str, Enum):
    """A scan's state, as ``/entry/status`` holds it: running, complete, or interrupted
    (stored as "interrupted: <why>", ``Status.interrupted(why)``). A str, so the stored
    text compares with it: ``meta["status"] == Status.COMPLETE``."""

    RUNNING = "running"
    COMPLETE = "complete"
    INTERRUPTED = "interrupted"

    @classmethod
    def of(cls, text: str) -> "Status":
        """The state of a stored status text (``ValueError`` for one no version wrote)."""
        return cls(str(text).split(":", 1)[0].strip())

    @staticmethod
    def interrupted(why: str) -> str:
        """The stored text of a scan interrupted because of ``why`` ("interrupted by
        Ctrl+C" is stored "interrupted: by Ctrl+C", not the word twice)."""
        why = str(why)
        if why.startswith(Status.INTERRUPTED.value + " "):
            why = why[len(Status.INTERRUPTED.value) + 1:]
        return f"{Status.INTERRUPTED.value}: {why}"

    def __str__(self) -> str:
        return self.value


def _h5():
    import h5py
    return h5py


def _damaged(path, what: str, exc: BaseException | None = None) -> ScanFileError:
    why = f" ({str(exc).splitlines()[0]})" if exc is not None and str(exc) else ""
    return ScanFileError(f"{path}: {what}{why}: the file is damaged")


# -- checksummed datasets ------------------------------------------------------------------

def _crc_of(data: np.ndarray) -> int:
    if data.dtype == object:   # variable-length strings: their UTF-8 bytes, NUL-separated
        return zlib.crc32(b"\0".join(v.encode("utf-8") if isinstance(v, str) else bytes(v) for v in data.ravel()))
    return zlib.crc32(np.ascontiguousarray(data).tobytes())


def _put(group, name: str, data, *, units: str | None = None, long_name: str | None = None, **kw):
    """A dataset written whole, with the CRC-32 of its bytes as @crc32."""
    if name in group:
        del group[name]
    data = np.asarray(data)
    ds = group.create_dataset(name, data=data, **kw)
    ds.attrs["crc32"] = np.uint32(_crc_of(data))
    if units:
        ds.attrs["units"] = units
    if long_name:
        ds.attrs["long_name"] = long_name
    return ds


def _put_str(group, name: str, text: str):
    """A string as a variable-length UTF-8 scalar dataset (what NeXus readers, HDFView
    and h5dump show as text; h5py gives its bytes, ``ds.asstr()[()]`` its str), with the
    CRC-32 of its UTF-8 bytes. Earlier files hold fixed-length UTF-8 strings, read the
    same way (so the format's version is unchanged: either reader reads either)."""
    text = str(text)   # (a Status is a str; its value is what is stored)
    b = text.encode("utf-8")
    if name in group:
        del group[name]
    ds = group.create_dataset(name, data=text, dtype=_h5().string_dtype("utf-8"))
    ds.attrs["crc32"] = np.uint32(zlib.crc32(b))
    return ds


def _get(group, name: str, path, *, kind: str = "f", ndim: int | None = None, shape=None, checked=True):
    """Read a dataset written by ``_put``, checking its type (numpy kind), rank or shape, and
    checksum; ScanFileError naming it otherwise."""
    where = f"{group.name.rstrip('/')}/{name}"
    try:
        ds = group[name]
        data = ds[()]
        crc = ds.attrs.get("crc32") if checked else None
    except Exception as exc:   # h5py: OSError, KeyError, TypeError... on a damaged file
        raise _damaged(path, f"{where} cannot be read", exc) from None
    data = np.asarray(data)
    if data.dtype.kind not in kind:
        raise _damaged(path, f"{where} has type {data.dtype}, expected {kind!r}")
    if ndim is not None and data.ndim != ndim:
        raise _damaged(path, f"{where} has shape {data.shape}, expected {ndim} dimension(s)")
    if shape is not None and data.shape != tuple(shape):
        raise _damaged(path, f"{where} has shape {data.shape}, expected {tuple(shape)}")
    if checked and (crc is None or int(crc) != _crc_of(data)):
        raise _damaged(path, f"{where} fails its checksum")
    return data


def _get_str(group, name: str, path) -> str:
    where = f"{group.name.rstrip('/')}/{name}"
    try:
        ds = group[name]
        raw = ds[()]
        crc = ds.attrs.get("crc32")
    except Exception as exc:
        raise _damaged(path, f"{where} cannot be read", exc) from None
    if isinstance(raw, str):
        raw = raw.encode("utf-8")
    if not isinstance(raw, (bytes, np.bytes_)):
        raise _damaged(path, f"{where} is not a string")
    raw = bytes(raw).rstrip(b"\0")
    if crc is None or int(crc) != zlib.crc32(raw):
        raise _damaged(path, f"{where} fails its checksum")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _damaged(path, f"{where} is not UTF-8", exc) from None


# -- the path ---------------------------------------------------------------------------------


def _atomic_replace(path, build, need_bytes: int) -> None:
    """Write a new version of ``path`` with ``build(tmp_path)`` beside it and put it in
    place (``maps.outputs.atomic_file``: fsync'd, the old file's mode and owner kept,
    renamed with this process's WriterLock moved to it first): readers see the old file
    or the new one, never a partial one."""
    target = resolve(path)
    check_space(target, need_bytes)
    with outputs.atomic_file(target, prefix=temp_prefix(target), keep_owner=True,
                             before_rename=lambda tmp: relock(target, tmp)) as tmp:
        build(tmp)


def new_temp(path) -> Path:
    """A new empty file beside ``path``'s target, named as its writers' temporary files
    are (unique, made with O_EXCL): a file built there whole and then ``publish``-ed is
    never seen half-made under the name, and one left by a kill -9 is removed by the next
    writer of ``path`` (``WriterLock``)."""
    target = resolve(path)
    tmp = None
    try:
        with outputs.signals_deferred():   # made and named together: a signal never strands it
            fd, tmp = tempfile.mkstemp(prefix=temp_prefix(target), suffix=".tmp", dir=target.parent)
            os.close(fd)
    except BaseException:   # a signal that came while it was made, delivered as the block ended
        if tmp is not None:
            os.unlink(tmp)
        raise
    return Path(tmp)


def publish(tmp, path) -> None:
    """Give the finished file ``tmp`` (from ``new_temp``) the name ``path``
    (``maps.outputs.install``, as every atomic write: fsync'd, moved under this process's
    WriterLock of ``path`` first, then renamed into place)."""
    target = resolve(path)
    outputs.install(Path(tmp), target, keep_owner=True, before_rename=lambda t: relock(target, t))


# -- creating ------------------------------------------------------------------------------

def estimated_size(n: int, depth_steps: int = 1, text_bytes: int = 0, *, sliding: bool = False,
                   stream_rows: int = 0) -> int:
    """Bytes a new scan file of ``n`` points takes (rows, journal, a sliding scan's stream,
    fixed overhead)."""
    row = sum(int(np.prod(s, dtype=int)) * np.dtype(d).itemsize
              for s, d, _, _ in sample_fields(depth_steps, sliding=sliding).values())
    return int(n * (row + journal_dtype(depth_steps, sliding=sliding).itemsize) + stream_rows * STREAM_DTYPE.itemsize
               + text_bytes + 256 * 1024)


def create(path, xy, *, config_text: str, program: str, version: str, sim: dict | None = None,
           extra: dict | None = None, depth_steps: int = 1, instrument: dict | None = None,
           sample: dict | None = None, stream_rows: int | None = None, sliding: bool | None = None,
           resolved_text: str | None = None) -> None:
    """Create a scan file for the planned points ``xy`` (n, 2) mm, atomically, with
    ``depth_steps`` force-depth points per sample; ``instrument`` and ``sample`` are
    descriptions (see ``write_description``) of /entry/instrument and /entry/sample.
    ``stream_rows``: a sliding scan's file, one row per planned ramp at ``xy`` (its
    ``SLIDING_FIELDS`` too) and /entry/stream/readings allocated for that many readings;
    ``sliding`` without ``stream_rows``: those rows without a stream (an imported record's
    ramps, whose readings ``write_sliding_records`` adds). ``resolved_text``: the config
    that runs with every key, defaults included (/entry/config_resolved, beside the
    user's own ``config_text``)."""
    h5py = _h5()
    xy = np.asarray(xy, float)
    n = len(xy)
    sliding = stream_rows is not None if sliding is None else bool(sliding)
    fields = sample_fields(depth_steps, sliding=sliding)

    def build(tmp):
        with h5py.File(tmp, "w", libver=_LIBVER, track_order=True) as f:
            f.attrs["default"] = "entry"
            f.attrs["creator"] = f"{program} {version}"
            e = f.create_group("entry")
            e.attrs["NX_class"] = "NXentry"
            e.attrs["default"] = "map"
            e.attrs["format_version"] = FORMAT_VERSION
            e.attrs["pid"] = os.getpid()
            e.attrs["host"] = socket.gethostname()
            _put_str(e, "status", Status.RUNNING)
            _put_str(e, "start_time", now_iso())
            _put_str(e, "end_time", "")
            _put_str(e, "program_name", program)
            e["program_name"].attrs["version"] = version
            _put_str(e, "config", config_text)
            if resolved_text is not None:
                _put_str(e, "config_resolved", resolved_text)
            for k, v in (extra or {}).items():
                e.attrs[k] = v
            for name, spec in (("instrument", instrument), ("sample", sample)):
                if spec is not None:
                    write_description(e, name, spec)
            s = e.create_group("samples")
            s.attrs["NX_class"] = "NXdata"
            s.attrs["signal"] = "stiffness"
            # a 2-D scatter: a 1-D signal whose points have coordinates x and y, both of
            # its length (x_indices = y_indices = 0); @axes names both, which is how
            # readers (silx) tell a scatter from a curve
            s.attrs["axes"] = ["x", "y"]
            s.attrs["x_indices"] = [0]
            s.attrs["y_indices"] = [0]
            for name, (shape, dtype, units, desc) in fields.items():
                if name == "index":
                    ds = _put(s, name, np.arange(n, dtype=dtype), units=units, long_name=desc, track_times=False)
                elif name in ("x", "y"):
                    ds = _put(s, name, xy[:, 0 if name == "x" else 1].astype(dtype), units=units, long_name=desc,
                              track_times=False)
                else:   # contiguous and allocated: the scan writes these rows in place
                    data = np.zeros(n, dtype) if name == "flags" else np.full((n,) + shape, np.nan, dtype)
                    ds = s.create_dataset(name, data=data, track_times=False)
                    if units:
                        ds.attrs["units"] = units
                    ds.attrs["long_name"] = desc
            j = s.create_dataset("journal", data=np.zeros(n, journal_dtype(depth_steps, sliding=sliding)),
                                 track_times=False)
            j.attrs["long_name"] = "durable per-point log (one pwrite + fdatasync per point, CRC-32 per row)"
            if stream_rows is not None:
                g = e.create_group("stream")
                g.attrs["NX_class"] = "NXcollection"
                r = g.create_dataset("readings", data=np.zeros(int(stream_rows), STREAM_DTYPE), track_times=False)
                r.attrs["long_name"] = ("every reading of the sliding scan: t_s (s, the rig's clock), position and "
                                        "velocity (stage mm, mm/s), tau and tau_free (N), followed_z (mm), noise_n "
                                        "(N), line, ramp; CRC-32 per row (unwritten rows fail it)")
            if sim is not None:
                _write_sim(e, sim)
            describe(f)
    _atomic_replace(path, build, estimated_size(n, depth_steps, 2 * len(config_text.encode()), sliding=sliding,
                                                stream_rows=int(stream_rows or 0)))


def write_description(parent, name: str, spec: dict):
    """``parent/name`` from a description: {"NX_class": class, key: value}, where a dict
    value is a subgroup, a str a string dataset, and (value, units[, long_name]) a
    dataset (units None: a count, flag or unit vector, no @units). Every dataset carries
    its checksum."""
    if name in parent:
        del parent[name]
    g = parent.create_group(name, track_order=True)
    g.attrs["NX_class"] = spec.get("NX_class", "NXcollection")
    for key, v in spec.items():
        if key == "NX_class":
            continue
        if isinstance(v, dict):
            write_description(g, key, v)
        elif isinstance(v, str):
            _put_str(g, key, v)
        else:
            value, units, *rest = v
            _put(g, key, np.asarray(value), units=units, long_name=rest[0] if rest else None)
    return g


def read_description(path, name: str) -> dict | None:
    """/entry/<name> (instrument, sample) as nested dicts of plain values (str, float,
    int, lists), checksums checked; None when the file has none (format 2)."""
    def read(g):
        out = {}
        for key, obj in g.items():
            if hasattr(obj, "keys"):
                out[key] = read(obj)
            elif obj.dtype.kind in "SO":
                out[key] = _get_str(g, key, path)
            else:
                v = _get(g, key, path, kind="fiub")
                out[key] = v.tolist() if v.ndim else v.item()
        return out
    with open_checked(path) as f:
        try:   # even the lookup reads object headers, which may be the damaged part
            if f"entry/{name}" not in f:
                return None
            return read(f[f"entry/{name}"])
        except ScanFileError:
            raise
        except Exception as exc:
            raise _damaged(path, f"/entry/{name} cannot be read", exc) from None


def _write_sim(entry, sim: dict):
    """/entry/sim: the phantom as simulated, its true inclusions as datasets."""
    if "sim" in entry:
        del entry["sim"]
    g = entry.create_group("sim")
    g.attrs["NX_class"] = "NXcollection"
    _put_str(g, "phantom_json", json.dumps(sim))
    inc = sim.get("inclusions", [])
    _put(g, "center_mm", np.array([i["center_mm"] for i in inc], float).reshape(-1, 2), units="mm")
    _put(g, "diameter_mm", np.array([i["diameter_mm"] for i in inc], float), units="mm")
    _put(g, "depth_mm", np.array([i["depth_mm"] for i in inc], float), units="mm")
    _put(g, "size_mm", np.array(sim.get("size_mm", [np.nan] * 3), float), units="mm")
    _put(g, "youngs_modulus_mpa", np.array(float(sim.get("youngs_modulus_mpa", np.nan))), units="MPa")


# -- recording ---------------------------------------------------------------------------------

def _crc(rows: np.ndarray) -> np.ndarray:
    """CRC-32 of each journal row's bytes before its crc32 field."""
    raw = np.ascontiguousarray(rows).view(np.uint8).reshape(len(rows), rows.dtype.itemsize)[:, :-4]
    return np.array([zlib.crc32(r) for r in raw], dtype="<u4")


def _journal_fields(dtype: np.dtype) -> tuple:
    """The written fields a journal row of ``dtype`` holds (its layout version's)."""
    return tuple(n for n in dtype.names if n not in ("x", "y", "crc32"))


def journal_row(x, y, vals: dict, dtype: np.dtype) -> np.ndarray:
    """The journal row of one finished point (CRC filled in): a structured array of one;
    ``vals`` in the field names of the journal's layout."""
    row = np.zeros(1, dtype)
    row["x"], row["y"] = x, y
    for name in _journal_fields(dtype):
        row[name] = vals[name]
    row["crc32"] = _crc(row)
    return row


def journal_valid(rows: np.ndarray) -> np.ndarray:
    """Rows of a journal that hold a complete finished point (flags measured, CRC good)."""
    ok = (rows["flags"] & MEASURED) != 0
    idx = np.nonzero(ok)[0]
    ok[idx] = _crc(rows[idx]) == rows["crc32"][idx]
    return ok


def _reconcile(path, data: dict, journal: np.ndarray) -> list[int]:
    """Make ``data`` (the per-field arrays, edited in place) agree with the journal: a
    finished point is what its CRC-checked journal row says. Returns the rows changed.

    Fields written but not in the journal's valid rows (a torn row: the journal says
    measured, the CRC disagrees) are not trusted: the point becomes pending again."""
    valid = journal_valid(journal)
    written = _journal_fields(journal.dtype)
    torn = ((journal["flags"] & MEASURED) != 0) & ~valid
    measured_fields = (data["flags"] & MEASURED) != 0    # before the journal's values go in
    fixed = []
    for i in np.nonzero(valid)[0]:
        for name in written:
            a, b = data[name][i], journal[name][i]
            if not np.array_equal(a, b, equal_nan=True):
                data[name][i] = b
                fixed.append(int(i))
    fixed = sorted(set(fixed))
    lost = np.nonzero(torn | (measured_fields & ~valid))[0]
    for i in lost:
        data["flags"][i] = 0
        for name in written:
            if name != "flags":
                data[name][i] = np.nan
    repaired = [i for i in fixed if (journal["flags"][i] & MEASURED)]
    was_written = [i for i in repaired if measured_fields[i]]
    if was_written:
        warnings.warn(ScanFileWarning(
            f"{path}: {len(was_written)} point(s) whose recorded values disagree with their checksummed journal "
            f"rows (first: point {was_written[0]}); the journal's values are used"), stacklevel=3)
    if len(lost):
        warnings.warn(ScanFileWarning(
            f"{path}: {len(lost)} point(s) whose journal rows fail their checksum (first: point {int(lost[0])}) "
            "are not trusted: they count as not measured (a scan's --resume measures them again; an imported "
            "file's records can be imported again)"), stacklevel=3)
    return repaired


class Recorder:
    """Writes finished points into their preallocated rows (see the module docstring).

    Parameters
    ----------
    path : the scan file (the caller holds its WriterLock).
    sync : fdatasync after every point (power-cut safety); False trusts the OS cache,
        which survives kill -9 but not a power cut.
    field_every : points between writes of the per-field datasets.
    """

    def __init__(self, path, *, sync: bool = True, field_every: int = 64):
        self.path = Path(path)
        self.sync = sync
        self.field_every = int(field_every)
        samples, journal, self._layout = _read_rows(self.path, layout=True)
        self.depth_steps = int(samples["depths"].shape[1])
        self.xy = np.column_stack([samples["x"], samples["y"]])
        self.dtype = journal.dtype
        self.version = _layout_version(journal.dtype)
        self.sliding = "stiffness_std" in journal.dtype.names
        self.written = _journal_fields(journal.dtype)   # in the file's own layout (a format 2 wrench)
        self._fd = os.open(self.path, os.O_RDWR)
        # repair: points in the journal whose fields were not yet written (a crash), or
        # disagree with it (damage); untrusted points were reset to pending
        before = samples["flags"].copy()
        repaired = _reconcile(self.path, samples, journal)
        self.flags = samples["flags"]
        reset = np.nonzero((before & MEASURED) & ~(self.flags & MEASURED))[0]
        self._pending: list[tuple[int, dict]] = [(i, {n: samples[n][i] for n in self.written})
                                                 for i in sorted(set(repaired) | set(int(i) for i in reset))]
        self._flush_fields()

    def done(self) -> np.ndarray:
        return (self.flags & MEASURED) != 0

    def record(self, i: int, *, time, tau_free, tau_contact, normal_force, stiffness, flags, force=None,
               moment=None, wrench=None, surface_z=np.nan, depths=None, forces=None, fit_rms=np.nan,
               modulus=np.nan, modulus_std=np.nan, contact_z=np.nan, stiffness_span=np.nan,
               relax_time=np.nan, relax_time_std=np.nan, relaxed_ratio=np.nan, relaxed_modulus=np.nan,
               position=None, stiffness_std=np.nan, surface_std=np.nan, stream=None) -> None:
        """Write point ``i``; it counts as finished once its journal row is on disk.

        The sensed wrench is ``force`` (3,) N and ``moment`` (3,) N*mm, or ``wrench`` (6,)
        [f; m] in their place; what is not given is NaN. The mechanics (``modulus`` kPa,
        ``modulus_std`` kPa, ``contact_z`` mm, ``stiffness_span`` mm) are kept in a file
        of format 4 on, the relaxation (``relax_time`` s, ``relax_time_std`` s, ``relaxed_ratio``,
        ``relaxed_modulus`` kPa) of format 5 on; each is dropped in an older file being
        resumed. A sliding scan's row also takes
        ``position`` (3,) mm, ``stiffness_std`` and ``surface_std``, and ``stream``:
        (first row, readings as ``STREAM_DTYPE`` rows without their CRC), written before
        the row under the same fdatasync."""
        k = self.depth_steps
        if wrench is not None:
            if force is not None or moment is not None:
                raise TypeError("record: give force and moment, or wrench, not both")
            w = np.asarray(wrench, float).reshape(6)
            force, moment = w[:3], w[3:]
        nan3 = np.full(3, np.nan)
        vals = dict(time=time, tau_free=tau_free, tau_contact=tau_contact,
                    force=nan3 if force is None else force, moment=nan3 if moment is None else moment,
                    normal_force=normal_force, stiffness=stiffness, flags=int(flags) | MEASURED,
                    surface_z=surface_z, depths=np.full(k, np.nan) if depths is None else depths,
                    forces=np.full(k, np.nan) if forces is None else forces, fit_rms=fit_rms)
        if self.version >= 4:
            vals.update(modulus=modulus, modulus_std=modulus_std, contact_z=contact_z, stiffness_span=stiffness_span)
        if self.version >= 5:
            vals.update(relax_time=relax_time, relax_time_std=relax_time_std, relaxed_ratio=relaxed_ratio,
                        relaxed_modulus=relaxed_modulus)
        if self.sliding:
            vals.update(position=np.full(3, np.nan) if position is None else position, stiffness_std=stiffness_std,
                        surface_std=surface_std)
        elif position is not None or stream is not None:
            raise TypeError("record: position and stream are a sliding scan's; this file is a discrete scan's")
        vals = _to_version(vals, self.version)
        if stream is not None:
            first, rows = stream
            rows = np.array(rows, STREAM_DTYPE)
            rows["crc32"] = _crc(rows)
            off_s, row_s, _ = self._layout["stream"]
            os.pwrite(self._fd, rows.tobytes(), off_s + int(first) * row_s)
        off, row, _ = self._layout["journal"]
        os.pwrite(self._fd, journal_row(self.xy[i, 0], self.xy[i, 1], vals, self.dtype).tobytes(), off + i * row)
        if self.sync:
            os.fdatasync(self._fd)
        self.flags[i] = vals["flags"]
        self._pending.append((i, vals))
        if len(self._pending) >= self.field_every:
            self._flush_fields()
        self._check_place()

    def _check_place(self):
        """Raise ScanFileMoved when the file under ``path`` is no longer the one being
        written (renamed, deleted, replaced): the points so far are kept, and said where."""
        mine = os.fstat(self._fd)
        try:
            there = os.stat(self.path)
        except FileNotFoundError:
            there = None
        if there is not None and (there.st_dev, there.st_ino) == (mine.st_dev, mine.st_ino):
            return
        self._flush_fields()
        n = int(self.done().sum())
        if mine.st_nlink > 0:
            try:
                where = Path(os.readlink(f"/proc/self/fd/{self._fd}"))
            except OSError:
                where = None
            raise ScanFileMoved(f"{self.path}: was moved away during the scan" +
                                (f" (to {where}); its {n} finished points went with it" if where else
                                 f"; its {n} finished points went with it"), where)
        try:
            dest = self._restore(self.path if there is None else None)
        except OSError as exc:
            raise ScanFileMoved(f"{self.path}: was deleted during the scan, and its {n} finished points could not "
                                f"be restored ({exc.strerror or exc})", None) from None
        raise ScanFileMoved(f"{self.path}: was deleted during the scan; its {n} finished points are restored "
                            f"to {dest}", dest)

    def _restore(self, dest: Path | None) -> Path:
        """Copy the (unlinked) file being written to ``dest`` if it is free, else to the
        first free ``<stem>.recovered[-N]<suffix>`` beside it; returns where it went. A
        name taken meanwhile is never written over (link(2) refuses it): the next is tried."""
        names = [self.path.with_name(self.path.stem + ".recovered" + ("" if k == 0 else f"-{k}") + self.path.suffix)
                 for k in range(1000)]
        if dest is not None:
            names.insert(0, dest)
        fd, tmp = tempfile.mkstemp(prefix=temp_prefix(names[0]), suffix=".tmp", dir=names[0].parent)
        try:
            size, off = os.fstat(self._fd).st_size, 0
            while off < size:
                chunk = os.pread(self._fd, min(1 << 20, size - off), off)
                if not chunk:
                    break
                os.write(fd, chunk)
                off += len(chunk)
            os.fchmod(fd, 0o666 & ~current_umask())
            os.fsync(fd)
            for dest in names:
                try:
                    os.link(tmp, dest)   # never over a file that appeared there meanwhile
                except FileExistsError:
                    continue
                outputs.fsync_directory(dest)
                return dest
            raise OSError(errno.EEXIST, f"every name from {names[0].name} to {names[-1].name} is taken")
        finally:
            os.close(fd)
            os.unlink(tmp)

    def _flush_fields(self):
        for i, vals in self._pending:
            for name in self.written:   # the journal row is the durable record; these follow it
                off, row, dt = self._layout[name]
                os.pwrite(self._fd, np.asarray(vals[name], dtype=dt).tobytes(), off + i * row)
        if self._pending and self.sync:
            os.fdatasync(self._fd)
        self._pending.clear()

    def close(self):
        if self._fd is not None:
            try:
                self._flush_fields()
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# -- rewriting ------------------------------------------------------------------------------

def rewrite(path, edit, *, extra_bytes: int = 0) -> None:
    """Apply ``edit(h5py.File)`` to a copy of the file and replace the file atomically
    (``extra_bytes``: what the edit adds, for the space check)."""
    h5py = _h5()
    target = resolve(path)

    def build(tmp):
        shutil.copyfile(target, tmp)
        try:
            with h5py.File(tmp, "r+", libver=_LIBVER) as f:
                edit(f)
                describe(f)   # what the edit added explains itself too
        except (ScanFileError, OSError) as exc:
            if isinstance(exc, ScanFileError) or exc.errno in (errno.ENOSPC, errno.EFBIG):
                raise
            raise _damaged(path, "cannot be updated", exc) from None
        except Exception as exc:   # HDF5 meets damaged metadata while rewriting it
            raise _damaged(path, "cannot be updated", exc) from None
    _atomic_replace(target, build, os.path.getsize(target) + int(extra_bytes) + 256 * 1024)


def copy(src, dst) -> None:
    """Copy the scan file ``src`` to ``dst`` atomically (``dst`` appears whole or not at
    all); ``src`` is only read. A copy of a file being written holds its points so far
    (a row torn by the copy fails its CRC and counts as pending)."""
    src = Path(src)
    open_checked(src).__exit__(None, None, None)   # a scan file, before anything is written
    _atomic_replace(dst, lambda tmp: shutil.copyfile(src, tmp), os.path.getsize(src))


def set_status(path, status: str, *, end: bool = False, pid: int | None = None, config_text: str | None = None,
               resolved_text: str | None = None):
    """Record a status (and the end time, the writer, the config as run: the user's text
    and, ``resolved_text``, every key of it)."""
    def edit(f):
        e = f["entry"]
        _put_str(e, "status", status)
        if end:
            _put_str(e, "end_time", now_iso())
        if pid is not None:
            e.attrs["pid"] = pid
            e.attrs["host"] = socket.gethostname()
        if config_text is not None:
            _put_str(e, "config", config_text)
        if resolved_text is not None:
            _put_str(e, "config_resolved", resolved_text)
    rewrite(path, edit, extra_bytes=len((config_text or "").encode()) + len((resolved_text or "").encode()))


def store_results(path, *, status: str, end: bool, stiffness_map=None, surface_map=None, detections=None,
                  stored_by: str = "palpation") -> None:
    """One atomic rewrite: the status, the maps and the detections of a scan (those
    stored before kept as an earlier run, see ``write_inclusions``)."""
    def edit(f):
        e = f["entry"]
        _put_str(e, "status", status)
        if end:
            _put_str(e, "end_time", now_iso())
        if stiffness_map is not None:
            write_map(f, stiffness_map)
        if surface_map is not None:
            write_surface(f, surface_map)
        if detections is not None:
            write_inclusions(f, detections, stored_by=stored_by)
        if stiffness_map is not None:   # a new map: what the old one had and this one has not goes
            if detections is None:
                retire_inclusions(f)   # the old map's detections: kept as an earlier run, no longer current
            if surface_map is None and "surface" in e:
                del e["surface"]
    extra = sum(m.stiffness.nbytes * (1 + sum(k in m.metadata for k in ("std", *MAP_LAYERS))) + m.x.nbytes + m.y.nbytes
                for m in (stiffness_map, surface_map) if m is not None)
    rewrite(path, edit, extra_bytes=extra + 64 * 1024)


# -- maps and detections -----------------------------------------------------------------------

def _write_nxdata(f, group: str, signal: str, m, units: str, long_name: str):
    """/entry/<group> as NXdata: @signal, @axes, @*_indices, @units on every dataset."""
    e = f["entry"]
    if group in e:
        del e[group]
    g = e.create_group(group)
    g.attrs["NX_class"] = "NXdata"
    g.attrs["signal"] = signal
    g.attrs["axes"] = ["y", "x"]
    g.attrs["y_indices"] = 0
    g.attrs["x_indices"] = 1
    _put(g, signal, m.stiffness, units=units, long_name=long_name, compression="gzip", shuffle=True)
    aux = []
    std = m.metadata.get("std")
    if isinstance(std, np.ndarray) and std.shape == m.stiffness.shape:   # a posterior's uncertainty
        aux.append(f"{signal}_std")
        _put(g, f"{signal}_std", std, units=units, long_name=f"posterior standard deviation of the {long_name}",
             compression="gzip", shuffle=True)
    for name, (units, text) in MAP_LAYERS.items():   # the mechanics beside the stiffness, on its grid
        layer = m.metadata.get(name)
        if isinstance(layer, np.ndarray) and layer.shape == m.stiffness.shape:
            aux.append(name)
            _put(g, name, layer, units=units, long_name=text, compression="gzip", shuffle=True)
    if aux:
        g.attrs["auxiliary_signals"] = aux
    surface = m.metadata.get("coordinates") == "surface"
    _put(g, "x", m.x, units="mm", long_name="in-surface u (mm)" if surface else "stage X (mm)")
    _put(g, "y", m.y, units="mm", long_name="in-surface v (mm)" if surface else "stage Y (mm)")
    for k, v in m.metadata.items():
        if isinstance(v, (int, float, str, np.integer, np.floating)):
            g.attrs[k] = v
    if "fallbacks" in m.metadata:   # the build's fallbacks, one line each (none: empty), variable-length UTF-8
        _put(g, "fallbacks", np.array([str(s) for s in m.metadata["fallbacks"]], dtype=object).reshape(-1),
             dtype=_h5().string_dtype("utf-8"))


#: /entry/map's layers beside the stiffness (``StiffnessMap.metadata`` arrays on its grid):
#: name: (units, long name)
MAP_LAYERS = {"modulus": ("kPa", "Young's modulus of the Hertz fits (kPa)"),
              "modulus_std": ("kPa", "posterior standard deviation of the Young's modulus (kPa)"),
              "relax_time": ("s", "relaxation time of the holds (s)"),
              "relaxed_ratio": (None, "relaxed over instantaneous modulus of the holds"),
              "relaxed_modulus": ("kPa", "relaxed Young's modulus of the holds (kPa)")}


def write_map(f, m):
    """/entry/map: the stiffness map (N/mm), the file's default plot."""
    _write_nxdata(f, "map", "stiffness", m, "N/mm", "stiffness (N/mm)")
    f["entry"].attrs["default"] = "map"
    f.attrs["default"] = "entry"


def write_surface(f, m):
    """/entry/surface: the measured surface height, as the stage Z of contact (mm), a map
    built like the stiffness map (its values in ``m.stiffness``)."""
    _write_nxdata(f, "surface", "surface_z", m, "mm", "stage Z of the surface (mm)")


def _read_nxdata(f, path, group: str, signal: str):
    from .stiffness import StiffnessMap
    g = f[f"entry/{group}"]
    k = _get(g, signal, path, ndim=2)
    x = _get(g, "x", path, ndim=1)
    y = _get(g, "y", path, ndim=1)
    if k.shape != (len(y), len(x)):
        raise _damaged(path, f"/entry/{group}/{signal} has shape {k.shape}, expected (ny, nx) = ({len(y)}, {len(x)})")
    meta = {k_: (v.tolist() if hasattr(v, "tolist") else v) for k_, v in g.attrs.items()
            if k_ not in ("NX_class", "signal", "axes", "x_indices", "y_indices", "auxiliary_signals")}
    old = meta.pop("detection", None)   # before no_detection: the reason after "none: "
    if isinstance(old, str) and old.startswith("none: "):
        meta.setdefault("no_detection", old[len("none: "):])
    if f"{signal}_std" in g:
        meta["std"] = _get(g, f"{signal}_std", path, shape=k.shape)
    for name in MAP_LAYERS:
        if name in g:
            meta[name] = _get(g, name, path, shape=k.shape)
    if "fallbacks" in g:   # (a file from before they were recorded has none: not known)
        lines = _get(g, "fallbacks", path, kind="O", ndim=1)
        meta["fallbacks"] = [s.decode() if isinstance(s, bytes) else str(s) for s in lines]
    return StiffnessMap(x, y, k, meta)


def _inclusion_fields():
    from .detect import DETECTION_FIELDS
    return DETECTION_FIELDS


def write_inclusions(f, found, bg: float | None = None, *, stored_by: str = "palpation"):
    """/entry/inclusions: one dataset per field (same names as ``Inclusion``), the
    background, the noise and the parameters used (group ``parameters``), with
    ``@stored_at`` (UTC, ISO 8601) and ``@stored_by`` (the command). The detections
    stored before are kept, moved to ``/entry/detection_runs`` (``retire_inclusions``).

    ``found`` is a DetectionResult (``bg`` then defaults to its background) or a list
    of Inclusion with ``bg`` given.
    """
    from dataclasses import asdict

    from .detect import DetectionResult
    res = found if isinstance(found, DetectionResult) else None
    incs = list(found)
    bg = res.background_n_per_mm if bg is None and res is not None else bg
    if bg is None:
        raise ValueError("write_inclusions: give the background (bg) with a plain list of inclusions")
    e = f["entry"]
    retire_inclusions(f)
    g = e.create_group("inclusions")
    g.attrs["NX_class"] = "NXcollection"
    g.attrs["signal"] = res.signal if res is not None else "stiffness"   # what the balls were found in
    g.attrs["stored_at"] = now_iso()
    g.attrs["stored_by"] = stored_by
    _put(g, "background_n_per_mm", np.array(float(bg)), units="N/mm")
    _put(g, "center_mm", np.array([i.center_mm for i in incs], float).reshape(-1, 2), units="mm")
    for name, unit in _inclusion_fields().items():
        _put(g, name, np.array([getattr(i, name) for i in incs], float), units=unit)
    if res is not None:
        _put(g, "noise_n_per_mm", np.array(float(res.noise_n_per_mm)), units="N/mm")
        if res.signal == "modulus":
            _put(g, "background_kpa", np.array(float(res.background_kpa)), units="kPa")
            _put(g, "noise_kpa", np.array(float(res.noise_kpa)), units="kPa")
        pg = g.create_group("parameters")
        pg.attrs["NX_class"] = "NXparameters"
        for k, v in asdict(res.params).items():
            _put(pg, k, np.array(v), units="mm" if k.endswith("_mm") else None)


#: /entry/detection_runs: every set of detections the file stored before the current
#: /entry/inclusions, oldest first (``run_000``, ``run_001``, ...): a re-tuned detection
#: never destroys what an earlier one stored
DETECTION_RUNS = "detection_runs"


def retire_inclusions(f) -> str | None:
    """Move /entry/inclusions, if any, to the next ``/entry/detection_runs/run_NNN``
    (its name returned): the current detections become the latest earlier run."""
    e = f["entry"]
    if "inclusions" not in e:
        return None
    runs = e.require_group(DETECTION_RUNS)
    runs.attrs["NX_class"] = "NXcollection"
    runs.attrs["description"] = "detections stored before /entry/inclusions, oldest first, each with its parameters"
    taken = [_run_number(k) for k in runs]
    name = f"run_{max([n for n in taken if n is not None], default=-1) + 1:03d}"   # after the last, gaps or not
    e.move("inclusions", f"{DETECTION_RUNS}/{name}")
    return name


def _run_number(name: str) -> int | None:
    """The N of a ``run_NNN`` group's name (None for any other name)."""
    head, _, n = name.partition("_")
    return int(n) if head == "run" and n.isdigit() else None


def detection_runs(path) -> list[dict]:
    """Every set of detections the scan file holds, oldest first; the last is the
    current one (``/entry/inclusions``, what ``maps.load`` gives) when the file has
    detections. Each: ``name`` (its HDF5 group), ``current`` (bool), ``stored_at``,
    ``stored_by`` (str, "" in files from before they were recorded), ``signal``,
    ``inclusions`` (list of Inclusion), ``background_n_per_mm`` and ``parameters``
    (dict, or None)."""
    out = []
    with open_checked(path) as f:
        try:
            e = f["entry"]
            runs = e[DETECTION_RUNS] if DETECTION_RUNS in e else {}
            if not hasattr(runs, "keys"):
                raise _damaged(path, f"/entry/{DETECTION_RUNS} is not a group")
            names = sorted((n, k) for k in runs.keys() if (n := _run_number(k)) is not None)   # by number, not text
            groups = [runs[k] for _, k in names]
            if "inclusions" in e:
                groups.append(e["inclusions"])
            for g in groups:
                incs, bg = read_inclusions(f, path, g.name)
                out.append({"name": g.name, "current": g.name == "/entry/inclusions",
                            "stored_at": attr_text(g, "stored_at"), "stored_by": attr_text(g, "stored_by"),
                            "signal": attr_text(g, "signal", "stiffness"),
                            "inclusions": incs, "background_n_per_mm": bg,
                            "parameters": read_parameters(f, path, g.name)})
        except ScanFileError:
            raise
        except Exception as exc:   # h5py on a damaged object
            raise _damaged(path, "the stored detections cannot be read", exc) from None
    return out


def read_inclusions(f, path="scan file", group: str = "entry/inclusions"):
    """The stored detections and background (of ``group``: the current ones, or one of
    ``/entry/detection_runs``)."""
    from .detect import Inclusion
    g = f[group]
    c = _get(g, "center_mm", path, ndim=2)
    if c.shape[1:] != (2,):
        raise _damaged(path, f"/entry/inclusions/center_mm has shape {c.shape}, expected (n, 2)")
    # a field newer than the file (peak_kpa) reads as NaN
    cols = {name: (_get(g, name, path, shape=(len(c),)) if name in g else np.full(len(c), np.nan))
            for name in _inclusion_fields()}
    out = [Inclusion((float(c[i, 0]), float(c[i, 1])), *(float(cols[n][i]) for n in _inclusion_fields()))
           for i in range(len(c))]
    return out, float(_get(g, "background_n_per_mm", path, ndim=0))


def detection_signal(f) -> str:
    """What the stored detections were found in: "stiffness" (also a file from before the
    choice) or "modulus"."""
    g = f["entry"].get("inclusions")
    return attr_text(g, "signal", "stiffness") if g is not None else "stiffness"


def read_parameters(f, path="scan file", group: str = "entry/inclusions") -> dict | None:
    """The detection parameters stored with the detections (of ``group``), or None."""
    g = f[group]
    if "parameters" not in g:
        return None
    return {k: float(_get(g["parameters"], k, path, kind="fiub", ndim=0)) for k in g["parameters"]}


def read_detection_noise(path) -> float | None:
    """The sample noise (N/mm) the stored detections were found with
    (/entry/inclusions/noise_n_per_mm), or None when the file stores none."""
    with open_checked(path) as f:
        try:
            g = f["entry"].get("inclusions")
            if g is None or "noise_n_per_mm" not in g:
                return None
            return float(_get(g, "noise_n_per_mm", path, ndim=0))
        except ScanFileError:
            raise
        except Exception as exc:   # h5py on a damaged object
            raise _damaged(path, "/entry/inclusions cannot be read", exc) from None


def load_map(path):
    """The stored stiffness map with its stored detections (``inclusions``,
    ``background_n_per_mm``, and ``metadata["detection_signal"]``: what they were found
    in), or None when the file has none."""
    with open_checked(path) as f:
        try:   # even the lookup reads object headers, which may be the damaged part
            if "entry/map" not in f:
                return None
            m = _read_nxdata(f, path, "map", "stiffness")
            if "entry/inclusions" in f:
                m.inclusions, m.background_n_per_mm = read_inclusions(f, path)
                m.metadata["detection_signal"] = detection_signal(f)
        except ScanFileError:
            raise
        except Exception as exc:   # h5py on a damaged object
            raise _damaged(path, "/entry/map cannot be read", exc) from None
    return m


def load_surface(path):
    """The stored surface height map (values in ``.stiffness``: stage Z, mm), or None."""
    with open_checked(path) as f:
        try:
            if "entry/surface" not in f:
                return None
            return _read_nxdata(f, path, "surface", "surface_z")
        except ScanFileError:
            raise
        except Exception as exc:
            raise _damaged(path, "/entry/surface cannot be read", exc) from None


# -- reading ------------------------------------------------------------------------------------

@dataclass
class Samples:
    """The recorded rows of a scan file (all planned rows; ``done`` marks finished ones).
    Shapes: (n,) each, but tau_free, tau_contact, force, moment (n, 3), depths and
    forces (n, K). Units as ``sample_fields``: force N, moment N*mm. A format 2 file's
    wrench comes split into force and moment; ``wrench`` is the two side by side."""

    index: np.ndarray
    x: np.ndarray
    y: np.ndarray
    time: np.ndarray
    tau_free: np.ndarray
    tau_contact: np.ndarray
    force: np.ndarray
    moment: np.ndarray
    normal_force: np.ndarray
    stiffness: np.ndarray
    flags: np.ndarray
    surface_z: np.ndarray
    depths: np.ndarray
    forces: np.ndarray
    fit_rms: np.ndarray
    modulus: np.ndarray                        # MECHANICS_FIELDS (NaN in a file before format 4)
    modulus_std: np.ndarray
    contact_z: np.ndarray
    stiffness_span: np.ndarray
    relax_time: np.ndarray                     # RELAXATION_FIELDS (NaN in a file before format 5)
    relax_time_std: np.ndarray
    relaxed_ratio: np.ndarray
    relaxed_modulus: np.ndarray
    position: np.ndarray | None = None         # a sliding scan's (SLIDING_FIELDS); None otherwise
    stiffness_std: np.ndarray | None = None
    surface_std: np.ndarray | None = None

    @property
    def sliding(self) -> bool:
        """The rows are a sliding scan's ramps (x, y their planned places, ``position``
        where they were taken)."""
        return self.position is not None

    @property
    def places(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) mm where each row was measured: a sliding scan's ramps where they were
        taken (``position``), every other row its planned point."""
        if self.sliding:
            return self.position[:, 0], self.position[:, 1]
        return self.x, self.y

    def __repr__(self) -> str:
        """One line: how many rows, how many finished and usable, the stiffness range."""
        k = self.stiffness[self.usable]
        rng = f", stiffness {k.min():.3g} to {k.max():.3g} N/mm" if len(k) else ""
        return (f"Samples({len(self.x)} planned points, {int(self.done.sum())} finished, "
                f"{int(self.usable.sum())} usable{rng}, {self.depths.shape[1]} depth step(s))")

    @property
    def done(self) -> np.ndarray:
        return (self.flags & MEASURED) != 0

    @property
    def wrench(self) -> np.ndarray:
        """The sensed wrench [f; m] (n, 6): force (N) then moment (N*mm)."""
        return np.concatenate([self.force, self.moment], axis=-1)

    @property
    def usable(self) -> np.ndarray:
        """Finished rows fit for the map: measured, finite, not force-limited, saturated, without
        contact or unfit."""
        return is_usable(self.flags, self.stiffness)


def is_usable(flags, stiffness):
    """A row (or rows) fit for the map: measured, finite, not force-limited, saturated,
    without contact or unfit."""
    bad = FORCE_LIMIT | SATURATED | NO_CONTACT | UNFIT
    flags = np.asarray(flags)
    return ((flags & MEASURED) != 0) & ((flags & bad) == 0) & np.isfinite(stiffness)


def open_checked(path):
    """Open a scan file read-only, turning every failure into a one-line ScanFileError."""
    h5py = _h5()
    p = Path(path)
    if not p.exists():
        raise ScanFileError(f"{p}: no such file")
    if p.is_dir():
        raise ScanFileError(f"{p}: is a directory, not a scan file")
    if not p.is_file():
        raise ScanFileError(f"{p}: is not a regular file")
    try:
        is_h5 = h5py.is_hdf5(p)
    except OSError as exc:
        raise ScanFileError(f"{p}: cannot read: {exc}") from None
    if not is_h5:
        raise ScanFileError(f"{p}: not an HDF5 file (expected a scan file written by 'palpation scan')")
    try:
        return _Reading(h5py.File(p, "r", locking=False), p)
    except Exception as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "truncated" in msg.lower() or "eof" in msg.lower():
            raise ScanFileError(f"{p}: the HDF5 file is truncated or damaged ({msg})") from None
        raise ScanFileError(f"{p}: cannot open as HDF5 ({msg}): the file is damaged") from None


class _Reading:
    """An open h5py.File for reading whose close, too, reports damage as ScanFileError."""

    def __init__(self, f, path):
        self.f, self.path = f, path

    def __enter__(self):
        return self.f

    def __exit__(self, kind, exc, tb):
        try:
            self.f.close()
        except Exception as close_exc:
            if kind is None:
                raise _damaged(self.path, "cannot be closed", close_exc) from None
        return False


def _file_version(f, path) -> int:
    """/entry@format_version of an open file, refused (ScanFileError) when this version
    cannot read it."""
    fmt = int(f["entry"].attrs.get("format_version", 1))
    if fmt not in READABLE_VERSIONS:
        newer = fmt > FORMAT_VERSION
        raise ScanFileError(f"{path}: is scan file format {fmt}; this version reads formats "
                            f"{', '.join(map(str, READABLE_VERSIONS))} ("
                            + ("update palpation" if newer else "rescan, or use the palpation version that wrote it")
                            + ")")
    return fmt


def _read_rows(path, layout=False):
    """(per-field arrays, journal) of /entry/samples, every dataset's type and shape
    checked (and the fixed ones' checksums), in the names of the file's layout version
    (format 2: ``wrench``); with ``layout``, also each written dataset's (file offset, row
    bytes, dtype) for in-place writes."""
    with open_checked(path) as f:
        try:
            if "entry/samples" not in f:
                raise ScanFileError(f"{path}: has no /entry/samples group: not a palpation scan file")
            s = f["entry/samples"]
            version = _file_version(f, path)
            if "depths" not in s:
                raise ScanFileError(f"{path}: /entry/samples/depths is missing: not a scan file of this version "
                                    f"(format {FORMAT_VERSION})")
            k_shape = s["depths"].shape
            k = int(k_shape[1]) if len(k_shape) == 2 and k_shape[1] >= 1 else 0
            if k == 0:
                raise _damaged(path, f"/entry/samples/depths has shape {k_shape}, expected (n, K)")
            data, offsets = {}, {}
            n = None
            sliding = "stiffness_std" in s
            written = written_fields(version, sliding)
            for name, (shape, dtype, _, _) in sample_fields(k, version, sliding).items():
                if name not in s:
                    raise ScanFileError(f"{path}: /entry/samples/{name} is missing")
                ds = s[name]
                if ds.dtype != np.dtype(dtype):
                    raise _damaged(path, f"/entry/samples/{name} has type {ds.dtype}, expected {np.dtype(dtype)}")
                n = ds.shape[0] if n is None and ds.shape else n
                if ds.shape != (n,) + shape:
                    want = "(n" + "".join(f", {d}" for d in shape) + ")"
                    raise ScanFileError(f"{path}: /entry/samples/{name} has shape {ds.shape}, expected {want} "
                                        f"with n = {n}")
                if name in _FIXED:
                    data[name] = _get(s, name, path, kind="if", shape=(n,))
                else:
                    data[name] = ds[...]
                if layout and name in written:
                    off = ds.id.get_offset()
                    if off is None:
                        raise ScanFileError(f"{path}: /entry/samples/{name} has no contiguous storage; this file was "
                                            "not written by palpation scan")
                    offsets[name] = (off, int(np.prod(shape, dtype=int)) * ds.dtype.itemsize, np.dtype(ds.dtype))
            if "journal" not in s:
                raise ScanFileError(f"{path}: /entry/samples/journal is missing")
            j = s["journal"]
            if j.shape != (n,) or j.dtype != journal_dtype(k, version, sliding):
                raise _damaged(path, f"/entry/samples/journal has shape {j.shape} and type {j.dtype}, expected "
                                     f"({n},) rows of {journal_dtype(k, version, sliding)}")
            journal = j[...]
            if layout:
                off = j.id.get_offset()
                if off is None:
                    raise ScanFileError(f"{path}: /entry/samples/journal has no contiguous storage")
                offsets["journal"] = (off, j.dtype.itemsize, j.dtype)
                if sliding and "entry/stream/readings" in f:
                    r = f["entry/stream/readings"]
                    if r.dtype != STREAM_DTYPE or r.id.get_offset() is None:
                        raise ScanFileError(f"{path}: /entry/stream/readings is not as palpation scan writes it")
                    offsets["stream"] = (r.id.get_offset(), STREAM_DTYPE.itemsize, STREAM_DTYPE)
        except ScanFileError:
            raise
        except Exception as exc:   # h5py on a damaged object header, heap or B-tree
            raise _damaged(path, "/entry/samples cannot be read", exc) from None
    return (data, journal, offsets) if layout else (data, journal)


def read_samples(path) -> Samples:
    """Every row of /entry/samples, as the checksummed journal says: finished points that
    only the journal holds (a crash between syncs) are filled in from it, values that
    disagree with it are replaced by its (with a ScanFileWarning)."""
    data, journal = _read_rows(path)
    _reconcile(path, data, journal)
    return Samples(**_from_version(data, _layout_version(journal.dtype)))


def read_stream(path) -> np.ndarray:
    """The readings of a sliding scan's stream that were written whole (CRC good), in
    reading order: ``STREAM_DTYPE`` rows (the CRC field dropped)."""
    with open_checked(path) as f:
        try:
            if "entry/stream/readings" not in f:
                raise ScanFileError(f"{path}: has no /entry/stream: not a sliding scan's file")
            r = f["entry/stream/readings"]
            if r.dtype != STREAM_DTYPE:
                raise _damaged(path, f"/entry/stream/readings has type {r.dtype}, expected {STREAM_DTYPE}")
            rows = r[...]
        except ScanFileError:
            raise
        except Exception as exc:
            raise _damaged(path, "/entry/stream/readings cannot be read", exc) from None
    ok = _crc(rows) == rows["crc32"] if len(rows) else np.zeros(0, bool)
    return rows[ok]


def read_meta(path) -> dict:
    """Status, times, program, config text, writer, format, what the file holds, and the
    simulation truth if any."""
    with open_checked(path) as f:
        try:
            if "entry" not in f:
                raise ScanFileError(f"{path}: has no /entry group: not a palpation scan file")
            e = f["entry"]
            if "samples" not in e:
                raise ScanFileError(f"{path}: has no /entry/samples group: not a palpation scan file")
            fmt = _file_version(f, path)
            meta = {k: (_get_str(e, k, path) if k in e else "")
                    for k in ("status", "start_time", "end_time", "program_name", "config")}
            meta["version"] = str(e["program_name"].attrs.get("version", "")) if "program_name" in e else ""
            meta["format_version"] = fmt
            meta["pid"] = int(e.attrs.get("pid", -1))
            meta["host"] = str(e.attrs.get("host", ""))
            meta["sim"] = json.loads(_get_str(e["sim"], "phantom_json", path)) if "sim" in e else None
            meta["has_map"] = "map" in e and "stiffness" in e["map"]
            meta["has_surface"] = "surface" in e
            meta["has_inclusions"] = "inclusions" in e
            meta.update({k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in e.attrs.items()
                         if k not in ("NX_class", "default", "pid", "host", "format_version")})
        except ScanFileError:
            raise
        except Exception as exc:
            raise _damaged(path, "/entry cannot be read", exc) from None
    return meta


# -- imported probing records -------------------------------------------------------------------

#: /entry/samples datasets of an imported file beyond a scan's: {name: (units, description)}
RECORD_FIELDS = {
    "point_id": (None, "the point's name in the probing record (UTF-8)"),
    "probe_position": ("mm", "probe position at each step, as recorded (NaN beyond a point's steps)"),
    "probe_force": ("N", "force vector at each step, as recorded"),
    "normal": (None, "outward surface normal (unit)"),
    "normal_recorded": (None, "outward surface normal as recorded"),
    "surface_point": ("mm", "where the force-depth line meets zero force (the first step without one)"),
    "contact_step": (None, "first step in contact (-1: none)"),
}


def is_hdf5(path) -> bool:
    """The regular file at ``path`` starts with the HDF5 signature (False when it cannot
    be read, and for a pipe, FIFO or device: a sniff would take bytes a stream gives once,
    or wait for a writer forever)."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):
            return False
        with open(path, "rb") as fh:
            return fh.read(8) == b"\x89HDF\r\n\x1a\n"
    except OSError:
        return False


def write_records(path, records: dict, source: dict) -> None:
    """Add an imported file's original records (``RECORD_FIELDS``; point ids as str) and
    /entry/source (where they came from, as JSON) in one rewrite; x, y and surface_z are
    labelled as the surface's coordinates."""
    if set(records) != set(RECORD_FIELDS):
        raise ValueError(f"records must hold {sorted(RECORD_FIELDS)}, got {sorted(records)}")
    data = {k: (np.array(list(v), dtype=object) if k == "point_id" else np.asarray(v)) for k, v in records.items()}

    def edit(f):
        s = f["entry/samples"]
        for name, (units, desc) in RECORD_FIELDS.items():   # point ids: variable-length UTF-8
            kw = {"dtype": _h5().string_dtype("utf-8")} if name == "point_id" else {}
            _put(s, name, data[name], units=units, long_name=desc, **kw)
        g = f["entry"].create_group("source")
        g.attrs["NX_class"] = "NXcollection"
        _put_str(g, "source_json", json.dumps(source))
        s["x"].attrs["long_name"] = "in-surface u of the point"
        s["y"].attrs["long_name"] = "in-surface v of the point"
        s["surface_z"].attrs["long_name"] = "height of the surface point above the fitted plane"
    ids = sum(len(i.encode("utf-8")) + 16 for i in records["point_id"])
    rewrite(path, edit, extra_bytes=ids + sum(v.nbytes for k, v in data.items() if k != "point_id") + 64 * 1024)


#: /entry/records of a file imported from a continuous-palpation record: {name: (units, description)}
SLIDING_RECORD_FIELDS = {
    "t_s": ("s", "time of each reading, as recorded"),
    "position": ("mm", "probe position of each reading, as recorded"),
    "force": ("N", "force on the probe from the sample, as recorded"),
    "normal": (None, "outward surface normal of each reading (recorded, or the fitted plane's)"),
    "ramp": (None, "the ramp (row of /entry/samples) each reading belongs to; -1: none"),
}


def write_sliding_records(path, records: dict, source: dict) -> None:
    """Add an imported continuous-palpation record's readings (``SLIDING_RECORD_FIELDS``)
    as /entry/records and /entry/source, in one rewrite."""
    if set(records) != set(SLIDING_RECORD_FIELDS):
        raise ValueError(f"records must hold {sorted(SLIDING_RECORD_FIELDS)}, got {sorted(records)}")

    def edit(f):
        g = f["entry"].create_group("records")
        g.attrs["NX_class"] = "NXcollection"
        for name, (units, desc) in SLIDING_RECORD_FIELDS.items():
            _put(g, name, np.asarray(records[name]), units=units, long_name=desc)
        src = f["entry"].create_group("source")
        src.attrs["NX_class"] = "NXcollection"
        _put_str(src, "source_json", json.dumps(source))
        s = f["entry/samples"]
        s["x"].attrs["long_name"] = "in-surface u of the ramp"
        s["y"].attrs["long_name"] = "in-surface v of the ramp"
        s["surface_z"].attrs["long_name"] = "height of the ramp's contact point above the fitted plane"
    rewrite(path, edit, extra_bytes=sum(np.asarray(v).nbytes for v in records.values()) + 64 * 1024)


def read_sliding_records(path) -> dict | None:
    """An imported continuous-palpation record's readings ({name: array}), or None when
    the file holds none."""
    with open_checked(path) as f:
        try:
            if "entry/records" not in f:
                return None
            g = f["entry/records"]
            return {name: _get(g, name, path, kind="if" if name == "ramp" else "f") for name in SLIDING_RECORD_FIELDS}
        except ScanFileError:
            raise
        except Exception as exc:
            raise _damaged(path, "/entry/records cannot be read", exc) from None


def read_source(path) -> dict | None:
    """/entry/source of an imported file (where its data came from), or None."""
    with open_checked(path) as f:
        try:
            if "entry/source" not in f:
                return None
            return json.loads(_get_str(f["entry/source"], "source_json", path))
        except ScanFileError:
            raise
        except Exception as exc:   # bad JSON, or h5py on a damaged object
            raise _damaged(path, "/entry/source cannot be read", exc) from None


def read_records(path) -> dict:
    """An imported file's original records: {name: array} of ``RECORD_FIELDS`` (point ids
    as a list of str)."""
    with open_checked(path) as f:
        try:
            s = f["entry/samples"]
        except Exception as exc:   # a missing or damaged group
            raise _damaged(path, "the imported records cannot be read", exc) from None
        # each written whole with its @crc32: a flipped byte is a damaged file, never a number
        # (point ids: variable-length, or fixed-length in files before they were)
        out = {name: _get(s, name, path, kind="SO" if name == "point_id" else "iuf") for name in RECORD_FIELDS}
    ids = []
    for k, b in enumerate(out["point_id"]):
        try:
            ids.append(bytes(b).decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise _damaged(path, f"/entry/samples/point_id row {k} is not UTF-8", exc) from None
    out["point_id"] = ids
    return out


def describe_status(path, meta: dict) -> str:
    """The status as a user should read it: a file marked running whose writer is gone
    was interrupted."""
    status = meta["status"]
    if status != Status.RUNNING:
        return status
    holder = writer(path)
    if holder is not None:
        return f"running ({holder})"
    return f"{Status.INTERRUPTED} (writer gone: the scan process ended without closing the file; complete it with --resume)"

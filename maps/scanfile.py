"""The scan file: one NeXus-compatible HDF5 file per scan.

Durability. The file is created whole, with every planned grid point's row already
allocated (contiguous datasets, flags = 0 "pending"), in a temporary file that is
fsync'd and renamed into place. While the scan runs the HDF5 structure is never
touched: each finished point is written with one ``os.pwrite`` as one row of
``/entry/samples/journal`` (all its values, its flags and a CRC-32 of the row), then
``fdatasync``; the per-field datasets are filled from the same values every few dozen
points (one dirty page per sync instead of seven keeps a durable point at ~0.1 ms).
A ``kill -9`` or power cut at any moment therefore leaves a valid HDF5 file in which
every finished point is in the journal; readers and ``--resume`` fill the fields from
it. Changes of structure (status, the map, detections) are made on a copy that
replaces the file atomically.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import tempfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

# Row flags
MEASURED = 1          # the row holds a finished point
BASELINE_REUSED = 2   # tau_free is the run's single baseline, not this point's own
FORCE_LIMIT = 4       # the normal force exceeded probe.max_force_n; the probe retracted
SATURATED = 8         # a load-cell reading hit full scale
NO_CONTACT = 16       # the normal force never rose above the noise: the probe met no surface

FLAG_NAMES = {MEASURED: "measured", BASELINE_REUSED: "baseline_reused", FORCE_LIMIT: "force_limit",
              SATURATED: "saturated", NO_CONTACT: "no_contact"}

#: the layout version written to /entry@format_version
FORMAT_VERSION = 2


def sample_fields(depth_steps: int = 1) -> dict:
    """The /entry/samples datasets of a file whose points have ``depth_steps`` force-depth
    points each: {name: (trailing shape, dtype, units, description)}."""
    k = int(depth_steps)
    return {
        "index": ((), "<i8", None, "grid index in plan order"),
        "x": ((), "<f8", "mm", "stage X of the point"),
        "y": ((), "<f8", "mm", "stage Y of the point"),
        "time": ((), "<f8", "s", "seconds since start_time when the point finished"),
        "tau_free": ((3,), "<f8", "N", "free-space actuator forces (mean)"),
        "tau_contact": ((3,), "<f8", "N", "actuator forces at full indentation (mean)"),
        "wrench": ((6,), "<f8", "N; N*mm", "sensed wrench [f; m] in BDS at full indentation"),
        "normal_force": ((), "<f8", "N", "f . n at full indentation, positive when the tissue pushes back"),
        "stiffness": ((), "<f8", "N/mm", "slope of normal force over indentation (fixed surface: force / depth)"),
        "flags": ((), "<u4", None, "bit 0 measured, 1 baseline reused, 2 force limit, 3 saturated, 4 no contact"),
        "surface_z": ((), "<f8", "mm", "stage Z where the force-depth line meets zero force (surface search)"),
        "depths": ((k,), "<f8", "mm", "indentation of each force-depth point, from the contact"),
        "forces": ((k,), "<f8", "N", "normal force of each force-depth point"),
        "fit_rms": ((), "<f8", "N", "rms residual of the force-depth line"),
    }


#: the fields a finished point writes (index, x and y are fixed at creation)
WRITTEN = ("time", "tau_free", "tau_contact", "wrench", "normal_force", "stiffness", "flags", "surface_z",
           "depths", "forces", "fit_rms")


def journal_dtype(depth_steps: int = 1) -> np.dtype:
    """One journal row: the point's position, every written field, and a CRC-32 of the
    bytes before it (packed, little-endian: the row is the unit of a durable write)."""
    f = sample_fields(depth_steps)
    cols = [("x", "<f8"), ("y", "<f8")] + [(n, f[n][1], f[n][0]) for n in WRITTEN] + [("crc32", "<u4")]
    return np.dtype(cols)


class ScanFileError(ValueError):
    """A file that is not a readable scan file; the message names the file and the problem."""


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _h5():
    import h5py
    return h5py


def _str(group, name, value):
    if name in group:
        del group[name]
    group.create_dataset(name, data=value, dtype=_h5().string_dtype())


def _fsync_dir(path: Path):
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def create(path, xy, *, config_text: str, program: str, version: str, sim: dict | None = None,
           extra: dict | None = None, depth_steps: int = 1) -> None:
    """Create a scan file for the planned points ``xy`` (n, 2) mm, atomically, with
    ``depth_steps`` force-depth points per sample."""
    h5py = _h5()
    path = Path(path)
    xy = np.asarray(xy, float)
    n = len(xy)
    fields = sample_fields(depth_steps)

    def build(tmp):
        with h5py.File(tmp, "w", track_order=True) as f:
            f.attrs["default"] = "entry"
            f.attrs["creator"] = f"{program} {version}"
            e = f.create_group("entry")
            e.attrs["NX_class"] = "NXentry"
            e.attrs["default"] = "map"
            e.attrs["format_version"] = FORMAT_VERSION
            e.attrs["pid"] = os.getpid()
            e.attrs["host"] = socket.gethostname()
            _str(e, "status", "running")
            _str(e, "start_time", now_iso())
            _str(e, "end_time", "")
            _str(e, "program_name", program)
            e["program_name"].attrs["version"] = version
            _str(e, "config", config_text)
            for k, v in (extra or {}).items():
                e.attrs[k] = v
            s = e.create_group("samples")
            s.attrs["NX_class"] = "NXdata"
            s.attrs["signal"] = "stiffness"
            # NeXus "2D scatter": a 1-D signal whose points have coordinates x and y
            # (both index dimension 0; @axes is omitted, as NXdata prescribes)
            s.attrs["x_indices"] = [0]
            s.attrs["y_indices"] = [0]
            for name, (shape, dtype, units, desc) in fields.items():
                if name == "index":
                    data = np.arange(n, dtype=dtype)
                elif name in ("x", "y"):
                    data = xy[:, 0 if name == "x" else 1].astype(dtype)
                elif name == "flags":
                    data = np.zeros(n, dtype)
                else:
                    data = np.full((n,) + shape, np.nan, dtype)
                ds = s.create_dataset(name, data=data, track_times=False)   # contiguous, allocated
                if units:
                    ds.attrs["units"] = units
                ds.attrs["long_name"] = desc
            j = s.create_dataset("journal", data=np.zeros(n, journal_dtype(depth_steps)), track_times=False)
            j.attrs["long_name"] = "durable per-point log (one pwrite + fdatasync per point, CRC-32 per row)"
            if sim is not None:
                write_sim(e, sim)
    _atomic_replace(path, build)


def _atomic_replace(path: Path, build) -> None:
    """Write a new version of ``path`` with ``build(tmp_path)`` beside it, fsync it, and
    rename it into place: readers see the old file or the new one, never a partial one."""
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        build(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_sim(entry, sim: dict):
    """/entry/sim: the phantom as simulated, its true inclusions as datasets."""
    if "sim" in entry:
        del entry["sim"]
    g = entry.create_group("sim")
    g.attrs["NX_class"] = "NXcollection"
    g.attrs["phantom_json"] = json.dumps(sim)
    inc = sim.get("inclusions", [])
    g.create_dataset("center_mm", data=np.array([i["center_mm"] for i in inc], float).reshape(-1, 2)).attrs["units"] = "mm"
    g.create_dataset("diameter_mm", data=np.array([i["diameter_mm"] for i in inc], float)).attrs["units"] = "mm"
    g.create_dataset("depth_mm", data=np.array([i["depth_mm"] for i in inc], float)).attrs["units"] = "mm"
    g.create_dataset("size_mm", data=np.array(sim.get("size_mm", [np.nan] * 3), float)).attrs["units"] = "mm"
    g.create_dataset("youngs_modulus_mpa", data=float(sim.get("youngs_modulus_mpa", np.nan))).attrs["units"] = "MPa"


def _crc(rows: np.ndarray) -> np.ndarray:
    """CRC-32 of each journal row's bytes before its crc32 field."""
    import zlib
    raw = np.ascontiguousarray(rows).view(np.uint8).reshape(len(rows), rows.dtype.itemsize)[:, :-4]
    return np.array([zlib.crc32(r) for r in raw], dtype="<u4")


def journal_row(x, y, vals: dict, dtype: np.dtype) -> np.ndarray:
    """The journal row of one finished point (CRC filled in): a structured array of one."""
    row = np.zeros(1, dtype)
    row["x"], row["y"] = x, y
    for name in WRITTEN:
        row[name] = vals[name]
    row["crc32"] = _crc(row)
    return row


def journal_valid(rows: np.ndarray) -> np.ndarray:
    """Rows of a journal that hold a complete finished point (flags measured, CRC good)."""
    ok = (rows["flags"] & MEASURED) != 0
    idx = np.nonzero(ok)[0]
    ok[idx] = _crc(rows[idx]) == rows["crc32"][idx]
    return ok


class Recorder:
    """Writes finished points into their preallocated rows (see the module docstring).

    Parameters
    ----------
    path : the scan file.
    sync : fdatasync after every point (power-cut safety); False trusts the OS cache,
        which survives kill -9 but not a power cut.
    field_every : points between writes of the per-field datasets.
    """

    def __init__(self, path, *, sync: bool = True, field_every: int = 64):
        h5py = _h5()
        self.path = Path(path)
        self.sync = sync
        self.field_every = int(field_every)
        self._layout = {}
        with h5py.File(self.path, "r") as f:
            s = f["entry/samples"]
            self.n = len(s["flags"])
            for name in WRITTEN + ("journal",):
                if name not in s:
                    raise ScanFileError(f"{self.path}: /entry/samples/{name} is missing; this file was not written "
                                        "by this version of palpation scan")
                ds = s[name]
                off = ds.id.get_offset()
                if off is None:
                    raise ScanFileError(f"{self.path}: /entry/samples/{name} has no contiguous storage; "
                                        "this file was not written by palpation scan")
                row = int(np.prod(ds.shape[1:], dtype=int)) * ds.dtype.itemsize
                self._layout[name] = (off, row, np.dtype(ds.dtype))
            self.depth_steps = int(s["depths"].shape[1])
            self.flags = s["flags"][...]
            journal = s["journal"][...]
            self.xy = np.column_stack([s["x"][...], s["y"][...]])
        self.dtype = journal.dtype
        self._fd = os.open(self.path, os.O_RDWR)
        self._pending: list[tuple[int, dict]] = []
        # repair: points in the journal whose fields were not yet written (a crash)
        for i in np.nonzero(journal_valid(journal) & ((self.flags & MEASURED) == 0))[0]:
            self._pending.append((int(i), {n: journal[n][i] for n in WRITTEN}))
            self.flags[i] = int(journal["flags"][i])
        self._flush_fields()

    def done(self) -> np.ndarray:
        return (self.flags & MEASURED) != 0

    def record(self, i: int, *, time, tau_free, tau_contact, wrench, normal_force, stiffness, flags,
               surface_z=np.nan, depths=None, forces=None, fit_rms=np.nan) -> None:
        """Write point ``i``; it counts as finished once its journal row is on disk."""
        k = self.depth_steps
        vals = dict(time=time, tau_free=tau_free, tau_contact=tau_contact, wrench=wrench,
                    normal_force=normal_force, stiffness=stiffness, flags=int(flags) | MEASURED,
                    surface_z=surface_z, depths=np.full(k, np.nan) if depths is None else depths,
                    forces=np.full(k, np.nan) if forces is None else forces, fit_rms=fit_rms)
        off, row, _ = self._layout["journal"]
        os.pwrite(self._fd, journal_row(self.xy[i, 0], self.xy[i, 1], vals, self.dtype).tobytes(), off + i * row)
        if self.sync:
            os.fdatasync(self._fd)
        self.flags[i] = vals["flags"]
        self._pending.append((i, vals))
        if len(self._pending) >= self.field_every:
            self._flush_fields()

    def _flush_fields(self):
        for i, vals in self._pending:
            for name in WRITTEN:   # flags is not last, but the journal row is the durable record
                off, row, dt = self._layout[name]
                os.pwrite(self._fd, np.asarray(vals[name], dtype=dt).tobytes(), off + i * row)
        if self._pending and self.sync:
            os.fdatasync(self._fd)
        self._pending.clear()

    def close(self):
        if self._fd is not None:
            self._flush_fields()
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def rewrite(path, edit) -> None:
    """Apply ``edit(h5py.File)`` to a copy of the file and replace the file atomically."""
    h5py = _h5()
    path = Path(path)

    def build(tmp):
        shutil.copyfile(path, tmp)
        with h5py.File(tmp, "r+") as f:
            edit(f)
    _atomic_replace(path, build)


def set_status(path, status: str, *, end: bool = False, pid: int | None = None) -> None:
    def edit(f):
        e = f["entry"]
        _str(e, "status", status)
        if end:
            _str(e, "end_time", now_iso())
        if pid is not None:
            e.attrs["pid"] = pid
            e.attrs["host"] = socket.gethostname()
    rewrite(path, edit)


@dataclass
class Samples:
    """The recorded rows of a scan file (all planned rows; ``done`` marks finished ones).
    Shapes: (n,) each, but tau_free, tau_contact (n, 3), wrench (n, 6), depths and
    forces (n, K)."""

    index: np.ndarray
    x: np.ndarray
    y: np.ndarray
    time: np.ndarray
    tau_free: np.ndarray
    tau_contact: np.ndarray
    wrench: np.ndarray
    normal_force: np.ndarray
    stiffness: np.ndarray
    flags: np.ndarray
    surface_z: np.ndarray
    depths: np.ndarray
    forces: np.ndarray
    fit_rms: np.ndarray

    @property
    def done(self) -> np.ndarray:
        return (self.flags & MEASURED) != 0

    @property
    def usable(self) -> np.ndarray:
        """Finished rows fit for the map: measured, finite, not force-limited, saturated or without contact."""
        bad = FORCE_LIMIT | SATURATED | NO_CONTACT
        return self.done & ((self.flags & bad) == 0) & np.isfinite(self.stiffness)


def open_checked(path):
    """Open a scan file read-only, turning every failure into a one-line ScanFileError."""
    h5py = _h5()
    p = Path(path)
    if not p.exists():
        raise ScanFileError(f"{p}: no such file")
    if p.is_dir():
        raise ScanFileError(f"{p}: is a directory, not a scan file")
    try:
        is_h5 = h5py.is_hdf5(p)
    except OSError as exc:
        raise ScanFileError(f"{p}: cannot read: {exc}") from None
    if not is_h5:
        raise ScanFileError(f"{p}: not an HDF5 file (expected a scan file written by 'palpation scan')")
    try:
        return h5py.File(p, "r")
    except OSError as exc:
        msg = str(exc).splitlines()[0]
        if "truncated" in msg.lower() or "eof" in msg.lower():
            raise ScanFileError(f"{p}: the HDF5 file is truncated or damaged ({msg})") from None
        raise ScanFileError(f"{p}: cannot open as HDF5 ({msg})") from None


def read_samples(path) -> Samples:
    """Every row of /entry/samples; finished points that only the journal holds (a crash
    between syncs) are filled in from it."""
    with open_checked(path) as f:
        if "entry/samples" not in f:
            raise ScanFileError(f"{path}: has no /entry/samples group: not a palpation scan file")
        s = f["entry/samples"]
        k = int(s["depths"].shape[1]) if "depths" in s and len(s["depths"].shape) == 2 else 1
        data = {}
        n = None
        for name, (shape, _, _, _) in sample_fields(k).items():
            if name not in s:
                raise ScanFileError(f"{path}: /entry/samples/{name} is missing")
            try:
                arr = s[name][...]
            except OSError as exc:
                raise ScanFileError(f"{path}: /entry/samples/{name} cannot be read ({str(exc).splitlines()[0]}): "
                                    "the file is truncated or damaged") from None
            n = len(arr) if n is None else n
            if arr.shape != (n,) + shape:
                want = "(n" + "".join(f", {d}" for d in shape) + ")"
                raise ScanFileError(f"{path}: /entry/samples/{name} has shape {arr.shape}, expected {want} with n = {n}")
            data[name] = arr
        if "journal" in s:
            j = s["journal"][...]
            if j.shape != (n,) or j.dtype != journal_dtype(k):
                raise ScanFileError(f"{path}: /entry/samples/journal has shape {j.shape} and type {j.dtype}, "
                                    f"expected ({n},) rows of {journal_dtype(k)}")
            missing = journal_valid(j) & ((data["flags"] & MEASURED) == 0)
            for i in np.nonzero(missing)[0]:   # finished points whose fields a crash left unwritten
                for name in WRITTEN:
                    data[name][i] = j[name][i]
    return Samples(**data)


def read_meta(path) -> dict:
    """Status, times, program, config text, pid/host, and the simulation truth if any."""
    with open_checked(path) as f:
        if "entry" not in f:
            raise ScanFileError(f"{path}: has no /entry group: not a palpation scan file")
        e = f["entry"]

        def s(name):
            if name not in e:
                return ""
            v = e[name][()]
            return v.decode() if isinstance(v, bytes) else str(v)
        meta = {k: s(k) for k in ("status", "start_time", "end_time", "program_name", "config")}
        meta["version"] = e["program_name"].attrs.get("version", "") if "program_name" in e else ""
        meta["format_version"] = int(e.attrs.get("format_version", 1))
        meta["pid"] = int(e.attrs.get("pid", -1))
        meta["host"] = str(e.attrs.get("host", ""))
        meta["sim"] = json.loads(e["sim"].attrs["phantom_json"]) if "sim" in e else None
        meta["has_map"] = "map" in e and "stiffness" in e["map"]
        meta["has_inclusions"] = "inclusions" in e
        meta.update({k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in e.attrs.items()
                     if k not in ("NX_class", "default", "pid", "host", "format_version")})
    return meta


def process_alive(meta: dict) -> bool:
    """Whether the scan process that wrote 'running' is still alive on this host."""
    if meta.get("host") != socket.gethostname() or meta.get("pid", -1) <= 0:
        return False
    try:
        os.kill(meta["pid"], 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True

"""Probing records in and out: ``palpation import probing`` and ``palpation export``.

Import turns another robot's force-depth records (``maps.probing``) into a scan file of
the same layout as a scan's: /entry/samples with one row per probed point (in-surface
u, v as x, y; the height above the fitted plane as surface_z; the force-depth points),
plus the original 3-D probe positions, forces and normals; the stiffness map and the
surface height map built from the scattered points (``maps.scattered``) and the
detections; /entry/source saying where the data came from and how it was read.

Export writes the same long-format CSV back: an imported file's original records, or a
scan's own force-depth ramps (probe positions in a frame whose z is up, -stage Z; the
normal +z; the force vector the normal force along it: the tissue's push on the probe).
"""
from __future__ import annotations

import csv
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from maps import probing, scanfile
from maps.forcedepth import fit_force_depth

from . import __version__
from .errors import BadInput, RunFailed
from .jobs import Terminate, shell_arg, signals_as_exceptions, writing
from .analysis import IMPORTED, SampleKind, analyse, is_imported
from .runfile import check_output
from .stored import file_config


@dataclass
class ImportResult:
    path: Path
    points: int
    usable: int
    flagged: dict
    sign_how: str
    noise_n: float
    tilt_deg: float
    height_range_mm: float
    inclusions: list
    picture: Path | None
    with_modulus: int = 0
    modulus_median_kpa: float = float("nan")


def _check_output(src: Path, out: Path, force: bool, picture: Path | None, config=None):
    if src.is_dir():
        raise BadInput(f"{src}: is a directory, not a probing CSV")
    if scanfile.is_hdf5(src):
        raise BadInput(f"{src}: is an HDF5 file (a scan file?), not a probing CSV")
    check_output(out, picture, {"the records CSV": src, "the config": config})
    if out.exists() and not force:
        raise BadInput(f"{out}: already exists; use --force to overwrite it")


def import_probing(cfg, src, out, *, force: bool = False, sign: str = "auto", min_contact_steps: int = 3,
                   save_picture: bool = True, tip_radius_mm: float | None = None,
                   poisson: float | None = None) -> ImportResult:
    """Import the probing CSV ``src`` into the scan file ``out`` with ``cfg``'s [map] and
    [detect]; the Hertz fit with ``tip_radius_mm`` and ``poisson`` (default ``cfg``'s
    [probe] ones) and [sample] thickness_mm. BadInput (nothing written) for a bad record
    or output path."""
    src, out = Path(src), Path(out)
    picture = out.with_suffix(".png") if save_picture else None
    _check_output(src, out, force, picture, cfg.source)
    try:
        rec = probing.read_probing_csv(src)
        pts = probing.reduce_records(rec, sign=sign, min_contact_steps=min_contact_steps,
                                     tip_radius_mm=cfg.probe.tip_radius_mm if tip_radius_mm is None else tip_radius_mm,
                                     poisson=cfg.probe.poisson_ratio if poisson is None else poisson,
                                     thickness_mm=cfg.sample.thickness_mm or None)
        probing.check_layout(pts, src)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    if pts.usable.sum() < 4:
        raise BadInput(f"{src}: only {int(pts.usable.sum())} of {len(rec)} points give a stiffness (a map needs 4): "
                       + probing.diagnose(pts, min_contact_steps))
    m, found = _import_whole(cfg, src, out, lambda path: _write_import(cfg, path, rec, pts, _source(rec, pts, min_contact_steps)))
    picture = _picture(m, found, picture, out)
    flagged = _flag_counts(pts.flags)
    has_e = np.isfinite(pts.modulus)
    return ImportResult(out, len(rec), int(pts.usable.sum()), flagged, pts.sign_how, pts.noise_n, pts.frame.tilt_deg,
                        float(np.ptp(pts.h[pts.usable])), list(found) if found is not None else [], picture,
                        int(has_e.sum()), float(np.median(pts.modulus[has_e])) if has_e.any() else float("nan"))


@dataclass
class SlidingImport:
    path: Path
    readings: int
    ramps: int
    usable: int
    flagged: dict
    noise_n: float
    tilt_deg: float
    normals: str
    inclusions: list
    picture: Path | None


def import_sliding(cfg, src, out, *, force: bool = False, save_picture: bool = True) -> SlidingImport:
    """Import the continuous-palpation CSV ``src`` (``maps.continuous``) into the scan file
    ``out``: one row per ramp (as a sliding scan's: ``position`` in the records' frame,
    the stiffness and contact height with their standard deviations), the readings as
    /entry/records, the map from the ramps' estimates. BadInput (nothing written) for a
    bad record or output path."""
    from maps import continuous
    src, out = Path(src), Path(out)
    picture = out.with_suffix(".png") if save_picture else None
    _check_output(src, out, force, picture, cfg.source)
    try:
        rec = continuous.read_sliding_csv(src)
        est = continuous.reduce_stream(rec)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    if est.usable.sum() < 4:
        raise BadInput(f"{src}: only {int(est.usable.sum())} of {len(est)} ramps give a stiffness (a map needs 4)")
    source = dict(rec.source, kind=IMPORTED, format="continuous palpation", ramps=len(est), points=len(est),
                  force_noise_n=est.noise_n, frame=est.frame.to_dict(), tilt_deg=est.frame.tilt_deg,
                  normal_force="f . n (the sample's push on the probe)", sign_chosen="as recorded",
                  coordinates="u, v in the plane fitted to the probe's path (u along the data's x); surface_z: "
                              "the contact point's height above that plane, mm")
    ramp_of = np.full(len(rec), -1, np.int64)
    for i, (a, b) in enumerate(zip(est.first, est.last)):
        ramp_of[a:b + 1] = i
    normals = rec.normals if rec.normals is not None else np.broadcast_to(est.frame.e3, rec.positions.shape)
    def write(path):
        from . import describe
        scanfile.create(path, np.column_stack([est.u, est.v]), config_text=cfg.text, resolved_text=cfg.resolved_text(),
                        program="palpation", version=__version__, extra={"source": IMPORTED}, sliding=True,
                        instrument=describe.imported_instrument(source),
                        sample=describe.imported_sample(src.name, est.u, est.v))
        nan3 = np.full(3, np.nan)
        with scanfile.Recorder(path, sync=False) as r:
            for i in range(len(est)):
                a, b = est.first[i], est.last[i] + 1
                deep = a + int(np.argmax(-(rec.positions[a:b] - est.frame.origin) @ est.frame.e3))
                r.record(i, time=est.time[i], tau_free=nan3, tau_contact=nan3, force=rec.forces[deep],
                         moment=nan3, normal_force=float(rec.forces[deep] @ normals[deep]),
                         stiffness=est.stiffness[i], flags=int(est.flags[i]), surface_z=est.surface_h[i],
                         fit_rms=est.fit_rms[i], position=est.position[i], stiffness_std=est.stiffness_std[i],
                         surface_std=est.surface_std[i])
        scanfile.write_sliding_records(path, {"t_s": rec.t, "position": rec.positions, "force": rec.forces,
                                             "normal": np.asarray(normals), "ramp": ramp_of}, source)

    m, found = _import_whole(cfg, src, out, write)
    picture = _picture(m, found, picture, out)
    flagged = _flag_counts(est.flags)
    return SlidingImport(out, len(rec), len(est), int(est.usable.sum()), flagged, est.noise_n, est.frame.tilt_deg,
                         rec.source["normals"], list(found) if found is not None else [], picture)


def _import_whole(cfg, src, out, write):
    """Run ``write(path)`` (the file of the records), build and store its maps, in a
    temporary file beside ``out`` under ``out``'s writer lock, with SIGTERM and Ctrl+C
    taken as exceptions, then rename it into place: an import is made whole or not at
    all, even killed with -9 (an existing ``out`` stays as it was until then; the CSV
    keeps the data). Returns (map, detections)."""
    with signals_as_exceptions() as term, writing(out, "palpation import"):
        tmp = None
        try:
            tmp = scanfile.new_temp(out)
            write(tmp)
            term.check()   # a signal whose exception a callback swallowed stops here
            a = analyse(scanfile.read_samples(tmp), cfg, SampleKind.IMPORTED)
            m, found = a.stiffness_map, a.detections
            term.check()
            scanfile.store_results(tmp, status=scanfile.Status.COMPLETE, end=True, stiffness_map=m,
                                   surface_map=a.surface_map, detections=found, stored_by="palpation import")
            term.check()
            scanfile.publish(tmp, out)
        except BaseException as exc:
            if tmp is not None:
                tmp.unlink(missing_ok=True)
            _failed(exc, term, src, out)
            raise
    return m, found


def _failed(exc, term, src, out) -> None:
    """An import that failed: the failure as the error a user reads (the caller re-raises
    what is left: a bug). ``out`` was not touched."""
    if isinstance(exc, Terminate) or term.received:   # h5py may have wrapped it
        raise RunFailed(f"terminated (SIGTERM) while importing {src}; nothing was written") from None
    if isinstance(exc, KeyboardInterrupt) or term.interrupted:
        raise RunFailed(f"interrupted by Ctrl+C while importing {src}; nothing was written") from None
    if isinstance(exc, OSError):
        raise RunFailed(f"{out}: could not write the scan file ({exc.strerror or exc}); nothing was written") from None
    if isinstance(exc, ValueError):   # the map: too fine a spacing for the memory
        raise BadInput(f"{src}: {exc}; nothing was written") from None


def _picture(m, found, picture, out):
    """The imported map's picture at ``picture`` (None: not asked, or it could not be
    written, which is a warning: the import itself is done)."""
    if picture is None or m is None:
        return None
    from maps.plots import plot_heatmap
    try:
        plot_heatmap(m, picture, inclusions=found, title=f"{out.name}: stiffness and detections (imported)")
    except (OSError, ValueError) as exc:
        warnings.warn(f"{picture}: the map picture was not written ({getattr(exc, 'strerror', None) or exc}); "
                      f"draw it with: palpation show {shell_arg(out)}", stacklevel=2)
        return None
    return picture


def _flag_counts(flags) -> dict:
    """{flag name: rows} of the flags set, "measured" aside."""
    return {name: int(((flags & bit) != 0).sum()) for bit, name in scanfile.FLAG_NAMES.items()
            if bit != scanfile.MEASURED and (flags & bit).any()}


def _source(rec, pts, min_contact_steps) -> dict:
    """/entry/source: where the records came from and how they were read."""
    return dict(rec.source, kind=IMPORTED, points=len(rec), normal_force=probing.SIGN_TEXT[pts.sign],
                sign_chosen=pts.sign_how, force_noise_n=pts.noise_n, min_contact_steps=int(min_contact_steps),
                frame=pts.frame.to_dict(), tilt_deg=pts.frame.tilt_deg,
                coordinates="u, v in the plane fitted to the surface points (u along the data's x); "
                            "surface_z: the height above that plane, mm")


def _write_import(cfg, out, rec, pts, source):
    """The scan file of the reduced records: one row per point, the original records
    beside them, and /entry/source."""
    n, K = pts.depths.shape
    P = np.full((n, K, 3), np.nan)
    F = np.full((n, K, 3), np.nan)
    for i, (p, f) in enumerate(zip(rec.positions, rec.forces)):
        P[i, :len(p)], F[i, :len(f)] = p, f
    from . import describe
    scanfile.create(out, np.column_stack([pts.u, pts.v]), config_text=cfg.text, resolved_text=cfg.resolved_text(),
                    program="palpation", version=__version__, extra={"source": IMPORTED}, depth_steps=K,
                    instrument=describe.imported_instrument(source),
                    sample=describe.imported_sample(source.get("name", "probing.csv"), pts.u, pts.v))
    with scanfile.Recorder(out, sync=False) as r:
        for i in range(n):
            last = np.nonzero(np.isfinite(pts.normal_forces[i]))[0][-1]
            r.record(i, time=np.nan, tau_free=np.full(3, np.nan), tau_contact=np.full(3, np.nan),
                     force=F[i, last], moment=np.full(3, np.nan), normal_force=pts.normal_forces[i, last],
                     stiffness=pts.stiffness[i], flags=int(pts.flags[i]), surface_z=pts.h[i],
                     depths=pts.depths[i], forces=pts.normal_forces[i], fit_rms=pts.fit_rms[i],
                     modulus=pts.modulus[i], modulus_std=pts.modulus_std[i], stiffness_span=pts.stiffness_span[i])
    scanfile.write_records(out, {"point_id": rec.ids, "probe_position": P, "probe_force": F, "normal": rec.normals,
                                 "normal_recorded": rec.recorded_normals, "surface_point": pts.surface_points,
                                 "contact_step": pts.contact_step}, source)


def probing_rows(path):
    """The rows of the long-format probing CSV of a scan file: (point, x, y, z, nx, ny,
    nz, fx, fy, fz) tuples. An imported file gives its original records; a scan its
    finished points' force-depth ramps (see the module docstring)."""
    meta = scanfile.read_meta(path)
    if is_imported(meta):
        r = scanfile.read_records(path)
        for pid, p, fv, nv in zip(r["point_id"], r["probe_position"], r["probe_force"], r["normal_recorded"]):
            for j in np.nonzero(np.all(np.isfinite(p), axis=1))[0]:
                yield (pid, *p[j], *nv, *fv[j])
        return
    s = scanfile.read_samples(path)
    ramps = 0
    for i in np.nonzero(s.done)[0]:
        d, fn = s.depths[i], s.forces[i]
        ok = np.isfinite(d) & np.isfinite(fn)
        if ok.sum() < 2 or not math.isfinite(s.surface_z[i]):
            continue
        fit = fit_force_depth(d[ok], fn[ok])
        if not math.isfinite(fit.zero_depth_mm):
            continue
        z_contact = s.surface_z[i] - fit.zero_depth_mm        # stage Z where the depths start
        ramps += 1
        for dj, fj in zip(d[ok], fn[ok]):
            yield (str(int(s.index[i])), s.x[i], s.y[i], -(z_contact + dj), 0.0, 0.0, 1.0, 0.0, 0.0, fj)
    if not ramps:
        raise BadInput(f"{path}: has no force-depth ramps to export (a fixed-surface scan, or no finished point "
                       "met the surface)")


def _check_csv_output(path, out: Path, force: bool):
    """Refuse (BadInput) a CSV path that is a directory, a socket, the scan file, an HDF5
    file, an existing file without ``force``, or in a directory that does not exist. ``-``
    and streams (a FIFO, /dev/stdout) are written as they are (``maps.outputs``)."""
    from maps import outputs
    try:
        outputs.refuse_inputs(out, {"the scan file": path})
        if outputs.kind(out) != "file":
            return
        target = outputs.target(out)
    except outputs.OutputError as exc:
        raise BadInput(str(exc)) from None
    if target.exists():
        if scanfile.is_hdf5(target):
            raise BadInput(f"{out}: is an HDF5 file (a scan file?); a CSV is never written over one")
        if not force:
            raise BadInput(f"{out}: already exists; use --force to overwrite it")


class _Utf8:
    """A text sink over a binary file for ``csv.writer``."""

    def __init__(self, fh):
        self.fh = fh

    def write(self, text):
        return self.fh.write(text.encode("utf-8"))


def _write_csv(out: Path, header, rows) -> None:
    """``header`` and ``rows`` as a CSV at ``out``, whole or not at all (a file) or as a
    stream (``-``, a FIFO): ``maps.outputs.open_output``."""
    from maps import outputs
    try:
        with outputs.open_output(out) as fh:
            w = csv.writer(_Utf8(fh), lineterminator="\n")
            w.writerow(header)
            w.writerows(rows)
    except outputs.OutputError as exc:
        raise BadInput(str(exc)) from None
    except BrokenPipeError:
        raise
    except OSError as exc:
        raise RunFailed(f"{out}: cannot write the CSV ({exc.strerror or exc}); "
                        + (scanfile.write_hint(exc) if outputs.kind(out) == "file" else "the stream is cut short")) from None


def export_probing(path, out, *, force: bool = False) -> tuple[int, bool]:
    """Write ``path``'s force-depth records to ``out`` (atomically; an existing file only
    with ``force``, and never an HDF5 file): a probing CSV, or a sliding scan's stream as
    a continuous-palpation record (``sliding_rows``). Returns (rows written, sliding)."""
    _check_csv_output(path, out, force)
    if scanfile.read_samples(path).sliding:
        recs = scanfile.read_sliding_records(path)
        data = (sliding_rows(path) if recs is None else
                np.column_stack([recs["t_s"], recs["position"], recs["force"], recs["normal"]]))
        rows = [[repr(float(v)) for v in r] for r in data]
        _write_csv(out, SLIDING_COLUMNS, rows)
        return len(rows), True
    rows = [[r[0]] + [repr(float(v)) for v in r[1:]] for r in probing_rows(path)]
    _write_csv(out, probing.COLUMNS, rows)
    return len(rows), False


#: the columns of a continuous-palpation record (a sliding scan exported)
SLIDING_COLUMNS = ("t_s", "x_mm", "y_mm", "z_mm", "fx_n", "fy_n", "fz_n", "nx", "ny", "nz")


def sliding_rows(path) -> np.ndarray:
    """A sliding scan's stream as another robot's continuous-palpation record (k, 10)
    (``palpation import sliding`` reads it back):
    ``SLIDING_COLUMNS``, one row per reading written whole.

    The frame is the probe's on the sample, in the map's coordinates: x, y are the
    stage X, Y at which a point of the sample lies under the probe (the map's), z the
    probe's height over the sample, -stage Z (it falls as the probe indents). That frame
    is the stage's turned half a turn about Z (the sample moves under a still probe),
    so the force on the probe from the sample, sensed by eq (21) through each reading's
    slip direction, is (-f . X, -f . Y, f . Z) with X, Y, Z the stage's axes in BDS; the
    outward normal is +z. Times are the rig's clock, s.
    """
    from stage.base import stage_axes_in_bds

    from .slidejob import make_sliding_plan, sensor_of
    cfg = file_config(path)
    r = scanfile.read_stream(path)
    if not len(r):
        raise BadInput(f"{path}: its stream holds no reading yet")
    plan = make_sliding_plan(cfg)
    axes = stage_axes_in_bds(cfg.probe.surface_normal, cfg.probe.stage_x)
    f = sensor_of(cfg).force(r["tau"], r["tau_free"], plan.axis)
    p = r["position"]
    out = np.column_stack([r["t_s"], p[:, 0], p[:, 1], -p[:, 2], -(f @ axes[0]), -(f @ axes[1]), f @ axes[2],
                           np.zeros(len(r)), np.zeros(len(r)), np.ones(len(r))])
    return out


#: the columns of ``palpation export --csv``: (name with its unit, Samples field, component)
SAMPLE_COLUMNS = (
    ("index", "index", None), ("x_mm", "x", None), ("y_mm", "y", None), ("time_s", "time", None),
    ("stiffness_n_per_mm", "stiffness", None), ("normal_force_n", "normal_force", None),
    ("surface_z_mm", "surface_z", None), ("fit_rms_n", "fit_rms", None), ("flags", "flags", None),
    ("flag_names", None, None),
    ("fx_n", "force", 0), ("fy_n", "force", 1), ("fz_n", "force", 2),
    ("mx_nmm", "moment", 0), ("my_nmm", "moment", 1), ("mz_nmm", "moment", 2),
    ("tau_free_1_n", "tau_free", 0), ("tau_free_2_n", "tau_free", 1), ("tau_free_3_n", "tau_free", 2),
    ("tau_contact_1_n", "tau_contact", 0), ("tau_contact_2_n", "tau_contact", 1), ("tau_contact_3_n", "tau_contact", 2),
    # the ramp's contact mechanics and the hold's relaxation (NaN where a point has none)
    ("modulus_kpa", "modulus", None), ("modulus_std_kpa", "modulus_std", None), ("contact_z_mm", "contact_z", None),
    ("stiffness_span_mm", "stiffness_span", None), ("relax_time_s", "relax_time", None),
    ("relax_time_std_s", "relax_time_std", None), ("relaxed_ratio", "relaxed_ratio", None),
    ("relaxed_modulus_kpa", "relaxed_modulus", None),
)


def flag_names(flags: int) -> str:
    """The names of a row's flag bits, joined by "|" (e.g. "measured|no_contact")."""
    return "|".join(name for bit, name in scanfile.FLAG_NAMES.items() if int(flags) & bit)


def sample_rows(path):
    """One row per finished point of ``path``, in plan order, as ``SAMPLE_COLUMNS``:
    stage X, Y (an imported file: in-surface u, v), mm; seconds since the start; the
    stiffness, N/mm; forces, N; moments, N*mm; the flags as a number and as names. Reads
    only (a running scan's finished points so far)."""
    s = scanfile.read_samples(path)
    for i in np.nonzero(s.done)[0]:   # rows are allocated in plan order
        row = []
        for name, field, k in SAMPLE_COLUMNS:
            if field is None:
                row.append(flag_names(s.flags[i]))
            elif field in ("index", "flags"):
                row.append(str(int(getattr(s, field)[i])))
            else:
                v = getattr(s, field)[i]
                row.append(repr(float(v if k is None else v[k])))
        yield row


def export_samples(path, out, *, force: bool = False) -> int:
    """Write one CSV row per finished point of the scan file ``path`` to ``out``
    (``sample_rows``; the first line names the columns, each with its unit);
    atomically, an existing file only with ``force``, never an HDF5 file. Returns the
    rows written."""
    _check_csv_output(path, out, force)
    rows = list(sample_rows(path))
    _write_csv(out, [c[0] for c in SAMPLE_COLUMNS], rows)
    return len(rows)

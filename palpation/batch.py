"""Commands over several scan files (``info``, ``detect``, ``export`` with ``SCAN.h5 ...``):
each file in turn through the command's one-file function, one file's error (one line,
``palpation: error: ...``) not stopping the others, and ``--summary SUMMARY.csv``: one
row per file, its error in its row. The exit code is 0 when every file went through, 1
when one failed to run (or met an internal error), else 2 (bad input).

A single file without ``--summary`` is the one-file command exactly as before."""
from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys

from .errors import BadInput, RunFailed

#: the columns every summary has (units in the names); a command adds its own
COLUMNS = ["file", "result", "error", "status", "points_done", "points_usable", "background_n_per_mm",
           "noise_n_per_mm", "detections", "recall", "precision"]
#: the names of standard output: a summary (or a picture beside JSON) there would interleave
#: with what the command prints
STDOUT_NAMES = ("-", "/dev/stdout", "/dev/fd/1", "/proc/self/fd/1")


def summary_row(path, *, found=None, stored=None) -> dict:
    """The summary's facts of scan file ``path``: its status, points done and usable and,
    from ``found`` (a DetectionResult just made) or else the detections the file stores,
    the background and the sample noise the detector measured (N/mm), the number of
    detections and, for a simulated scan,
    recall and precision against its truth. ``stored``: whether ``found`` was stored."""
    import maps
    from maps import scanfile

    from .stored import scanned_region
    meta = maps.read_meta(path)
    s = maps.read_samples(path)
    row = {"status": scanfile.describe_status(path, meta), "points_done": int(s.done.sum()),
           "points_usable": int(s.usable.sum())}
    incs = None
    if found is not None:
        incs = list(found)
        row.update(background_n_per_mm=found.background_n_per_mm, noise_n_per_mm=found.noise_n_per_mm)
    elif meta["has_map"]:
        m = maps.load(path)
        if m.inclusions is not None:
            incs = list(m.inclusions)
            row["background_n_per_mm"] = m.background_n_per_mm
            row["noise_n_per_mm"] = scanfile.read_detection_noise(path)
    if incs is not None:
        row["detections"] = len(incs)
        if meta["sim"]:
            sc = maps.score(incs, meta["sim"]["inclusions"], region=scanned_region(path))
            row.update(recall=sc["recall"], precision=sc["precision"])
    if stored is not None:
        row["stored"] = bool(stored)
    return row


def with_file(out: dict, args) -> dict:
    """A command's JSON object, with ``"file"`` first when it is one of a batch's."""
    return {"file": str(args.scan), **out} if getattr(args, "batch", False) else out


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.6g}"
    return str(v)


def summary_text(rows: list[dict], columns: list[str]) -> str:
    """The summary CSV: a header of ``columns``, then one line per row (empty cells for
    what a row has not; NaN as ``nan``)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in columns])
    return buf.getvalue()


def check_summary(path, inputs, outputs=()) -> None:
    """BadInput, before any work, when the summary cannot be written at ``path``: a
    stream to standard output (it would interleave with the files' own output), one of
    the scan files or another output of the command, a path that cannot be written
    (``maps.outputs``), or an existing file that is not a summary (only an earlier
    summary, whose first line is its header, is replaced)."""
    from maps import outputs as policy
    if not str(path).strip():
        raise BadInput("--summary is empty: give the summary CSV's name, such as summary.csv")
    if str(path) in STDOUT_NAMES:
        raise BadInput(f"--summary {path}: the summary would interleave with each file's output on standard output; "
                       "give it a file name")
    try:
        policy.refuse_inputs(path, {f"the scan file {p}": p for p in inputs})
        kind = policy.kind(path)
        target = policy.target(path)
    except policy.OutputError as exc:
        raise BadInput(f"--summary {exc}") from None
    import os
    for o in outputs:
        if os.path.realpath(o) == str(target) or policy.same_file(o, target):
            raise BadInput(f"--summary {path}: is also the CSV written for a scan file ({o}); give the summary "
                           "another name")
    if kind == "file" and target.exists():
        with open(target, "rb") as fh:
            head = fh.readline(4096)
        if head.strip() and not head.startswith(b"file,result,"):
            raise BadInput(f"--summary {path}: exists and is not a palpation summary (its first line is not "
                           "'file,result,...'); not overwritten: give another name")


def write_summary(path, rows, columns) -> None:
    """Write the summary CSV whole (``maps.outputs.open_output``: atomic for a file)."""
    from maps import outputs as policy
    try:
        with policy.open_output(path) as fh:
            fh.write(summary_text(rows, columns).encode())
    except policy.OutputError as exc:
        raise BadInput(f"--summary {exc}") from None
    except OSError as exc:
        raise RunFailed(f"{path}: the summary could not be written ({exc.strerror or exc})") from None


def each_file(args, one, extra_columns=(), *, outputs=()) -> int:
    """Run ``one(args)`` for each of ``args.scan`` (a list of paths), ``args.scan`` set
    to that file (and ``args.batch`` True); return the exit code.

    ``one`` prints what the one-file command prints and returns its summary row (a dict,
    ``summary_row``). A single file without ``--summary`` is ``one`` as it always was (its
    errors raised as ever). Otherwise a file's BadInput, RunFailed or scan-file error is
    its one line on stderr (naming the file) and its row's ``error``, and the next file
    goes on; Ctrl+C or SIGTERM stops the batch, the rows so far (the rest "not run")
    written to the summary first. ``outputs``: what the command writes besides (the
    summary may not be one of them)."""
    from maps import ScanFileError

    paths = [str(p) for p in args.scan]
    summary = getattr(args, "summary", None)
    if len(paths) == 1 and summary is None:
        args.scan = paths[0]
        one(args)
        return 0
    columns = COLUMNS + list(extra_columns)
    if summary is not None:
        check_summary(summary, paths, outputs)
    debug = getattr(args, "debug", False)
    rows, code = [], 0
    for k, path in enumerate(paths):
        each = argparse.Namespace(**{**vars(args), "scan": path, "batch": True})
        if k and rows[-1]["result"] == "ok" and not getattr(args, "json", False):
            print()   # a blank line between two files' output
        try:
            try:
                rows.append({"file": path, "result": "ok", **one(each)})
                continue
            except ScanFileError as exc:
                raise BadInput(str(exc)) from None
        except (BadInput, RunFailed) as exc:
            if debug:
                raise
            msg, failed = str(exc), exc.exit_code
        except BrokenPipeError:
            raise
        except Exception as exc:   # a bug met in one file: said as the CLI says it, and the others go on
            if debug:
                raise
            msg, failed = f"internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)", 1
        except BaseException:      # Ctrl+C, SIGTERM: the files done so far are kept in the summary
            if summary is not None:
                rest = [{"file": p, "result": "not run", "error": "interrupted"} for p in paths[k:]]
                write_summary(summary, rows + rest, columns)
            raise
        if path not in msg:
            msg = f"{path}: {msg}"
        print(f"palpation: error: {msg}", file=sys.stderr)
        if getattr(args, "json", False):
            print(json.dumps({"file": path, "error": msg}))
        rows.append({"file": path, "result": "error", "error": msg})
        code = 1 if 1 in (code, failed) else 2
    if summary is not None:
        write_summary(summary, rows, columns)
    if not getattr(args, "json", False):
        bad = sum(r["result"] != "ok" for r in rows)
        where = "" if summary is None else f"; summary: {summary}"
        print(f"\n{len(rows)} files: {len(rows) - bad} done, {bad} failed{where}")
    return code

"""Tools that test the product's own files: single-byte flips in a scan file's HDF5
metadata, each read by the CLI (``info``, ``detect --json``, ``show``) in a worker
process that is restarted if a flip crashes it; the verdict on each (for the integrity
test and benchmark, and for anyone checking a build of HDF5)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

#: the small test job: 17 x 11 points over one 8 mm ball of a small strip; ``time_scale``
#: to be filled in (``SMALL_JOB.format(time_scale=0.0)``)
SMALL_JOB = """
[scan]
x_mm = [4.0, 20.0]
y_mm = [4.0, 14.0]

[sim]
seed = 7
time_scale = {time_scale}

[sim.phantom]
size_mm = [24.0, 18.0, 15.0]

[[sim.phantom.inclusions]]
center_mm = [12.0, 9.0]
diameter_mm = 8.0
depth_mm = 0.5
"""


WORKER = r"""
import contextlib, io, json, shutil, sys
from palpation.cli import main
src, work, offsets = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
data = open(src, "rb").read()
for off in offsets:
    b = bytearray(data)
    b[off] ^= 0xFF
    open(work, "wb").write(b)
    results = []
    for cmd in (["info", work], ["detect", "--json", work], ["show", "--kind", "heatmap", "-o", work + ".png", work]):
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(cmd)
            except SystemExit as exc:
                rc = exc.code
        results.append({"cmd": cmd[0], "rc": rc, "err": err.getvalue()})
    print(json.dumps({"offset": off, "results": results}), flush=True)
"""


def raw_extents(path) -> list[tuple[int, int]]:
    """(offset, size) of every dataset's raw data: contiguous storage and chunks."""
    import h5py
    extents = []

    def visit(name, obj):
        if not isinstance(obj, h5py.Dataset):
            return
        dsid = obj.id
        off = dsid.get_offset()
        if off is not None:
            extents.append((off, dsid.get_storage_size()))
        elif obj.chunks is not None:
            for i in range(dsid.get_num_chunks()):
                info = dsid.get_chunk_info(i)
                extents.append((info.byte_offset, info.size))
    with h5py.File(path, "r", locking=False) as f:
        f.visititems(visit)
    return extents


def metadata_offsets(path) -> np.ndarray:
    """Every byte offset of the file outside its datasets' raw data."""
    size = os.path.getsize(path)
    meta = np.ones(size, bool)
    for off, n in raw_extents(path):
        meta[off:off + n] = False
    return np.nonzero(meta)[0]


def sweep(path, offsets, batch: int = 40) -> list[dict]:
    """Flip each byte in turn and read the file with ``info``, ``detect --json`` and
    ``show``; a flip that kills the worker is recorded with rc "crash"."""
    offsets = [int(o) for o in offsets]
    out: list[dict] = []
    with tempfile.TemporaryDirectory() as d:
        src = Path(d) / "src.h5"
        shutil.copyfile(path, src)
        work = Path(d) / "flipped.h5"
        env = dict(os.environ, MPLBACKEND="Agg")
        i = 0
        while i < len(offsets):
            chunk = offsets[i:i + batch]
            p = subprocess.run([sys.executable, "-c", WORKER, str(src), str(work), json.dumps(chunk)],
                               capture_output=True, text=True, env=env, timeout=600)
            done = [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")]
            out += done
            i += len(done)
            if len(done) < len(chunk):     # the worker died on the next offset
                out.append({"offset": chunk[len(done)], "results": [{"cmd": "?", "rc": "crash",
                                                                      "err": f"exit {p.returncode}"}]})
                i += 1
    return out


def verdict(record: dict, path_text: str) -> str:
    """"ok" (read as if undamaged), "caught" (one-line error naming the file, exit 2),
    "warned" (read, with a warning line) or "bad" (a crash, an internal error, a
    traceback or an exit code that is neither)."""
    kinds = set()
    for r in record["results"]:
        err = r["err"].strip().splitlines()
        if r["rc"] == "crash" or "Traceback" in r["err"] or "internal error" in r["err"]:
            return "bad"
        if r["rc"] == 2:
            if len(err) != 1 or not err[0].startswith("palpation: error: ") or path_text not in err[0]:
                return "bad"
            kinds.add("caught")
        elif r["rc"] == 0:
            kinds.add("warned" if any(line.startswith("palpation: warning: ") for line in err) else "ok")
        else:
            return "bad"
    return "caught" if "caught" in kinds else ("warned" if "warned" in kinds else "ok")

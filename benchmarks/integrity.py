"""Data safety figures: how the scan file's checksums and validation meet single-byte
flips in its HDF5 metadata, and what ownership and checksums cost per point.

Flips: a small simulated scan (with map and detections); N seeded single-byte flips of
the bytes outside its datasets' raw data; each flipped file read by `palpation info`,
`detect --json` and `show` in a worker process (restarted if a flip crashed it).
Recording: the journal recorder (one pwrite + fdatasync of a CRC'd row per point) beside
a plain h5py resize + flush + fsync per point, both durable, on the same disk.

Targets: no crash and no internal error on any flip; the per-point cost of the journal
row's CRC and the run's lock well under 1 ms; the journal no slower than the plain
h5py appends (it is kept for crash consistency: the HDF5 structure never changes while
a scan runs).
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from ._common import best_time, report



def main(quick: bool = False) -> bool:
    from maps import scanfile
    from palpation.testing import SMALL_JOB, metadata_offsets, sweep, verdict

    n_flips = 60 if quick else 300
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        cfg = d / "job.toml"   # the small test job, 9 x 8 points over its ball
        cfg.write_text(SMALL_JOB.format(time_scale=0.0).replace("x_mm = [4.0, 20.0]", "x_mm = [8.0, 16.0]")
                       .replace("y_mm = [4.0, 14.0]", "y_mm = [5.0, 12.0]"))
        out = d / "f.h5"
        subprocess.run([sys.executable, "-m", "palpation", "scan", str(cfg), "-o", str(out), "--no-plot"],
                       check=True, capture_output=True)
        offsets = metadata_offsets(out)
        pick = np.sort(np.random.default_rng(7).choice(offsets, n_flips, replace=False))
        t0 = time.perf_counter()
        records = sweep(out, pick)
        t_sweep = time.perf_counter() - t0
        verdicts = Counter(verdict(r, "flipped.h5") for r in records)
        # per-point costs: the CRC of one journal row; the lock, once per run
        dtype = scanfile.journal_dtype(5)
        vals = {n: 0.5 for n in scanfile.WRITTEN}
        vals.update(tau_free=np.ones(3), tau_contact=np.ones(3), force=np.ones(3), moment=np.ones(3), depths=np.ones(5),
                    forces=np.ones(5), flags=1)
        t_crc = best_time(lambda: scanfile.journal_row(1.0, 2.0, vals, dtype), repeat=5, number=2000)
        t_lock = best_time(lambda: scanfile.WriterLock(out, "bench").__enter__().__exit__(None, None, None), repeat=5,
                           number=50)
        t_plain = best_time(lambda: np.zeros(1, dtype), repeat=5, number=2000)
        size = os.path.getsize(out)
        t_journal, t_h5 = _recording(d)
    print(f"integrity: {len(records)} single-byte flips of {len(offsets)} metadata bytes in a "
          f"{size}-byte scan file, each read by info, detect and show ({t_sweep:.0f} s)")
    print(f"  read as if undamaged {verdicts['ok']}, read with a warning {verdicts['warned']}, "
          f"refused with a one-line error naming the file (exit 2) {verdicts['caught']}, "
          f"crash or internal error {verdicts['bad']}")
    ok = report("flips that crash or raise internal errors", f"{verdicts['bad']} of {len(records)}", "0", 1.0, "0",
                verdicts["bad"] == 0)
    ok &= report("journal row with its CRC, per point", f"{t_crc * 1e6:.1f} us", f"{t_plain * 1e6:.1f} us bare row",
                 t_crc / t_plain, "<< 1 ms", t_crc < 1e-4)
    ok &= report("the writer lock, once per run", f"{t_lock * 1e6:.0f} us", "-", 1.0, "<< 1 ms", t_lock < 1e-3)
    ok &= report("durable recording, per point", f"{t_journal * 1e3:.3f} ms journal", f"{t_h5 * 1e3:.3f} ms h5py",
                 t_h5 / t_journal, "<= h5py appends", t_journal <= t_h5)
    return ok


def _recording(d: Path, n: int = 2000) -> tuple[float, float]:
    """Seconds per point: the journal Recorder, and the plain h5py append loop."""
    from maps import scanfile

    from .scan import h5py_append_loop
    path = d / "rec.h5"
    xy = np.column_stack([np.arange(n, dtype=float), np.zeros(n)])
    scanfile.create(path, xy, config_text="", program="bench", version="0", depth_steps=5)
    vals = dict(time=1.0, tau_free=np.ones(3), tau_contact=np.ones(3), force=np.ones(3), moment=np.ones(3), normal_force=0.1,
                stiffness=0.2, flags=0, surface_z=10.0, depths=np.ones(5), forces=np.ones(5), fit_rms=0.001)
    rec = scanfile.Recorder(path)
    t0 = time.perf_counter()
    for i in range(n):
        rec.record(i, **vals)
    rec.close()
    t_journal = (time.perf_counter() - t0) / n
    return t_journal, h5py_append_loop(d / "h5.h5", n)


if __name__ == "__main__":
    sys.exit(0 if main("--quick" in sys.argv) else 1)

"""The map memory guard against the real peak.

``palpation map`` refuses a map whose build would take more than half the free memory,
by the estimate ``maps.stiffness.map_memory(pixels, layers)``. Here the estimate meets
the peak it guards: two simulated scans (the small test job, stiffness only; and a
Hertzian viscoelastic strip with holds, whose map carries the modulus and the three
relaxation layers too) are mapped at fine spacings by ``palpation map`` in a process of
its own, and its peak resident memory (``ru_maxrss``) less that of the same command at
the coarse default spacing (the interpreter, the libraries, the file: what every map
takes whatever its size) is the build's own peak.

Target: the estimate is never below the measured peak (a guard that under-counts lets a
map exhaust the machine), and at most twice it (one that over-counts refuses maps that
fit). The baseline is the guard before this measurement: 32 bytes a pixel, layers
uncounted.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

from ._common import report

#: the spacings mapped, mm: maps of about 2 and 8 million pixels over each scan's field
SPACINGS = {"stiffness only": (0.01, 0.005), "modulus and holds": (0.005, 0.0025)}
OLD_BYTES_PER_PIXEL = 32


def _peak_mb(args) -> float:
    """Peak resident memory (MiB) of ``palpation ARGS`` run in a process of its own."""
    code = ("import resource, subprocess, sys\n"
            f"r = subprocess.run([sys.executable, '-m', 'palpation', *{list(map(str, args))!r}], capture_output=True)\n"
            "assert r.returncode == 0, r.stderr.decode()[-400:]\n"
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)")
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)


def _scans(d: Path) -> dict:
    from palpation import config
    from palpation.run import run_scan
    from palpation.testing import SMALL_JOB

    plain = d / "job.toml"
    plain.write_text(SMALL_JOB.format(time_scale=0.0))
    subprocess.run([sys.executable, "-m", "palpation", "scan", str(plain), "-o", str(d / "plain.h5"), "--no-plot"],
                   check=True, capture_output=True)
    visco = config.defaults().updated(
        sim={"seed": 3, "time_scale": 0.0}, inclusions=[],
        sim_phantom={"size_mm": [15.0, 12.0, 15.0], "contact": "hertz", "youngs_modulus_mpa": 0.05,
                     "probe_radius_mm": 2.0, "relaxation_time_s": 1.0, "relaxed_ratio": 0.5},
        probe={"tip_radius_mm": 2.0, "depth_mm": 1.0, "contact_force_n": 0.005, "approach_margin_mm": 0.4,
               "hold_s": 2.0},
        scan={"x_mm": [3.0, 12.0], "y_mm": [3.0, 9.0]})
    with open("/dev/null", "w") as quiet:
        run_scan(visco, d / "visco.h5", force=True, save_picture=False, progress_stream=quiet)
    return {"stiffness only": d / "plain.h5", "modulus and holds": d / "visco.h5"}


def main(quick: bool = False) -> bool:
    import maps
    from maps.stiffness import map_memory, sample_layers

    ok = True
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for what, src in _scans(d).items():
            s = maps.read_samples(src)
            layers = sample_layers(s.modulus[s.usable], s.relax_time[s.usable])
            work = d / "work.h5"
            work.write_bytes(src.read_bytes())
            base = _peak_mb(["map", work])
            for sp in SPACINGS[what][:1] if quick else SPACINGS[what]:
                work.write_bytes(src.read_bytes())
                peak = _peak_mb(["map", work, "--spacing-mm", sp]) - base
                ny, nx = maps.load(work).stiffness.shape
                est = map_memory(nx * ny, layers) / 2**20
                old = OLD_BYTES_PER_PIXEL * nx * ny / 2**20
                rows.append(dict(what=what, spacing_mm=sp, pixels=nx * ny, layers=layers, peak_mib=round(peak, 1),
                                 estimate_mib=round(est, 1), old_estimate_mib=round(old, 1)))
                print(f"memory: {what}, {nx} x {ny} map at {sp:g} mm ({layers} further layers): build peak "
                      f"{peak:.0f} MiB ({peak * 2**20 / (nx * ny):.0f} bytes a pixel)")
                ok &= report(f"guard estimate, {what}, {sp:g} mm", f"{est:.0f} MiB", f"{old:.0f} MiB old guard",
                             est / peak, "peak to 2x peak", peak <= est <= 2 * peak)
    print("  " + json.dumps(rows))
    return ok


if __name__ == "__main__":
    sys.exit(0 if main("--quick" in sys.argv) else 1)

"""A whole scan on the GRBL 1.1 firmware itself (its PC build), not on a fake.

    python -m benchmarks.firmware [--grbl-sim PATH] [--runs N] [--override PCT ...]
                                  [--beside-tests] [--x-mm A,B] [--y-mm A,B]

The firmware (``stage.grblsim.GrblSim``, the build's path from ``--grbl-sim`` or
``$PALPATION_GRBL_SIM``) drives a simulated sample: an LC3 fake whose readings are the
simulated robot's at the position the firmware's step log says the axes are. The scan
is the product's own ``palpation scan`` in a subprocess, with every default; only the
region is chosen: 23 x 15 points over the paper's 6.34 mm ball (345 points, x 1-23 mm,
y 3-17 mm), a strip that takes minutes rather than the demo's hour on this firmware
build (whose clock runs at a fraction of real time).

Per run it prints the points finished, the duration beside the dry run's prediction
(the baseline: the motion model's time for the same plan), the firmware's own clock
rate over the run, the largest contact force the sample felt on the firmware's true
path against ``[probe] max_force_n``, and the serial traffic. ``--override 50 150``
sets the feed override with GRBL's real-time commands once the scan moves, as a
person at the machine would; ``--beside-tests`` runs the test suite alongside.

The harness (the firmware program and the LC3 fake that stand for the bench's
controller and load cells) runs at a higher priority than the host's processes, the
scan and the test suite, where the system allows (``--harness-nice``, default -5): the
devices are hardware of their own and answer whatever the host is doing, while a fake
starved of the CPU by the suite would fail the scan for the harness's sake.

Targets: every point finished in one run, and the force limit never exceeded on the
true path.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from palpation.jobs import hms

from ._common import report

REGION = ((1.0, 23.0), (3.0, 17.0))


def _host_priority():
    """In a child process: the host's normal priority (nice 0), whatever the harness's."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
    except (OSError, AttributeError):
        pass


def _raise_harness_priority(nice: int) -> str:
    """This process (and the firmware it starts) at ``nice``: what it got, as a phrase."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except (OSError, AttributeError) as exc:
        return f"harness at the host's priority (nice {nice} not permitted: {exc})"
    return f"harness at nice {os.getpriority(os.PRIO_PROCESS, 0)}, the scan and the suite at 0"


def one_run(exe: Path, work: Path, *, override: int = 100, region=REGION, label: str = "", cpu: int | None = -1,
            log_dir: Path | None = None) -> dict:
    """One scan on the firmware: returns its figures."""
    from palpation import config
    from palpation.pricing import price
    from stage.grblsim import GrblSim, sample_under

    import maps

    sim = GrblSim(exe, record=True, cpu=cpu)
    port = sim.start()
    lc3, rig = sample_under(sim)
    lport = lc3.serve_pty()
    try:
        cfg_path = work / f"firmware{label}.toml"
        (x0, x1), (y0, y1) = region
        cfg_path.write_text(f'[scan]\nx_mm = [{x0}, {x1}]\ny_mm = [{y0}, {y1}]\n\n[stage]\ndriver = "grbl"\n'
                            f'port = "{port}"\n\n[loadcells]\ndriver = "lc3"\nport = "{lport}"\n')
        cfg = config.load(cfg_path)
        predicted = price(cfg).duration_s
        out = work / f"firmware{label}.h5"
        setter = None
        if override != 100:
            def set_override():   # once the scan moves: the driver's connect resets the controller
                while sim.log_lines < 50 and sim.proc.poll() is None:
                    time.sleep(0.05)
                sim.feed_override(override)
            setter = threading.Thread(target=set_override, daemon=True)
            setter.start()
        t0, c0, started = time.monotonic(), sim.sim_time, time.strftime("%H:%M:%S")
        argv = [sys.executable, "-m", "palpation", "scan", str(cfg_path), "-o", str(out), "--no-plot"]
        if log_dir is not None:   # every device exchange, timestamped, in a file of its own
            argv.append("--debug")
        r = subprocess.run(argv, capture_output=True, text=True, preexec_fn=_host_priority)
        if log_dir is not None:
            log_dir.mkdir(parents=True, exist_ok=True)
            (log_dir / f"firmware{label}.log").write_text(r.stderr)
        wall = time.monotonic() - t0
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        clock = (sim.sim_time - c0) / wall if wall > 0 else float("nan")
        traffic = dict(re.findall(r"^  (stage|load cells): serial traffic (.*)$", r.stdout, re.M))
        s = maps.read_samples(out) if out.exists() else None
        path = sim.trajectory()
        f_max = float(rig.contact_force(path).max()) if len(path) else 0.0
        return {"rc": r.returncode, "done": int(s.done.sum()) if s is not None else 0,
                "usable": int(s.usable.sum()) if s is not None else 0,
                "points": int(round(x1 - x0 + 1)) * int(round(y1 - y0 + 1)),
                "wall_s": wall, "predicted_s": predicted, "clock": clock, "max_force_n": f_max,
                "limit_n": cfg.probe.max_force_n, "traffic": traffic, "error": r.stderr.strip().splitlines()[-1:],
                "override": override, "started": started, "load": load}
    finally:
        lc3.close()
        sim.close()


def _suite_beside(stop: threading.Event):
    """The test suite, run again and again until ``stop``: the load of a developer's machine."""
    root = Path(__file__).resolve().parent.parent
    while not stop.is_set():
        p = subprocess.Popen([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "tests"],
                             cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             preexec_fn=_host_priority)
        while p.poll() is None:
            if stop.wait(1.0):
                p.kill()
                p.wait()
                return


def main(quick: bool = False, argv=None) -> bool:
    from stage.grblsim import ENV, find_build

    ap = argparse.ArgumentParser(prog="python -m benchmarks.firmware", description=__doc__.split("\n\n")[0])
    ap.add_argument("--grbl-sim", help=f"path of grbl_sim.exe (default ${ENV})")
    ap.add_argument("--runs", type=int, default=1 if quick else 3, help="runs per condition (default 3)")
    ap.add_argument("--override", type=int, nargs="*", default=[100], help="feed overrides, %% (default 100)")
    ap.add_argument("--beside-tests", action="store_true", help="run the test suite alongside")
    ap.add_argument("--cpu", type=int, default=-1, help="the core the firmware runs on (default the last)")
    ap.add_argument("--log", type=Path, help="run the scans with --debug and keep each one's log in this folder")
    ap.add_argument("--harness-nice", type=int, default=-5,
                    help="the firmware's and the LC3 fake's nice value (default -5; the scan and suite run at 0)")
    args = ap.parse_args([] if argv is None else argv)
    print("firmware: a 345-point scan on the GRBL 1.1 firmware's PC build")
    try:
        exe = find_build(args.grbl_sim)
    except ValueError as exc:
        print(f"  {exc}")
        return False
    if exe is None:
        print(f"  skipped: no firmware build given (--grbl-sim PATH or ${ENV}); build grbl-sim from gnea/grbl and "
              "grbl/grbl-sim (see stage/grblsim.py)")
        return True
    host_nice = os.getpriority(os.PRIO_PROCESS, 0) if hasattr(os, "getpriority") else 0
    print(f"  {_raise_harness_priority(args.harness_nice)}")
    ok = True
    stop = threading.Event()
    loader = None
    if args.beside_tests:
        loader = threading.Thread(target=_suite_beside, args=(stop,), daemon=True)
        loader.start()
    try:
        with tempfile.TemporaryDirectory(prefix="bench-firmware-") as tmp:
            for ov in args.override:
                for k in range(args.runs):
                    f = one_run(exe, Path(tmp), override=ov, label=f"-{ov}-{k}", cpu=args.cpu, log_dir=args.log)
                    cond = f"{'beside the test suite' if args.beside_tests else 'no load added'}, override {ov} %"
                    print(f"  run {k + 1} ({cond}): {f['done']}/{f['points']} points ({f['usable']} usable), "
                          f"started {f['started']}, "
                          f"exit {f['rc']}, {hms(f['wall_s'])} against {hms(f['predicted_s'])} predicted; "
                          f"firmware clock {f['clock']:.2f} of real time; load average {f['load']:.1f} at the end")
                    if f["rc"]:
                        print(f"    error: {' '.join(f['error'])}")
                    for dev, t in f["traffic"].items():
                        print(f"    {dev}: {t}")
                    ok &= report(f"run {k + 1} points finished", f"{f['done']}/{f['points']}", f"{f['points']} planned",
                                 f["done"] / f["points"], "all, in one run", f["rc"] == 0 and f["done"] == f["points"])
                    ok &= report(f"run {k + 1} duration", hms(f["wall_s"]), hms(f["predicted_s"]) + " dry run",
                                 f["wall_s"] / f["predicted_s"], "(figure)", True)
                    ok &= report(f"run {k + 1} largest true contact force", f"{f['max_force_n']:.2f} N",
                                 f"limit {f['limit_n']:g} N", f["max_force_n"] / f["limit_n"], "<= limit",
                                 f["max_force_n"] <= f["limit_n"])
    finally:
        stop.set()
        if loader is not None:
            loader.join(timeout=10)
        try:   # back to the host's priority: the benchmarks after this one run as the user's
            os.setpriority(os.PRIO_PROCESS, 0, host_nice)
        except (OSError, AttributeError):
            pass
    return ok


if __name__ == "__main__":
    sys.exit(0 if main(argv=sys.argv[1:]) else 1)

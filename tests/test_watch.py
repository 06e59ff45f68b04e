"""palpation watch: the live view of a running scan only reads the file, follows it as
points land, and stops by itself when the scan ends; a finished scan is drawn once."""
import re

import numpy as np

import maps
from tests.helpers import cli, go_on, one_line_error, popen, small_config, stopped, stopped_or_ended


def test_watch_follows_a_running_scan_and_stops_when_it_ends(tmp_path, monkeypatch):
    from palpation import watch
    out = tmp_path / "s.h5"
    # the scan in a process of its own, stopped at 10, 60 and 120 rows (tests/paused.py);
    # the watch's wait between refreshes lets it go on to its next stop, or its end: each
    # refresh sees a known number of points, however loaded the machine
    scan = popen("scan", small_config(tmp_path), "-o", out, pause="rows=10,60,120")
    stopped(scan)

    def until_the_next_stop(interval_s):
        go_on(scan)
        stopped_or_ended(scan)
    real = watch.watch
    monkeypatch.setattr(watch, "watch", lambda *a, **kw: real(*a, **kw, sleep=until_the_next_stop))
    view = tmp_path / "live.png"
    r = cli("watch", out, "-o", view, "--interval", "0.3", timeout=120)
    scan_out, scan_err = scan.communicate(timeout=120)
    assert scan.returncode == 0, scan_err   # the writer was never held up
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if re.match(r"\d+/\d+ points", ln)]
    counts = [int(ln.split("/")[0]) for ln in lines]
    assert counts == [10, 60, 120, 187], r.stdout
    assert re.search(r"\d+\.\d\d pt/s, ETA \d:\d\d:\d\d, running", lines[0]), lines[0]
    assert lines[-1].startswith("187/187 points (100 %)") and "complete" in lines[-1], r.stdout
    assert view.read_bytes()[:4] == b"\x89PNG" and "drawn once" not in r.stdout.splitlines()[0]
    assert maps.read_meta(out)["status"] == "complete"
    assert int(maps.read_samples(out).done.sum()) == 187


def test_watch_draws_a_finished_scan_once(tmp_path, small_scan):
    out = tmp_path / "s.h5"
    small_scan(out)
    r = cli("watch", out, "--interval", "60", timeout=60)   # would wait a minute if it did not stop
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[-1] == f"{out}: not running: complete; drawn once -> {tmp_path / 's_watch.png'}"
    assert (tmp_path / "s_watch.png").read_bytes()[:4] == b"\x89PNG"


def test_the_live_view_shows_the_points_so_far_and_the_last_one(tmp_path):
    from maps.plots import plot_progress
    x = np.tile(np.arange(10.0), 5)
    y = np.repeat(np.arange(5.0), 10)
    done = np.arange(50) < 23
    k = np.where(done, 0.2, np.nan)
    k[5] = np.nan   # finished, flagged: no stiffness
    fig = plot_progress(x, y, done, k, order=np.arange(23), region=(0, 9, 0, 4), status="23/50 points")
    ax = fig.axes[0]
    assert ax.get_title().endswith("\n23/50 points")
    last = [ln for ln in ax.lines if ln.get_marker() == "o"]
    assert tuple(last[0].get_xydata()[0]) == (2.0, 2.0)   # point 22
    sizes = [len(c.get_offsets()) for c in ax.collections]
    assert sorted(sizes) == [1, 22, 27]   # measured, not yet probed, no stiffness
    assert ax.get_xlim()[0] < 0 and ax.get_xlim()[1] > 9


def test_watch_errors_are_one_line(tmp_path):
    assert "--interval must be 0.1 to 3600 seconds, got 0" in one_line_error(
        cli("watch", tmp_path / "x.h5", "--interval", "0"))
    assert "no such file" in one_line_error(cli("watch", tmp_path / "x.h5", "-o", tmp_path / "v.png"))
    (tmp_path / "t.h5").write_text("not hdf5")
    assert "not an HDF5 file" in one_line_error(cli("watch", tmp_path / "t.h5"))
    assert not (tmp_path / "v.png").exists() and not (tmp_path / "t_watch.png").exists()


def test_the_window_path_draws_into_one_figure(tmp_path, small_scan):
    """With a display, watch draws into one pyplot figure; here pyplot's Agg stands in for
    the GUI (in a subprocess: pyplot is global state)."""
    import subprocess
    import sys
    out = tmp_path / "s.h5"
    small_scan(out)
    code = f"""
import io, warnings, matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
from palpation import watch
stream = io.StringIO()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")   # Agg 'cannot be shown'
    snap = watch.watch({str(out)!r}, out=None, window=True, stream=stream)
assert not snap.running and snap.n_done == 187
(num,) = plt.get_fignums()
ax = plt.figure(num).axes[0]
assert ax.get_xlabel() == "stage X (mm)" and "187/187 points" in ax.get_title()
print(stream.getvalue().strip())
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "187/187 points (100 %), complete"

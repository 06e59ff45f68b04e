"""Data safety: one writer per file (raced for real), nothing destroyed at the path, every
failure a clean stop (SIGTERM in the map, a full disk), corruption detected, work bounded
before anything is allocated, and the small things (BOM, quoting, -0, absurd values)."""
import os
import resource
import signal
import stat
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

import maps
from maps import scanfile
from tests.helpers import cli, go_on, one_line_error, popen, small_config, stopped, stopped_or_ended

N_SMALL = 17 * 11


def measured(path):
    try:
        with h5py.File(path, "r", locking=False) as f:
            return int((f["entry/samples/journal"]["flags"][...] & 1).sum())
    except (OSError, KeyError):
        return 0


def paused_at(cfg, out, rows):
    """``palpation scan CFG -o OUT --no-plot`` in a process of its own, stopped (SIGSTOP)
    with exactly ``rows`` rows written (one count or "N,M": stopped at each in turn, go_on
    between): what is in its file stays as it is while the test looks, however loaded
    the machine (tests/paused.py)."""
    p = popen("scan", cfg, "-o", out, "--no-plot", pause=f"rows={rows}")
    stopped(p)
    return p


def stop_scan(p):
    """Ctrl+C to a paused scan, and its end."""
    p.send_signal(signal.SIGINT)
    go_on(p)
    p.communicate(timeout=60)


def wait_for(cond, timeout=60):
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout
        time.sleep(0.02)


def test_two_scans_of_one_file_race_and_one_wins(tmp_path):
    cfg = small_config(tmp_path)
    out = tmp_path / "same.h5"
    # both race for the file for real; whichever wins stops itself at its first row with the
    # lock held, so the other meets it however the machine schedules the two: the loser
    # ends at once, the winner only goes on once the loser has ended
    procs = [popen("scan", cfg, "-o", out, "--no-plot", pause="rows=1") for _ in range(2)]
    paused = [stopped_or_ended(p) for p in procs]
    assert sorted(paused) == [False, True], "both scans took the file" if all(paused) else "neither took it"
    for p, waiting in zip(procs, paused):
        if waiting:
            go_on(p)
    results = [p.communicate(timeout=300) + (p.returncode,) for p in procs]
    codes = sorted(r[2] for r in results)
    assert codes == [0, 2], results
    loser = next(r for r in results if r[2] == 2)
    assert "is being written by pid" in loser[1] and "already exists" not in loser[1]
    ref = tmp_path / "ref.h5"
    assert cli("scan", small_config(tmp_path, name="ref.toml"), "-o", ref, "--no-plot").returncode == 0
    got, want = maps.read_samples(out), maps.read_samples(ref)
    assert got.done.all() and maps.read_meta(out)["status"] == "complete"
    np.testing.assert_array_equal(got.stiffness, want.stiffness)
    assert not list(tmp_path.glob("same.h5.*"))        # no lock file, no temporary file left


def test_force_map_and_a_second_resume_are_refused_while_a_scan_writes(tmp_path):
    cfg = small_config(tmp_path)
    out = tmp_path / "busy.h5"
    p = paused_at(cfg, out, "9,120")   # 9: detect's least number of samples; 120: seven rows and one point
    try:
        assert measured(out) == 9   # under two rows: no field to detect in yet
        for args in (("scan", cfg, "-o", out, "--force"), ("scan", cfg, "-o", out, "--resume"), ("map", out)):
            line = one_line_error(cli(*args))
            assert f"is being written by pid {p.pid}" in line, args
        r = cli("detect", out)   # a reader: it says what it cannot tell, and stores nothing
        assert r.returncode == 2 and "too small to tell" in r.stderr
        assert "running (pid" in cli("info", out).stdout
        go_on(p)
        stopped(p)
        assert measured(out) == 17 * 7 + 1
        r = cli("detect", out, "--store")   # printed; asked to store, it says why it could not
        assert r.returncode == 1 and "not stored: a scan is writing it; store once it has finished" in r.stderr
    finally:
        stop_scan(p)
    # the scan that was refused nothing: it resumes to the end
    assert cli("scan", cfg, "-o", out, "--resume", "--no-plot").returncode == 0
    assert maps.read_samples(out).done.all()


def test_a_dead_writers_file_is_resumed_without_force(tmp_path):
    cfg = small_config(tmp_path)
    out = tmp_path / "dead.h5"
    p = paused_at(cfg, out, 5)
    p.kill()
    p.communicate()
    # the pid the file records now belongs to a live process (ours): still not a writer
    with h5py.File(out, "r+") as f:
        f["entry"].attrs["pid"] = os.getpid()
    assert "interrupted (writer gone" in cli("info", out).stdout
    r = cli("scan", cfg, "-o", out, "--resume", "--no-plot")
    assert r.returncode == 0, r.stderr
    assert maps.read_meta(out)["status"] == "complete"


def test_a_file_renamed_under_a_scan_stops_it_and_keeps_every_point_there(tmp_path):
    cfg = small_config(tmp_path)
    out, moved = tmp_path / "mv.h5", tmp_path / "moved.h5"
    p = paused_at(cfg, out, 5)
    os.rename(out, moved)
    go_on(p)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 1, err
    line = err.strip().splitlines()[-1]
    assert f"was moved away during the scan (to {moved})" in line
    n = measured(moved)
    assert f"{n} of {N_SMALL} points kept in {moved}; resume with: palpation scan {cfg} -o {moved} --resume" in line
    assert not out.exists() and not list(tmp_path.glob("*.tmp"))
    r = cli("scan", cfg, "-o", moved, "--resume", "--no-plot")
    assert r.returncode == 0, r.stderr
    assert f"{N_SMALL} points ({N_SMALL - n} this run)" in r.stdout


def test_a_file_deleted_under_a_scan_is_restored_with_its_points(tmp_path):
    cfg = small_config(tmp_path)
    out = tmp_path / "d.h5"
    p = paused_at(cfg, out, 5)
    out.unlink()
    go_on(p)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 1, err
    line = err.strip().splitlines()[-1]
    n = measured(out)
    assert n >= 5 and f"was deleted during the scan; its {n} finished points are restored to {out}" in line
    assert maps.read_meta(out)["status"].startswith("interrupted: ")
    assert cli("scan", cfg, "-o", out, "--resume", "--no-plot").returncode == 0
    assert maps.read_samples(out).done.all()


def test_a_hard_link_to_a_file_being_scanned_is_refused(tmp_path):
    cfg = small_config(tmp_path)
    out, link = tmp_path / "a.h5", tmp_path / "b.h5"
    p = paused_at(cfg, out, 5)
    try:
        os.link(out, link)
        for args in (("map", link), ("scan", cfg, "-o", link, "--resume")):
            line = one_line_error(cli(*args))
            assert "is being written by another process under another name" in line, args
        assert "running (another process, under another name" in cli("info", link).stdout
        assert os.stat(link).st_ino == os.stat(out).st_ino
    finally:
        stop_scan(p)


#: a looker in a process of its own: for each "look" line it reads, one ``scanfile.writer``
#: look, stopped after every C call the look makes (sys.setprofile: every system call is
#: one), saying "stop" and going on at "go"; then "result <repr>"
LOOKER = r"""
import sys
from maps import scanfile
path = sys.argv[1]

def stop(frame, event, arg):
    if event in ("c_return", "c_exception"):
        sys.stdout.write("stop\n")
        sys.stdout.flush()
        assert sys.stdin.readline() == "go\n"

print("ready", flush=True)
for line in sys.stdin:
    sys.setprofile(stop)
    try:
        got = scanfile.writer(path)
    finally:
        sys.setprofile(None)
    print("result", repr(got), flush=True)
"""


def test_looking_at_a_file_never_takes_its_lock(tmp_path, small_scan):
    """`info` asks the kernel who holds the lock (F_GETLK), read-only: a writer
    starting meanwhile is never refused, and a read-only view sees a live writer.

    By construction, not by timing: a look in another process is stopped after each C
    call it makes (each system call: every moment at which it could hold a lock), and at
    each stop this process takes the writer's lock and lets it go, as a scan starting
    right then would. A look that held a lock at any of those moments refuses that take
    (FileBusy: the failure)."""
    out = tmp_path / "a.h5"
    small_scan(out)
    looker = subprocess.Popen([sys.executable, "-c", LOOKER, str(out)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)

    def look(probe):
        """One look; ``probe`` at each of its stops. (the look's result, the stops)"""
        looker.stdin.write("look\n")
        looker.stdin.flush()
        stops = 0
        while (line := looker.stdout.readline()) == "stop\n":
            stops += 1
            probe()
            looker.stdin.write("go\n")
            looker.stdin.flush()
        assert line.startswith("result "), line
        return line[len("result "):].strip(), stops

    def take():
        with scanfile.WriterLock(out, "test"):   # FileBusy here is the failure
            pass
    try:
        assert looker.stdout.readline() == "ready\n"
        for _ in range(2):
            got, stops = look(take)              # nobody writes: every stop, a writer starts
            assert got == "None" and stops >= 4, (got, stops)   # the lock file's and the file's own look
        with scanfile.WriterLock(out, "test"):
            got, _ = look(lambda: None)           # a writer holds it: the look sees it
            assert f"pid {os.getpid()}" in got and "(test, since" in got, got
        take()                                    # and it left nothing held behind
    finally:
        looker.kill()
        looker.wait(timeout=60)
    with scanfile.WriterLock(out, "test"):
        code = ("import os; from maps import scanfile; "
                f"fd = os.open({str(out)!r} + '.lock', os.O_RDONLY); print(scanfile.writer({str(out)!r}))")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert f"pid {os.getpid()}" in r.stdout and "(test, since" in r.stdout, r.stderr



def test_a_look_only_asks_the_kernel(tmp_path, monkeypatch, small_scan):
    """What `writer` does to the locks, call by call: it asks (F_GETLK, F_OFD_GETLK), on
    descriptors opened read-only, and takes nothing, whether a writer is there or not."""
    import fcntl
    out = tmp_path / "a.h5"
    small_scan(out)
    asks = {fcntl.F_GETLK, getattr(fcntl, "F_OFD_GETLK", fcntl.F_GETLK)}
    calls = []
    real_fcntl, real_open = fcntl.fcntl, os.open

    def watched_fcntl(fd, cmd, *a):
        calls.append(("fcntl", cmd))
        return real_fcntl(fd, cmd, *a)

    def watched_open(path, flags, *a, **kw):
        calls.append(("open", str(path), flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT)))
        return real_open(path, flags, *a, **kw)

    for held in (False, True):
        lock = scanfile.WriterLock(out, "test")
        if held:
            lock.__enter__()
        try:
            calls.clear()
            monkeypatch.setattr(fcntl, "fcntl", watched_fcntl)
            monkeypatch.setattr(fcntl, "lockf", lambda *a: calls.append(("lockf",) + a))
            monkeypatch.setattr(fcntl, "flock", lambda *a: calls.append(("flock",) + a))
            monkeypatch.setattr(os, "open", watched_open)
            scanfile.writer(out)
            monkeypatch.undo()
        finally:
            monkeypatch.undo()
            if held:
                lock.__exit__(None, None, None)
        assert calls and all(c[0] in ("fcntl", "open") for c in calls), calls
        assert all(c[1] in asks for c in calls if c[0] == "fcntl"), calls
        assert all(c[2] == 0 for c in calls if c[0] == "open"), calls   # read-only, never created

def test_files_beside_the_scan_file_that_are_not_ours_are_left_alone(tmp_path, small_scan):
    out = tmp_path / "scan.h5"
    small_scan(out)
    notes, backup = tmp_path / "scan.h5.notes.tmp", tmp_path / "scan.h5.backup.tmp"
    notes.write_text("notes")
    backup.write_bytes(out.read_bytes())
    dead = tmp_path / "scan.h5.palpation-999999999-abc.tmp"      # a dead writer's: ours to clean
    dead.write_text("")
    assert cli("map", out).returncode == 0
    assert notes.read_text() == "notes" and backup.exists() and not dead.exists()
    mine = tmp_path / "scan.h5.lock"
    mine.write_text("my own notes about the lock\n")
    line = one_line_error(cli("map", out))
    assert "scan.h5.lock: exists and is not a palpation lock file; move it away" in line
    assert mine.read_text() == "my own notes about the lock\n"


def test_a_resume_hint_for_a_name_like_an_option_can_be_pasted(tmp_path):
    faulty = small_config(tmp_path, extra="[sim.faults]\nalarm_after_moves = 40\n", name="f.toml")
    r = cli("scan", faulty, "-o=-dash.h5", "--no-plot", cwd=tmp_path)
    assert r.returncode == 1
    assert r.stderr.strip().endswith(f"resume with: palpation scan {faulty} -o ./-dash.h5 --resume")


def test_output_paths_that_would_destroy_something_are_refused(tmp_path):
    cfg = small_config(tmp_path)
    line = one_line_error(cli("scan", cfg, "-o", tmp_path / "data.png"))
    assert "the map picture would be written over the scan file itself" in line
    assert not (tmp_path / "data.png").exists()
    fifo = tmp_path / "pipe.h5"
    os.mkfifo(fifo)
    assert "is not a regular file" in one_line_error(cli("scan", cfg, "-o", fifo, "--force"))
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    d = tmp_path / "dir.h5"
    d.mkdir()
    assert "is a directory" in one_line_error(cli("scan", cfg, "-o", d, "--force"))
    assert "-o/--output is empty" in one_line_error(cli("scan", cfg, "-o", ""))


def test_a_symlink_keeps_pointing_at_the_replaced_file_and_modes_are_kept(tmp_path):
    faulty = small_config(tmp_path, extra="[sim.faults]\nalarm_after_moves = 40\n", name="f.toml")
    real = tmp_path / "data" / "real.h5"
    real.parent.mkdir()
    assert cli("scan", faulty, "-o", real, "--no-plot").returncode == 1
    os.chmod(real, 0o664)
    link = tmp_path / "link.h5"
    link.symlink_to(real)
    r = cli("scan", small_config(tmp_path, name="ok.toml"), "-o", link, "--resume", "--no-plot")
    assert r.returncode == 0, r.stderr
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert maps.read_meta(real)["status"] == "complete"
    assert stat.S_IMODE(os.stat(real).st_mode) == 0o664           # kept through the rewrites
    assert cli("map", link).returncode == 0 and stat.S_IMODE(os.stat(real).st_mode) == 0o664


def test_new_files_honour_the_umask(tmp_path):
    out = tmp_path / "u.h5"
    old = os.umask(0o027)    # this process's: the command runs in it
    try:
        r = cli("scan", small_config(tmp_path), "-o", out, "--no-plot")
    finally:
        os.umask(old)
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o640


def test_sigterm_while_building_the_map_leaves_no_temporary_and_says_so(tmp_path):
    # the scan stops itself as h5py opens its second temporary file (the first is the new
    # file's own): the map phase's rewrite, every point recorded; the signal lands there
    cfg = small_config(tmp_path)
    out = tmp_path / "t.h5"
    p = popen("scan", cfg, "-o", out, "--no-plot", pause="h5=2")
    stopped(p)
    assert measured(out) == N_SMALL and len(list(tmp_path.glob("t.h5.palpation-*.tmp"))) == 1
    p.send_signal(signal.SIGTERM)
    go_on(p)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 1, err
    assert "terminated (SIGTERM) while building the map" in err and f"build the map with: palpation map {out}" in err
    assert not list(tmp_path.glob("t.h5.*"))
    assert maps.read_meta(out)["status"] == "interrupted: terminated (SIGTERM) while building the map"
    assert maps.read_samples(out).done.all()
    assert cli("map", out).returncode == 0 and maps.read_meta(out)["status"] == "interrupted: terminated (SIGTERM) while building the map"
    # --resume of it only builds the map: a stage that alarms on its first move is never moved
    alarm = small_config(tmp_path, extra="[map]\nspacing_mm = 0.1\n[sim.faults]\nalarm_after_moves = 0\n", name="a.toml")
    r = cli("scan", alarm, "-o", out, "--resume", "--no-plot")
    assert r.returncode == 0, r.stderr
    assert f"Scan complete: {N_SMALL} points (0 this run)" in r.stdout and maps.read_meta(out)["status"] == "complete"


def test_a_sigterm_as_the_maps_temporary_file_is_made_leaves_nothing(tmp_path):
    """The temporary file of the map phase's rewrite is made and named with the signals
    held (``outputs.signals_deferred``, whose handlers note a signal whichever thread it
    lands in: numpy's BLAS threads take a process's SIGTERM too): a SIGTERM right as it
    is made is delivered inside the block that removes it."""
    cfg = small_config(tmp_path)
    out = tmp_path / "t.h5"
    p = popen("scan", cfg, "-o", out, "--no-plot", pause="made=2")   # the map phase's rewrite
    stopped(p)
    assert measured(out) == N_SMALL and len(list(tmp_path.glob("t.h5.palpation-*.tmp"))) == 1
    p.send_signal(signal.SIGTERM)
    go_on(p)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 1 and "terminated (SIGTERM) while building the map" in err, err
    assert not list(tmp_path.glob("t.h5.*"))


def _limited(limit):
    def small_files():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)     # a write past the limit fails (EFBIG), no signal
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return small_files


def test_a_scan_the_disk_cannot_hold_is_refused_before_anything_moves(tmp_path):
    """A file-size limit (ulimit -f) just above the scan file's own size: its rows fit,
    the map phase's copy with the maps would not, so nothing starts."""
    cfg = small_config(tmp_path)
    out = tmp_path / "full.h5"
    limit = scanfile.estimated_size(N_SMALL, 5, 4096) + 100_000
    r = subprocess.run([sys.executable, "-m", "palpation", "scan", str(cfg), "-o", str(out), "--no-plot"],
                       capture_output=True, text=True, preexec_fn=_limited(limit), timeout=120)
    line = one_line_error(r)
    assert f"{out}: not started, the scan file and its map phase: needs a" in line and "over the file-size limit" in line
    assert not out.exists() and not list(tmp_path.glob("full.h5*"))


def test_a_disk_full_in_the_map_phase_is_one_line_and_every_point_is_kept(tmp_path, monkeypatch):
    """The disk filling during the scan (by someone else): the map cannot be stored."""
    import errno

    from palpation import config
    from palpation.errors import RunFailed
    from palpation.run import run_scan

    def full(*a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")
    out = tmp_path / "full.h5"
    monkeypatch.setattr(scanfile, "store_results", full)
    with pytest.raises(RunFailed) as exc:
        run_scan(config.load(small_config(tmp_path)), out, save_picture=False)
    assert f"could not store the map in {out} (No space left on device); all {N_SMALL} points are kept" in str(exc.value)
    monkeypatch.undo()
    assert maps.read_samples(out).done.all()
    assert maps.read_meta(out)["status"] == "interrupted: could not store the map (No space left on device)"
    assert not list(tmp_path.glob("full.h5.*"))
    assert cli("map", out).returncode == 0


def test_a_map_the_file_size_limit_cannot_hold_leaves_the_file_unchanged(tmp_path, small_scan):
    out = tmp_path / "s.h5"
    small_scan(out)
    before = out.read_bytes()
    r = subprocess.run([sys.executable, "-m", "palpation", "map", str(out), "--spacing-mm", "0.01"],
                       capture_output=True, text=True, preexec_fn=_limited(len(before) + 10_000), timeout=120)
    line = one_line_error(r, code=1)
    assert "could not store the map" in line and "file-size limit" in line and "the file is unchanged" in line
    assert out.read_bytes() == before and not list(tmp_path.glob("s.h5.*"))


def test_a_flipped_value_is_replaced_by_its_checksummed_journal_row(tmp_path, small_scan):
    out = tmp_path / "flip.h5"
    small_scan(out)
    good = maps.read_samples(out).stiffness[7]
    with h5py.File(out, "r+") as f:
        f["entry/samples/stiffness"][7] = 99.0
    with pytest.warns(scanfile.ScanFileWarning, match="disagree with their checksummed journal rows"):
        assert maps.read_samples(out).stiffness[7] == good
    r = cli("info", out)
    assert r.returncode == 0 and r.stderr.startswith("palpation: warning: ") and "journal's values are used" in r.stderr


def test_damaged_map_and_strings_fail_their_checksums(tmp_path, small_scan):
    out = tmp_path / "crc.h5"
    small_scan(out)
    with h5py.File(out, "r+") as f:
        f["entry/map/x"][3] += 0.5                      # raw data: no HDF5 checksum, ours
    assert "/entry/map/x fails its checksum" in one_line_error(cli("show", out, "--kind", "heatmap"))
    with h5py.File(out, "r+") as f:
        raw = f["entry/config"][()]
        f["entry/config"][()] = raw.replace(b"seed = 7", b"seed = 8")
    assert "/entry/config fails its checksum" in one_line_error(cli("info", out))


def test_one_row_and_one_column_grids_map_in_one_dimension(tmp_path):
    row = small_config(tmp_path, extra="[scan]\ny_mm = [9.0, 9.5]\n", name="row.toml")
    r = cli("scan", row, "-o", tmp_path / "row.h5", "--no-plot")
    assert r.returncode == 0, r.stderr
    # a profile is not searched for inclusions: it says so, and no score pretends it was
    assert "No detection: a one-row (or one-column) scan gives a profile" in r.stdout
    assert "recall" not in r.stdout and "missed" not in r.stdout
    m = maps.load(tmp_path / "row.h5")
    assert m.stiffness.shape == (1, 161) and np.isfinite(m.stiffness).all()
    assert m.metadata["no_detection"].startswith("a one-row (or one-column) scan gives a profile")
    assert "no detection: a one-row (or one-column) scan gives a profile" in cli("info", tmp_path / "row.h5").stdout
    # a file written before the reason had its own attribute: "detection" = "none: <reason>"
    with h5py.File(tmp_path / "row.h5", "r+") as f:
        f["entry/map"].attrs["detection"] = "none: " + f["entry/map"].attrs.pop("no_detection")
    old = maps.load(tmp_path / "row.h5").metadata
    assert old["no_detection"] == m.metadata["no_detection"] and "detection" not in old
    col = small_config(tmp_path, extra="[scan]\nx_mm = [12.0, 12.2]\n", name="col.toml")
    assert cli("scan", col, "-o", tmp_path / "col.h5", "--no-plot").returncode == 0
    assert maps.load(tmp_path / "col.h5").stiffness.shape == (101, 1)


def _peak_mib(fn):
    """fn() and the most memory Python and numpy held meanwhile (tracemalloc), MiB."""
    import tracemalloc
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def test_sizes_are_checked_before_anything_is_allocated(tmp_path):
    line = one_line_error(cli("scan", small_config(tmp_path, extra="[scan]\nstep_mm = 0.01\n"), "--dry-run"))
    assert "1601 x 1001" in line and "over the limit of 1,000,000" in line
    line = one_line_error(cli("scan", small_config(tmp_path, extra="[map]\nspacing_mm = 0.0001\n", name="m.toml"),
                              "-o", tmp_path / "m.h5"))
    assert "[map] spacing_mm" in line and "pixels" in line and not (tmp_path / "m.h5").exists()
    out = tmp_path / "s.h5"
    assert cli("scan", small_config(tmp_path, name="s.toml"), "-o", out, "--no-plot").returncode == 0
    r = {}
    peak = _peak_mib(lambda: r.update(map=cli("map", out, "--spacing-mm", "1e-5")))
    assert "over the limit" in one_line_error(r["map"])
    assert peak < 64            # refused before anything the size of the map (80 GB of pixels) is allocated


def test_a_dry_run_of_the_largest_grid_is_quick(tmp_path):
    cfg = small_config(tmp_path, extra="[scan]\nx_mm = [0.0, 99.9]\ny_mm = [0.0, 99.9]\nstep_mm = 0.1\n"
                                       "[stage]\nlimits_mm = [[-5.0, 120.0], [-5.0, 120.0], [-20.0, 30.0]]\n"
                                       "[map]\nspacing_mm = 0.1\n")
    r = {}
    peak = _peak_mib(lambda: r.update(dry=cli("scan", cfg, "--dry-run")))
    assert r["dry"].returncode == 0 and "Plan: 1000000 points" in r["dry"].stdout
    # the plan's arrays (a few floats a point), not a procedure object per point; the time
    # it takes is benchmarks/scan's
    assert peak < 400, peak


def test_resuming_a_complete_file_moves_nothing_and_changed_detect_is_recorded(tmp_path):
    cfg = small_config(tmp_path, extra="[sim.faults]\nalarm_after_moves = 40\n", name="f.toml")
    out = tmp_path / "r.h5"
    assert cli("scan", cfg, "-o", out, "--no-plot").returncode == 1
    changed = small_config(tmp_path, extra="[detect]\nthreshold_sigma = 7.0\n", name="d.toml")
    assert cli("scan", changed, "-o", out, "--resume", "--no-plot").returncode == 0
    assert "threshold_sigma = 7.0" in maps.read_meta(out)["config"]
    before = maps.read_meta(out)
    mtime = os.stat(out).st_mtime_ns
    r = cli("scan", changed, "-o", out, "--resume", "--no-plot")
    assert r.returncode == 0 and "already complete" in r.stdout and "nothing was moved" in r.stdout
    assert os.stat(out).st_mtime_ns == mtime and maps.read_meta(out)["end_time"] == before["end_time"]


def test_small_things(tmp_path):
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + small_config(tmp_path).read_bytes())
    assert cli("scan", bom, "--dry-run").returncode == 0
    spaced = tmp_path / "a b"
    spaced.mkdir()
    faulty = small_config(spaced, extra="[sim.faults]\nalarm_after_moves = 30\n", name="my job.toml")
    line = one_line_error(cli("scan", faulty, "-o", spaced / "my scan.h5", "--no-plot"), code=1)
    assert f"resume with: palpation scan '{faulty}' -o '{spaced / 'my scan.h5'}' --resume" in line
    r = cli("analyze", "--theta-l", "89.999", "--delta", "0")
    assert r.returncode == 0 and "-0.0000" not in r.stdout and "-0.000 " not in r.stdout
    for extra, needle in (("[probe]\nsettle_s = 1e300\n", "[probe] settle_s must be >= 0 and <= 600"),
                          ("[sim]\ntime_scale = 1e9\n", "[sim] time_scale must be >= 0 and <= 100"),
                          ("[stage]\ntimeout_s = 1e12\n", "[stage] timeout_s must be > 0 and <= 3600"),
                          ("[stage]\nfeed_mm_min = 1e-6\n", "[stage] feed_mm_min must be >= 10 and <= 60000"),
                          ("[scan]\nstep_mm = 1e-300\n", "[scan] step_mm must be >= 0.01 and <= 1000"),
                          ("[detect]\nmax_diameter_mm = 1.0\n",
                           "[detect] min_diameter_mm (3) must be below max_diameter_mm (1), or nothing can ever be")):
        assert needle in one_line_error(cli("scan", small_config(tmp_path, extra=extra, name="x.toml"), "--dry-run"))


@pytest.mark.heavy
def test_byte_flips_in_the_metadata_never_crash_or_raise_internal_errors(tmp_path):
    """40 single-byte flips (seeded) in the HDF5 metadata of a small scan file with a map
    and detections: every read by info, detect and show either succeeds or is one line
    naming the file, exit 2; no crash, no internal error, no traceback."""
    from palpation.testing import metadata_offsets, sweep, verdict
    cfg = small_config(tmp_path, extra="[scan]\nx_mm = [8.0, 16.0]\ny_mm = [5.0, 12.0]\n")
    out = tmp_path / "f.h5"
    assert cli("scan", cfg, "-o", out, "--no-plot").returncode == 0
    offsets = metadata_offsets(out)
    assert 10_000 < len(offsets) < os.path.getsize(out)
    pick = np.sort(np.random.default_rng(20081217).choice(offsets, 40, replace=False))
    records = sweep(out, pick)
    verdicts = [verdict(r, "flipped.h5") for r in records]
    bad = [r for r, v in zip(records, verdicts) if v == "bad"]
    assert not bad, bad[:2]
    assert verdicts.count("caught") >= 10             # the checksums do catch damage


def test_a_csv_with_a_bom_is_read(tmp_path):
    p = tmp_path / "excel.csv"
    p.write_bytes(b"\xef\xbb\xbfdesired_deg,actual_deg\n" + b"".join(
        f"{d},{(d + 15.21) / 1.169}\n".encode() for d in (10.0, 30.0, 50.0, 70.0)))
    r = cli("calibrate", "kinematics", p, "--json")
    assert r.returncode == 0, r.stderr
    import json
    fit = json.loads(r.stdout)
    assert fit["kappa"] == pytest.approx(1.169, rel=1e-6) and fit["theta_c_deg"] == pytest.approx(15.21, rel=1e-6)


def test_a_new_map_drops_the_old_maps_detections_and_a_coarse_map_is_refused(tmp_path, small_scan):
    out = tmp_path / "s.h5"
    small_scan(out)
    with h5py.File(out, "r") as f:
        assert "inclusions" in f["entry"] and "surface" in f["entry"]
    m = maps.load(out)
    with scanfile.WriterLock(out, "test"):
        scanfile.store_results(out, status="complete", end=False, stiffness_map=m)
    with h5py.File(out, "r") as f:
        assert "inclusions" not in f["entry"] and "surface" not in f["entry"] and "map" in f["entry"]
    line = one_line_error(cli("map", out, "--spacing-mm", "30"))
    assert "--spacing-mm 30 is coarser than the scan's 1 mm step" in line


def test_resuming_a_damaged_file_is_one_line(tmp_path, small_scan):
    cfg = small_config(tmp_path)
    out = tmp_path / "t.h5"
    small_scan(out)
    os.truncate(out, os.path.getsize(out) - 1)
    line = one_line_error(cli("scan", cfg, "-o", out, "--resume"))
    assert f"{out}: the HDF5 file is truncated or damaged" in line


def test_a_huge_background_scale_is_the_fields_own(tmp_path, small_scan):
    """The drift smoothing wider than twice the field is a weighted mean: 1e9 mm gives
    what 1e5 mm gives, without a kernel of 4e9 mm."""
    out = tmp_path / "s.h5"
    small_scan(out)
    s, m = maps.read_samples(out), maps.load(out)
    u = s.usable
    res = [maps.detect_inclusions(m, maps.DetectParams(background_mm=b), samples=(s.x[u], s.y[u], s.stiffness[u]))
           for b in (1e5, 1e9)]
    assert [i.center_mm for i in res[0]] == [i.center_mm for i in res[1]] and len(res[0]) == 1


def test_pictures_never_overwrite_what_is_not_a_picture(tmp_path, small_scan):
    cfg = small_config(tmp_path)
    base = tmp_path / "base.h5"
    small_scan(base)
    victim = tmp_path / "victim.h5"
    victim.write_bytes(base.read_bytes())
    (tmp_path / "q.png").symlink_to(victim)
    line = one_line_error(cli("scan", cfg, "-o", tmp_path / "q.h5"))
    assert f"q.png: exists and is not a PNG picture (it is {victim}); not overwritten" in line
    assert not (tmp_path / "q.h5").exists() and victim.read_bytes() == base.read_bytes()
    (tmp_path / "d").mkdir()
    os.mkfifo(tmp_path / "ff.png")
    for out, needle in (("d", "d: is a directory; give the path of the file to write"),
                        ("v.h5", "(not .h5)"), ("ff.png", "ff.png: is a FIFO that no process is reading"),
                        ("base.h5.png", None)):
        r = cli("show", base, "-o", tmp_path / out)
        if needle is None:
            assert r.returncode == 0 and (tmp_path / out).read_bytes().startswith(b"\x89PNG")
        else:
            assert needle in one_line_error(r), out
    pdf = tmp_path / "m.pdf"
    assert cli("show", base, "--kind", "surface", "-o", pdf).returncode == 0 and pdf.read_bytes().startswith(b"%PDF")
    assert not list(tmp_path.glob(".*.png")) and not list(tmp_path.glob(".*.pdf"))   # no temporary left


def test_a_one_row_scan_is_drawn_as_profiles(tmp_path):
    row = small_config(tmp_path, extra="[scan]\ny_mm = [9.0, 9.5]\n", name="row.toml")
    out = tmp_path / "row.h5"
    assert cli("scan", row, "-o", out).returncode == 0
    assert (tmp_path / "row.png").read_bytes().startswith(b"\x89PNG")
    for kind in ("surface", "height", "heatmap", "path"):
        r = cli("show", out, "--kind", kind)
        assert r.returncode == 0, (kind, r.stderr)
        assert (tmp_path / f"row_{kind}.png").read_bytes().startswith(b"\x89PNG")
    assert "map:        161 x 1 at 0.1 mm" in cli("info", out).stdout
    col = small_config(tmp_path, extra="[scan]\nx_mm = [12.0, 12.2]\n", name="col.toml")
    assert cli("scan", col, "-o", tmp_path / "col.h5", "--no-plot").returncode == 0
    assert "map:        1 x 101 at 0.1 mm" in cli("info", tmp_path / "col.h5").stdout

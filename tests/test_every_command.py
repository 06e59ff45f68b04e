"""Every command as safe as scan: what a file holds is checked on every read path,
outputs follow one policy, signals stop every command cleanly, and a full disk or an odd
lock path is one line."""
import fcntl
import os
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
from tests.helpers import cli, go_on, one_line_error, popen, small_config, stopped
from tests.test_data_safety import measured, paused_at, stop_scan
from tests.test_import import _ramp_csv


def _imported(tmp_path):
    out = tmp_path / "imp.h5"
    r = cli("import", "probing", _ramp_csv(tmp_path), "-o", out, "--no-plot")
    assert r.returncode == 0, r.stderr
    return out


# -- item 2: data integrity on every read path ---------------------------------------------------

def test_a_flipped_byte_in_the_imported_records_is_a_damaged_file_not_a_number(tmp_path):
    out = _imported(tmp_path)
    with h5py.File(out, "r+") as f:    # raw data: no HDF5 checksum, ours (@crc32)
        f["entry/samples/probe_position"][0, 0, 1] = 196608.0
    csv = tmp_path / "back.csv"
    line = one_line_error(cli("export", out, "-o", csv))
    assert "/entry/samples/probe_position fails its checksum: the file is damaged" in line
    assert not csv.exists()


def test_a_point_id_that_is_not_utf8_is_a_damaged_file(tmp_path):
    out = _imported(tmp_path)
    with h5py.File(out, "r+") as f:
        ids = f["entry/samples/point_id"][...]
        ids[2] = b"\xffbad"
        del f["entry/samples/point_id"]
        ds = f["entry/samples"].create_dataset("point_id", data=ids)
        ds.attrs["crc32"] = np.uint32(scanfile._crc_of(ids))   # checksummed as written: the bytes are the fault
    line = one_line_error(cli("export", out, "-o", tmp_path / "b.csv"))
    assert "/entry/samples/point_id row 2 is not UTF-8 (" in line and line.endswith("the file is damaged")


def test_a_csv_byte_that_is_not_utf8_is_one_line_naming_the_line(tmp_path):
    src = _ramp_csv(tmp_path)
    raw = src.read_bytes().splitlines(keepends=True)
    raw[3] = b"p\xff" + raw[3][2:]
    src.write_bytes(b"".join(raw))
    line = one_line_error(cli("import", "probing", src, "-o", tmp_path / "x.h5", "--no-plot"))
    assert f"{src}: is not UTF-8 text (line 4, byte " in line
    assert not (tmp_path / "x.h5").exists()


def test_a_replaced_scan_file_is_recovered_under_a_free_name(tmp_path):
    cfg = small_config(tmp_path)
    out = tmp_path / "d.h5"
    taken = [tmp_path / "d.recovered.h5", tmp_path / "d.recovered-1.h5"]
    for t in taken:
        t.write_bytes(b"someone's file")
    p = paused_at(cfg, out, 5)
    other = tmp_path / "other"
    other.write_bytes(b"not the scan")
    os.replace(other, out)             # the scan's inode is unlinked; a new file has the name
    go_on(p)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 1, err
    dest = tmp_path / "d.recovered-2.h5"
    line = err.strip().splitlines()[-1]
    n = measured(dest)
    assert n >= 5 and f"its {n} finished points are restored to {dest}" in line
    assert [t.read_bytes() for t in taken] == [b"someone's file"] * 2 and out.read_bytes() == b"not the scan"
    assert maps.read_samples(dest).done.sum() == n


def test_a_record_from_a_pipe_is_read_whole_once(tmp_path):
    """``import probing <(cat rec.csv)``: a stream's bytes come once; none is lost to a sniff."""
    src = _ramp_csv(tmp_path)
    fifo = tmp_path / "rec.fifo"
    os.mkfifo(fifo)
    feeder = popen_cat(src, fifo)
    r = cli("import", "probing", fifo, "-o", tmp_path / "piped.h5", "--no-plot", timeout=60)
    feeder.wait(timeout=30)
    assert r.returncode == 0, r.stderr
    direct = _imported(tmp_path)
    np.testing.assert_array_equal(maps.read_samples(tmp_path / "piped.h5").stiffness, maps.read_samples(direct).stiffness)


def popen_cat(src, fifo):
    import subprocess
    return subprocess.Popen(["sh", "-c", f"cat '{src}' > '{fifo}'"])


# -- item 1: one output policy ------------------------------------------------------------------

@pytest.fixture(scope="module")
def base(tmp_path_factory, _small_scan_file):
    """A finished scan of the small test job (a copy of the process's one scan of it)."""
    import shutil
    d = tmp_path_factory.mktemp("base")
    out = d / "base.h5"
    shutil.copyfile(_small_scan_file, out)
    return out


def _run(*args, **kw):
    """``palpation ARGS`` in a process of its own (real descriptors: /dev/stdout, pipes)."""
    return subprocess.run([sys.executable, "-m", "palpation", *map(str, args)], capture_output=True, timeout=120, **kw)


def test_a_dash_is_standard_output_and_the_message_goes_to_stderr(base, tmp_path):
    ref = tmp_path / "ref.csv"
    assert cli("export", base, "--csv", ref).returncode == 0
    r = _run("export", base, "--csv", "-")
    assert r.returncode == 0 and r.stdout == ref.read_bytes()
    assert r.stderr.decode().startswith("Wrote ") and b"Wrote" not in r.stdout
    png = _run("show", base, "-o", "-")
    assert png.returncode == 0 and png.stdout.startswith(b"\x89PNG") and b"Wrote -" in png.stderr
    pdf = _run("report", base, "-o", "-")
    assert pdf.returncode == 0 and pdf.stdout.startswith(b"%PDF")
    assert "a scan file is HDF5" in one_line_error(cli("scan", "-o", "-"))


def test_dev_stdout_and_devices_are_written_as_streams_never_replaced(base, tmp_path):
    ref = tmp_path / "ref.csv"
    assert cli("export", base, "--csv", ref).returncode == 0
    f = tmp_path / "f.csv"
    with open(f, "wb") as fh:   # palpation export base.h5 --csv /dev/stdout --force > f.csv
        r = subprocess.run([sys.executable, "-m", "palpation", "export", str(base), "--csv", "/dev/stdout", "--force"],
                           stdout=fh, stderr=subprocess.PIPE, timeout=120)
    assert r.returncode == 0, r.stderr
    assert os.path.islink("/dev/stdout") and f.read_bytes() == ref.read_bytes()
    f.write_bytes(b"kept\n")
    with open(f, "ab") as fh:   # ... >> f.csv: the shell's append mode is the descriptor's, kept
        r = subprocess.run([sys.executable, "-m", "palpation", "export", str(base), "--csv", "/dev/stdout"],
                           stdout=fh, stderr=subprocess.PIPE, timeout=120)
    assert r.returncode == 0 and f.read_bytes() == b"kept\n" + ref.read_bytes()
    if os.path.isdir("/dev/shm"):   # a real directory under /dev: its files are files
        shm = f"/dev/shm/palpation-test-{os.getpid()}.csv"
        try:
            assert cli("export", base, "--csv", shm).returncode == 0
            assert stat.S_ISREG(os.lstat(shm).st_mode) and open(shm, "rb").read() == ref.read_bytes()
        finally:
            if os.path.exists(shm):
                os.unlink(shm)
    assert cli("export", base, "--csv", "/dev/null").returncode == 0
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    assert "is a directory" in one_line_error(cli("export", base, "--csv", tmp_path))


def test_a_fifo_is_written_as_a_stream_or_refused_at_once_when_nobody_reads_it(base, tmp_path):
    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    t = time.monotonic()
    assert "is a FIFO that no process is reading; start its reader first" in \
        one_line_error(cli("export", base, "--csv", fifo, timeout=30), code=2)
    assert time.monotonic() - t < 20 and stat.S_ISFIFO(os.stat(fifo).st_mode)
    # a reader there before the export starts (this process: its read end open, the pipe
    # made big enough to hold the whole CSV, read once the export has closed its end)
    rd = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    try:
        fcntl.fcntl(rd, fcntl.F_SETPIPE_SZ, 1 << 20)
        r = cli("export", base, "--csv", fifo)
        assert r.returncode == 0, r.stderr
        got = b"".join(iter(lambda: os.read(rd, 1 << 20), b""))
    finally:
        os.close(rd)
    ref = tmp_path / "ref.csv"
    assert cli("export", base, "--csv", ref).returncode == 0
    assert len(ref.read_bytes()) < 1 << 20 and got == ref.read_bytes() and stat.S_ISFIFO(os.stat(fifo).st_mode)
    os.mkfifo(tmp_path / "in.h5")   # a FIFO given as a scan file: never opened, never waited on
    assert "is not a regular file" in one_line_error(cli("export", tmp_path / "in.h5", "--csv", tmp_path / "n.csv",
                                                         timeout=30))


def test_a_reader_that_leaves_early_ends_the_export_quietly(base):
    p = subprocess.run(f"'{sys.executable}' -m palpation export '{base}' --csv - | head -c 100 > /dev/null",
                       shell=True, capture_output=True, timeout=120)
    assert p.returncode == 0 and b"Traceback" not in p.stderr and b"Exception" not in p.stderr


def test_a_symlinked_csv_is_followed_and_a_planted_temp_name_is_never_written_through(base, tmp_path):
    real = tmp_path / "real.csv"
    real.write_text("old\n")
    link = tmp_path / "link.csv"
    link.symlink_to(real)
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me\n")
    for name in ("link.csv", "real.csv"):   # the old fixed temp names
        (tmp_path / f".{name}.palpation-export.tmp").symlink_to(victim)
    assert cli("export", base, "--csv", link, "--force").returncode == 0
    assert link.is_symlink() and real.read_text().startswith("index,x_mm,")
    assert victim.read_text() == "keep me\n"
    assert not [p for p in tmp_path.iterdir() if ".palpation-" in p.name and p.name.endswith(".tmp")
                and not p.is_symlink()]


def test_two_exports_to_one_target_give_one_whole_file(tmp_path, base):
    small = tmp_path / "small.h5"
    assert cli("scan", small_config(tmp_path, extra="[scan]\nx_mm = [10.0, 14.0]\ny_mm = [8.0, 10.0]\n"), "-o",
               small, "--no-plot").returncode == 0
    want = {}
    for src in (base, small):
        f = tmp_path / f"want_{src.stem}.csv"
        assert cli("export", src, "-o", f).returncode == 0
        want[src] = f.read_bytes()
    assert len(set(want.values())) == 2
    target = tmp_path / "both.csv"
    for _ in range(3):
        ps = [subprocess.Popen([sys.executable, "-m", "palpation", "export", str(src), "-o", str(target), "--force"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for src in (base, small)]
        for p in ps:
            assert p.wait(timeout=120) == 0, p.stderr.read()
        assert target.read_bytes() in want.values()
    assert not list(tmp_path.glob(".both.csv.*"))


def test_a_descriptor_opened_on_the_input_is_not_an_output(base, tmp_path):
    """``export v.h5 --csv /dev/fd/3 3<>v.h5``, ``report v.h5 -o - 1<>v.h5``: the
    descriptor reaches the scan file itself, which no command writes over."""
    v = tmp_path / "v.h5"
    v.write_bytes(base.read_bytes())
    py = f"'{sys.executable}' -m palpation"
    for cmd in (f"{py} export '{v}' --csv /dev/fd/3 3<>'{v}'", f"{py} report '{v}' -o - 1<>'{v}'",
                f"{py} export '{v}' --csv - >>'{v}'", f"{py} show '{v}' -o /dev/fd/3 3>>'{v}'"):
        r = subprocess.run(cmd, shell=True, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and "is the scan file, which this command reads" in r.stderr, (cmd, r.stderr)
        assert v.read_bytes() == base.read_bytes(), cmd


def test_ctrl_c_stops_a_watch_with_exit_0_and_the_scan_goes_on(tmp_path):
    cfg = small_config(tmp_path)
    out, pic = tmp_path / "run.h5", tmp_path / "w.png"
    scan = paused_at(cfg, out, 3)      # a running scan, held at its third row while the watch runs
    try:
        w = popen("watch", out, "--no-window", "-o", pic, "--interval", "0.5")
        head = [w.stdout.readline(), w.stdout.readline()]   # "Watching ...", then its first frame's line
        assert head[0].startswith(f"Watching {out}") and head[1].startswith("3/187 points") and pic.exists(), head
        w.send_signal(signal.SIGINT)
        wout, werr = w.communicate(timeout=60)
        assert w.returncode == 0 and "Stopped watching; the scan goes on." in wout and werr == "", werr
        assert scan.poll() is None   # the scan was not touched: it goes on to its end
        go_on(scan)
        _, err = scan.communicate(timeout=120)
        assert scan.returncode == 0, err
    finally:
        if scan.returncode is None:
            stop_scan(scan)


def test_toml_that_python_cannot_hold_is_one_line(tmp_path):
    for name, text, needle in (("big.toml", "[sim]\nseed = " + "9" * 5000 + "\n", "a value is out of range"),
                               ("deep.toml", "[sim]\nseed = " + "[" * 100_000 + "]" * 100_000 + "\n",
                                "arrays or tables nested too deep")):
        (tmp_path / name).write_text(text)
        line = one_line_error(cli("scan", tmp_path / name, "--dry-run"))
        assert f"{tmp_path / name}: {needle}" in line
    line = one_line_error(cli("import", "probing", _ramp_csv(tmp_path), "-o", tmp_path / "t.h5", "--tip-radius-mm",
                              "1e-320", "--no-plot"))
    assert "--tip-radius-mm must be the tip's radius in mm, 0.001 to 100, got 1e-320" in line


def test_no_command_writes_over_its_own_input(tmp_path):
    cfg = small_config(tmp_path)
    before = cfg.read_bytes()
    line = one_line_error(cli("scan", cfg, "-o", cfg, "--force"))
    assert f"{cfg}: is the config, which this command reads" in line and cfg.read_bytes() == before
    rec = _ramp_csv(tmp_path)
    line = one_line_error(cli("import", "probing", rec, "--config", cfg, "-o", cfg, "--force", "--no-plot"))
    assert "is the config" in line and cfg.read_bytes() == before
    alias = tmp_path / "alias.toml"
    os.link(cfg, alias)            # a hard link is the same file under another name
    assert "is the config" in one_line_error(cli("scan", cfg, "-o", alias, "--force"))


# -- item 3: signals in every command -------------------------------------------------------------

def test_a_signal_swallowed_in_a_destructor_still_stops_the_command(capfd):
    """Python cannot raise from a __del__: the handler's exception is lost there, and
    Python prints "Exception ignored". The block records the signal, says nothing, and
    ``check`` raises it where the command can act."""
    from palpation.jobs import Terminate, signals_as_exceptions

    class Lands:
        def __init__(self, sig):
            self.sig = sig

        def __del__(self):
            os.kill(os.getpid(), self.sig)

    for sig, exc in ((signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, Terminate)):
        with signals_as_exceptions() as term:
            Lands(sig)   # collected at once: the signal lands inside its __del__
            with pytest.raises(exc):
                term.check_lost()
        assert "Exception ignored" not in capfd.readouterr().err
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_sigterm_anywhere_in_a_command_is_one_line_not_an_internal_error(base, monkeypatch):
    from palpation import commands
    from palpation.jobs import Terminate

    def killed(args):
        raise Terminate()
    monkeypatch.setattr(commands, "cmd_info", killed)
    line = one_line_error(cli("info", base), code=1)
    assert line == "palpation: error: terminated (SIGTERM); nothing half-written is left"


def _sigterm_at(pause, args):
    """Start ``palpation ARGS`` stopping itself at ``pause`` (tests/paused.py: the command
    mid-way), SIGTERM it there, and return (returncode, stderr)."""
    p = popen(*args, pause=pause)
    stopped(p)
    p.send_signal(signal.SIGTERM)
    go_on(p)
    _, err = p.communicate(timeout=120)
    return p.returncode, err


def _leftovers(d):
    return sorted(p.name for p in d.iterdir() if p.name.endswith((".lock", ".tmp")))


def test_sigterm_in_map_o_leaves_no_copy_lock_or_temporary(base, tmp_path):
    src = tmp_path / "src.h5"
    src.write_bytes(base.read_bytes())
    new = tmp_path / "new.h5"
    # stopped as h5py opens the copy's rewrite: the copy, its lock and two temporaries exist
    rc, err = _sigterm_at("h5=1", ("map", src, "-o", new, "--spacing-mm", "0.02"))
    assert rc == 1 and err.strip().splitlines()[-1].startswith("palpation: error: terminated (SIGTERM)"), err
    assert not new.exists() and _leftovers(tmp_path) == [] and src.read_bytes() == base.read_bytes()
    # with --force over an old NEW.h5: the old one stays until the new one is whole (the
    # signal lands as the new map is written into the copy, before its rename)
    new.write_bytes(b"the old copy")
    rc, err = _sigterm_at("h5=1", ("map", src, "-o", new, "--spacing-mm", "0.02", "--force"))
    assert rc == 1 and "terminated (SIGTERM)" in err, err
    assert new.read_bytes() == b"the old copy" and _leftovers(tmp_path) == []


@pytest.mark.parametrize("args", [("detect", "{f}"), ("map", "{f}", "--spacing-mm", "0.02"),
                                  ("report", "{f}", "-o", "{d}/r.pdf"), ("show", "{f}", "-o", "{d}/s.png")])
def test_sigterm_mid_command_leaves_the_scan_file_as_it_was_or_whole(base, tmp_path, args):
    f = tmp_path / "s.h5"
    f.write_bytes(base.read_bytes())
    argv = [a.format(f=f, d=tmp_path) for a in args]
    # once the command has imported its libraries and begun: stopped as it has the scan
    # file open (tests/paused.py), the signal lands there
    rc, err = _sigterm_at("open=1", argv)
    assert rc == 1, err
    assert err.strip().splitlines()[-1].startswith("palpation: error: terminated (SIGTERM)"), err
    assert "Traceback" not in err and "internal error" not in err
    assert _leftovers(tmp_path) == []
    maps.load(f)   # whole: the old version or the new one
    assert not (tmp_path / "r.pdf").exists() and not (tmp_path / "s.png").exists()


def test_a_sigterm_after_the_map_is_stored_leaves_the_scan_complete(tmp_path, monkeypatch):
    from palpation.jobs import Terminate
    real = scanfile.store_results

    def stored_then_killed(*a, **kw):
        real(*a, **kw)
        raise Terminate()
    monkeypatch.setattr(scanfile, "store_results", stored_then_killed)
    out = tmp_path / "late.h5"
    line = one_line_error(cli("scan", small_config(tmp_path), "-o", out, "--no-plot"), code=1)
    assert "terminated (SIGTERM) after the map was stored: the scan is complete" in line
    assert maps.read_meta(out)["status"] == "complete" and maps.read_meta(out)["has_map"]


def _big_records(tmp_path, n=30):
    """A level record of n x n points (each a ramp of 13 steps; n = 30: an import of a few seconds)."""
    lines = ["point,x_mm,y_mm,z_mm,nx,ny,nz,fx_n,fy_n,fz_n"]
    rng = np.random.default_rng(11)
    for i in range(n * n):
        x, y = i % n, i // n
        for d in np.arange(0, 1.21, 0.1):
            f = 0.3 * max(0.0, d - 0.2) + rng.normal(0, 0.001)
            lines.append(f"p{i},{x}.0,{y}.0,{5.0 - d:.4f},0,0,1,0,0,{f:.6f}")
    src = tmp_path / "big.csv"
    src.write_text("\n".join(lines) + "\n")
    return src


def test_a_kill_9_of_an_import_leaves_no_half_made_file(tmp_path):
    src = _big_records(tmp_path, n=6)   # the kill comes at an exact point: no need of a long import
    out = tmp_path / "big.h5"
    out.write_bytes(b"the old file, kept until the new one is whole")   # --force replaces it only at the end
    p = popen("import", "probing", src, "-o", out, "--force", "--no-plot", pause="h5=1")
    stopped(p)   # the new file half made: open in h5py under its temporary name
    assert [q.name for q in tmp_path.iterdir() if q.name.startswith("big.h5.palpation-")], list(tmp_path.iterdir())
    p.kill()
    p.communicate()
    assert out.read_bytes() == b"the old file, kept until the new one is whole"
    assert "not an HDF5 file" in one_line_error(cli("info", out))
    r = cli("import", "probing", src, "-o", out, "--force", "--no-plot")
    assert r.returncode == 0, r.stderr
    assert maps.read_meta(out)["status"] == "complete" and _leftovers(tmp_path) == []


# -- item 6: a full disk, and lock paths that are not files ----------------------------------------

@pytest.fixture
def full_disk(tmp_path, base):
    """A small tmpfs (needs root, as CI here has) holding a scan file, its records and its
    config, then filled to its last few kilobytes: the real ENOSPC, not a simulated one."""
    d = tmp_path / "full"
    d.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1200k", "tmpfs", str(d)],
                                           capture_output=True).returncode != 0:
        pytest.skip("mounting a small tmpfs needs root")
    try:
        (d / "s.h5").write_bytes(base.read_bytes())
        (d / "job.toml").write_text(small_config(tmp_path).read_text())
        assert cli("export", base, "-o", d / "rec.csv").returncode == 0
        free = os.statvfs(d).f_bavail * os.statvfs(d).f_frsize
        with open(d / "fill", "wb") as fh:
            fh.write(b"\0" * max(0, free - 12 * 1024))
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def test_a_full_disk_is_one_line_in_every_command_and_changes_nothing(full_disk):
    d = full_disk
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    for args in (("scan", d / "job.toml", "-o", d / "n.h5", "--no-plot"), ("map", d / "s.h5"),
                 ("map", d / "s.h5", "-o", d / "m.h5"), ("import", "probing", d / "rec.csv", "-o", d / "i.h5"),
                 ("report", d / "s.h5", "-o", d / "r.pdf"), ("show", d / "s.h5", "-o", d / "p.png"),
                 ("export", d / "s.h5", "--csv", d / "e.csv")):
        r = cli(*args)
        line = one_line_error(r, code=r.returncode)
        assert r.returncode in (1, 2) and "internal error" not in line, (args, line)
        assert ("free" in line and ("space" in line or "MB" in line)), (args, line)
        assert {p.name: p.read_bytes() for p in d.iterdir()} == before, args   # no lock, temporary or half file
    r = cli("detect", d / "s.h5", "--store")   # prints the detections, then says why they were not stored
    assert r.returncode == 1 and "not stored: it cannot be updated" in r.stdout
    assert "--store: the detections were not stored: it cannot be updated" in one_line_error(r, code=1)
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before


def test_a_lock_path_that_is_a_fifo_or_a_symlink_is_refused_and_left_alone(base, tmp_path):
    f = tmp_path / "s.h5"
    f.write_bytes(base.read_bytes())
    lock = tmp_path / "s.h5.lock"
    os.mkfifo(lock)
    line = one_line_error(cli("map", f, timeout=30))
    assert f"{lock}: is not a regular file (a FIFO, socket or device)" in line
    assert stat.S_ISFIFO(os.lstat(lock).st_mode)
    lock.unlink()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me\n")
    lock.symlink_to(victim)
    assert f"{lock}: is a symlink; palpation's lock file is never followed" in one_line_error(cli("map", f))
    r = cli("detect", f, "--store")   # the detections printed, not stored, and why
    assert r.returncode == 1 and f"not stored: {lock}: is a symlink" in r.stdout
    assert victim.read_text() == "keep me\n" and lock.is_symlink()


# -- item 5: the map memory guard counts every layer ---------------------------------------------

def test_the_map_memory_guard_counts_the_layers_a_map_carries(monkeypatch):
    from maps import stiffness
    x, y = np.meshgrid(np.arange(10.0), np.arange(10.0))
    pixels = 901 * 901   # at 0.01 mm
    # half the free memory (what a build may take) lies between the two builds' needs
    free = stiffness.map_memory(pixels, 0) + stiffness.map_memory(pixels, 5)
    monkeypatch.setattr(stiffness, "available_memory", lambda: free)
    assert stiffness.map_shape(x.ravel(), y.ravel(), 0.01, 1.0, layers=0) == (901, 901)
    with pytest.raises(ValueError, match="needs about .* GiB, more than half"):
        stiffness.map_shape(x.ravel(), y.ravel(), 0.01, 1.0, layers=5)
    assert stiffness.sample_layers([np.nan, 1.0], [np.nan, np.nan]) == 2
    assert stiffness.sample_layers([np.nan], [2.0]) == 3 and stiffness.sample_layers(None, None) == 0


# -- the policy as a property: any output path, any writing command -------------------------------

def _snapshot(d):
    """Every entry under ``d`` (not following symlinks): kind, and a regular file's bytes."""
    out = {}
    for p in sorted(d.rglob("*")):
        st = os.lstat(p)
        out[str(p.relative_to(d))] = (stat.S_IFMT(st.st_mode), p.read_bytes() if stat.S_ISREG(st.st_mode) else
                                      os.readlink(p) if stat.S_ISLNK(st.st_mode) else None)
    return out


_PLACES = ("new", "file", "dir", "fifo", "link_to_file", "dangling_link", "link_loop", "missing_dir", "hdf5", "readonly_dir")


def _place(d, kind, name):
    """An output path of ``kind`` in ``d``; returns it and whether a successful write may
    change it (and what)."""
    p = d / name
    if kind == "file":
        p.write_bytes(b"someone's file\n")
    elif kind == "dir":
        p.mkdir()
    elif kind == "fifo":
        os.mkfifo(p)
    elif kind == "link_to_file":
        (d / "target.bin").write_bytes(b"the link's target\n")
        p.symlink_to(d / "target.bin")
    elif kind == "dangling_link":
        p.symlink_to(d / "nowhere.bin")
    elif kind == "link_loop":
        p.symlink_to(p)
    elif kind == "missing_dir":
        p = d / "no" / "such" / name
    elif kind == "hdf5":
        with h5py.File(p, "w") as f:
            f["x"] = 1
    elif kind == "readonly_dir":
        (d / "ro").mkdir()
        p = d / "ro" / name
        os.chmod(d / "ro", 0o555)
    return p


def test_any_output_path_is_written_as_the_policy_says_or_refused_in_one_line(base, tmp_path_factory):
    from hypothesis import HealthCheck, given, settings, strategies as st

    commands = {"export-csv": (("export", "{scan}", "--csv", "{out}"), ".csv"),
                "export-o": (("export", "{scan}", "-o", "{out}"), ".csv"),
                "show": (("show", "{scan}", "--kind", "path", "-o", "{out}"), ".png"),
                "map-o": (("map", "{scan}", "-o", "{out}"), ".h5")}

    @settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(st.sampled_from(sorted(commands)), st.sampled_from(_PLACES), st.booleans(), st.sampled_from(["", ".x"]))
    def check(command, place, force, odd_suffix):
        d = tmp_path_factory.mktemp("out")
        scan = d / "s.h5"
        scan.write_bytes(base.read_bytes())
        args, suffix = commands[command]
        out = _place(d, place, "o" + suffix + odd_suffix)
        before = _snapshot(d)
        argv = [a.format(scan=scan, out=out) for a in args] + (["--force"] if force and command != "show" else [])
        try:
            r = cli(*argv, timeout=60)
        finally:
            if (d / "ro").exists():
                os.chmod(d / "ro", 0o755)
        after = _snapshot(d)
        assert "internal error" not in r.stderr and "Traceback" not in r.stderr, (argv, r.stderr)
        if r.returncode != 0:
            assert r.returncode in (1, 2) and len(r.stderr.strip().splitlines()) == 1, (argv, r.stderr)
            assert after == before, (argv, r.stderr)   # a refusal changes nothing
            return
        # written: only the output (its link's target for a symlink; a map -o's picture
        # beside it), never the scan file, a directory, a FIFO, an HDF5 file or a link
        changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
        name = str(out.relative_to(d))
        allowed = {name, name.rsplit(".", 1)[0] + ".png", "target.bin", "nowhere.bin"}
        assert changed <= allowed, (argv, changed)
        assert place not in ("dir", "fifo", "hdf5", "link_loop", "missing_dir", "readonly_dir"), (argv, place)
        assert place != "file" or force, argv
        assert after["s.h5"] == before["s.h5"]
        if place.endswith("link") or place == "link_to_file":
            assert stat.S_ISLNK(os.lstat(out).st_mode)   # the link stays; its target was written
    check()


def test_a_map_finer_than_a_page_is_drawn_strided_and_left_untouched():
    """A picture of a 4000 x 4000 map holds at most DISPLAY_PIXELS a side (a page shows
    about 1200): its memory is the picture's, not the map's; the map is not changed."""
    from maps import plots
    from maps.stiffness import StiffnessMap
    x = np.linspace(0.0, 40.0, 4000)
    K = np.add.outer(np.sin(x), np.cos(x))
    m = StiffnessMap(x, x.copy(), K.copy(), {})
    fig = plots.plot_heatmap(m)
    img = fig.axes[0].images[0].get_array()
    assert img.shape == (plots.DISPLAY_PIXELS, plots.DISPLAY_PIXELS)   # every second pixel
    np.testing.assert_array_equal(img, K[::2, ::2])
    np.testing.assert_array_equal(m.stiffness, K)

"""The scan job end to end: config errors, dry run, durable recording, kill -9 and resume,
faults, force limit, interrupts."""
import signal
import time

import h5py
import numpy as np
import pytest

import maps
from maps import scanfile
from palpation import config
from tests.helpers import cli, go_on, one_line_error, popen, small_config, stopped

N_SMALL = 17 * 11


def measured(path):
    """Points finished by the journal (the durable record; the per-field datasets follow it
    every 64 points, so a kill between those leaves points in the journal alone)."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            return int((f["entry/samples/journal"]["flags"][...] & 1).sum())
    except (OSError, KeyError):
        return 0


def in_fields(path):
    with h5py.File(path, "r", locking=False) as f:
        return int((f["entry/samples/flags"][...] & 1).sum())


def test_small_scan_complete_and_file_layout(tmp_path):
    cfg = small_config(tmp_path)
    out = tmp_path / "s.h5"
    r = cli("scan", cfg, "-o", out)
    assert r.returncode == 0, r.stderr
    assert f"Scan complete: {N_SMALL} points" in r.stdout and "1 inclusion(s)" in r.stdout
    assert "recall 1.00, precision 1.00" in r.stdout
    assert (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG"
    with h5py.File(out, "r") as f:
        assert f.attrs["default"] == "entry" and f["entry"].attrs["default"] == "map"
        assert f["entry"].attrs["NX_class"] == "NXentry"
        assert f["entry/status"][()].decode() == "complete"
        mp = f["entry/map"]
        assert mp.attrs["NX_class"] == "NXdata" and mp.attrs["signal"] == "stiffness"
        assert list(mp.attrs["axes"]) == ["y", "x"]
        assert mp["stiffness"].attrs["units"] == "N/mm" and mp["x"].attrs["units"] == "mm"
        s = f["entry/samples"]
        for name in ("x", "y", "time", "tau_free", "tau_contact", "normal_force", "stiffness"):
            assert "units" in s[name].attrs, name
        assert s["tau_contact"].shape == (N_SMALL, 3) and s["force"].shape == (N_SMALL, 3)
        assert s["moment"].shape == (N_SMALL, 3) and "wrench" not in s
        assert s["force"].attrs["units"] == "N" and s["moment"].attrs["units"] == "N*mm"
        np.testing.assert_array_equal(s["index"][...], np.arange(N_SMALL))
        assert f["entry/sim/center_mm"][...].tolist() == [[12.0, 9.0]]
        assert config.parse(f["entry/config"][()].decode()).comparable() == config.load(cfg).comparable()
    m = maps.load(out)
    assert m.stiffness.shape == (101, 161) and len(m.inclusions) == 1
    # serpentine: the second row runs backwards
    s = maps.read_samples(out)
    assert s.x[16] == 20.0 and s.x[17] == 20.0 and s.x[18] == 19.0


def test_existing_output_needs_force(tmp_path):
    cfg = small_config(tmp_path)
    out = tmp_path / "s.h5"
    assert cli("scan", cfg, "-o", out).returncode == 0
    line = one_line_error(cli("scan", cfg, "-o", out))
    assert "already exists; use --force" in line
    assert cli("scan", cfg, "-o", out, "--force", "--no-plot").returncode == 0


def _uninterrupted(tmp_path, cfg):
    ref = tmp_path / "ref.h5"
    r = cli("scan", cfg, "-o", ref, "--no-plot")
    assert r.returncode == 0, r.stderr
    return maps.read_samples(ref)


def paused_at(cfg, out, rows, *args):
    """``palpation scan CFG -o OUT --no-plot ARGS`` in a process of its own, stopped with
    exactly ``rows`` rows of this run written and the next not yet (tests/paused.py):
    what a signal or a kill meets there does not depend on the machine's load."""
    p = popen("scan", cfg, "-o", out, "--no-plot", *args, pause=f"rows={rows}")
    stopped(p)
    return p


def killed_at(cfg, out, rows, *args):
    """As ``paused_at``, then kill -9 (SIGKILL: no cleanup at all)."""
    p = paused_at(cfg, out, rows, *args)
    p.kill()
    p.communicate()


def signalled_at(cfg, out, rows, sig, *args):
    """As ``paused_at``, then ``sig``, delivered as the process goes on: (exit code, stderr)."""
    p = paused_at(cfg, out, rows, *args)
    p.send_signal(sig)
    go_on(p)
    _, err = p.communicate(timeout=60)
    return p.returncode, err


def test_kill_9_twice_then_resume_equals_uninterrupted(tmp_path):
    cfg = small_config(tmp_path)
    out = tmp_path / "k.h5"
    killed_at(cfg, out, 25)
    first = measured(out)
    assert first == 25
    # killed before the fields' first flush: those points are in the journal alone, and a
    # new process reads them back from it
    assert in_fields(out) < first
    assert maps.read_samples(out).done.sum() == first
    r = cli("info", out)                       # the file opens after kill -9
    assert r.returncode == 0 and "interrupted (writer gone" in r.stdout
    killed_at(cfg, out, 25, "--resume")
    assert measured(out) == first + 25 < N_SMALL
    r = cli("scan", cfg, "-o", out, "--resume", "--no-plot")
    assert r.returncode == 0, r.stderr
    got = maps.read_samples(out)
    ref = _uninterrupted(tmp_path, small_config(tmp_path, name="ref.toml"))
    assert got.done.all()
    np.testing.assert_array_equal(got.index, np.arange(N_SMALL))
    for name in ("x", "y", "tau_free", "tau_contact", "force", "moment", "wrench", "normal_force", "stiffness", "flags"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)


def test_ctrl_c_marks_interrupted_and_resumes(tmp_path):
    cfg = small_config(tmp_path)
    out = tmp_path / "c.h5"
    code, err = signalled_at(cfg, out, 10, signal.SIGINT)
    assert code == 1
    assert "interrupted by Ctrl+C" in err and "--resume" in err
    assert f"10 of {N_SMALL} points kept" in err
    meta = maps.read_meta(out)
    assert meta["status"].startswith("interrupted: by Ctrl+C")
    assert measured(out) == 10
    assert cli("scan", cfg, "-o", out, "--resume", "--no-plot").returncode == 0
    assert maps.read_samples(out).done.all()


def test_stage_fault_mid_scan_is_exit_1_and_resumable(tmp_path):
    faulty = small_config(tmp_path, extra="\n[sim.faults]\nalarm_after_moves = 60\n", name="faulty.toml")
    out = tmp_path / "f.h5"
    r = cli("scan", faulty, "-o", "f.h5", "--no-plot", cwd=tmp_path)   # relative, as users type it
    line = one_line_error(r, code=1)
    assert "hardware fault: stage ALARM:1 (hard limit" in line
    meta = maps.read_meta(out)
    assert meta["status"].startswith("interrupted: hardware fault: stage ALARM:1")
    kept = measured(out)
    assert 0 < kept < N_SMALL
    # the faults section does not decide the grid: the fixed rig may resume the file
    ok = small_config(tmp_path, name="ok.toml")
    r = cli("scan", ok, "-o", out, "--resume", "--no-plot")
    assert r.returncode == 0, r.stderr
    assert f"({N_SMALL - kept} this run)" in r.stdout


def test_loadcell_fault_is_exit_1(tmp_path):
    cfg = small_config(tmp_path, extra="\n[sim.faults]\nloadcell_fail_after_reads = 30\n")
    r = cli("scan", cfg, "-o", tmp_path / "l.h5", "--no-plot")
    assert "simulated load-cell timeout" in one_line_error(r, code=1)


def test_force_limit_retracts_and_stops(tmp_path):
    cfg = small_config(tmp_path, extra="\n[probe]\nmax_force_n = 0.3\n")
    out = tmp_path / "m.h5"
    line = one_line_error(cli("scan", cfg, "-o", out, "--no-plot"), code=1)
    assert "exceeded probe.max_force_n = 0.3 N" in line
    s = maps.read_samples(out)
    limited = (s.flags & scanfile.FORCE_LIMIT) != 0
    assert limited.sum() == 1 and not s.usable[limited].any()
    assert maps.read_meta(out)["status"].startswith("interrupted: normal force")


def test_resume_refuses_a_different_config(tmp_path):
    faulty = small_config(tmp_path, extra="\n[sim.faults]\nalarm_after_moves = 30\n", name="a.toml")
    out = tmp_path / "r.h5"
    assert cli("scan", faulty, "-o", out, "--no-plot").returncode == 1
    other = small_config(tmp_path, extra="\n[probe]\ndepth_mm = 0.4\n", name="b.toml")
    line = one_line_error(cli("scan", other, "-o", out, "--resume"))
    assert "cannot resume, the config differs: probe.depth_mm: file has 0.5, config has 0.4" in line
    assert "nothing to resume" in one_line_error(cli("scan", other, "-o", tmp_path / "none.h5", "--resume"))


BAD_CONFIGS = [
    ("[probe]\ndept_mm = 0.5\n", "[probe] unknown key 'dept_mm' (did you mean 'depth_mm'?)"),
    ("[scan]\nstep_mm = \"1\"\n", "[scan] step_mm must be a number, got '1'"),
    ("[scan]\nstep_mm = -1.0\n", "[scan] step_mm must be >= 0.01 and <= 1000"),
    ("[probe]\ndepth_mm = 0\n", "[probe] depth_mm must be > 0"),
    ("[scan]\nx_mm = [5.0, 5.0]\n", "[scan] x_mm must be [low, high] with low < high"),
    ("[probe]\nsurface_normal = [0, 0, 0]\n", "[probe] surface_normal is the zero vector"),
    ("[sim.phantom]\nsize_mm = [10.0, 10.0, 15.0]\n", "center_mm [12.0, 9.0] is outside the 10 x 10 mm phantom"),
    ("[probe]\nbaseline = \"sometimes\"\n", "[probe] baseline must be one of 'each', 'once', 'none'"),
    ("[stagee]\ndriver = \"sim\"\n", "unknown section [stagee] (did you mean 'stage'?)"),
    ("[stage]\ndriver = \"grbl\"\n", "[stage] port is empty but driver = 'grbl'"),
    ("[scan]\nx_mm = [1.0, \n", "not valid TOML"),
    ("[probe]\ntheta_l_deg = 90.0\n", "[probe] theta_l_deg must be in (0, 90)"),
    ("[scan]\nx_mm = [0.0, 150.0]\n", "outside the stage's soft limits"),
]


@pytest.mark.parametrize("extra, needle", BAD_CONFIGS)
def test_malformed_config_is_exit_2_naming_the_key(tmp_path, extra, needle):
    cfg = small_config(tmp_path, extra="\n" + extra)
    out = tmp_path / "never.h5"
    line = one_line_error(cli("scan", cfg, "-o", out))
    assert needle in line and str(cfg) in line
    assert not out.exists()


def test_missing_config_file(tmp_path):
    line = one_line_error(cli("scan", tmp_path / "nope.toml"))
    assert "config file not found" in line


def test_dry_run_plans_and_prices_without_a_file(tmp_path):
    r = cli("scan", small_config(tmp_path), "--dry-run", cwd=tmp_path)
    assert r.returncode == 0 and f"Plan: {N_SMALL} points (17 x 11 grid, serpentine)" in r.stdout
    assert "surface search from travel at Z = 8 mm" in r.stdout and "predicted duration 0:0" in r.stdout
    assert not (tmp_path / "scan.h5").exists()


def test_default_config_round_trip():
    text = cli("config").stdout
    assert config.parse(text).comparable() == config.defaults().comparable()
    assert config.parse(text) == config.defaults()
    assert "# " in text and "[[sim.phantom.inclusions]]" in text


def test_mixed_sim_and_real_devices_are_refused(tmp_path):
    cfg = small_config(tmp_path, extra='\n[loadcells]\ndriver = "lc3"\nport = "/dev/null"\n')
    line = one_line_error(cli("scan", cfg, "-o", tmp_path / "x.h5"))
    assert "[stage] driver = 'sim' with [loadcells] driver = 'lc3'" in line


def test_sigterm_is_handled_like_ctrl_c(tmp_path):
    cfg = small_config(tmp_path)
    out = tmp_path / "t.h5"
    code, err = signalled_at(cfg, out, 5, signal.SIGTERM)
    assert code == 1 and "terminated (SIGTERM)" in err
    assert maps.read_meta(out)["status"] == "interrupted: terminated (SIGTERM)"


def test_dry_run_draws_the_plan(tmp_path):
    png = tmp_path / "plan.png"
    r = cli("scan", small_config(tmp_path), "--dry-run", "--plot", png, cwd=tmp_path)
    assert r.returncode == 0 and png.read_bytes()[:4] == b"\x89PNG"


def test_plot_without_dry_run_is_refused_before_anything_runs(tmp_path):
    line = one_line_error(cli("scan", small_config(tmp_path), "--plot", "plan.png", cwd=tmp_path))
    assert "--plot plan.png" in line and "--dry-run --plot plan.png" in line and "show SCAN.h5 --kind path" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.toml"]   # no scan file, lock or picture


def test_map_refuses_a_file_being_scanned(tmp_path):
    cfg = small_config(tmp_path)
    out = tmp_path / "busy.h5"
    p = paused_at(cfg, out, 5)     # the writer holds the lock, stopped mid-scan
    try:
        line = one_line_error(cli("map", out))
        assert f"is being written by pid {p.pid}" in line and "(palpation scan, since" in line
    finally:
        p.kill()
        p.wait()


def test_row_times_are_the_rigs_clock_continued_across_resume(tmp_path, monkeypatch):
    """Row times are simulated seconds on the simulated rig, continued from the last row
    over a resume: the last row's time is what the dry run prices the scan at, whatever
    the wall clock did between the runs."""
    from palpation.pricing import price
    faulty = small_config(tmp_path, extra="\n[sim.faults]\nalarm_after_moves = 60\n", name="a.toml")
    out = tmp_path / "t.h5"
    assert cli("scan", faulty, "-o", out, "--no-plot").returncode == 1
    first = maps.read_samples(out).done
    # the wall clock moves on an hour between the runs; the rig's does not
    for name in ("monotonic", "time"):
        monkeypatch.setattr(time, name, lambda real=getattr(time, name): real() + 3600.0)
    cfg = small_config(tmp_path, name="b.toml")
    assert cli("scan", cfg, "-o", out, "--resume", "--no-plot").returncode == 0
    s = maps.read_samples(out)
    assert 0 < first.sum() < len(first) and s.done.all()
    t = s.time[np.argsort(s.index)]
    assert np.all(np.diff(t) > 0)
    # no gap at the resume: the step across it is a point's own time, as every other
    steps = np.diff(t)
    assert steps.max() < 2.0 * np.median(steps)
    # the clock is the rig's: the whole scan took what the dry run prices it at (the
    # resume's extra travel to the first unfinished point aside)
    assert t[-1] == pytest.approx(price(config.load(cfg)).duration_s, rel=0.05)


def test_a_config_without_inclusions_round_trips_without_them():
    # no [[sim.phantom.inclusions]] tables mean the paper's balls; none is written explicitly
    none = config.defaults().updated(inclusions=[])
    assert none.inclusions == ()
    assert "inclusions = []" in none.text
    assert config.parse(none.text) == none
    assert config.parse(config.to_toml(none.to_dict(), comments=False)) == none
    assert len(config.parse("[scan]\nstep_mm = 1.0\n").inclusions) == 3
    two = config.defaults().updated(scan={"step_mm": 2.0}, inclusions=[
        {"center_mm": [5.0, 5.0], "diameter_mm": 4.0, "depth_mm": 1.0}, config.defaults().inclusions[0]])
    assert config.parse(two.text) == two and two.scan.step_mm == 2.0 and len(two.inclusions) == 2


def test_a_sigterm_whose_exception_was_swallowed_still_stops_the_scan(tmp_path, monkeypatch):
    # a SIGTERM landing in a weakref callback or a __del__: Python prints the handler's
    # exception and drops it; the flag the handler set stops the scan at the next point
    from palpation import jobs, run
    from palpation.errors import RunFailed

    class Swallowed(jobs.Received):   # the handler ran (flag set) before point 5; its exception was lost
        calls = 0

        def check(self):
            self.calls += 1
            self.received = self.received or self.calls >= 5
            super().check()
    monkeypatch.setattr(jobs, "Received", Swallowed)
    out = tmp_path / "s.h5"
    with pytest.raises(RunFailed, match=r"terminated \(SIGTERM\).*4 of 187 points kept"):
        run.run_scan(config.load(small_config(tmp_path)), out, save_picture=False)
    assert maps.read_meta(out)["status"].startswith("interrupted: terminated (SIGTERM)")
    assert maps.read_samples(out).done.sum() == 4


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_progress_off_a_terminal_is_a_line_per_tenth_and_every_30_s():
    import io

    from palpation.run import Progress
    out, clock = io.StringIO(), _Clock()
    bar = Progress(200, 0, out, 2.0, clock=clock)
    for done in range(1, 201):
        clock.t += 0.5   # 2 points a second: 10 % (20 points) every 10 s, before 30 s pass
        bar.update(done, 0.5)
    lines = out.getvalue().splitlines()
    assert len(lines) == 10 and "\r" not in out.getvalue()
    assert lines[0] == "progress: 20/200 points (10 %), 2.00 pt/s, ETA 0:01:30, last k = 0.500 N/mm"
    assert lines[-1].startswith("progress: 200/200 points (100 %)") and "ETA 0:00:00" in lines[-1]
    out, clock = io.StringIO(), _Clock()
    slow = Progress(1000, 100, out, None, clock=clock)   # resumed at 100; a point every 20 s
    for done in range(101, 111):
        clock.t += 20.0
        slow.update(done, float("nan"))
    lines = out.getvalue().splitlines()
    # a line at 40 s, 80 s, ... (30 s after the last): 10 points in 200 s make 5 lines
    assert [ln.split()[1] for ln in lines] == ["102/1000", "104/1000", "106/1000", "108/1000", "110/1000"]
    assert "last k = - N/mm" in lines[0] and "ETA --:--" in lines[0] and "ETA 4:56:40" in lines[-1]   # 890 left at 20 s


def test_a_scan_into_a_log_prints_progress_lines(tmp_path):
    r = cli("scan", small_config(tmp_path), "-o", tmp_path / "s.h5")
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("progress: ")]
    assert len(lines) == 10 and lines[-1].startswith(f"progress: {N_SMALL}/{N_SMALL} points (100 %)"), r.stderr
    assert "Scanning " in r.stderr and "predicted" in r.stderr

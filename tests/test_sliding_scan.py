"""A sliding scan as a job: ``[scan] strategy = "sliding"`` through ``palpation scan`` and
the commands that read its file; kill -9 and resume, interrupts, faults, the force limit."""
import csv
import signal

import h5py
import numpy as np
import pytest

import maps
from maps import scanfile
from palpation import config
from palpation.slidejob import make_sliding_plan
from tests.helpers import cli, one_line_error, popen, small_config
from tests.test_scan import _kill_when, _wait_rows, measured

SLIDING = "\n[scan]\nstrategy = \"sliding\"\n"


def job(tmp_path, extra="", **kw):
    return small_config(tmp_path, extra=SLIDING + extra, **kw)


def plan_of(cfg_path):
    return make_sliding_plan(config.load(cfg_path))


def test_a_sliding_scan_writes_one_row_per_ramp_and_its_stream(tmp_path):
    cfg = job(tmp_path)
    plan = plan_of(cfg)
    out = tmp_path / "s.h5"
    r = cli("scan", cfg, "-o", out)
    assert r.returncode == 0, r.stderr
    assert f"Scan complete: {len(plan)} ramps" in r.stdout and "recall 1.00, precision 1.00" in r.stdout
    s = maps.read_samples(out)
    assert s.sliding and s.done.all() and len(s.x) == len(plan)
    assert s.usable.mean() > 0.9
    # each estimate where it was taken: within half a ramp of its planned place, on its line
    half = plan.settings.speed_mm_s / (4 * plan.settings.modulation_hz)
    assert np.nanmax(np.abs(s.position[s.usable, 0] - s.x[s.usable])) <= half + 1e-9
    np.testing.assert_allclose(s.position[s.usable, 1], s.y[s.usable], rtol=0, atol=1e-12)
    assert np.all(s.stiffness_std[s.usable] > 0) and np.all(s.surface_std[s.usable & np.isfinite(s.surface_z)] > 0)
    stream = scanfile.read_stream(out)
    assert len(stream) == plan.readings
    assert np.all(np.diff(stream["t_s"]) > 0)             # the rig's clock, in reading order
    with h5py.File(out, "r") as f:
        sm = f["entry/samples"]
        assert sm["position"].attrs["units"] == "mm" and sm["stiffness_std"].attrs["units"] == "N/mm"
        assert f["entry/stream/readings"].shape == (plan.readings,)
    m = maps.load(out)
    assert m.metadata["strategy"] == "sliding" and m.metadata["estimates"] == int(s.usable.sum())
    info = cli("info", out)
    assert info.returncode == 0
    assert f"ramps:      {len(plan)} of {len(plan)} slid" in info.stdout
    assert f"stream:     {plan.readings} readings" in info.stdout


def test_the_dry_run_prices_the_lines_and_refuses_nothing_it_can_run(tmp_path):
    cfg = job(tmp_path)
    r = cli("scan", cfg, "--dry-run")
    assert r.returncode == 0, r.stderr
    plan = plan_of(cfg)
    assert f"Plan: sliding, {len(plan.lines)} lines along stage X" in r.stdout
    assert f"{len(plan)} in all ({plan.readings} readings)" in r.stdout
    assert "line turns and accelerations included" in r.stdout


def test_sliding_on_real_drivers_is_refused_before_anything_connects(tmp_path):
    cfg = job(tmp_path, "\n[stage]\ndriver = \"grbl\"\nport = \"/dev/nonexistent\"\n[loadcells]\ndriver = \"lc3\"\n"
                        "port = \"/dev/nonexistent\"\n")
    err = one_line_error(cli("scan", cfg, "-o", tmp_path / "x.h5"))
    assert "strategy = \"sliding\" runs on the simulated rig only" in err
    assert not (tmp_path / "x.h5").exists()


def test_a_stage_x_along_the_normal_is_refused(tmp_path):
    cfg = job(tmp_path, "\n[probe]\nstage_x = [-2.0, 0.0, 0.0]\n")
    err = one_line_error(cli("scan", cfg, "--dry-run"))
    assert "[probe] stage_x [-2.0, 0.0, 0.0] is parallel to surface_normal" in err


def test_kill_9_then_resume_equals_the_uninterrupted_sliding_scan(tmp_path):
    cfg = job(tmp_path, time_scale=0.05)
    plan = plan_of(cfg)
    out = tmp_path / "k.h5"
    p = popen("scan", cfg, "-o", out, "--no-plot")
    _kill_when(p, out, plan.ramps_per_line() + 3)     # mid-way through the second line
    first = measured(out)
    assert first < len(plan)
    assert "interrupted (writer gone" in cli("info", out).stdout
    r = cli("scan", cfg, "-o", out, "--resume", "--no-plot")
    assert r.returncode == 0, r.stderr
    assert "Scanning by sliding" in r.stderr and f"of {len(plan.lines)} lines" in r.stderr
    got = maps.read_samples(out)
    ref_cfg = job(tmp_path, name="ref.toml")
    ref_out = tmp_path / "ref.h5"
    assert cli("scan", ref_cfg, "-o", ref_out, "--no-plot").returncode == 0
    ref = maps.read_samples(ref_out)
    for name in ("x", "y", "position", "stiffness", "stiffness_std", "surface_z", "surface_std", "tau_free",
                 "tau_contact", "normal_force", "flags"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)
    a, b = scanfile.read_stream(out), scanfile.read_stream(ref_out)
    for name in ("position", "tau", "tau_free", "followed_z", "line", "ramp"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_ctrl_c_lifts_the_probe_keeps_the_ramps_and_resumes(tmp_path):
    cfg = job(tmp_path, time_scale=0.05)
    plan = plan_of(cfg)
    out = tmp_path / "c.h5"
    p = popen("scan", cfg, "-o", out, "--no-plot")
    _wait_rows(p, out, 5)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 1
    assert "interrupted by Ctrl+C" in err and "--resume" in err
    assert maps.read_meta(out)["status"].startswith("interrupted: interrupted by Ctrl+C")
    assert measured(out) >= 5
    assert cli("scan", cfg, "-o", out, "--resume", "--no-plot").returncode == 0
    assert maps.read_samples(out).done.sum() == len(plan)


def test_a_stage_fault_mid_line_is_exit_1_and_resumable(tmp_path):
    faulty = job(tmp_path, "\n[sim.faults]\nalarm_after_moves = 40\n", name="faulty.toml")
    out = tmp_path / "f.h5"
    r = cli("scan", faulty, "-o", out, "--no-plot")
    assert r.returncode == 1
    assert "hardware fault" in r.stderr and "ALARM:1" in r.stderr and "--resume" in r.stderr
    kept = measured(out)
    assert 0 < kept < len(plan_of(faulty))
    r = cli("scan", job(tmp_path, name="good.toml"), "-o", out, "--resume", "--no-plot")
    # the resume's config differs in [sim.faults] only, which a resume allows
    assert r.returncode == 0, r.stderr
    assert maps.read_samples(out).done.all()


def test_the_force_limit_stops_a_line_and_by_default_the_scan(tmp_path):
    cfg = job(tmp_path, "\n[probe]\nmax_force_n = 0.3\n")
    out = tmp_path / "l.h5"
    r = cli("scan", cfg, "-o", out, "--no-plot")
    assert r.returncode == 1
    assert "the force limit 0.3 N was reached at" in r.stderr and "on_force_limit = \"skip\"" in r.stderr
    s = maps.read_samples(out)
    assert (s.flags[s.done] & scanfile.FORCE_LIMIT).any()
    # with skip, every line is slid and the ramps past the limit are flagged, not mapped
    skip = job(tmp_path, "\n[probe]\nmax_force_n = 0.3\non_force_limit = \"skip\"\n", name="skip.toml")
    r = cli("scan", skip, "-o", tmp_path / "k.h5", "--no-plot")
    s = maps.read_samples(tmp_path / "k.h5")
    assert r.returncode == 0, r.stderr
    assert s.done.all() and (s.flags & scanfile.FORCE_LIMIT).any() and not s.usable[s.flags & scanfile.FORCE_LIMIT > 0].any()


def test_export_writes_the_stream_as_a_continuous_palpation_record(tmp_path):
    cfg = job(tmp_path)
    out = tmp_path / "e.h5"
    assert cli("scan", cfg, "-o", out, "--no-plot").returncode == 0
    r = cli("export", out, "-o", tmp_path / "e.csv")
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "e.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t_s", "x_mm", "y_mm", "z_mm", "fx_n", "fy_n", "fz_n", "nx", "ny", "nz"]
    data = np.array(rows[1:], float)
    stream = scanfile.read_stream(out)
    assert len(data) == len(stream)
    np.testing.assert_array_equal(data[:, 1], stream["position"][:, 0])
    np.testing.assert_array_equal(data[:, 3], -stream["position"][:, 2])
    # in contact, the probe sliding toward +x over the sample is held back by friction
    # (mu = 0.3 of the push): fx = -mu fz on lines slid toward +x, +mu fz on the others
    pushed = data[:, 6] > 0.1
    ratio = data[pushed, 4] / data[pushed, 6]
    forward = stream["velocity"][pushed, 0] > 0
    assert np.median(ratio[forward]) == pytest.approx(-0.3, abs=0.03)
    assert np.median(ratio[~forward]) == pytest.approx(0.3, abs=0.03)

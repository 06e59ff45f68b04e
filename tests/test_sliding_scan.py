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
from tests.helpers import assert_streamed_ramps, cli, inline_bench, one_line_error, small_config
from tests.test_scan import killed_at, measured, signalled_at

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
    # the rows' times are the rig's clock too: the last ramp ends where the dry run's price does
    from palpation.pricing import price
    predicted = price(config.load(cfg)).duration_s
    assert np.all(np.diff(s.time) > 0)
    assert s.time[-1] == pytest.approx(predicted, rel=0.02)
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


def hardware_job(tmp_path, monkeypatch, faults=None, speed_scale=1.0, extra=""):
    """The sliding job through the real GRBL and LC3 drivers, on a FakeGrbl and a FakeLc3
    whose readings are the simulated rig's physics at the fake stage's position and
    velocity (the tip's friction along the sample's motion included): the same rig the
    job's own config simulates. Returns (config path, the simulated config, the fakes).
    The drivers and the fakes run in this thread on one simulated clock (inline_bench):
    every exchange as on the bench, none of it paced by the wall clock or the machine's
    load."""
    from palpation.factory import build_rig
    from stage.testing import FakeGrbl, FakeLc3, VirtualClock

    sim_cfg = job(tmp_path, extra, name="sim.toml")
    rig = build_rig(config.load(sim_cfg))
    clock = VirtualClock()
    grbl = FakeGrbl(speed_scale=speed_scale, faults=None if faults is None else faults(1), clock=clock)
    count = [0]

    def reading():
        count[0] += 1
        return rig.stream_readings(grbl.pos[None], grbl.velocity_mm_s()[None], key=0, first=count[0])[0]

    lc3 = FakeLc3(source=reading, faults=None if faults is None else faults(2), clock=clock)
    gport, lport = inline_bench(monkeypatch, clock, grbl, lc3)
    cfg = job(tmp_path, extra + f"""
[stage]
driver = "grbl"
port = "{gport}"
feed_mm_min = 1200.0
poll_s = 0.005

[loadcells]
driver = "lc3"
port = "{lport}"
""", name="hw.toml")
    return cfg, sim_cfg, grbl, lc3


@pytest.mark.parametrize("noisy", [False, True], ids=["clean line", "garbled, dropped and late lines"])
def test_a_sliding_scan_through_the_real_drivers(tmp_path, monkeypatch, noisy):
    from stage.testing import LineFaults
    faults = (lambda k: LineFaults(garble=0.01, drop=0.005, late=0.003, late_s=0.1, seed=40 + k)) if noisy else None
    cfg, sim_cfg, grbl, lc3 = hardware_job(tmp_path, monkeypatch, faults)
    out, ref = tmp_path / "hw.h5", tmp_path / "sim.h5"
    try:
        r = cli("scan", cfg, "-o", out, "--no-plot", timeout=600)
    finally:
        grbl.close()
        lc3.close()
    assert r.returncode == 0, r.stdout + r.stderr
    assert cli("scan", sim_cfg, "-o", ref, "--no-plot").returncode == 0
    plan = plan_of(cfg)
    s, t = maps.read_samples(out), maps.read_samples(ref)
    assert s.sliding and s.done.all() and len(s.x) == len(plan) == len(t.x)
    assert s.usable.mean() > 0.85
    # the path was streamed as jogs, eight or more a ramp
    jogs = [ln for ln in grbl.lines if ln.startswith("$J=")]
    assert len(jogs) > len(plan) * 8
    # every ramp's readings were paired with positions on its own stretch of the line, and
    # the path followed the planned modulation below the surface it predicted
    assert_streamed_ramps(plan, scanfile.read_stream(out))
    # the map agrees with the simulated rig's own run of the same job: stiffness within a
    # few per cent where both have an estimate, the ball found in both
    both = s.usable & t.usable
    ratio = np.median(s.stiffness[both] / t.stiffness[both])
    assert ratio == pytest.approx(1.0, abs=0.05)
    assert "pairing: each reading with the stage position at its own time" in r.stderr
    found = maps.load(out).inclusions
    assert len(found) == 1 and np.hypot(*(np.array(found[0].center_mm) - (12.0, 9.0))) < 0.5
    assert abs(found[0].diameter_mm - 8.0) < 1.0
    if noisy:
        assert sum(f.counts["garbled"] + f.counts["dropped"] for f in (grbl.faults, lc3.faults)) > 10


def test_a_stage_x_along_the_normal_is_refused(tmp_path):
    cfg = job(tmp_path, "\n[probe]\nstage_x = [-2.0, 0.0, 0.0]\n")
    err = one_line_error(cli("scan", cfg, "--dry-run"))
    assert "[probe] stage_x [-2.0, 0.0, 0.0] is parallel to surface_normal" in err


def test_kill_9_then_resume_equals_the_uninterrupted_sliding_scan(tmp_path):
    cfg = job(tmp_path)
    plan = plan_of(cfg)
    out = tmp_path / "k.h5"
    killed_at(cfg, out, plan.ramps_per_line() + 3)     # mid-way through the second line
    first = measured(out)
    assert first == plan.ramps_per_line() + 3 < len(plan)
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
    # the rig's clock goes on across the resume
    assert np.all(np.diff(got.time) > 0) and got.time[-1] > ref.time[-1]
    a, b = scanfile.read_stream(out), scanfile.read_stream(ref_out)
    for name in ("position", "tau", "tau_free", "followed_z", "line", "ramp"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_ctrl_c_lifts_the_probe_keeps_the_ramps_and_resumes(tmp_path):
    cfg = job(tmp_path)
    plan = plan_of(cfg)
    out = tmp_path / "c.h5"
    code, err = signalled_at(cfg, out, 5, signal.SIGINT)
    assert code == 1
    assert "interrupted by Ctrl+C" in err and "--resume" in err
    assert maps.read_meta(out)["status"].startswith("interrupted: by Ctrl+C")
    assert measured(out) == 5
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
    # (the slope of fx over fz: the actuation lines' friction offsets each line's forces)
    pushed = data[:, 6] > 0.05
    forward = stream["velocity"][:, 0] > 0
    for way, mu in ((forward, -0.3), (~forward, 0.3)):
        sel = pushed & way
        assert np.polyfit(data[sel, 6], data[sel, 4], 1)[0] == pytest.approx(mu, abs=0.03)


# -- another robot's continuous-palpation records -------------------------------------------

@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("slide")
    cfg = job(d)
    out = d / "s.h5"
    assert cli("scan", cfg, "-o", out, "--no-plot").returncode == 0
    assert cli("export", out, "-o", d / "s.csv").returncode == 0
    return d, out, d / "s.csv"


def test_import_of_an_exported_sliding_scan_gives_back_its_map(exported):
    d, out, csv_path = exported
    r = cli("import", "sliding", csv_path, "-o", d / "i.h5", "--no-plot")
    assert r.returncode == 0, r.stderr
    a, b = maps.read_samples(out), maps.read_samples(d / "i.h5")
    assert b.sliding and len(b.x) == len(a.x)            # every ramp found again
    both = a.usable & b.usable
    assert both.mean() > 0.9
    # the two fits differ in their depth's origin alone (the surface the path followed;
    # the plane of the path), by the follower's slope over a ramp
    rel = np.abs(b.stiffness[both] / a.stiffness[both] - 1)
    assert np.median(rel) < 0.01 and rel.max() < 0.05
    ma, mb = maps.load(out), maps.load(d / "i.h5")
    assert len(ma.inclusions) == len(mb.inclusions) == 1
    ia, ib = ma.inclusions[0], mb.inclusions[0]
    assert np.hypot(ia.center_mm[0] - ib.center_mm[0], ia.center_mm[1] - ib.center_mm[1]) < 0.15
    assert abs(ia.diameter_mm - ib.diameter_mm) < 0.3
    # and the import exports its records back as they were read
    assert cli("export", d / "i.h5", "-o", d / "again.csv").returncode == 0
    assert (d / "again.csv").read_text() == csv_path.read_text()


@pytest.mark.parametrize("edit, needle", [
    (lambda rows: [rows[0].replace("fz_n", "fz")] + rows[1:], "missing column(s) fz_n"),
    (lambda rows: rows[:5] + [rows[5].replace(rows[5].split(",")[2], "abc", 1)] + rows[6:],
     ":6: column y_mm: 'abc' is not a number"),
    (lambda rows: rows[:7] + [rows[7].replace(rows[7].split(",")[4], "nan", 1)] + rows[8:],
     ":8: column fx_n: nan is not a finite number"),
    (lambda rows: rows[:9] + [rows[8]] + rows[10:], ":10: column t_s:"),
    (lambda rows: rows[:4], "3 readings; a continuous-palpation record needs at least 8"),
])
def test_a_bad_record_is_one_line_naming_the_line_and_column(exported, edit, needle):
    d, _, csv_path = exported
    rows = csv_path.read_text().splitlines()
    bad = d / "bad.csv"
    bad.write_text("\n".join(edit(rows)) + "\n")
    err = one_line_error(cli("import", "sliding", bad, "-o", d / "bad.h5", "--force"))
    assert needle in err, err
    assert not (d / "bad.h5").exists()


def test_records_without_normals_take_the_plane_of_the_path(exported):
    d, out, csv_path = exported
    rows = [",".join(r.split(",")[:7]) for r in csv_path.read_text().splitlines()]
    plain = d / "plain.csv"
    plain.write_text("\n".join(rows) + "\n")
    r = cli("import", "sliding", plain, "-o", d / "plain.h5", "--no-plot", "--force")
    assert r.returncode == 0, r.stderr
    assert "surface normal estimated: the plane through the probe's path" in r.stdout
    a, b = maps.read_samples(out), maps.read_samples(d / "plain.h5")
    both = a.usable & b.usable
    rel = np.abs(b.stiffness[both] / a.stiffness[both] - 1)
    assert both.mean() > 0.9 and np.median(rel) < 0.01 and rel.max() < 0.05


@pytest.mark.parametrize("extra, needle", [
    ("\n[scan]\nmodulation_mm = 1.2\n", "[probe] depth_mm = 0.5 must exceed half of [scan] modulation_mm = 1.2"),
    ("\n[scan]\nmodulation_hz = 40.0\n", "fewer than 8 readings per ramp at [scan] modulation_hz = 40"),
    ("\n[scan]\nx_mm = [5.0, 5.5]\n", "[scan] x_mm spans 0.5 mm along the sliding axis (X), less than one ramp"),
    ("\n[probe]\ntheta_l_deg = 89.99\nsurface_normal = [0.0, 0.0, 1.0]\nsurface_tangent = [1.0, 0.0, 0.0]\n"
     "stage_x = [1.0, 0.0, 0.0]\n", None),
])
def test_a_sliding_job_that_cannot_run_is_refused_naming_the_keys(tmp_path, extra, needle):
    r = cli("scan", job(tmp_path, extra), "--dry-run")
    line = one_line_error(r)
    assert (needle or "") in line
    if needle is None:   # the straight robot: refused, by the sensibility check or the slip's
        assert "cannot be sensed" in line or "neither stage axis can slide" in line


def test_the_first_surface_is_found_whatever_the_moving_lines_friction(tmp_path):
    """The actuation lines' friction takes a new value once the probe moves, offsetting
    every reading of the approach: against the baseline at rest, a friction of 5 g a line
    read as contact 0.8 mm above the surface (seed 7106 of the benchmark lost its map so).
    Against the approach's own first readings it does not."""
    for seed in (7106, 3, 11):
        cfg = job(tmp_path, f"\n[sim]\nseed = {seed}\nfriction_n = 0.06\n", name=f"f{seed}.toml")
        out = tmp_path / f"f{seed}.h5"
        r = cli("scan", cfg, "-o", out, "--no-plot")
        assert r.returncode == 0, r.stderr
        s = maps.read_samples(out)
        assert s.usable.mean() > 0.9
        z = s.surface_z[s.usable & np.isfinite(s.surface_z)]
        assert np.median(np.abs(z - config.load(cfg).scan.surface_z_mm)) < 0.03


def test_no_surface_in_range_is_a_failed_run_that_lifts_the_probe(tmp_path):
    cfg = job(tmp_path, "\n[sim.phantom]\nsurface_offset_mm = 5.0\n")
    r = cli("scan", cfg, "-o", tmp_path / "n.h5", "--no-plot")
    assert r.returncode == 1 and "internal error" not in r.stderr
    assert "no surface found within 2 mm past Z = 10 mm at the first line's start" in r.stderr


def test_detect_on_an_import_fits_the_balls_in_the_maps_own_coordinates(exported):
    """An import's rows are in the surface's coordinates (u, v), its ramps' positions in
    the records' frame: ``detect`` fits the balls where the map has them, as the import
    itself did. The records are tilted 25 degrees about Y (positions, forces and normals
    alike), so the two frames differ by most of a mm across the field."""
    import json
    d, _, csv_path = exported
    lines = csv_path.read_text().splitlines()
    a = np.radians(25.0)
    R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    data = np.array([r.split(",") for r in lines[1:]], float)
    for c in (1, 4, 7):   # x, y, z; fx, fy, fz; nx, ny, nz
        data[:, c:c + 3] = data[:, c:c + 3] @ R.T
    tilted = d / "tilted.csv"
    tilted.write_text("\n".join([lines[0]] + [",".join(repr(float(v)) for v in row) for row in data]) + "\n")
    assert cli("import", "sliding", tilted, "-o", d / "tilted.h5", "--no-plot", "--force").returncode == 0
    s = maps.read_samples(d / "tilted.h5")
    assert np.nanmax(np.abs(s.position[:, 0] - s.x)) > 0.5   # the frames do differ
    stored = maps.load(d / "tilted.h5").inclusions
    r = cli("detect", d / "tilted.h5", "--json")
    assert r.returncode == 0, r.stderr
    again = json.loads(r.stdout)["inclusions"]
    assert len(stored) == len(again) == 1
    assert np.allclose(again[0]["center_mm"], stored[0].center_mm, atol=1e-6), (again, stored[0])

"""`palpation hardware check` and a scan through the real drivers against the fakes."""
import numpy as np
import pytest

import maps
from stage.sim.phantom import Phantom
from stage.sim.rig import SimRig, paper_probe_psi
from stage.testing import FakeGrbl, FakeLc3, LineFaults, VirtualClock
from tests.helpers import cli, inline_bench, small_config


def bench(tmp_path, monkeypatch, *, phantom=None, faults=None, speed_scale=50.0, extra="", spike=None):
    """A FakeGrbl and a FakeLc3 whose readings follow the fake stage over a simulated
    sample, joined to the real drivers in this thread on a simulated clock (inline_bench:
    the drivers' every exchange as on the bench, none of it paced by the wall clock or the
    machine's load), and a config that drives them. ``spike(tau, rig, pos)``: what the
    load cells report instead of the reading ``tau`` (N) at stage position ``pos``."""
    rig = SimRig(phantom or Phantom(), paper_probe_psi(), [-1, 0, 0], [0, 1, 0], 10.0)
    clock = VirtualClock()
    grbl = FakeGrbl(start_in_alarm=True, speed_scale=speed_scale, faults=faults, clock=clock)

    def reading():
        if not np.array_equal(rig.position, grbl.pos):
            rig.moved(grbl.pos.copy())
        tau = rig.read(1)[0]
        return tau if spike is None else spike(tau, rig, grbl.pos)
    lc3 = FakeLc3(source=reading, clock=clock)
    gport, lport = inline_bench(monkeypatch, clock, grbl, lc3)
    cfg = small_config(tmp_path, name="hw.toml", extra=f"""
[stage]
driver = "grbl"
port = "{gport}"
feed_mm_min = 1200.0
poll_s = 0.002

[loadcells]
driver = "lc3"
port = "{lport}"

[probe]
samples = 3
settle_s = 0.0
""" + extra)
    return cfg, grbl, lc3, rig


@pytest.fixture
def rigged(tmp_path, monkeypatch):
    # a search-mode ramp needs the fake to move slowly enough for a dozen readings
    cfg, grbl, lc3, rig = bench(tmp_path, monkeypatch, speed_scale=2.0, extra="[scan]\nx_mm = [10.0, 14.0]\ny_mm = [8.0, 11.0]\n")
    yield cfg, grbl, lc3
    grbl.close()
    lc3.close()


def test_hardware_check_reports_banner_position_reading(rigged):
    cfg, grbl, lc3 = rigged
    r = cli("hardware", "check", cfg)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "connected: Grbl 1.1h" in r.stdout and "connected: LC3 2.1" in r.stdout
    assert "position: X 0.000  Y 0.000  Z 0.000 mm" in r.stdout and "reading: tau = [" in r.stdout
    assert "$X" in grbl.lines       # it left the alarm state as configured, and says so
    assert ('alarm: the controller was in alarm when it connected; unlocked with $X ([stage] home = "unlock"); '
            'its position is not homed') in r.stdout
    _no_placeholders(r.stdout)
    # the controller's settings, and the motion model they give
    assert "$110 = 1500 (X max rate mm/min)" in r.stdout and "$122 = 100 (Z accel mm/s^2)" in r.stdout
    assert "motion model: max rates [1500.0, 1500.0, 600.0] mm/min, accelerations [200.0, 200.0, 100.0]" in r.stdout


def _no_placeholders(text):
    """No message shows a template's field ({port}) or a grammar's slot (<firmware>)."""
    import re
    assert not re.search(r"\{[A-Za-z_]+\}|<[A-Za-z_ ]+>", text), text


def test_hardware_check_of_a_controller_not_in_alarm_and_of_the_simulated_rig(tmp_path):
    with FakeGrbl(start_in_alarm=False) as grbl:
        port = grbl.serve_pty()
        cfg = tmp_path / "ok.toml"
        cfg.write_text(f'[stage]\ndriver = "grbl"\nport = "{port}"\n')
        r = cli("hardware", "check", cfg)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "$X" not in grbl.lines and "alarm" not in r.stdout
    _no_placeholders(r.stdout)
    r = cli("hardware", "check")
    assert r.returncode == 0 and "connected: Grbl 1.1h ['$' for help] (simulated)" in r.stdout
    assert "connected: LC3 sim-1.0" in r.stdout and "alarm" not in r.stdout
    _no_placeholders(r.stdout)


def test_hardware_check_says_what_is_wrong(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[stage]\ndriver = "grbl"\nport = "/dev/no-such-port"\n[loadcells]\ndriver = "lc3"\n'
                   'port = "/dev/no-such-lc3"\n')
    r = cli("hardware", "check", cfg)
    assert r.returncode == 1
    assert "PROBLEM: cannot open stage port '/dev/no-such-port'" in r.stdout
    assert "PROBLEM: cannot open load-cell port '/dev/no-such-lc3'" in r.stdout


def test_hardware_check_wrong_device_on_port(tmp_path):
    with FakeGrbl() as grbl:
        port = grbl.serve_pty()
        cfg = tmp_path / "swap.toml"
        cfg.write_text(f'[loadcells]\ndriver = "lc3"\nport = "{port}"\ntimeout_s = 0.3\n')
        r = cli("hardware", "check", cfg)
    assert r.returncode == 1 and "PROBLEM:" in r.stdout and "LC3" in r.stdout
    assert "not an LC3 identity (such as 'LC3 2.1')" in r.stdout
    _no_placeholders(r.stdout)


def test_scan_through_real_drivers(rigged, tmp_path):
    cfg, grbl, lc3 = rigged
    out = tmp_path / "hw.h5"
    r = cli("scan", cfg, "-o", out, "--no-plot", timeout=300)
    assert r.returncode == 0, r.stderr
    s = maps.read_samples(out)
    why = {(float(x), float(y)): [n for b, n in maps.scanfile.FLAG_NAMES.items() if f & b]
           for x, y, f, ok in zip(s.x, s.y, s.flags, s.usable) if not ok}
    assert s.done.all() and not why and len(s.x) == 20, why
    # the map over the small ball: stiffer at its centre (12, 10) than at the corner
    k = dict(zip(zip(s.x, s.y), s.stiffness))
    assert k[(12.0, 10.0)] > 3 * k[(10.0, 8.0)]
    # the surface was found where the sample is (Z = 10), within the ramp's resolution (the
    # fake moves in its own thread: a late report under load shifts a point's depths a little)
    err = np.abs(s.surface_z - 10.0)
    assert np.median(err) < 0.03 and err.max() < 0.1
    assert maps.read_meta(out)["sim"] is None
    # the instrument: drivers, ports and the firmware versions the devices reported on connecting
    inst = maps.scanfile.read_description(out, "instrument")
    assert inst["stage"]["driver"] == "grbl" and inst["stage"]["firmware_version"] == "1.1h"
    from palpation import config
    assert inst["stage"]["port"] == config.load(cfg).stage.port != ""
    assert inst["load_cells"]["driver"] == "lc3" and inst["load_cells"]["firmware_version"] == lc3.firmware == "2.1"
    smp = maps.scanfile.read_description(out, "sample")
    assert smp["type"] == "real" and smp["scan_x_range"] == [10.0, 14.0] and smp["scan_y_range"] == [8.0, 11.0]
    # each point: a descent and a ramp as jogs in short segments (20 ms of travel each, no
    # more than the lookahead queued ahead of what the monitor has seen); every ramp ends
    # with a jog cancel before depth
    ramp = [float(ln.split("Z")[1].split("F")[0]) for ln in grbl.lines if ln.startswith("$J=") and ln.endswith("F150")]
    steps = np.abs(np.diff(ramp))
    v = 150 / 60                                    # the ramp's feed, mm/s
    assert len(ramp) > 5 * 20 and np.median(steps[steps < 1]) == pytest.approx(0.02 * v, abs=0.0011)
    assert grbl.rx.count(b"\x85") >= 20


def test_a_500_point_scan_survives_a_noisy_serial_line(tmp_path, monkeypatch):
    """The real-protocol drivers against fakes whose status reports are 2 % garbled and
    1 % lost: the scan completes in one run with every point, near the true stiffness."""
    faults = LineFaults(garble=0.02, drop=0.01, kinds=("status",), seed=5)
    ph = Phantom(size_mm=(40.0, 30.0, 15.0), inclusions=())
    cfg, grbl, lc3, rig = bench(tmp_path, monkeypatch, phantom=ph, faults=faults, extra="""
[scan]
x_mm = [2.0, 26.0]
y_mm = [2.0, 21.0]

[probe]
surface = "fixed"
samples = 2
""")
    out = tmp_path / "noisy.h5"
    try:
        r = cli("scan", cfg, "-o", out, "--no-plot", timeout=600)
    finally:
        grbl.close()
        lc3.close()
    assert r.returncode == 0, r.stderr
    s = maps.read_samples(out)
    assert len(s.x) == 500 and s.done.all() and s.usable.all()
    assert maps.read_meta(out)["status"] == "complete"
    truth = ph.stiffness(s.x, s.y)
    assert np.median(np.abs(s.stiffness / truth - 1)) < 0.1
    # the faults were there, and the driver saw (and recovered from) them
    assert faults.counts["garbled"] > 40 and faults.counts["dropped"] > 20
    assert "stage: the serial line needed" in r.stdout and "status reasked" in r.stdout


def _spiky_bench(tmp_path, monkeypatch, state, window=(8.6, 8.8)):
    """The bench, whose load cells read a 0.1 N normal push while the first point's
    approach passes stage Z in ``window`` (mm), once: a spike 1.3 mm above the surface
    (Z 10), as a late or garbled line can give."""
    def spike(tau, rig, pos):
        x, y, z = pos
        if state["armed"] and (x, y) == (10.0, 8.0) and window[0] <= z <= window[1]:
            state["spiked"] += 1
            return tau + 0.1 * rig._affine()[1]
        if state["spiked"] and z > window[1]:
            state["armed"] = False
        return tau
    cfg, grbl, lc3, _ = bench(tmp_path, monkeypatch, speed_scale=2.0, spike=spike,
                              extra="[scan]\nx_mm = [10.0, 12.0]\ny_mm = [8.0, 8.5]\n")
    return cfg, grbl, lc3


@pytest.mark.parametrize("second_search", [True, False])
def test_a_spike_taken_for_contact_is_searched_again(tmp_path, monkeypatch, second_search):
    import os

    from palpation import config, procedure, run
    if not second_search:   # what the scan did before: one search, the point lost
        monkeypatch.setitem(procedure.PROCEDURES, "search", procedure._search_once)
    state = {"spiked": 0, "armed": True}
    cfg, grbl, lc3 = _spiky_bench(tmp_path, monkeypatch, state)
    try:
        with open(os.devnull, "w") as quiet:
            run.run_scan(config.load(cfg), tmp_path / "s.h5", save_picture=False, progress_stream=quiet)
    finally:
        grbl.close()
        lc3.close()
    assert state["spiked"] >= 2   # two readings in a row above the threshold: a contact
    s = maps.read_samples(tmp_path / "s.h5")
    assert s.done.all() and len(s.x) == 3
    if second_search:
        assert s.usable.all()
        assert s.surface_z[0] == pytest.approx(10.0, abs=0.1)   # the real surface, not the spike's 8.6
    else:
        assert not s.usable[0] and s.flags[0] & maps.scanfile.UNFIT and s.surface_z[0] < 9.5
        assert s.usable[1:].all()

"""`palpation hardware check` and a scan through the real drivers against the fakes."""
import numpy as np
import pytest

import maps
from stage.phantom import Phantom
from stage.rig import SimRig, paper_probe_psi
from stage.testing import FakeGrbl, FakeLc3
from tests.helpers import cli


@pytest.fixture
def rigged(tmp_path):
    """A FakeGrbl and a FakeLc3 whose readings follow the fake stage over the simulated sample."""
    rig = SimRig(Phantom(), paper_probe_psi(), [-1, 0, 0], [0, 1, 0], 10.0)
    grbl = FakeGrbl(start_in_alarm=True, speed_scale=50.0)

    def reading():
        if not np.array_equal(rig.position, grbl.pos):
            rig.moved(grbl.pos.copy())
        return rig.read(1)[0]
    lc3 = FakeLc3(source=reading)
    gport, lport = grbl.serve_pty(), lc3.serve_pty()
    cfg = tmp_path / "hw.toml"
    cfg.write_text(f"""
[stage]
driver = "grbl"
port = "{gport}"
feed_mm_min = 1200.0

[loadcells]
driver = "lc3"
port = "{lport}"

[scan]
x_mm = [10.0, 14.0]
y_mm = [8.0, 11.0]

[probe]
samples = 3
settle_s = 0.0
""")
    yield cfg, grbl, lc3
    grbl.close()
    lc3.close()


def test_hardware_check_reports_banner_position_reading(rigged):
    cfg, grbl, lc3 = rigged
    r = cli("hardware", "check", cfg)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "connected: Grbl 1.1h" in r.stdout and "connected: LC3 2.1" in r.stdout
    assert "position: X 0.000  Y 0.000  Z 0.000 mm" in r.stdout and "reading: tau = [" in r.stdout
    assert "$X" in grbl.lines       # it left the alarm state as configured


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


def test_scan_through_real_drivers(rigged, tmp_path):
    cfg, grbl, lc3 = rigged
    out = tmp_path / "hw.h5"
    r = cli("scan", cfg, "-o", out, "--no-plot", timeout=300)
    assert r.returncode == 0, r.stderr
    s = maps.read_samples(out)
    assert s.done.all() and len(s.x) == 20
    # the map over the small ball: stiffer at its centre (12, 10) than at the corner
    k = dict(zip(zip(s.x, s.y), s.stiffness))
    assert k[(12.0, 10.0)] > 3 * k[(10.0, 8.0)]
    assert maps.read_meta(out)["sim"] is None
    moves = [ln for ln in grbl.lines if ln.startswith("G1")]
    assert len(moves) == 1 + 3 * 20

"""What the GRBL 1.1 firmware does that an ideal machine would not, checked on the
firmware's PC build and on ``FakeGrbl`` alike, so that the fake stays true; and the
driver and a scan on the firmware.

The firmware runs when ``$PALPATION_GRBL_SIM`` names a grbl-sim build (see
stage/grblsim.py); without it those cases are skipped and say so.
"""
import time

import numpy as np
import pytest
import serial

from stage import GrblStage
from stage.grbl import parse_status
from stage.grblsim import ENV, GrblSim, find_build, sample_under
from stage.testing import FakeGrbl

NO_BUILD = f"no firmware build: set ${ENV} to a grbl_sim.exe to run this on the GRBL 1.1 firmware itself"


@pytest.fixture(params=["fake", "firmware"])
def peer(request):
    """(port path, peer object) of a GRBL: the fake, or the firmware's build."""
    if request.param == "fake":
        fake = FakeGrbl(speed_scale=1.0, banner_on_wake=True, pins="PXYZRHS")
        yield fake.serve_pty(), fake
        fake.close()
        return
    exe = find_build()
    if exe is None:
        pytest.skip(NO_BUILD)
    sim = GrblSim(exe)
    sim.start()
    yield sim.port, sim
    sim.close()


class Raw:
    """A bare serial session: lines in order, with the time each arrived."""

    def __init__(self, port):
        self.ser = serial.Serial(port, 115200, timeout=0.005)
        self.buf = b""
        self.lines: list[tuple[float, str]] = []

    def send(self, data: bytes):
        self.ser.write(data)

    def pump(self, seconds: float):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.buf += self.ser.read(512)
            *done, self.buf = self.buf.split(b"\n")
            self.lines += [(time.monotonic(), ln.strip().decode("ascii", "replace")) for ln in done if ln.strip()]

    def status(self):
        """Ask '?' until a well-formed report comes; returns it parsed."""
        for _ in range(50):
            n = len(self.lines)
            self.send(b"?")
            self.pump(0.02)
            for _, ln in self.lines[n:]:
                st = parse_status(ln) if ln.startswith("<") else None
                if st is not None:
                    return st
        raise AssertionError(f"no status report; last lines {self.lines[-5:]}")

    def wait_ok(self, timeout=10.0):
        n, end = len(self.lines), time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump(0.01)
            if any(ln == "ok" for _, ln in self.lines[n:]):
                return
        raise AssertionError(f"no ok; last lines {self.lines[-5:]}")

    def close(self):
        self.ser.close()


@pytest.fixture
def raw(peer):
    port, obj = peer
    r = Raw(port)
    r.send(b"\r\n\r\n")
    r.pump(0.3)
    r.send(b"G21 G90\n")
    r.wait_ok()
    yield r, obj
    r.close()


def _moving(r: Raw, state="Jog", beyond=0.3):
    for _ in range(500):
        st = r.status()
        if st.state == state and st.position[0] > beyond:
            return st
    raise AssertionError("the axis did not get moving")


def test_a_cancelled_jog_runs_its_prepared_motion_before_it_stops(raw):
    r, _ = raw
    r.send(b"$J=G90 G21 X40 F600\n")
    r.wait_ok()
    last = _moving(r)
    r.send(b"\x85")
    after = [r.status() for _ in range(3)]
    while after[-1].state != "Idle":
        after.append(r.status())
    rest = after[-1].position[0]
    # still 'Jog' after the cancel, and on for the prepared segments (about 60 ms at
    # 10 mm/s: 0.6 mm) and a deceleration (10^2 / 400 = 0.25 mm), not stopped at once
    assert after[0].state == "Jog"
    assert 0.3 <= rest - last.position[0] <= 10.0 * (0.06 + 0.05) + 0.25 + 0.2


def test_a_jog_sent_during_a_cancel_is_held_until_the_cancel_completes(raw):
    r, _ = raw
    r.send(b"$J=G90 G21 X40 F600\n")
    r.wait_ok()
    last = _moving(r)
    n = len(r.lines)
    r.send(b"\x85$J=G90 G21 X0 F600\n")     # back, at once
    r.wait_ok()
    t_ok = next(t for t, ln in r.lines[n:] if ln == "ok")
    # every report before its 'ok' shows the cancelled jog still running outward: the new
    # jog was held, not started
    before = [parse_status(ln) for t, ln in r.lines[n:] if t < t_ok and ln.startswith("<")]
    assert all(st is None or st.position[0] >= last.position[0] - 1e-3 for st in before)
    # ... and then it runs: the stage comes back to 0
    for _ in range(1000):
        st = r.status()
        if st.state == "Idle" and st.position[0] == 0.0:
            break
    assert st.state == "Idle" and st.position[0] == 0.0


def test_wco_and_ov_come_in_some_reports_only_and_every_field_parses(raw):
    r, _ = raw
    lines = []
    for _ in range(40):
        n = len(r.lines)
        r.send(b"?")
        r.pump(0.015)
        lines += [ln for _, ln in r.lines[n:] if ln.startswith("<")]
    parsed = [parse_status(ln) for ln in lines]
    assert len(lines) >= 30 and all(p is not None for p in parsed), [ln for ln, p in zip(lines, parsed) if p is None]
    wco, ov = sum("|WCO:" in ln for ln in lines), sum("|Ov:" in ln for ln in lines)
    assert 0 < wco < len(lines) // 2 and 0 < ov < len(lines) // 2
    assert all(p.pins == "PXYZRHS" for p in parsed)     # the PC build's pins, and the fake's on request


def test_the_feed_override_scales_g1_moves_and_never_jogs(raw):
    r, _ = raw
    for b in [b"\x90"] + [b"\x92"] * 5:    # 100 %, then five times -10 %: 50 % (one at a time:
        r.send(b)                          # the firmware flags a command, it does not count them)
        r.pump(0.05)
    for _ in range(100):
        st = r.status()
        if st.override[0] == 50:
            break
    assert st.override[0] == 50
    r.send(b"G1 X30 F600\n")
    r.wait_ok()
    feeds = [r.status().feed_mm_min for _ in range(30)]
    assert 250 <= max(feeds) <= 320            # half the programmed 600 mm/min
    r.send(b"!")
    for _ in range(500):                       # a reset before the hold is complete loses the
        st = r.status()                        # position (ALARM:3): wait for Hold:0
        if st.state == "Hold" and st.substate == 0:
            break
    assert (st.state, st.substate) == ("Hold", 0)
    n = len(r.lines)
    r.send(b"\x18")
    r.pump(1.5)
    assert not any(ln.startswith("ALARM") for _, ln in r.lines[n:]), r.lines[n:]
    for b in [b"\x90"] + [b"\x92"] * 5:
        r.send(b)
        r.pump(0.05)
    r.send(b"$J=G90 G21 X0 F600\n")
    r.wait_ok()
    feeds = [r.status().feed_mm_min for _ in range(30)]
    assert max(feeds) >= 540                   # the jog at its own 600 mm/min


def test_the_driver_on_the_peer_moves_stops_where_it_said_and_recovers_from_a_stop(peer):
    port, obj = peer
    with GrblStage(port, timeout_s=5.0, poll_s=0.01) as st:
        assert st.version.startswith("1.1")
        np.testing.assert_allclose(st.move_to(x=2.0, z=1.0, feed=1200), [2.0, 0.0, 1.0], atol=1e-3)
        seen = []
        res = st.guarded_move(z=4.0, feed=150, monitor=lambda p: seen.append(p[2]) or p[2] > 1.5)
        stop_at = next(z for z in seen if z > 1.5)
        reach = st.reach_mm(z=4.0, feed=150)
        # it came to rest within its reach of where the monitor said stop
        assert res.stopped and stop_at <= res.position[2] <= stop_at + reach + 0.02
        assert st.status.pins == "PXYZRHS"     # the PC build's, and the fake's as it was asked to
        st.stop()
        np.testing.assert_allclose(st.move_to(z=0.5), [2.0, 0.0, 0.5], atol=1e-3)
        assert st.state == "Idle"


def _scan_on_firmware(tmp_path, scan: str, stage: str = ""):
    """``palpation scan`` through the CLI on the firmware, the sample under it: the
    ``[scan]`` keys ``scan``, the ``[stage]`` keys ``stage`` besides the port. Returns (the
    command's result, the config path, the sample's SimRig, the firmware's true path)."""
    exe = find_build()
    if exe is None:
        pytest.skip(NO_BUILD)
    from tests.helpers import cli
    with GrblSim(exe, record=True) as sim:
        lc3, rig = sample_under(sim)
        lport = lc3.serve_pty()
        try:
            cfg = tmp_path / "fw.toml"
            cfg.write_text(f'[scan]\n{scan}[stage]\ndriver = "grbl"\nport = "{sim.port}"\n{stage}'
                           f'[loadcells]\ndriver = "lc3"\nport = "{lport}"\n')
            r = cli("scan", cfg, "-o", tmp_path / "fw.h5", "--no-plot", timeout=600)
        finally:
            lc3.close()
        return r, cfg, rig, sim.trajectory()


def test_a_scan_on_the_firmware(tmp_path):
    """A small scan (3 x 3 points over the small ball) through the product's CLI, on the
    firmware with the sample under it: every point usable, the force limit kept on the
    firmware's true path."""
    import maps
    r, cfg, rig, path = _scan_on_firmware(tmp_path, "x_mm = [11.0, 13.0]\ny_mm = [9.0, 11.0]\n")
    assert r.returncode == 0, r.stderr
    assert "stage: serial traffic" in r.stdout and "jog cancels" in r.stdout
    s = maps.read_samples(tmp_path / "fw.h5")
    assert s.done.all() and s.usable.all() and len(s.x) == 9
    k = dict(zip(zip(s.x, s.y), s.stiffness))
    assert k[(12.0, 10.0)] > 2 * k[(11.0, 9.0)]          # the ball's centre, stiffer than its edge
    assert float(rig.contact_force(path).max()) <= 2.0   # [probe] max_force_n, on the true path


def test_a_sliding_scan_on_the_firmware(tmp_path):
    """A sliding scan over the small ball through the product's CLI, the path streamed to
    the firmware as jogs: every ramp finished, nearly all usable, each ramp's paired
    positions on its own stretch of the line, the modulation kept on the firmware's true
    path (the planner never starved into a flattened path), the force limit kept there,
    and the stiffness the sample's."""
    import maps
    from maps import scanfile
    from palpation import config
    from palpation.slidejob import make_sliding_plan
    from tests.helpers import assert_streamed_ramps
    r, cfg, rig, path = _scan_on_firmware(tmp_path, 'strategy = "sliding"\nx_mm = [8.0, 16.0]\ny_mm = [8.0, 11.0]\n',
                                          stage="poll_s = 0.005\n")
    assert r.returncode == 0, r.stdout + r.stderr
    plan = make_sliding_plan(config.load(cfg))
    s = maps.read_samples(tmp_path / "fw.h5")
    assert s.done.all() and len(s.x) == len(plan) and s.usable.mean() >= 0.9
    # the true path indented the planned span below the surface it followed
    assert_streamed_ramps(plan, scanfile.read_stream(tmp_path / "fw.h5"))
    assert float(rig.contact_force(path).max()) <= 2.0           # [probe] max_force_n, on the true path
    # the stiffness is the sample's where it was taken (the ramp's h^2-weighted place).
    # On the firmware the median comes out 0 to 9 % high, run to run (against the fakes,
    # within 1 %): the firmware's reports and the readings are paired less well than the
    # fakes' are, a bias not yet traced; 12 % holds it, and a pairing that failed (a
    # track off by a report's period) would be far outside
    truth = rig.phantom.stiffness(s.x[s.usable], s.y[s.usable])
    assert np.median(s.stiffness[s.usable] / truth) == pytest.approx(1.0, abs=0.12)

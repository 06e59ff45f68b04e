"""GRBL and LC3 drivers: exact byte exchanges, and sessions against the protocol fakes."""
import logging
import threading
import time

import numpy as np
import pytest

from stage import GrblStage, Lc3LoadCells
from stage.errors import (GrblError, LimitError, LoadCellError, StageAlarm, StageDisconnected, StageError,
                          StageTimeout)
from stage.testing import FakeGrbl, FakeLc3
from tests.scripted import ScriptedSerial

BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"


def test_grbl_connect_and_move_exact_bytes():
    script = [
        (b"\r\n\r\n", BANNER + b"ok\r\nok\r\n"),
        (b"?", b"<Alarm|MPos:0.000,0.000,0.000|FS:0,0>\r\n"),
        (b"$X\n", b"[MSG:Caution: Unlocked]\r\nok\r\n"),
        (b"G21 G90\n", b"ok\r\n"),
        (b"?", b"<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n"),
        (b"?", b"<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n"),
        (b"G1 X1.500 Z-2.000 F300\n", b"ok\r\n"),
        (b"G4 P0\n", b"ok\r\n"),
        (b"?", b"<Idle|MPos:1.500,0.000,-2.000|FS:0,0>\r\n"),
    ]
    ser = ScriptedSerial(script)
    st = GrblStage(ser, timeout_s=0.5)
    assert st.connect() == "Grbl 1.1h"
    # drain() discards the stray oks of the wake-up lines before the status query
    pos = st.move_to(x=1.5, z=-2.0, feed=300)
    np.testing.assert_allclose(pos, [1.5, 0, -2.0])
    assert not ser.script


def test_grbl_error_carries_meaning():
    script = [(b"\r\n\r\n", BANNER), (b"?", b"<Idle|MPos:0.000,0.000,0.000>\r\n"),
              (b"G21 G90\n", b"error:20\r\n")]
    with pytest.raises(GrblError, match=r"error:20 \(unsupported command.*'G21 G90'"):
        GrblStage(ScriptedSerial(script), timeout_s=0.3).connect()


def test_grbl_alarm_mid_move_raises_with_meaning():
    script = [(b"\r\n\r\n", BANNER), (b"?", b"<Idle|MPos:0.000,0.000,0.000>\r\n"),
              (b"G21 G90\n", b"ok\r\n"), (b"?", b"<Idle|MPos:0.000,0.000,0.000>\r\n"),
              (b"?", b"<Idle|MPos:0.000,0.000,0.000>\r\n"),
              (b"G1 X5.000 F600\n", b"ok\r\n"), (b"G4 P0\n", b"ALARM:1\r\n")]
    st = GrblStage(ScriptedSerial(script), timeout_s=0.3)
    st.connect()
    with pytest.raises(StageAlarm, match=r"ALARM:1 \(hard limit"):
        st.move_to(x=5)


def test_grbl_soft_reset_provokes_banner():
    script = [(b"\r\n\r\n", b""), (b"\x18", BANNER), (b"?", b"<Idle|MPos:0.000,0.000,0.000>\r\n"),
              (b"G21 G90\n", b"ok\r\n"), (b"?", b"<Idle|MPos:0.000,0.000,0.000>\r\n")]
    ser = ScriptedSerial(script)
    GrblStage(ser, timeout_s=0.2).connect()
    assert not ser.script


def test_grbl_no_banner_is_a_timeout_naming_port_and_baud():
    ser = ScriptedSerial([(b"\r\n\r\n", b"\x00\xff garbage\r\n"), (b"\x18", b"")])
    with pytest.raises(StageTimeout, match=r"no GRBL banner .* at 9600 baud.*check \[stage\] port and baudrate"):
        GrblStage(ser, baudrate=9600, timeout_s=0.1).connect()


def test_grbl_refuses_target_outside_limits_before_sending():
    ser = ScriptedSerial([])
    st = GrblStage(ser, limits_mm=[[0, 10], [0, 10], [-5, 5]])
    st._ser, st._io = ser, object()   # "connected": any write would fail the script
    with pytest.raises(LimitError, match=r"Z=6.000 mm is outside the soft limits \[-5, 5\]"):
        st.move_to(z=6)
    assert ser.written == b""


def test_grbl_stop_sends_hold_then_reset():
    script = [(b"\r\n\r\n", BANNER), (b"?", b"<Idle|MPos:0.000,0.000,0.000>\r\n"),
              (b"G21 G90\n", b"ok\r\n"), (b"?", b"<Idle|MPos:0.000,0.000,0.000>\r\n"),
              (b"!", b""), (b"\x18", b"")]
    ser = ScriptedSerial(script)
    st = GrblStage(ser, timeout_s=0.3)
    st.connect()
    st.stop()
    assert not ser.script


@pytest.fixture
def fake_grbl():
    fakes = []

    def make(**kw):
        f = FakeGrbl(**kw)
        fakes.append(f)
        return f, f.serve_pty()
    yield make
    for f in fakes:
        f.close()


def test_grbl_session_against_fake_over_pty(fake_grbl):
    fake, path = fake_grbl(start_in_alarm=True)
    with GrblStage(path, timeout_s=2.0, limits_mm=[[-5, 50], [-5, 50], [-10, 10]]) as st:
        assert st.version.startswith("1.1")
        for target in ([3.0, 4.0, 0.0], [3.0, 4.0, 1.25], [10.0, 0.5, -2.0]):
            pos = st.move_to(*target, feed=1200)
            np.testing.assert_allclose(pos, target, atol=1e-3)
            np.testing.assert_allclose(fake.pos, target, atol=1e-9)   # it really moved there
    assert [ln for ln in fake.lines if ln][:4] == ["$X", "G21G90", "G1X3.000Y4.000Z0.000F1200", "G4P0"]


def test_grbl_garbled_lines_are_skipped_not_believed(fake_grbl, caplog):
    fake, path = fake_grbl(garble_status=3)
    with caplog.at_level(logging.WARNING, logger="stage.grbl"):
        with GrblStage(path, timeout_s=2.0) as st:
            pos = st.move_to(1.0, 2.0, 0.0)
    np.testing.assert_allclose(pos, [1, 2, 0], atol=1e-3)       # never 999
    assert any("garbled" in r.message for r in caplog.records)


def test_grbl_silence_is_a_timeout_naming_the_command(fake_grbl):
    fake, path = fake_grbl(silent_after_moves=1)
    with GrblStage(path, timeout_s=0.3) as st:
        st.move_to(1, 1, 0)
        with pytest.raises(StageTimeout, match="G1 X2.000"):
            st.move_to(2, 2, 0)


def test_grbl_vanished_port_is_a_disconnect(fake_grbl):
    fake, path = fake_grbl(disconnect_after_moves=1)
    with GrblStage(path, timeout_s=0.5) as st:
        st.move_to(1, 1, 0)
        with pytest.raises((StageDisconnected, StageTimeout)):
            st.move_to(2, 2, 0)


def test_grbl_alarm_from_fake(fake_grbl):
    fake, path = fake_grbl(alarm_after_moves=1)
    with GrblStage(path, timeout_s=1.0) as st:
        st.move_to(1, 1, 0)
        with pytest.raises(StageAlarm, match="ALARM:1"):
            st.move_to(2, 2, 0)


def test_grbl_stop_mid_move_holds_and_resets(fake_grbl):
    fake, path = fake_grbl(speed_scale=0.5)
    st = GrblStage(path, timeout_s=5.0)
    st.connect()
    raised = []

    def move():
        try:
            st.move_to(40, 0, 0, 600)
        except Exception as exc:   # collected for the assertion below
            raised.append(exc)
    t = threading.Thread(target=move)
    t.start()
    time.sleep(0.3)
    st.stop()
    t.join(5)
    # the reset's banner mid-move tells the waiting driver the controller was reset
    assert len(raised) == 1 and isinstance(raised[0], StageError) and "reset" in str(raised[0])
    assert b"!" in fake.rx and fake.rx.index(b"!") < fake.rx.index(b"\x18")
    # held to a stop first, so the reset keeps position (no ALARM:3) and clears the queue
    assert fake.state == "Idle" and not fake._motion
    assert 0 < fake.pos[0] < 40
    st.close()


def test_wrong_port_names_the_port():
    with pytest.raises(StageDisconnected, match=r"cannot open stage port '/dev/nonexistent-tty'"):
        GrblStage("/dev/nonexistent-tty").connect()


# -- LC3 -------------------------------------------------------------------------------

def test_lc3_exact_bytes():
    script = [(b"ID\n", b"LC3 2.1\n"), (b"READ\n", b"0.125 -0.5 1e-3\n"), (b"READ\n", b"1 2 3\n"),
              (b"TARE\n", b"OK\n")]
    ser = ScriptedSerial(script)
    lc = Lc3LoadCells(ser, gains=(1.0, 2.0, 1.0))
    assert lc.connect() == "LC3 2.1" and lc.firmware == "2.1"
    np.testing.assert_allclose(lc.read(2), [[0.125, -1.0, 1e-3], [1, 4, 3]])
    lc.tare()
    assert not ser.script


@pytest.mark.parametrize("reply, match", [
    (b"1.0 2.0\n", "3 fields, got 2: raw '1.0 2.0'"),
    (b"1.0 x 2.0\n", "non-number: raw '1.0 x 2.0'"),
    (b"1.0 nan 2.0\n", "not finite: raw '1.0 nan 2.0'"),
    (b"ERR overload\n", "refused 'READ': overload"),
])
def test_lc3_strict_parsing_carries_raw_line(reply, match):
    lc = Lc3LoadCells(ScriptedSerial([(b"ID\n", b"LC3 1\n"), (b"READ\n", reply)]))
    lc.connect()
    with pytest.raises(LoadCellError, match=match):
        lc.read(1)


def test_lc3_wrong_device_and_timeout():
    with pytest.raises(LoadCellError, match="answered 'Grbl 1.1h' to 'ID'"):
        Lc3LoadCells(ScriptedSerial([(b"ID\n", b"Grbl 1.1h\n")])).connect()
    with pytest.raises(LoadCellError, match="no reply from LC3 .* to 'ID' within 0.1 s"):
        Lc3LoadCells(ScriptedSerial([(b"ID\n", b"")]), timeout_s=0.1).connect()


def test_lc3_against_fake_over_pty():
    with FakeLc3(source=(0.5, -0.25, 0.125)) as fake:
        path = fake.serve_pty()
        with Lc3LoadCells(path) as lc:
            np.testing.assert_allclose(lc.read(3), np.tile([0.5, -0.25, 0.125], (3, 1)), atol=1e-5)
            lc.tare()
            np.testing.assert_allclose(lc.read(1), [[0, 0, 0]], atol=1e-5)
    assert fake.lines == ["ID", "READ", "READ", "READ", "TARE", "READ"]


def test_lc3_over_tcp_url():
    with FakeLc3(source=(1, 2, 3)) as fake:
        url = fake.serve_tcp()
        with Lc3LoadCells(url) as lc:
            np.testing.assert_allclose(lc.read(1), [[1, 2, 3]])


def test_grbl_home_mode_sends_dollar_h(fake_grbl):
    fake, path = fake_grbl(start_in_alarm=True)
    fake.pos[:] = [5.0, 5.0, 0.0]
    with GrblStage(path, timeout_s=2.0, home="home") as st:
        np.testing.assert_allclose(st.position(), [0, 0, 0], atol=1e-9)
    assert "$H" in fake.lines and "$X" not in fake.lines


def test_grbl_error_for_gcode_in_alarm_from_fake(fake_grbl):
    fake, path = fake_grbl()
    with GrblStage(path, timeout_s=1.0) as st:
        fake.state = "Alarm"
        with pytest.raises(GrblError, match=r"error:9 \(G-code lock"):
            st._command("G1 X1 F100")


def test_grbl_positions_are_work_coordinates():
    script = [(b"\r\n\r\n", BANNER), (b"?", b"<Idle|MPos:10.000,20.000,-5.000|FS:0,0|WCO:10.000,20.000,-5.000>\r\n"),
              (b"G21 G90\n", b"ok\r\n"), (b"?", b"<Idle|MPos:10.000,20.000,-5.000|FS:0,0>\r\n"),
              (b"?", b"<Idle|WPos:0.000,0.000,0.000|FS:0,0>\r\n"),
              (b"G1 X1.000 F600\n", b"ok\r\n"), (b"G4 P0\n", b"ok\r\n"),
              (b"?", b"<Idle|MPos:11.000,20.000,-5.000|FS:0,0>\r\n")]
    st = GrblStage(ScriptedSerial(script), timeout_s=0.3)
    st.connect()
    np.testing.assert_allclose(st.move_to(x=1.0), [1.0, 0.0, 0.0])

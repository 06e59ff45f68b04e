"""GRBL and LC3 drivers: exact byte exchanges, and sessions against the protocol fakes."""
import threading
import time

import numpy as np
import pytest

from stage import GrblStage, Lc3LoadCells
from stage.errors import (GrblError, LimitError, LoadCellError, StageAlarm, StageDisconnected, StageError,
                          StageTimeout)
from stage.testing import FakeGrbl, FakeLc3, LineFaults
from tests.scripted import ScriptedSerial

BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"


SETTINGS = b"$110=1500.000\r\n$111=1500.000\r\n$112=600.000\r\n$120=200.000\r\n$121=200.000\r\n$122=100.000\r\nok\r\n"
IDLE0 = b"<Idle|MPos:0.000,0.000,0.000|FS:0,0>\r\n"


def connect_script(state=b"Idle"):
    """The exchange of a connect: banner, status, (unlock), settings, modes, status."""
    script = [(b"\r\n\r\n", BANNER + b"ok\r\nok\r\n"), (b"?", b"<" + state + b"|MPos:0.000,0.000,0.000|FS:0,0>\r\n")]
    if state == b"Alarm":
        script.append((b"$X\n", b"[MSG:Caution: Unlocked]\r\nok\r\n"))
    # the settings are read until they come the same twice
    return script + [(b"$$\n", SETTINGS), (b"$$\n", SETTINGS), (b"G21 G90\n", b"ok\r\n"), (b"?", IDLE0)]


def test_grbl_connect_and_move_exact_bytes():
    script = connect_script(b"Alarm") + [
        (b"?", IDLE0), (b"?", IDLE0),                         # where the move starts: two reports agree
        (b"G1 X1.500 Z-2.000 F300\n", b"ok\r\n"),
        (b"?", b"<Run|MPos:0.700,0.000,-0.900|FS:300,0>\r\n"),
        (b"?", b"<Idle|MPos:1.500,0.000,-2.000|FS:0,0>\r\n"),
        (b"?", b"<Idle|MPos:1.500,0.000,-2.000|FS:0,0>\r\n"),   # arrival needs two reports in a row
    ]
    ser = ScriptedSerial(script)
    st = GrblStage(ser, timeout_s=0.5, poll_s=0.001)
    assert st.connect() == "Grbl 1.1h"
    # the controller's own rates and accelerations replace the default motion model
    assert st.motion.max_rate_mm_min == (1500.0, 1500.0, 600.0) and st.motion.accel_mm_s2 == (200.0, 200.0, 100.0)
    pos = st.move_to(x=1.5, z=-2.0, feed=300)
    np.testing.assert_allclose(pos, [1.5, 0, -2.0])
    assert not ser.script


def test_grbl_settings_set_the_motion_model_and_are_described():
    s = SETTINGS.replace(b"$112=600.000", b"$112=300.000").replace(b"$122=100.000", b"$122=25.000")
    garbled = s.replace(b"$112=300.000", b"$112=3000.000")          # a digit added on the line
    script = [(b"\r\n\r\n", BANNER), (b"?", IDLE0), (b"$$\n", b"$100=800.000\r\n" + garbled),
              (b"$$\n", b"$100=800.000\r\n" + s.replace(b"$120=200.000\r\n", b"$12\xff=200.000\r\n")),
              (b"$$\n", b"$100=800.000\r\n" + s),
              (b"G21 G90\n", b"ok\r\n"), (b"?", IDLE0)]
    st = GrblStage(ScriptedSerial(script), timeout_s=0.5)
    st.connect()
    # the garbled value and the garbled line are outvoted: the settings that came twice
    assert st.settings[100] == 800.0 and st.motion.max_rate_mm_min[2] == 300.0 and st.motion.accel_mm_s2[2] == 25.0
    assert st.motion.accel_mm_s2[0] == 200.0
    lines = st.describe_settings()
    assert "$100 = 800 (X steps/mm)" in lines and "$122 = 25 (Z accel mm/s^2)" in lines


def test_grbl_garbled_and_lost_status_reports_are_asked_again():
    script = connect_script() + [
        (b"?", b"<Idle|MPos:0.000,0.000,0.000FS:0,0>\r\n"),    # a '|' lost: asked again at once
        (b"?", IDLE0), (b"?", IDLE0),
        (b"G1 X5.000 F600\n", b"ok\r\n"),
        (b"?", b""),                                           # no report at all: asked again
        (b"?", b"<Idle<MPos:5.000,0.000,0.000|FS:0,0>\r\n"),
        (b"?", b"<Idle|MPos:5.000,0.000,0.000|FS:0,0>\r\n"),
        (b"?", b"<Idle|MPos:5.000,0.000,0.000|FS:0,0>\r\n"),
    ]
    ser = ScriptedSerial(script)
    st = GrblStage(ser, timeout_s=1.0, status_wait_s=0.05, poll_s=0.001)
    st.connect()
    np.testing.assert_allclose(st.move_to(x=5.0), [5, 0, 0])
    assert not ser.script
    assert st.stats["garbled_status"] == 2 and st.stats["status_reasked"] == 3


def test_grbl_a_wrong_digit_cannot_fake_an_arrival():
    """A report garbled into another valid-looking one is outvoted by the next report."""
    script = connect_script() + [
        (b"?", IDLE0), (b"?", IDLE0), (b"G1 X5.000 F600\n", b"ok\r\n"),
        (b"?", b"<Idle|MPos:5.000,0.000,0.000|FS:0,0>\r\n"),    # a '2' read as '5'...
        (b"?", b"<Run|MPos:2.000,0.000,0.000|FS:600,0>\r\n"),   # ... the truth
        (b"?", b"<Idle|MPos:5.000,0.000,0.000|FS:0,0>\r\n"),
        (b"?", b"<Idle|MPos:5.000,0.000,0.000|FS:0,0>\r\n"),
    ]
    ser = ScriptedSerial(script)
    st = GrblStage(ser, timeout_s=1.0, poll_s=0.001)
    st.connect()
    st.move_to(x=5.0)
    assert not ser.script      # it asked until two reports agreed


def test_grbl_lost_ok_is_sent_again():
    script = connect_script() + [
        (b"?", IDLE0), (b"?", IDLE0),
        (b"G1 X1.000 F600\n", b""),                           # the 'ok' is lost...
        (b"G1 X1.000 F600\n", b"ok\r\n"),                    # ... so the (absolute) move is re-sent
        (b"?", b"<Idle|MPos:1.000,0.000,0.000|FS:0,0>\r\n"),
        (b"?", b"<Idle|MPos:1.000,0.000,0.000|FS:0,0>\r\n"),
    ]
    ser = ScriptedSerial(script)
    st = GrblStage(ser, timeout_s=0.4, retries=3)
    st.connect()
    st.move_to(x=1.0)
    assert not ser.script and st.stats["resent"] == 1


def test_grbl_a_late_reply_is_not_taken_for_the_next_lines():
    # the first 'G21' gets no reply in its time and is sent again; the late reply and the
    # second's both come: the next line must wait for its own 'ok', not take the spare one
    script = connect_script() + [
        (b"G21\n", b""), (b"G21\n", b"ok\r\nok\r\n"),   # the late one, and the second's
        (b"G90\n", b"error:20\r\n"),                      # G90's own answer is an error
    ]
    st = GrblStage(ScriptedSerial(script), timeout_s=0.4, retries=1, status_wait_s=0.05)
    st.connect()
    st._command("G21")
    with pytest.raises(GrblError, match="error:20"):
        st._command("G90")
    assert st.stats["late_reply_taken"] == 1


def test_grbl_guarded_move_keeps_its_lookahead_queued_and_waits_out_the_cancel():
    # at 600 mm/min (10 mm/s) along X (200 mm/s^2): jogs of 20 ms of travel (0.2 mm), and
    # queued ahead of the last report no more than 50 ms of travel plus the stopping
    # distance, 0.5 + 0.25 = 0.75 mm
    script = connect_script() + [
        (b"?", IDLE0), (b"?", IDLE0),
        (b"$J=G90 G21 X0.200 F600\n", b"ok\r\n"), (b"$J=G90 G21 X0.400 F600\n", b"ok\r\n"),
        (b"$J=G90 G21 X0.600 F600\n", b"ok\r\n"), (b"$J=G90 G21 X0.800 F600\n", b"ok\r\n"),
        (b"?", b"<Jog|MPos:0.300,0.000,0.000|FS:600,0>\r\n"),
        (b"$J=G90 G21 X1.000 F600\n", b"ok\r\n"), (b"$J=G90 G21 X1.200 F600\n", b"ok\r\n"),   # 0.9 mm: enough
        (b"?", b"<Jog|MPos:0.700,0.000,0.000|FS:600,0|WCO:0.000,0.000,0.000>\r\n"),
        (b"\x85", b""),                                        # the monitor said stop
        # the firmware runs its prepared segments on, still 'Jog', then decelerates
        (b"?", b"<Jog|MPos:0.950,0.000,0.000|FS:600,0|Ov:100,100,100>\r\n"),
        (b"?", b"<Jog|MPos:1.080,0.000,0.000|FS:300,0>\r\n"),
        (b"?", b"<Idle|MPos:1.100,0.000,0.000|FS:0,0>\r\n"),
        (b"?", b"<Idle|MPos:1.100,0.000,0.000|FS:0,0>\r\n"),
    ]
    ser = ScriptedSerial(script)
    st = GrblStage(ser, timeout_s=1.0, poll_s=0.01)
    st.connect()
    seen = []
    res = st.guarded_move(x=3.0, feed=600, monitor=lambda p: seen.append(p[0]) or p[0] > 0.6)
    assert res.stopped and res.position[0] == pytest.approx(1.1)
    # the monitor sees each report's position, carried forward by the jog's velocity to the
    # moment of its reading (the first report has no velocity yet); and then the reports of
    # the stage coming to rest, as they are
    assert len(seen) == 4 and seen[0] == 0.3 and seen[1] >= 0.7 and seen[2:] == [0.95, 1.08]
    assert not ser.script and st.traffic["jog cancels"] == 1 and st.traffic["lines sent"] == 6 + 3   # and $$ twice, G21 G90


def _jog(x):
    return f"$J=G90 G21 X{x:.3f} Y0.000 Z0.000 F600\n".encode()


def test_grbl_follow_path_streams_jogs_by_time_ahead_and_reports_every_position():
    # segments of 0.4 mm at 600 mm/min (40 ms each), kept ahead_s = 0.1 s plus the time to
    # stop from the last jog's feed (10 mm/s at the lowest acceleration, 100 mm/s^2: 50 ms)
    # ahead of the last report: four before the first report, two more once it says 0.6 mm
    script = connect_script() + [
        (b"?", IDLE0), (b"?", IDLE0),
        (_jog(0.4), b"ok\r\n"), (_jog(0.8), b"ok\r\n"), (_jog(1.2), b"ok\r\n"), (_jog(1.6), b"ok\r\n"),
        (b"?", b"<Jog|MPos:0.600,0.000,0.000|FS:600,0>\r\n"),
        (_jog(2.0), b"ok\r\n"), (_jog(2.4), b"ok\r\n"),
        (b"?", b"<Jog|MPos:1.200,0.000,0.000|FS:600,0>\r\n"),
        (b"?", b"<Idle|MPos:2.400,0.000,0.000|FS:0,0>\r\n"),
        (b"?", b"<Idle|MPos:2.400,0.000,0.000|FS:0,0>\r\n"),
    ]
    ser = ScriptedSerial(script)
    st = GrblStage(ser, timeout_s=1.0, poll_s=0.001)
    st.connect()
    pulled, seen = [], []

    def batches():              # pulled lazily: the second only once the stage needs it
        for k in (0, 1):
            pulled.append(len(ser.script))
            yield np.column_stack([0.4 * np.arange(3 * k + 1, 3 * k + 4), np.zeros(3), np.zeros(3)]), 600.0

    res = st.follow_path(batches(), monitor=lambda t, p, unc: seen.append((t, p[0], unc)) or False, ahead_s=0.1)
    assert not ser.script and not res.stopped
    np.testing.assert_allclose(res.position, [2.4, 0, 0]) and np.testing.assert_allclose(res.end, [2.4, 0, 0])
    assert pulled[1] < pulled[0]       # the second batch was asked for after the first was sent
    t, x, unc = zip(*seen)
    assert x == (0.6, 1.2, 2.4, 2.4) and np.all(np.diff(t) > 0) and all(0 <= u < 0.03 for u in unc)
    np.testing.assert_allclose(res.track_position[:, 0], x) and np.testing.assert_allclose(res.track_t, t)


def test_grbl_follow_path_stops_on_the_monitor_and_refuses_a_point_beyond_the_limits():
    script = connect_script() + [
        (b"?", IDLE0), (b"?", IDLE0),
        (_jog(0.4), b"ok\r\n"), (_jog(0.8), b"ok\r\n"), (_jog(1.2), b"ok\r\n"), (_jog(1.6), b"ok\r\n"),
        (b"?", b"<Jog|MPos:0.600,0.000,0.000|FS:600,0>\r\n"),
        (b"\x85", b""),                       # the monitor said stop
        (b"?", b"<Jog|MPos:0.900,0.000,0.000|FS:600,0>\r\n"),
        (b"?", b"<Idle|MPos:1.000,0.000,0.000|FS:0,0>\r\n"),
        (b"?", b"<Idle|MPos:1.000,0.000,0.000|FS:0,0>\r\n"),
    ]
    ser = ScriptedSerial(script)
    st = GrblStage(ser, timeout_s=1.0, poll_s=0.001)
    st.connect()
    seen = []
    path = [(np.column_stack([0.4 * np.arange(1, 7), np.zeros(6), np.zeros(6)]), 600.0)]
    res = st.follow_path(path, monitor=lambda t, p, unc: seen.append(p[0]) or True, ahead_s=0.1)
    # the run-on's reports reach the monitor too, as they come (its answers no longer matter)
    assert res.stopped and res.position[0] == pytest.approx(1.0) and seen == [0.6, 0.9]
    assert not ser.script and st.traffic["jog cancels"] == 1


def test_grbl_follow_path_refuses_a_point_beyond_the_soft_limits_before_sending_it():
    # the first batch goes; the second holds a point outside: refused as it is pulled,
    # before any of its jogs is written (the script has no room for one)
    ser = ScriptedSerial(connect_script() + [(b"?", IDLE0), (b"?", IDLE0), (_jog(0.4), b"ok\r\n")])
    st = GrblStage(ser, timeout_s=1.0, poll_s=0.001)
    st.connect()
    path = [(np.array([[0.4, 0.0, 0.0]]), 600.0), (np.array([[0.8, 0.0, 0.0], [500.0, 0.0, 0.0]]), 600.0)]
    with pytest.raises(LimitError, match="X=500.000 mm is outside the soft limits"):
        st.follow_path(path, monitor=lambda t, p, unc: False)
    assert not ser.script


def test_grbl_a_controller_stuck_idle_is_reset_and_the_path_goes_on_at_its_override():
    """Seen on the firmware's PC build at 50 % feed override: its steppers stopped mid-jog,
    it reported Idle short of the target and answered every re-sent jog ``ok`` without
    moving. Two resends, then a soft reset (idle: the position kept), the rest of the path
    again, and the feed override, which the reset puts back to 100 %, restored."""
    with FakeGrbl(speed_scale=1.0, freeze_after_moves=3) as fake:
        with GrblStage(fake.serve_pty(), timeout_s=2.0, poll_s=0.005) as st:
            for b in b"\x92" * 5:              # 50 %, as a person at the machine sets it
                fake.feed(bytes([b]))
            st.move_to(x=0.5, feed=600)
            res = st.guarded_move(x=3.0, feed=600, monitor=lambda p: False)
            assert not res.stopped and res.position[0] == pytest.approx(3.0, abs=0.01)
            assert st.stats["move_resent"] == 2 and st.stats["reset_recovery"] == 1
            assert fake.feed_override == 50 and st.feed_override == 50
            assert fake.rx.count(b"\x18") == 1


def test_grbl_a_g1_move_the_stuck_controller_ignores_is_sent_again_after_a_reset():
    # seen too on the firmware at 50 %: 'G1 Z8.034 F600' accepted twice, Idle, not moved
    with FakeGrbl(speed_scale=1.0, freeze_after_moves=1) as fake:
        with GrblStage(fake.serve_pty(), timeout_s=2.0, poll_s=0.005) as st:
            st.move_to(x=0.5, feed=600)
            np.testing.assert_allclose(st.move_to(x=1.0, z=-0.5, feed=600), [1.0, 0.0, -0.5], atol=1e-3)
            assert st.stats["move_resent"] == 1 and st.stats["reset_recovery"] == 1


def test_grbl_a_controller_that_stands_still_after_a_reset_too_is_a_fault_not_a_wait():
    with FakeGrbl(speed_scale=1.0, freeze_after_moves=3, freeze_survives_reset=True) as fake:
        with GrblStage(fake.serve_pty(), timeout_s=2.0, poll_s=0.005) as st:
            t0 = time.monotonic()
            with pytest.raises(StageError, match=r"idle at .* short, while jogging to \[3.0, 0.0, 0.0\]: the "
                               r"controller accepted .* twice more, and again after a soft reset, and did not move"):
                st.guarded_move(x=3.0, feed=600, monitor=lambda p: False)
            assert time.monotonic() - t0 < 5.0 and st.stats["move_resent"] == 4


def test_grbl_a_line_that_arrived_garbled_is_sent_once_more_and_a_real_error_is_not():
    # seen on the firmware at 50 %: a jog answered error:9 (G-code lock), which GRBL says
    # of a line it took for G-code while jogging: '$J=...' that lost its '$' on the way
    jog = b"$J=G90 G21 Z8.616 F600\n"
    ser = ScriptedSerial(connect_script() + [(jog, b"error:9\r\n"), (jog, b"ok\r\n")])
    st = GrblStage(ser, timeout_s=1.0)
    st.connect()
    st._command(jog.decode().strip())
    assert not ser.script and st.stats["resent_after_error"] == 1
    # the same answer twice is the controller's own; and a real refusal is never re-sent
    ser = ScriptedSerial(connect_script() + [(jog, b"error:9\r\n"), (jog, b"error:9\r\n")])
    st = GrblStage(ser, timeout_s=1.0)
    st.connect()
    with pytest.raises(GrblError, match="error:9"):
        st._command(jog.decode().strip())
    ser = ScriptedSerial(connect_script() + [(jog, b"error:15\r\n")])
    st = GrblStage(ser, timeout_s=1.0)
    st.connect()
    with pytest.raises(GrblError, match="error:15"):
        st._command(jog.decode().strip())
    assert not ser.script


def test_grbl_reach_is_the_reading_the_prepared_segments_and_the_deceleration():
    st = GrblStage(ScriptedSerial([]), poll_s=0.01, prepared_s=0.06)
    st._pos = np.zeros(3)
    v, a = 150 / 60, 100.0            # the ramp's feed (mm/s), the Z acceleration
    assert st.reach_mm(z=5.0, feed=150) == pytest.approx(v * (0.01 + 0.06) + v * v / (2 * a))
    assert st.reach_mm(z=0.0, feed=150) == 0.0


def test_grbl_guarded_move_never_jogs_far_ahead_of_a_stalled_monitor(inline_grbl):
    """A monitor that stalls (a load-cell reply lost and asked again) leaves the stage
    stopped within the lookahead of where it last looked."""
    fake, path = inline_grbl(speed_scale=1.0)
    with GrblStage(path, timeout_s=2.0, poll_s=0.01) as st:
        seen = []

        def slow(p):
            seen.append(p[2])
            if len(seen) == 3:
                fake.clock.sleep(1.0)      # 1 s blind: at 5 mm/s an unsegmented jog would go 5 mm on
                fake.tick()
                seen.append(float(fake.pos[2]))
            return len(seen) > 4
        st.guarded_move(z=20.0, feed=300, monitor=slow)
    ahead = 5.0 * 0.05 + 5.0 ** 2 / (2 * 100.0)      # 0.375 mm
    assert seen[3] - seen[2] <= ahead + 0.1


def test_grbl_guarded_move_reaches_its_target_when_nothing_stops_it():
    script = connect_script() + [
        (b"?", IDLE0), (b"?", IDLE0), (b"$J=G90 G21 X0.200 F600\n", b"ok\r\n"),
        (b"?", b"<Idle|MPos:0.200,0.000,0.000|FS:0,0>\r\n"), (b"?", b"<Idle|MPos:0.200,0.000,0.000|FS:0,0>\r\n"),
    ]
    st = GrblStage(ScriptedSerial(script), timeout_s=1.0, poll_s=0.2)   # one 0.2 mm segment covers it
    st.connect()
    res = st.guarded_move(x=0.2, monitor=lambda p: False)
    assert not res.stopped and res.position[0] == 0.2


def test_grbl_error_carries_meaning():
    script = [(b"\r\n\r\n", BANNER), (b"?", IDLE0), (b"$$\n", SETTINGS), (b"$$\n", SETTINGS),
              (b"G21 G90\n", b"error:20\r\n")]
    with pytest.raises(GrblError, match=r"error:20 \(unsupported command.*'G21 G90'"):
        GrblStage(ScriptedSerial(script), timeout_s=0.3).connect()


def test_grbl_alarm_mid_move_raises_with_meaning():
    script = connect_script() + [(b"?", IDLE0), (b"?", IDLE0), (b"G1 X5.000 F600\n", b"ok\r\n"),
                                 (b"?", b"ALARM:1\r\n<Alarm|MPos:1.000,0.000,0.000|FS:0,0>\r\n")]
    st = GrblStage(ScriptedSerial(script), timeout_s=0.3)
    st.connect()
    with pytest.raises(StageAlarm, match=r"ALARM:1 \(hard limit"):
        st.move_to(x=5)


def test_grbl_soft_reset_provokes_banner():
    script = [(b"\r\n\r\n", b""), (b"\x18", BANNER)] + connect_script()[1:]
    ser = ScriptedSerial(script)
    GrblStage(ser, timeout_s=0.2).connect()
    assert not ser.script


def test_grbl_refuses_target_outside_limits_before_sending():
    ser = ScriptedSerial([])
    st = GrblStage(ser, limits_mm=[[0, 10], [0, 10], [-5, 5]])
    st._ser, st._io = ser, object()   # "connected": any write would fail the script
    with pytest.raises(LimitError, match=r"Z=6.000 mm is outside the soft limits \[-5, 5\]"):
        st.move_to(z=6)
    assert ser.written == b""


def test_grbl_stop_cancels_holds_resets_and_the_next_command_reinitialises():
    script = connect_script() + [
        (b"\x85!", b""),                                       # stop(): jog cancel + hold,
        (b"?", b"<Hold:1|MPos:0.000,0.000,0.000|FS:0,0>\r\n"),  # waits until the hold is complete
        (b"?", b"<Hold:0|MPos:0.000,0.000,0.000|FS:0,0>\r\n"),
        (b"\x18", BANNER),                                     # then resets
    ] + connect_script()[1:] + [                               # the next command brings GRBL back first
        (b"?", IDLE0), (b"?", IDLE0)]
    ser = ScriptedSerial(script)
    st = GrblStage(ser, timeout_s=0.3)
    st.connect()
    st.stop()
    np.testing.assert_allclose(st.position(), [0, 0, 0])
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


@pytest.fixture
def inline_grbl(monkeypatch):
    """make(**kw) -> (a FakeGrbl on a simulated clock, its InlinePort): the driver given the
    port talks to it in this thread, its time (stage.grbl's, stage._serial's) the clock's,
    so what the session does never depends on the machine's load (tests.helpers.inline_bench
    for whole scans). The clock is ``fake.clock``."""
    import importlib

    from stage.testing import VirtualClock
    clock = VirtualClock()
    for name in ("stage.grbl", "stage._serial", "stage.base"):
        monkeypatch.setattr(importlib.import_module(name), "time", clock.module())

    def make(**kw):
        f = FakeGrbl(clock=clock, **kw)
        return f, f.serve_inline()
    return make


def test_grbl_session_against_fake_over_pty(fake_grbl):
    fake, path = fake_grbl(start_in_alarm=True)
    with GrblStage(path, timeout_s=2.0, limits_mm=[[-5, 50], [-5, 50], [-10, 10]]) as st:
        assert st.version.startswith("1.1")
        for target in ([3.0, 4.0, 0.0], [3.0, 4.0, 1.25], [10.0, 0.5, -2.0]):
            pos = st.move_to(*target, feed=1200)
            np.testing.assert_allclose(pos, target, atol=1e-3)
            np.testing.assert_allclose(fake.pos, target, atol=1e-9)   # it really moved there
    assert [ln for ln in fake.lines if ln][:5] == ["$X", "$$", "$$", "G21G90", "G1X3.000Y4.000Z0.000F1200"]


def test_grbl_garbled_lines_are_skipped_not_believed(fake_grbl):
    fake, path = fake_grbl(garble_status=3)
    with GrblStage(path, timeout_s=2.0) as st:
        pos = st.move_to(1.0, 2.0, 0.0)
    np.testing.assert_allclose(pos, [1, 2, 0], atol=1e-3)       # never 999
    assert st.stats["garbled_status"] >= 3


@pytest.mark.parametrize("seed", [1, 2])
def test_grbl_session_survives_a_noisy_line(fake_grbl, seed):
    """10 % of status reports garbled, 5 % lost, 2 % late, replies garbled and lost too:
    every move still arrives, every jog still stops where its monitor said."""
    faults = LineFaults(garble=0.10, drop=0.05, late=0.02, late_s=0.1, kinds=("status",), seed=seed)
    fake, path = fake_grbl(speed_scale=3.0, faults=faults)
    rng = np.random.default_rng(seed)
    with GrblStage(path, timeout_s=2.0, limits_mm=[[-5, 50], [-5, 50], [-10, 10]], poll_s=0.005) as st:
        for target in np.round(rng.uniform(0, 5, (15, 3)), 3):
            np.testing.assert_allclose(st.move_to(*target, feed=1200), target, atol=1e-3)
            np.testing.assert_allclose(fake.pos, target, atol=1e-9)
            res = st.guarded_move(z=target[2] + 2.0, feed=120, monitor=lambda p, z0=target[2]: p[2] > z0 + 0.5)
            # the monitor is given the position extrapolated to when its reading is taken
            # (the report's velocity): on a loaded machine that can lead the stage by up to
            # one poll period of travel (2 mm/s x 5 ms), as the failures here showed
            lead = 120.0 / 60.0 * 0.005
            assert res.stopped and target[2] + 0.5 - lead <= fake.pos[2] < target[2] + 2.0
            np.testing.assert_allclose(res.position, fake.pos, atol=1e-3)
    assert faults.counts["garbled"] > 5 and faults.counts["dropped"] > 2
    assert st.stats["status_reasked"] >= faults.counts["dropped"]


def test_grbl_lost_and_garbled_replies_are_recovered(inline_grbl):
    faults = LineFaults(garble=0.15, drop=0.10, kinds=("reply",), seed=4)
    fake, path = inline_grbl(faults=faults)
    with GrblStage(path, timeout_s=2.0, limits_mm=[[-5, 50], [-5, 50], [-10, 10]], status_wait_s=0.05) as st:
        for i in range(20):
            np.testing.assert_allclose(st.move_to(x=0.5 * i, feed=1500), [0.5 * i, 0, 0], atol=1e-3)
    assert faults.counts["garbled"] + faults.counts["dropped"] > 3 and st.stats["resent"] >= 1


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
        with pytest.raises(StageDisconnected, match="vanished"):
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
    # the move in flight fails (it is never re-sent after a stop)
    assert len(raised) == 1 and isinstance(raised[0], StageError) and "stopped" in str(raised[0])
    # stop() came from another thread while the move's own was reading: it only held the
    # motion, and left the reset to the next command
    assert b"!" in fake.rx and b"\x18" not in fake.rx
    x_stop = fake.pos[0]
    assert 0 < x_stop < 40
    # the next command waits for the hold to complete, resets (which then keeps the
    # position: no ALARM:3, the queue cleared), re-initialises the controller and moves
    end = st.move_to(z=1.0)
    # the hold ran the prepared motion on (0.06 s at 5 mm/s, here at half speed), no further
    assert x_stop <= end[0] <= x_stop + 0.6 + 0.1 and end[0] == pytest.approx(fake.pos[0], abs=1e-3)
    np.testing.assert_allclose(end[1:], [0, 1.0], atol=1e-3)
    assert fake.rx.index(b"!") < fake.rx.index(b"\x18") and b"ALARM" not in fake.tx
    assert fake.lines.count("G21G90") == 2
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
    (b"1.0 2.0\n", "3 fields, got 2 \\(raw '1.0 2.0'\\)"),
    (b"1.0 x 2.0\n", "non-number \\(raw '1.0 x 2.0'\\)"),
    (b"1.0 nan 2.0\n", "not finite \\(raw '1.0 nan 2.0'\\)"),
])
def test_lc3_bad_readings_are_asked_again_then_refused_with_the_raw_line(reply, match):
    # each bad reply: resynchronise (ID), ask again; after the retries, the last raw line
    script = [(b"ID\n", b"LC3 1\n")] + [(b"READ\n", reply), (b"ID\n", b"LC3 1\n")] * 2 + [(b"READ\n", reply)]
    ser = ScriptedSerial(script)
    lc = Lc3LoadCells(ser, retries=2)
    lc.connect()
    with pytest.raises(LoadCellError, match="no valid reply from LC3 to 'READ' in 3 attempts; last: .*" + match):
        lc.read(1)
    assert not ser.script and lc.stats["garbled"] == 3 and lc.stats["resync"] == 2


def test_lc3_err_is_the_device_answer_and_is_not_retried():
    lc = Lc3LoadCells(ScriptedSerial([(b"ID\n", b"LC3 1\n"), (b"READ\n", b"ERR overload\n")]))
    lc.connect()
    with pytest.raises(LoadCellError, match="refused 'READ': overload"):
        lc.read(1)


def test_lc3_garbled_reply_resynchronises_and_asks_again():
    script = [(b"ID\n", b"LC3 2.1\n"), (b"READ\n", b"0.1\xff5 0.2 0.3\n"),
              (b"ID\n", b"LC3 2.1\n"), (b"READ\n", b"0.125 0.25 0.5\n")]
    ser = ScriptedSerial(script)
    lc = Lc3LoadCells(ser)
    lc.connect()
    np.testing.assert_allclose(lc.read(1), [[0.125, 0.25, 0.5]])
    assert not ser.script


def test_lc3_late_reply_is_drained_not_taken_as_the_next_answer():
    """The first READ's reply comes after the driver gave up on it; the resync's ID answer
    comes after it on the line, so it is discarded and the fresh reading is taken."""
    script = [(b"ID\n", b"LC3 2.1\n"), (b"READ\n", b""),                       # late ...
              (b"ID\n", b"1.000 1.000 1.000\nLC3 2.1\n"),                      # ... it arrives before the ID answer
              (b"READ\n", b"2.000 2.000 2.000\n")]
    ser = ScriptedSerial(script)
    lc = Lc3LoadCells(ser, timeout_s=0.4)
    lc.connect()
    np.testing.assert_allclose(lc.read(1), [[2, 2, 2]])
    assert lc.stats["lost"] == 1 and lc.stats["late_discarded"] == 1


def test_lc3_wrong_device_and_timeout():
    with pytest.raises(LoadCellError, match="answered 'Grbl 1.1h' to 'ID'"):
        Lc3LoadCells(ScriptedSerial([(b"ID\n", b"Grbl 1.1h\n")])).connect()
    with pytest.raises(LoadCellError, match="no reply from LC3 .* to 'ID' within 0.1 s"):
        # asked again, with twice the wait each time, as often as fits in the timeout, no
        # more: 25 ms (a quarter of the timeout, below reply_wait_s), then 50 ms, then the rest
        silent = ScriptedSerial([(b"ID\n", b"")] * 8, may_stop_early=True)
        t0 = time.monotonic()
        try:
            Lc3LoadCells(silent, timeout_s=0.1, retries=3).connect()
        finally:
            assert 0.1 <= time.monotonic() - t0 < 0.3
            assert 2 <= 8 - len(silent.unused()) <= 4


@pytest.mark.parametrize("kind, p", [("garble", 0.2), ("drop", 0.2), ("late", 0.05)])
def test_lc3_against_a_faulty_fake_every_reading_is_fresh(kind, p):
    """Reading k is (k, 2k, 3k): a stale (late) reply taken for a fresh one would break the
    count; a garbled one that still parses breaks the 1:2:3 ratio (the protocol has no
    checksum, so those get through, and are counted)."""
    n = [0]

    def counter():
        n[0] += 1
        return (float(n[0]), 2.0 * n[0], 3.0 * n[0])
    faults = LineFaults(**{kind: p}, late_s=0.3, seed=11)
    with FakeLc3(source=counter, faults=faults) as fake:
        with Lc3LoadCells(fake.serve_pty(), timeout_s=1.0, retries=4) as lc:
            got = np.array([lc.read(1)[0] for _ in range(40)])
    hit = faults.counts[{"garble": "garbled", "drop": "dropped", "late": "late"}[kind]]
    assert hit >= 3
    intact = np.all(np.isclose(got[:, 1:], got[:, :1] * [2.0, 3.0]), axis=1)
    assert (~intact).sum() <= (hit if kind == "garble" else 0)
    k = got[intact, 0]
    assert np.all(np.diff(k) > 0) and k[-1] <= n[0]       # never an older reading after a newer one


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
    wco = b"<Idle|MPos:10.000,20.000,-5.000|FS:0,0|WCO:10.000,20.000,-5.000>\r\n"
    script = [(b"\r\n\r\n", BANNER), (b"?", wco), (b"$$\n", SETTINGS), (b"$$\n", SETTINGS), (b"G21 G90\n", b"ok\r\n"),
              (b"?", b"<Idle|MPos:10.000,20.000,-5.000|FS:0,0>\r\n"),
              (b"?", b"<Idle|WPos:0.000,0.000,0.000|FS:0,0>\r\n"),
              (b"?", b"<Idle|WPos:0.000,0.000,0.000|FS:0,0>\r\n"),
              (b"G1 X1.000 F600\n", b"ok\r\n"),
              (b"?", b"<Idle|MPos:11.000,20.000,-5.000|FS:0,0>\r\n"),
              (b"?", b"<Idle|MPos:11.000,20.000,-5.000|FS:0,0>\r\n")]
    st = GrblStage(ScriptedSerial(script), timeout_s=0.3)
    st.connect()
    np.testing.assert_allclose(st.move_to(x=1.0), [1.0, 0.0, 0.0])


class _LateWaker:
    """time.monotonic of a process on a loaded host: every look at the clock finds 0.3 s
    gone (the process was not scheduled in between)."""

    def __init__(self):
        self.t = 1000.0

    def monotonic(self):
        self.t += 0.3
        return self.t


def test_a_reply_waiting_in_the_port_counts_however_late_the_driver_wakes(monkeypatch):
    """The LC3 answers at once; the driver, woken late, looks at the clock past its
    per-try deadline before it reads. The reply in the port is taken: no try is lost, no
    resynchronisation, the reading is the device's."""
    import types

    import stage._serial
    import stage.lc3
    ser = ScriptedSerial([(b"ID\n", b"LC3 2.1\r\n"), (b"READ\n", b"0.12500 -0.25000 0.50000\r\n"),
                          (b"READ\n", b"0.12600 -0.25000 0.50000\r\n")])
    lc = Lc3LoadCells(ser, timeout_s=1.0)
    lc._ser, lc._io = ser, stage._serial.LineReader(ser, LoadCellError, LoadCellError, stage.lc3.log)
    assert lc.identify() == "LC3 2.1"
    clock = types.SimpleNamespace(monotonic=_LateWaker().monotonic)
    monkeypatch.setattr(stage._serial, "time", clock)
    monkeypatch.setattr(stage.lc3, "time", clock)
    got = lc.read(2)
    np.testing.assert_allclose(got, [[0.125, -0.25, 0.5], [0.126, -0.25, 0.5]])
    assert lc.stats.get("lost", 0) == 0 and lc.stats.get("resync", 0) == 0
    # nothing in the port at the deadline is still no reply
    quiet = stage._serial.LineReader(ScriptedSerial([]), LoadCellError, LoadCellError, stage.lc3.log)
    assert quiet.readline(clock.monotonic() - 1.0) is None

"""spy/hz: every registered kind decoded, CAN by command name, IR by field, --fields/--json, camera frames left
out of the default subscription, hz in sim time with min/max/std and a header."""

import io
import json
import threading

import pytest

from protege.hardware import can_protocol, ir_protocol
from protege.runtime.messages import IRPacket
from protege.hardware.backends.zenoh_can import frame_from_can
from protege.runtime.messages import CanFrame
from protege.console.cli import main as cli_main
from protege.runtime.messages import Clock, RobotPose
from protege.console.tools import describe, hz, spy, team_keyexprs
from protege.runtime.zconfig import client_settings, open_session

from conftest import wait_until


def test_can_frames_show_their_command_and_values():
    msg = can_protocol.encode(5, "set_input_vel", vel=1.5, torque_ff=0.0)
    kind, fields = describe(frame_from_can(msg, "s1", 12.0).encode())
    assert kind == "can_frame"
    assert (fields["node"], fields["cmd"], fields["vel"], fields["torque_ff"]) == (5, "set_input_vel", 1.5, 0.0)
    bad = CanFrame(arbitration_id=(5 << 5) | 0x1F, is_extended_id=False, dlc=0, data=b"", timestamp=0.0)
    assert "unknown command" in describe(bad.encode())[1]["undecoded"]


def test_ir_packets_show_their_fields_and_robot_status_decodes():
    packet = IRPacket(robot="tank", t_sent=1.0, sender="r", data=ir_protocol.encode_pwm(2, 1, -3, 7))
    kind, fields = describe(packet.encode())
    assert kind == "ir_packet"
    assert (fields["channel"], fields["mode"], fields["left"], fields["right"]) == (2, "pwm", -3, 7)
    assert "data" not in fields and fields["robot"] == "tank"
    from protege.runtime.messages import RobotStatus

    status = RobotStatus(robot="tank", t=1.0, state="playing", episode=2, body="tank", skill="expert", adapter="sim-ir")
    assert describe(status.encode())[0] == "robot_status"


def test_the_default_subscription_leaves_camera_frames_out():
    keys = team_keyexprs("protege/soccer")
    assert "protege/soccer/camera/*/calibration" in keys and "protege/soccer/robot/**" in keys
    assert not any(k.startswith("protege/soccer/camera/*/frame") or k == "protege/soccer/**" for k in keys)
    assert team_keyexprs("protege/soccer", camera=True) == ["protege/soccer/**"]


@pytest.mark.integration
def test_spy_json_fields_and_hz_in_sim_time(router):
    settings = client_settings(router)
    stop = threading.Event()

    def publish() -> None:  # 0.1 s of sim time per tick, as fast as the wall clock allows
        with open_session(settings) as session:
            tick = 0
            while not stop.is_set():
                tick += 1
                session.put("protege/hzt/clock", Clock(tick=tick, t=tick * 0.1, dt=0.1).encode())
                pose = RobotPose(robot="a", seq=tick, t_capture=tick * 0.1, x=0.123456789, y=0.0, theta=0.0,
                                 confidence=1.0)
                session.put("protege/hzt/robot/a/pose", pose.encode())
                stop.wait(0.004)

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    try:
        out = io.StringIO()
        assert spy(settings, team_keyexprs("protege/hzt"), count=40, duration=20, out=out, as_json=True,
                   fields=["x", "seq"]) == 40  # clocks and poses interleave: 40 samples hold poses
        lines = [json.loads(line) for line in out.getvalue().splitlines()]
        poses = [line for line in lines if line["kind"] == "robot_pose"]
        assert poses and set(poses[0]["fields"]) == {"x", "seq"} and poses[0]["key"] == "protege/hzt/robot/a/pose"

        out = io.StringIO()
        rates = hz(settings, "protege/hzt/robot/**", window=0.5, duration=20, out=out,
                   stop=_after_reports(out, 3))
        text = out.getvalue()
        assert "s of sim time (clock protege/hzt/clock)" in text and "min s" in text and "std s" in text
        assert "Hz (sim)" in text and "Hz (wall)" not in text
        assert rates["protege/hzt/robot/a/pose"] > 0
        full = _full_window_rates(text, "protege/hzt/robot/a/pose", 0.4)  # a report cut short by the stop is noisier
        assert full and all(8.0 < hz_ < 12.0 for hz_ in full), text  # 10 Hz of sim time, whatever the wall rate
        row = _full_window_rows(text, "protege/hzt/robot/a/pose", 0.4)[-1]
        # the gaps between the t_capture stamps the poses carry: one tick exactly, never 0 for a same-tick arrival
        assert abs(float(row[2]) - 0.1) < 1e-3 and abs(float(row[3]) - 0.1) < 1e-3, (row, text)
    finally:
        stop.set()
        publisher.join(timeout=10)


def _full_window_rows(text: str, key: str, min_window: float) -> list[list[str]]:
    """The row of `key` (its columns) in every report of `hz` that covered at least `min_window` s: a report cut
    short by the stop may hold a single sample, and no gap."""
    rows, window = [], 0.0
    for line in text.splitlines():
        if line.startswith("---"):
            window = float(line.split()[1])
        elif line.startswith(key) and window >= min_window:
            rows.append(line.split())
    return rows


def _full_window_rates(text: str, key: str, min_window: float) -> list[float]:
    """The Hz of `key` in every report of `hz` that covered at least `min_window` s."""
    return [float(row[1]) for row in _full_window_rows(text, key, min_window)]


def _after_reports(out: io.StringIO, n: int) -> threading.Event:
    """An event set once `out` holds `n` hz reports (so the test waits on output, not on a wall-clock window)."""
    done = threading.Event()

    def watch() -> None:
        wait_until(lambda: out.getvalue().count("--- ") >= n + 1, 30)
        done.set()

    threading.Thread(target=watch, daemon=True).start()
    return done


def test_spy_flags_parse(capsys, unreachable_router):
    assert cli_main(["spy", "--json", "--fields", "x,y", "--count", "1", "--camera"]) == 1
    err = capsys.readouterr().err
    assert "no team at the endpoints of" in err and "Traceback" not in err


def test_the_dbc_file_decodes_what_the_protocol_encodes(tmp_path):
    cantools = pytest.importorskip("cantools", reason="cantools (a test extra) reads the DBC file")
    assert cli_main(["can-dbc", "-o", str(tmp_path / "protege.dbc")]) == 0
    db = cantools.database.load_file(str(tmp_path / "protege.dbc"))
    cases = [(5, "set_input_vel", {"vel": 1.5, "torque_ff": -0.25}),
             (63, "heartbeat", {"axis_error": 3, "axis_state": 8, "flags": 2, "action": 1}),
             (0, "get_encoder_estimates", {"pos": -2.0, "vel": 0.5}), (9, "action", {"code": 0x81, "seq": 7}),
             (9, "set_axis_state", {"requested_state": 8})]
    for node, name, values in cases:
        frame = can_protocol.encode(node, name, **values)
        message = db.get_message_by_frame_id(frame.arbitration_id)
        assert message.name == f"{name}_{node}" and message.length == frame.dlc
        assert db.decode_message(frame.arbitration_id, bytes(frame.data), decode_choices=False) == pytest.approx(values)
    # the axis states by name (the DBC's value tables), as an analyser shows them
    heartbeat = can_protocol.encode(63, "heartbeat", axis_error=0, axis_state=8, flags=0, action=0)
    assert db.decode_message(heartbeat.arbitration_id, bytes(heartbeat.data))["axis_state"] == "closed_loop"
    request = can_protocol.encode(9, "set_axis_state", requested_state=1)
    assert db.decode_message(request.arbitration_id, bytes(request.data))["requested_state"] == "idle"


def test_hz_gaps_come_from_the_sim_time_samples_carry():
    """A sample heard just before or after its tick's clock is stamped, at reception, with one tick or the next:
    hz's gaps use the time each sample carries (t_capture, t, ...) instead, and mark a key whose samples carry
    none. Here two poses a tick, 0.05 s of sim time apart, all heard within one tick: reception says 0 and 0.1."""
    from protege.runtime.messages import NodeStatus
    from protege.console.tools import SIM_STAMP, _rates, sample_stamp
    from protege.runtime.messages import BY_KIND
    import dataclasses

    for kind, name in SIM_STAMP.items():  # each stamp field is a field of its kind
        if kind in BY_KIND:
            assert name in {f.name for f in dataclasses.fields(BY_KIND[kind])}, kind
    pose = lambda t: RobotPose(robot="a", seq=1, t_capture=t, x=0.0, y=0.0, theta=0.0, confidence=1.0).encode()
    assert sample_stamp(pose(2.5)) == 2.5 and sample_stamp(Clock(tick=3, t=0.3, dt=0.1).encode()) == 0.3
    status = NodeStatus(node="n", role="node", state="running", pid=1, t_wall=1e9, uptime=1.0, counters={})
    assert sample_stamp(status.encode()) is None  # t_wall is wall time: not a sim stamp
    assert sample_stamp(b"\xc1") is None and sample_stamp(b"") is None and sample_stamp(b"\x93\x01\x02\x03") is None
    heard = {"p": [0.1, 0.1, 0.2, 0.2, 0.3, 0.3], "s": [0.1, 0.2, 0.2]}
    carried = {"p": [0.05, 0.1, 0.15, 0.2, 0.25, 0.3]}
    table = _rates(heard, {"p": 60, "s": 30}, 0.3, carried)
    assert table["p"].stamped and abs(table["p"].min - 0.05) < 1e-9 and abs(table["p"].max - 0.05) < 1e-9
    assert not table["s"].stamped and table["s"].min == 0.0  # no stamps: the reception ticks, as they are
    unstamped = _rates(heard, {"p": 60, "s": 30}, 0.3)
    assert unstamped["p"].min == 0.0 and abs(unstamped["p"].max - 0.1) < 1e-9  # what hz showed before


@pytest.mark.integration
def test_hz_marks_a_key_without_sim_stamps(router):
    from protege.runtime.messages import NodeStatus

    settings = client_settings(router)
    stop = threading.Event()

    def publish() -> None:  # per tick: the clock, then two poses 0.05 s apart and a heartbeat without sim time
        with open_session(settings) as session:
            tick = 0
            while not stop.is_set():
                tick += 1
                t = tick * 0.1
                session.put("protege/hzm/clock", Clock(tick=tick, t=t, dt=0.1).encode())
                for dt in (0.05, 0.0):
                    session.put("protege/hzm/robot/a/pose", RobotPose(robot="a", seq=tick, t_capture=t - dt, x=0.0,
                                                                      y=0.0, theta=0.0, confidence=1.0).encode())
                session.put("protege/hzm/status/n", NodeStatus(node="n", role="node", state="running", pid=1,
                                                               t_wall=1e9, uptime=t, counters={}).encode())
                stop.wait(0.004)

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    try:
        out = io.StringIO()
        hz(settings, team_keyexprs("protege/hzm"), window=0.5, duration=20, out=out, stop=_after_reports(out, 3))
        text = out.getvalue()
        rows = _full_window_rows(text, "protege/hzm/robot/a/pose", 0.4)  # a report cut short may hold one sample
        assert len(rows) >= 2 and all(abs(float(r[2]) - 0.05) < 1e-3 for r in rows[1:]), text  # the carried stamps' gaps
        status = _full_window_rows(text, "protege/hzm/status/n", 0.4)
        assert len(status) >= 2 and all("~" in " ".join(row) for row in status[1:]), text
        assert "(~ no sim time in its samples" in text and "Hz (sim)" in text
    finally:
        stop.set()
        publisher.join(timeout=10)


@pytest.mark.integration
def test_hz_gives_a_key_slower_than_its_window_its_own_rate(router):
    """A robot status every 0.9 s of sim time, reported on every 0.5 s of wall time while the sim runs at half
    speed (0.25 s of sim time a report): 1.1 Hz in every report that shows it, not 4 Hz in one report out of four."""
    from protege.runtime.messages import RobotStatus

    settings = client_settings(router)
    stop = threading.Event()

    def publish() -> None:  # a tick of 0.05 s of sim time every 0.1 s of wall time; the status every 18 ticks
        with open_session(settings) as session:
            tick = 0
            while not stop.wait(0.1):
                tick += 1
                t = round(tick * 0.05, 6)
                session.put("protege/hzs/clock", Clock(tick=tick, t=t, dt=0.05).encode())
                if tick % 18 == 0:
                    session.put("protege/hzs/robot/tank/status", RobotStatus(
                        robot="tank", t=t, state="playing", episode=0, body="tank", skill="expert",
                        adapter="sim-ir").encode())

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    try:
        out = io.StringIO()
        hz(settings, team_keyexprs("protege/hzs"), window=0.5, duration=120, out=out, stop=_after_reports(out, 20))
        rows = [line.split() for line in out.getvalue().splitlines() if line.startswith("protege/hzs/robot/tank/status")]
        rated = [float(row[1]) for row in rows if float(row[3]) > 0]  # once two statuses were heard (a gap)
        assert len(rated) >= 3 and all(abs(rate - 1 / 0.9) < 0.05 for rate in rated), out.getvalue()
        assert all(abs(float(row[3]) - 0.9) < 1e-6 for row in rows if float(row[3]) > 0)  # max gap: 0.9 s
    finally:
        stop.set()
        publisher.join(timeout=10)

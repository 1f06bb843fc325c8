"""CAN motor-controller frames and the simulated controller's firmware."""

from __future__ import annotations

import struct

import can
import pytest

from protege.hardware import can_protocol as cp
from protege.hardware.profiles import STOP, ActionCommand, MotorCommand, profile


def test_arbitration_ids_follow_node_and_command():
    assert cp.arbitration_id(0, cp.SET_INPUT_VEL) == 0x00D
    assert cp.arbitration_id(3, cp.HEARTBEAT) == (3 << 5) | 0x01 == 0x061
    assert cp.split_id(0x061) == (3, 1)
    assert cp.axis_nodes(5) == (10, 11)
    with pytest.raises(ValueError):
        cp.arbitration_id(64, 1)
    with pytest.raises(ValueError):
        cp.axis_nodes(32)


@pytest.mark.parametrize("name,values", [
    ("heartbeat", dict(axis_error=0x12345678, axis_state=8, flags=3, action=0x86)),
    ("estop", {}),
    ("set_axis_state", dict(requested_state=8)),
    ("get_encoder_estimates", dict(pos=1.25, vel=-0.5)),
    ("set_input_vel", dict(vel=0.125, torque_ff=0.0)),
    ("clear_errors", {}),
    ("action", dict(code=0x86, seq=200)),
])
def test_every_command_round_trips(name, values):
    msg = cp.encode(7, name, 1.5, **values)
    assert not msg.is_extended_id and msg.dlc == len(msg.data) == cp.COMMANDS_BY_NAME[name].dlc
    frame = cp.decode(msg)
    assert (frame.node_id, frame.name, frame.values, frame.remote) == (7, name, values, False)


def test_payload_is_little_endian_float32():
    msg = cp.encode(1, "set_input_vel", vel=0.15, torque_ff=0.0)
    assert msg.arbitration_id == 0x02D and bytes(msg.data)[:4] == struct.pack("<f", 0.15)


def test_malformed_frames_are_rejected():
    good = cp.encode(0, "set_input_vel", vel=0.1, torque_ff=0.0)
    cases = [
        can.Message(arbitration_id=good.arbitration_id, is_extended_id=True, data=good.data),
        can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, data=bytes(good.data)[:6]),
        can.Message(arbitration_id=(0 << 5) | 0x1F, is_extended_id=False, data=b""),  # unknown command
        can.Message(arbitration_id=good.arbitration_id, is_extended_id=False, is_error_frame=True),
    ]
    for msg in cases:
        with pytest.raises(cp.CanDecodeError):
            cp.decode(msg)
    with pytest.raises(ValueError, match="missing"):
        cp.encode(0, "set_input_vel", vel=0.1)
    with pytest.raises(ValueError, match="unknown CAN command"):
        cp.encode(0, "fly")


def _closed_loop(ctl: cp.MotorControllerSim, t: float = 0.0) -> None:
    for node in ctl.axes:
        ctl.handle_frame(cp.encode(node, "set_axis_state", requested_state=cp.AXIS_STATE_CLOSED_LOOP), t)


def test_controller_drives_both_wheels_only_in_closed_loop():
    ctl = cp.MotorControllerSim(profile("wheeled"), can_node=2)
    left, right = cp.motor_frames(2, MotorCommand(0.1, -0.05))
    assert ctl.handle_frame(left, 0.0) is None and ctl.stats.rejected == 1  # idle axes ignore set-points
    _closed_loop(ctl)
    assert ctl.handle_frame(left, 0.1) == MotorCommand(pytest.approx(0.1), 0.0)
    assert ctl.handle_frame(right, 0.1) == MotorCommand(pytest.approx(0.1), pytest.approx(-0.05))
    assert ctl.handle_frame(cp.motor_frames(0, MotorCommand(0.2, 0.2))[0], 0.1) is None  # robot 0's axis
    assert ctl.stats.other_node == 1
    too_fast = cp.encode(4, "set_input_vel", vel=5.0, torque_ff=0.0)
    assert ctl.handle_frame(too_fast, 0.2) is None and ctl.stats.rejected == 2


def test_controller_drops_and_counts_malformed_frames():
    ctl = cp.MotorControllerSim(profile("wheeled"))
    _closed_loop(ctl)
    bad = [can.Message(arbitration_id=0x00D, is_extended_id=False, data=b"\x00\x01"),
           can.Message(arbitration_id=0x01F, is_extended_id=False, data=b""),
           can.Message(arbitration_id=0x00D, is_extended_id=True, data=bytes(8))]
    for msg in bad:
        assert ctl.handle_frame(msg, 0.0) is None
    assert ctl.stats.malformed == 3 and ctl.actuation == STOP


def test_watchdog_stops_a_stale_set_point_and_a_fresh_one_clears_it():
    params = cp.MotorControllerParams(watchdog_timeout=0.3)
    ctl = cp.MotorControllerSim(profile("tank"), params=params)
    _closed_loop(ctl)
    for frame in cp.motor_frames(0, MotorCommand(0.09, 0.09)):
        ctl.handle_frame(frame, 1.0)
    assert ctl.poll(1.25).actuation is None
    result = ctl.poll(1.35)
    assert result.actuation == STOP and ctl.stats.watchdog_stops == 2
    hb = [cp.decode(f) for f in result.frames if cp.decode(f).name == "heartbeat"]
    assert all(f.values["axis_error"] & cp.ERROR_WATCHDOG for f in hb)
    for frame in cp.motor_frames(0, MotorCommand(0.05, 0.05)):
        ctl.handle_frame(frame, 1.4)
    assert all(ax.error == 0 for ax in ctl.axes.values()) and ctl.actuation != STOP
    assert ctl.poll(1.5).actuation is None  # fed recently enough


def test_estop_needs_clear_errors_before_closed_loop():
    ctl = cp.MotorControllerSim(profile("wheeled"))
    _closed_loop(ctl)
    for frame in cp.motor_frames(0, MotorCommand(0.1, 0.1)):
        ctl.handle_frame(frame, 0.0)
    assert ctl.handle_frame(cp.encode(0, "estop"), 0.1) == STOP
    _closed_loop(ctl, 0.2)
    assert all(ax.state == cp.AXIS_STATE_IDLE for ax in ctl.axes.values())  # refused while estopped
    for node in ctl.axes:
        ctl.handle_frame(cp.encode(node, "clear_errors"), 0.3)
    _closed_loop(ctl, 0.3)
    assert all(ax.state == cp.AXIS_STATE_CLOSED_LOOP for ax in ctl.axes.values())


def test_feedback_rates_encoder_integration_and_remote_request():
    params = cp.MotorControllerParams(heartbeat_rate=5.0, encoder_rate=20.0, start_closed_loop=True)
    ctl = cp.MotorControllerSim(profile("wheeled"), params=params)
    for frame in cp.motor_frames(0, MotorCommand(0.1, 0.2)):
        ctl.handle_frame(frame, 0.0)
    counts = {"heartbeat": 0, "get_encoder_estimates": 0}
    last = {}
    t = 0.0
    while t < 1.0 - 1e-9:
        for frame in ctl.poll(t).frames:
            decoded = cp.decode(frame)
            counts[decoded.name] += 1
            last[(decoded.node_id, decoded.name)] = decoded.values
        t += 0.01
        for frame in cp.motor_frames(0, MotorCommand(0.1, 0.2)):  # keep the watchdog fed
            ctl.handle_frame(frame, t)
    assert counts == {"heartbeat": 2 * 5, "get_encoder_estimates": 2 * 20}
    assert last[(0, "get_encoder_estimates")]["pos"] == pytest.approx(0.1 * 0.95, abs=0.01)
    assert last[(1, "get_encoder_estimates")]["vel"] == pytest.approx(0.2)
    ctl.report_wheels(0.5, 0.11, 0.6, 0.19)
    ctl.handle_frame(cp.request(1, "get_encoder_estimates"), 1.0)
    reply = [cp.decode(f) for f in ctl.poll(1.001).frames if cp.decode(f).name == "get_encoder_estimates"]
    assert reply[0].node_id == 1 and reply[0].values["pos"] == pytest.approx(0.6)


def test_legged_controller_runs_actions_once_per_sequence_number():
    ctl = cp.MotorControllerSim(profile("humanoid"), can_node=1, params=cp.MotorControllerParams(start_closed_loop=True))
    assert list(ctl.axes) == [2]
    frame = cp.action_frame(1, "side_step_left", seq=7)
    assert ctl.handle_frame(frame, 0.0) == ActionCommand("side_step_left")
    assert ctl.handle_frame(frame, 0.01) is None  # a resend
    assert ctl.handle_frame(cp.action_frame(1, "side_step_left", seq=8), 1.0) == ActionCommand("side_step_left")
    hb = cp.decode(ctl.poll(1.1).frames[0])
    assert hb.values["flags"] & cp.FLAG_ACTION_BUSY and hb.values["action"] == 0x8A
    assert ctl.handle_frame(cp.motor_frames(1, MotorCommand(0.1, 0.1))[0], 1.2) is None  # no wheels
    assert ctl.stats.rejected == 1

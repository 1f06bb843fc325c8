"""IR packet encoding: round trips, checksum, and every way a packet can be wrong."""

from __future__ import annotations

import itertools

import pytest

from protege.hardware import ir_protocol as ir
from protege.hardware.actions import ACTION_CODES
from protege.hardware.profiles import ActionCommand, MotorCommand

STEPS = [None, *range(-7, 8)]


def test_pwm_round_trip_every_step_pair_channel_and_toggle():
    for channel, toggle, left, right in itertools.product(range(4), (0, 1), STEPS, STEPS):
        data = ir.encode_pwm(channel, toggle, left, right)
        assert len(data) == 2
        frame = ir.decode(data)
        assert (frame.mode, frame.channel, frame.toggle, frame.left, frame.right) == ("pwm", channel, toggle, left, right)


def test_action_round_trip_for_every_action():
    for (name, code), channel, toggle in itertools.product(ACTION_CODES.items(), range(4), (0, 1)):
        frame = ir.decode(ir.encode_action_code(channel, toggle, code))
        assert (frame.mode, frame.action, frame.channel, frame.toggle) == ("action", code, channel, toggle)
        assert ir.frame_actuation(frame, 0.0) == ActionCommand(name)


def test_known_layout():
    # toggle 1, escape 1, channel 2 -> n1 = 0b1110; right step 3, left brake (8); lrc = f ^ e ^ 3 ^ 8
    assert ir.encode_pwm(2, 1, 0, 3) == bytes([0xE3, 0x80 | (0xF ^ 0xE ^ 0x3 ^ 0x8)])
    # action 0x86 on channel 0, toggle 0: n1 = 0, lrc = f ^ 0 ^ 8 ^ 6
    assert ir.encode_action_code(0, 0, 0x86) == bytes([0x08, 0x60 | (0xF ^ 0x8 ^ 0x6)])


def test_every_single_bit_error_is_rejected():
    packets = [ir.encode_pwm(c, t, l, r) for c, t, l, r in itertools.product(range(4), (0, 1), STEPS[::3], STEPS[::4])]
    packets += [ir.encode_action_code(1, 0, code) for code in ACTION_CODES.values()]
    for data in packets:
        word = int.from_bytes(data, "big")
        for bit in range(16):
            corrupt = (word ^ (1 << bit)).to_bytes(2, "big")
            with pytest.raises(ir.IRDecodeError):
                ir.decode(corrupt)


def test_wrong_length_and_reserved_mode_are_rejected():
    with pytest.raises(ir.IRDecodeError, match="2 bytes"):
        ir.decode(b"\x01")
    with pytest.raises(ir.IRDecodeError, match="2 bytes"):
        ir.decode(b"\x01\x02\x03")
    n1, n2, n3 = 0x0, 0x1, 0x2  # escape 0 with a code below 0x80: a reserved mode
    with pytest.raises(ir.IRDecodeError, match="reserved"):
        ir.decode(bytes([(n1 << 4) | n2, (n3 << 4) | ir.lrc(n1, n2, n3)]))


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(ValueError, match="channel"):
        ir.encode_pwm(4, 0, 1, 1)
    with pytest.raises(ValueError, match="step"):
        ir.encode_pwm(0, 0, 8, 1)
    with pytest.raises(ValueError, match="no wire code"):
        ir.encode_actuation(ActionCommand("moonwalk"), channel=0, toggle=0, max_speed=0.0)


def test_speed_quantisation_and_actuation():
    max_speed = 0.25
    data = ir.encode_actuation(MotorCommand(0.15, -0.25), channel=1, toggle=0, max_speed=max_speed)
    act = ir.frame_actuation(ir.decode(data), max_speed)
    assert act.left == pytest.approx(4 / 7 * max_speed)  # nearest of 7 steps
    assert act.right == pytest.approx(-max_speed)
    stop = ir.frame_actuation(ir.decode(ir.encode_actuation(MotorCommand(0.0, 0.0), channel=1, toggle=0,
                                                             max_speed=max_speed)), max_speed)
    assert stop == MotorCommand(0.0, 0.0)
    assert ir.decode(ir.encode_actuation(MotorCommand(0.0, 0.0), channel=1, toggle=0, max_speed=max_speed)).left == 0
    # a tiny non-zero speed rounds to brake, a too-large one clamps to full
    assert ir.speed_to_step(0.001, max_speed) == 0 and ir.speed_to_step(9.0, max_speed) == 7

"""The IR link model: its loss statistics match its parameters; receivers behave like a remote-controlled robot."""

from __future__ import annotations

import math
import random

import pytest

from protege.hardware import ir_protocol as ir
from protege.hardware.ir_link import GilbertElliott, IRChannel, IRLinkParams, IRReceiver, IRTransmitter
from protege.hardware.profiles import STOP, ActionCommand, MotorCommand, profile

QUIET = dict(bit_error=0.0, collisions=False)
PACKET = ir.encode_pwm(0, 0, 3, 3)


def _fates(channel: IRChannel, n: int, target: str = "r", spacing: float = 0.1) -> list[str]:
    for i in range(n):
        channel.transmit(target, PACKET, i * spacing, "s")
    return [d.fate for d in channel.deliver(n * spacing + 1.0)]


def _within(measured: float, expected: float, n: int, sigmas: float = 4.5) -> bool:
    return abs(measured - expected) <= sigmas * math.sqrt(expected * (1 - expected) / n)


def test_independent_loss_rate_matches_p():
    params = IRLinkParams(loss=0.2, burst_enter=0.0, **QUIET)
    fates = _fates(IRChannel(params, seed=3), 20000)
    lost = fates.count("lost") / len(fates)
    assert _within(lost, 0.2, len(fates)), lost


def test_gilbert_elliott_bursts_have_the_configured_length_and_share():
    enter, exit_ = 0.05, 0.25
    params = IRLinkParams(loss=0.0, loss_bad=1.0, burst_enter=enter, burst_exit=exit_, **QUIET)
    fates = _fates(IRChannel(params, seed=11), 40000)
    runs, run = [], 0
    for fate in fates:
        if fate == "lost":
            run += 1
        elif run:
            runs.append(run)
            run = 0
    mean_burst = sum(runs) / len(runs)
    share = fates.count("lost") / len(fates)
    assert mean_burst == pytest.approx(1 / exit_, rel=0.08)  # geometric sojourn in the bad state
    assert share == pytest.approx(params.stationary_loss(), rel=0.1)
    assert params.stationary_loss() == pytest.approx(enter / (enter + exit_))
    # bursty: a loss follows a loss far more often than the loss rate alone would give
    follow = sum(1 for a, b in zip(fates, fates[1:]) if a == b == "lost") / max(1, fates.count("lost"))
    assert follow == pytest.approx(1 - exit_, abs=0.03) and follow > 3 * share


def test_gilbert_elliott_with_no_bursts_is_bernoulli():
    ge = GilbertElliott(IRLinkParams(loss=0.0, burst_enter=0.0), random.Random(1))
    assert not any(ge.lost() for _ in range(1000))


def test_collisions_between_senders_only_when_packets_overlap():
    params = IRLinkParams(loss=0.0, burst_enter=0.0, bit_error=0.0)
    ch = IRChannel(params)
    air = params.packet_air_time
    ch.transmit("a", PACKET, 1.000, "alice")
    ch.transmit("b", PACKET, 1.000 + 0.6 * air, "bob")  # overlaps alice's packet: both lost
    ch.transmit("a", PACKET, 2.000, "alice")
    ch.transmit("a", PACKET, 2.000 + 0.5 * air, "alice")  # one sender never collides with itself
    ch.transmit("a", PACKET, 3.000, "alice")
    ch.transmit("b", PACKET, 3.000 + 1.1 * air, "bob")  # just after: no overlap
    fates = [(d.target, d.t_sent, d.fate) for d in ch.deliver(10.0)]
    assert [f for *_, f in fates] == ["collided", "collided", "delivered", "delivered", "delivered", "delivered"]
    assert ch.stats["a"].collided == 1 and ch.stats["b"].collided == 1


def test_collision_rate_matches_overlap_probability():
    # two senders, bob's offset uniform in +-2 air times: P(|offset| < air) = 1/2, both packets lost then
    params = IRLinkParams(loss=0.0, burst_enter=0.0, bit_error=0.0)
    rng = random.Random(5)
    ch = IRChannel(params)
    n = 4000
    for i in range(n):
        ch.transmit("a", PACKET, i * 1.0, "alice")
        ch.transmit("b", PACKET, i * 1.0 + rng.uniform(-2, 2) * params.packet_air_time, "bob")
        ch.deliver(i + 0.5)  # as the sim does every step: keeps the pending set small
    rate = ch.stats["a"].collided / n
    assert _within(rate, 0.5, n), rate
    assert ch.stats["a"].collided == ch.stats["b"].collided


def test_late_overlapping_packet_still_collides_before_resolution():
    params = IRLinkParams(loss=0.0, burst_enter=0.0, bit_error=0.0)
    ch = IRChannel(params)
    ch.transmit("a", PACKET, 0.0, "alice")
    assert ch.deliver(0.005) == []  # still on the air: not resolved yet
    ch.transmit("b", PACKET, 0.008, "bob")
    assert {d.fate for d in ch.deliver(1.0)} == {"collided"}


def test_command_loss_with_repeats_is_p_to_the_repeats():
    p, repeats, n = 0.4, 3, 3000
    params = IRLinkParams(loss=p, burst_enter=0.0, repeats=repeats, keepalive_period=100.0, **QUIET)
    prof = profile("wheeled")
    channel = IRChannel(params, seed=2)
    tx = IRTransmitter(params, channel=1, max_speed=prof.max_wheel_speed, seed=9)
    moved = 0
    for i in range(n):
        t = 5.0 * i
        rx = IRReceiver("w", prof, channel=1, params=params)  # a robot at rest receives one command
        for pk in tx.command(MotorCommand(0.1, 0.1), t) + tx.due(t + 1.0):
            channel.transmit("w", pk.data, pk.t, "w")
        for d in channel.deliver(t + 2.0):
            if d.fate == "delivered":
                rx.feed(d.data, t + 2.0)
        moved += rx.output != STOP
    lost = 1 - moved / n
    assert _within(lost, p ** repeats, n), lost


def test_receiver_stops_on_timeout_and_a_lost_command_means_no_move():
    params = IRLinkParams(receiver_timeout=0.5)
    prof = profile("wheeled")
    rx = IRReceiver("w", prof, channel=0, params=params)
    assert rx.feed(ir.encode_pwm(0, 0, 4, 4), 1.0) == MotorCommand(4 / 7 * 0.25, 4 / 7 * 0.25)
    assert rx.feed(ir.encode_pwm(0, 0, 4, 4), 1.1) is None  # a repeat changes nothing
    assert rx.poll(1.5) is None
    assert rx.poll(1.61) == STOP and rx.stats.timeouts == 1
    assert rx.poll(3.0) is None  # once
    # nothing delivered: the robot stays put
    everything_lost = IRLinkParams(loss=1.0, burst_enter=0.0, **QUIET)
    channel = IRChannel(everything_lost)
    for pk in IRTransmitter(everything_lost, channel=0, max_speed=0.25).command(MotorCommand(0.2, 0.2), 0.0):
        channel.transmit("w", pk.data, pk.t, "w")
    assert all(d.fate == "lost" for d in channel.deliver(5.0))
    assert IRReceiver("w", prof).output == STOP


def test_receiver_filters_channel_mode_and_corruption():
    prof = profile("wheeled")
    rx = IRReceiver("w", prof, channel=1)
    assert rx.feed(ir.encode_pwm(2, 0, 3, 3), 0.0) is None and rx.stats.other_channel == 1
    assert rx.feed(ir.encode_action_code(1, 0, 0x86), 0.0) is None and rx.stats.wrong_mode == 1
    good = bytearray(ir.encode_pwm(1, 0, 3, 3))
    good[1] ^= 0x01
    assert rx.feed(bytes(good), 0.0) is None and rx.stats.corrupt == 1
    assert rx.output == STOP and rx.stats.valid == 0


def test_action_repeats_run_once_and_a_new_toggle_runs_again():
    params = IRLinkParams()
    prof = profile("humanoid")
    tx = IRTransmitter(params, channel=0, max_speed=0.0, seed=1)
    rx = IRReceiver("h", prof, channel=0, params=params)
    runs = []
    for start in (0.0, 1.0):  # the same action twice: the second is a new command (toggle flipped)
        for pk in tx.command(ActionCommand("step_forward"), start) + tx.due(start + 0.9):
            change = rx.feed(pk.data, pk.t)
            if change is not None:
                runs.append((pk.t, change))
    assert [a for _, a in runs] == [ActionCommand("step_forward")] * 2
    assert rx.stats.duplicates == 2 * (params.repeats - 1)
    assert rx.poll(10.0) is None  # legged bodies have no motor timeout


def test_transmitter_schedule_repeats_keepalive_and_supersede():
    params = IRLinkParams(repeats=3, repeat_slots=4, tx_jitter=0.0, keepalive_period=0.2)
    tx = IRTransmitter(params, channel=2, max_speed=0.25)
    first = tx.command(MotorCommand(0.1, 0.1), 0.0)
    assert [p.repeat for p in first] == [0]
    spacing = (4 + 2) * params.packet_air_time
    later = tx.due(0.7)
    assert [p.repeat for p in later] == [1, 2, -1, -1]
    assert [p.t for p in later[:2]] == pytest.approx([spacing, 2 * spacing])
    assert later[2].t == pytest.approx(2 * spacing + 0.2)
    toggles = {ir.decode(p.data).toggle for p in first + later}
    assert len(toggles) == 1
    stop = tx.command(STOP, 0.8)  # supersedes: the pending train is replaced, no keep-alive for a stop
    assert ir.decode(stop[0].data).toggle != toggles.pop()
    assert [p.repeat for p in tx.due(5.0)] == [1, 2]
    assert tx.due(10.0) == []


def test_params_validate():
    with pytest.raises(ValueError, match="probability"):
        IRLinkParams(loss=1.5)
    with pytest.raises(ValueError, match="repeats"):
        IRLinkParams(repeats=0)

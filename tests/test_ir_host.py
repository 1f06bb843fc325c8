"""The sim node's IR receiver host, driven directly (no zenoh): determinism, collisions between robots, bad input."""

from __future__ import annotations

import pytest

from protege.hardware.backends.sim_ir import IRPacket, SimIRReceiverHost
from protege.hardware.ir_link import IRLinkParams, IRTransmitter
from protege.hardware.profiles import STOP, MotorCommand, profile
from protege.runtime.messages import DecodeError, decode_any

ROBOTS = {"twin": profile("wheeled"), "tank": profile("tank")}
CHANNELS = {"twin": 0, "tank": 1}


def _episode(seed: int, params: IRLinkParams, n: int = 200) -> tuple[list, dict]:
    """Both robots command forward at the same instants (the worst case for collisions), then stop."""
    host = SimIRReceiverHost(ROBOTS, params=params, channels=CHANNELS, seed=seed)
    txs = {r: IRTransmitter(params, channel=CHANNELS[r], max_speed=ROBOTS[r].max_wheel_speed, seed=len(r))
           for r in ROBOTS}
    log = []
    t, dt = 0.0, 0.01
    for i in range(n):
        for robot, tx in txs.items():
            if i % 40 == 0:
                packets = tx.command(MotorCommand(0.08, 0.08), t)
            elif i % 40 == 30:
                packets = tx.command(STOP, t)
            else:
                packets = tx.due(t)
            for pk in packets:
                host.on_packet(IRPacket(robot, pk.t, robot, pk.data, pk.repeat), f"protege/x/robot/{robot}/ir")
        for robot, act in sorted(host.step(t).items()):
            log.append((i, robot, act))
        t += dt
    host.step(t + 1.0)  # resolve what is still on the air
    return log, host.stats()


def test_same_seed_same_losses_and_collisions_happen_between_robots():
    params = IRLinkParams(loss=0.1, tx_jitter=0.0)
    log_a, stats_a = _episode(4, params)
    log_b, stats_b = _episode(4, params)
    assert log_a == log_b and stats_a == stats_b
    assert stats_a["twin"]["collided"] > 0 and stats_a["twin"]["collided"] == stats_a["tank"]["collided"]
    _, stats_c = _episode(5, params)
    assert stats_c != stats_a  # the seed matters


def test_lossless_link_delivers_every_command_and_stop():
    params = IRLinkParams(loss=0.0, burst_enter=0.0, bit_error=0.0, collisions=False)
    log, stats = _episode(0, params)
    for robot in ROBOTS:
        acts = [a for _, r, a in log if r == robot]
        assert len(acts) == 10 and acts[1::2] == [STOP] * 5 and all(a != STOP for a in acts[0::2])
        assert stats[robot]["delivered"] == stats[robot]["sent"] and stats[robot]["corrupt"] == 0


def test_bit_errors_reach_the_receiver_and_are_rejected():
    params = IRLinkParams(loss=0.0, burst_enter=0.0, bit_error=0.5, collisions=False)
    _, stats = _episode(1, params)
    assert stats["twin"]["bit_errors"] > 0 and stats["twin"]["corrupt"] == stats["twin"]["bit_errors"]


def test_packets_for_unknown_robots_or_a_mismatched_key_are_counted_not_applied():
    host = SimIRReceiverHost(ROBOTS, channels=CHANNELS)
    data = IRTransmitter(IRLinkParams(), channel=0, max_speed=0.25).command(MotorCommand(0.1, 0.1), 0.0)[0].data
    host.on_packet(IRPacket("ghost", 0.0, "ghost", data), "protege/x/robot/ghost/ir")
    host.on_packet(IRPacket("twin", 0.0, "twin", data), "protege/x/robot/tank/ir")
    assert host.unknown == 2 and host.step(1.0) == {}


def test_ir_packet_message_round_trip_and_strict_decoding():
    msg = IRPacket("twin", 1.25, "twin-abc", b"\xe3\x84", 2)
    assert decode_any(msg.encode()) == msg
    bad = msg.to_dict()
    bad["data"] = "e384"
    import msgpack
    with pytest.raises(DecodeError):
        IRPacket.decode(msgpack.packb(bad))

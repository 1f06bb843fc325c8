"""CAN adapter specifics over python-can's virtual bus: handshake, feedback in status, estop and recovery."""

from __future__ import annotations

import time
import uuid

import can

from protege.hardware import can_protocol as cp
from protege.hardware.adapter import make_adapter
from protege.hardware.backends.sim_can import SimCANControllerHost
from protege.hardware.profiles import STOP, profile


def _rig(can_node: int = 3):
    channel = f"vcan-{uuid.uuid4().hex[:6]}"
    host = SimCANControllerHost({"w": profile("wheeled")}, can_nodes={"w": can_node})
    host.attach_buses({"w": can.Bus(interface="virtual", channel=channel)})
    adapter = make_adapter("socketcan", "w", profile("wheeled"), interface="virtual", channel=channel,
                           can_node=can_node)
    return host, adapter


def _run(host, adapter, seconds: float) -> list:
    changes = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        adapter.poll()
        change = host.step(time.monotonic()).get("w")
        if change is not None:
            changes.append(change)
        time.sleep(0.005)
    return changes


def test_feedback_reaches_status_with_the_robots_axis_ids():
    host, adapter = _rig(can_node=3)
    try:
        adapter.execute("forward")
        _run(host, adapter, 0.5)
        axes = adapter.status().feedback["axes"]
        assert set(axes) == {"6", "7"}
        for axis in axes.values():
            assert axis["state"] == "closed_loop" and not axis["silent"] and axis["error"] == 0
            assert abs(axis["pos"] - 0.15 * 0.3) < 0.02  # encoder travel of one forward primitive
        assert adapter.status().healthy
    finally:
        adapter.close()
        host.close()


def test_estop_stops_blocks_commands_until_errors_are_cleared():
    host, adapter = _rig()
    try:
        adapter.send(profile("wheeled").primitive("forward").command)
        _run(host, adapter, 0.2)
        assert host.actuations["w"] != STOP
        adapter.estop()
        assert STOP in _run(host, adapter, 0.5)
        assert not adapter.status().healthy
        assert all(ax["error"] & cp.ERROR_ESTOP for ax in adapter.status().feedback["axes"].values())
        adapter.execute("forward")
        assert not [c for c in _run(host, adapter, 0.3) if c != STOP]  # refused while estopped
        adapter.clear_errors()
        adapter.execute("forward")
        moved = _run(host, adapter, 0.2)
        assert any(c != STOP for c in moved)
        assert host.stats()["w"]["estops"] == 2  # both axes
    finally:
        adapter.close()
        host.close()

"""The zenoh CAN bus as a python-can interface: frames, own-echo, listen-only, malformed samples, can.logger."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time

import can
import pytest

from protege.hardware import can_protocol as cp
from protege.hardware.backends.sim_can import SimCANControllerHost
from protege.hardware.backends.zenoh_can import CanFrame, ZenohCanBus, register_python_can_interface
from protege.hardware.adapter import make_adapter
from protege.hardware.profiles import profile
from protege.runtime.keys import Keys
from protege.runtime.zconfig import client_settings, open_session

from conftest import wait_until

pytestmark = pytest.mark.integration

#: The id of probe frames: sent until every bus has heard one (the router has all their subscriptions),
#: then skipped by the assertions.
PROBE_ID = 0x7F0


def _recv(bus: can.BusABC, timeout: float = 2.0) -> can.Message | None:
    """The next frame that is not a probe."""
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is None or msg.arbitration_id != PROBE_ID:
            return msg
    return None


def _until_heard(sender: can.BusABC, receivers: list[can.BusABC], timeout: float = 10.0) -> bool:
    """Send probe frames until each receiver has heard one: a wait on routing, not on a fixed delay."""
    heard: set[int] = set()

    def probe() -> bool:
        sender.send(can.Message(arbitration_id=PROBE_ID, is_extended_id=False, data=b""))
        for i, bus in enumerate(receivers):
            if bus.recv(0.02) is not None:
                heard.add(i)
        return len(heard) == len(receivers)

    return wait_until(probe, timeout, interval=0.0)


def test_frames_cross_between_buses_and_a_bus_does_not_hear_itself(router):
    with ZenohCanBus("zc/alpha", router=router) as a, ZenohCanBus("zc/alpha", router=router) as b, \
            ZenohCanBus("zc/*", router=router) as team:
        assert _until_heard(a, [b, team]), "the buses' subscriptions never propagated"
        sent = cp.encode(3, "set_input_vel", vel=0.12, torque_ff=0.0)
        a.send(sent)
        got = _recv(b)
        assert got is not None and got.is_rx and got.arbitration_id == sent.arbitration_id
        assert bytes(got.data) == bytes(sent.data) and got.dlc == 8 and not got.is_extended_id
        heard = _recv(team)
        assert heard is not None and heard.arbitration_id == sent.arbitration_id
        assert heard.channel == Keys("zc").can("alpha")
        assert a.recv(0.2) is None  # no echo of its own frame
        with pytest.raises(can.CanOperationError, match="cannot send"):
            team.send(sent)
        with pytest.raises(can.CanOperationError, match="classic"):
            a.send(can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, data=bytes(12)))


def test_malformed_samples_are_dropped_and_counted(router):
    session = open_session(client_settings(router))
    try:
        with ZenohCanBus("zc/beta", router=router) as bus:
            key = Keys("zc").can("beta")
            raw = session.declare_publisher(key)
            assert wait_until(lambda: raw.matching_status.matching, 10), "the bus's subscription never matched"
            raw.put(b"\x93not a frame")
            bad = CanFrame(1, False, 2, b"\x00\x01", 0.0).to_dict()
            bad["dlc"] = "two"
            import msgpack
            raw.put(msgpack.packb(bad))
            good = CanFrame(0x2D, False, 0, b"", 0.0, sender="someone-else")
            raw.put(good.encode())
            got = _recv(bus)
            assert got is not None and got.arbitration_id == 0x2D
            assert bus.dropped == 2
    finally:
        session.close()


def test_bad_channel_and_missing_router_are_init_errors(unreachable_router):
    with pytest.raises(can.CanInitializationError, match="team"):
        ZenohCanBus("no-slash", router=unreachable_router)
    with pytest.raises(can.CanInitializationError, match="router"):
        ZenohCanBus("zc/gamma")


def test_python_can_bus_factory_after_in_process_registration(router):
    register_python_can_interface()
    with can.Bus(interface="protege", channel="zc/delta", router=router) as bus:
        assert isinstance(bus, ZenohCanBus)


def test_python_can_logger_watches_a_robot(router, tmp_path):
    # register the `can.interface` entry point the way an installed protege does, without reinstalling:
    # a dist-info directory on the logger's PYTHONPATH
    dist = tmp_path / "protege_can_entry-0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: protege-can-entry\nVersion: 0\n")
    (dist / "entry_points.txt").write_text(textwrap.dedent("""
        [can.interface]
        protege = protege.hardware.backends.zenoh_can:ZenohCanBus
    """))
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "PYTHONUNBUFFERED": "1"}
    env.pop("PROTEGE_ROUTER", None)
    # its output goes to a file: a pipe read only at the end would fill up and stall the logger
    log_path = tmp_path / "can-logger.txt"
    expected = {0x00D, 0x02D, 0x007, 0x001, 0x009}

    def logged_ids() -> set[int]:
        return {int(m, 16) for m in re.findall(r"ID:\s+([0-9a-f]+)", log_path.read_text())}

    with open(log_path, "w") as log_file:
        logger = subprocess.Popen(
            [sys.executable, "-m", "can.logger", "-i", "protege", "-c", "zc/logged", "--bus-kwargs",
             f"router={router}"], stdout=log_file, stderr=subprocess.STDOUT, text=True, env=env)
    guard = threading.Timer(30.0, logger.kill)  # never hang the suite on a stuck logger
    guard.start()
    try:
        assert wait_until(lambda: "Connected to ZenohCanBus" in log_path.read_text() or logger.poll() is not None,
                          20), log_path.read_text()
        assert logger.poll() is None, log_path.read_text()
        host_session = open_session(client_settings(router))
        # the logger's subscription is in the router: a probe publisher on its key matches (nothing else
        # subscribes to it yet; the controller host below does, so the probe goes first)
        probe = host_session.declare_publisher(Keys("zc").can("logged"))
        assert wait_until(lambda: probe.matching_status.matching, 10), "the logger's subscription never matched"
        probe.undeclare()
        host = SimCANControllerHost({"logged": profile("wheeled")})
        host.attach_session(host_session, "zc")
        with make_adapter("sim-can", "logged", profile("wheeled"), team="zc", router=router) as adapter:
            adapter.execute("forward")
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                adapter.poll()
                host.step(time.monotonic())
                time.sleep(0.01)
        host.close()
        host_session.close()
        wait_until(lambda: expected <= logged_ids(), 5)  # the last frames still in flight; asserted below
    finally:
        logger.send_signal(signal.SIGINT)
        logger.wait(timeout=10)
        guard.cancel()
    # the robot's set-points for both wheels and the controller's heartbeats and encoder estimates
    assert expected <= logged_ids(), log_path.read_text()[-2000:]

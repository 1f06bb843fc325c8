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
from pathlib import Path

import can
import pytest

from protege.hardware import can_protocol as cp
from protege.hardware.backends.sim_can import SimCANControllerHost
from protege.hardware.backends.zenoh_can import CanFrame, ZenohCanBus, register_python_can_interface
from protege.hardware.adapter import make_adapter
from protege.hardware.profiles import profile
from protege.runtime.keys import Keys
from protege.runtime.zconfig import DEFAULT_PORT, client_settings, open_session

from conftest import start_router, stop_process, wait_until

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
        assert heard.channel == team.robot_channels["alpha"] == 0  # the team's first robot heard
        assert got.channel == "zc/alpha"  # a single-robot bus keeps its channel string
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


def test_bad_channel_and_missing_router_are_init_errors(unreachable_router, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # no run folder here: a channel without its team cannot be placed
    monkeypatch.delenv("PROTEGE_TEAM", raising=False)
    with pytest.raises(can.CanInitializationError, match="names no team"):
        ZenohCanBus("no-team", router=unreachable_router)
    with pytest.raises(can.CanInitializationError, match="must be"):
        ZenohCanBus("a/b/c", router=unreachable_router)
    with pytest.raises(can.CanInitializationError, match="router"):
        ZenohCanBus("zc/gamma")
    monkeypatch.setenv("PROTEGE_TEAM", "zc")  # the robot's team found like every client finds it
    with pytest.raises(can.CanInitializationError, match="cannot reach the zenoh router for zc/gamma"):
        ZenohCanBus("gamma")
    monkeypatch.delenv("ZENOH_CONFIG")  # and no router anywhere: said at once, never a guessed port
    monkeypatch.delenv("PROTEGE_ROUTER", raising=False)
    with pytest.raises(can.CanInitializationError, match="no team found") as no_team:
        ZenohCanBus("gamma")
    assert str(DEFAULT_PORT) not in str(no_team.value)  # never a guess at zenoh's default port


def test_python_can_bus_factory_after_in_process_registration(router):
    register_python_can_interface()
    with can.Bus(interface="protege", channel="zc/delta", router=router) as bus:
        assert isinstance(bus, ZenohCanBus)


def _logger_env(tmp_path) -> dict[str, str]:
    """python-can's tools find `-i protege` through the `can.interface` entry point an installed protege
    declares; declare the same one, without reinstalling, in a dist-info directory on their PYTHONPATH."""
    dist = tmp_path / "protege_can_entry-0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: protege-can-entry\nVersion: 0\n")
    (dist / "entry_points.txt").write_text(textwrap.dedent("""
        [can.interface]
        protege = protege.hardware.backends.zenoh_can:ZenohCanBus
    """))
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "PYTHONUNBUFFERED": "1"}
    env.pop("PROTEGE_ROUTER", None)
    return env


def _interrupt(logger: subprocess.Popen, output: Path) -> None:
    """Ctrl-C, as a user stops python-can's logger; it must end (a loaded machine may take a while)."""
    logger.send_signal(signal.SIGINT)
    try:
        logger.wait(timeout=30)
    except subprocess.TimeoutExpired:
        logger.kill()
        logger.wait()
        raise AssertionError(f"python-can's logger did not end on SIGINT within 30 s; its output:\n"
                             f"{output.read_text()[-3000:]}") from None


@pytest.fixture
def own_router():
    """A router in its own process for python-can's logger (a process of its own too): the logger's shutdown
    then never depends on the test process's zenoh runtime, which earlier tests in the module have used."""
    proc, endpoint = start_router()
    yield endpoint
    stop_process(proc)


def test_python_can_logger_watches_a_robot(own_router, tmp_path):
    router = own_router
    env = _logger_env(tmp_path)
    # its output goes to a file: a pipe read only at the end would fill up and stall the logger
    log_path = tmp_path / "can-logger.txt"
    expected = {0x00D, 0x02D, 0x007, 0x001, 0x009}

    def logged_ids() -> set[int]:
        return {int(m, 16) for m in re.findall(r"ID:\s+([0-9a-f]+)", log_path.read_text())}

    with open(log_path, "w") as log_file:
        logger = subprocess.Popen(
            [sys.executable, "-m", "can.logger", "-i", "protege", "-c", "zc/logged", "--bus-kwargs",
             f"router={router}"], stdout=log_file, stderr=subprocess.STDOUT, text=True, env=env)
    guard = threading.Timer(60.0, logger.kill)  # never hang the suite on a stuck logger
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
        _interrupt(logger, log_path)
        guard.cancel()
    # the robot's set-points for both wheels and the controller's heartbeats and encoder estimates
    assert expected <= logged_ids(), log_path.read_text()[-2000:]


# ------------------------------------------------------------------ one ASC channel per robot

#: An ASC frame line: time, channel, id, Rx/Tx, d, dlc, data
ASC_LINE = re.compile(r"^\s*[\d.]+\s+(\d+)\s+([0-9A-Fa-f]+)x?\s+Rx\s+d\s+(\d)", re.M)
LEFT_ID, RIGHT_ID = 0x101, 0x202


def _asc_channels(text: str) -> dict[int, set[int]]:
    """Frame id -> the ASC channels it was logged on (probe frames left out)."""
    out: dict[int, set[int]] = {}
    for channel, frame_id, _dlc in ASC_LINE.findall(text):
        if int(frame_id, 16) != PROBE_ID:
            out.setdefault(int(frame_id, 16), set()).add(int(channel))
    return out


def test_a_team_bus_gives_each_robot_its_own_asc_channel(router, tmp_path, caplog):
    """robots= fixes the numbering; without it, the order the robots are first heard. The ASC writer logs
    each robot's frames on its channel + 1, and each robot's channel is logged once at INFO."""
    import logging

    caplog.set_level(logging.INFO, logger="protege.hardware.zenoh_can")
    with ZenohCanBus("zasc/left", router=router) as left, ZenohCanBus("zasc/right", router=router) as right, \
            ZenohCanBus("zasc/*", router=router, robots="left,right") as listed, \
            ZenohCanBus("zasc/*", router=router) as heard_first:
        assert "ASC channels left=1, right=2" in listed.channel_info
        assert _until_heard(right, [listed, heard_first]) and _until_heard(left, [listed, heard_first])
        assert listed.robot_channels == {"left": 0, "right": 1}
        assert heard_first.robot_channels == {"right": 0, "left": 1}  # right was heard first
        for i in range(3):
            left.send(can.Message(arbitration_id=LEFT_ID, is_extended_id=False, data=bytes([i])))
            right.send(can.Message(arbitration_id=RIGHT_ID, is_extended_id=False, data=bytes([i, i])))
        files = {}
        for name, bus in (("listed", listed), ("heard_first", heard_first)):
            path = tmp_path / f"{name}.asc"
            writer = can.ASCWriter(path)
            got = [m for m in (_recv(bus) for _ in range(6)) if m is not None]
            for msg in got:
                writer.on_message_received(msg)
            writer.stop()
            assert len(got) == 6, (name, got)
            files[name] = _asc_channels(path.read_text())
    assert files["listed"] == {LEFT_ID: {1}, RIGHT_ID: {2}}
    assert files["heard_first"] == {LEFT_ID: {2}, RIGHT_ID: {1}}
    said = [r.getMessage() for r in caplog.records if "is CAN channel" in r.getMessage()]
    assert sorted(said) == sorted(["zasc/*: robot left is CAN channel 0 (ASC/BLF channel 1)",
                                   "zasc/*: robot right is CAN channel 1 (ASC/BLF channel 2)",
                                   "zasc/*: robot right is CAN channel 0 (ASC/BLF channel 1)",
                                   "zasc/*: robot left is CAN channel 1 (ASC/BLF channel 2)"])  # once each


def test_robots_kwarg_errors(router):
    with pytest.raises(can.CanInitializationError, match="team-wide"):
        ZenohCanBus("zasc/left", router=router, robots="left")
    with pytest.raises(can.CanInitializationError, match="twice"):
        ZenohCanBus("zasc/*", router=router, robots="a,b,a")
    with pytest.raises(can.CanInitializationError, match="Bad"):
        ZenohCanBus("zasc/*", router=router, robots="ok,Bad")
    with ZenohCanBus("zasc/*", router=router, robots=7) as bus:  # python-can casts a lone numeric name to int
        assert bus.robot_channels == {"7": 0}


def test_python_can_logger_writes_each_robot_on_its_own_asc_channel(own_router, tmp_path):
    """The user's command: python-can's logger on a whole team to an ASC file, robots numbered by --bus-kwargs."""
    router = own_router
    env = _logger_env(tmp_path)
    asc, out_path = tmp_path / "team.asc", tmp_path / "logger.txt"
    with open(out_path, "w") as out:
        logger = subprocess.Popen(
            [sys.executable, "-m", "can.logger", "-i", "protege", "-c", "zasc/*", "-f", str(asc),
             "--bus-kwargs", f"router={router}", "robots=right,left"],
            stdout=out, stderr=subprocess.STDOUT, text=True, env=env)
    guard = threading.Timer(60.0, logger.kill)  # never hang the suite on a stuck logger
    guard.start()
    try:
        with ZenohCanBus("zasc/left", router=router) as left, ZenohCanBus("zasc/right", router=router) as right:
            # the logger's subscription is in the router once a frame of each robot is in its file: ASC text is
            # written through a buffer, so frames go until the file shows both (a wait on the file, no delay)
            n = [0]

            def both_logged() -> bool:
                n[0] += 1
                left.send(can.Message(arbitration_id=LEFT_ID, is_extended_id=False, data=n[0].to_bytes(4, "big")))
                right.send(can.Message(arbitration_id=RIGHT_ID, is_extended_id=False, data=bytes(2)))
                return logger.poll() is not None or (asc.exists() and
                                                     {LEFT_ID, RIGHT_ID} <= set(_asc_channels(asc.read_text())))
            assert wait_until(both_logged, 40, interval=0.002), out_path.read_text()
            assert logger.poll() is None, out_path.read_text()
    finally:
        _interrupt(logger, out_path)
        guard.cancel()
    text = out_path.read_text()
    assert "(ASC channels right=1, left=2)" in text, text
    assert "robot right is CAN channel 0 (ASC/BLF channel 1)" in text, text
    assert "robot left is CAN channel 1 (ASC/BLF channel 2)" in text, text
    assert text.count("is CAN channel") == 2, text  # once per robot
    assert _asc_channels(asc.read_text()) == {LEFT_ID: {2}, RIGHT_ID: {1}}


def test_a_shutdown_whose_zenoh_teardown_hangs_still_returns(router, monkeypatch, caplog):
    import protege.hardware.backends.zenoh_can as zenoh_can

    release = threading.Event()
    released = []
    monkeypatch.setattr(zenoh_can, "TEARDOWN_TIMEOUT", 0.3)
    monkeypatch.setattr(zenoh_can, "release_zenoh", lambda declared, session=None: (release.wait(30),
                                                                                    released.append(session)))
    bus = ZenohCanBus("zc/stuck", router=router)
    t0 = time.monotonic()
    bus.shutdown()  # python-can's logger calls this on Ctrl-C: it must come back
    assert time.monotonic() - t0 < 5
    assert "zenoh teardown still busy" in caplog.text
    release.set()  # let the stand-in teardown end, then close the session for real
    assert wait_until(lambda: released, 5)
    released[0].close()

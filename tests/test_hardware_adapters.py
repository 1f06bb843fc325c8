"""Back-to-back adapter tests: the same behaviour asserted on every backend, each against its real far end.

* sim-ir    -> zenoh -> SimIRReceiverHost (IR channel + receiver) on a protege Node
* sim-can   -> ZenohCanBus -> zenoh -> SimCANControllerHost (MotorControllerSim)
* socketcan -> python-can ``virtual`` bus -> MotorControllerSim
* serial-ir -> pty -> a fake IR tower (frame decoder + IRReceiver) that acknowledges each frame
"""

from __future__ import annotations

import os
import select
import threading
import time
import uuid
from typing import Callable

import can
import pytest

from protege.hardware import adapter as hw
from protege.hardware.adapter import (AdapterOperationError, InvalidCommandError, UnknownPrimitiveError,
                                      make_adapter)
from protege.hardware.backends.serial_ir import ACK, TowerFrameDecoder
from protege.hardware.backends.sim_can import SimCANControllerHost
from protege.hardware.backends.sim_ir import SimIRReceiverHost
from protege.hardware.ir_link import IRLinkParams, IRReceiver
from protege.hardware.profiles import STOP, ActionCommand, MotorCommand, profile
from protege.runtime.keys import Keys
from protege.runtime.node import Node
from protege.runtime.zconfig import client_settings, open_session

#: A link that loses nothing, so behaviour (not luck) is under test here; loss has its own tests.
LOSSLESS = IRLinkParams(loss=0.0, burst_enter=0.0, bit_error=0.0, collisions=False)
BACKENDS = ["sim-ir", "sim-can", "socketcan", "serial-ir"]
TEAM = "b2b"


class Rig:
    """An adapter plus a recording of what its far end (receiver / motor controller) applied, with times."""

    def __init__(self) -> None:
        self.seen: list[tuple[float, object]] = []
        self._lock = threading.Lock()
        self._closers: list[Callable[[], None]] = []
        self.adapter: hw.HardwareAdapter | None = None

    def record(self, changes: dict, robot: str) -> None:
        if robot in changes:
            with self._lock:
                self.seen.append((time.monotonic(), changes[robot]))

    def actuations(self) -> list[tuple[float, object]]:
        with self._lock:
            return list(self.seen)

    def pump(self, duration: float, poll: bool = True) -> None:
        end = time.monotonic() + duration
        while time.monotonic() < end:
            if poll:
                self.adapter.poll()
            time.sleep(0.005)

    def wait_for(self, predicate: Callable[[list], bool], timeout: float, poll: bool = True) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate(self.actuations()):
                return True
            self.pump(0.01, poll)
        return predicate(self.actuations())

    def on_close(self, fn: Callable[[], None]) -> None:
        self._closers.append(fn)

    def close(self) -> None:
        if self.adapter is not None:
            self.adapter.close()
        for fn in reversed(self._closers):
            fn()


def _loop(stop: threading.Event, fn: Callable[[], None], period: float = 0.004) -> threading.Thread:
    def run() -> None:
        while not stop.is_set():
            fn()
            time.sleep(period)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def _eventually(predicate: Callable[[], bool], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        time.sleep(0.01)
    return predicate()


def _controller_ready(adapter: hw.HardwareAdapter) -> bool:
    """The CAN controller answered: every axis' heartbeat says closed loop (the adapter's handshake went through)."""
    adapter.poll()
    return all(ax["state"] == "closed_loop" for ax in adapter.status().feedback["axes"].values())


def _stopper(stop: threading.Event, thread: threading.Thread) -> Callable[[], None]:
    def fn() -> None:
        stop.set()
        thread.join(2)

    return fn


def build_rig(backend: str, body: str, router_endpoint: str) -> Rig:
    rig = Rig()
    prof = profile(body)
    robot = f"r{uuid.uuid4().hex[:6]}"
    stop = threading.Event()
    if backend == "sim-ir":
        host = SimIRReceiverHost({robot: prof}, params=LOSSLESS, channels={robot: 2}, clock=time.monotonic)
        node = Node("sim", keys=Keys(TEAM), zenoh_settings=client_settings(router_endpoint), heartbeat_period=5.0)
        node.__enter__()
        host.attach(node)
        node.every(0.004, lambda: rig.record(host.step(time.monotonic()), robot))
        thread = threading.Thread(target=node.spin, daemon=True)
        thread.start()

        def close_node() -> None:
            node.stop()
            thread.join(2)
            node.__exit__(None, None, None)

        rig.on_close(close_node)
        rig.adapter = make_adapter("sim-ir", robot, prof, team=TEAM, router=router_endpoint, channel=2, link=LOSSLESS)
        assert _eventually(rig.adapter.has_receiver, 5.0), "the receiver host's subscription never matched"
    elif backend == "sim-can":
        session = open_session(client_settings(router_endpoint))
        host = SimCANControllerHost({robot: prof})
        host.attach_session(session, TEAM)
        thread = _loop(stop, lambda: rig.record(host.step(time.monotonic()), robot))
        rig.on_close(session.close)
        rig.on_close(host.close)
        rig.on_close(_stopper(stop, thread))
        rig.adapter = make_adapter("sim-can", robot, prof, team=TEAM, router=router_endpoint)
        assert _eventually(lambda: _controller_ready(rig.adapter), 5.0), "no heartbeat from the controller"
    elif backend == "socketcan":
        channel = f"vcan-{robot}"
        host = SimCANControllerHost({robot: prof})
        host.attach_buses({robot: can.Bus(interface="virtual", channel=channel)})
        thread = _loop(stop, lambda: rig.record(host.step(time.monotonic()), robot))
        rig.on_close(host.close)
        rig.on_close(_stopper(stop, thread))
        rig.adapter = make_adapter("socketcan", robot, prof, interface="virtual", channel=channel)
        assert _eventually(lambda: _controller_ready(rig.adapter), 5.0), "no heartbeat from the controller"
    elif backend == "serial-ir":
        master, slave = os.openpty()
        path = os.ttyname(slave)
        receiver = IRReceiver(robot, prof, channel=2, params=LOSSLESS)
        decoder = TowerFrameDecoder()

        def tower() -> None:
            # the fake tower: frames in, ACK out, packets "on the air" straight into the robot's receiver
            ready, _, _ = select.select([master], [], [], 0.0)
            now = time.monotonic()
            if ready:
                for packet in decoder.feed(os.read(master, 1024)):
                    os.write(master, bytes([ACK]))
                    change = receiver.feed(packet, now, "tower")
                    if change is not None:
                        rig.record({robot: change}, robot)
            timeout_stop = receiver.poll(now)
            if timeout_stop is not None:
                rig.record({robot: timeout_stop}, robot)

        thread = _loop(stop, tower, 0.002)
        rig.on_close(lambda: (os.close(master), os.close(slave)))
        rig.on_close(_stopper(stop, thread))
        rig.adapter = make_adapter("serial-ir", robot, prof, device=path, channel=2, link=LOSSLESS)
        rig.tower_decoder = decoder  # type: ignore[attr-defined]
    else:
        raise AssertionError(backend)
    return rig


@pytest.fixture(params=BACKENDS)
def backend(request):
    return request.param


@pytest.fixture
def wheeled(backend, router):
    rig = build_rig(backend, "wheeled", router)
    yield rig
    rig.close()


@pytest.fixture
def humanoid(backend, router):
    rig = build_rig(backend, "humanoid", router)
    yield rig
    rig.close()


@pytest.mark.integration
class TestAdapterBackToBack:
    def test_forward_moves_then_stops_after_its_duration(self, wheeled):
        adapter = wheeled.adapter
        prim = adapter.profile.primitive("forward")
        receipt = adapter.execute("forward")
        assert receipt.primitive == "forward" and receipt.stop_scheduled
        assert receipt.t_end - receipt.t_sent == pytest.approx(prim.duration)
        assert adapter.status().busy
        assert wheeled.wait_for(lambda seen: any(a == STOP for _, a in seen), prim.duration + 10.0)
        seen = wheeled.actuations()
        moves = [(t, a) for t, a in seen if a != STOP]
        assert moves, f"the far end never moved: {seen}"
        t_move, first = moves[0]
        assert isinstance(first, MotorCommand) and first.left == first.right > 0
        # order, on the clock the adapter and the far ends share (monotonic), not elapsed wall time: the
        # stop reached the far end after the move and never before the adapter's own t_end
        t_stop = next(t for t, a in seen if a == STOP and t > t_move)
        assert t_move < t_stop and t_stop >= receipt.t_end
        assert wheeled.wait_for(lambda _: adapter.clock() >= receipt.t_end, 10.0)
        status = adapter.status()
        assert not status.busy and status.command == STOP and status.commands == 2
        assert status.is_open and status.healthy and status.transmissions >= 2

    def test_unknown_primitive_is_rejected_and_nothing_is_sent(self, wheeled):
        adapter = wheeled.adapter
        before = adapter.status().transmissions
        with pytest.raises(UnknownPrimitiveError) as err:
            adapter.execute("moonwalk")
        for name in ("forward", "backward", "turn_left", "turn_right"):
            assert name in str(err.value)
        wheeled.pump(0.1)
        assert adapter.status().transmissions == before
        assert not [a for _, a in wheeled.actuations() if a != STOP]

    def test_raw_send_is_validated_against_the_body(self, wheeled):
        adapter = wheeled.adapter
        with pytest.raises(InvalidCommandError):
            adapter.send(MotorCommand(1.0, 1.0))  # beyond max_wheel_speed
        with pytest.raises(InvalidCommandError):
            adapter.send(ActionCommand("step_forward"))  # a wheeled body has no actions
        adapter.send(MotorCommand(-0.1, 0.1))
        assert wheeled.wait_for(lambda seen: any(isinstance(a, MotorCommand) and a.left < 0 < a.right
                                                 for _, a in seen), 10.0)

    def test_held_command_is_kept_alive_then_the_far_end_stops_when_polling_stops(self, wheeled):
        adapter = wheeled.adapter
        adapter.send(MotorCommand(0.1, 0.1))
        wheeled.pump(1.0)  # longer than the IR receiver timeout and the CAN watchdog
        seen = wheeled.actuations()
        assert seen and seen[-1][1] != STOP and not any(a == STOP for _, a in seen), seen
        t_quiet = time.monotonic()
        assert wheeled.wait_for(lambda s: s[-1][1] == STOP, 10.0, poll=False), "no timeout/watchdog stop"
        # the far end stopped on its own (its timeout/watchdog), after polling stopped: the adapter sent no stop
        assert wheeled.actuations()[-1][0] > t_quiet and adapter.status().command == MotorCommand(0.1, 0.1)

    def test_close_is_idempotent_and_stops_the_robot(self, wheeled):
        adapter = wheeled.adapter
        adapter.send(MotorCommand(0.1, 0.1))
        assert wheeled.wait_for(lambda seen: any(a != STOP for _, a in seen), 10.0)
        with adapter:
            pass  # leaving the context closes it
        adapter.close()
        assert not adapter.is_open and not adapter.status().is_open
        with pytest.raises(AdapterOperationError):
            adapter.execute("forward")
        adapter.poll()  # harmless once closed
        assert wheeled.wait_for(lambda seen: seen[-1][1] == STOP, 10.0, poll=False)

    def test_humanoid_action_runs_once_without_a_stop(self, humanoid):
        adapter = humanoid.adapter
        receipt = adapter.execute("step_forward")
        assert not receipt.stop_scheduled
        assert receipt.t_end - receipt.t_sent == pytest.approx(0.6)
        # busy until t_end on the adapter's own clock, however long the pumping really takes
        status = adapter.status()
        assert status.t < receipt.t_end and status.busy
        assert humanoid.wait_for(lambda _: adapter.clock() >= receipt.t_end + 0.1, 10.0)
        assert not adapter.status().busy
        actions = [a for _, a in humanoid.actuations()]
        assert actions == [ActionCommand("step_forward")]  # repeats did not run it again
        with pytest.raises(InvalidCommandError):
            adapter.stop()
        with pytest.raises(UnknownPrimitiveError, match="side_step_left"):
            adapter.execute("forward")

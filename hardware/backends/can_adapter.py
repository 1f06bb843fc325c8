"""What every CAN backend shares: primitives as motor-controller frames on any python-can bus.

The sim (zenoh) and real (socketcan, or any python-can interface) backends
differ only in how they open the bus; the frame layout, the keep-alive that
feeds the controller's watchdog, the closed-loop handshake and the feedback
bookkeeping are here, once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Mapping

import can

from .. import can_protocol as cp
from ..adapter import (AdapterError, AdapterInitError, AdapterOperationError, AdapterTimeoutError, Clock,
                       HardwareAdapter)
from ..profiles import STOP, ActionCommand, Actuation, BodyProfile, MotorCommand


@dataclass(frozen=True)
class CanAdapterParams:
    """Settings common to every CAN backend."""

    can_node: int = 0  # robot number k on the bus: axes 2k (left) and 2k+1 (right)
    keepalive_period: float = 0.1  # s, a moving set-point is re-sent this often (controller watchdog: 0.35 s)
    send_timeout: float = 0.05  # s a send may wait for the bus before AdapterTimeoutError
    feedback_stale: float = 1.0  # s without a heartbeat before status() reports the axis as silent


class CanAdapter(HardwareAdapter):
    """A HardwareAdapter over an already-open python-can bus (which it owns and shuts down)."""

    backend = "can"

    def __init__(self, robot_id: str, profile: BodyProfile, *, bus: can.BusABC, params: CanAdapterParams,
                 clock: Clock | None = None) -> None:
        super().__init__(robot_id, profile, clock=clock)
        self.params = params
        self.bus = bus
        self.nodes = cp.axis_nodes(params.can_node) if profile.drive == "differential" \
            else (cp.axis_nodes(params.can_node)[0],)
        self._last_motor_send = -1e18
        self._action_seq = 0
        self._heartbeats: dict[int, dict[str, Any]] = {}
        self._encoders: dict[int, dict[str, float]] = {}
        self._foreign = 0  # frames on the bus for other nodes or not decodable
        self._handshakes = 0
        try:
            self._request_closed_loop()
        except AdapterError as exc:
            self._open = False
            bus.shutdown()
            raise AdapterInitError(f"{robot_id}: the CAN bus does not take frames: {exc}") from exc

    # ---------------------------------------------------------- wire
    def _send_frame(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg, timeout=self.params.send_timeout)
        except can.CanTimeoutError as exc:
            raise AdapterTimeoutError(f"{self.robot_id}: CAN send timed out: {exc}") from exc
        except (can.CanError, OSError) as exc:
            raise AdapterOperationError(f"{self.robot_id}: CAN send failed: {exc}") from exc
        self._count_transmission()

    def _request_closed_loop(self) -> None:
        """Ask every axis for closed-loop control (the controller ignores set-points while idle)."""
        self._handshakes += 1
        for node in self.nodes:
            self._send_frame(cp.encode(node, "set_axis_state", time.time(), requested_state=cp.AXIS_STATE_CLOSED_LOOP))

    def _all_closed_loop(self) -> bool:
        return all(self._heartbeats.get(n, {}).get("axis_state") == cp.AXIS_STATE_CLOSED_LOOP for n in self.nodes)

    def _transmit(self, actuation: Actuation, now: float) -> None:
        self._drain(now)
        if not self._all_closed_loop() and not self._estopped():
            self._request_closed_loop()
        if isinstance(actuation, MotorCommand):
            for frame in cp.motor_frames(self.params.can_node, actuation, time.time()):
                self._send_frame(frame)
            self._last_motor_send = now
        elif isinstance(actuation, ActionCommand):
            self._action_seq = (self._action_seq + 1) & 0xFF
            self._send_frame(cp.action_frame(self.params.can_node, actuation.action, self._action_seq, time.time()))
        else:
            raise AdapterOperationError(f"cannot send {actuation!r} over CAN")

    def _service(self, now: float) -> None:
        self._drain(now)
        cmd = self._command
        if isinstance(cmd, MotorCommand) and cmd != STOP and now - self._last_motor_send >= self.params.keepalive_period:
            for frame in cp.motor_frames(self.params.can_node, cmd, time.time()):
                self._send_frame(frame)
            self._last_motor_send = now

    def _drain(self, now: float) -> None:
        """Read every frame waiting on the bus and keep the latest feedback per axis."""
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except (can.CanError, OSError) as exc:
                raise AdapterOperationError(f"{self.robot_id}: CAN receive failed: {exc}") from exc
            if msg is None:
                return
            try:
                frame = cp.decode(msg)
            except cp.CanDecodeError:
                self._foreign += 1
                continue
            if frame.node_id not in self.nodes or frame.remote:
                self._foreign += 1
                continue
            if frame.name == "heartbeat":
                self._heartbeats[frame.node_id] = {**frame.values, "t": now}
            elif frame.name == "get_encoder_estimates":
                self._encoders[frame.node_id] = {**frame.values, "t": now}

    def _wire_ok(self) -> bool:
        return not any(hb.get("axis_error", 0) for hb in self._heartbeats.values())

    def _estopped(self) -> bool:
        return any(hb.get("axis_error", 0) & cp.ERROR_ESTOP for hb in self._heartbeats.values())

    # ---------------------------------------------------------- extras
    def estop(self) -> None:
        """Emergency stop every axis; :meth:`clear_errors` and a new command are needed to move again."""
        for node in self.nodes:
            self._send_frame(cp.encode(node, "estop", time.time()))
        self._command = STOP if self.profile.drive == "differential" else None
        self._stop_due = self._busy_until = None

    def clear_errors(self) -> None:
        """Clear the axes' errors (after an estop or a watchdog stop) and re-enter closed-loop control."""
        for node in self.nodes:
            self._send_frame(cp.encode(node, "clear_errors", time.time()))
        self._request_closed_loop()
        self._drain(self.clock())
        self._heartbeats.clear()  # heartbeats sent before the clear still show the error: forget them

    def _feedback(self) -> Mapping[str, Any]:
        now = self.clock()
        axes = {}
        for node in self.nodes:
            hb = self._heartbeats.get(node)
            enc = self._encoders.get(node)
            axes[str(node)] = {
                "state": cp.AXIS_STATES.get(hb["axis_state"], str(hb["axis_state"])) if hb else "unknown",
                "error": hb["axis_error"] if hb else 0,
                "flags": hb["flags"] if hb else 0,
                "silent": hb is None or now - hb["t"] > self.params.feedback_stale,
                "pos": enc["pos"] if enc else float("nan"),
                "vel": enc["vel"] if enc else float("nan"),
            }
        return {"axes": axes, "foreign_frames": self._foreign, "handshakes": self._handshakes}

    def _shutdown(self) -> None:
        try:
            for node in self.nodes:
                self.bus.send(cp.encode(node, "set_axis_state", time.time(), requested_state=cp.AXIS_STATE_IDLE),
                              timeout=self.params.send_timeout)
        except Exception:
            pass  # best effort: the watchdog and the stop already sent keep the robot safe
        finally:
            self.bus.shutdown()

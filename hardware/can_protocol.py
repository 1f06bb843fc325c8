"""CAN frames to a robot's motor controller, after ODrive's "CAN simple" protocol, and a simulated controller.

Arbitration id (11-bit, standard frames only)::

    id = (node_id << 5) | cmd_id        node_id 0..63, cmd_id 0..31

A differential robot has two axes: node ``2k`` drives the left wheel and
``2k + 1`` the right one (``k`` is the robot's ``can_node``). A legged robot
has one body controller at node ``2k``, which takes :data:`ACTION` frames.
Payloads are little-endian; speeds are wheel *surface* speeds in m/s and
positions are wheel surface travel in m (not turns: the body profile is in
metres, so the wire is too). See docs/protocol.md, "CAN (ODrive "CAN simple"-like)", for the table.

Deviation from ODrive, on purpose: the watchdog is armed only while a
non-zero velocity is commanded, and a fresh Set_Input_Vel clears its error,
so a robot that stopped cleanly does not have to feed the watchdog at rest.

:class:`MotorControllerSim` is the controller's firmware as a pure object:
frames in (``handle_frame``), actuation changes and feedback frames out
(``poll``). The sim node hosts one per CAN robot; tests put one on the other
end of python-can's ``virtual`` bus.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import Any

import can

from .actions import ACTIONS_BY_CODE, action_code
from .profiles import STOP, ActionCommand, Actuation, BodyProfile, MotorCommand

# ------------------------------------------------------------------ ids and payloads

HEARTBEAT = 0x01  # controller -> host, cyclic
ESTOP = 0x02  # host -> controller
SET_AXIS_STATE = 0x07  # host -> controller
GET_ENCODER_ESTIMATES = 0x09  # controller -> host, cyclic; a remote frame with this id asks for one now
SET_INPUT_VEL = 0x0D  # host -> controller
CLEAR_ERRORS = 0x18  # host -> controller
ACTION = 0x1E  # host -> controller, legged bodies (protege extension)

AXIS_STATE_UNDEFINED = 0
AXIS_STATE_IDLE = 1
AXIS_STATE_CLOSED_LOOP = 8
AXIS_STATES = {AXIS_STATE_UNDEFINED: "undefined", AXIS_STATE_IDLE: "idle", AXIS_STATE_CLOSED_LOOP: "closed_loop"}

ERROR_WATCHDOG = 0x0001  # a moving set-point was not refreshed within the watchdog timeout
ERROR_ESTOP = 0x0002  # an Estop frame was received; Clear_Errors then Set_Axis_State to recover

FLAG_ACTION_BUSY = 0x01  # heartbeat flags: a legged action is running
FLAG_MOVING = 0x02  # a non-zero velocity set-point is active

MAX_NODE = 63
MAX_CMD = 31


@dataclass(frozen=True)
class CommandSpec:
    name: str
    cmd_id: int
    fmt: str  # struct format of the payload ("" = no payload)
    fields: tuple[str, ...]

    @property
    def dlc(self) -> int:
        return struct.calcsize(self.fmt) if self.fmt else 0


COMMANDS: dict[int, CommandSpec] = {spec.cmd_id: spec for spec in (
    CommandSpec("heartbeat", HEARTBEAT, "<IBBBx", ("axis_error", "axis_state", "flags", "action")),
    CommandSpec("estop", ESTOP, "", ()),
    CommandSpec("set_axis_state", SET_AXIS_STATE, "<I", ("requested_state",)),
    CommandSpec("get_encoder_estimates", GET_ENCODER_ESTIMATES, "<ff", ("pos", "vel")),
    CommandSpec("set_input_vel", SET_INPUT_VEL, "<ff", ("vel", "torque_ff")),
    CommandSpec("clear_errors", CLEAR_ERRORS, "", ()),
    CommandSpec("action", ACTION, "<BBxx", ("code", "seq")),
)}
COMMANDS_BY_NAME: dict[str, CommandSpec] = {spec.name: spec for spec in COMMANDS.values()}


class CanDecodeError(ValueError):
    """A frame that is not a valid protege motor-controller frame."""


def arbitration_id(node_id: int, cmd_id: int) -> int:
    if not 0 <= node_id <= MAX_NODE:
        raise ValueError(f"CAN node id {node_id!r} is outside 0..{MAX_NODE}")
    if not 0 <= cmd_id <= MAX_CMD:
        raise ValueError(f"CAN command id {cmd_id!r} is outside 0..{MAX_CMD}")
    return (node_id << 5) | cmd_id


def split_id(arb_id: int) -> tuple[int, int]:
    return arb_id >> 5, arb_id & 0x1F


def axis_nodes(can_node: int) -> tuple[int, int]:
    """(left, right) axis node ids of robot `can_node` (k -> 2k, 2k+1)."""
    if not 0 <= can_node <= MAX_NODE // 2:
        raise ValueError(f"robot CAN node {can_node!r} is outside 0..{MAX_NODE // 2}")
    return 2 * can_node, 2 * can_node + 1


def encode(node_id: int, name: str, timestamp: float = 0.0, **values: Any) -> can.Message:
    """A frame for command `name` with its payload fields (all required)."""
    spec = COMMANDS_BY_NAME.get(name)
    if spec is None:
        raise ValueError(f"unknown CAN command {name!r}; known: {', '.join(sorted(COMMANDS_BY_NAME))}")
    missing = [f for f in spec.fields if f not in values]
    extra = sorted(set(values) - set(spec.fields))
    if missing or extra:
        raise ValueError(f"{name} takes fields {spec.fields}; missing {missing}, unexpected {extra}")
    data = struct.pack(spec.fmt, *(values[f] for f in spec.fields)) if spec.fmt else b""
    return can.Message(timestamp=timestamp, arbitration_id=arbitration_id(node_id, spec.cmd_id),
                       is_extended_id=False, dlc=len(data), data=data)


def request(node_id: int, name: str, timestamp: float = 0.0) -> can.Message:
    """A remote (RTR) frame asking node `node_id` for `name` (e.g. get_encoder_estimates)."""
    spec = COMMANDS_BY_NAME[name]
    return can.Message(timestamp=timestamp, arbitration_id=arbitration_id(node_id, spec.cmd_id),
                       is_extended_id=False, is_remote_frame=True, dlc=spec.dlc)


@dataclass(frozen=True)
class DecodedFrame:
    node_id: int
    name: str
    values: dict[str, Any]
    remote: bool = False


def decode(msg: can.Message) -> DecodedFrame:
    """Decode a frame; raise CanDecodeError for extended ids, error frames, unknown commands or a wrong dlc."""
    if msg.is_extended_id:
        raise CanDecodeError(f"extended id 0x{msg.arbitration_id:08x}: this protocol uses 11-bit ids")
    if msg.is_error_frame:
        raise CanDecodeError("error frame")
    if not 0 <= msg.arbitration_id <= 0x7FF:
        raise CanDecodeError(f"id 0x{msg.arbitration_id:x} does not fit 11 bits")
    node_id, cmd_id = split_id(msg.arbitration_id)
    spec = COMMANDS.get(cmd_id)
    if spec is None:
        raise CanDecodeError(f"unknown command id 0x{cmd_id:02x} (node {node_id})")
    if msg.is_remote_frame:
        return DecodedFrame(node_id, spec.name, {}, remote=True)
    data = bytes(msg.data)
    if msg.dlc != spec.dlc or len(data) != spec.dlc:
        raise CanDecodeError(f"{spec.name} carries {spec.dlc} bytes, got dlc {msg.dlc} / {len(data)} bytes")
    values = dict(zip(spec.fields, struct.unpack(spec.fmt, data))) if spec.fmt else {}
    return DecodedFrame(node_id, spec.name, values)


# ------------------------------------------------------------------ simulated controller


@dataclass(frozen=True)
class MotorControllerParams:
    """The simulated motor controller's firmware settings."""

    watchdog_timeout: float = 0.35  # s a non-zero set-point lives without a fresh Set_Input_Vel
    heartbeat_rate: float = 5.0  # Hz, Heartbeat frames per axis
    encoder_rate: float = 20.0  # Hz, Get_Encoder_Estimates frames per axis (0 = only on request)
    start_closed_loop: bool = False  # power up in closed-loop control (else idle until Set_Axis_State)


@dataclass
class AxisSim:
    node_id: int
    state: int = AXIS_STATE_IDLE
    error: int = 0
    vel_setpoint: float = 0.0  # m/s
    t_setpoint: float = 0.0
    pos: float = 0.0  # m of wheel surface travel
    vel: float = 0.0  # m/s, estimate
    measured: bool = False  # pos/vel come from the simulator (report_wheels) rather than the set-point


@dataclass
class ControllerStats:
    handled: int = 0
    other_node: int = 0  # valid frames for someone else (normal on a shared bus)
    malformed: int = 0  # extended ids, unknown commands, wrong dlc
    rejected: int = 0  # well-formed but refused: idle axis, out-of-range value, unknown action
    watchdog_stops: int = 0
    estops: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class ControllerPoll:
    frames: list[can.Message]  # feedback to put on the bus
    actuation: Actuation | None  # a change the watchdog made (STOP), else None


@dataclass
class MotorControllerSim:
    """One robot's motor controller (two axes, or one action controller for a legged body)."""

    profile: BodyProfile
    can_node: int = 0
    params: MotorControllerParams = field(default_factory=MotorControllerParams)

    def __post_init__(self) -> None:
        left, right = axis_nodes(self.can_node)
        state = AXIS_STATE_CLOSED_LOOP if self.params.start_closed_loop else AXIS_STATE_IDLE
        self.differential = self.profile.drive == "differential"
        nodes = (left, right) if self.differential else (left,)
        self.axes: dict[int, AxisSim] = {n: AxisSim(n, state=state) for n in nodes}
        self.stats = ControllerStats()
        self.actuation: Actuation | None = STOP if self.differential else None
        self.action_code = 0
        self.action_busy_until = -math.inf
        self._action_seq: int | None = None
        self._durations = {p.command.action: p.duration for p in self.profile.primitives.values()
                           if isinstance(p.command, ActionCommand)}
        self._next_heartbeat = 0.0
        self._next_encoder = 0.0
        self._last_poll: float | None = None
        self._pending: list[can.Message] = []  # replies to remote requests

    # ---------------------------------------------------------- frames in
    def handle_frame(self, msg: can.Message, t: float) -> Actuation | None:
        """Apply one received frame; return the robot's new actuation if it changed."""
        try:
            frame = decode(msg)
        except CanDecodeError:
            self.stats.malformed += 1
            return None
        axis = self.axes.get(frame.node_id)
        if axis is None:
            self.stats.other_node += 1
            return None
        self.stats.handled += 1
        name, values = frame.name, frame.values
        if frame.remote:
            if name == "get_encoder_estimates":
                self._pending.append(self._encoder_frame(axis, t))
            elif name == "heartbeat":
                self._pending.append(self._heartbeat_frame(axis, t))
            else:
                self.stats.rejected += 1
            return None
        if name == "set_input_vel":
            vel = values["vel"]
            limit = self.profile.max_wheel_speed
            if not self.differential or axis.state != AXIS_STATE_CLOSED_LOOP or not math.isfinite(vel) \
                    or (limit > 0 and abs(vel) > limit * 1.001):
                self.stats.rejected += 1
                return None
            axis.vel_setpoint = vel
            axis.t_setpoint = t
            axis.error &= ~ERROR_WATCHDOG
            return self._update_actuation()
        if name == "set_axis_state":
            requested = values["requested_state"]
            if requested not in (AXIS_STATE_IDLE, AXIS_STATE_CLOSED_LOOP) or \
                    (requested == AXIS_STATE_CLOSED_LOOP and axis.error & ERROR_ESTOP):
                self.stats.rejected += 1
                return None
            axis.state = requested
            if requested == AXIS_STATE_IDLE:
                axis.vel_setpoint = 0.0
            return self._update_actuation()
        if name == "estop":
            self.stats.estops += 1
            for ax in self.axes.values():
                ax.state, ax.vel_setpoint = AXIS_STATE_IDLE, 0.0
                ax.error |= ERROR_ESTOP
            return self._update_actuation()
        if name == "clear_errors":
            axis.error = 0
            return None
        if name == "action":
            action = ACTIONS_BY_CODE.get(values["code"])
            if self.differential or axis.state != AXIS_STATE_CLOSED_LOOP or action is None \
                    or (action != "stop" and action not in self._durations):
                self.stats.rejected += 1
                return None
            if values["seq"] == self._action_seq:
                return None  # a resend of the action already running
            self._action_seq = values["seq"]
            self.action_code = values["code"]
            self.action_busy_until = t + self._durations.get(action, 0.0)
            self.actuation = ActionCommand(action)
            return self.actuation
        self.stats.rejected += 1  # a controller -> host frame sent to us (heartbeat, estimates)
        return None

    def report_wheels(self, left_pos: float, left_vel: float, right_pos: float, right_vel: float) -> None:
        """Feed measured wheel travel (m) and speed (m/s) from the simulator into the encoder estimates."""
        if not self.differential:
            return
        left, right = axis_nodes(self.can_node)
        for node, pos, vel in ((left, left_pos, left_vel), (right, right_pos, right_vel)):
            ax = self.axes[node]
            ax.pos, ax.vel, ax.measured = pos, vel, True

    # ---------------------------------------------------------- time passes
    def poll(self, t: float) -> ControllerPoll:
        """Run the watchdog, integrate the encoders, and return the feedback frames that are due."""
        change: Actuation | None = None
        dt = 0.0 if self._last_poll is None else max(0.0, t - self._last_poll)
        self._last_poll = t
        for ax in self.axes.values():
            if ax.vel_setpoint != 0.0 and t - ax.t_setpoint > self.params.watchdog_timeout:
                ax.vel_setpoint = 0.0
                ax.error |= ERROR_WATCHDOG
                self.stats.watchdog_stops += 1
                change = self._update_actuation() or change
            if not ax.measured:
                ax.vel = ax.vel_setpoint
                ax.pos += ax.vel * dt
        frames, self._pending = self._pending, []
        if self.params.heartbeat_rate > 0 and t >= self._next_heartbeat:
            frames += [self._heartbeat_frame(ax, t) for ax in self.axes.values()]
            self._next_heartbeat = max(self._next_heartbeat + 1.0 / self.params.heartbeat_rate, t)
        if self.differential and self.params.encoder_rate > 0 and t >= self._next_encoder:
            frames += [self._encoder_frame(ax, t) for ax in self.axes.values()]
            self._next_encoder = max(self._next_encoder + 1.0 / self.params.encoder_rate, t)
        return ControllerPoll(frames, change)

    # ---------------------------------------------------------- internals
    def _update_actuation(self) -> Actuation | None:
        if not self.differential:
            return None
        left, right = axis_nodes(self.can_node)
        new = MotorCommand(self.axes[left].vel_setpoint, self.axes[right].vel_setpoint)
        if new == self.actuation:
            return None
        self.actuation = new
        return new

    def _heartbeat_frame(self, ax: AxisSim, t: float) -> can.Message:
        flags = 0
        if t < self.action_busy_until:
            flags |= FLAG_ACTION_BUSY
        if ax.vel_setpoint != 0.0:
            flags |= FLAG_MOVING
        return encode(ax.node_id, "heartbeat", t, axis_error=ax.error, axis_state=ax.state, flags=flags,
                      action=self.action_code)

    def _encoder_frame(self, ax: AxisSim, t: float) -> can.Message:
        return encode(ax.node_id, "get_encoder_estimates", t, pos=ax.pos, vel=ax.vel)


def motor_frames(can_node: int, command: MotorCommand, timestamp: float = 0.0) -> list[can.Message]:
    """The two Set_Input_Vel frames (left, right) for a differential command."""
    left, right = axis_nodes(can_node)
    return [encode(left, "set_input_vel", timestamp, vel=command.left, torque_ff=0.0),
            encode(right, "set_input_vel", timestamp, vel=command.right, torque_ff=0.0)]


def action_frame(can_node: int, action: str, seq: int, timestamp: float = 0.0) -> can.Message:
    return encode(axis_nodes(can_node)[0], "action", timestamp, code=action_code(action), seq=seq & 0xFF)

"""Typed, versioned msgpack messages and their strict codec.

Every message is a msgpack map. Two fields are common to all of them:
``v`` (schema version, an int) and ``kind`` (the message type name). Decoding
is strict: a payload that is not a map, names another kind, carries an
unknown version, misses a field or has a field of the wrong type raises
:class:`DecodeError`. Fields a newer writer added are ignored, so readers stay
compatible with additive changes; anything else bumps ``v``.

The catalogue below is the single source for docs/protocol.md.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, ClassVar, TypeVar, Union

import msgpack

ENCODING_MIME = "application/msgpack"

M = TypeVar("M", bound="Message")


class DecodeError(ValueError):
    """A payload that does not decode into the expected message."""


@dataclass
class Message:
    """Base of every message. Subclasses set KIND and VERSION."""

    KIND: ClassVar[str] = "message"
    VERSION: ClassVar[int] = 1

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"v": self.VERSION, "kind": self.KIND}
        for f in dataclasses.fields(self):
            out[f.name] = _plain(getattr(self, f.name))
        return out

    def encode(self) -> bytes:
        return msgpack.packb(self.to_dict(), use_bin_type=True)

    @classmethod
    def zenoh_encoding(cls) -> str:
        """The zenoh encoding string for this message: mime type plus schema."""
        return f"{ENCODING_MIME};protege.{cls.KIND}/{cls.VERSION}"

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        try:
            obj = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several unrelated types
            raise DecodeError(f"not msgpack: {exc}") from None
        return cls.from_dict(obj)

    @classmethod
    def from_dict(cls: type[M], obj: Any) -> M:
        if not isinstance(obj, dict):
            raise DecodeError(f"{cls.KIND}: payload is a {type(obj).__name__}, not a map")
        kind = obj.get("kind")
        if kind != cls.KIND:
            raise DecodeError(f"expected kind {cls.KIND!r}, got {kind!r}")
        version = obj.get("v")
        if version != cls.VERSION:
            raise DecodeError(f"{cls.KIND}: unknown schema version {version!r} (this reader knows {cls.VERSION})")
        return _build(cls, obj, cls.KIND)


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, memoryview):
        return bytes(value)
    return value


@lru_cache(maxsize=None)
def _hints(cls: type) -> tuple[tuple[str, Any, bool], ...]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        out.append((f.name, hints[f.name], has_default))
    return tuple(out)


def _build(cls: type, obj: dict, where: str) -> Any:
    kwargs = {}
    for name, hint, has_default in _hints(cls):
        if name not in obj:
            if has_default:
                continue
            raise DecodeError(f"{where}: missing field {name!r}")
        kwargs[name] = _convert(obj[name], hint, f"{where}.{name}")
    return cls(**kwargs)


def _convert(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where)
            except DecodeError as exc:
                errors.append(str(exc))
        raise DecodeError(errors[0] if errors else f"{where}: bad value")
    if origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, list):
            raise DecodeError(f"{where}: expected a list, got {type(value).__name__}")
        return [_convert(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        kt, vt = typing.get_args(hint)
        if not isinstance(value, dict):
            raise DecodeError(f"{where}: expected a map, got {type(value).__name__}")
        return {_convert(k, kt, where): _convert(v, vt, f"{where}[{k!r}]") for k, v in value.items()}
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise DecodeError(f"{where}: expected a map, got {type(value).__name__}")
        return _build(hint, value, where)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise DecodeError(f"{where}: expected a number, got {type(value).__name__}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise DecodeError(f"{where}: expected an integer, got {type(value).__name__}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise DecodeError(f"{where}: expected a boolean, got {type(value).__name__}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise DecodeError(f"{where}: expected a string, got {type(value).__name__}")
        return value
    if hint is bytes:
        if not isinstance(value, (bytes, bytearray)):
            raise DecodeError(f"{where}: expected bytes, got {type(value).__name__}")
        return bytes(value)
    if hint is Any:
        return value
    raise TypeError(f"unsupported field type {hint!r} at {where}")  # a bug in a schema, not in a payload


# ------------------------------------------------------------------ catalogue


@dataclass
class Clock(Message):
    """Sim time. In lockstep the next tick waits for every lockstep node's Ack."""

    KIND: ClassVar[str] = "clock"
    tick: int
    t: float  # sim time, s
    dt: float  # tick length, s
    lockstep: bool = False


@dataclass
class Ack(Message):
    """A lockstep node has finished its work for `tick`."""

    KIND: ClassVar[str] = "ack"
    node: str
    tick: int


@dataclass
class CameraFrame(Message):
    """One camera image. `data` is row-major pixels (`format` gray8 or bgr8) or an encoded image (jpeg, png)."""

    KIND: ClassVar[str] = "camera_frame"
    seq: int
    t_capture: float  # s (sim time under a sim clock)
    camera: str
    width: int
    height: int
    format: str  # "gray8" | "bgr8" | "jpeg" | "png"
    data: bytes


@dataclass
class RobotDetection:
    id: str  # robot name from the team file ("" when the hat id is not in the team)
    hat: int  # ArUco id read from the hat
    x: float  # m, field frame, at the hat's height projected to the floor
    y: float
    theta: float  # rad, heading
    confidence: float  # 0..1
    px: float  # pixel position of the hat centre
    py: float


@dataclass
class BallDetection:
    x: float
    y: float
    confidence: float
    px: float = 0.0
    py: float = 0.0


@dataclass
class DetectionFrame(Message):
    """Everything seen in one camera frame (after SSL-Vision's SSL_DetectionFrame)."""

    KIND: ClassVar[str] = "detection_frame"
    seq: int
    t_capture: float
    t_sent: float
    camera: str
    robots: list[RobotDetection] = field(default_factory=list)
    balls: list[BallDetection] = field(default_factory=list)


@dataclass
class RobotPose(Message):
    """One robot's pose from one camera frame (fan-out of DetectionFrame)."""

    KIND: ClassVar[str] = "robot_pose"
    robot: str
    seq: int
    t_capture: float
    x: float
    y: float
    theta: float
    confidence: float
    camera: str = ""


@dataclass
class EpisodeEvent(Message):
    """Referee events: start, goal, own_goal, timeout, reset, end."""

    KIND: ClassVar[str] = "episode_event"
    episode: int
    event: str
    t: float
    seed: int = 0
    robot: str = ""  # who the episode is about (the robot playing), if anyone
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass
class TruthRobot:
    id: str
    x: float
    y: float
    theta: float


@dataclass
class Truth(Message):
    """Ground truth from the simulator. For evaluation only; the imitator never subscribes."""

    KIND: ClassVar[str] = "truth"
    tick: int
    t: float
    robots: list[TruthRobot]
    ball_x: float
    ball_y: float


@dataclass
class CommandRecord(Message):
    """A primitive a robot process executed (its own command log). Published under truth/: evaluator only."""

    KIND: ClassVar[str] = "command_record"
    robot: str
    primitive: str
    t_start: float  # s, when the command was sent
    duration: float  # s, nominal duration of the primitive
    skill: str = ""
    delivered: bool = True  # False when the adapter knows it was not delivered


@dataclass
class Prediction(Message):
    """What the imitator predicts a demonstrator does next."""

    KIND: ClassVar[str] = "prediction"
    t: float
    imitator: str
    demonstrator: str
    item: str  # primitive or behaviour name
    confidence: float


@dataclass
class Recognized(Message):
    """One recognized piece of a demonstrator's motion, in the imitator's own primitives."""

    KIND: ClassVar[str] = "recognized"
    t: float
    imitator: str
    demonstrator: str
    label: str  # primitive name, "idle" or "gap"
    start_t: float
    end_t: float
    frames: int
    dx: float  # state change over the piece, robot frame at its start
    dy: float
    dtheta: float
    score: float  # length-normalised log-likelihood (gap/idle: the best rejected score)


@dataclass
class LearningPreference(Message):
    """Learning preference of every demonstrator, 0..1."""

    KIND: ClassVar[str] = "learning_preference"
    t: float
    imitator: str
    lp: dict[str, float]


@dataclass
class NodeStatus(Message):
    """Heartbeat of a node: state, uptime, and its counters (drops per key and more)."""

    KIND: ClassVar[str] = "node_status"
    node: str
    role: str
    state: str  # "starting" | "running" | "stopping"
    pid: int
    t_wall: float  # s since the epoch
    uptime: float
    counters: dict[str, int] = field(default_factory=dict)


CATALOGUE: tuple[type[Message], ...] = (
    Clock,
    Ack,
    CameraFrame,
    DetectionFrame,
    RobotPose,
    EpisodeEvent,
    Truth,
    CommandRecord,
    Prediction,
    Recognized,
    LearningPreference,
    NodeStatus,
)
BY_KIND: dict[str, type[Message]] = {m.KIND: m for m in CATALOGUE}


def register(message_type: type[M]) -> type[M]:
    """Add a message type defined elsewhere (e.g. a backend's wire message) to the catalogue."""
    BY_KIND[message_type.KIND] = message_type
    return message_type


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any known kind (for generic tools like `protege spy`)."""
    try:
        obj = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:
        raise DecodeError(f"not msgpack: {exc}") from None
    if not isinstance(obj, dict):
        raise DecodeError(f"payload is a {type(obj).__name__}, not a map")
    kind = obj.get("kind")
    cls = BY_KIND.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise DecodeError(f"unknown kind {kind!r}")
    return cls.from_dict(obj)

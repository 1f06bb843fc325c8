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
import threading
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
        """The message as plain msgpack-ready data (nested records become maps)."""
        return msgpack.unpackb(self.encode(), raw=False)

    def encode(self) -> bytes:
        # a (non-slotted) dataclass instance's __dict__ holds exactly its fields, in declaration order; lists of
        # records become lists of their maps here (what `default` would do one call at a time, a third slower)
        obj = {"v": self.VERSION, "kind": self.KIND, **self.__dict__}
        for name, record in _record_lists(type(self)):
            items = obj[name]
            if type(items) is list:
                obj[name] = [x.__dict__ if type(x) is record else x for x in items]
        packer = getattr(_packers, "packer", None)
        if packer is None:
            packer = _packers.packer = msgpack.Packer(use_bin_type=True, default=_record_to_map)
        try:
            return packer.pack(obj)
        except BaseException:
            _packers.packer = None  # never reuse a packer an error left half-way
            raise

    @classmethod
    def zenoh_encoding(cls) -> str:
        """The zenoh encoding string for this message: mime type plus schema."""
        return f"{ENCODING_MIME};protege.{cls.KIND}/{cls.VERSION}"

    @classmethod
    def decode(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
        return cls.from_payload(payload, _unpack)

    @classmethod
    def from_payload(cls: type[M], payload: bytes | bytearray | memoryview, unpack: Any) -> M:
        """Decode `payload` with ``unpack(payload)`` (msgpack with the caller's limits; its errors are the
        caller's to name). The maps it returns are this call's own, so the fast path makes them the records'
        attribute dicts instead of copying them; on anything unusual the payload is unpacked again and
        :meth:`from_dict` decides, naming the problem."""
        obj = unpack(payload)
        if type(obj) is dict and obj.get("kind") == cls.KIND and obj.get("v") == cls.VERSION:
            try:
                return _fast_decoder(cls, True)(obj)
            except _Slow:
                obj = unpack(payload)  # the fast path may have changed it half-way
        return cls.from_dict(obj)

    @classmethod
    def from_dict(cls: type[M], obj: Any) -> M:
        if type(obj) is not dict:
            raise DecodeError(f"{cls.KIND}: payload is a {type(obj).__name__}, not a map")
        kind = obj.get("kind")
        if kind != cls.KIND:
            raise DecodeError(f"expected kind {cls.KIND!r}, got {kind!r}")
        version = obj.get("v")
        if version != cls.VERSION:
            raise DecodeError(f"{cls.KIND}: unknown schema version {version!r} (this reader knows {cls.VERSION})")
        try:
            return _fast_decoder(cls, False)(obj)
        except _Slow:  # something the fast path does not take: the checked decoder decides and names the problem
            pass
        try:
            return _record_decoder(cls)(obj)
        except _Bad as bad:
            raise DecodeError(f"{cls.KIND}{bad.path}: {bad.problem}") from None


#: One msgpack packer per thread (a packer is not thread-safe; making one per message costs a third of a frame's).
_packers = threading.local()


@lru_cache(maxsize=None)
def _record_lists(cls: type) -> tuple[tuple[str, type], ...]:
    """(field, record type) of every field of `cls` that is a list of records."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if typing.get_origin(hint) is list and dataclasses.is_dataclass(typing.get_args(hint)[0]):
            out.append((f.name, typing.get_args(hint)[0]))
    return tuple(out)


def _unpack(payload: bytes | bytearray | memoryview) -> Any:
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types
        raise DecodeError(f"not msgpack: {exc}") from None


# ------------------------------------------------------------------ codec internals
# Decoders are compiled once per record type from its type hints, so the per-sample
# cost is a dict lookup and a type check per field; the error path builds the message.


class _Bad(Exception):
    def __init__(self, problem: str, path: str = "") -> None:
        self.problem, self.path = problem, path


def _record_to_map(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return obj.__dict__
    if isinstance(obj, memoryview):
        return bytes(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _expect(kind: str, value: Any) -> _Bad:
    return _Bad(f"expected {kind}, got {type(value).__name__}")


def _to_float(v: Any) -> float:
    t = type(v)
    if t is float:
        return v
    if t is int:
        return float(v)
    raise _expect("a number", v)


def _to_int(v: Any) -> int:
    if type(v) is int:
        return v
    raise _expect("an integer", v)


def _to_bool(v: Any) -> bool:
    if type(v) is bool:
        return v
    raise _expect("a boolean", v)


def _to_str(v: Any) -> str:
    if type(v) is str:
        return v
    raise _expect("a string", v)


def _to_bytes(v: Any) -> bytes:
    if type(v) is bytes:
        return v
    if type(v) is bytearray:
        return bytes(v)
    raise _expect("bytes", v)


def _any(v: Any) -> Any:
    return v


_SCALARS: dict[Any, Any] = {float: _to_float, int: _to_int, bool: _to_bool, str: _to_str, bytes: _to_bytes, Any: _any}


@lru_cache(maxsize=None)
def _converter(hint: Any):
    if hint in _SCALARS:
        return _SCALARS[hint]
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        options = [_converter(a) for a in typing.get_args(hint) if a is not type(None)]
        optional = type(None) in typing.get_args(hint)

        def union(v: Any) -> Any:
            if v is None and optional:
                return None
            first: _Bad | None = None
            for conv in options:
                try:
                    return conv(v)
                except _Bad as bad:
                    first = first or bad
            raise first or _Bad("bad value")

        return union
    if origin is list:
        (item_hint,) = typing.get_args(hint)
        item = _converter(item_hint)

        def as_list(v: Any) -> list:
            if type(v) is not list:
                raise _expect("a list", v)
            out = []
            for i, x in enumerate(v):
                try:
                    out.append(item(x))
                except _Bad as bad:
                    raise _Bad(bad.problem, f"[{i}]{bad.path}") from None
            return out

        return as_list
    if origin is dict:
        key_conv, val_conv = (_converter(a) for a in typing.get_args(hint))

        def as_dict(v: Any) -> dict:
            if type(v) is not dict:
                raise _expect("a map", v)
            out = {}
            for k, x in v.items():
                try:
                    out[key_conv(k)] = val_conv(x)
                except _Bad as bad:
                    raise _Bad(bad.problem, f"[{k!r}]{bad.path}") from None
            return out

        return as_dict
    if dataclasses.is_dataclass(hint):
        return _record_decoder(hint)
    raise TypeError(f"unsupported field type {hint!r}")  # a bug in a schema, not in a payload


@lru_cache(maxsize=None)
def _record_decoder(cls: type):
    hints = typing.get_type_hints(cls)
    plan = []
    for f in dataclasses.fields(cls):
        optional = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        plan.append((f.name, _converter(hints[f.name]), optional))

    def decode_record(obj: Any) -> Any:
        if type(obj) is not dict:
            raise _expect("a map", obj)
        kwargs = {}
        for name, conv, optional in plan:
            try:
                value = obj[name]
            except KeyError:
                if optional:
                    continue
                raise _Bad(f"missing field {name!r}") from None
            try:
                kwargs[name] = conv(value)
            except _Bad as bad:
                raise _Bad(bad.problem, f".{name}{bad.path}") from None
        return cls(**kwargs)

    return decode_record


# ------------------------------------------------------------------ the fast path
# Why a second decoder: the checked one above costs a closure call per field and per list item (about 13 us of a
# 5-robot detection frame, a quarter of what a node spends per message). This one is generated as straight-line
# code per record type and builds instances without running __init__. It only ever accepts a subset of what the
# checked decoder accepts, giving the same result (tests/test_codec_fast.py); on anything else (a wrong type, a
# missing field, a union) it raises _Slow and the checked decoder runs, so errors are named exactly as before.


class _Slow(Exception):
    pass


_FAST_SCALARS = {int: "int", str: "str", bool: "bool"}


def _fast_float(v: Any) -> float:
    if type(v) is int:
        return float(v)
    raise _Slow


def _fast_floats(v: Any) -> list:
    if type(v) is not list:
        raise _Slow
    return [x if type(x) is float else _fast_float(x) for x in v]


def _fast_bytes(v: Any) -> bytes:
    if type(v) is bytearray:
        return bytes(v)
    raise _Slow


def _fast_delegate(conv: Any) -> Any:
    def run(v: Any) -> Any:
        try:
            return conv(v)
        except _Bad:
            raise _Slow from None

    return run


@lru_cache(maxsize=None)
def _fast_decoder(cls: type, adopt: bool):
    """Straight-line decoder of record type `cls`: the instance, or _Slow (which includes a missing field,
    optional or not: what protege writes has every field). With `adopt` the map is the caller's to give away:
    when it holds exactly the fields (and, for a message, ``v`` and ``kind``), it becomes the instance's
    ``__dict__``, converted values written back; without, it is left as it was."""
    hints = typing.get_type_hints(cls)
    env: dict[str, Any] = {"_Slow": _Slow, "_new": object.__new__, "_cls": cls, "_fast_float": _fast_float,
                           "_fast_floats": _fast_floats, "_fast_bytes": _fast_bytes}
    params = getattr(cls, "__dataclass_params__", None)
    by_init = ("__post_init__" in dir(cls) or getattr(cls, "__slots__", None) is not None
               or (params is not None and params.frozen))
    adopt = adopt and not by_init
    fields = dataclasses.fields(cls)
    take = "; ".join(f"v{i} = obj[{f.name!r}]" for i, f in enumerate(fields))
    lines = ["def decode(obj):", "    if type(obj) is not dict:", "        raise _Slow", "    try:",
             f"        {take}", "    except KeyError:", "        raise _Slow from None"]
    put_back: list[str] = []  # fields whose value the checks may replace (written back into an adopted map)
    for i, f in enumerate(fields):
        v = f"v{i}"
        hint = hints[f.name]
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if hint is float:
            lines += [f"    if type({v}) is not float:", f"        {v} = _fast_float({v})"]
            if adopt:
                lines.append(f"        obj[{f.name!r}] = {v}")
        elif hint in _FAST_SCALARS:
            lines += [f"    if type({v}) is not {_FAST_SCALARS[hint]}:", "        raise _Slow"]
        elif hint is bytes:
            lines += [f"    if type({v}) is not bytes:", f"        {v} = _fast_bytes({v})"]
            if adopt:
                lines.append(f"        obj[{f.name!r}] = {v}")
        elif hint is Any:
            pass
        elif origin is list and dataclasses.is_dataclass(args[0]):
            env[f"r{i}"] = _fast_decoder(args[0], adopt)
            lines += [f"    if type({v}) is not list:", "        raise _Slow", f"    {v} = [r{i}(x) for x in {v}]"]
            put_back.append(f.name)
        elif origin is list and args[0] is float:
            lines += [f"    {v} = _fast_floats({v})"]
            put_back.append(f.name)
        elif origin is list and args[0] in _FAST_SCALARS:
            lines += [f"    if type({v}) is not list:", "        raise _Slow", f"    for x in {v}:",
                      f"        if type(x) is not {_FAST_SCALARS[args[0]]}:", "            raise _Slow"]
        elif dataclasses.is_dataclass(hint):
            env[f"r{i}"] = _fast_decoder(hint, adopt)
            lines += [f"    {v} = r{i}({v})"]
            put_back.append(f.name)
        else:  # unions, maps, lists of lists: the checked converter, its errors turned into _Slow
            env[f"c{i}"] = _fast_delegate(_converter(hint))
            lines += [f"    {v} = c{i}({v})"]
            put_back.append(f.name)
    values = ", ".join(f"{f.name!r}: v{i}" for i, f in enumerate(fields))
    if by_init:
        lines.append(f"    return _cls(**{{{values}}})")
    else:  # what __init__ would do for a plain dataclass: its fields in declaration order, nothing else
        if adopt:
            message = issubclass(cls, Message)
            lines.append(f"    if len(obj) == {len(fields) + 2 * message}:  # exactly the fields: the map is the record's")
            if message:
                lines.append("        del obj['v'], obj['kind']")
            lines += [f"        obj[{name!r}] = v{[f.name for f in fields].index(name)}" for name in put_back]
            lines += ["        inst = _new(_cls)", "        inst.__dict__ = obj", "        return inst"]
        lines += ["    inst = _new(_cls)", f"    inst.__dict__ = {{{values}}}", "    return inst"]
    exec("\n".join(lines), env)  # noqa: S102 - code generated from the class' own type hints, no input in it
    return env["decode"]


# ------------------------------------------------------------------ catalogue


@dataclass
class Clock(Message):
    """Sim time. In lockstep the next tick waits for every lockstep node's Ack."""

    KIND: ClassVar[str] = "clock"
    tick: int
    t: float  # sim time, s
    dt: float  # tick length, s
    lockstep: bool = False
    run: str = ""  # id of the sim run (epoch): a new id means time restarted, so every follower resets
    resend: int = 0  # how often the master has re-sent this tick (0: the first time): a re-send is another message


@dataclass
class Ack(Message):
    """A lockstep node has finished its work for `tick`."""

    KIND: ClassVar[str] = "ack"
    node: str  # informative: the master takes the sender from the key (ack/<node>), never from here
    tick: int
    run: str = ""  # the run (Clock.run) the acked tick belongs to; an ack of another run is refused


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
class TruthView:
    """What one camera frame rendered at this tick could show: a detector can be asked to find exactly these."""

    camera: str
    seq: int  # the CameraFrame's seq
    hats: list[int]  # hat ids wholly in the frame and not hidden by anything nearer
    ball: bool  # the ball is in the frame and at most a quarter of it is hidden


@dataclass
class Truth(Message):
    """Ground truth from the simulator. For evaluation only; the imitator never subscribes."""

    KIND: ClassVar[str] = "truth"
    tick: int
    t: float
    robots: list[TruthRobot]
    ball_x: float
    ball_y: float
    views: list[TruthView] = field(default_factory=list)  # one per camera frame rendered at this tick


@dataclass
class EpisodeTruth(Message):
    """Where the sim placed everything at an episode's start (and where the ball was at its end), on
    ``truth/episode``: for the evaluator only. The episode events every node hears carry none of it."""

    KIND: ClassVar[str] = "episode_truth"
    episode: int
    event: str  # "start", or the outcome ("goal", "own_goal", "timeout")
    t: float
    seed: int = 0
    robot: str = ""  # who the episode is about ("" = everyone)
    robots: dict[str, list[float]] = field(default_factory=dict)  # robot -> [x, y, theta] (start only)
    ball: list[float] = field(default_factory=list)  # [x, y]


@dataclass
class CameraCalibration(Message):
    """A camera's calibration as the vision server uses it: lens and pose (published whenever it changes)."""

    KIND: ClassVar[str] = "camera_calibration"
    camera: str
    width: int
    height: int
    K: list[float]  # 3x3 camera matrix, row by row
    dist: list[float]  # OpenCV distortion coefficients (k1, k2, p1, p2, k3[, k4, k5, k6])
    R: list[float]  # 3x3 world-to-camera rotation, row by row (x_cam = R x_world + t)
    t: list[float]  # m
    position: list[float]  # camera centre in the field frame, m
    reprojection_error_px: float  # RMS of the field-marker corners under this calibration
    markers: list[int]  # field markers the pose was solved from
    intrinsics_error_px: float = 0.0  # RMS of the board calibration that gave K and dist (0: not measured)
    intrinsics_source: str = ""  # where K and dist came from
    focal_estimated: bool = False  # the focal length was searched for from the field markers (no lens given)
    t_calibrated: float = 0.0  # s since the epoch, when this calibration was made
    t_sent: float = 0.0
    changes: int = 0  # how many calibrations this server has used since it started (1 = the first)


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
    #: The score of an idle or gap piece with no rejected candidate: finite, so every node's bounds accept it.
    NO_SCORE: ClassVar[float] = -1.0e6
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
    score: float  # length-normalised log-likelihood (gap/idle: the best rejected score, else NO_SCORE)


@dataclass
class LearningPreference(Message):
    """Learning preference of every demonstrator, 0..1."""

    KIND: ClassVar[str] = "learning_preference"
    t: float
    imitator: str
    lp: dict[str, float]


@dataclass
class DecisionCandidate:
    name: str  # an item of the repertoire (with "x<k>" for a parameterized one)
    score: float  # the policy's score for it (higher is better; see docs/acting.md for what each path scores)


@dataclass
class Decision(Message):
    """One decision of a playing imitator and what followed, published when the item it chose ended."""

    KIND: ClassVar[str] = "decision"
    t: float  # s, when it decided
    imitator: str
    episode: int  # the referee's episode number (-1 before any)
    item: str  # what it chose
    primitives: list[str]  # what that meant, primitive by primitive
    behaviour: bool  # a behaviour (several primitives), not a single primitive
    path: str  # what decided: "vote", "model", "stall" or "prediction"
    score: float
    candidates: list[DecisionCandidate] = field(default_factory=list)  # the best-scored ones, best first
    features: list[float] = field(default_factory=list)  # the situation features it decided in (docs/acting.md)
    pose: list[float] = field(default_factory=list)  # [x, y, theta] of itself, from vision, at the decision
    ball: list[float] = field(default_factory=list)  # [x, y] of the ball it acted on ([] = none)
    predicted: list[float] = field(default_factory=list)  # [dx, dy, dtheta] it expected (its frame at the decision)
    actual: list[float] = field(default_factory=list)  # [dx, dy, dtheta] vision showed by the end
    ended: str = ""  # "done" (every primitive sent), "robot" or "ball" (departed from the prediction), "stopped"
    t_end: float = 0.0  # s, when it ended
    model: str = ""  # whose forward model's prediction decided ("" where none did)


@dataclass
class ModelItem:
    """One behaviour of one forward model, as the imitator's repertoire query shows it."""

    name: str
    primitives: list[str]  # flattened sequence; a parameterized behaviour: its repeated unit
    repeat: bool  # parameterized: stands for the unit k >= 2 times
    permanency: float
    permanent: bool
    candidate: bool  # in the main model's candidate buffer (not yet the imitator's)
    source: str  # the demonstrator whose model created it
    uses: int
    usefulness: float
    ks: dict[str, int] = field(default_factory=dict)  # parameterized: how often each k was matched


@dataclass
class ModelTable:
    """One forward model: "main" (the imitator's) or a demonstrator's."""

    name: str
    matrix_size: int  # n of its n x n prediction matrix (primitives + behaviours)
    items: list[ModelItem] = field(default_factory=list)


@dataclass
class ModelAccuracy:
    """Next-item predictions evaluated on one demonstrator's stream."""

    demonstrator: str
    right: int  # its own model's right predictions ...
    total: int  # ... out of this many
    main_right: int  # the main model's, on the same stream
    main_total: int


@dataclass
class GapBridges:
    seen: int
    bridged: int
    unbridged: int
    by: dict[str, int] = field(default_factory=dict)  # bridging item -> gaps it bridged


@dataclass
class ImitatorModel(Message):
    """The imitator's repertoire and learning state: the reply of the ``imitator/<id>/model`` queryable."""

    KIND: ClassVar[str] = "imitator_model"
    t: float
    imitator: str
    mode: str  # "observe" | "play"
    repertoire: str  # what acting chooses from: "learned" | "pooled" | "primitives_only"
    learning: bool  # a learner exists (False: nothing below but the primitives)
    primitives: list[str] = field(default_factory=list)
    lp: dict[str, float] = field(default_factory=dict)
    models: list[ModelTable] = field(default_factory=list)
    accuracy: list[ModelAccuracy] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)  # created, promoted, killed, ...
    gaps: GapBridges = field(default_factory=lambda: GapBridges(0, 0, 0))
    experiences: int = 0  # situations with outcomes acting draws on
    episodes_played: int = 0
    state_path: str = ""  # where the learned state is saved ("" = nowhere)
    saves: int = 0  # state files written by this run
    resumed_from: str = ""  # the state file this run started from ("" = from scratch)


@dataclass
class NodeStatus(Message):
    """Heartbeat of a node: state, uptime, and its counters (drops per key and more)."""

    KIND: ClassVar[str] = "node_status"
    node: str
    role: str
    state: str  # "starting" | "running" | "stopping" (a node may add its own, e.g. the vision server's "uncalibrated")
    pid: int
    t_wall: float  # s since the epoch
    uptime: float
    counters: dict[str, int] = field(default_factory=dict)
    detail: str = ""  # why the node is in that state, when it is not simply running


# ---------------------------------------------------------------- robots and their wires


@dataclass
class RobotStatus(Message):
    """A demonstrator's state, on robot/<id>/status (about once a second and on every change of state)."""

    KIND: ClassVar[str] = "robot_status"
    robot: str
    t: float  # s, the robot's clock (sim time under a sim clock)
    state: str  # "waiting" (no episode yet) | "playing" | "paused" (someone else's episode, or it ended)
    episode: int  # the last episode event's number (-1 before any)
    body: str
    skill: str
    adapter: str
    phase: str = ""  # what the skill was doing at its last decision (e.g. "approach", "push", "blind")
    last_primitive: str = ""
    executed: int = 0  # primitives executed since the process started
    idle: int = 0  # decisions that chose to stand still (no fresh pose of me or of the ball, or by skill)
    adapter_errors: int = 0
    last_error: str = ""
    adapter_healthy: bool = True
    pose_age: float = -1.0  # s since my own pose was captured (-1: never seen)
    ball_age: float = -1.0  # s since the ball was captured (-1: never seen)


@dataclass
class IRPacket(Message):
    """One IR transmission as it left the robot's remote (before any loss)."""

    KIND: ClassVar[str] = "ir_packet"
    robot: str  # the robot the packet is for (also the key's robot chunk)
    t_sent: float  # s, sender clock (sim time under a sim clock) when it went on the air
    sender: str  # who transmitted (the robot process' remote); collisions happen between different senders
    data: bytes  # the 2-byte packet (hardware/ir_protocol.py)
    repeat: int = 0  # 0 first transmission, 1.. repeats, -1 keep-alive


@dataclass
class CanFrame(Message):
    """One classic CAN frame on a robot's CAN key (``is_rx`` is the receiver's business and not sent)."""

    KIND: ClassVar[str] = "can_frame"
    arbitration_id: int
    is_extended_id: bool
    dlc: int
    data: bytes
    timestamp: float  # s, the sender's clock (epoch seconds, like python-can)
    is_remote_frame: bool = False
    is_error_frame: bool = False
    sender: str = ""  # random id of the sending bus instance


CATALOGUE: tuple[type[Message], ...] = (
    Clock,
    Ack,
    CameraFrame,
    CameraCalibration,
    DetectionFrame,
    RobotPose,
    EpisodeEvent,
    EpisodeTruth,
    Truth,
    CommandRecord,
    Prediction,
    Recognized,
    LearningPreference,
    Decision,
    ImitatorModel,
    NodeStatus,
    RobotStatus,
    IRPacket,
    CanFrame,
)
BY_KIND: dict[str, type[Message]] = {m.KIND: m for m in CATALOGUE}


def register(message_type: type[M]) -> type[M]:
    """Add a message type defined elsewhere (e.g. a backend's wire message) to the catalogue."""
    BY_KIND[message_type.KIND] = message_type
    return message_type


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any known kind (for generic tools like `protege spy`); unknown fields are ignored."""
    obj = _unpack(payload)
    if type(obj) is not dict:
        raise DecodeError(f"payload is a {type(obj).__name__}, not a map")
    kind = obj.get("kind")
    cls = BY_KIND.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise DecodeError(f"unknown kind {kind!r}")
    return cls.from_dict(obj)

"""Input bounds: what a node refuses before a message reaches its handler.

The codecs make sure a payload has the right *shape*; a payload can still be
the right shape and do lasting damage: a detection stamped 10^9 s in the future
makes every later pose look stale forever, a pose of 1e308 m turns into
recognised pieces of that size, a 39 MB detection frame stalls every robot
while it is parsed. So every subscription of a :class:`~protege.runtime.node.Node`
goes through :class:`InputBounds` before its handler sees anything (on the node's thread, in the order the
samples arrived, so what the bounds remember is as if judged on arrival):

1. size: a payload longer than its kind's limit is refused before it is parsed
   (``too_large``); lists, maps and strings longer than the limits are refused
   *while* msgpack parses, before any of them is built (``too_many_records``);
2. numbers: NaN or inf anywhere (``not_finite``), a confidence outside 0..1, a
   heading beyond any sense, a camera frame whose size does not match its
   pixels (``out_of_range``);
3. time: a capture or event time ahead of the node's own clock by more than
   ``max_future`` (``future``). The clock is the latest tick *received*, followed
   by the same rules as the node's clock (runtime/clock.py), so a node busy with
   a backlog does not refuse the present, and a forged tick does not open the
   future;
4. place: a pose or ball outside the field plus ``field_margin`` (``out_of_field``;
   without a known field, beyond ``max_abs_coordinate``), or farther from the
   last one than a robot or a ball can move in the time between them
   (``too_fast``; a genuine teleport is taken once a second sighting confirms
   it, and every episode ``reset``/``start`` forgets the last places);
5. truth where robots listen: an episode event that names where anything is (a ``robots`` or ``ball`` in its
   detail, ``placement``): the referee announces, vision alone says where things are.

In a detection frame each robot or ball record is judged on its own: a bad
record is dropped and counted, the rest of the frame goes on. Every refusal is
counted by the node as ``rejected/<key>/<reason>`` (shown by ``protege nodes``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import threading
from dataclasses import dataclass
from math import hypot, isfinite
from typing import TYPE_CHECKING, Any, Callable

import msgpack

from .geometry import FieldSpec
from .messages import (
    BallDetection,
    CameraFrame,
    Clock,
    DecodeError,
    DetectionFrame,
    EpisodeEvent,
    Message,
    Recognized,
    RobotDetection,
    RobotPose,
    Truth,
)

if TYPE_CHECKING:
    from .clock import SimClock

#: Environment variable through which the launcher hands every node the team's field (JSON of FieldSpec fields).
FIELD_ENV = "PROTEGE_FIELD"

#: Every reason a message or record can be refused for (the last chunk of its counter).
REASONS = ("too_large", "too_many_records", "not_finite", "out_of_range", "future", "out_of_field", "too_fast",
           "placement")


@dataclass(frozen=True)
class BoundsParams:
    """Limits on what any node accepts. Generous for real traffic, far below what does damage."""

    max_payload: int = 256 * 1024  # bytes of any message but a camera frame (a 20-robot detection frame: ~2 kB)
    max_camera_payload: int = 64 * 1024 * 1024  # bytes of a camera frame (4K bgr8: 25 MB)
    max_records: int = 256  # items of any one list (robots, balls, a frame's records)
    max_map: int = 1024  # entries of any one map (a status' counters, an event's detail)
    max_string: int = 64 * 1024  # characters of any one string
    max_camera_side: int = 16384  # pixels of a camera frame's width or height
    max_future: float = 1.0  # s a capture or event time may be ahead of the node's clock
    field_margin: float = 0.5  # m beyond the field's walls (and nets) a pose may be
    max_abs_coordinate: float = 100.0  # m: the bound when the node does not know the field
    max_heading: float = 1000.0  # rad: a heading beyond this is no measurement
    max_robot_speed: float = 3.0  # m/s: faster than any of the team's bodies
    max_ball_speed: float = 10.0  # m/s: a hard kick
    speed_jitter: float = 0.15  # m a sighting may move on top of speed * dt (vision noise, a misread hat)
    speed_window: float = 1.0  # s: a last sighting older than this is not compared with


class Rejected(Exception):
    """A payload refused by the bounds, with the reason it is counted under."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(detail or reason)
        self.reason = reason


def field_from_env(env: dict[str, str] | None = None) -> FieldSpec | None:
    """The team's field as the launcher handed it (``$PROTEGE_FIELD``), or None when unknown."""
    text = (os.environ if env is None else env).get(FIELD_ENV)
    if not text:
        return None
    try:
        table = json.loads(text)
        names = {f.name for f in dataclasses.fields(FieldSpec)}
        return FieldSpec(**{k: float(v) for k, v in table.items() if k in names})
    except (ValueError, TypeError, AttributeError):
        return None


def field_env(spec: FieldSpec) -> str:
    """What the launcher puts in ``$PROTEGE_FIELD`` for `spec`."""
    return json.dumps(dataclasses.asdict(spec))


def decode_bounded(message_type: type[Message], payload: bytes, params: BoundsParams = BoundsParams(),
                   unpack: Callable[[bytes], Any] | None = None) -> Message:
    """Decode `payload` as `message_type` within the size limits: :class:`Rejected` for a payload or a part
    too large (checked before anything is built), :class:`DecodeError` for a payload of the wrong shape.
    `unpack`: ``unpacker(params, limit)`` made once by a caller that decodes many (hashing the params is not free)."""
    limit = params.max_camera_payload if message_type is CameraFrame else params.max_payload
    if len(payload) > limit:
        raise Rejected("too_large", f"{len(payload)} bytes, more than the {limit} a {message_type.KIND} may have")
    return message_type.from_payload(payload, unpack or unpacker(params, limit))


@functools.lru_cache(maxsize=16)
def unpacker(params: BoundsParams, limit: int) -> Callable[[bytes], Any]:
    """msgpack within `params`' limits: lists, maps and strings too long are refused while it parses."""
    def unpack(data: bytes) -> Any:
        try:
            return msgpack.unpackb(data, raw=False, strict_map_key=True, max_array_len=params.max_records,
                                   max_map_len=params.max_map, max_str_len=params.max_string, max_bin_len=limit,
                                   max_ext_len=0)
        except ValueError as exc:
            if "exceeds max" in str(exc):
                raise Rejected("too_many_records", str(exc)) from None
            raise DecodeError(f"not msgpack: {exc}") from None
        except Exception as exc:  # msgpack raises several unrelated types
            raise DecodeError(f"not msgpack: {exc}") from None

    return unpack


def _finite_everywhere(value: Any) -> bool:
    """No NaN or inf in any float of a message (nested records, lists and maps included)."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, (str, bytes, bytearray, int, bool)) or value is None:
        return True
    if isinstance(value, (list, tuple)):
        return all(_finite_everywhere(v) for v in value)
    if isinstance(value, dict):
        return all(_finite_everywhere(v) for v in value.values())
    if dataclasses.is_dataclass(value):
        return all(_finite_everywhere(v) for v in value.__dict__.values())
    return True


_RAW_CHANNELS = {"gray8": 1, "bgr8": 3}


#: A sighting: (t, x, y). A plain tuple: one is made for every robot and ball of every frame.
_Seen = tuple[float, float, float]


class InputBounds:
    """One node's bounds: size, numbers, time and place of everything it receives (thread-safe).

    ``now()`` is the node's own clock, used when the node follows no sim clock
    (``sim_clock()`` false: wall time, real mode); under a sim clock the future
    is measured from the newest tick received (:meth:`observe_clock`), and not
    at all before the first one. ``field`` None means the field is unknown.
    """

    def __init__(self, params: BoundsParams = BoundsParams(), *, field: FieldSpec | None = None,
                 now: Callable[[], float] | None = None, sim_clock: Callable[[], bool] | None = None) -> None:
        from .clock import SimClock  # clock imports messages only; bounds is imported by node

        self.params = params
        self.field = field  # a property: sets the limits _inside compares with
        self._now = now
        self._sim_clock = sim_clock or (lambda: False)
        self._received = SimClock()
        self._seen: dict[str, _Seen] = {}
        self._pending: dict[str, _Seen] = {}
        self._lock = threading.Lock()

    # -------------------------------------------------------------- clock
    def follow_clock(self, clock: "SimClock") -> None:
        """Judge received ticks with `clock` (the node's own clock parameters) from now on."""
        with self._lock:
            self._received = clock

    def observe_clock(self, message: Clock) -> None:
        """A clock message as received: the newest plausible tick sets where the future begins."""
        with self._lock:
            verdict = self._received.judge(message)
            if verdict == "follow":
                if message.run != self._received.run and self._received.tick >= 0:
                    self._seen.clear()  # time restarted: the last places are of another time
                    self._pending.clear()
                self._received.update(message)

    def horizon(self) -> float | None:
        """The latest acceptable capture or event time (None: no clock yet, nothing is judged by time)."""
        if self._sim_clock():
            with self._lock:
                return self._received.t + self.params.max_future if self._received.tick >= 0 else None
        if self._now is None:
            return None
        return self._now() + self.params.max_future

    # -------------------------------------------------------------- checks
    def check(self, message: Message, count: Callable[[str], None]) -> Message | None:
        """The message to hand on (records that fail are dropped from a detection frame), or None when the
        whole message is refused; `count(reason)` is called once per refusal."""
        if isinstance(message, Clock):
            self.observe_clock(message)
            return message
        if isinstance(message, DetectionFrame):
            return self._detections(message, count)
        reason = self._reason(message)
        if reason is not None:
            count(reason)
            return None
        if isinstance(message, EpisodeEvent) and message.event in ("reset", "start"):
            with self._lock:
                self._seen.clear()  # the referee moved everything: teleports are genuine
                self._pending.clear()
        return message

    def _reason(self, message: Message) -> str | None:
        if not _finite_everywhere(message):
            return "not_finite"
        horizon = self.horizon()
        if isinstance(message, RobotPose):
            if not 0.0 <= message.confidence <= 1.0 or abs(message.theta) > self.params.max_heading:
                return "out_of_range"
            if horizon is not None and message.t_capture > horizon:
                return "future"
            return self._place(message.robot, message.t_capture, message.x, message.y, self.params.max_robot_speed)
        if isinstance(message, CameraFrame):
            side = self.params.max_camera_side
            if not (0 < message.width <= side and 0 < message.height <= side):
                return "out_of_range"
            channels = _RAW_CHANNELS.get(message.format)
            if channels is not None and len(message.data) != message.width * message.height * channels:
                return "out_of_range"
            if horizon is not None and message.t_capture > horizon:
                return "future"
            return None
        if isinstance(message, Truth):
            if horizon is not None and message.t > horizon:
                return "future"
            if not self._inside(message.ball_x, message.ball_y) or any(
                    not self._inside(r.x, r.y) for r in message.robots):
                return "out_of_field"
            return None
        if isinstance(message, EpisodeEvent):
            if horizon is not None and message.t > horizon:
                return "future"
            return self._event_places(message)
        if isinstance(message, Recognized):
            reach = self._reach()
            if abs(message.dx) > reach or abs(message.dy) > reach:
                return "out_of_field"
            if horizon is not None and max(message.t, message.end_t) > horizon:
                return "future"
            return None
        t = getattr(message, "t", None)  # any other timed message (prediction, learning preference, ...)
        if isinstance(t, float) and horizon is not None and t > horizon:
            return "future"
        return None

    def _detections(self, frame: DetectionFrame, count: Callable[[str], None]) -> DetectionFrame | None:
        # the hot path of every robot and the imitator (30 frames/s, each robot and the ball): straight-line checks
        # and one lock for the whole frame (the rules of _reason and _place, record by record)
        if not (isfinite(frame.t_capture) and isfinite(frame.t_sent)):
            count("not_finite")
            return None
        horizon = self.horizon()
        t = frame.t_capture
        if horizon is not None and t > horizon:
            count("future")
            return None
        p = self.params
        refused: list[str] = []
        robots: list[RobotDetection] = []
        balls: list[BallDetection] = []
        with self._lock:
            for det in frame.robots:
                if not (isfinite(det.x) and isfinite(det.y) and isfinite(det.theta) and isfinite(det.confidence)
                        and isfinite(det.px) and isfinite(det.py)):
                    refused.append("not_finite")
                elif not 0.0 <= det.confidence <= 1.0 or abs(det.theta) > p.max_heading:
                    refused.append("out_of_range")
                else:
                    reason = self._place_locked(det.id, t, det.x, det.y, p.max_robot_speed) if det.id else (
                        None if self._inside(det.x, det.y) else "out_of_field")
                    if reason is None:
                        robots.append(det)
                    else:
                        refused.append(reason)
            for ball in frame.balls:
                if not (isfinite(ball.x) and isfinite(ball.y) and isfinite(ball.confidence) and isfinite(ball.px)
                        and isfinite(ball.py)):
                    refused.append("not_finite")
                elif not 0.0 <= ball.confidence <= 1.0:
                    refused.append("out_of_range")
                else:
                    reason = self._place_locked("ball", t, ball.x, ball.y, p.max_ball_speed)
                    if reason is None:
                        balls.append(ball)
                    else:
                        refused.append(reason)
        for reason in refused:  # outside the lock: counting may log
            count(reason)
        if refused:
            frame = dataclasses.replace(frame, robots=robots, balls=balls)
        return frame

    # -------------------------------------------------------------- place
    @property
    def field(self) -> FieldSpec | None:
        return self._field

    @field.setter
    def field(self, spec: FieldSpec | None) -> None:
        self._field = spec
        if spec is None:
            self._max_x = self._max_y = self.params.max_abs_coordinate
        else:
            m = self.params.field_margin
            self._max_x, self._max_y = spec.half_length + spec.goal_depth + m, spec.half_width + m

    def _reach(self) -> float:
        """The longest displacement anything on the field can have (its diagonal plus the margins)."""
        if self.field is None:
            return 2 * self.params.max_abs_coordinate
        f = self.field
        return math.hypot(f.length + 2 * (f.goal_depth + self.params.field_margin), f.width + 2 * self.params.field_margin)

    def _inside(self, x: float, y: float) -> bool:
        return abs(x) <= self._max_x and abs(y) <= self._max_y

    def _place(self, ident: str, t: float, x: float, y: float, max_speed: float) -> str | None:
        with self._lock:
            return self._place_locked(ident, t, x, y, max_speed)

    def _place_locked(self, ident: str, t: float, x: float, y: float, max_speed: float) -> str | None:
        if not (abs(x) <= self._max_x and abs(y) <= self._max_y):
            return "out_of_field"
        p = self.params
        here = (t, x, y)
        last = self._seen.get(ident)
        if last is None or t - last[0] > p.speed_window:
            self._seen[ident] = here
            return None
        if t < last[0]:
            return None  # older than what we have: the world view judges order
        if _reachable(last, here, max_speed, p.speed_jitter):
            self._seen[ident] = here
            if self._pending:
                self._pending.pop(ident, None)
            return None
        pending = self._pending.get(ident)
        if pending is not None and t >= pending[0] and _reachable(pending, here, max_speed, p.speed_jitter):
            self._seen[ident] = here  # a second sighting there: it really moved (or was moved)
            del self._pending[ident]
            return None
        self._pending[ident] = here
        return "too_fast"

    def _event_places(self, event: EpisodeEvent) -> str | None:
        """An episode event carries the referee's word only: one that says where a robot or the ball is would
        be ground truth on a channel every robot hears."""
        if "robots" in event.detail or "ball" in event.detail:
            return "placement"
        return None


def _reachable(a: _Seen, b: _Seen, max_speed: float, jitter: float) -> bool:
    dt = b[0] - a[0]
    return hypot(b[1] - a[1], b[2] - a[2]) <= max_speed * (dt if dt > 0.0 else 0.0) + jitter


__all__ = ["BoundsParams", "InputBounds", "Rejected", "REASONS", "FIELD_ENV", "decode_bounded", "field_env",
           "field_from_env", "unpacker"]

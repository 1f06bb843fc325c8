"""Record a team's traffic to an MCAP file and replay it onto a router, like `ros2 bag`.

Each zenoh key is one MCAP channel: its topic is the key, its message encoding ``msgpack``, and its
metadata carries the key, the zenoh encoding (``application/msgpack;protege.<kind>/<v>``) and the kind,
so a replay republishes byte for byte what was heard. Every message has two stamps: ``log_time`` is the
wall clock at reception (strictly increasing, so the file's order is the order heard), ``publish_time``
the team's sim time at reception (the last ``clock`` sample), or the wall clock before any clock.
Camera frames (2.7 MB each at 30 Hz) are left out unless asked for; the file is zstd-compressed.
Replay runs at the recorded pace (or faster), or stepped (``--step``): one sim tick per line typed, like a
debugger's step, so a node under test can be watched on recorded traffic one frame at a time.
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterable, Iterator

import zenoh
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from ..runtime.messages import CameraFrame, Clock, DecodeError, DetectionFrame
from .tools import describe, team_keyexprs
from ..runtime.zconfig import ZenohSettings, open_session

PROFILE = "protege"
MESSAGE_ENCODING = "msgpack"
NS = 1_000_000_000


@dataclass(frozen=True)
class RecordParams:
    """Defaults of record and replay."""

    chunk_size: int = 4 * 1024 * 1024  # bytes per compressed MCAP chunk
    speed: float = 1.0  # replay: 1 = as recorded, 2 = twice as fast, 0 = as fast as possible
    step_ticks: int = 1  # replay --step: ticks an empty line (Enter) advances
    progress_period: float = 5.0  # s of wall time between progress lines while recording or replaying


@dataclass
class RecordStats:
    """What a recording holds."""

    path: Path
    messages: int = 0
    channels: dict[str, int] = field(default_factory=dict)  # key -> messages

    def summary(self) -> str:
        return f"{self.messages} messages on {len(self.channels)} keys in {self.path}"


# ------------------------------------------------------------------ Foxglove's well-known schemas
# Written from the field lists of Foxglove's public message reference, so Foxglove Studio shows a recording's
# camera image and the robots and ball on the field. JSON encoding: bytes as base64, times as {sec, nsec}.

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
FOXGLOVE_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.CompressedImage": {"type": "object", "title": "foxglove.CompressedImage", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}}},
    "foxglove.PosesInFrame": {"type": "object", "title": "foxglove.PosesInFrame", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "poses": {"type": "array", "items": _POSE}}},
    "foxglove.PoseInFrame": {"type": "object", "title": "foxglove.PoseInFrame", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}},
}
FIELD_FRAME = "field"  # the field frame of docs/protocol.md: origin at the centre, +x toward the attacked goal


def _stamp(t: float) -> dict[str, int]:
    ns = int(round(t * NS))
    return {"sec": ns // NS, "nsec": ns % NS}


def _pose(x: float, y: float, theta: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)}}


def foxglove_views(key: str, payload: bytes) -> list[tuple[str, str, dict[str, Any]]]:
    """(topic, schema, message) in Foxglove's schemas for a camera frame or a detection frame; [] for the rest."""
    kind, _ = describe(payload) if ("/camera/" in key or "/vision/" in key) else ("", None)
    if kind == "camera_frame":
        frame = CameraFrame.decode(payload)
        if frame.format in ("jpeg", "png"):
            data, fmt = frame.data, frame.format
        else:
            import cv2
            import numpy as np

            channels = 3 if frame.format == "bgr8" else 1
            pixels = np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width, channels)
            ok, encoded = cv2.imencode(".jpg", pixels)
            if not ok:
                return []
            data, fmt = encoded.tobytes(), "jpeg"
        return [(f"/foxglove/{frame.camera}/image", "foxglove.CompressedImage",
                 {"timestamp": _stamp(frame.t_capture), "frame_id": frame.camera,
                  "data": base64.b64encode(data).decode(), "format": fmt})]
    if kind == "detection_frame":
        det = DetectionFrame.decode(payload)
        out = [(f"/foxglove/{det.camera}/robots", "foxglove.PosesInFrame",
                {"timestamp": _stamp(det.t_capture), "frame_id": FIELD_FRAME,
                 "poses": [_pose(r.x, r.y, r.theta) for r in det.robots]})]
        if det.balls:
            ball = max(det.balls, key=lambda b: b.confidence)
            out.append((f"/foxglove/{det.camera}/ball", "foxglove.PoseInFrame",
                        {"timestamp": _stamp(det.t_capture), "frame_id": FIELD_FRAME, "pose": _pose(ball.x, ball.y)}))
        return out
    return []


class _McapSink:
    """An MCAP writer fed from zenoh callbacks (any thread): one channel per key."""

    def __init__(self, out: IO[bytes], params: RecordParams, metadata: dict[str, str], foxglove: bool = False) -> None:
        self.writer = Writer(out, chunk_size=params.chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile=PROFILE, library="protege")
        self.writer.add_metadata("protege", metadata)
        self.lock = threading.Lock()
        self.channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.last_log = 0
        self.sim_t: float | None = None
        self.foxglove = foxglove
        self.schemas: dict[str, int] = {}
        self.derived: dict[str, int] = {}  # Foxglove topic -> channel

    def clock(self, t: float) -> None:
        with self.lock:
            self.sim_t = t

    def add(self, key: str, encoding: str, payload: bytes) -> None:
        with self.lock:
            channel = self.channels.get(key)
            if channel is None:
                kind, _ = describe(payload)
                channel = self.writer.register_channel(
                    topic=key, message_encoding=MESSAGE_ENCODING, schema_id=0,
                    metadata={"zenoh.key": key, "zenoh.encoding": encoding, "protege.kind": kind})
                self.channels[key] = channel
                self.counts[key] = 0
            now = max(time.time_ns(), self.last_log + 1)  # strictly increasing: the file order is the heard order
            self.last_log = now
            publish = now if self.sim_t is None else int(round(self.sim_t * NS))
            self.writer.add_message(channel, log_time=now, data=payload, publish_time=publish,
                                    sequence=self.counts[key])
            self.counts[key] += 1
            if self.foxglove:
                self._add_foxglove(key, payload, now, publish)

    def _add_foxglove(self, key: str, payload: bytes, log_time: int, publish: int) -> None:
        try:
            views = foxglove_views(key, payload)
        except (DecodeError, ValueError):
            return
        for topic, schema, message in views:
            if schema not in self.schemas:
                self.schemas[schema] = self.writer.register_schema(
                    name=schema, encoding="jsonschema", data=json.dumps(FOXGLOVE_SCHEMAS[schema]).encode())
            if topic not in self.derived:
                self.derived[topic] = self.writer.register_channel(
                    topic=topic, message_encoding="json", schema_id=self.schemas[schema],
                    metadata={"protege.from": key})
            self.writer.add_message(self.derived[topic], log_time=log_time, data=json.dumps(message).encode(),
                                    publish_time=publish)

    def finish(self) -> None:
        with self.lock:
            self.writer.finish()


def record(settings: ZenohSettings, path: str | Path, keyexpr: str | list[str] | None = None, *,
           team: str = "soccer", camera: bool = False, foxglove: bool = False, count: int | None = None,
           duration: float | None = None,
           stop: threading.Event | None = None, progress: IO[str] | None = None,
           params: RecordParams = RecordParams()) -> RecordStats:
    """Record `keyexpr` (default: every key of `team`, camera frames only with `camera`) until `count`
    messages, `duration` s or `stop`; a line on `progress` every few seconds. With `foxglove`, camera frames
    and detections are also written in Foxglove's schemas (``/foxglove/...`` channels, not replayed).
    Returns what was written."""
    prefix = f"protege/{team}"
    keyexprs = ([keyexpr] if isinstance(keyexpr, str) else list(keyexpr)) if keyexpr else \
        team_keyexprs(prefix, camera=camera)
    stop = stop or threading.Event()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # written beside `path` and moved there once finished: a recording that never reached a router leaves no
    # file (a previous one at `path` stays), and a half-written one never has the final name
    part = path.with_name(f".{path.name}.{os.getpid()}.part")
    try:
        stats = _record_to(settings, part, keyexprs, prefix, team, camera, foxglove, count, duration, stop, progress,
                           params)
    except BaseException:
        part.unlink(missing_ok=True)
        raise
    os.replace(part, path)
    return RecordStats(path, stats.messages, stats.channels)


def _record_to(settings: ZenohSettings, path: Path, keyexprs: list[str], prefix: str, team: str, camera: bool,
               foxglove: bool, count: int | None, duration: float | None, stop: threading.Event,
               progress: IO[str] | None, params: RecordParams) -> RecordStats:
    total = [0]
    with open(path, "wb") as out:
        sink = _McapSink(out, params, {"team": team, "keyexprs": " ".join(keyexprs), "camera": str(camera),
                                       "publish_time": "sim time (ns) at reception; wall time before any clock",
                                       "log_time": "wall time (ns) at reception"}, foxglove=foxglove)

        def on_sample(sample: zenoh.Sample) -> None:
            if stop.is_set():
                return
            key = str(sample.key_expr)
            if not camera and "/camera/" in key and key.endswith("/frame"):
                return
            sink.add(key, str(sample.encoding), sample.payload.to_bytes())
            total[0] += 1
            if count is not None and total[0] >= count:
                stop.set()

        def on_clock(sample: zenoh.Sample) -> None:
            try:
                sink.clock(Clock.decode(sample.payload.to_bytes()).t)
            except DecodeError:
                pass

        with open_session(settings) as session:
            clock_sub = session.declare_subscriber(f"{prefix}/clock", on_clock)
            subs = [session.declare_subscriber(k, on_sample) for k in keyexprs]
            t_end = None if duration is None else time.monotonic() + duration
            try:
                while not stop.is_set():
                    left = None if t_end is None else t_end - time.monotonic()
                    if left is not None and left <= 0:
                        break
                    stop.wait(params.progress_period if left is None else min(left, params.progress_period))
                    if progress is not None and not stop.is_set():
                        with sink.lock:
                            heard, keys = sum(sink.counts.values()), len(sink.counts)
                        progress.write(f"protege record: {heard} messages on {keys} keys so far\n")
                        progress.flush()
            except KeyboardInterrupt:  # Ctrl-C ends a recording; the file is still finished below
                pass
            finally:
                stop.set()
                for sub in subs + [clock_sub]:
                    sub.undeclare()
        sink.finish()
    return RecordStats(path, sum(sink.counts.values()), dict(sink.counts))


@dataclass(frozen=True)
class Recorded:
    """One recorded sample."""

    key: str
    encoding: str
    payload: bytes
    log_time: int  # ns, wall clock at reception
    publish_time: int  # ns, sim time at reception (wall time before any clock)

    @property
    def sim_time(self) -> float | None:
        """Sim time (s) at reception; None for a sample heard before any clock (record stamps it with
        the wall clock, so both stamps are equal)."""
        return None if self.publish_time == self.log_time else self.publish_time / NS


def read(path: str | Path) -> Iterator[Recorded]:
    """The samples of a recording, in the order they were heard."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            meta = channel.metadata
            if "zenoh.key" not in meta:  # a Foxglove view of a recorded key, not traffic
                continue
            yield Recorded(meta.get("zenoh.key", channel.topic), meta.get("zenoh.encoding", ""), bytes(message.data),
                           message.log_time, message.publish_time)


def check_recording(path: str | Path) -> str:
    """Why `path` is not a protege recording one can replay ("" when it is)."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            header = reader.get_header()
            summary = reader.get_summary()
    except Exception as exc:  # mcap raises several types for a file that is not MCAP
        return f"is not an MCAP file ({type(exc).__name__}: {exc})"
    if header.profile != PROFILE:
        return f"is an MCAP file of profile {header.profile!r}, not a protege recording"
    if summary is not None and not summary.channels:
        return "holds no channels"
    return ""


def recorded_count(path: str | Path) -> int | None:
    """How many replayable samples a recording holds, from its summary (None when it has none)."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        return None
    counts = summary.statistics.channel_message_counts
    return sum(n for cid, n in counts.items()
               if cid in summary.channels and "zenoh.key" in summary.channels[cid].metadata)


# ------------------------------------------------------------------ stepping (replay --step)
STEP_HELP = ("Enter = one tick, N = N ticks, t SEC = up to sim time SEC, c = continue at --speed, q = quit "
             "(a tick: the samples that share the next sim-time stamp; one sample where there is no sim time)")


@dataclass(frozen=True)
class StepCommand:
    """One line of `replay --step`'s input, parsed."""

    action: str  # "ticks", "until", "continue" or "quit"
    count: int = 0  # ticks, for "ticks"
    until: float = 0.0  # s, for "until"


def parse_step(line: str, params: RecordParams = RecordParams()) -> StepCommand:
    """A line typed at `replay --step`: "" (Enter), "N", "t SEC", "c" or "q". ValueError says what is accepted."""
    words = line.split()
    if not words:
        return StepCommand("ticks", params.step_ticks)
    head = words[0].lower()
    if len(words) == 1 and head.isdigit() and int(head) > 0:
        return StepCommand("ticks", int(head))
    if len(words) == 1 and head in ("c", "continue"):
        return StepCommand("continue")
    if len(words) == 1 and head in ("q", "quit"):
        return StepCommand("quit")
    if head == "t" and len(words) == 2:
        try:
            t = float(words[1])
        except ValueError:
            pass
        else:
            if math.isfinite(t):
                return StepCommand("until", until=t)
    raise ValueError(f"not a step: {line.strip()!r}; {STEP_HELP}")


class ReplayCursor:
    """A position in a recording's samples that hands them out by ticks or up to a sim time.

    Kept apart from zenoh so the stepping of `replay --step` is tested on its own. A tick is the run of
    consecutive samples that share the next sample's sim-time stamp (everything heard during one sim step);
    a sample heard before any clock is a tick by itself. For `until`, a sample without sim time counts at
    its recorded offset, in s since the recording's first sample.
    """

    def __init__(self, samples: Iterable[Recorded], total: int | None = None) -> None:
        self._samples = iter(samples)
        self._next: Recorded | None = None
        self._ended = False
        self.total = total
        self.done = 0  # samples handed out
        self.last: Recorded | None = None  # the last one handed out
        self._t0: int | None = None  # log_time of the first sample
        self._peek()

    def _peek(self) -> Recorded | None:
        if self._next is None and not self._ended:
            try:
                self._next = next(self._samples)
                if self._t0 is None:
                    self._t0 = self._next.log_time
            except StopIteration:
                self._ended = True
        return self._next

    def _take(self) -> Recorded:
        sample = self._peek()
        assert sample is not None
        self._next = None
        self.done += 1
        self.last = sample
        return sample

    @property
    def finished(self) -> bool:
        return self._peek() is None

    def time_of(self, sample: Recorded) -> float:
        """Sim time (s), or for a sample heard before any clock its offset (s) from the first sample."""
        t = sample.sim_time
        return t if t is not None else (sample.log_time - (self._t0 or sample.log_time)) / NS

    def tick(self) -> list[Recorded]:
        """The next tick's samples ([] at the end)."""
        first = self._peek()
        if first is None:
            return []
        out = [self._take()]
        stamp = first.sim_time
        if stamp is None:
            return out
        while (nxt := self._peek()) is not None and nxt.sim_time == stamp:
            out.append(self._take())
        return out

    def ticks(self, count: int) -> list[Recorded]:
        """The next `count` ticks' samples (fewer at the end)."""
        out: list[Recorded] = []
        for _ in range(count):
            batch = self.tick()
            if not batch:
                break
            out.extend(batch)
        return out

    def until(self, t: float) -> list[Recorded]:
        """Every sample up to and including time `t` (s; see time_of)."""
        out: list[Recorded] = []
        while (nxt := self._peek()) is not None and self.time_of(nxt) <= t:
            out.append(self._take())
        return out

    def rest(self) -> Iterator[Recorded]:
        """The samples left, one by one as they are taken."""
        while self._peek() is not None:
            yield self._take()

    def where(self) -> str:
        """Where the cursor is: the sim time of the last sample handed out and samples so far / total."""
        total = "?" if self.total is None else str(self.total)
        if self.last is None:
            at = "at the start"
        elif self.last.sim_time is not None:
            at = f"sim {self.last.sim_time:.3f} s"
        else:
            at = f"{self.time_of(self.last):.3f} s into the recording (no sim time yet)"
        end = ", end of recording" if self.finished else ""
        return f"{at}, {self.done}/{total} samples{end}"


class _Republisher:
    """Puts recorded samples on a session, one publisher per key with the recorded zenoh encoding."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.publishers: dict[str, zenoh.Publisher] = {}
        self.sent = 0

    def put(self, sample: Recorded) -> None:
        pub = self.publishers.get(sample.key)
        if pub is None:
            encoding = zenoh.Encoding(sample.encoding or "application/msgpack")
            pub = self.publishers[sample.key] = self.session.declare_publisher(sample.key, encoding=encoding)
        pub.put(sample.payload)
        self.sent += 1

    def close(self) -> None:
        for pub in self.publishers.values():
            pub.undeclare()


class _Progress:
    """Where a paced replay is, on a text stream every `period` s of wall time (like record's lines)."""

    def __init__(self, stream: IO[str] | None, total: int | None, period: float) -> None:
        self.stream, self.total, self.period = stream, total, period
        self.due = time.monotonic() + period
        self.sim_t: float | None = None  # sim time of the last sample sent

    def sent(self, sample: Recorded) -> None:
        if sample.sim_time is not None:
            self.sim_t = sample.sim_time

    def where(self, sent: int) -> str:
        of = "" if self.total is None else f"/{self.total}"
        return f"{sent}{of} messages" + ("" if self.sim_t is None else f", sim {self.sim_t:.1f} s")

    def tick(self, sent: int) -> None:
        if self.stream is None or time.monotonic() < self.due:
            return
        self.due = time.monotonic() + self.period
        self.stream.write(f"protege replay: {self.where(sent)} so far\n")
        self.stream.flush()


def _paced(samples: Iterable[Recorded], speed: float, stop: threading.Event, out: _Republisher,
           progress: _Progress | None = None) -> bool:
    """Publish `samples` at `speed` times their recorded pace from now (0 = at once); False when stopped.
    A long pause between samples is waited in pieces, so `progress` still reports on time."""
    t0_rec: int | None = None
    t0_wall = time.monotonic()
    for sample in samples:
        if stop.is_set():
            return False
        if t0_rec is None:
            t0_rec = sample.log_time
        if speed > 0:
            due = t0_wall + (sample.log_time - t0_rec) / NS / speed
            while (delay := due - time.monotonic()) > 0:
                if stop.wait(delay if progress is None else min(delay, progress.period)):
                    return False
                if progress is not None:
                    progress.tick(out.sent)
        out.put(sample)
        if progress is not None:
            progress.sent(sample)
            progress.tick(out.sent)
    return True


def _stepped(cursor: ReplayCursor, speed: float, stop: threading.Event, out: _Republisher,
             commands: IO[str], report: IO[str], params: RecordParams) -> None:
    """Read step commands from `commands` until q, EOF or the end, publishing each step's samples."""

    def say(text: str) -> None:
        report.write(text + "\n")
        report.flush()

    say(f"protege replay --step: {cursor.where()}; {STEP_HELP}")
    while not stop.is_set() and not cursor.finished:
        line = commands.readline()
        if not line:  # EOF: the user (or a pipe) is done
            break
        try:
            command = parse_step(line, params)
        except ValueError as exc:
            say(f"protege replay --step: {exc}")
            continue
        if command.action == "quit":
            break
        if command.action == "continue":
            _paced(cursor.rest(), speed, stop, out)
        else:
            batch = cursor.ticks(command.count) if command.action == "ticks" else cursor.until(command.until)
            for sample in batch:
                out.put(sample)
        say(f"protege replay --step: {cursor.where()}")


def replay(settings: ZenohSettings, path: str | Path, *, speed: float | None = None,
           stop: threading.Event | None = None, step: IO[str] | None = None, report: IO[str] | None = None,
           progress: IO[str] | None = None, params: RecordParams = RecordParams()) -> int:
    """Republish a recording onto `settings`' router at `speed` times the recorded pace (0 = as fast as
    possible), each sample with its key and zenoh encoding; returns how many were published.

    Paced, a line on `progress` every few seconds says how far it is (messages sent of the recording's, its
    sim time); Ctrl-C ends it there (said on `progress`), not with a traceback. With `step` (a text
    stream, e.g. stdin), replay pauses and each line read from it advances it (see parse_step and
    ReplayCursor); where it is goes to `report` after each step; EOF ends it."""
    speed = params.speed if speed is None else speed
    stop = stop or threading.Event()
    with open_session(settings) as session:
        out = _Republisher(session)
        total = recorded_count(path)
        ticker = _Progress(progress, total, params.progress_period)
        try:
            if step is None:
                _paced(read(path), speed, stop, out, ticker)
            else:
                cursor = ReplayCursor(read(path), total)
                _stepped(cursor, speed, stop, out, step, report or io.StringIO(), params)
        except KeyboardInterrupt:
            if progress is not None:
                progress.write(f"protege replay: interrupted after {ticker.where(out.sent)}\n")
                progress.flush()
        finally:
            out.close()
    return out.sent

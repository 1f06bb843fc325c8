"""Record a team's traffic to an MCAP file and replay it onto a router, like `ros2 bag`.

Each zenoh key is one MCAP channel: its topic is the key, its message encoding ``msgpack``, and its
metadata carries the key, the zenoh encoding (``application/msgpack;protege.<kind>/<v>``) and the kind,
so a replay republishes byte for byte what was heard. Beside it, the same sample as Foxglove reads it
(console/foxglove.py: a JSON channel ``/<key>`` with a JSON Schema generated from its message type, the
camera image, the scene, the transforms, the camera calibration), which replay leaves alone. Every message
has two stamps: ``log_time`` is the wall clock at reception (strictly increasing, so the file's order is the
order heard), ``publish_time`` the team's sim time at reception (the last ``clock`` sample), or the wall
clock before any clock. Camera frames (2.7 MB each at 30 Hz) are left out unless asked for: ``jpeg`` keeps
only their JPEG image, ``raw`` the frames as sent too; the file is zstd-compressed.
Replay runs at the recorded pace (or faster), or stepped (``--step``): one sim tick per line typed, like a
debugger's step, so a node under test can be watched on recorded traffic one frame at a time.
"""

from __future__ import annotations

import io
import json
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterable, Iterator, Literal

import zenoh
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from ..runtime.geometry import DEFAULT_FIELD, FieldSpec
from ..runtime.messages import Clock, DecodeError
from ..runtime.zconfig import ZenohSettings, open_session
from .foxglove import FoxgloveParams, Translator, View, schema_for, team_robots
from .tools import describe, run_field, team_keyexprs

PROFILE = "protege"
MESSAGE_ENCODING = "msgpack"
NS = 1_000_000_000
#: What `record --camera` keeps of each camera frame: its JPEG image only, or the frame as sent and the image.
CameraMode = Literal["jpeg", "raw"]
CAMERA_MODES: tuple[str, ...] = ("jpeg", "raw")


@dataclass(frozen=True)
class RecordParams:
    """Defaults of record and replay."""

    chunk_size: int = 4 * 1024 * 1024  # bytes per compressed MCAP chunk
    speed: float = 1.0  # replay: 1 = as recorded, 2 = twice as fast, 0 = as fast as possible
    step_ticks: int = 1  # replay --step: ticks an empty line (Enter) advances
    progress_period: float = 5.0  # s of wall time between progress lines while recording or replaying
    jpeg_quality: int = FoxgloveParams.jpeg_quality  # record --camera: the images' JPEG quality ...
    image_scale: float = FoxgloveParams.image_scale  # ... and size (of the frame's; the calibration follows)


@dataclass
class RecordStats:
    """What a recording holds."""

    path: Path
    messages: int = 0
    channels: dict[str, int] = field(default_factory=dict)  # key -> messages
    unviewed: int = 0  # samples Foxglove cannot be shown (malformed: kept in the msgpack channel only)

    def summary(self) -> str:
        dropped = f" ({self.unviewed} malformed: no Foxglove view)" if self.unviewed else ""
        return f"{self.messages} messages on {len(self.channels)} keys in {self.path}{dropped}"


def _is_frame(key: str) -> bool:
    return "/camera/" in key and key.endswith("/frame")


class _McapSink:
    """An MCAP writer fed from zenoh callbacks (any thread): one msgpack channel per key, and the Foxglove views
    of each sample on their JSON channels (one schema record per schema name)."""

    def __init__(self, out: IO[bytes], params: RecordParams, metadata: dict[str, str],
                 translator: Translator | None = None, camera: CameraMode | None = None) -> None:
        self.writer = Writer(out, chunk_size=params.chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile=PROFILE, library="protege")
        self.writer.add_metadata("protege", metadata)
        self.lock = threading.Lock()
        self.channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}  # key -> samples heard
        self.last_log = 0
        self.sim_t: float | None = None
        self.translator = translator
        self.camera = camera
        self.schemas: dict[str, int] = {}
        self.derived: dict[str, int] = {}  # Foxglove topic -> channel
        self.finished = False

    def clock(self, t: float) -> None:
        with self.lock:
            self.sim_t = t

    def add(self, key: str, encoding: str, payload: bytes) -> None:
        # the views first, outside the lock: a camera image's JPEG encoding must not hold up the other keys
        views = self.translator.views(key, payload) if self.translator is not None else []
        with self.lock:
            if self.finished:  # a callback still running as the recording ended
                return
            now = max(time.time_ns(), self.last_log + 1)  # strictly increasing: the file order is the heard order
            self.last_log = now
            tick = views[0].message.get("t") if views and views[0].kind == Clock.KIND else None
            if isinstance(tick, (int, float)):  # a tick is stamped with its own time (whichever callback runs first)
                self.sim_t = float(tick)
            publish = now if self.sim_t is None else int(round(self.sim_t * NS))
            self.counts[key] = self.counts.get(key, 0) + 1
            if not (_is_frame(key) and self.camera == "jpeg"):  # jpeg: the image below is all that is kept
                channel = self.channels.get(key)
                if channel is None:
                    channel = self.channels[key] = self.writer.register_channel(
                        topic=key, message_encoding=MESSAGE_ENCODING, schema_id=0,
                        metadata={"zenoh.key": key, "zenoh.encoding": encoding, "protege.kind": _kind(encoding, payload)})
                self.writer.add_message(channel, log_time=now, data=payload, publish_time=publish,
                                        sequence=self.counts[key] - 1)
            for view in views:
                self._add_view(view, now, publish)

    def _add_view(self, view: View, log_time: int, publish: int) -> None:
        if view.schema not in self.schemas:
            self.schemas[view.schema] = self.writer.register_schema(
                name=view.schema, encoding="jsonschema", data=json.dumps(schema_for(view.schema)).encode())
        if view.topic not in self.derived:
            self.derived[view.topic] = self.writer.register_channel(
                topic=view.topic, message_encoding="json", schema_id=self.schemas[view.schema],
                metadata={"protege.from": view.source, "protege.kind": view.kind})
        self.writer.add_message(self.derived[view.topic], log_time=log_time, publish_time=publish,
                                data=json.dumps(view.message, allow_nan=False).encode())

    def finish(self) -> None:
        with self.lock:
            self.finished = True
            self.writer.finish()


def _kind(encoding: str, payload: bytes) -> str:
    """A sample's kind: the one its zenoh encoding names (``...;protege.<kind>/<v>``), else the decoded one."""
    if ";protege." in encoding:
        return encoding.rsplit(";protege.", 1)[1].split("/")[0]
    return describe(payload)[0]


def camera_options(camera: str | None, jpeg_quality: int | None = None, image_scale: float | None = None,
                   params: RecordParams = RecordParams()) -> tuple[int, float]:
    """The JPEG quality and image scale a recording uses (the defaults where None); ValueError naming a bad one."""
    if camera is not None and camera not in CAMERA_MODES:
        raise ValueError(f"camera {camera!r}: use one of {', '.join(CAMERA_MODES)}")
    quality = params.jpeg_quality if jpeg_quality is None else jpeg_quality
    scale = params.image_scale if image_scale is None else image_scale
    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality {quality}: use 1..100")
    if not (0 < scale <= 1):
        raise ValueError(f"image scale {scale}: use a number in (0, 1]")
    return quality, scale


def record(settings: ZenohSettings, path: str | Path, keyexpr: str | list[str] | None = None, *,
           team: str = "soccer", camera: CameraMode | None = None, count: int | None = None,
           duration: float | None = None, stop: threading.Event | None = None, progress: IO[str] | None = None,
           run: str | Path | None = None, field: FieldSpec | None = None, jpeg_quality: int | None = None,
           image_scale: float | None = None, params: RecordParams = RecordParams()) -> RecordStats:
    """Record `keyexpr` (default: every key of `team`, camera frames only with `camera`) until `count`
    messages, `duration` s or `stop`; a line on `progress` every few seconds. Every sample is also written as
    Foxglove reads it (console/foxglove.py), with the robots' bodies from the run folder `run` and its field
    (or `field`). `camera`: "jpeg" keeps each camera frame as a JPEG image only (`jpeg_quality`, default
    ``params.jpeg_quality``) scaled by `image_scale` (default ``params.image_scale``), "raw" the frames as sent
    (replayable into a vision server) and the image.
    Returns what was written."""
    prefix = f"protege/{team}"
    keyexprs = ([keyexpr] if isinstance(keyexpr, str) else list(keyexpr)) if keyexpr else \
        team_keyexprs(prefix, camera=camera is not None)
    stop = stop or threading.Event()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    quality, scale = camera_options(camera, jpeg_quality, image_scale, params)
    translator = Translator(team_robots(run), field or (run_field(run) if run else None) or DEFAULT_FIELD,
                            FoxgloveParams(jpeg_quality=quality, image_scale=scale))
    # written beside `path` and moved there once finished: a recording that never reached a router leaves no
    # file (a previous one at `path` stays), and a half-written one never has the final name
    part = path.with_name(f".{path.name}.{os.getpid()}.part")
    metadata = {"team": team, "keyexprs": " ".join(keyexprs), "camera": camera or "none",
                "jpeg_quality": str(quality) if camera else "", "image_scale": f"{scale:g}" if camera else "",
                "publish_time": "sim time (ns) at reception; wall time before any clock",
                "log_time": "wall time (ns) at reception",
                "foxglove": "every key K also as JSON on /K (schema protege.<kind>); camera images, scene, transforms "
                            "and calibration on /foxglove/*"}
    try:
        with open(part, "wb") as out:
            sink = _McapSink(out, params, metadata, translator, camera)
            _record_to(settings, sink, keyexprs, prefix, camera is not None, count, duration, stop, progress, params)
    except BaseException:
        part.unlink(missing_ok=True)
        raise
    os.replace(part, path)
    return RecordStats(path, sum(sink.counts.values()), dict(sink.counts), sum(translator.dropped.values()))


def _record_to(settings: ZenohSettings, sink: _McapSink, keyexprs: list[str], prefix: str, camera: bool,
               count: int | None, duration: float | None, stop: threading.Event, progress: IO[str] | None,
               params: RecordParams) -> None:
    total = [0]
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        if stop.is_set():
            return
        key = str(sample.key_expr)
        if not camera and _is_frame(key):
            return
        with lock:  # counted before writing: `count` samples and not one more, whatever the callbacks' threads
            if count is not None and total[0] >= count:
                return
            total[0] += 1
            last = count is not None and total[0] >= count
        sink.add(key, str(sample.encoding), sample.payload.to_bytes())
        if last:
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
        summary = reader.get_summary()
        # the msgpack channels only: the Foxglove views of the same samples are not traffic
        topics = None if summary is None else [c.topic for c in summary.channels.values() if "zenoh.key" in c.metadata]
        for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
            meta = channel.metadata
            if "zenoh.key" not in meta:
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

"""The imitator's pure core: vision messages and episode events in; recognised pieces and commands out.

Why a brain apart from the node: everything the imitator decides must be
testable without zenoh, without an adapter and without files, and must run
unchanged in a launched team (agents/imitator_node.py feeds it from zenoh)
and in the in-process episode runner (agents/experiment/runner.py feeds it
from the sim harness). Like :class:`~protege.agents.robot_node.RobotBrain`.

Inputs: :meth:`ImitatorBrain.on_detections`, :meth:`~ImitatorBrain.on_pose`,
:meth:`~ImitatorBrain.on_episode`; :meth:`~ImitatorBrain.control` is called on
every tick (control pass) and answers with the primitives to execute now,
:meth:`~ImitatorBrain.executed` says one was sent. Outputs are drained with
:meth:`~ImitatorBrain.take_outputs` (``Recognized`` messages today).

What the brain does depends on its mode, one small strategy object each:

* :class:`ObserveMode` (``imitator.mode = "observe"``): one online segmenter
  per demonstrator; every recognised piece goes through
  :meth:`ImitatorBrain.on_piece`, the hook where learning plugs in.
* :class:`SelfObserveMode` (``"self-observe"``): one balanced random
  primitive per episode about this robot, its own vision poses cut into
  executions (:class:`~protege.agents.recognition.self_observation.SelfObserver`);
  :attr:`ImitatorBrain.finished` says when there is enough to train.

Where the coming parts plug in (all fed from the same inputs):

* learning: a :class:`PieceListener` added with :meth:`ImitatorBrain.add_listener`
  gets every recognised :class:`Piece` of a demonstrator with the situation
  (its vision pose and the ball) at the piece's start and end, looked up in
  the brain's short per-demonstrator :class:`History`; what it publishes goes
  through :meth:`ImitatorBrain.emit`.
* acting: a third mode object whose ``control`` asks a policy for the next
  primitive (the brain's :meth:`control` already returns what the mode says).
"""

from __future__ import annotations

import bisect
import collections
import logging
import math
from dataclasses import dataclass, field
from typing import Iterable, Literal, Protocol

import numpy as np

from ..hardware.profiles import BodyProfile
from ..runtime.geometry import DEFAULT_FIELD, FieldSpec, Pose2D
from ..runtime.messages import DetectionFrame, EpisodeEvent, Message, RobotPose
from .recognition.recognizer import PrimitiveRecognizer, RecognizerParams
from .recognition.segmenter import MultiSegmenter, Segment, SegmenterParams
from .recognition.self_observation import SelfObservation, SelfObservationParams, SelfObserver
from .recognition.training import train
from .worldview import WorldView
from .acting.policy import ActingParams
from .imitator_parts import ActingPart, LearningPart, effects_from
from .learning.params import LearningParams

log = logging.getLogger("protege.imitator")

#: Episode events that end an episode (a demonstrator's stream is flushed on them).
END_EVENTS = ("goal", "own_goal", "timeout", "end")
#: The referee's order of events within one episode and instant (a reset places, a start follows, an end closes).
EVENT_ORDER = {"reset": 0, "start": 1, "goal": 2, "own_goal": 2, "timeout": 2, "end": 3}


@dataclass(frozen=True)
class ImitatorParams:
    """The team file's [imitator] table."""

    mode: Literal["observe", "play", "self-observe"] = "observe"  # observe: learn from every demonstrator and
    # play the episodes about the imitator; play: also play the episodes about everyone; self-observe: train
    # the recogniser
    repertoire: Literal["learned", "pooled", "primitives_only"] = "learned"  # what acting chooses from (the
    # others are baselines: every demonstrator's behaviours trusted alike; nothing learned)
    learn: bool = True  # learn from the demonstrators (off: play with what the state file holds)
    state_path: str = "auto"  # what was learned: written at every episode end and on shutdown, read at start;
    # "auto" = the launcher's per-run state folder (a restarted node resumes, a new launch starts fresh),
    # a path = that file (resumes across launches), "" = neither
    model_path: str = "runs/self-model.npz"  # recogniser model: read in observe, written in self-observe
    if_missing: Literal["auto", "fail", "learn-in-process"] = "auto"  # observe without a model file:
    # auto = learn in-process when the adapter is simulated (the sim IS the body), else fail with a message
    vision: Literal["detections", "poses"] = "detections"  # vision/*/detections or robot/*/pose
    camera: str = ""  # only this camera's detections/poses ("" = any: one camera per team)
    demonstrators: tuple[str, ...] = ()  # robots to observe; empty = every other robot of the team
    min_confidence: float = 0.0  # vision detections below this are ignored
    control_period: float = 0.01  # s of wall time between control passes in real-time mode
    lockstep_frame_wait: float = 0.5  # s of wall time a tick waits for its camera frame before going on
    resume_timeout: float = 2.0  # s to wait at start for the sim's answer on the running episode
    history_seconds: float = 10.0  # s of each demonstrator's vision poses and of the ball kept to look up
    # the situation at a recognised piece's start and end (a piece is at most a few seconds long)
    recognizer: RecognizerParams = field(default_factory=RecognizerParams)  # training (self-observe)
    segmenter: SegmenterParams = field(default_factory=SegmenterParams)  # online segmentation (observe)
    self_observation: SelfObservationParams = field(default_factory=SelfObservationParams)
    learning: LearningParams = field(default_factory=LearningParams)  # forward models, LP, candidate buffer
    acting: ActingParams = field(default_factory=ActingParams)  # the policy and how items are executed

    def __post_init__(self) -> None:
        if self.history_seconds <= 0:
            raise ValueError("imitator.history_seconds must be > 0")


class Tally(Protocol):
    """Where the brain counts what happened (the node passes its heartbeat counters)."""

    def add(self, name: str, n: int = 1) -> None: ...

    def get(self, name: str) -> int: ...


class Counts:
    """A plain :class:`Tally` for a brain without a node (tests, the in-process runner)."""

    def __init__(self) -> None:
        self._values: collections.Counter[str] = collections.Counter()

    def add(self, name: str, n: int = 1) -> None:
        self._values[name] += n

    def get(self, name: str) -> int:
        return self._values.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        return dict(self._values)


# ------------------------------------------------------------------ situations


class History:
    """A time-ordered window of samples of one thing vision sees; looked up by time."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self._t: collections.deque[float] = collections.deque()
        self._v: collections.deque[tuple[float, ...]] = collections.deque()

    def add(self, t: float, *values: float) -> None:
        if self._t and t <= self._t[-1]:
            return  # out of order or repeated (two cameras, a re-sent frame): keep the first
        self._t.append(float(t))
        self._v.append(tuple(float(v) for v in values))
        while self._t and self._t[0] < t - self.seconds:
            self._t.popleft()
            self._v.popleft()

    def at(self, t: float, tolerance: float) -> tuple[float, ...] | None:
        """The sample nearest to `t` within `tolerance` s, else None."""
        if not self._t:
            return None
        times = self._t
        i = bisect.bisect_left(times, t)
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(times) and abs(times[j] - t) <= tolerance + 1e-9:
                if best is None or abs(times[j] - t) < abs(times[best] - t):
                    best = j
        return None if best is None else self._v[best]

    def forget(self, before: float) -> None:
        """Drop samples older than `before` (a new placement: they describe another situation)."""
        while self._t and self._t[0] < before - 1e-9:
            self._t.popleft()
            self._v.popleft()

    def __len__(self) -> int:
        return len(self._t)


@dataclass(frozen=True)
class Situation:
    """What vision saw at one instant, as far as the learning needs it."""

    t: float
    pose: Pose2D | None  # the demonstrator's vision pose (None: not seen near that instant)
    ball: tuple[float, float] | None  # the ball's field position (None: not seen)


@dataclass(frozen=True)
class Piece:
    """One recognised piece of a demonstrator's motion, with the situation at its start and end."""

    demonstrator: str
    segment: Segment
    start: Situation
    end: Situation


class PieceListener(Protocol):
    """What the learning implements to hear every recognised piece (see :meth:`ImitatorBrain.add_listener`)."""

    def on_piece(self, piece: Piece, brain: "ImitatorBrain") -> None: ...


# ------------------------------------------------------------------ modes


class Mode(Protocol):
    """One way of running the brain: what vision poses and episode events mean, what to do on a tick."""

    name: str

    def on_robot(self, robot: str, t: float, x: float, y: float, theta: float) -> None: ...

    def on_ball(self, t: float, x: float, y: float) -> None: ...

    def on_episode(self, event: EpisodeEvent) -> None: ...

    def control(self, now: float) -> list[str]: ...

    def executed(self, name: str, t_sent: float, t_end: float) -> None: ...

    def finish(self) -> None: ...


class ObserveMode:
    """Online recognition: every demonstrator's vision poses through its own segmenter."""

    name = "observe"

    def __init__(self, brain: "ImitatorBrain", recognizer: PrimitiveRecognizer) -> None:
        self.brain = brain
        self.multi = MultiSegmenter(recognizer, brain.params.segmenter)
        self.frames: dict[str, int] = {}  # demonstrator -> poses segmented
        self.segments: dict[str, dict[str, int]] = {}  # demonstrator -> label -> pieces

    def on_robot(self, robot: str, t: float, x: float, y: float, theta: float) -> None:
        b = self.brain
        if robot == b.robot:
            return
        if robot not in b.demonstrators:
            b.counters.add("ignored_poses")
            return
        self.frames[robot] = self.frames.get(robot, 0) + 1
        b.counters.add(f"frames/{robot}")
        try:
            segments = self.multi.push(robot, t, x, y, theta)
        except ValueError:
            b.counters.add("bad_poses")
            return
        self._recognised(robot, segments)

    def on_ball(self, t: float, x: float, y: float) -> None:
        pass  # the brain's history keeps the ball; recognition itself looks only at the demonstrators

    def on_episode(self, event: EpisodeEvent) -> None:
        demos = self.brain.demonstrators
        affected = [event.robot] if event.robot in demos else sorted(demos)
        if event.event in END_EVENTS or event.event == "reset":
            for robot in affected:
                self._flush(robot)

    def control(self, now: float) -> list[str]:
        return []  # watching only: the imitator's body stays where it is

    def executed(self, name: str, t_sent: float, t_end: float) -> None:
        raise RuntimeError("observe mode never asks for a primitive")

    def finish(self) -> None:
        for robot in sorted(self.multi.segmenters):
            self._flush(robot)

    def _flush(self, robot: str) -> None:
        seg = self.multi.segmenters.get(robot)
        if seg is None:
            return
        self._recognised(robot, seg.flush())
        stats = seg.stats
        seg.reset()
        seg.stats = stats

    def _recognised(self, robot: str, segments: list[Segment]) -> None:
        counts = self.segments.setdefault(robot, {})
        for s in segments:
            counts[s.label] = counts.get(s.label, 0) + 1
            self.brain.counters.add(f"segments/{robot}/{s.label}")
            self.brain.on_piece(robot, s)

    def summary(self) -> list[str]:
        """One line per demonstrator: frames segmented and pieces by label."""
        lines = []
        for robot in sorted(self.segments):
            counts = self.segments[robot]
            parts = ", ".join(f"{label} {n}" for label, n in sorted(counts.items(), key=lambda kv: -kv[1]))
            lines.append(f"recognised of {robot}: {self.frames.get(robot, 0)} frames, {sum(counts.values())} "
                         f"pieces ({parts})")
        return lines


class SelfObserveMode:
    """Self-observation: one balanced random primitive per episode about this robot, watched through vision."""

    name = "self-observe"

    def __init__(self, brain: "ImitatorBrain", frame_period: float) -> None:
        self.brain = brain
        p = brain.params.self_observation
        self.observer = SelfObserver({n: q.duration for n, q in brain.profile.primitives.items()}, p,
                                     robot_radius=brain.profile.radius, frame_period=frame_period,
                                     field_spec=brain.field)
        self.rng = np.random.default_rng([p.seed, 0x1A1])
        self.start_t: float | None = None  # an episode about me started then; act once vision has seen me since
        self.finished: str = ""  # why self-observation is over ("" = not yet)

    @property
    def result(self) -> SelfObservation:
        return self.observer.result

    def on_robot(self, robot: str, t: float, x: float, y: float, theta: float) -> None:
        if robot == self.brain.robot:
            self.observer.add_pose(t, x, y, theta)
        else:
            self.observer.add_obstacle(t, x, y, self.brain.params.self_observation.other_robot_radius)

    def on_ball(self, t: float, x: float, y: float) -> None:
        self.observer.add_obstacle(t, x, y, self.brain.field.ball_radius)

    def on_episode(self, event: EpisodeEvent) -> None:
        mine = event.robot in ("", self.brain.robot)
        if event.event in ("reset", "start") and mine:
            self.observer.reset_stream()
            if event.event == "start":
                self.start_t = event.t
        elif event.event in END_EVENTS:
            self.start_t = None
            self.observer.collect(final=True)
            if event.event == "end":
                self._finish("the sim's episodes ended")

    def control(self, now: float) -> list[str]:
        obs, counters = self.observer, self.brain.counters
        for _cmd, outcome in obs.collect():
            counters.add(f"self/{outcome}")
            self._progress()
        if self.finished:
            return []
        if obs.done():
            self._finish("every primitive has its usable executions")
            return []
        if self.start_t is None:
            return []
        pose = obs.latest_pose()
        if pose is None or obs.poses_since(self.start_t) < self.brain.params.self_observation.lead_frames + 1:
            return []  # not seen long enough since the (re)placement: wait for vision (the lead frames)
        self.start_t = None
        if not obs.start_ok(pose[1], pose[2]):
            obs.skip("near_wall")
            counters.add("self/skipped_near_wall")
            return []
        return [obs.next_primitive(self.rng)]

    def executed(self, name: str, t_sent: float, t_end: float) -> None:
        self.observer.commanded(name, t_sent)
        self.brain.counters.add(f"executed/{name}")

    def finish(self) -> None:
        self.observer.collect(final=True)

    def _finish(self, why: str) -> None:
        self.observer.collect(final=True)
        self.finished = why

    def _progress(self) -> None:
        p = self.brain.params.self_observation
        n = sum(self.result.executed.values())
        counters = self.brain.counters
        if p.progress_every and n and n % p.progress_every == 0 and counters.get(f"progress/{n}") == 0:
            counters.add(f"progress/{n}")
            kept = sum(len(v) for v in self.result.kept.values())
            log.info("self-observation: %d executions, %d/%d usable", n, kept,
                     p.executions * len(self.observer.durations))


# ------------------------------------------------------------------ the brain


class ImitatorBrain:
    """The imitator without zenoh: values in, values out. See the module docstring for the inputs and hooks."""

    def __init__(self, robot: str, profile: BodyProfile, params: ImitatorParams = ImitatorParams(), *,
                 demonstrators: Iterable[str] = (), recognizer: PrimitiveRecognizer | None = None,
                 frame_period: float = 1.0 / 30.0, field_spec: FieldSpec = DEFAULT_FIELD,
                 counters: Tally | None = None, learning: LearningPart | None = None) -> None:
        self.robot = robot
        self.profile = profile
        self.params = params
        self.demonstrators = frozenset(demonstrators)
        self.field = field_spec
        self.frame_period = frame_period
        self.counters: Tally = counters if counters is not None else Counts()
        self.now = -math.inf  # the newest time any input carried (stamps what the brain publishes)
        self.histories: dict[str, History] = {d: History(params.history_seconds) for d in self.demonstrators}
        self.since: dict[str, float] = {}  # demonstrator -> its poses before this time are of an old placement
        self.ball = History(params.history_seconds)
        self.listeners: list[PieceListener] = []
        self._last_event: tuple[int, float, int] | None = None  # (episode, t, order) of the last event applied
        self.view = WorldView(field_spec, radii={robot: profile.radius})  # what acting sees of the ball
        self._outputs: list[Message] = []
        self.learning: LearningPart | None = None
        self.acting: ActingPart | None = None
        if params.mode in ("observe", "play"):
            if recognizer is None:
                raise ValueError(f"{params.mode} mode needs a recogniser")
            self.mode: ObserveMode | SelfObserveMode = ObserveMode(self, recognizer)
            effects = effects_from(recognizer)
            if params.learn or learning is not None:
                self.learning = learning if learning is not None else LearningPart(
                    effects, self.demonstrators, params.learning, params.acting, field_spec)
                if params.learn:
                    self.add_listener(self.learning)
            self.acting = ActingPart(effects, params.acting, params.repertoire, self.learning)
        else:
            self.mode = SelfObserveMode(self, frame_period)
        self.recognizer = recognizer

    # ------------------------------------------------------------ inputs
    def on_detections(self, frame: DetectionFrame) -> None:
        """One camera frame's detections: every robot's pose, then the ball(s)."""
        t = frame.t_capture
        self._saw(t)
        if self.acting is not None:
            self.view.update_detections(frame)
        for r in frame.robots:
            if r.id and r.confidence >= self.params.min_confidence:
                self._robot(r.id, t, r.x, r.y, r.theta)
        best = max(frame.balls, key=lambda b: b.confidence, default=None)
        if best is not None and best.confidence >= self.params.min_confidence:
            self.ball.add(t, best.x, best.y)
        for b in frame.balls:
            if b.confidence >= self.params.min_confidence:
                self.mode.on_ball(t, b.x, b.y)

    def on_pose(self, pose: RobotPose) -> None:
        """One robot's vision pose (the ``robot/*/pose`` fan-out: no ball)."""
        if self.params.camera and pose.camera != self.params.camera:
            return
        self._saw(pose.t_capture)
        if self.acting is not None:
            self.view.update_pose(pose)
        if pose.confidence >= self.params.min_confidence:
            self._robot(pose.robot, pose.t_capture, pose.x, pose.y, pose.theta)

    def on_episode(self, event: EpisodeEvent) -> None:
        """A referee event: flushes streams at an episode's end, forgets poses of an old placement.

        Events are applied in the referee's order only: one heard twice, or one older than what was already
        applied (the subscription delivering a reset after the sim's answer to a resuming node brought the
        start), is dropped and counted.
        """
        key = (event.episode, event.t, EVENT_ORDER.get(event.event, len(EVENT_ORDER)))
        if self._last_event is not None and key <= self._last_event:
            self.counters.add("stale_events")
            return
        self._last_event = key
        self._saw(event.t)
        if event.event in ("reset", "start"):
            affected = [event.robot] if event.robot in self.demonstrators else sorted(self.demonstrators)
            for robot in affected:
                self.since[robot] = event.t
                self.histories[robot].forget(before=event.t)
            self.ball.forget(before=event.t)  # every reset re-places the ball
            self.view.forget(before=event.t)
        self.mode.on_episode(event)
        if self.learning is not None and self.params.learn:
            self.learning.on_episode(event, self)
        if self.acting is not None:
            mine = event.robot == self.robot or (event.robot == "" and self.params.mode == "play")
            if event.event == "start" and mine:
                self.acting.start(event)
                self.counters.add("episodes_played")
            elif event.event in END_EVENTS or event.event in ("reset", "start"):
                self.acting.stop()

    def control(self, now: float) -> list[str]:
        """Primitives to execute now (self-observe: one per episode start; playing: the policy's next one)."""
        self._saw(now)
        if self.acting is not None:
            if not self.acting.playing:
                return []
            out = self.acting.control(now, self.latest_ball(now))
            if self.acting.waiting == "no_fresh_pose":
                self.counters.add("acting/no_fresh_pose")
            return out
        return self.mode.control(now)

    def executed(self, name: str, t_sent: float, t_end: float) -> None:
        """The adapter sent `name` at `t_sent`; it runs until `t_end` (the adapter's clock)."""
        if self.acting is not None:
            self.acting.executed_primitive(t_end)
            self.counters.add(f"played/{name}")
            return
        self.mode.executed(name, t_sent, t_end)

    def finish(self) -> None:
        """End of the run: flush every stream (the last pieces come out through :meth:`take_outputs`)."""
        self.mode.finish()
        if self.learning is not None and self.params.learn:
            self.learning.finish(self)

    def clock_reset(self) -> None:
        """The clock restarted (a new sim run): everything stamped with the old time goes, what was learned stays.

        Streams are dropped, not flushed (their last pieces would pair old times with new ones); each
        demonstrator's learning context is broken as at a reset.
        """
        if isinstance(self.mode, ObserveMode):
            self.mode.multi.reset()
        if self.learning is not None and self.params.learn:
            for d in sorted(self.demonstrators):
                self.learning.learner.referee(d, "reset")
                self.learning.episode_items.pop(d, None)
                self.learning.episode_pieces.pop(d, None)
        for hist in self.histories.values():
            hist.forget(before=math.inf)
        self.ball.forget(before=math.inf)
        self.view = WorldView(self.field, radii={self.robot: self.profile.radius})
        self.since.clear()
        self._last_event = None
        if self.acting is not None:
            self.acting.stop()
            self.acting.own = type(self.acting.own)()
        self.now = -math.inf

    @property
    def playing(self) -> bool:
        return self.acting is not None and self.acting.playing

    def latest_ball(self, now: float, max_age: float = 0.5) -> tuple[float, float] | None:
        """The ball to act on: seen, or followed by the world view's tracker while a robot hides it."""
        track = self.view.track
        if track is None or now - track.last.t > self.view.params.ball_hold_time:
            return None  # never seen, or too long ago to predict (and never integrated over a clock jump)
        self.view.advance(now)
        b = self.view.ball_seen(max_age=max_age)
        return None if b is None else (b.x, b.y)

    # ------------------------------------------------------------ outputs
    def take_outputs(self) -> list[Message]:
        """Messages to publish, oldest first; the brain forgets them."""
        out, self._outputs = self._outputs, []
        return out

    def emit(self, message: Message) -> None:
        """Queue a message for :meth:`take_outputs` (the learning's predictions and LPs go out this way too)."""
        self._outputs.append(message)

    @property
    def finished(self) -> str:
        """Self-observe: why there is enough to train ("" while not); observe: always ""."""
        return getattr(self.mode, "finished", "")

    def train(self) -> tuple[PrimitiveRecognizer, SelfObservation]:
        """Self-observe: train the recogniser on what was observed (ValueError when that is not enough)."""
        if not isinstance(self.mode, SelfObserveMode):
            raise RuntimeError("only self-observe mode trains")
        self.mode.finish()
        result = self.mode.result
        rec = train(result, self.params.recognizer, self.params.self_observation)
        self.recognizer = rec
        return rec, result

    def summary(self) -> list[str]:
        """Human-readable lines on what the brain did (the node logs them at the end)."""
        if isinstance(self.mode, ObserveMode):
            return self.mode.summary()
        return [f"self-observation: {self.mode.result.summary()}"]

    # ------------------------------------------------------------ hooks
    def add_listener(self, listener: PieceListener) -> None:
        """Hear every recognised piece of every demonstrator (the learning plugs in here)."""
        self.listeners.append(listener)

    def on_piece(self, demonstrator: str, segment: Segment) -> None:
        """Hook: one recognised piece. Publishes it, then hands it with its situations to every listener."""
        self.emit(segment.to_recognized(self.robot, demonstrator, t=self.now))
        if not self.listeners:
            return
        piece = Piece(demonstrator, segment, self.situation(demonstrator, segment.start_t),
                      self.situation(demonstrator, segment.end_t))
        for listener in self.listeners:
            listener.on_piece(piece, self)

    def situation(self, demonstrator: str, t: float) -> Situation:
        """The demonstrator's vision pose and the ball nearest to time `t` (within one frame period)."""
        tol = 0.51 * self.frame_period
        hist = self.histories.get(demonstrator)
        p = hist.at(t, tol) if hist is not None else None
        b = self.ball.at(t, tol)
        return Situation(t, Pose2D(*p) if p is not None else None, (b[0], b[1]) if b is not None else None)

    # ------------------------------------------------------------ internals
    def _saw(self, t: float) -> None:
        if t > self.now:
            self.now = t

    def _robot(self, robot: str, t: float, x: float, y: float, theta: float) -> None:
        if robot == self.robot and self.acting is not None:
            self.acting.on_own_pose(t, x, y, theta)
        hist = self.histories.get(robot)
        if hist is not None:
            if t < self.since.get(robot, -math.inf) - 1e-9:
                self.counters.add("stale_poses")  # delivered after the placement changed, from before it
                return
            hist.add(t, x, y, theta)
        self.mode.on_robot(robot, t, x, y, theta)

"""The imitator's pure core: vision messages and episode events in; recognised pieces, predictions and commands out.

A :class:`~protege.runtime.brain.Brain`: testable without zenoh, adapters or files, run unchanged by the
imitator node (agents/imitator/node.py) and by the in-process runner (sim/runner.py).

What it does depends on its mode:

* ``observe`` / ``play`` (:class:`ObserveMode`): one online segmenter per demonstrator; every recognised
  piece is published and handed, with the situation vision showed at its start and end (the brain's short
  per-demonstrator :class:`History`), to every :class:`PieceListener` (the learning part,
  agents/imitator/learning.py). In an episode about the imitator the acting part (agents/imitator/acting.py)
  plays with what was learned.
* ``self-observe`` (agents/imitator/self_observe.py): one balanced random primitive per episode about this
  robot; :attr:`ImitatorBrain.finished` says when there is enough to train the recogniser.
"""

from __future__ import annotations

import bisect
import collections
import logging
import math
from dataclasses import dataclass, field
from typing import Iterable, Literal, Protocol


from ...hardware.profiles import BodyProfile
from ...runtime.geometry import DEFAULT_FIELD, FieldSpec
from ...runtime.messages import DetectionFrame, EpisodeEvent, Message, RobotPose
from ..recognition.recognizer import PrimitiveRecognizer, RecognizerParams
from ..recognition.segmenter import MultiSegmenter, Segment, SegmenterParams
from ..recognition.self_observation import SelfObservation, SelfObservationParams
from ..recognition.training import train
from ..worldview import WorldView
from ..acting.policy import ActingParams
from ..learning.learner import Piece
from ..learning.situation import Situation
from .acting import ActingPart
from .host import Counts, Host, Tally
from .learning import LearningPart, effects_from
from .self_observe import END_EVENTS, SelfObserveMode
from ..learning.params import LearningParams

log = logging.getLogger("protege.imitator")

#: The referee's order of events within one episode and instant (a reset places, a start follows, an end closes).
EVENT_ORDER = {"reset": 0, "start": 1, "goal": 2, "own_goal": 2, "timeout": 2, "end": 3}


@dataclass(frozen=True)
class ImitatorParams:
    """The team file's [imitator] table."""

    mode: Literal["observe", "play", "self-observe"] = "observe"  # observe: learn from every demonstrator and
    # play the episodes about the imitator; play: also play the episodes about everyone; self-observe: train
    # the recogniser
    repertoire: Literal["learned", "primitives_only"] = "learned"  # what acting chooses from (primitives_only:
    # nothing learned, the ablation)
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


class PieceListener(Protocol):
    """What the learning implements to hear every recognised piece (see :meth:`ImitatorBrain.add_listener`)."""

    def on_piece(self, demonstrator: str, piece: Piece, host: Host) -> None: ...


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
            self.acting = ActingPart(effects, params.acting, params.repertoire, self.learning, robot=robot,
                                     emit=self.emit, count=self.counters.add, radius=profile.radius,
                                     learn=params.learn)
        else:
            self.mode = SelfObserveMode(self, profile, params.self_observation, frame_period, field_spec)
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
        tracked = self._tracked_ball(t)
        best = max(frame.balls, key=lambda b: b.confidence, default=None)
        if tracked is not None:  # one tracker for what demonstrators met and what the imitator plays on
            self.ball.add(t, *tracked)
        elif best is not None and best.confidence >= self.params.min_confidence:
            self.ball.add(t, best.x, best.y, 0.0)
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
                self.acting.stop(event)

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
            self.acting.own = None
        self.now = -math.inf

    @property
    def playing(self) -> bool:
        return self.acting is not None and self.acting.playing

    def _tracked_ball(self, t: float) -> tuple[float, float, float] | None:
        """The world view's ball at `t` (:meth:`WorldView.ball_estimate`, however long unseen: where it was last
        seen, and how long ago, is a situation too); None when the view keeps no track (self-observation)."""
        if self.acting is None:
            return None
        return self.view.ball_estimate(t, hold=math.inf)

    def latest_ball(self, now: float) -> tuple[float, float, float] | None:
        """The ball to act on (x, y, seconds unseen), from the same tracker the learning's situations use."""
        self.view.advance(now)
        return self.view.ball_estimate(now, hold=math.inf)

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
        try:
            piece = Piece(segment.label, segment.start_t, segment.end_t, (segment.dx, segment.dy, segment.dtheta),
                          self.situation(demonstrator, segment.start_t), self.situation(demonstrator, segment.end_t))
        except ValueError:  # a non-finite piece: the learner would refuse it too
            self.counters.add("learning/refused")
            return
        for listener in self.listeners:
            listener.on_piece(demonstrator, piece, self)

    def situation(self, demonstrator: str, t: float) -> Situation | None:
        """The demonstrator's vision pose and the ball nearest to time `t` (within one frame period); None when
        vision did not see the demonstrator then."""
        tol = 0.51 * self.frame_period
        hist = self.histories.get(demonstrator)
        p = hist.at(t, tol) if hist is not None else None
        if p is None:
            return None
        b = self.ball.at(t, tol)
        return Situation(p[0], p[1], p[2], (b[0], b[1]) if b is not None else None, t=t,
                         ball_age=b[2] if b is not None else 0.0)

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

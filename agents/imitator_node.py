"""The imitator process: self-observation, then online recognition of every demonstrator.

A thin node (role "imitator") around the pure cores in agents/:

* mode ``self-observe``: on each episode ``start`` about this robot it
  executes one random primitive (balanced) through its own hardware adapter,
  records its own vision poses (:class:`~protege.agents.recognition.self_observation.SelfObserver`),
  and after the ``end`` event (or once every primitive has enough usable
  executions) trains the recogniser, prints the held-out report, saves the
  model to ``imitator.model_path`` and exits 0.
* mode ``observe`` (default): loads the model and runs one online segmenter
  per demonstrator on what vision reports of it, publishing each recognised
  piece as a :class:`~protege.runtime.messages.Recognized` on
  ``imitator/<me>/recognized``.

What it subscribes to, and nothing else: ``vision/*/detections`` (or
``robot/*/pose``), ``episode`` and, under a sim clock, ``clock``. Never
``truth/**``, never a key a demonstrator publishes (its IR/CAN wire, its
status, its command log): everything it knows of a demonstrator is what the
camera saw (tests/test_imitator.py proves it).

Run by the launcher: ``python -m protege.agents.imitator_node --config imitator.json``.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping

import numpy as np

from ..hardware.adapter import AdapterError, HardwareAdapter, known_backends, make_node_adapter
from ..hardware.profiles import PROFILES, profile as body_profile
from ..runtime.clock import ClockParams, LockstepParticipant, clock_params
from ..runtime.config import ConfigError, build_params, check_fields, read_config_file
from ..runtime.geometry import DEFAULT_FIELD
from ..runtime.keys import Keys, check_chunk
from ..runtime.messages import DetectionFrame, EpisodeEvent, Recognized, RobotPose
from ..runtime.node import Node, configure_logging, run_node_cli
from ..runtime.zconfig import ZenohSettings
from ..runtime.modelfile import ModelFileError
from .experiment.self_observe import observe_in_process
from .recognition.recognizer import PrimitiveRecognizer, RecognizerParams
from .recognition.segmenter import MultiSegmenter, Segment, SegmenterParams
from .recognition.self_observation import SelfObservationParams, SelfObserver
from .recognition.training import format_report, train

log = logging.getLogger("protege.imitator")

#: Episode events that end an episode (a demonstrator's stream is flushed on them).
END_EVENTS = ("goal", "own_goal", "timeout", "end")
#: Adapters whose far end is the simulator: self-observation in-process is faithful for them.
SIM_ADAPTERS = ("sim-ir", "sim-can")


@dataclass(frozen=True)
class ImitatorParams:
    """The team file's [imitator] table."""

    mode: Literal["observe", "self-observe"] = "observe"  # what the process does
    model_path: str = "runs/self-model.npz"  # recogniser model: read in observe, written in self-observe
    if_missing: Literal["auto", "fail", "learn-in-process"] = "auto"  # observe without a model file:
    # auto = learn in-process when the adapter is simulated (the sim IS the body), else fail with a message
    vision: Literal["detections", "poses"] = "detections"  # vision/*/detections or robot/*/pose
    camera: str = ""  # only this camera's detections/poses ("" = any: one camera per team)
    demonstrators: tuple[str, ...] = ()  # robots to observe; empty = every other robot of the team
    min_confidence: float = 0.0  # vision detections below this are ignored
    control_period: float = 0.01  # s of wall time between control passes in real-time mode
    lockstep_frame_wait: float = 0.5  # s of wall time a tick waits for its camera frame before going on
    recognizer: RecognizerParams = field(default_factory=RecognizerParams)  # training (self-observe)
    segmenter: SegmenterParams = field(default_factory=SegmenterParams)  # online segmentation (observe)
    self_observation: SelfObservationParams = field(default_factory=SelfObservationParams)


_IGNORED = ("hat", "role", "skill", "skill_params", "start", "restart", "seed")


@dataclass(frozen=True)
class ImitatorConfig:
    """What the launcher writes for the imitator (JSON)."""

    team: str
    robot: str
    body: str
    node: str = ""
    adapter: str = "sim-ir"
    adapter_options: dict[str, Any] = field(default_factory=dict)
    clock: ClockParams = ClockParams()
    robots: dict[str, Any] = field(default_factory=dict)  # the team roster: robot id -> {"hat": id}, nothing more
    imitator: ImitatorParams = ImitatorParams()

    @property
    def node_name(self) -> str:
        return self.node or self.robot

    @property
    def demonstrators(self) -> tuple[str, ...]:
        if self.imitator.demonstrators:
            return self.imitator.demonstrators
        return tuple(r for r in self.robots if r != self.robot)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ImitatorConfig":
        check_fields(data, cls, ignored=_IGNORED, required=("team", "robot", "body"), what="imitator")
        for what in ("team", "robot"):
            try:
                check_chunk(what, data[what])
            except (ValueError, TypeError) as exc:
                raise ConfigError(what, str(exc)) from None
        if data["body"] not in PROFILES:
            raise ConfigError("body", f"unknown body {data['body']!r}", ", ".join(sorted(PROFILES)))
        adapter = data.get("adapter", "sim-ir")
        if adapter not in known_backends():
            raise ConfigError("adapter", f"{adapter!r} is not a known adapter", ", ".join(sorted(known_backends())))
        clock = clock_params(data.get("clock"))
        if clock.mode not in ("lockstep", "sim", "real"):
            raise ConfigError("clock.mode", f"{clock.mode!r} is not a clock mode", "lockstep, sim, real")
        params = build_params(ImitatorParams, data.get("imitator") or {}, "imitator")
        robots = data.get("robots") or {}
        if not isinstance(robots, Mapping):
            raise ConfigError("robots", "expected a map of robot id -> entry")
        for rid in params.demonstrators:
            if robots and rid not in robots:
                raise ConfigError("imitator.demonstrators", f"{rid!r} is not a robot of the team", ", ".join(robots))
        options = data.get("adapter_options") or {}
        if not isinstance(options, Mapping):
            raise ConfigError("adapter_options", "expected a table")
        return cls(team=data["team"], robot=data["robot"], body=data["body"], node=str(data.get("node", "")),
                   adapter=adapter, adapter_options=dict(options), clock=clock, robots=dict(robots),
                   imitator=params)

    @classmethod
    def load(cls, path: str | Path) -> "ImitatorConfig":
        return cls.from_dict(read_config_file(path))


class ImitatorNode(Node):
    """The imitator as a zenoh node. Use as a context manager, then :meth:`spin`."""

    role = "imitator"

    def __init__(self, config: ImitatorConfig, *, zenoh_settings: ZenohSettings | None = None,
                 recognizer: PrimitiveRecognizer | None = None, adapter: HardwareAdapter | None = None,
                 session: Any = None) -> None:
        super().__init__(config.node_name, keys=Keys(config.team), zenoh_settings=zenoh_settings, session=session)
        self.config = config
        self.params = config.imitator
        self.profile = body_profile(config.body)
        self.mode = config.clock.mode
        self.recognizer = recognizer
        self.adapter = adapter  # None: opened (and closed) by the node in self-observe mode
        self.exit_code = 0
        self.frames: dict[str, int] = {}  # demonstrator -> poses segmented
        self.segments: dict[str, dict[str, int]] = {}  # demonstrator -> label -> segments
        self._since: dict[str, float] = {}  # demonstrator -> poses before this time belong to an old placement
        self._held: list[tuple[int, float, float]] = []  # lockstep ticks waiting for their frame
        self._last_frame_t = -math.inf
        self._demos = set(config.demonstrators)
        # self-observation state
        self.observer: SelfObserver | None = None
        self._rng = np.random.default_rng([self.params.self_observation.seed, 0x1A1])
        self._start_t: float | None = None  # an episode about me started then; act at the first fresh pose
        self._episode_done = True

    # ------------------------------------------------------------ lifecycle
    def open(self) -> None:
        keys, p = self.keys, self.params
        if p.mode == "observe":
            if self.recognizer is None:
                raise ModelFileError(None, "observe mode needs a recogniser")
            self.multi = MultiSegmenter(self.recognizer, p.segmenter)
            self._recognized = self.publisher(keys.recognized(self.config.robot), Recognized)
        else:
            self.observer = SelfObserver({n: q.duration for n, q in self.profile.primitives.items()},
                                         p.self_observation, robot_radius=self.profile.radius,
                                         frame_period=self.config.clock.dt)
        # episode first: the node dispatches subscriptions in this order, so a reset is seen before
        # the poses of the new placement that arrived with it
        self.subscribe(keys.episode(), EpisodeEvent, self._on_episode)
        if p.vision == "detections":
            key = keys.detections(p.camera) if p.camera else keys.all_detections()
            self.subscribe(key, DetectionFrame, self._on_detections, depth=1024)
        else:
            key = keys.pose(self.config.robot) if p.mode == "self-observe" else keys.poses()
            self.subscribe(key, RobotPose, self._on_pose, depth=4096)
        if self.mode in ("lockstep", "sim"):
            self.participant = LockstepParticipant(self, lockstep=self.mode == "lockstep")
            self.participant.on_tick(self._on_tick)
        else:
            self.every(p.control_period, lambda: self.control(self.now()))
        if p.mode == "self-observe" and self.adapter is None:
            cfg = self.config
            self.adapter = make_node_adapter(cfg.adapter, cfg.robot, self.profile, cfg.adapter_options,
                                             clock=self.now, session=self.session, team=cfg.team)
            self.close_on_exit(self.adapter.close, "the adapter")
        self.log.info("imitator %s (%s, %s mode, adapter %s, clock %s) ready; demonstrators: %s",
                      self.config.robot, self.profile.kind, p.mode, self.config.adapter, self.mode,
                      ", ".join(sorted(self._demos)) or "none")

    # ------------------------------------------------------------ vision in
    def _on_detections(self, frame: DetectionFrame, _key: str) -> None:
        p = self.params
        t = frame.t_capture
        for r in frame.robots:
            if r.id and r.confidence >= p.min_confidence:
                self._pose(r.id, t, r.x, r.y, r.theta)
        if self.observer is not None:
            ball_r = DEFAULT_FIELD.ball_radius
            for b in frame.balls:
                self.observer.add_obstacle(t, b.x, b.y, ball_r)
        self._frame_done(t)

    def _on_pose(self, pose: RobotPose, _key: str) -> None:
        if self.params.camera and pose.camera != self.params.camera:
            return
        if pose.confidence >= self.params.min_confidence:
            self._pose(pose.robot, pose.t_capture, pose.x, pose.y, pose.theta)
        self._frame_done(pose.t_capture)

    def _pose(self, robot: str, t: float, x: float, y: float, theta: float) -> None:
        if robot == self.config.robot:
            if self.observer is not None:
                self.observer.add_pose(t, x, y, theta)
            return
        if self.observer is not None:
            self.observer.add_obstacle(t, x, y, self.params.self_observation.other_robot_radius)
            return
        if robot not in self._demos:
            self.counters.add("ignored_poses")
            return
        if t < self._since.get(robot, -math.inf) - 1e-9:
            self.counters.add("stale_poses")  # from before the placement changed
            return
        self.frames[robot] = self.frames.get(robot, 0) + 1
        self.counters.add(f"frames/{robot}")
        try:
            segments = self.multi.push(robot, t, x, y, theta)
        except ValueError:
            self.counters.add("bad_poses")
            return
        self._publish(robot, segments)

    def _publish(self, robot: str, segments: list[Segment]) -> None:
        counts = self.segments.setdefault(robot, {})
        for seg in segments:
            counts[seg.label] = counts.get(seg.label, 0) + 1
            self.counters.add(f"segments/{robot}/{seg.label}")
            self._recognized.put(seg.to_recognized(self.config.robot, robot, t=self.now()))

    # ------------------------------------------------------------ episodes
    def _on_episode(self, event: EpisodeEvent, _key: str) -> None:
        if self.params.mode == "observe":
            affected = [event.robot] if event.robot in self._demos else sorted(self._demos)
            if event.event in END_EVENTS or event.event == "reset":
                for robot in affected:
                    self._flush(robot)
            if event.event in ("reset", "start"):
                for robot in affected:
                    self._since[robot] = event.t
            return
        assert self.observer is not None
        mine = event.robot in ("", self.config.robot)
        if event.event in ("reset", "start") and mine:
            self.observer.reset_stream()
            if event.event == "start":
                self._start_t = event.t
                self._episode_done = False
        elif event.event in END_EVENTS:
            self._start_t = None
            self._episode_done = True
            self.observer.collect(final=True)
            if event.event == "end":
                self._finish_self_observation("the sim's episodes ended")

    def _flush(self, robot: str) -> None:
        seg = self.multi.segmenters.get(robot)
        if seg is None:
            return
        self._publish(robot, seg.flush())
        stats = seg.stats
        seg.reset()
        seg.stats = stats

    # ------------------------------------------------------------ time and control
    def _on_tick(self, tick: int, t: float) -> None:
        if self.participant is not None and self.participant.lockstep and self._last_frame_t < t - 1e-9:
            self.participant.hold(tick)  # act (and ack) once the frame of this tick has been seen
            self._held.append((tick, t, time.monotonic()))
            return
        self.control(t)

    def _frame_done(self, t: float) -> None:
        self._last_frame_t = max(self._last_frame_t, t)
        self._release(lambda tick, tt, since: tt <= t + 1e-9)

    def _release(self, due) -> None:
        keep = []
        for item in self._held:
            if due(*item):
                self.control(item[1])
                assert self.participant is not None
                self.participant.release(item[0])
            else:
                keep.append(item)
        self._held = keep

    def spin_once(self, timeout: float = 0.05) -> int:
        n = super().spin_once(timeout)
        if self._held:
            now = time.monotonic()
            self._release(lambda tick, tt, since: now - since > self.params.lockstep_frame_wait)
        return n

    def control(self, now: float) -> None:
        """Self-observe: execute one primitive per episode start, collect finished executions."""
        if self.observer is None:
            return
        adapter = self.adapter
        if adapter is not None:
            try:
                adapter.poll(now)
            except AdapterError as exc:
                self.counters.add("adapter_errors")
                self.log.warning("adapter poll failed: %s", exc)
        obs = self.observer
        for cmd, outcome in obs.collect():
            self.counters.add(f"self/{outcome}")
            self._progress()
        if obs.done():
            self._finish_self_observation("every primitive has its usable executions")
            return
        if self._start_t is None:
            return
        pose = obs.latest_pose()
        if pose is None or obs.poses_since(self._start_t) < self.params.self_observation.lead_frames + 1:
            return  # not seen long enough since the (re)placement: wait for vision (the lead frames)
        self._start_t = None
        if not obs.start_ok(pose[1], pose[2]):
            obs.skip("near_wall")
            self.counters.add("self/skipped_near_wall")
            return
        name = obs.next_primitive(self._rng)
        try:
            receipt = adapter.execute(name)
        except AdapterError as exc:
            self.counters.add("adapter_errors")
            self.log.warning("could not execute %s: %s", name, exc)
            return
        obs.commanded(name, receipt.t_sent)
        self.counters.add(f"executed/{name}")

    def _progress(self) -> None:
        obs = self.observer
        every = self.params.self_observation.progress_every
        n = sum(obs.result.executed.values())
        if every and n and n % every == 0 and self.counters.get(f"progress/{n}") == 0:
            self.counters.add(f"progress/{n}")
            kept = sum(len(v) for v in obs.result.kept.values())
            self.log.info("self-observation: %d executions, %d/%d usable", n, kept,
                          self.params.self_observation.executions * len(obs.durations))

    def _finish_self_observation(self, why: str) -> None:
        if self.stopping:
            return
        obs = self.observer
        obs.collect(final=True)
        result = obs.result
        self.log.info("self-observation over (%s): %s", why, result.summary())
        try:
            rec = train(result, self.params.recognizer, self.params.self_observation)
        except ValueError as exc:
            self.log.error("cannot train: %s", exc)
            self.exit_code = 1
            self.stop()
            return
        path = Path(self.params.model_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(path)
        print(format_report(rec, result), flush=True)
        self.log.info("model saved to %s", path)
        self.recognizer = rec
        self.exit_code = 0
        self.stop()

    def finish(self) -> None:
        """Flush every demonstrator (end of the run) and say what was recognised of each."""
        if self.params.mode == "observe":
            for robot in sorted(self.multi.segmenters):
                self._flush(robot)
            for robot in sorted(self.segments):
                counts = self.segments[robot]
                total = sum(counts.values())
                parts = ", ".join(f"{label} {n}" for label, n in sorted(counts.items(), key=lambda kv: -kv[1]))
                self.log.info("recognised of %s: %d frames, %d pieces (%s)", robot, self.frames.get(robot, 0),
                              total, parts)


def load_or_learn(config: ImitatorConfig) -> PrimitiveRecognizer:
    """The recogniser of observe mode: the model file, or (per ``if_missing``) in-process self-observation."""
    p = config.imitator
    path = Path(p.model_path)
    try:
        return PrimitiveRecognizer.load(path)
    except ModelFileError as exc:
        missing = not path.exists()
        learn = p.if_missing == "learn-in-process" or (p.if_missing == "auto" and config.adapter in SIM_ADAPTERS)
        if not missing or not learn:
            raise ModelFileError(path, f"{exc.reason}. Train one first: `protege learn-self --out {path}` (or "
                                 "--in-process), or set imitator.if_missing = \"learn-in-process\" for a simulated "
                                 "imitator") from None
    log.warning("no model at %s: learning in-process (the imitator's adapter %s is simulated)", path, config.adapter)
    obs = observe_in_process(p.self_observation, body=config.body, robot=config.robot,
                             progress=lambda s: log.info("%s", s))
    rec = train(obs, p.recognizer, p.self_observation)
    print(format_report(rec, obs), flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.save(path)
    return rec


def main(config: ImitatorConfig | Mapping[str, Any]) -> int:
    """Run the imitator. Exit 0 when done (self-observe: model saved), 1 on failure, 2 for a bad config."""
    if not isinstance(config, ImitatorConfig):
        try:
            config = ImitatorConfig.from_dict(config)
        except ConfigError as exc:
            print(f"imitator config: {exc}", file=sys.stderr)
            return 2
    configure_logging(config.node_name)
    recognizer = None
    if config.imitator.mode == "observe":
        try:
            recognizer = load_or_learn(config)
        except ModelFileError as exc:
            log.error("%s", exc)
            return 2
    try:
        with ImitatorNode(config, recognizer=recognizer) as node:
            node.install_signal_handlers()
            node.spin()
            node.finish()
            node.publish_status()
            time.sleep(0.2)  # let the last segments and the heartbeat leave before the session closes
            return node.exit_code
    except AdapterError as exc:
        log.error("imitator %s: cannot open its %s adapter: %s", config.robot, config.adapter, exc)
        return 1


def _cli(argv: list[str] | None = None) -> int:
    return run_node_cli("python -m protege.agents.imitator_node",
                        "Run the imitator (self-observation or online recognition).",
                        ImitatorConfig.load, lambda config, _args: main(config), argv, what="imitator")


if __name__ == "__main__":
    sys.exit(_cli())

"""One in-process episode runner: sim harness -> rendered frame -> vision pipeline -> brains -> harness.

Why one: self-observation, bench_pipeline, the tests and the experiment's
``--in-process`` mode must all run the same loop, with the same episode
schedule and referee as a launched team (:class:`~protege.sim.referee.Referee`,
which the sim node uses too), so a figure measured in one process means what
it means in a team. No zenoh, no threads: every step is deterministic given
the seeds.

Per camera frame (one world step):

1. the frame of the current instant is rendered and goes through the vision
   server's own pipeline (or, with ``vision=False``, the truth poses stand in
   for vision: a fast mode for tests and sweeps);
2. every agent gets the :class:`~protege.runtime.messages.DetectionFrame`
   captured ``frame_delay`` frames ago: 1 by default, as a launched lockstep
   team's robots see a frame one tick after its capture (a skill that needs
   fresh poses plays here as it plays there; docs/experiment.md);
3. every agent is asked what to execute now; each primitive is executed
   through the harness, i.e. the robot's link (lossy IR for ``sim-ir``
   robots, a perfect wire otherwise) and logged;
4. the world steps; the referee turns its events into episode events, which
   every agent gets; a finished episode becomes an :class:`EpisodeResult`.

Brains: anything that implements :class:`~protege.runtime.brain.Brain` (a
demonstrator's RobotBrain, the ImitatorBrain, a baseline, a user's own), driven
as the nodes drive them, with no wrapper.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, NamedTuple

import numpy as np

from ..hardware.profiles import profile as body_profile
from ..runtime.brain import Brain
from ..runtime.messages import BallDetection, DetectionFrame, EpisodeEvent, Message, RobotDetection, RobotPose
from .config import SimConfig
from .harness import ActuationLink, DirectLink, Harness, IRLossLink
from .referee import Referee
from .world import Placement
from ..vision_server.pipeline import HatSpec, VisionConfig, VisionParams, VisionPipeline
from ..vision_server.sources import Frame


@dataclass(frozen=True)
class RunnerParams:
    """How the in-process runner runs (the episodes themselves: the SimConfig's [episodes] and [sim] tables)."""

    vision: bool = True  # rendered frames through the vision pipeline; False: truth poses stand in for vision
    seed: int = 0  # seed of the harness (render noise) and of the IR link's losses
    time_limit: float = 0.0  # s per episode; > 0 overrides the config's episodes.time_limit
    max_seconds: float = 0.0  # s of sim time for the whole run (0 = until the schedule ends)
    calibration_frames: int = 3  # frames the vision pipeline calibrates from (field markers) before episode 0
    max_calibration_frames: int = 50  # give up (RuntimeError) when calibration has not succeeded by then
    trajectory_every: int = 3  # keep every n-th frame of the truth trajectory in the results (1 = all)
    confidence: float = 1.0  # confidence of a truth stand-in detection (vision=False)
    frame_delay: int = 1  # frames between a capture and the agents seeing it: 1, as in a launched lockstep team (a
    # frame of t_k reaches its members at tick k + 1, docs/protocol.md) and from a real camera; 0, the frame of the
    # very instant they act

    def __post_init__(self) -> None:
        if self.trajectory_every < 1 or self.calibration_frames < 1:
            raise ValueError("runner: trajectory_every and calibration_frames must be >= 1")
        if self.frame_delay < 0:
            raise ValueError("runner: frame_delay must not be negative")
        if self.time_limit < 0 or self.max_seconds < 0:
            raise ValueError("runner: time_limit and max_seconds must not be negative")


class LoggedCommand(NamedTuple):
    """One entry of a robot's command log, as the runner executed it (the evaluator's truth); a plain
    (primitive, t_start, duration) tuple, as the recognition's scoring reads it."""

    primitive: str
    t_start: float  # s, when it was sent
    duration: float  # s, until its end


@dataclass
class EpisodeResult:
    """One episode as the runner saw it (truth included: this is for evaluation, never for the brains)."""

    episode: int
    robot: str  # who it was about ("" = everyone played)
    seed: int  # the placement's seed
    start: Placement  # where everything started
    outcome: str  # goal | own_goal | timeout | stopped (the run's max_seconds cut it)
    episode_t: float  # s from its start to its end
    trajectory: dict[str, np.ndarray]  # playing robot(s) -> (n, 4) truth [t, x, y, theta], every n-th frame
    ball: np.ndarray  # (n, 3) truth [t, x, y] on the same frames
    commands: dict[str, list[LoggedCommand]]  # every robot's command log (primitive, t_start, duration)
    seen: dict[str, np.ndarray]  # robot -> (m, 4) its vision poses the agents were given [t_capture, x, y, theta]
    ball_seen: np.ndarray  # (k, 3) the best ball of each frame the agents were given [t_capture, x, y]
    outputs: dict[str, list[Message]] = field(default_factory=dict)  # agent -> messages it output (Recognized ...)


@dataclass
class RunResult:
    """Every episode, and what the run cost."""

    episodes: list[EpisodeResult]
    frames: int  # camera frames processed
    vision_seconds: float  # wall time in the vision pipeline
    wall_seconds: float  # wall time of the whole run
    stopped: str = ""  # why the run ended before the schedule did ("" = it completed)
    unattributed: dict[str, list[Message]] = field(default_factory=dict)  # outputs outside any episode


def mixed_link(config: SimConfig, seed: int) -> ActuationLink:
    """Each robot's wire as its adapter says: the lossy IR link for ``sim-ir`` robots, a perfect one otherwise."""
    ir = [rid for rid, r in config.robots.items() if r.adapter == "sim-ir"]
    if not ir:
        return DirectLink()
    if len(ir) == len(config.robots):
        return IRLossLink.from_config(config, seed=seed)
    sub = dataclasses.replace(config, robots={rid: config.robots[rid] for rid in ir})
    return _PerRobotLink(IRLossLink.from_config(sub, seed=seed), set(ir))


class _PerRobotLink:
    """IR for some robots, a perfect wire for the others."""

    def __init__(self, ir: IRLossLink, ir_robots: set[str]) -> None:
        self.ir = ir
        self.direct = DirectLink()
        self.ir_robots = ir_robots

    def reset(self, episode_seed: int) -> None:
        self.ir.reset(episode_seed)
        self.direct.reset(episode_seed)

    def send(self, robot: str, actuation: Any, t: float) -> None:
        (self.ir if robot in self.ir_robots else self.direct).send(robot, actuation, t)

    def poll(self, t: float) -> list:
        return self.direct.poll(t) + self.ir.poll(t)


class EpisodeRunner:
    """Runs a SimConfig's episode schedule in one process with the given agents (robot id -> brain)."""

    def __init__(self, config: SimConfig, agents: Mapping[str, Brain], params: RunnerParams = RunnerParams(), *,
                 link: ActuationLink | None = None) -> None:
        if params.time_limit > 0:
            config = dataclasses.replace(config, episodes=dataclasses.replace(config.episodes,
                                                                              time_limit=params.time_limit))
        unknown = sorted(set(agents) - set(config.robots))
        if unknown:
            raise ValueError(f"runner: agents for robots not in the config: {unknown}; robots: {list(config.robots)}")
        self.config = config
        self.params = params
        self.agents: dict[str, Brain] = dict(agents)
        self.profiles = {rid: body_profile(r.body) for rid, r in config.robots.items()}
        self.harness = Harness(config, seed=params.seed, link=link if link is not None else mixed_link(config,
                                                                                                        params.seed))
        self.referee = Referee(config, lambda seed, scenario: self.harness.reset(seed, scenario))
        self.pipeline: VisionPipeline | None = None
        if params.vision:
            hats = tuple(HatSpec(rid, r.hat, self.profiles[rid].hat_height, self.profiles[rid].hat_size)
                         for rid, r in config.robots.items())
            self.pipeline = VisionPipeline(VisionConfig(
                team=config.team, hats=hats, field=config.sim.field,  # the markers the sim draws on this field
                vision=VisionParams(calibration_frames=params.calibration_frames, recalibrate=False)))
        self.camera = self.harness.camera.name
        self.seq = 0
        self.frames = 0
        self.vision_seconds = 0.0
        self.unattributed: dict[str, list[Message]] = {}
        self._ep: dict[str, Any] | None = None

    # ------------------------------------------------------------ one frame
    def look(self) -> tuple[DetectionFrame, list[RobotPose]] | None:
        """The current instant through vision (or the truth stand-in); None while vision is not calibrated."""
        h = self.harness
        seq = self.seq
        self.seq += 1
        self.frames += 1
        if self.pipeline is None:
            truth = h.truth()
            c = self.params.confidence
            dets = [RobotDetection(r.id, self.config.robots[r.id].hat, r.x, r.y, r.theta, c, 0.0, 0.0)
                    for r in truth.robots]
            det = DetectionFrame(seq, h.t, h.t, self.camera, dets, [BallDetection(truth.ball_x, truth.ball_y, c)])
            return det, [RobotPose(r.id, seq, h.t, r.x, r.y, r.theta, c, self.camera) for r in dets]
        t0 = time.perf_counter()
        out = self.pipeline.process(Frame(seq, h.t, h.frame(), self.camera))
        self.vision_seconds += time.perf_counter() - t0
        return out

    def calibrate(self) -> None:
        """Let the vision pipeline calibrate from the field markers (stepping the world) before episode 0."""
        if self.pipeline is None:
            return
        while self.pipeline.detector is None:
            if self.seq >= self.params.max_calibration_frames:
                raise RuntimeError("could not calibrate the in-process camera from the field markers in "
                                   f"{self.params.max_calibration_frames} frames")
            self.look()
            self.harness.step()

    # ------------------------------------------------------------ the loop
    def run(self, on_episode: Callable[[EpisodeResult], bool | None] | None = None) -> RunResult:
        """Run until the schedule ends, `on_episode` returns False, or ``max_seconds`` of sim time passed."""
        wall0 = time.perf_counter()
        self.calibrate()
        h, p = self.harness, self.params
        episodes: list[EpisodeResult] = []
        stopped = ""
        t_end = h.t + p.max_seconds if p.max_seconds > 0 else math.inf
        in_flight: deque[tuple[DetectionFrame, list[RobotPose]] | None] = deque()
        self._deliver(self.referee.start(h.t))
        while not self.referee.done:
            in_flight.append(self.look())
            self._record_truth()
            if not p.frame_delay:
                self._hand_over(in_flight.popleft())
            now = h.t
            for rid, agent in self.agents.items():
                for name in agent.control(now):
                    ex = h.execute(rid, name)
                    agent.executed(name, ex.t_start, ex.t_end)
                    if self._ep is not None:
                        self._ep["commands"][rid].append(LoggedCommand(name, ex.t_start, ex.t_end - ex.t_start))
            self._collect_outputs()
            world_events = h.step()
            events = self.referee.step(h.t, world_events)
            # a frame reaches the agents frame_delay steps after its capture, with that step's events and before
            # them, as the launched team's tick k + 1 brings the detections of frame k (a goal's last frame too)
            while p.frame_delay and len(in_flight) >= p.frame_delay:
                self._hand_over(in_flight.popleft())
            for done in self._deliver(events):
                episodes.append(done)
                if on_episode is not None and on_episode(done) is False:
                    stopped = "the per-episode callback stopped the run"
            if stopped:
                break
            if h.t >= t_end - 1e-9:
                stopped = f"max_seconds ({p.max_seconds:g} s of sim time) reached"
                if self._ep is not None:
                    episodes.append(self._close("stopped", h.t - self.referee.started_t))
                break
        for agent in self.agents.values():
            agent.finish()  # the last pieces a brain still holds
        self._collect_outputs()
        return RunResult(episodes, self.frames, self.vision_seconds, time.perf_counter() - wall0, stopped,
                         self.unattributed)

    def _hand_over(self, seen: tuple[DetectionFrame, list[RobotPose]] | None) -> None:
        """A frame's detections to every agent (None: vision not calibrated)."""
        self._record_seen(seen)
        if seen is not None:
            for agent in self.agents.values():
                agent.on_detections(seen[0])

    # ------------------------------------------------------------ bookkeeping
    def _deliver(self, events: list[EpisodeEvent]) -> list[EpisodeResult]:
        """Hand referee events to every agent; the episodes they finished."""
        finished = []
        for ev in events:
            if ev.event in ("goal", "own_goal", "timeout") and self._ep is not None:
                for agent in self.agents.values():
                    agent.on_episode(ev)
                self._collect_outputs()
                finished.append(self._close(ev.event, float(ev.detail.get("episode_t", 0.0))))
                continue
            for agent in self.agents.values():
                agent.on_episode(ev)
            if ev.event == "start":
                self._open(ev)
        return finished

    def _open(self, ev: EpisodeEvent) -> None:
        # the referee placed this episode just now (its events of one step end with this start)
        playing = [ev.robot] if ev.robot else list(self.config.robots)
        self._ep = {"event": ev, "placement": self.referee.placement, "playing": playing, "traj": {r: [] for r in playing}, "ball": [],
                    "commands": {r: [] for r in self.config.robots}, "seen": {r: [] for r in self.config.robots}, "ball_seen": [],
                    "outputs": {r: [] for r in self.agents}, "frame": 0}

    def _close(self, outcome: str, episode_t: float) -> EpisodeResult:
        ep, self._ep = self._ep, None
        assert ep is not None
        ev: EpisodeEvent = ep["event"]
        return EpisodeResult(
            episode=ev.episode, robot=ev.robot, seed=ev.seed, start=ep["placement"], outcome=outcome,
            episode_t=episode_t,
            trajectory={r: np.asarray(v, dtype=float).reshape(-1, 4) for r, v in ep["traj"].items()},
            ball=np.asarray(ep["ball"], dtype=float).reshape(-1, 3), commands=ep["commands"],
            seen={r: np.asarray(v, dtype=float).reshape(-1, 4) for r, v in ep["seen"].items()},
            ball_seen=np.asarray(ep["ball_seen"], dtype=float).reshape(-1, 3),
            outputs=ep["outputs"])

    def _record_seen(self, seen: tuple[DetectionFrame, list[RobotPose]] | None) -> None:
        """What the agents were given in this episode: a frame still in flight when the episode ended, or
        captured before it started, is not theirs (a replay of their streams must see what they saw)."""
        ep = self._ep
        if ep is None or seen is None or seen[0].t_capture < ep["event"].t - 1e-9:
            return
        best = max(seen[0].balls, key=lambda b: b.confidence, default=None)
        if best is not None:
            ep["ball_seen"].append((seen[0].t_capture, best.x, best.y))
        for pose in seen[1]:
            if pose.robot in ep["seen"]:
                ep["seen"][pose.robot].append((pose.t_capture, pose.x, pose.y, pose.theta))

    def _record_truth(self) -> None:
        ep = self._ep
        if ep is None:
            return  # between episodes (the reset pause) or before the first
        if ep["frame"] % self.params.trajectory_every == 0:
            truth = self.harness.truth()
            for r in truth.robots:
                if r.id in ep["traj"]:
                    ep["traj"][r.id].append((truth.t, r.x, r.y, r.theta))
            ep["ball"].append((truth.t, truth.ball_x, truth.ball_y))
        ep["frame"] += 1

    def _collect_outputs(self) -> None:
        for rid, agent in self.agents.items():
            msgs = agent.take_outputs()
            if not msgs:
                continue
            if self._ep is not None:
                self._ep["outputs"][rid].extend(msgs)
            else:
                self.unattributed.setdefault(rid, []).extend(msgs)


def run_episodes(config: SimConfig, agents: Mapping[str, Brain], params: RunnerParams = RunnerParams(), *,
                 on_episode: Callable[[EpisodeResult], bool | None] | None = None,
                 link: ActuationLink | None = None) -> RunResult:
    """Run `config`'s episodes in one process with `agents` (robot id -> brain); see :class:`EpisodeRunner`."""
    return EpisodeRunner(config, agents, params, link=link).run(on_episode)

"""The robot process: a skill and a hardware adapter, wired to vision and the clock.

A demonstrator robot knows the world only through the vision server (the
``vision/*/detections`` frames, or the ``robot/*/pose`` fan-out); it never
subscribes to ``truth/**``. Each time its previous primitive has finished (the
primitive's duration, in sim time under a sim clock), it asks its skill for
the next one and executes it through its adapter. In lockstep it does that in
the tick handler, so the command is on the wire before the tick is acked and a
run does not depend on machine load.

Each executed primitive is logged as a :class:`CommandRecord` on
``truth/commands/<robot>``: the demonstrator's own command log, which only the
evaluator reads (to score the imitator's recognition). Adapter errors are
counted and reported in the status, and never end the loop.

:class:`RobotBrain` is the pure core (tested without zenoh);
:class:`RobotNode` is the thin process around it; :func:`main` is what the
launcher runs: ``python -m protege.agents.robot_node --config robot.json``.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..hardware.adapter import AdapterError, AdapterUnavailableError, CommandReceipt, HardwareAdapter, make_node_adapter
from ..hardware.profiles import PROFILES, BodyProfile, profile as body_profile
from ..runtime.clock import LockstepParticipant
from ..runtime.config import ConfigError, build_params, check_fields, read_config_file
from ..runtime.geometry import FieldSpec
from ..runtime.keys import Keys
from ..runtime.messages import CommandRecord, DetectionFrame, EpisodeEvent, Message, NodeStatus, RobotPose, RobotStatus
from ..runtime.node import Node, configure_logging, run_node_cli
from ..runtime.zconfig import ZenohSettings
from .nodeconfig import RobotNodeConfig, robot_fields, table
from .demonstrators.skills import Skill, SkillError, known_skills, make_skill
from .worldview import WorldView

log = logging.getLogger("protege.robot")

VISION_SOURCES = ("detections", "poses")
#: Episode events after which the robot stands still until the next start.
STOP_EVENTS = ("goal", "own_goal", "timeout", "reset", "end")


# ---------------------------------------------------------------- messages


# ---------------------------------------------------------------- params and config


@dataclass(frozen=True)
class RobotNodeParams:
    """Timing of the robot process (a config's "node_params" table overrides by field name)."""

    control_period: float = 0.01  # s of wall time between control-loop passes in real-time mode
    status_period: float = 1.0  # s of wall time between RobotStatus messages
    settle: float = 0.0  # s after a primitive ends before the next decision (lets vision catch up)
    idle_retry: float = 0.1  # s to wait before deciding again after an idle decision
    error_backoff: float = 0.25  # s to wait after an adapter error before trying again
    vision: str = "detections"  # "detections" (vision/*/detections) or "poses" (robot/*/pose)
    autostart: bool = False  # play from launch without waiting for an episode start (hardware without a referee)
    stop_on_pause: bool = True  # send a stop to a differential body when its episode ends mid-primitive
    resume: bool = True  # on start, ask the sim for the running episode and join it (a restarted robot plays on)
    resume_timeout: float = 2.0  # s to wait for the sim's answer


# fields the launcher writes for every robot that this node does not need
_IGNORED_FIELDS = ("hat", "role", "start", "robots", "imitator", "restart")


@dataclass(frozen=True)
class RobotConfig(RobotNodeConfig):
    """Everything one demonstrator process needs, as the launcher writes it (JSON)."""

    skill: str = "expert"
    skill_params: dict[str, Any] = field(default_factory=dict)
    seed: int = 0  # mixed with each episode's seed and the robot id into the skill's random generator
    node_params: RobotNodeParams = RobotNodeParams()

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "RobotConfig":
        """Validate a config mapping; errors name the bad field and what is allowed."""
        check_fields(data, cls, ignored=_IGNORED_FIELDS, required=("team", "robot", "body"))
        robot = robot_fields(data, cls.adapter)
        skill = data.get("skill", cls.skill)
        if not isinstance(skill, str) or not (skill in known_skills() or ":" in skill):
            raise ConfigError("skill", f"{skill!r} is not a known skill",
                              ", ".join(known_skills()) + ", or 'module:Class'")
        skill_params = table(data, "skill_params")
        seed = data.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ConfigError("seed", f"expected an integer, got {seed!r}")
        node_params = build_params(RobotNodeParams, table(data, "node_params"), "node_params")
        if node_params.vision not in VISION_SOURCES:
            raise ConfigError("node_params.vision", f"{node_params.vision!r} is not a vision source",
                              ", ".join(VISION_SOURCES))
        for name in ("control_period", "status_period", "idle_retry"):
            if not getattr(node_params, name) > 0:
                raise ConfigError(f"node_params.{name}", "must be > 0")
        for name in ("settle", "error_backoff"):
            if not getattr(node_params, name) >= 0:
                raise ConfigError(f"node_params.{name}", "must be >= 0")
        # build the skill once now, so a bad parameter fails at load time with its name
        try:
            built = make_skill(skill, skill_params)
        except ConfigError:
            raise
        except SkillError as exc:
            raise ConfigError("skill", str(exc)) from None
        body = robot["body"]
        refusal = _refuses_body(built, PROFILES[body], robot["field"])
        if refusal:  # else it would launch, stand still and count SkillErrors
            raise ConfigError("skill", f"{skill!r} cannot drive a {body} body: {refusal}",
                              hint="give this robot another skill or body (protege check-skill tests a skill on "
                                   "every body)")
        return cls(**robot, skill=skill, skill_params=skill_params, seed=seed, node_params=node_params)

    @classmethod
    def load(cls, path: str | Path) -> "RobotConfig":
        return cls.from_dict(read_config_file(path))


def _refuses_body(skill: Skill, body: BodyProfile, spec: FieldSpec) -> str:
    """Why `skill` refuses `body` (its SkillError on a first seeded situation), or "" if it takes it."""
    from .demonstrators.conformance import ConformanceParams, seeded_cases

    case = seeded_cases(ConformanceParams(situations=1), spec)[0]
    try:
        skill.decide(case.view("me", spec), "me", body, np.random.default_rng(0))
    except SkillError as exc:
        return str(exc)
    except Exception:  # anything else is check-skill's business, not a body refusal
        return ""
    finally:
        reset = getattr(skill, "reset", None)
        if callable(reset):
            reset()
    return ""


def episode_rng(seed: int, episode_seed: int, robot: str) -> np.random.Generator:
    """The skill's random generator for one episode: reproducible per (config seed, episode seed, robot)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(episode_seed) & 0xFFFFFFFF,
                                  zlib.crc32(robot.encode())])


# ---------------------------------------------------------------- the pure core


class RobotBrain:
    """When to decide, what the skill said, whether this robot plays: no zenoh, no adapter (a
    :class:`~protege.runtime.brain.Brain`).

    The node (or the in-process runner) feeds it vision messages and episode events and calls
    :meth:`control` on every tick or control pass; it answers with the primitive to execute now, if any.
    """

    def __init__(self, robot: str, profile: BodyProfile, skill: Skill, params: RobotNodeParams = RobotNodeParams(),
                 *, seed: int = 0, view: WorldView | None = None) -> None:
        self.robot = robot
        self.profile = profile
        self.skill = skill
        self.params = params
        self.seed = seed
        self.view = view if view is not None else WorldView()
        self.rng = episode_rng(seed, 0, robot)
        self.state = "playing" if params.autostart else "waiting"
        self.episode = -1
        self.busy_until = -math.inf  # the running primitive (or wait) ends then
        self.executed_count = 0  # primitives executed
        self.idle = 0
        self.errors = 0
        self.last_error = ""
        self.last_primitive = ""
        self.ignored_events = 0

    @property
    def playing(self) -> bool:
        return self.state == "playing"

    # -------------------------------------------------- inputs
    def on_detections(self, frame: DetectionFrame) -> None:
        self.view.update_detections(frame)

    def on_pose(self, pose: RobotPose) -> None:
        self.view.update_pose(pose)

    def on_episode(self, event: EpisodeEvent) -> bool:
        """Apply a referee event; True when it changed whether this robot plays."""
        before = self.state
        if event.event == "start":
            self.episode = event.episode
            if event.robot in ("", self.robot):
                self.state = "playing"
                self.busy_until = -math.inf
                self.rng = episode_rng(self.seed, event.seed, self.robot)
                reset = getattr(self.skill, "reset", None)
                if callable(reset):
                    reset()
                # poses from before the reset are of another placement
                self.view.forget(before=event.t)
            else:
                self.state = "paused"
        elif event.event in STOP_EVENTS:
            self.episode = event.episode
            if self.state == "playing":
                self.state = "paused"
        else:
            self.ignored_events += 1
        return self.state != before

    def clock_reset(self) -> None:
        """Time went back (a new run): forget what was seen and any wait stamped with the old clock."""
        self.view = WorldView(field_spec=self.view.field_spec, params=self.view.params, radii=dict(self.view.radii))
        self.busy_until = -math.inf

    # -------------------------------------------------- decisions
    def due(self, now: float) -> bool:
        return self.playing and now >= self.busy_until - 1e-9

    def control(self, now: float) -> list[str]:
        """The primitive to execute now, if any (none: not playing, still busy, or the skill idles).

        A skill naming a primitive the body lacks raises :class:`SkillError` (the node reports it and goes on).
        """
        self.view.advance(now)
        if not self.due(now):
            return []
        choice = self.skill.decide(self.view, self.robot, self.profile, self.rng)
        if choice is None:
            self.idle += 1
            self.busy_until = now + self.params.idle_retry
            return []
        if choice not in self.profile.primitives:
            raise SkillError(f"skill {getattr(self.skill, 'name', self.skill)!r} chose {choice!r}, which the "
                             f"{self.profile.kind} body does not have ({', '.join(sorted(self.profile.primitives))})")
        return [choice]

    def executed(self, name: str, t_sent: float, t_end: float) -> None:
        """The adapter took the primitive; it runs until `t_end` (its clock)."""
        self.executed_count += 1
        self.last_primitive = name
        self.busy_until = t_end + self.params.settle

    def take_outputs(self) -> list[Message]:
        """A demonstrator publishes nothing of its decisions (its status and command log are the node's)."""
        return []

    def finish(self) -> None:
        """Nothing is held back."""

    def failed(self, now: float, error: BaseException) -> None:
        self.errors += 1
        self.last_error = f"{type(error).__name__}: {error}"
        self.busy_until = now + self.params.error_backoff

    def status(self, now: float, adapter: str, adapter_healthy: bool = True) -> RobotStatus:
        mine = self.view.robots.get(self.robot)
        ball = self.view.ball
        return RobotStatus(
            robot=self.robot, t=now, state=self.state, episode=self.episode, body=self.profile.kind,
            skill=str(getattr(self.skill, "name", type(self.skill).__name__)), adapter=adapter,
            phase=str(getattr(self.skill, "phase", "")), last_primitive=self.last_primitive,
            executed=self.executed_count, idle=self.idle, adapter_errors=self.errors, last_error=self.last_error,
            adapter_healthy=adapter_healthy,
            pose_age=mine.age(now) if mine is not None else -1.0,
            ball_age=ball.age(now) if ball is not None else -1.0,
        )


# ---------------------------------------------------------------- the node


class RobotNode(Node):
    """One demonstrator robot as a zenoh node (role "robot")."""

    role = "robot"

    def __init__(self, config: RobotConfig, *, zenoh_settings: ZenohSettings | None = None,
                 adapter: HardwareAdapter | None = None, session: Any = None) -> None:
        super().__init__(config.node_name, keys=Keys(config.team), zenoh_settings=zenoh_settings, session=session)
        self.config = config
        self.profile = body_profile(config.body)
        self.skill = make_skill(config.skill, config.skill_params)
        self.brain = RobotBrain(config.robot, self.profile, self.skill, config.node_params, seed=config.seed,
                                view=WorldView(field_spec=config.field))
        self.mode = config.clock.mode
        self.adapter: HardwareAdapter | None = adapter  # None: opened (and closed) by the node
        self.bounds.field = config.field  # poses and balls beyond the team's field (plus a margin) are refused
        self._view_ignored: tuple[int, dict[str, int]] = (id(None), {})  # (world view, its filtering already counted)

    # -------------------------------------------------- lifecycle
    def open(self) -> None:
        keys, params = self.keys, self.config.node_params
        self._commands = self.publisher(keys.commands(self.config.robot), CommandRecord)
        self._status = self.publisher(keys.robot_status(self.config.robot), RobotStatus)
        if params.vision == "detections":
            self.subscribe(keys.all_detections(), DetectionFrame, self._on_detections)
        else:
            self.subscribe(keys.poses(), RobotPose, self._on_pose)
        self.subscribe(keys.episode(), EpisodeEvent, self._on_episode)
        if self.mode in ("lockstep", "sim"):
            # before the adapter, so the adapter's clock is sim time from the start
            self.participant = LockstepParticipant(self, lockstep=self.mode == "lockstep", params=self.config.clock)
            self.participant.on_tick(self._on_tick)
            self.participant.on_reset(self._on_clock_reset)
        else:
            self.every(params.control_period, self._on_control)
        if self.adapter is None:
            cfg = self.config
            self.adapter = make_node_adapter(cfg.adapter, cfg.robot, self.profile, cfg.adapter_options,
                                             clock=self.now, session=self.session, team=cfg.team)
            self.close_on_exit(self.adapter.close, "the adapter")
        self.every(params.status_period, self.publish_robot_status)
        self.log.info("robot %s (%s, skill %s, adapter %s, clock %s) ready", self.config.robot, self.profile.kind,
                      self.config.skill, self.config.adapter, self.mode)
        if params.resume:
            self.resume_episode()

    def resume_episode(self) -> bool:
        """Join the episode the sim is running (a robot restarted mid-episode plays it instead of sitting it
        out); True when there was one. Live events after it arrive on the subscription, declared before."""
        try:
            events = self.query(self.keys.episode(), EpisodeEvent, self.config.node_params.resume_timeout)
        except Exception as exc:  # zenoh.ZError: nobody to ask is not a reason not to start
            self.log.warning("could not ask for the running episode: %s", exc)
            return False
        for event in events:
            self._on_episode(event, self.keys.episode())
        if events:
            last = events[-1]
            self.counters.add("episodes_resumed")
            self.log.info("joined the running episode %d (last event %s): %s", last.episode + 1, last.event,
                          self.brain.state)  # counted from 1, as the sim's lines count them
        return bool(events)

    # -------------------------------------------------- handlers
    def _on_detections(self, frame: DetectionFrame, _key: str) -> None:
        self.brain.on_detections(frame)

    def _on_pose(self, pose: RobotPose, _key: str) -> None:
        self.brain.on_pose(pose)

    def _on_episode(self, event: EpisodeEvent, _key: str) -> None:
        was_playing = self.brain.playing
        if self.brain.on_episode(event):
            # from 1, as the sim's lines; INFO only for the robot that plays it (the others' lines would bury them)
            self.log.log(logging.INFO if was_playing or self.brain.playing else logging.DEBUG,
                         "episode %d %s: %s", event.episode + 1, event.event, self.brain.state)
            if was_playing and not self.brain.playing:
                self._stop_motors()
            self.publish_robot_status()

    def _on_clock_reset(self, run: str) -> None:
        """A new run (a restarted sim): time restarts, so every pose and wait stamped with the old time is stale."""
        self.brain.clock_reset()
        self.log.info("clock restarted (run %s): world view and timers cleared", run)

    def _on_tick(self, _tick: int, t: float) -> None:
        self.control(t)

    def _on_control(self) -> None:
        self.control(self.now())

    def control(self, now: float) -> None:
        """One pass of the loop: decide and execute if due, then let the adapter send what is due."""
        adapter = self.adapter
        assert adapter is not None
        try:
            choices = self.brain.control(now)
        except SkillError as exc:  # a custom skill naming a primitive the body lacks: report, keep running
            self.counters.add("skill_errors")
            self.brain.failed(now, exc)
            choices = []
        for choice in choices:
            self._execute(adapter, choice, now)
        try:
            adapter.poll(now)
        except AdapterError as exc:
            self.counters.add("adapter_errors")
            self.brain.errors += 1
            self.brain.last_error = f"{type(exc).__name__}: {exc}"

    def _execute(self, adapter: HardwareAdapter, name: str, now: float) -> None:
        prim = self.profile.primitive(name)
        try:
            receipt: CommandReceipt = adapter.execute(name)
        except AdapterError as exc:
            self.counters.add("adapter_errors")
            self.brain.failed(now, exc)
            if self.brain.errors == 1 or self.brain.errors % 50 == 0:
                self.log.warning("adapter error %d (%s): %s", self.brain.errors, name, exc)
            self._commands.put(CommandRecord(robot=self.config.robot, primitive=name, t_start=now,
                                             duration=prim.duration, skill=self.config.skill, delivered=False))
            return
        self.brain.executed(name, receipt.t_sent, receipt.t_end)
        self.counters.add("executed")
        self._commands.put(CommandRecord(robot=self.config.robot, primitive=name, t_start=receipt.t_sent,
                                         duration=prim.duration, skill=self.config.skill, delivered=True))

    def _stop_motors(self) -> None:
        adapter = self.adapter
        if adapter is None or not self.config.node_params.stop_on_pause or self.profile.drive != "differential":
            return
        try:
            if adapter.status().busy:
                adapter.stop()
        except AdapterError as exc:
            self.counters.add("adapter_errors")
            self.brain.errors += 1
            self.brain.last_error = f"{type(exc).__name__}: {exc}"

    def status(self) -> NodeStatus:
        """The heartbeat, with the live rejections of the world view and the wire's own drops counted in."""
        view = self.brain.view
        seen_view, seen = self._view_ignored
        if id(view) != seen_view:
            seen = {}
        for why, count in view.ignored.items():  # routine filtering, not bad input: "filtered", not "rejected"
            if count > seen.get(why, 0):
                self.counters.add(f"filtered/worldview/{why}", count - seen.get(why, 0))
        self._view_ignored = (id(view), dict(view.ignored))
        bus = getattr(self.adapter, "bus", None)
        for name in ("dropped", "overflows"):
            value = getattr(bus, name, None)
            if isinstance(value, int):
                self.counters.set(f"wire/{name}", value)
        return super().status()

    def publish_robot_status(self) -> None:
        healthy = True
        if self.adapter is not None:
            try:
                healthy = self.adapter.status().healthy
            except Exception:
                healthy = False
        self._status.put(self.brain.status(self.now(), self.config.adapter, healthy))


# ---------------------------------------------------------------- entry point


def main(config: RobotConfig | Mapping[str, Any], *, zenoh_settings: ZenohSettings | None = None) -> int:
    """Run one robot until SIGINT/SIGTERM. Returns the exit status (1: adapter cannot open now, 2: bad config or an
    adapter that cannot be used here, e.g. a missing CAN device: the launcher does not restart it)."""
    if not isinstance(config, RobotConfig):
        try:
            config = RobotConfig.from_dict(config)
        except ConfigError as exc:
            print(f"robot config: {exc}", file=sys.stderr)
            return 2
    try:
        with RobotNode(config, zenoh_settings=zenoh_settings) as node:
            node.install_signal_handlers()
            node.spin()
    except AdapterUnavailableError as exc:  # no such device or library here: restarting would not help
        log.error("robot %s: cannot open its %s adapter: %s", config.robot, config.adapter, exc)
        return 2
    except AdapterError as exc:
        log.error("robot %s: cannot open its %s adapter: %s", config.robot, config.adapter, exc)
        return 1
    return 0


def _cli(argv: list[str] | None = None) -> int:
    def log_level_arg(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--log-level", default=None, help="DEBUG, INFO (default), WARNING, ...")

    def run(config: RobotConfig, args: argparse.Namespace) -> int:
        configure_logging(config.node_name, args.log_level)
        return main(config)

    return run_node_cli("python -m protege.agents.robot_node", "Run one demonstrator robot (skill + hardware adapter).",
                        RobotConfig.load, run, argv, what="robot", extra_args=log_level_arg)


if __name__ == "__main__":
    sys.exit(_cli())

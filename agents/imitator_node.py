"""The imitator process: self-observation, then online recognition of every demonstrator.

A thin node (role "imitator") around :class:`~protege.agents.imitator_brain.ImitatorBrain`,
which decides everything (agents/imitator_brain.py); the node subscribes, feeds
it, publishes what it outputs, executes its primitives through the adapter and
writes files:

* mode ``self-observe``: on each episode ``start`` about this robot the brain
  picks one random primitive (balanced), the node executes it through its own
  hardware adapter, the brain records its own vision poses; after the ``end``
  event (or once every primitive has enough usable executions) the node has
  the brain train the recogniser, prints the held-out report, saves the model
  to ``imitator.model_path`` and exits 0.
* mode ``observe`` (default): loads the model; the brain runs one online
  segmenter per demonstrator on what vision reports of it, and the node
  publishes each recognised piece as a
  :class:`~protege.runtime.messages.Recognized` on ``imitator/<me>/recognized``.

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
from typing import Any, Mapping

from ..hardware.adapter import AdapterError, HardwareAdapter, known_backends, make_node_adapter
from ..hardware.profiles import PROFILES, profile as body_profile
from ..runtime.clock import ClockParams, LockstepParticipant, clock_params
from ..runtime.config import ConfigError, build_params, check_fields, params_to_dict, read_config_file
from ..runtime.geometry import DEFAULT_FIELD, FieldSpec
from ..runtime.keys import Keys, check_chunk
from ..runtime.messages import DetectionFrame, EpisodeEvent, Recognized, RobotPose
from ..runtime.node import Node, configure_logging, run_node_cli
from ..runtime.modelfile import ModelFileError
from ..runtime.zconfig import ZenohSettings
from .experiment.self_observe import observe_in_process
from .imitator_brain import ImitatorBrain, ImitatorParams
from .recognition.recognizer import PrimitiveRecognizer
from .recognition.training import format_report, train

log = logging.getLogger("protege.imitator")

#: Adapters whose far end is the simulator: self-observation in-process is faithful for them.
SIM_ADAPTERS = ("sim-ir", "sim-can")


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
    # last: the name `field` shadows dataclasses.field in the class body
    field: FieldSpec = DEFAULT_FIELD  # the team's [field] (the learning computes goals from it)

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
        field_spec = build_params(FieldSpec, data.get("field") or {}, "field")
        return cls(team=data["team"], robot=data["robot"], body=data["body"], node=str(data.get("node", "")),
                   adapter=adapter, adapter_options=dict(options), clock=clock, robots=dict(robots),
                   imitator=params, field=field_spec)

    @classmethod
    def load(cls, path: str | Path) -> "ImitatorConfig":
        return cls.from_dict(read_config_file(path))


class ImitatorNode(Node):
    """The imitator as a zenoh node around an :class:`ImitatorBrain`. Use as a context manager, then :meth:`spin`.

    The node subscribes, feeds the brain, publishes what it outputs, executes
    the primitives it asks for through the adapter, holds lockstep ticks until
    their camera frame is in (a matter of the clock, not of the brain) and, in
    self-observe mode, trains and saves the model when the brain says enough.
    """

    role = "imitator"

    def __init__(self, config: ImitatorConfig, *, zenoh_settings: ZenohSettings | None = None,
                 recognizer: PrimitiveRecognizer | None = None, adapter: HardwareAdapter | None = None,
                 session: Any = None) -> None:
        super().__init__(config.node_name, keys=Keys(config.team), zenoh_settings=zenoh_settings, session=session)
        self.config = config
        self.params = config.imitator
        self.profile = body_profile(config.body)
        self.mode = config.clock.mode
        self.adapter = adapter  # None: opened (and closed) by the node in self-observe mode
        self.exit_code = 0
        if self.params.mode == "observe" and recognizer is None:
            raise ModelFileError(None, "observe mode needs a recogniser")
        self.brain = ImitatorBrain(config.robot, self.profile, self.params, demonstrators=config.demonstrators,
                                   recognizer=recognizer, frame_period=config.clock.dt, field_spec=config.field,
                                   counters=self.counters)
        self._held: list[tuple[int, float, float]] = []  # lockstep ticks waiting for their frame
        self._last_frame_t = -math.inf

    @property
    def recognizer(self) -> PrimitiveRecognizer | None:
        return self.brain.recognizer

    # ------------------------------------------------------------ lifecycle
    def open(self) -> None:
        keys, p = self.keys, self.params
        self._publishers: dict[type, Any] = {}
        if p.mode == "observe":
            self._recognized = self.publisher(keys.recognized(self.config.robot), Recognized)
            self._publishers[Recognized] = self._recognized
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
                      ", ".join(sorted(self.brain.demonstrators)) or "none")

    # ------------------------------------------------------------ in: vision and episodes
    def _on_detections(self, frame: DetectionFrame, _key: str) -> None:
        self.brain.on_detections(frame)
        self._publish()
        self._frame_done(frame.t_capture)

    def _on_pose(self, pose: RobotPose, _key: str) -> None:
        self.brain.on_pose(pose)
        self._publish()
        if not self.params.camera or pose.camera == self.params.camera:
            self._frame_done(pose.t_capture)

    def _on_episode(self, event: EpisodeEvent, _key: str) -> None:
        self.brain.on_episode(event)
        self._publish()
        self._check_finished()

    # ------------------------------------------------------------ out: messages
    def _publish(self) -> None:
        for msg in self.brain.take_outputs():
            pub = self._publishers.get(type(msg))
            if pub is None:
                self.counters.add(f"unpublished/{type(msg).__name__}")
                continue
            pub.put(msg)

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
        """One control pass: poll the adapter, execute what the brain asks for, finish when it says so."""
        adapter = self.adapter
        if adapter is not None:
            try:
                adapter.poll(now)
            except AdapterError as exc:
                self.counters.add("adapter_errors")
                self.log.warning("adapter poll failed: %s", exc)
        for name in self.brain.control(now):
            if adapter is None:
                self.counters.add("adapter_errors")
                self.log.warning("no adapter to execute %s", name)
                continue
            try:
                receipt = adapter.execute(name)
            except AdapterError as exc:
                self.counters.add("adapter_errors")
                self.log.warning("could not execute %s: %s", name, exc)
                continue
            self.brain.executed(name, receipt.t_sent, receipt.t_end)
        self._publish()
        self._check_finished()

    # ------------------------------------------------------------ self-observation's end
    def _check_finished(self) -> None:
        why = self.brain.finished
        if not why or self.stopping:
            return
        self.log.info("self-observation over (%s): %s", why, self.brain.mode.result.summary())
        try:
            rec, result = self.brain.train()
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
        self.exit_code = 0
        self.stop()

    def finish(self) -> None:
        """End of the run: flush every demonstrator, publish the last pieces, say what was recognised."""
        if self.params.mode == "observe":
            self.brain.finish()
            self._publish()
            for line in self.brain.summary():
                self.log.info("%s", line)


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
                             sim={"field": params_to_dict(config.field)},  # on the team's field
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

"""The imitator process: self-observation, then online recognition of every demonstrator.

A thin node (role "imitator") around :class:`~protege.agents.imitator.brain.ImitatorBrain`,
which decides everything (agents/imitator/brain.py); the node subscribes, feeds
it, publishes what it outputs, executes its primitives through the adapter and
writes files:

* mode ``self-observe``: on each episode ``start`` about this robot the brain
  picks one random primitive (balanced), the node executes it through its own
  hardware adapter, the brain records its own vision poses; after the ``end``
  event (or once every primitive has enough usable executions) the node has
  the brain train the recogniser, prints the held-out report, saves the model
  to ``imitator.model_path`` and exits 0.
* mode ``observe`` (default): loads the model; the brain runs one online
  segmenter per demonstrator on what vision reports of it and learns from
  every demonstrator at once; the node publishes each recognised piece as a
  :class:`~protege.runtime.messages.Recognized` on ``imitator/<me>/recognized``,
  every :class:`~protege.runtime.messages.Prediction` on ``imitator/<me>/prediction``
  and every :class:`~protege.runtime.messages.LearningPreference` on
  ``imitator/<me>/lp``. In an episode about the imitator the brain plays: the
  node executes what it asks for through the imitator's own adapter (the only
  way its body moves). Mode ``play`` plays every episode about nobody in
  particular as well.
* both answer the queryable ``imitator/<me>/model`` with an
  :class:`~protege.runtime.messages.ImitatorModel` (``protege model`` prints it),
  and save what was learned (agents/imitator/store.py) to ``imitator.state_path``
  at every episode end and on shutdown; :func:`main` resumes from that file.

What it subscribes to, and nothing else: ``vision/*/detections`` (or
``robot/*/pose``), ``episode`` and, under a sim clock, ``clock``. Never
``truth/**``, never a key a demonstrator publishes (its IR/CAN wire, its
status, its command log): everything it knows of a demonstrator is what the
camera saw (tests/test_imitator.py proves it).

Run by the launcher: ``python -m protege.agents.imitator.node --config imitator.json``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import zenoh

from ...hardware.adapter import AdapterError, HardwareAdapter, make_node_adapter
from ...hardware.profiles import profile as body_profile
from ...runtime.clock import LockstepParticipant
from ...runtime.config import ConfigError, build_params, check_fields, read_config_file
from ...runtime.keys import Keys
from ...runtime.messages import (
    Decision, DetectionFrame, EpisodeEvent, GapBridges, ImitatorModel, LearningPreference, ModelAccuracy,
    ModelItem, ModelTable, Prediction, Recognized, RobotPose,
)
from ...runtime.node import STATE_DIR_ENV, Node, configure_logging, run_node_cli
from ...runtime.modelfile import ModelFileError
from ...runtime.zconfig import ZenohSettings
from .brain import END_EVENTS, ImitatorBrain, ImitatorParams
from .learning import LearningPart, effects_from
from .store import StateInfo, learning_part, save_learning
from ..nodeconfig import RobotNodeConfig, robot_fields
from ..recognition.recognizer import PrimitiveRecognizer
from ..recognition.training import format_report

log = logging.getLogger("protege.imitator")

#: Modes that recognise and learn from the demonstrators (and play the episodes about the imitator).
LEARNING_MODES = ("observe", "play")


_IGNORED = ("hat", "role", "skill", "skill_params", "start", "restart", "seed")


@dataclass(frozen=True)
class ImitatorConfig(RobotNodeConfig):
    """What the launcher writes for the imitator (JSON)."""

    robots: dict[str, Any] = field(default_factory=dict)  # the team roster: robot id -> {"hat": id}, nothing more
    imitator: ImitatorParams = ImitatorParams()

    @property
    def state_file(self) -> str:
        """Where the learning is saved and resumed from ("" = nowhere).

        ``state_path = "auto"`` puts it in the launcher's per-run state folder ($PROTEGE_STATE_DIR), so a
        node the launcher restarts resumes while a new launch starts fresh; a path resumes across launches.
        """
        path = self.imitator.state_path
        if path != "auto":
            return path
        folder = os.environ.get(STATE_DIR_ENV, "")
        return str(Path(folder) / f"imitator-{self.robot}.npz") if folder else ""

    @property
    def decisions_file(self) -> str:
        """Where a launched imitator appends every decision it plays (JSON lines, the `decision` message's
        fields): the run folder's state/decisions-<robot>.jsonl ("" without a launcher's state folder)."""
        folder = os.environ.get(STATE_DIR_ENV, "")
        return str(Path(folder) / f"decisions-{self.robot}.jsonl") if folder else ""

    @property
    def demonstrators(self) -> tuple[str, ...]:
        if self.imitator.demonstrators:
            return self.imitator.demonstrators
        return tuple(r for r in self.robots if r != self.robot)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "ImitatorConfig":
        check_fields(data, cls, ignored=_IGNORED, required=("team", "robot", "body"), what="imitator")
        robot = robot_fields(data)
        params = build_params(ImitatorParams, data.get("imitator") or {}, "imitator")
        robots = data.get("robots") or {}
        if not isinstance(robots, Mapping):
            raise ConfigError("robots", "expected a map of robot id -> entry")
        for rid in params.demonstrators:
            if robots and rid not in robots:
                raise ConfigError("imitator.demonstrators", f"{rid!r} is not a robot of the team", ", ".join(robots))
        return cls(**robot, robots=dict(robots), imitator=params)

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
                 session: Any = None, learning: LearningPart | None = None, resumed_from: str = "") -> None:
        super().__init__(config.node_name, keys=Keys(config.team), zenoh_settings=zenoh_settings, session=session)
        self.config = config
        self.params = config.imitator
        self.profile = body_profile(config.body)
        self.mode = config.clock.mode
        self.adapter = adapter  # None: opened (and closed) by the node
        self.exit_code = 0
        if self.params.mode in LEARNING_MODES and recognizer is None:
            raise ModelFileError(None, f"{self.params.mode} mode needs a recogniser")
        self.brain = ImitatorBrain(config.robot, self.profile, self.params, demonstrators=config.demonstrators,
                                   recognizer=recognizer, frame_period=config.clock.dt, field_spec=config.field,
                                   counters=self.counters, learning=learning)
        self.resumed_from = resumed_from  # the state file the learning started from ("" = from scratch)
        self.saves = 0  # state files written
        self._queryable: Any = None
        self._held: list[tuple[int, float, float]] = []  # lockstep ticks waiting for their frame
        self._decisions: Any = None  # the open decisions file (JSON lines), once the first decision came
        self._last_frame_t = -math.inf

    @property
    def recognizer(self) -> PrimitiveRecognizer | None:
        return self.brain.recognizer

    # ------------------------------------------------------------ lifecycle
    def open(self) -> None:
        keys, p = self.keys, self.params
        self._publishers: dict[type, Any] = {}
        me = self.config.robot
        if p.mode in LEARNING_MODES:
            self._recognized = self.publisher(keys.recognized(me), Recognized)
            self._publishers[Recognized] = self._recognized
            self._publishers[Prediction] = self.publisher(keys.prediction(me), Prediction)
            self._publishers[LearningPreference] = self.publisher(keys.lp(me), LearningPreference)
            self._publishers[Decision] = self.publisher(keys.decision(me), Decision)
            # answered on the node's thread (spin_once), never on zenoh's: the brain is not thread-safe
            self._queryable = self.session.declare_queryable(keys.model(me))
            self.close_on_exit(self._queryable.undeclare, "the model queryable")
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
            self.participant.on_reset(self._on_clock_reset)
        else:
            self.every(p.control_period, lambda: self.control(self.now()))
        if self.adapter is None:  # every mode acts through the imitator's own adapter, and only through it
            cfg = self.config
            self.adapter = make_node_adapter(cfg.adapter, cfg.robot, self.profile, cfg.adapter_options,
                                             clock=self.now, session=self.session, team=cfg.team)
            self.close_on_exit(self.adapter.close, "the adapter")
        self.log.info("imitator %s (%s, %s mode, adapter %s, clock %s) ready; demonstrators: %s",
                      self.config.robot, self.profile.kind, p.mode, self.config.adapter, self.mode,
                      ", ".join(sorted(self.brain.demonstrators)) or "none")
        self.resume_episode()

    def resume_episode(self) -> bool:
        """A (re)started imitator asks the sim for the running episode and joins it (plays it if it is its own)."""
        try:
            events = self.query(self.keys.episode(), EpisodeEvent, self.params.resume_timeout)
        except Exception as exc:  # zenoh.ZError: nobody to ask is not a reason not to start
            self.log.warning("could not ask for the running episode: %s", exc)
            return False
        for event in events:
            self._on_episode(event, self.keys.episode())
        if events:
            self.counters.add("episodes_resumed")
            self.log.info("joined the running episode %d (last event %s)", events[-1].episode + 1,  # from 1, as the sim
                          events[-1].event)
        return bool(events)

    def _on_clock_reset(self, run: str) -> None:
        """A new run (a restarted sim): time restarts, so every pose and stream stamped with the old time is stale."""
        self.brain.clock_reset()
        self._held.clear()
        self._last_frame_t = -math.inf
        self.log.info("clock restarted (run %s): streams, views and the running episode forgotten", run)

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
        if event.event in END_EVENTS:
            self.save_state(f"episode {event.episode} {event.event}")
        self._check_finished()

    # ------------------------------------------------------------ out: messages
    def _publish(self) -> None:
        for msg in self.brain.take_outputs():
            pub = self._publishers.get(type(msg))
            if pub is None:
                self.counters.add(f"unpublished/{type(msg).__name__}")
                continue
            pub.put(msg)
            if isinstance(msg, Decision):
                self._record_decision(msg)

    def _record_decision(self, decision: Decision) -> None:
        """Append the decision to the run folder's decisions file; a failure is counted, never fatal."""
        path = self.config.decisions_file
        if not path:
            return
        try:
            if self._decisions is None:
                self._decisions = open(path, "a", buffering=1)
            self._decisions.write(json.dumps(decision.to_dict()) + "\n")
        except OSError as exc:
            self.counters.add("decisions/write_errors")
            if self.counters.get("decisions/write_errors") == 1:
                self.log.warning("cannot record decisions in %s: %s", path, exc)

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
        if self._queryable is not None:
            n += self._answer_queries()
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
            self.counters.add("adapter/executed")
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
        """End of the run: flush every demonstrator, publish the last pieces, save, say what was recognised."""
        if self._decisions is not None:
            self._decisions.close()
            self._decisions = None
        if self.params.mode in LEARNING_MODES:
            self.brain.finish()
            self._publish()
            self.save_state("shutdown")
            for line in self.brain.summary():
                self.log.info("%s", line)

    # ------------------------------------------------------------ learned state and the model query
    def save_state(self, why: str) -> bool:
        """Write what was learned to ``state_path`` (atomically); a failure is logged and counted, not fatal."""
        learning, p, path = self.brain.learning, self.params, self.config.state_file
        if learning is None or not p.learn or not path:
            return False
        try:
            save_learning(path, learning, robot=self.config.robot, body=self.config.body,
                          t=self.brain.now if math.isfinite(self.brain.now) else 0.0)
        except (OSError, ValueError) as exc:
            self.counters.add("state/save_errors")
            self.log.error("could not save the learned state to %s (%s): %s", path, why, exc)
            return False
        self.saves += 1
        self.counters.add("state/saves")
        self.log.debug("learned state saved to %s (%s)", path, why)
        return True

    def model(self) -> ImitatorModel:
        """The repertoire as the ``imitator/<me>/model`` queryable serves it."""
        return model_message(self.brain, state_path=self.config.state_file if self.params.learn else "",
                             saves=self.saves, resumed_from=self.resumed_from)

    def _answer_queries(self) -> int:
        answered = 0
        key = self.keys.model(self.config.robot)
        encoding = zenoh.Encoding(ImitatorModel.zenoh_encoding())
        while (query := self._queryable.try_recv()) is not None:
            try:
                query.reply(key, self.model().encode(), encoding=encoding)
                self.counters.add("model/queries")
            except Exception as exc:  # a query whose asker left, or a reply the network refused
                self.counters.add("model/query_errors")
                self.log.warning("could not answer a model query: %s", exc)
            finally:
                query.drop()
            answered += 1
        return answered


def model_message(brain: ImitatorBrain, *, state_path: str = "", saves: int = 0,
                  resumed_from: str = "") -> ImitatorModel:
    """The brain's repertoire and learning state, from the learner's summary (plus each behaviour's sequence)."""
    t = brain.now if math.isfinite(brain.now) else 0.0
    learning = brain.learning
    episodes = brain.counters.get("episodes_played")
    if learning is None:
        primitives = list(effects_from(brain.recognizer)) if brain.recognizer is not None else []
        return ImitatorModel(t=t, imitator=brain.robot, mode=brain.params.mode, repertoire=brain.params.repertoire,
                             learning=False, primitives=primitives, episodes_played=episodes,
                             state_path=state_path, saves=saves, resumed_from=resumed_from)
    learner = learning.learner
    summary = learner.summary()
    live = learner.models()
    tables = []
    for name in ["main", *sorted(k for k in summary["models"] if k != "main")]:
        entry = summary["models"][name]
        model = live[name]
        items = [ModelItem(name=b["name"], primitives=list(model.behaviours[b["name"]].primitives(1)),
                           repeat=bool(b["repeat"]), permanency=float(b["permanency"]), permanent=bool(b["permanent"]),
                           candidate=bool(b["candidate"]), source=str(b["source"]), uses=int(b["uses"]),
                           usefulness=float(b["usefulness"]), ks={str(k): int(v) for k, v in b.get("ks", {}).items()})
                 for b in entry["behaviours"]]
        tables.append(ModelTable(name=name, matrix_size=int(entry["matrix_size"]), items=items))
    accuracy = [ModelAccuracy(demonstrator=d, right=int(a["right"]), total=int(a["total"]),
                              main_right=int(a["main_right"]), main_total=int(a["main_total"]))
                for d, a in sorted(summary["accuracy"].items())]
    g = summary["gaps"]
    return ImitatorModel(
        t=t, imitator=brain.robot, mode=brain.params.mode, repertoire=brain.params.repertoire, learning=True,
        primitives=list(learning.effects), lp={d: float(v) for d, v in sorted(summary["lp"].items())},
        models=tables, accuracy=accuracy, counts={k: int(v) for k, v in summary["counts"].items()},
        gaps=GapBridges(int(g["seen"]), int(g["bridged"]), int(g["unbridged"]),
                        {str(k): int(v) for k, v in g["by"].items()}),
        experiences=len(learning.memory), episodes_played=episodes, state_path=state_path, saves=saves,
        resumed_from=resumed_from)


def load_model(config: ImitatorConfig) -> PrimitiveRecognizer:
    """The recogniser of observe mode, from ``model_path``; a missing or unusable file is a ModelFileError that
    says how to make one (the node never learns it: `protege launch` does, before the team, for a simulated
    imitator; `protege learn-self` otherwise)."""
    path = Path(config.imitator.model_path)
    try:
        return PrimitiveRecognizer.load(path)
    except ModelFileError as exc:
        raise ModelFileError(path, f"{exc.reason}. Train one first: `protege learn-self --out {path}` (or "
                             "--in-process for a simulated robot); `protege launch` learns it before the team "
                             "starts when the imitator's adapter is simulated") from None


def resume_learning(config: ImitatorConfig,
                    recognizer: PrimitiveRecognizer) -> tuple[LearningPart | None, StateInfo | None]:
    """The learning saved at ``state_path``, if that file exists (None: the brain starts from scratch).

    A file that exists but cannot be used (corrupt, foreign, another body or self-model) is a
    :class:`ModelFileError` naming it: never a silent restart that would overwrite what was learned.
    """
    p = config.imitator
    if not config.state_file:
        return None, None
    path = Path(config.state_file)
    if not path.exists():
        if not p.learn:
            log.warning("no learned state at %s: playing with primitives only", path)
        else:
            log.info("no learned state at %s yet: learning from scratch", path)
        return None, None
    try:
        return learning_part(path, effects_from(recognizer), config.demonstrators, p.learning, p.acting,
                             config.field, body=config.body)
    except ModelFileError as exc:
        raise ModelFileError(path, f"{exc.reason}. The imitator will not start over silently: fix or move the "
                                   "file, or point imitator.state_path elsewhere") from None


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
    learning, resumed_from = None, ""
    if config.imitator.mode in LEARNING_MODES:
        try:
            recognizer = load_model(config)
            learning, info = resume_learning(config, recognizer)
        except ModelFileError as exc:
            log.error("%s", exc)
            return 2
        if info is not None:
            resumed_from = str(info.path)
            log.info("resumed the learning from %s (saved at t=%.1f s): %d behaviours, %d experiences, LP %s",
                     info.path, info.t, info.behaviours, info.experiences,
                     {d: round(v, 3) for d, v in sorted(info.lp.items())})
    try:
        with ImitatorNode(config, recognizer=recognizer, learning=learning, resumed_from=resumed_from) as node:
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
    return run_node_cli("python -m protege.agents.imitator.node",
                        "Run the imitator (self-observation or online recognition).",
                        ImitatorConfig.load, lambda config, _args: main(config), argv, what="imitator")


if __name__ == "__main__":
    sys.exit(_cli())

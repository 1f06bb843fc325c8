"""The parts of the protocol, each a pure job: what it needs goes in, what it made comes back.

A seed is its **demonstrations** (the imitator watching every demonstrator, learning online) and then one
**evaluation** per agent on the seed's evaluation starts. Evaluations depend only on the demonstrations, so
they can run at once, in this machine's processes or on a Ray cluster (experiment/sweep.py). A
:class:`PartJob` carries everything a part needs as plain values (the team file's table, the settings, the
self-model's and the learned state's bytes, the demonstrations' payload) and :func:`run_part` returns a plain
payload; nothing is read from or written to a shared folder but the part's own scratch folder.

How each agent is played (one table, one mode: every row the same way, the oracle's marked truth):

* in-process (the runner: the same sim, renderer, vision pipeline and brains in one process) or
* launched (the real team over zenoh, each evaluation its own launch on its own free port): the imitator and
  every demonstrator in one rotation; a policy baseline as the imitator node with the baseline's state and
  settings; a cloner as the skill of the imitator's robot, its training in a file (a practising agent's
  practice runs in-process under vision first: the node evaluates from the state it leaves);
* the oracle always in-process on truth (the upper bound; marked).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..agents.acting.policy import ActingParams
from ..agents.demonstrators.skills import make_skill
from ..agents.imitator.brain import ImitatorBrain
from ..agents.imitator.learning import LearningPart, effects_from
from ..agents.imitator.store import learning_part, save_learning
from ..agents.recognition.recognizer import PrimitiveRecognizer
from ..agents.robot_node import RobotBrain
from ..agents.worldview import WorldView
from ..console.team import Team, parse_team
from ..hardware.profiles import profile as body_profile
from ..runtime.brain import Brain
from ..runtime.geometry import Pose2D
from ..runtime.messages import (
    CommandRecord, Decision, DetectionFrame, EpisodeEvent, EpisodeTruth, LearningPreference, Recognized, Truth,
    decode_any,
)
from ..sim.config import SimConfig
from ..sim.runner import EpisodeResult, EpisodeRunner, LoggedCommand, RunnerParams
from ..sim.world import PlacementError
from .baselines import SKILL_TARGETS, Training, make_baseline, write_training
from .checkpoints import Demonstrations, Watched
from .learners import pooled_params, replay_learning
from .metrics import OUTCOMES, EpisodeRecord, Start, TrajectoryPoint, failure_cause
from .params import ExperimentError, ExperimentParams, in_process_mode
from .plan import Plan, evaluation_starts, plan_team

@dataclass(frozen=True)
class PolicyAgent:
    """An agent played as the imitator's own brain (or node) with other settings: what it learned from,
    whether it practises before its evaluation, and how its acting differs (ActingParams fields)."""

    learned: str  # "demonstrations" (the seed's learner), "pooled" (replayed, LPs fixed) or "nothing"
    practises: bool
    acting: tuple[tuple[str, Any], ...] = ()
    repertoire: str = "learned"


#: The imitator and its ablations and policy baselines (the rest of the table are skills).
POLICY_AGENTS: dict[str, PolicyAgent] = {
    "imitator": PolicyAgent("demonstrations", True),
    "no_behaviours": PolicyAgent("demonstrations", True, (("behaviours", False),)),
    "no_conditioning": PolicyAgent("demonstrations", True, (("conditioned", False),)),
    "no_practice": PolicyAgent("demonstrations", False),
    "pooled": PolicyAgent("pooled", True),
    "primitives_only": PolicyAgent("nothing", True, (), "primitives_only"),
    "awknn": PolicyAgent("demonstrations", False, (("policy", "awknn"),)),
}
#: The part that plays the imitator and every demonstrator in one launched rotation.
LAUNCHED_TEAM = "team"
#: Seconds a launched part waits, once the sim has exited, for episode events still on their way to it.
LAST_EVENTS_TIMEOUT = 5.0


@dataclass(frozen=True)
class PartJob:
    """One part of one seed, as plain values (picklable: it may run in another process or machine)."""

    team: dict[str, Any]  # the team file's table (after --set overrides)
    source: str  # where it came from (for messages)
    params: ExperimentParams
    seed: int
    part: str  # "demonstrations", an agent's name, or LAUNCHED_TEAM
    model: bytes  # the imitator's self-model file
    demonstrations: dict[str, Any] | None = None  # the seed's demonstrations payload (evaluations)
    state: bytes = b""  # the imitator's learned state after the demonstrations (evaluations)
    folder: str = ""  # scratch folder for this part's files and launch logs ("" = a temporary one)


@dataclass
class PartOutput:
    """What a part made: a JSON-able payload (and, for the demonstrations, the learned state's bytes)."""

    payload: dict[str, Any]
    state: bytes = b""
    played: list[dict[str, Any]] = field(default_factory=list)  # every episode: phase, agent, outcome, seconds


class Say:
    """Progress lines of one part (printed as they come: a part may run in another process)."""

    def __init__(self, label: str, out: Callable[[str], None] | None = print) -> None:
        self.label = label
        self.out = out
        self.played: list[dict[str, Any]] = []
        self.phase = ""
        self.total = self.done = self.goals = 0

    def begin(self, phase: str, episodes: int) -> None:
        self.phase, self.total, self.done, self.goals = phase, episodes, 0, 0
        self.line(f"{phase}: {episodes} episodes")

    def episode(self, who: str, outcome: str, seconds: float) -> None:
        self.done += 1
        self.goals += outcome == "goal"
        self.played.append({"phase": self.phase, "agent": who, "outcome": outcome, "seconds": round(seconds, 3)})
        self.line(f"{self.phase} | episode {self.done}/{self.total} ({who}: {outcome.replace('_', ' ')} after "
                  f"{seconds:.1f} s) | goals so far {self.goals}/{self.done}")

    def line(self, text: str) -> None:
        if self.out is not None:
            self.out(f"[experiment] {text}")


def run_part(job: PartJob, out: Callable[[str], None] | None = print, progress: Any = None) -> PartOutput:
    """Run one part (see the module docstring) and return what it made.

    `progress` (the driver's, when the part runs in its process) hears every episode; else the part prints
    its own lines and hands its episodes back in :attr:`PartOutput.played`.
    """
    params = job.params
    team = parse_team(copy.deepcopy(job.team), Path(job.source) if job.source else None)
    plan = plan_team(team, params)
    with tempfile.TemporaryDirectory(prefix="protege-part-") as tmp:
        scratch = Path(job.folder or tmp)
        scratch.mkdir(parents=True, exist_ok=True)
        model = scratch / "self-model.npz"
        model.write_bytes(job.model)
        rec = PrimitiveRecognizer.load(model)
        say = progress if progress is not None else Say(f"seed {job.seed}: {job.part}", out)
        if job.part == "demonstrations":
            result = (_demonstrations_in_process(plan, params, job.seed, rec, say) if params.in_process
                      else _demonstrations_launched(plan, params, job.seed, model, scratch, say))
        else:
            assert job.demonstrations is not None, "an evaluation needs the seed's demonstrations"
            demo = Demonstrations.from_dict(job.demonstrations, job.state)
            state = scratch / "imitator-state.npz"
            state.write_bytes(job.state)
            ctx = _Context(plan, params, job.seed, rec, model, state, demo, scratch, say)
            result = _evaluate(ctx, job.part)
        result.played = say.played if progress is None else []
        return result


# ====================================================================== shared


@dataclass
class _Context:
    plan: Plan
    params: ExperimentParams
    seed: int
    rec: PrimitiveRecognizer
    model: Path
    state: Path
    demo: Demonstrations
    folder: Path
    say: Any  # a Say, or the driver's Progress (begin, episode, line)

    def learning(self) -> LearningPart:
        """A fresh copy of what the imitator learned in this seed's demonstrations."""
        ip = self.plan.imitator_params
        part, _ = learning_part(self.state, effects_from(self.rec), self.plan.demonstrators, ip.learning, ip.acting,
                                self.plan.field, body=self.plan.body)
        return part

    def training(self) -> Training:
        return training_from(self.demo.watched, self.plan, self.params)

    def best(self) -> str:
        return best_demonstrator(self.demo.watched, self.plan.demonstrators)


def training_from(watched: Sequence[Watched], plan: Plan, params: ExperimentParams) -> Training:
    """What the cloners learn from: every demonstrator's recognised pieces with what vision showed."""
    tr = Training()
    for w in watched:
        for d, pieces in w.pieces.items():
            poses = w.poses.get(d)
            if poses is None or not len(poses) or not len(w.ball):
                continue
            tr.add(d, pieces, poses, w.ball, seed=w.seed, spec=plan.field, params=params.baseline)
    return tr


def best_demonstrator(watched: Sequence[Watched], demonstrators: Sequence[str]) -> str:
    """The demonstrator with the best success in the demonstrations (the one bc_best and mimic_best learn
    from); ties go to fewer own goals, then the shorter median time to goal."""
    import statistics

    def key(d: str) -> tuple[float, float, float, str]:
        mine = [w for w in watched if w.robot == d]
        goals = [w.time for w in mine if w.outcome == "goal"]
        n = max(1, len(mine))
        own = sum(w.outcome == "own_goal" for w in mine) / n
        return (-len(goals) / n, own, statistics.median(goals) if goals else math.inf, d)

    return min(demonstrators, key=key)


def _record(agent: str, body: str, robot: str, ep: EpisodeResult, mode: str, limit: float,
            plan: Plan, params: ExperimentParams, frame_period: float) -> EpisodeRecord | None:
    """An evaluation episode of the runner as the report's record (None for a run cut short)."""
    if ep.outcome not in OUTCOMES:
        return None
    pose = ep.start.robots[robot]
    traj = ep.trajectory.get(robot, np.zeros((0, 4)))
    n = min(len(traj), len(ep.ball))
    t0 = float(traj[0, 0]) if n else 0.0
    points = tuple(TrajectoryPoint(float(traj[i, 0]) - t0, float(traj[i, 1]), float(traj[i, 2]), float(traj[i, 3]),
                                   float(ep.ball[i, 1]), float(ep.ball[i, 2])) for i in range(n))
    record = EpisodeRecord(agent, int(ep.seed), Start((pose.x, pose.y, pose.theta), tuple(ep.start.ball)),
                           ep.outcome, float(ep.episode_t), points, body=body, mode=mode, limit=limit)
    seen = None if "truth" in mode else [float(t) - t0 for t in ep.ball_seen[:, 0]]  # on truth nothing is unseen
    cause = failure_cause(record, plan.field.half_length, plan.field.half_width, seen, frame_period, params.causes)
    return dataclasses.replace(record, cause=cause)


def _decisions(messages: Sequence[Any]) -> list[dict[str, Any]]:
    return [m.to_dict() for m in messages if isinstance(m, Decision)]


# ====================================================================== in-process


def _runner_params(params: ExperimentParams, *, vision: bool, seed: int) -> RunnerParams:
    return dataclasses.replace(params.runner, vision=vision, seed=seed, trajectory_every=params.trajectory_every)


def _demonstrator_brain(plan: Plan, robot: str, seed: int) -> RobotBrain:
    entry = plan.team.robots[robot]
    return RobotBrain(robot, body_profile(entry.body), make_skill(entry.skill, entry.skill_params), seed=seed,
                      view=WorldView(field_spec=plan.field))


def _imitator_brain(plan: Plan, rec: PrimitiveRecognizer, cfg: SimConfig, *, learning: LearningPart | None,
                    learn: bool = True, **settings: Any) -> ImitatorBrain:
    ip = dataclasses.replace(plan.imitator_params, mode="observe", learn=learn, demonstrators=plan.demonstrators,
                             **settings)
    return ImitatorBrain(plan.imitator, body_profile(plan.body), ip, demonstrators=plan.demonstrators if learn else (),
                         recognizer=rec, frame_period=cfg.clock.dt, field_spec=cfg.sim.field, learning=learning)


def _demonstrations_in_process(plan: Plan, params: ExperimentParams, seed: int, rec: PrimitiveRecognizer,
                               say: Say) -> PartOutput:
    t0 = time.monotonic()
    demos = plan.demonstrators
    if plan.together:
        cfg = plan.sim_config(count=params.demo_episodes, seed=params.demo_seed(seed),
                              bench=(plan.imitator,))
    else:
        cfg = plan.sim_config(rotation=demos, count=params.demo_episodes * len(demos), seed=params.demo_seed(seed))
    brain = _imitator_brain(plan, rec, cfg, learning=None)
    agents: dict[str, Brain] = {d: _demonstrator_brain(plan, d, seed) for d in demos}
    agents[plan.imitator] = brain
    watched: list[Watched] = []
    say.begin(f"seed {seed}: demonstrations ({'all at once' if plan.together else 'one at a time'}, "
              f"{params.mode})", cfg.episodes.count)

    def done(ep: EpisodeResult) -> None:
        playing = [ep.robot] if ep.robot else list(demos)
        pieces: dict[str, list[Recognized]] = {d: [] for d in playing}
        for m in ep.outputs.get(plan.imitator, []):
            if isinstance(m, Recognized) and m.demonstrator in pieces:
                pieces[m.demonstrator].append(m)
        watched.append(Watched(ep.robot, ep.seed, ep.outcome, ep.episode_t, pieces,
                               {d: ep.seen.get(d, np.zeros((0, 4))) for d in playing},
                               ep.ball_seen, {d: list(ep.commands.get(d, [])) for d in playing}))
        say.episode(ep.robot or "everyone", ep.outcome, ep.episode_t)

    EpisodeRunner(cfg, agents, _runner_params(params, vision=not params.truth, seed=seed)).run(done)
    assert brain.learning is not None
    with tempfile.TemporaryDirectory(prefix="protege-state-") as tmp:
        path = Path(tmp) / "state.npz"
        save_learning(path, brain.learning, robot=plan.imitator, body=plan.body,
                      t=brain.now if math.isfinite(brain.now) else 0.0)
        state = path.read_bytes()
    demo = Demonstrations(watched, list(brain.learning.lp_history), state, time.monotonic() - t0)
    return PartOutput(demo.to_dict(), state)


def _pin_starts(runner: EpisodeRunner, robot: str, starts: Mapping[int, Start], counts: dict[str, int]) -> None:
    """Place `robot` (and the ball) exactly at the given start of each seed: every agent plays the same starts.

    A wider body is moved just inside the field; a start that still cannot be placed keeps the seed's own draw
    (counted as drawn)."""
    place = runner.referee.place
    world = runner.harness.world
    radius = world.bodies[robot].radius
    f = world.field

    def pinned(seed: int, scenario: Any) -> Any:
        s = starts.get(seed)
        if s is None:
            counts["drawn"] += 1
            return place(seed, scenario)
        m = radius + 0.005
        x = min(max(s.robot[0], -f.half_length + m), f.half_length - m)
        y = min(max(s.robot[1], -f.half_width + m), f.half_width - m)
        fixed = dataclasses.replace(scenario, robot_starts={**scenario.robot_starts,
                                                            robot: Pose2D(x, y, s.robot[2])}, ball_start=s.ball)
        try:
            placement = place(seed, fixed)
        except PlacementError:
            counts["drawn"] += 1
            return place(seed, scenario)
        counts["pinned"] += 1
        return placement

    runner.referee.place = pinned


def _play_in_process(ctx: _Context, agent: str, robot: str, brain: Brain, *, truth: bool, mark: str = "") -> PartOutput:
    """E evaluation episodes of one agent (a brain on `robot`) from the seed's starts (`mark`: added to the
    mode its rows say, e.g. the oracle's)."""
    plan, params, seed = ctx.plan, ctx.params, ctx.seed
    t0 = time.monotonic()
    mode = in_process_mode(truth, params.runner.frame_delay) + mark
    starts = dict(evaluation_starts(plan, params, seed))
    cfg = plan.sim_config(robot=robot, count=params.eval_episodes, seed=params.eval_seed(seed))
    runner = EpisodeRunner(cfg, {robot: brain}, _runner_params(params, vision=not truth, seed=seed))
    counts = {"pinned": 0, "drawn": 0}
    _pin_starts(runner, robot, starts, counts)
    records: list[EpisodeRecord] = []
    decisions: dict[str, list[dict[str, Any]]] = {}
    ctx.say.begin(f"seed {seed}: evaluation of {agent} ({mode})", params.eval_episodes)

    def done(ep: EpisodeResult) -> None:
        r = _record(agent, plan.bodies[robot], robot, ep, mode, cfg.episodes.time_limit, plan, params, cfg.clock.dt)
        if r is not None:
            records.append(r)
            made = _decisions(ep.outputs.get(robot, []))
            if made:
                decisions[str(r.seed)] = made
        ctx.say.episode(agent, ep.outcome, ep.episode_t)

    runner.run(done)
    return PartOutput({"records": [r.to_dict(with_trajectory=True) for r in records], "mode": mode,
                       "decisions": decisions, **counts, "seconds": time.monotonic() - t0})


def _agent_acting(plan: Plan, agent: str) -> ActingParams:
    spec = POLICY_AGENTS[agent]
    return dataclasses.replace(plan.imitator_params.acting, **dict(spec.acting))


def _agent_learning(ctx: _Context, agent: str) -> LearningPart:
    """What a policy agent starts from: a fresh copy of the seed's learner, the pooled replay, or nothing."""
    spec = POLICY_AGENTS[agent]
    if spec.learned == "pooled":
        return pooled_learning(ctx)
    if spec.learned == "nothing":
        ip = ctx.plan.imitator_params
        return LearningPart(effects_from(ctx.rec), (), ip.learning, _agent_acting(ctx.plan, agent), ctx.plan.field)
    return ctx.learning()


def practised(ctx: _Context, agent: str) -> tuple[LearningPart, list[EpisodeRecord]]:
    """A policy agent's learner after its practice: P episodes of its own play (learning from it) from the
    seed's practice starts, which are tuning-role placements no demonstration or evaluation uses."""
    plan, params, spec = ctx.plan, ctx.params, POLICY_AGENTS[agent]
    learning = _agent_learning(ctx, agent)
    if not spec.practises or params.practice_episodes <= 0:
        return learning, []
    truth = params.truth
    mode = "in-process, truth" if truth else "in-process, vision"
    cfg = plan.sim_config(robot=plan.imitator, count=params.practice_episodes, seed=params.practice_seed(ctx.seed))
    brain = _imitator_brain(plan, ctx.rec, cfg, learning=learning, learn=True, acting=_agent_acting(plan, agent),
                            repertoire=spec.repertoire)
    records: list[EpisodeRecord] = []
    ctx.say.begin(f"seed {ctx.seed}: practice of {agent} ({mode})", params.practice_episodes)

    def done(ep: EpisodeResult) -> None:
        r = _record(agent, plan.body, plan.imitator, ep, mode, cfg.episodes.time_limit, plan, params, cfg.clock.dt)
        if r is not None:
            records.append(r)
        ctx.say.episode(f"{agent} (practice)", ep.outcome, ep.episode_t)

    EpisodeRunner(cfg, {plan.imitator: brain}, _runner_params(params, vision=not truth, seed=ctx.seed)).run(done)
    assert brain.learning is not None
    return brain.learning, records


def _policy_brain(ctx: _Context, agent: str, learning: LearningPart) -> ImitatorBrain:
    """The imitator's own brain as `agent` plays it, learning frozen."""
    cfg = ctx.plan.sim_config(robot=ctx.plan.imitator, count=1, seed=ctx.params.eval_seed(ctx.seed))
    return _imitator_brain(ctx.plan, ctx.rec, cfg, learning=learning, learn=False,
                           acting=_agent_acting(ctx.plan, agent), repertoire=POLICY_AGENTS[agent].repertoire)


def pooled_learning(ctx: _Context) -> LearningPart:
    """The pooled baseline's learner: from scratch on the seed's demonstration streams, LPs fixed, no comparison."""
    ip = ctx.plan.imitator_params
    return replay_learning(ctx.demo.watched, effects_from(ctx.rec), ctx.plan.demonstrators,
                           pooled_params(ip.learning), ip.acting, ctx.plan.field,
                           frame_period=ctx.plan.team.clock.dt)


def _evaluate(ctx: _Context, agent: str) -> PartOutput:
    plan, params = ctx.plan, ctx.params
    if agent == "oracle":  # the upper bound: the expert on the imitator's body, on truth, whatever the mode
        brain = RobotBrain(plan.imitator, body_profile(plan.body), make_skill("expert"), seed=ctx.seed,
                           view=WorldView(field_spec=plan.field))
        return _play_in_process(ctx, agent, plan.imitator, brain, truth=True, mark=" (the oracle)")
    if not params.in_process:
        return _evaluate_launched(ctx, agent)
    if agent in plan.demonstrators:
        return _play_in_process(ctx, agent, agent, _demonstrator_brain(plan, agent, ctx.seed), truth=params.truth)
    if agent in POLICY_AGENTS:
        learning, practice = practised(ctx, agent)
        out = _play_in_process(ctx, agent, plan.imitator, _policy_brain(ctx, agent, learning), truth=params.truth)
        out.payload["practice"] = [r.to_dict() for r in practice]
        return out
    skill = make_baseline(agent, ctx.training(), best=ctx.best(), params=params.baseline)
    brain = RobotBrain(plan.imitator, body_profile(plan.body), skill, seed=ctx.seed,
                       view=WorldView(field_spec=plan.field))
    return _play_in_process(ctx, agent, plan.imitator, brain, truth=params.truth)


# ====================================================================== launched


class Evaluator:
    """The experiment's ears on a launched team: episode events, truth and what the imitator published.

    Zenoh calls back on its own threads; they only queue the raw payloads, decoded later by :meth:`drain`
    on the caller's thread. It declares subscribers only: it never publishes, so no node hears it.
    """

    def __init__(self, team: str, imitator: str, endpoint: str) -> None:
        from ..runtime.keys import Keys
        from ..runtime.zconfig import client_settings, open_session

        keys = Keys(team)
        self._queue: deque[tuple[str, bytes]] = deque()
        self._lock = threading.Lock()
        self.session = open_session(client_settings(endpoint))
        exprs = [keys.episode(), keys.truth("world"), keys.truth("episode"), keys.all_commands(),
                 keys.all_detections(), keys.recognized(imitator), keys.lp(imitator), keys.decision(imitator)]
        self._subs = [self.session.declare_subscriber(k, self._on_sample) for k in exprs]
        self.events: list[EpisodeEvent] = []
        self.placements: dict[int, EpisodeTruth] = {}  # episode -> where the sim placed everything at its start
        self.truth: list[tuple[float, dict[str, tuple[float, float, float]], float, float]] = []
        self.commands: dict[str, list[LoggedCommand]] = {}
        self.poses: dict[str, list[tuple[float, float, float, float]]] = {}
        self.ball: list[tuple[float, float, float]] = []
        self.pieces: list[Recognized] = []
        self.lp: list[tuple[float, dict[str, float]]] = []
        self.decisions: list[Decision] = []
        self.bad = 0

    def _on_sample(self, sample: Any) -> None:
        data = sample.payload.to_bytes()
        with self._lock:
            self._queue.append((str(sample.key_expr), data))

    def drain(self) -> list[EpisodeEvent]:
        """Decode what arrived; the episode events among it."""
        with self._lock:
            batch = list(self._queue)
            self._queue.clear()
        events = []
        for key, raw in batch:
            try:
                m = decode_any(raw)
            except Exception:
                self.bad += 1
                continue
            if isinstance(m, CommandRecord) and m.robot != key.rsplit("/", 1)[-1]:
                self.bad += 1  # a record on one robot's key about another: the robot is its key's, never its payload's
                continue
            if isinstance(m, EpisodeEvent):
                self.events.append(m)
                events.append(m)
            elif isinstance(m, EpisodeTruth):
                if m.event == "start":
                    self.placements[m.episode] = m
            elif isinstance(m, Truth):
                self.truth.append((m.t, {r.id: (r.x, r.y, r.theta) for r in m.robots}, m.ball_x, m.ball_y))
            elif isinstance(m, CommandRecord):
                self.commands.setdefault(m.robot, []).append(LoggedCommand(m.primitive, m.t_start, m.duration))
            elif isinstance(m, DetectionFrame):
                for r in m.robots:
                    self.poses.setdefault(r.id, []).append((m.t_capture, r.x, r.y, r.theta))
                best = max(m.balls, key=lambda b: b.confidence, default=None)
                if best is not None:
                    self.ball.append((m.t_capture, best.x, best.y))
            elif isinstance(m, Recognized):
                self.pieces.append(m)
            elif isinstance(m, LearningPreference):
                self.lp.append((m.t, dict(m.lp)))
            elif isinstance(m, Decision):
                self.decisions.append(m)
        return events

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self.session.close()

    def episodes(self) -> list[dict[str, Any]]:
        """Every finished episode: robot, seed, start (poses and ball), outcome, episode time, [t0, t1]."""
        out, cur = [], None
        for ev in self.events:
            if ev.event == "start":
                placed = self.placements.get(ev.episode)
                cur = {"episode": ev.episode, "robot": ev.robot, "seed": ev.seed, "t0": ev.t,
                       "robots": placed.robots if placed is not None else {},
                       "ball": placed.ball if placed is not None else [0.0, 0.0],
                       "limit": float(ev.detail.get("time_limit", 0.0))}
            elif ev.event in OUTCOMES and cur is not None and ev.episode == cur["episode"]:
                out.append({**cur, "outcome": ev.event, "time": float(ev.detail.get("episode_t", ev.t - cur["t0"])),
                            "t1": ev.t})
                cur = None
        return out

    @staticmethod
    def window(rows: Sequence[tuple], t0: float, t1: float) -> list[tuple]:
        return [r for r in rows if t0 - 1e-6 <= r[0] <= t1 + 1e-6]


def _launch_team(plan: Plan, *, rotation: Sequence[str], count: int, seed: int, imitator: Mapping[str, Any],
                 robot: Mapping[str, Any] | None = None, bench: Sequence[str] = ()) -> Team:
    """The generated team of one launched part: the team file with the part's episodes, the imitator's
    settings (`imitator`: its [imitator] table's changes) and, for a cloner, the imitator robot's entry
    changed (`robot`)."""
    data = copy.deepcopy(plan.team.raw)
    data.setdefault("zenoh", {})["port"] = 0  # any free port: never collides with a running team or a sibling part
    data["zenoh"]["router"] = "embedded"
    if plan.team.clock.mode != "lockstep":
        data.setdefault("clock", {})["mode"] = "lockstep"  # repeatable: every node steps with the sim
    data["episodes"] = {"count": count, "time_limit": plan.time_limit, "seed": seed}
    sim = data.setdefault("sim", {})
    sim["episode_robots"] = list(rotation)
    sim.pop("episode_robot", None)
    sim["publish_truth"] = True
    if bench:
        sim["bench"] = list(bench)
    table = data.setdefault("imitator", {})
    for key, value in imitator.items():  # sub-tables ([imitator.acting]) are merged, not replaced
        if isinstance(value, Mapping) and isinstance(table.get(key), Mapping):
            table[key] = {**table[key], **value}
        else:
            table[key] = value
    if robot is not None:
        data["robots"][plan.imitator].update(robot)
    nodes = data.setdefault("nodes", {})
    for name in ["sim", *plan.team.robots, *(f"vision-{c}" for c in plan.team.cameras)]:
        nodes.setdefault(name, {})["restart"] = "never"  # a restarted node would break the episode's lockstep
    return parse_team(data, plan.team.source)


def _imitator_settings(model: Path, state: Path | str, learn: bool, **acting: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"mode": "observe", "repertoire": "learned", "learn": learn, "state_path": str(state),
                           "model_path": str(model.resolve())}
    out.update(acting)
    return out


def _launch(team: Team, run_dir: Path, imitator: str, expected: int, sim_seconds: float, params: ExperimentParams,
            say: Say) -> Evaluator:
    """Run one generated team to its end, listening as the evaluator; what it heard."""
    from ..console.launcher import Launcher

    problems = team.check()
    if problems:
        raise ExperimentError("the generated team does not load: " + "; ".join(str(p) for p in problems))
    launcher = Launcher(team, run_dir, quiet=True)
    ev: Evaluator | None = None
    result = None

    def listen(endpoint: str) -> None:  # before the sim starts: its first episode's start is heard
        nonlocal ev
        ev = Evaluator(team.name, imitator, endpoint)

    try:
        launcher.start(before_nodes=listen)
        assert ev is not None
        deadline = time.monotonic() + params.launch_slack + params.launch_wall_factor * sim_seconds
        main_gone: float | None = None
        while result is None:
            for e in ev.drain():
                if e.event in OUTCOMES:
                    say.episode(e.robot or "everyone", e.event, float(e.detail.get("episode_t", 0.0)))
            if launcher.main_exited() and len(ev.episodes()) < expected:
                # the sim's last events may still be in the router, which poll() stops with the team
                main_gone = time.monotonic() if main_gone is None else main_gone
                if time.monotonic() - main_gone < LAST_EVENTS_TIMEOUT:
                    time.sleep(0.05)
                    continue
            result = launcher.poll()
            if result is None and time.monotonic() > deadline:
                launcher.request_stop(f"the experiment's wall-time bound for this part passed; logs: {run_dir}")
            time.sleep(0.05)
        time.sleep(0.2)  # the last publications of nodes that just stopped
        ev.drain()
    except BaseException:
        if result is None:
            launcher.stop("the experiment stopped")
        if ev is not None:
            ev.close()
        raise
    ev.close()
    finished = ev.episodes()
    if result.exit_code != 0 or len(finished) < expected:
        raise ExperimentError(f"the launched team ended with {result.reason!r} (exit {result.exit_code}) after "
                              f"{len(finished)}/{expected} episodes; logs in {run_dir / 'logs'}")
    return ev


def _launched_records(ev: Evaluator, plan: Plan, params: ExperimentParams, agent_of: Callable[[str], str],
                      mode: str) -> tuple[list[EpisodeRecord], dict[str, list[dict[str, Any]]]]:
    """Evaluation records from what the evaluator heard: outcomes from the sim's events, paths from truth, the
    decisions the imitator published during each episode."""
    out, decisions = [], {}
    for e in ev.episodes():
        robot = e["robot"]
        start = e["robots"].get(robot, [0.0, 0.0, 0.0])
        rows = ev.window(ev.truth, e["t0"], e["t1"])[::params.trajectory_every]
        traj = tuple(TrajectoryPoint(t - e["t0"], *poses[robot], bx, by) for t, poses, bx, by in rows
                     if robot in poses)
        record = EpisodeRecord(agent_of(robot), int(e["seed"]), Start(tuple(start), tuple(e["ball"])),
                               e["outcome"], e["time"], traj, body=plan.bodies.get(robot, ""), mode=mode,
                               limit=e["limit"] or plan.time_limit)
        seen = [t - e["t0"] for t, _, _ in ev.window(ev.ball, e["t0"], e["t1"])]
        cause = failure_cause(record, plan.field.half_length, plan.field.half_width, seen, plan.team.clock.dt,
                              params.causes)
        out.append(dataclasses.replace(record, cause=cause))
        mine = [d.to_dict() for d in ev.decisions if d.imitator == robot and e["t0"] - 1e-6 <= d.t <= e["t1"] + 1e-6]
        if mine:
            decisions[str(record.seed)] = mine
    return out, decisions


def _launched_watched(ev: Evaluator, plan: Plan) -> list[Watched]:
    out = []
    for e in ev.episodes():
        playing = [e["robot"]] if e["robot"] else list(plan.demonstrators)
        t0, t1 = e["t0"], e["t1"]
        pieces = {d: [p for p in ev.pieces if p.demonstrator == d and t0 - 1e-6 <= 0.5 * (p.start_t + p.end_t)
                      <= t1 + 1e-6] for d in playing}
        poses = {d: np.asarray(ev.window(ev.poses.get(d, []), t0, t1), dtype=float).reshape(-1, 4) for d in playing}
        ball = np.asarray(ev.window(ev.ball, t0, t1), dtype=float).reshape(-1, 3)
        commands = {d: [c for c in ev.commands.get(d, []) if t0 - 1e-6 <= c.t_start <= t1 + 1e-6] for d in playing}
        out.append(Watched(e["robot"], int(e["seed"]), e["outcome"], e["time"], pieces, poses, ball, commands))
    return out


def _demonstrations_launched(plan: Plan, params: ExperimentParams, seed: int, model: Path, folder: Path,
                             say: Say) -> PartOutput:
    t0 = time.monotonic()
    state = (folder / "imitator-state.npz").resolve()
    if state.exists():
        state.unlink()  # every seed learns from scratch
    settings = _imitator_settings(model, state, learn=True)
    if plan.together:
        n = params.demo_episodes
        team = _launch_team(plan, rotation=(), count=n, seed=params.demo_seed(seed), imitator=settings,
                            bench=(plan.imitator,))
    else:
        n = params.demo_episodes * len(plan.demonstrators)
        team = _launch_team(plan, rotation=plan.demonstrators, count=n, seed=params.demo_seed(seed),
                            imitator=settings)
    say.begin(f"seed {seed}: demonstrations, launched team ({'all at once' if plan.together else 'one at a time'})",
              n)
    ev = _launch(team, folder / "demonstrations", plan.imitator, n, n * plan.time_limit, params, say)
    if not state.exists():
        raise ExperimentError(f"the imitator saved no learned state at {state}; see {folder / 'demonstrations'}")
    demo = Demonstrations(_launched_watched(ev, plan), list(ev.lp), state.read_bytes(), time.monotonic() - t0)
    return PartOutput(demo.to_dict(), demo.state)


def _evaluate_launched(ctx: _Context, agent: str) -> PartOutput:
    """An agent's evaluation over a launched team: the imitator and every demonstrator in one rotation
    (LAUNCHED_TEAM), a policy baseline as the imitator node with its state, a cloner as the imitator robot's skill."""
    plan, params, seed = ctx.plan, ctx.params, ctx.seed
    t0 = time.monotonic()
    mode = "launched, vision"
    imitator_settings: dict[str, Any]
    robot_entry: dict[str, Any] | None = None
    practice: list[EpisodeRecord] = []
    if agent == LAUNCHED_TEAM or agent in POLICY_AGENTS:
        name = "imitator" if agent == LAUNCHED_TEAM else agent
        learning, practice = practised(ctx, name)  # in-process, in the table's vision mode: the node plays from it
        path = ctx.folder / f"{name}-state.npz"
        save_learning(path, learning, robot=plan.imitator, body=plan.body, t=0.0)
        spec = POLICY_AGENTS[name]
        imitator_settings = _imitator_settings(ctx.model, path.resolve(), learn=False, repertoire=spec.repertoire)
        if spec.acting:
            imitator_settings["acting"] = {k: v for k, v in spec.acting}
        rotation = (plan.imitator, *plan.demonstrators) if agent == LAUNCHED_TEAM else (plan.imitator,)
    elif agent in SKILL_TARGETS:
        rotation = (plan.imitator,)
        data = ctx.training() if agent == "bc" else ctx.training().of([ctx.best()])
        path = write_training(data, ctx.folder / f"{agent}-training.json")
        imitator_settings = {}
        robot_entry = {"role": "demonstrator", "skill": SKILL_TARGETS[agent],
                       "skill_params": {"data": str(path.resolve())} if agent != "random" else {}}
    else:
        raise ExperimentError(f"no agent {agent!r} to play in a launched team")
    n = params.eval_episodes * len(rotation)
    team = _launch_team(plan, rotation=rotation, count=n, seed=params.eval_seed(seed), imitator=imitator_settings,
                        robot=robot_entry)
    ctx.say.begin(f"seed {seed}: evaluation of {agent} (launched, vision)", n)
    ev = _launch(team, ctx.folder / f"evaluation-{agent}", plan.imitator, n, n * plan.time_limit, params, ctx.say)
    name = "imitator" if agent == LAUNCHED_TEAM else agent
    records, decisions = _launched_records(ev, plan, params, lambda r: name if r == plan.imitator else r, mode)
    return PartOutput({"records": [r.to_dict(with_trajectory=True) for r in records], "mode": mode,
                       "decisions": decisions, "pinned": 0, "drawn": sum(r.agent in plan.demonstrators
                                                                         for r in records),
                       "practice": [r.to_dict() for r in practice], "seconds": time.monotonic() - t0})

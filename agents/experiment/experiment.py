"""The experiment: watch, learn, play, compare against every baseline, report (issue #10, DESIGN.md §7).

``protege experiment TEAM.toml`` runs the protocol on a team file, once per experiment seed:

(a) **self-observation**: the imitator's recogniser, from a saved self-model when one matches the
    imitator's body, hat, camera, field and self-observation settings (a cache keyed by all of them),
    else trained now by in-process self-observation (the same sim, renderer and vision pipeline);
(b) **demonstrations**: K episodes per demonstrator from seeded random starts, one demonstrator on the
    field at a time (the team file's ``sim.episode_robots`` rotation), or all of them at once on one
    ball (``--together``, or a team file without a rotation), the imitator learning online from what
    vision shows;
(c) **evaluation**: E episodes of the imitator from seeded starts, every demonstrator on the same starts
    with its own body, and every baseline on the same starts with the imitator's body: ``primitives_only``
    and ``pooled`` (the imitator's own policy with nothing learned / with every demonstrator trusted
    alike), ``mimic_best``, ``bc``, ``random`` (agents/experiment/baselines.py) and ``oracle`` (the expert
    skill on the imitator's body, on truth poses: the upper bound).

Two ways to run it:

* **multi-process** (the default): the real team over zenoh in lockstep, started by the launcher from a
  generated team (the phase's episode rotation, the imitator in observe mode, learning then frozen);
  this process is the evaluator: it reads the sim's episode events and ``truth/**`` (truth poses, the
  demonstrators' command logs) besides what the imitator published, and never talks to a node. The
  baselines then run in-process on the same starts (the report says which mode produced each row).
* **in-process** (``--in-process``): everything in one process through the episode runner
  (agents/experiment/runner.py): the same sim, renderer, detector, recognition and learning code, fast
  enough to sweep many seeds; ``--truth`` runs everything on truth poses for still faster sweeps.

Seeds: experiment seed ``s`` plays its demonstrations from placement seeds ``s * seed_stride +
demo_offset + j`` and its evaluation from ``s * seed_stride + eval_offset + i``: the same seed gives the
same starts, and evaluation never replays a demonstration's start. In-process, every agent is placed
exactly at the imitator's start of that seed (a demonstrator's body is moved inside the field if it is
wider); multi-process, the sim draws each robot's start from the same seed (the ball's start is the same,
the robot's is the same draw for its body).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import hashlib
import json
import math
import shlex
import statistics
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from ...hardware.profiles import profile as body_profile
from ...runtime.config import ConfigError, build_params, params_to_dict
from ...runtime.geometry import FieldSpec, Pose2D
from ...runtime.launcher import count_outcomes
from ...runtime.modelfile import write_atomically
from ...runtime.messages import (
    CommandRecord, DetectionFrame, EpisodeEvent, LearningPreference, Message, Recognized, Truth, decode_any,
)
from ...runtime.team import Team, load_team, parse_team
from ...sim.config import SimConfig
from ...sim.world import PlacementError, World
from ..demonstrators.skills import make_skill
from ..imitator_brain import ImitatorBrain, ImitatorParams
from ..imitator_parts import LearningPart, effects_from
from ..recognition.evaluation import PRIMITIVE_MAP, LoggedCommand, imitator_label
from ..recognition.recognizer import PrimitiveRecognizer
from ..recognition.training import train
from ..robot_node import RobotBrain
from ..worldview import WorldView
from .baselines import BaselineParams, Training, make_baseline
from .metrics import (
    OUTCOMES, EpisodeRecord, GoalCheck, LabelPair, MetricsParams, Ranking, Start, TrajectoryPoint, agent_stats,
    confusion_by_body, experiment_goals,
)
from .report import ExperimentResults, ReportFiles, ReportParams, RepertoireEntry, write_report
from .runner import EpisodeResult, EpisodeRunner, RunnerParams
from .self_observe import observe_in_process

#: Every baseline the experiment knows, in table order.
BASELINE_NAMES: tuple[str, ...] = ("primitives_only", "pooled", "mimic_best", "bc", "random", "oracle")
#: Baselines that are settings of the imitator's own policy (the rest are skills, agents/experiment/baselines.py).
POLICY_BASELINES: tuple[str, ...] = ("primitives_only", "pooled")
#: Skills whose demonstrator should end with the lowest LPs, and skills that drive pointless loops.
LOW_LP_SKILLS: tuple[str, ...] = ("saboteur", "clumsy")
LOOP_SKILLS: tuple[str, ...] = ("looping",)
#: The repertoire entries' model for behaviours still in the main model's candidate buffer.
CANDIDATE_MODEL = "main (candidate)"
#: Version of the seed outcome files (seed-<s>/outcome.json) a run resumes from.
OUTCOME_VERSION = 1
#: Version of the self-model cache key (bump when what the key covers changes).
SELF_MODEL_KEY_VERSION = 1
#: [sim] fields that change what the camera shows of the imitator (they go into self-observation).
SIM_LOOK_FIELDS: tuple[str, ...] = ("render", "bodies", "world", "render_seed")


class ExperimentError(RuntimeError):
    """The experiment cannot run as asked (a bad team for it, a launch that failed)."""


@dataclass(frozen=True)
class ExperimentParams:
    """Every default of the experiment in one place (the CLI's flags override them by name)."""

    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)  # experiment seeds: each learns from scratch, then is evaluated
    demo_episodes: int = 6  # K: demonstration episodes per demonstrator (together: K episodes in all)
    eval_episodes: int = 10  # E: evaluation starts per seed (every agent plays each)
    time_limit: float = 0.0  # s per episode; 0 = the team file's episodes.time_limit
    in_process: bool = False  # one process (the runner) instead of the launched team
    truth: bool = False  # everything on truth poses (in-process sweeps; the report says so)
    together: bool | None = None  # demonstrators all at once; None = the team file decides (no rotation = together)
    baselines: tuple[str, ...] = BASELINE_NAMES
    seed_stride: int = 1000  # placement seeds of experiment seed s start at s * seed_stride
    demo_offset: int = 1  # ... demonstrations at + demo_offset
    eval_offset: int = 500  # ... evaluation at + eval_offset (never a demonstration's start)
    out: str = ""  # report folder; "" = runs/experiment-<team>-<mode>-<time>
    self_model: str = ""  # a recogniser file to use as is ("" = the cache, else self-observation now)
    cache_dir: str = "runs/experiment-cache"  # where matching self-models are kept
    trajectory_every: int = 3  # keep every n-th frame of the truth trajectories (runner and evaluator)
    lp_history_seed: int | None = None  # whose LP history and repertoire the pictures show (None = the first seed)
    launch_wall_factor: float = 6.0  # multi-process: a launch is given up after this x its sim seconds (+ slack)
    launch_slack: float = 120.0  # s of wall time added to that bound (start-up, shutdown)
    loop_turn: float = 1.5 * math.pi  # rad: a behaviour turning this much in all is a loop
    recognition_latency: float = 0.3  # s after a command's nominal end its motion may still be seen
    runner: RunnerParams = RunnerParams()
    baseline: BaselineParams = BaselineParams()
    metrics: MetricsParams = MetricsParams()
    report: ReportParams = ReportParams()

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError("experiment: at least one seed")
        if self.demo_episodes < 1 or self.eval_episodes < 1:
            raise ValueError("experiment: demo_episodes and eval_episodes must be >= 1")
        unknown = sorted(set(self.baselines) - set(BASELINE_NAMES))
        if unknown:
            raise ValueError(f"experiment: unknown baselines {unknown}; known: {', '.join(BASELINE_NAMES)}")
        if self.time_limit < 0:
            raise ValueError("experiment: time_limit must not be negative")
        if self.truth and not self.in_process:
            raise ValueError("experiment: truth poses for everything is an in-process sweep (add --in-process); "
                             "a launched team always sees through its vision server")
        if self.eval_offset <= self.demo_offset or self.eval_offset - self.demo_offset < self.demo_episodes:
            raise ValueError("experiment: the evaluation seeds must not overlap the demonstrations'")
        if self.eval_offset + self.eval_episodes > self.seed_stride:
            raise ValueError("experiment: seed_stride too small for the evaluation starts")

    @property
    def mode(self) -> str:
        return "in-process" if self.in_process else "multi-process"

    def demo_seed(self, seed: int) -> int:
        """Placement seed of the first demonstration round of experiment seed `seed`."""
        return seed * self.seed_stride + self.demo_offset

    def eval_seed(self, seed: int) -> int:
        """Placement seed of the first evaluation start of experiment seed `seed`."""
        return seed * self.seed_stride + self.eval_offset


#: --quick: one seed, few short episodes (make demo).
QUICK = {"seeds": (1,), "demo_episodes": 2, "eval_episodes": 2, "time_limit": 45.0}


# ====================================================================== the team, as the experiment needs it


@dataclass(frozen=True)
class Plan:
    """The team file read for the experiment: who imitates, who demonstrates, and the sim config they share."""

    team: Team
    imitator: str
    body: str
    demonstrators: tuple[str, ...]  # in the order they take turns
    skills: dict[str, str]  # demonstrator -> skill name
    bodies: dict[str, str]  # every robot -> body
    together: bool
    time_limit: float
    imitator_params: ImitatorParams
    sim: dict[str, Any]  # the sim node's config as the launcher would write it (a template: copy it)

    @property
    def field(self) -> FieldSpec:
        return self.team.field_spec

    def sim_config(self, *, rotation: Sequence[str] = (), robot: str = "", count: int, seed: int,
                   starts: Mapping[str, Sequence[float]] | None = None) -> SimConfig:
        """The sim config of one phase: its rotation (or the robot every episode is about), count, seeds."""
        cfg = copy.deepcopy(self.sim)
        cfg["sim"]["episode_robots"] = list(rotation)
        cfg["sim"]["episode_robot"] = robot
        cfg["sim"]["publish_truth"] = True
        cfg["episodes"] = {"count": count, "time_limit": self.time_limit, "seed": seed}
        for rid, pose in (starts or {}).items():
            cfg["robots"][rid]["start"] = list(pose)
        return SimConfig.from_dict(cfg)

    def parked(self) -> tuple[float, float, float]:
        """Where the imitator watches from when everyone plays: the far touchline's middle, facing the field."""
        f = self.field
        return (0.0, f.half_width - 0.09, -math.pi / 2)


def plan_team(team: Team, params: ExperimentParams) -> Plan:
    """Read the team for the experiment; ExperimentError when it has no imitator or no demonstrator."""
    imitators = [r for r, e in team.robots.items() if e.role == "imitator"]
    if len(imitators) != 1:
        raise ExperimentError(f"the experiment needs exactly one robot with role = \"imitator\", found "
                              f"{imitators or 'none'}")
    me = imitators[0]
    rotation = [r for r in team.sections["sim"].get("episode_robots", []) if r != me]
    others = [r for r in team.robots if r != me]
    demos = tuple(rotation or others)
    if not demos:
        raise ExperimentError("the experiment needs at least one demonstrator")
    together = params.together if params.together is not None else not rotation
    sim_spec = next(s for s in team.node_specs() if s.name == "sim")
    sim = json.loads(json.dumps(sim_spec.config))
    sim["sim"].pop("episode_robot", None)
    ip = build_params(ImitatorParams, team.sections["imitator"], "imitator")
    return Plan(team=team, imitator=me, body=team.robots[me].body, demonstrators=demos,
                skills={d: team.robots[d].skill for d in demos},
                bodies={r: e.body for r, e in team.robots.items()}, together=together,
                time_limit=params.time_limit or team.episodes.time_limit, imitator_params=ip, sim=sim)


def evaluation_starts(plan: Plan, params: ExperimentParams, seed: int) -> list[tuple[int, Start]]:
    """(placement seed, start) of every evaluation episode of experiment seed `seed`: where the imitator (and
    every agent on its body) starts, as the sim places it. Pure: the same seed gives the same starts."""
    cfg = plan.sim_config(robot=plan.imitator, count=params.eval_episodes, seed=params.eval_seed(seed))
    world = World(cfg.robot_specs(), cfg.sim.field, cfg.world_params)
    out = []
    for i in range(params.eval_episodes):
        s = params.eval_seed(seed) + i
        p = world.reset(s, cfg.scenario(plan.imitator))
        r = p.robots[plan.imitator]
        out.append((s, Start((r.x, r.y, r.theta), (float(p.ball[0]), float(p.ball[1])))))
    return out


# ====================================================================== progress


class Progress:
    """One line per finished episode: phase, episode i/N, goals so far, elapsed and remaining wall time."""

    def __init__(self, total: int, out: Callable[[str], None] | None = print) -> None:
        self.total = max(1, total)
        self.out = out
        self.done = 0
        self.t0 = time.monotonic()
        self.phase = ""
        self.phase_total = 0
        self.phase_done = 0
        self.phase_goals = 0
        self.played: list[dict[str, Any]] = []  # every finished episode: phase, agent, outcome, seconds

    def say(self, text: str) -> None:
        if self.out is not None:
            self.out(f"[experiment] {text}")

    def begin(self, phase: str, episodes: int) -> None:
        self.phase, self.phase_total, self.phase_done, self.phase_goals = phase, episodes, 0, 0
        self.say(f"{phase}: {episodes} episodes")

    def skip(self, episodes: int, what: str, path: Path) -> None:
        """A finished part read back instead of played: it no longer counts toward what remains."""
        self.total = max(1, self.total - episodes)
        self.say(f"{what}: resumed from {path} (finished earlier by this run, same settings)")

    def episode(self, who: str, outcome: str, seconds: float) -> None:
        self.done += 1
        self.phase_done += 1
        self.phase_goals += outcome == "goal"
        self.played.append({"phase": self.phase, "agent": who, "outcome": outcome, "seconds": round(seconds, 3)})
        elapsed = time.monotonic() - self.t0
        left = elapsed / self.done * max(0, self.total - self.done)
        self.say(f"{self.phase} | episode {self.phase_done}/{self.phase_total} ({who}: {outcome.replace('_', ' ')}"
                 f" after {seconds:.1f} s) | goals so far {self.phase_goals}/{self.phase_done} | elapsed "
                 f"{_clock(elapsed)}, remaining ~{_clock(left)} ({self.done}/{self.total} episodes)")


def tally(played: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per agent: episodes, goals, own goals, timeouts and the median time to goal of `played` (Progress's
    records), counted as a launch's summary counts them."""
    return count_outcomes({"robot": e["agent"], "outcome": e["outcome"], "time_s": e["seconds"]} for e in played)


SUMMARY_NAME = "summary.json"


def write_summary(folder: Path, status: str, progress: Progress, *, command: str = "",
                  report: Mapping[str, str] | None = None) -> tuple[Path, list[str]]:
    """`folder`/summary.json (written then renamed) and the lines that say it: the evaluation so far per agent.

    Fields: format ("protege-experiment-summary"), version (1), status ("complete" or "interrupted"), folder,
    episodes_done, episodes_planned, evaluation and demonstrations (per agent, counted as a launch's
    summary.json counts robots: episodes, goals, own_goals, timeouts, unfinished, median_time_to_goal_s),
    episodes (each finished one: phase, agent, outcome, seconds), resume (the command that continues an
    interrupted run) and report (the report's files, once written).
    """
    evaluation = tally(e for e in progress.played if ": evaluation" in e["phase"])
    demonstrations = tally(e for e in progress.played if ": demonstrations" in e["phase"])
    data: dict[str, Any] = {"format": "protege-experiment-summary", "version": 1, "status": status,
                            "folder": str(folder), "episodes_done": progress.done,
                            "episodes_planned": progress.total, "evaluation": evaluation,
                            "demonstrations": demonstrations, "episodes": progress.played}
    if command:
        data["resume"] = command
    if report:
        data["report"] = dict(report)
    folder.mkdir(parents=True, exist_ok=True)
    path = write_atomically(folder / SUMMARY_NAME, json.dumps(data, indent=2) + "\n")
    lines = [f"{status}: {progress.done} of {progress.total} episodes played"]
    if demonstrations:
        lines.append("  demonstrations: " + ", ".join(f"{agent} {row['goals']}/{row['episodes']} goals"
                                                      for agent, row in demonstrations.items()))
    for agent, row in evaluation.items():
        median = "-" if row["median_time_to_goal_s"] is None else f"{row['median_time_to_goal_s']:.1f} s"
        lines.append(f"  {agent:<16} {row['goals']}/{row['episodes']} goals, median {median}, "
                     f"own goals {row['own_goals']}, timeouts {row['timeouts']}")
    if not evaluation:
        lines.append("  no evaluation episode finished yet")
    if command:
        lines.append(f"to resume: {command}")
    lines.append(f"summary: {path}")
    return path, lines


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


# ====================================================================== what a phase produced (either mode)


@dataclass
class Watched:
    """One demonstration episode as the evaluator (truth) and the imitator (vision, its pieces) saw it."""

    robot: str  # who it was about ("" = everyone played)
    seed: int
    outcome: str
    time: float
    pieces: dict[str, list[Recognized]]  # demonstrator -> the imitator's recognised pieces of it
    poses: dict[str, np.ndarray]  # demonstrator -> (n, 4) vision poses [t, x, y, theta]
    ball: np.ndarray  # (m, 3) the ball vision saw [t, x, y]
    commands: dict[str, list[LoggedCommand]]  # demonstrator -> its own command log (evaluator only)


@dataclass
class SeedOutcome:
    """Everything one experiment seed measured."""

    seed: int
    records: list[EpisodeRecord]
    modes: dict[str, str]  # agent -> how its rows were produced
    watched: list[Watched]
    learning: LearningPart
    lp_history: list[tuple[float, dict[str, float]]]
    training: Training
    best_demonstrator: str
    seconds: dict[str, float] = field(default_factory=dict)  # phase -> wall seconds
    pinned: int = 0  # evaluation episodes of a demonstrator placed exactly at the imitator's start
    drawn: int = 0  # ... placed by their own draw from the same seed


@dataclass
class SeedSummary:
    """What the report needs of one seed, as plain values: written to ``seed-<s>/outcome.json`` when the seed is
    done, so a long run that was stopped resumes from its finished seeds (same folder, same settings)."""

    seed: int
    records: list[EpisodeRecord]
    modes: dict[str, str]
    pairs: list[LabelPair]
    demonstrations: list[tuple[str, int, str, float]]  # (robot or "", placement seed, outcome, time)
    lp: dict[str, float]
    lp_history: list[tuple[float, dict[str, float]]]
    summary: dict[str, Any]  # the learner's summary()
    repertoire: list[RepertoireEntry]  # primitives, main behaviours, then the candidates
    loops: list[str]
    best_demonstrator: str
    bc_samples: int
    mimic_demonstrations: dict[str, int]
    seconds: dict[str, float]
    pinned: int = 0
    drawn: int = 0

    @classmethod
    def of(cls, o: SeedOutcome, plan: Plan, params: ExperimentParams) -> "SeedSummary":
        return cls(seed=o.seed, records=list(o.records), modes=dict(o.modes),
                   pairs=recognition_pairs(o.watched, plan.bodies, params.recognition_latency),
                   demonstrations=[(w.robot, int(w.seed), w.outcome, float(w.time)) for w in o.watched],
                   lp={d: float(v) for d, v in o.learning.learner.lp.items()},
                   lp_history=[(float(t), {d: float(v) for d, v in lp.items()}) for t, lp in o.lp_history],
                   summary=o.learning.learner.summary(),
                   repertoire=repertoire_entries(o.learning, with_candidates=True),
                   loops=loops_in(o.learning, params.loop_turn), best_demonstrator=o.best_demonstrator,
                   bc_samples=len(o.training.samples),
                   mimic_demonstrations={k: len(v) for k, v in o.training.demonstrations.items()},
                   seconds=dict(o.seconds), pinned=o.pinned, drawn=o.drawn)

    def kept(self) -> list[RepertoireEntry]:
        """The repertoire without the candidate buffer."""
        return [e for e in self.repertoire if e.model != CANDIDATE_MODEL]

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["records"] = [r.to_dict(with_trajectory=True) for r in self.records]
        d["pairs"] = [dataclasses.asdict(p) for p in self.pairs]
        d["repertoire"] = [e.to_dict() for e in self.repertoire]
        d["demonstrations"] = [list(x) for x in self.demonstrations]
        d["lp_history"] = [[t, lp] for t, lp in self.lp_history]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "SeedSummary":
        from .report import repertoire_from

        return cls(seed=int(d["seed"]), records=[EpisodeRecord.from_dict(r) for r in d["records"]],
                   modes=dict(d["modes"]), pairs=[LabelPair(**p) for p in d["pairs"]],
                   demonstrations=[(str(a), int(b), str(c), float(e)) for a, b, c, e in d["demonstrations"]],
                   lp={k: float(v) for k, v in d["lp"].items()},
                   lp_history=[(float(t), {k: float(v) for k, v in lp.items()}) for t, lp in d["lp_history"]],
                   summary=dict(d["summary"]), repertoire=repertoire_from(d["repertoire"]), loops=list(d["loops"]),
                   best_demonstrator=str(d["best_demonstrator"]), bc_samples=int(d["bc_samples"]),
                   mimic_demonstrations={k: int(v) for k, v in d["mimic_demonstrations"].items()},
                   seconds={k: float(v) for k, v in d["seconds"].items()}, pinned=int(d.get("pinned", 0)),
                   drawn=int(d.get("drawn", 0)))


def recognition_pairs(watched: Iterable[Watched], bodies: Mapping[str, str], latency: float,
                      mapping: Mapping[str, str] = PRIMITIVE_MAP) -> list[LabelPair]:
    """Every recognised piece beside the command its demonstrator was running at the piece's midpoint (in the
    imitator's vocabulary: the equivalent primitive, ``gap`` for what the imitator's body cannot do, ``idle``
    when no command ran)."""
    out = []
    for w in watched:
        for d, pieces in w.pieces.items():
            log = sorted(w.commands.get(d, []), key=lambda c: c.t_start)
            starts = [c.t_start for c in log]
            for p in pieces:
                mid = 0.5 * (p.start_t + p.end_t)
                k = int(np.searchsorted(starts, mid + 1e-9, side="right")) - 1
                true = "idle"
                if k >= 0 and mid <= log[k].t_start + log[k].duration + latency:
                    true = imitator_label(log[k].primitive, mapping)
                out.append(LabelPair(bodies.get(d, ""), p.label, true, d))
    return out


def training_from(watched: Iterable[Watched], spec: FieldSpec, params: BaselineParams) -> Training:
    """What bc and mimic_best learn from: every demonstrator's recognised pieces with what vision showed."""
    tr = Training()
    for w in watched:
        for d, pieces in w.pieces.items():
            poses = w.poses.get(d)
            if poses is None or not len(poses) or not len(w.ball):
                continue
            tr.add(d, pieces, poses, w.ball, seed=w.seed, spec=spec, params=params)
    return tr


def best_demonstrator(watched: Sequence[Watched], demonstrators: Sequence[str]) -> str:
    """The demonstrator with the best success in the demonstrations (the one mimic_best replays); ties go to
    fewer own goals, then the shorter median time to goal. Everyone-at-once episodes do not tell them apart."""
    def key(d: str) -> tuple[float, float, float, str]:
        mine = [w for w in watched if w.robot == d]
        goals = [w.time for w in mine if w.outcome == "goal"]
        n = max(1, len(mine))
        own = sum(w.outcome == "own_goal" for w in mine) / n
        return (-len(goals) / n, own, statistics.median(goals) if goals else math.inf, d)

    return min(demonstrators, key=key)


def repertoire_entries(learning: LearningPart, *, with_candidates: bool = False) -> list[RepertoireEntry]:
    """The imitator's repertoire: its own primitives, then the main model's behaviours (not the candidate buffer)."""
    out = [RepertoireEntry(n, (n,), 1.0, "self", "self") for n in learning.effects]
    for b in learning.learner.main_repertoire():
        if b.candidate and not with_candidates:
            continue
        k = max(b.ks, key=lambda k: b.ks[k]) if b.repeat and b.ks else (b.min_k if b.repeat else 1)
        out.append(RepertoireEntry(b.name, tuple(b.primitives(k)), float(b.permanency),
                                   CANDIDATE_MODEL if b.candidate else "main", b.source or "?"))
    return out


def loops_in(learning: LearningPart, turn: float) -> list[str]:
    """Behaviours of the main repertoire (candidates excluded) that turn the robot around by `turn` rad or more
    on their own: a pointless loop."""
    eff = learning.effects
    out = []
    for b in learning.learner.main_repertoire():
        if b.candidate:
            continue
        k = max(b.ks) if b.repeat and b.ks else (b.min_k if b.repeat else 1)
        total = sum(eff[p].change[2] for p in b.primitives(k) if p in eff)
        if abs(total) >= turn:
            out.append(b.name)
    return out


def _record(agent: str, body: str, robot: str, ep: EpisodeResult) -> EpisodeRecord | None:
    """An evaluation episode of the runner as the report's record (None for a run cut short)."""
    if ep.outcome not in OUTCOMES:
        return None
    pose = ep.start.robots[robot]
    traj = ep.trajectory.get(robot, np.zeros((0, 4)))
    n = min(len(traj), len(ep.ball))
    t0 = float(traj[0, 0]) if n else 0.0
    points = tuple(TrajectoryPoint(float(traj[i, 0]) - t0, float(traj[i, 1]), float(traj[i, 2]), float(traj[i, 3]),
                                   float(ep.ball[i, 1]), float(ep.ball[i, 2])) for i in range(n))
    return EpisodeRecord(agent, int(ep.seed), Start((pose.x, pose.y, pose.theta), tuple(ep.start.ball)),
                         ep.outcome, float(ep.episode_t), points, body=body)


# ====================================================================== (a) self-observation


def self_model_key(plan: Plan) -> tuple[dict[str, Any], str]:
    """What a self-model depends on (the imitator's body, hat and id, the camera, the field, how the sim draws
    and moves bodies, the self-observation and recogniser settings) and its digest: a saved model is reused
    only when all of it matches."""
    ip = plan.imitator_params
    team = plan.team
    camera = next(iter(team.cameras.values()))
    key = {"version": SELF_MODEL_KEY_VERSION, "body": plan.body, "hat": team.robots[plan.imitator].hat,
           "robot": plan.imitator, "camera": {k: v for k, v in params_to_dict(camera).items() if k != "name"},
           "field": params_to_dict(plan.field),
           "sim": {k: v for k, v in team.sections["sim"].items() if k in SIM_LOOK_FIELDS},
           "self_observation": params_to_dict(ip.self_observation), "recognizer": params_to_dict(ip.recognizer)}
    return key, hashlib.sha1(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:12]


def self_model(plan: Plan, params: ExperimentParams, say: Callable[[str], None]) -> tuple[PrimitiveRecognizer, Path,
                                                                                          str]:
    """The imitator's recogniser, its file and where it came from: a given file, a matching saved self-model,
    or in-process self-observation now (then saved for the next run)."""
    if params.self_model:
        path = Path(params.self_model)
        return PrimitiveRecognizer.load(path), path, f"given self-model {path}"
    ip = plan.imitator_params
    key, digest = self_model_key(plan)
    camera = next(iter(plan.team.cameras.values()))
    path = Path(params.cache_dir) / f"self-model-{plan.body}-{digest}.npz"
    what = f"body {plan.body}, camera {camera.name} at {list(camera.position)}"
    if path.exists():
        try:
            return PrimitiveRecognizer.load(path), path, f"saved self-model {path} (matches {what}; key {digest})"
        except Exception as exc:  # a broken cache file is made again, never trusted
            say(f"self-model {path} unusable ({exc}); observing again")
    say(f"self-observation in-process ({what}): no saved self-model matches")
    t0 = time.monotonic()
    obs = observe_in_process(ip.self_observation, body=plan.body, camera=key["camera"], robot=plan.imitator,
                             hat=key["hat"], sim={"field": key["field"], **key["sim"]}, progress=say)
    rec = train(obs, ip.recognizer, ip.self_observation)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.save(path)
    path.with_suffix(".json").write_text(json.dumps(key, indent=2, default=str) + "\n")
    return rec, path, (f"self-observation in-process now ({obs.summary()}, {time.monotonic() - t0:.0f} s), "
                       f"saved as {path}")


# ====================================================================== checkpoints


def watched_to_dict(w: Watched) -> dict[str, Any]:
    return {"robot": w.robot, "seed": int(w.seed), "outcome": w.outcome, "time": float(w.time),
            "pieces": {d: [dataclasses.asdict(m) for m in ps] for d, ps in w.pieces.items()},
            "poses": {d: np.asarray(v, dtype=float).tolist() for d, v in w.poses.items()},
            "ball": np.asarray(w.ball, dtype=float).tolist(),
            "commands": {d: [list(c) for c in cs] for d, cs in w.commands.items()}}


def watched_from_dict(d: Mapping[str, Any]) -> Watched:
    return Watched(str(d["robot"]), int(d["seed"]), str(d["outcome"]), float(d["time"]),
                   {k: [Recognized(**m) for m in v] for k, v in d["pieces"].items()},
                   {k: np.asarray(v, dtype=float).reshape(-1, 4) for k, v in d["poses"].items()},
                   np.asarray(d["ball"], dtype=float).reshape(-1, 3),
                   {k: [LoggedCommand(str(c[0]), float(c[1]), float(c[2])) for c in v] for k, v in d["commands"].items()})


class Checkpoints:
    """The finished parts of one seed under ``seed-<s>/``: the demonstrations (what was watched, the LPs over
    time, and the imitator's learned state as its own state file) and each agent's evaluation, every part
    stamped with the run's key. A stopped run resumes at the part it was in; everything downstream of the
    demonstrations always starts from the saved state, so a resumed seed and an uninterrupted one agree."""

    def __init__(self, folder: Path, seed: int, key: str) -> None:
        self.dir = folder / f"seed-{seed}"
        self.key = key
        self.state = self.dir / "imitator-state.npz"

    def path(self, part: str) -> Path:
        return self.dir / f"{part}.json"

    def load(self, part: str) -> dict[str, Any] | None:
        try:
            data = json.loads(self.path(part).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(data, dict) or data.get("version") != OUTCOME_VERSION or data.get("key") != self.key:
            return None
        return data.get("part")

    def save(self, part: str, payload: Mapping[str, Any]) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        write_atomically(self.path(part), json.dumps({"version": OUTCOME_VERSION, "key": self.key, "part": payload}))

    def save_demonstrations(self, learning: LearningPart | None, watched: Sequence[Watched],
                            lp_history: Sequence[tuple[float, Mapping[str, float]]], *, robot: str = "",
                            body: str = "", t: float = 0.0, seconds: float = 0.0) -> None:
        """The demonstrations' part; `learning` (in-process) is written to the state file first (a launched
        imitator wrote its own)."""
        from ..learning_store import save_learning

        if learning is not None:
            save_learning(self.state, learning, robot=robot, body=body, t=t if math.isfinite(t) else 0.0)
        self.save("demonstrations", {"watched": [watched_to_dict(w) for w in watched],
                                     "lp_history": [[float(t), dict(v)] for t, v in lp_history],
                                     "seconds": seconds})

    def demonstrations(self) -> tuple[list[Watched], list[tuple[float, dict[str, float]]]] | None:
        """What the finished demonstrations left (None: not finished, or its state file is gone)."""
        part = self.load("demonstrations")
        if part is None or not self.state.exists():
            return None
        return ([watched_from_dict(w) for w in part["watched"]],
                [(float(t), {k: float(v) for k, v in lp.items()}) for t, lp in part["lp_history"]])

    def learning(self, plan: Plan, rec: PrimitiveRecognizer) -> LearningPart:
        """A fresh copy of what the imitator learned in this seed's demonstrations."""
        from ..learning_store import learning_part

        ip = plan.imitator_params
        part, _info = learning_part(self.state, effects_from(rec), plan.demonstrators, ip.learning, ip.acting,
                                    plan.field, body=plan.body)
        return part


# ====================================================================== in-process


class _Watcher:
    """The learning imitator as a runner agent that also keeps what vision showed of the ball (for bc/mimic)."""

    def __init__(self, brain: ImitatorBrain) -> None:
        self.brain = brain
        self.robot = brain.robot
        self.ball: list[tuple[float, float, float]] = []

    def on_detections(self, frame: DetectionFrame) -> None:
        self.brain.on_detections(frame)
        best = max(frame.balls, key=lambda b: b.confidence, default=None)
        if best is not None:
            self.ball.append((frame.t_capture, best.x, best.y))

    def on_episode(self, event: EpisodeEvent) -> None:
        self.brain.on_episode(event)

    def act(self, now: float) -> list[str]:
        return list(self.brain.control(now))

    def executed(self, name: str, t_sent: float, t_end: float) -> None:
        self.brain.executed(name, t_sent, t_end)

    def take_outputs(self) -> list[Message]:
        return self.brain.take_outputs()


def _demonstrator_brain(plan: Plan, robot: str, seed: int) -> RobotBrain:
    entry = plan.team.robots[robot]
    return RobotBrain(robot, body_profile(entry.body), make_skill(entry.skill, entry.skill_params), seed=seed,
                      view=WorldView(field_spec=plan.field))


def _imitator_brain(plan: Plan, rec: PrimitiveRecognizer, cfg: SimConfig, *, learning: LearningPart | None,
                    repertoire: str = "learned", learn: bool = True) -> ImitatorBrain:
    ip = dataclasses.replace(plan.imitator_params, mode="observe", repertoire=repertoire, learn=learn,
                             demonstrators=plan.demonstrators)
    return ImitatorBrain(plan.imitator, body_profile(plan.body), ip, demonstrators=plan.demonstrators if learn else (),
                         recognizer=rec, frame_period=cfg.clock.dt, field_spec=cfg.sim.field, learning=learning)


def _demonstrations_in_process(plan: Plan, params: ExperimentParams, seed: int, rec: PrimitiveRecognizer,
                               progress: Progress) -> tuple[ImitatorBrain, list[Watched]]:
    demos = plan.demonstrators
    if plan.together:
        cfg = plan.sim_config(count=params.demo_episodes, seed=params.demo_seed(seed),
                              starts={plan.imitator: plan.parked()})
    else:
        cfg = plan.sim_config(rotation=demos, count=params.demo_episodes * len(demos), seed=params.demo_seed(seed))
    brain = _imitator_brain(plan, rec, cfg, learning=None)
    watcher = _Watcher(brain)
    agents: dict[str, Any] = {d: _demonstrator_brain(plan, d, seed) for d in demos}
    agents[plan.imitator] = watcher
    watched: list[Watched] = []
    progress.begin(f"seed {seed}: demonstrations ({'all at once' if plan.together else 'one at a time'})",
                   cfg.episodes.count)

    def done(ep: EpisodeResult) -> None:
        playing = [ep.robot] if ep.robot else list(demos)
        pieces: dict[str, list[Recognized]] = {d: [] for d in playing}
        for m in ep.outputs.get(plan.imitator, []):
            if isinstance(m, Recognized) and m.demonstrator in pieces:
                pieces[m.demonstrator].append(m)
        watched.append(Watched(ep.robot, ep.seed, ep.outcome, ep.episode_t, pieces,
                               {d: ep.seen.get(d, np.zeros((0, 4))) for d in playing},
                               np.asarray(watcher.ball, dtype=float).reshape(-1, 3),
                               {d: list(ep.commands.get(d, [])) for d in playing}))
        watcher.ball.clear()
        progress.episode(ep.robot or "everyone", ep.outcome, ep.episode_t)

    runner = EpisodeRunner(cfg, agents, _runner_params(params, vision=not params.truth, seed=seed))
    runner.run(done)
    return brain, watched


def _runner_params(params: ExperimentParams, *, vision: bool, seed: int) -> RunnerParams:
    return dataclasses.replace(params.runner, vision=vision, seed=seed, trajectory_every=params.trajectory_every)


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


def _evaluate_in_process(plan: Plan, params: ExperimentParams, seed: int, agent: str, robot: str, brain: Any, *,
                         vision: bool, starts: Mapping[int, Start], progress: Progress,
                         counts: dict[str, int]) -> list[EpisodeRecord]:
    """E evaluation episodes of one agent (a brain on `robot`) from the seed's starts."""
    cfg = plan.sim_config(robot=robot, count=params.eval_episodes, seed=params.eval_seed(seed))
    runner = EpisodeRunner(cfg, {robot: brain}, _runner_params(params, vision=vision, seed=seed))
    _pin_starts(runner, robot, starts, counts)
    records: list[EpisodeRecord] = []
    progress.begin(f"seed {seed}: evaluation of {agent}{'' if vision else ' (truth poses)'}", params.eval_episodes)

    def done(ep: EpisodeResult) -> None:
        r = _record(agent, plan.bodies[robot], robot, ep)
        if r is not None:
            records.append(r)
        progress.episode(agent, ep.outcome, ep.episode_t)

    runner.run(done)
    return records


def _baseline_brain(plan: Plan, name: str, rec: PrimitiveRecognizer, learning: LearningPart | None,
                    training: Training, best: str, cfg_seed: int, params: ExperimentParams) -> Any:
    if name in POLICY_BASELINES:
        assert learning is not None, "the imitator's own policy needs what it learned"
        cfg = plan.sim_config(robot=plan.imitator, count=1, seed=cfg_seed)
        return _imitator_brain(plan, rec, cfg, learning=learning, repertoire=name, learn=False)
    skill = make_baseline(name, samples=training.samples, demonstrations=training.demonstrations.get(best, []),
                          params=params.baseline)
    return RobotBrain(plan.imitator, body_profile(plan.body), skill, seed=cfg_seed,
                      view=WorldView(field_spec=plan.field))


def _evaluate_parts(plan: Plan, params: ExperimentParams, seed: int, ck: "Checkpoints", progress: Progress,
                    agents: Sequence[tuple[str, str, Callable[[], Any], bool, str]]) -> tuple[list[EpisodeRecord],
                                                                                          dict[str, str], int, int]:
    """Evaluate each (agent, robot, make brain, vision, mode) in turn, or take its finished part from the checkpoints;
    the records, each agent's mode, and how many demonstrator episodes were pinned / drawn."""
    starts = dict(evaluation_starts(plan, params, seed))
    records: list[EpisodeRecord] = []
    modes: dict[str, str] = {}
    pinned = drawn = 0
    for agent, robot, make, vision, mode in agents:
        part = ck.load(f"eval-{agent}")
        if part is None:
            counts = {"pinned": 0, "drawn": 0}
            t0 = time.monotonic()
            recs = _evaluate_in_process(plan, params, seed, agent, robot, make(), vision=vision, starts=starts,
                                        progress=progress, counts=counts)
            part = {"records": [r.to_dict(with_trajectory=True) for r in recs], "mode": mode, **counts,
                    "seconds": time.monotonic() - t0}
            ck.save(f"eval-{agent}", part)
        else:
            progress.skip(params.eval_episodes, f"seed {seed}: evaluation of {agent}", ck.path(f"eval-{agent}"))
        records += [EpisodeRecord.from_dict(r) for r in part["records"]]
        modes[agent] = part["mode"]
        if agent in plan.demonstrators:
            pinned += int(part["pinned"])
            drawn += int(part["drawn"])
    return records, modes, pinned, drawn


def _baseline_parts(plan: Plan, params: ExperimentParams, seed: int, rec: PrimitiveRecognizer, ck: "Checkpoints",
                    watched: Sequence[Watched], best: str) -> list[tuple[str, str, Callable[[], Any], bool, str]]:
    """The baselines as evaluation parts: each built from a fresh copy of what was learned (so none depends on
    what another did with it) and the demonstrations."""
    training = training_from(watched, plan.field, params.baseline)
    out = []
    for name in params.baselines:
        truth = params.truth or name == "oracle"

        def make(name: str = name) -> Any:
            learning = ck.learning(plan, rec) if name in POLICY_BASELINES else None
            return _baseline_brain(plan, name, rec, learning, training, best, seed, params)

        out.append((name, plan.imitator, make, not truth, "in-process" + (", truth poses" if truth else "")))
    return out


def _seed_in_process(plan: Plan, params: ExperimentParams, seed: int, rec: PrimitiveRecognizer,
                     progress: Progress, ck: "Checkpoints") -> SeedOutcome:
    t0 = time.monotonic()
    demo = ck.demonstrations()
    if demo is None:
        brain, watched = _demonstrations_in_process(plan, params, seed, rec, progress)
        assert brain.learning is not None
        ck.save_demonstrations(brain.learning, watched, list(brain.learning.lp_history), robot=plan.imitator,
                               body=plan.body, t=brain.now, seconds=time.monotonic() - t0)
        demo = ck.demonstrations()
        assert demo is not None
    else:
        progress.skip(len(demo[0]), f"seed {seed}: demonstrations", ck.path("demonstrations"))
    watched, lp_history = demo
    t1 = time.monotonic()
    best = best_demonstrator(watched, plan.demonstrators)
    vision = not params.truth
    tag = "in-process" + ("" if vision else ", truth poses")
    ev_cfg = plan.sim_config(robot=plan.imitator, count=1, seed=params.eval_seed(seed))
    parts: list[tuple[str, str, Callable[[], Any], bool, str]] = [
        ("imitator", plan.imitator,
         lambda: _imitator_brain(plan, rec, ev_cfg, learning=ck.learning(plan, rec), learn=False), vision, tag)]
    for d in plan.demonstrators:
        parts.append((d, d, lambda d=d: _demonstrator_brain(plan, d, seed), vision, tag))
    parts += _baseline_parts(plan, params, seed, rec, ck, watched, best)
    records, modes, pinned, drawn = _evaluate_parts(plan, params, seed, ck, progress, parts)
    t2 = time.monotonic()
    return SeedOutcome(seed, records, modes, watched, ck.learning(plan, rec), lp_history,
                       training_from(watched, plan.field, params.baseline), best,
                       {"demonstrations": t1 - t0, "evaluation": t2 - t1}, pinned=pinned, drawn=drawn)


# ====================================================================== multi-process


class _Evaluator:
    """The experiment's ears on a launched team: episode events, truth and what the imitator published.

    Zenoh calls back on its own threads; they only queue the raw payloads, decoded later by :meth:`drain`
    on the caller's thread. It declares subscribers only: it never publishes, so no node hears it.
    """

    def __init__(self, team: str, imitator: str, endpoint: str) -> None:
        from ...runtime.keys import Keys
        from ...runtime.zconfig import client_settings, open_session

        keys = Keys(team)
        self._queue: deque[tuple[str, bytes]] = deque()
        self._lock = threading.Lock()
        self.session = open_session(client_settings(endpoint))
        exprs = [keys.episode(), keys.truth("world"), keys.all_commands(), keys.all_detections(),
                 keys.recognized(imitator), keys.lp(imitator)]
        self._subs = [self.session.declare_subscriber(k, self._on_sample) for k in exprs]
        self.events: list[EpisodeEvent] = []
        self.truth: list[tuple[float, dict[str, tuple[float, float, float]], float, float]] = []
        self.commands: dict[str, list[LoggedCommand]] = {}
        self.poses: dict[str, list[tuple[float, float, float, float]]] = {}
        self.ball: list[tuple[float, float, float]] = []
        self.pieces: list[Recognized] = []
        self.lp: list[tuple[float, dict[str, float]]] = []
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
        return events

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self.session.close()

    # ------------------------------------------------------------ episodes from the streams
    def episodes(self) -> list[dict[str, Any]]:
        """Every finished episode: robot, seed, start (poses and ball), outcome, episode time, [t0, t1]."""
        out, cur = [], None
        for ev in self.events:
            if ev.event == "start":
                cur = {"episode": ev.episode, "robot": ev.robot, "seed": ev.seed, "t0": ev.t,
                       "robots": ev.detail.get("robots", {}), "ball": ev.detail.get("ball", [0.0, 0.0])}
            elif ev.event in OUTCOMES and cur is not None and ev.episode == cur["episode"]:
                out.append({**cur, "outcome": ev.event, "time": float(ev.detail.get("episode_t", ev.t - cur["t0"])),
                            "t1": ev.t})
                cur = None
        return out

    def window(self, rows: Sequence[tuple], t0: float, t1: float) -> list[tuple]:
        return [r for r in rows if t0 - 1e-6 <= r[0] <= t1 + 1e-6]


def _mp_team(plan: Plan, *, rotation: Sequence[str], count: int, seed: int, state: Path, model: Path, learn: bool,
             starts: Mapping[str, Sequence[float]] | None = None) -> Team:
    """The generated team of one multi-process phase: the team file with the phase's episodes and imitator."""
    data = copy.deepcopy(plan.team.raw)
    data.setdefault("zenoh", {})["port"] = 0  # any free port: never collides with a running team
    data["zenoh"]["router"] = "embedded"
    if plan.team.clock.mode != "lockstep":
        data.setdefault("clock", {})["mode"] = "lockstep"  # repeatable: every node steps with the sim
    data["episodes"] = {"count": count, "time_limit": plan.time_limit, "seed": seed}
    sim = data.setdefault("sim", {})
    sim["episode_robots"] = list(rotation)
    sim.pop("episode_robot", None)
    sim["publish_truth"] = True
    im = data.setdefault("imitator", {})
    im.update({"mode": "observe", "repertoire": "learned", "learn": learn, "state_path": str(state),
               "model_path": str(model), "demonstrators": list(plan.demonstrators)})
    for rid, pose in (starts or {}).items():
        data["robots"][rid]["start"] = list(pose)
    nodes = data.setdefault("nodes", {})
    for name in ["sim", *plan.team.robots, *(f"vision-{c}" for c in plan.team.cameras)]:
        nodes.setdefault(name, {})["restart"] = "never"  # a restarted node would break the episode's lockstep
    return parse_team(data, plan.team.source)


def _launch(team: Team, run_dir: Path, imitator: str, expected: int, sim_seconds: float, params: ExperimentParams,
            progress: Progress) -> _Evaluator:
    """Run one generated team to its end, listening as the evaluator; what it heard."""
    from ...runtime.launcher import Launcher

    problems = team.check()
    if problems:
        raise ExperimentError("the generated team does not load: " + "; ".join(str(p) for p in problems))
    launcher = Launcher(team, run_dir, quiet=True)
    launcher.start()
    ev: _Evaluator | None = None
    result = None
    try:
        ev = _Evaluator(team.name, imitator, launcher.endpoint)
        deadline = time.monotonic() + params.launch_slack + params.launch_wall_factor * sim_seconds
        cur: dict[int, EpisodeEvent] = {}
        while result is None:
            result = launcher.poll()
            for e in ev.drain():
                if e.event == "start":
                    cur[e.episode] = e
                elif e.event in OUTCOMES:
                    progress.episode(e.robot or "everyone", e.event, float(e.detail.get("episode_t", 0.0)))
            if result is None and time.monotonic() > deadline:
                launcher.request_stop(f"the experiment's wall-time bound for this phase passed; logs: {run_dir}")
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


def _mp_records(ev: _Evaluator, plan: Plan, agent_of: Callable[[str], str], every: int) -> list[EpisodeRecord]:
    """Evaluation records from what the evaluator heard: outcomes from the sim's events, paths from truth."""
    out = []
    for e in ev.episodes():
        robot = e["robot"]
        start = e["robots"].get(robot, [0.0, 0.0, 0.0])
        rows = ev.window(ev.truth, e["t0"], e["t1"])[::every]
        traj = tuple(TrajectoryPoint(t - e["t0"], *poses[robot], bx, by) for t, poses, bx, by in rows
                     if robot in poses)
        out.append(EpisodeRecord(agent_of(robot), int(e["seed"]), Start(tuple(start), tuple(e["ball"])),
                                 e["outcome"], e["time"], traj, body=plan.bodies.get(robot, "")))
    return out


def _mp_watched(ev: _Evaluator, plan: Plan) -> list[Watched]:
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


def _seed_multi_process(plan: Plan, params: ExperimentParams, seed: int, rec: PrimitiveRecognizer, model: Path,
                        folder: Path, progress: Progress, ck: "Checkpoints") -> SeedOutcome:
    here = folder / f"seed-{seed}"
    here.mkdir(parents=True, exist_ok=True)
    state = ck.state.resolve()
    demos = plan.demonstrators
    t0 = time.monotonic()
    demo = ck.demonstrations()
    if demo is None:
        if state.exists():
            state.unlink()  # every seed learns from scratch
        if plan.together:
            n = params.demo_episodes
            team = _mp_team(plan, rotation=(), count=n, seed=params.demo_seed(seed), state=state,
                            model=model.resolve(), learn=True, starts={plan.imitator: plan.parked()})
        else:
            n = params.demo_episodes * len(demos)
            team = _mp_team(plan, rotation=demos, count=n, seed=params.demo_seed(seed), state=state,
                            model=model.resolve(), learn=True)
        progress.begin(f"seed {seed}: demonstrations, launched team "
                       f"({'all at once' if plan.together else 'one at a time'})", n)
        ev = _launch(team, here / "demonstrations", plan.imitator, n, n * plan.time_limit, params, progress)
        if not state.exists():
            raise ExperimentError(f"the imitator saved no learned state at {state}; see {here / 'demonstrations'}")
        ck.save_demonstrations(None, _mp_watched(ev, plan), list(ev.lp), seconds=time.monotonic() - t0)
        demo = ck.demonstrations()
        assert demo is not None
    else:
        progress.skip(len(demo[0]), f"seed {seed}: demonstrations", ck.path("demonstrations"))
    watched, lp_history = demo
    t1 = time.monotonic()
    # evaluation: the imitator and every demonstrator, in rotation on the same seeds, learning frozen
    part = ck.load("eval-launch")
    rotation = (plan.imitator, *demos)
    n = params.eval_episodes * len(rotation)
    if part is None:
        team = _mp_team(plan, rotation=rotation, count=n, seed=params.eval_seed(seed), state=state,
                        model=model.resolve(), learn=False)
        progress.begin(f"seed {seed}: evaluation of the imitator and every demonstrator, launched team", n)
        ev = _launch(team, here / "evaluation", plan.imitator, n, n * plan.time_limit, params, progress)
        recs = _mp_records(ev, plan, lambda r: "imitator" if r == plan.imitator else r, params.trajectory_every)
        part = {"records": [r.to_dict(with_trajectory=True) for r in recs], "seconds": time.monotonic() - t1}
        ck.save("eval-launch", part)
    else:
        progress.skip(n, f"seed {seed}: evaluation of the imitator and every demonstrator", ck.path("eval-launch"))
    records = [EpisodeRecord.from_dict(r) for r in part["records"]]
    modes = {a: "multi-process" for a in rotation}
    modes["imitator"] = modes.pop(plan.imitator)
    t2 = time.monotonic()
    best = best_demonstrator(watched, demos)
    more, bmodes, _, _ = _evaluate_parts(plan, params, seed, ck, progress,
                                         _baseline_parts(plan, params, seed, rec, ck, watched, best))
    t3 = time.monotonic()
    drawn = sum(r.agent in demos for r in records)
    return SeedOutcome(seed, records + more, {**modes, **bmodes}, watched, ck.learning(plan, rec), lp_history,
                       training_from(watched, plan.field, params.baseline), best,
                       {"demonstrations": t1 - t0, "evaluation": t2 - t1, "baselines": t3 - t2}, pinned=0, drawn=drawn)


# ====================================================================== the whole protocol


def _episode_total(plan: Plan, params: ExperimentParams) -> int:
    demo = params.demo_episodes * (1 if plan.together else len(plan.demonstrators))
    return len(params.seeds) * (demo + params.eval_episodes * (1 + len(plan.demonstrators) + len(params.baselines)))


def run_key(plan: Plan, params: ExperimentParams, model: str) -> str:
    """What a finished seed's figures depend on (team file, self-model, every setting but the seed list and the
    folder): a seed is resumed only when its key matches."""
    fields = {k: v for k, v in params_to_dict(params).items() if k not in ("seeds", "out", "lp_history_seed")}
    blob = {"version": OUTCOME_VERSION, "team": plan.team.raw, "model": model, "params": fields,
            "together": plan.together}
    return hashlib.sha1(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()[:16]


def save_outcome(path: Path, key: str, summary: SeedSummary) -> None:
    """Write a finished seed (atomically: a stopped run never leaves half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, json.dumps({"version": OUTCOME_VERSION, "key": key, "seed": summary.to_dict()}))


def load_outcome(path: Path, key: str) -> SeedSummary | None:
    """A finished seed of the same run (same key), else None (missing, another run's, or unreadable)."""
    try:
        data = json.loads(path.read_text())
        if data.get("version") != OUTCOME_VERSION or data.get("key") != key:
            return None
        return SeedSummary.from_dict(data["seed"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def run_experiment(team: Team, params: ExperimentParams = ExperimentParams(), *,
                   out: Callable[[str], None] | None = print, folder: str | Path | None = None,
                   progress: Progress | None = None) -> ExperimentResults:
    """Run the protocol (module docstring) on `team`; every figure, ready for :func:`write_experiment`.

    `folder` holds what the phases write (multi-process: each launch's logs and the imitator's state).
    `progress` (made here if not given) keeps every finished episode, for a summary if the run is stopped.
    """
    plan = plan_team(team, params)
    folder = Path(folder or params.out or default_folder(team, params))
    if progress is None:
        progress = Progress(0, out)
    progress.total = max(1, _episode_total(plan, params))
    progress.say(f"team {team.name}: imitator {plan.imitator} ({plan.body}); demonstrators "
                 f"{', '.join(f'{d} ({plan.bodies[d]}, {plan.skills[d]})' for d in plan.demonstrators)}; "
                 f"{params.mode}{', truth poses' if params.truth else ''}; seeds {list(params.seeds)}; "
                 f"K={params.demo_episodes}, E={params.eval_episodes}, {plan.time_limit:g} s per episode")
    t0 = time.monotonic()
    rec, model, source = self_model(plan, params, progress.say)
    progress.say(f"self-model: {source}")
    key = run_key(plan, params, self_model_key(plan)[1] if not params.self_model else str(model))
    done: list[SeedSummary] = []
    for seed in params.seeds:
        path = folder / f"seed-{seed}" / "outcome.json"
        summary = load_outcome(path, key)
        if summary is not None:
            progress.skip(_episode_total(plan, params) // len(params.seeds), f"seed {seed}", path)
        else:
            ck = Checkpoints(folder, seed, key)
            if params.in_process:
                outcome = _seed_in_process(plan, params, seed, rec, progress, ck)
            else:
                outcome = _seed_multi_process(plan, params, seed, rec, model, folder, progress, ck)
            summary = SeedSummary.of(outcome, plan, params)
            save_outcome(path, key, summary)
        done.append(summary)
    results = combine(plan, params, done, self_model_source=source)
    results.extra["wall_seconds"] = round(time.monotonic() - t0, 1)
    return results


def combine(plan: Plan, params: ExperimentParams, seeds: Sequence[SeedSummary], *,
            self_model_source: str = "") -> ExperimentResults:
    """Fold every seed into the report's results: stats, LPs, recognition, goals and what each row is."""
    demos = list(plan.demonstrators)
    order = ["imitator", *demos, *params.baselines]
    records = sorted((r for o in seeds for r in o.records), key=lambda r: order.index(r.agent)
                     if r.agent in order else len(order))
    roles = {"imitator": "imitator", **{d: "demonstrator" for d in demos}, **{b: "baseline" for b in params.baselines}}
    shown = next((o for o in seeds if o.seed == params.lp_history_seed), seeds[0])
    lp = {d: float(statistics.fmean(o.lp.get(d, 0.0) for o in seeds)) for d in demos}
    history: dict[str, list[tuple[float, float]]] = {d: [] for d in demos}
    for t, values in shown.lp_history:
        for d, v in values.items():
            if d in history:
                history[d].append((t, v))
    acc: dict[str, float] = {}
    for d in demos:
        rates = [o.summary["accuracy"][d]["rate"] for o in seeds
                 if d in o.summary["accuracy"] and o.summary["accuracy"][d]["rate"] is not None]
        if rates:
            acc[d] = float(statistics.fmean(rates))
    recognition = confusion_by_body([p for o in seeds for p in o.pairs], params.metrics)
    stats = ExperimentResults.from_records(params.mode, records).agents
    low = [d for d in demos if plan.skills[d] in LOW_LP_SKILLS]
    goals = experiment_goals(stats, demos, lp, low_lp=low)
    goals += _seed_goals(plan, seeds, low)
    modes: dict[str, str] = {}
    for o in seeds:
        modes.update(o.modes)
    gaps: dict[str, Any] = {"by": {}}
    for o in seeds:
        for k, v in o.summary["gaps"].items():
            if k == "by":
                for m, n in v.items():
                    gaps["by"][m] = gaps["by"].get(m, 0) + int(n)
            else:
                gaps[k] = gaps.get(k, 0) + int(v)
    demo_stats = {}
    for d in demos:
        recs = [EpisodeRecord(d, s, Start((0.0, 0.0, 0.0), (0.0, 0.0)), outcome, t)
                for o in seeds for robot, s, outcome, t in o.demonstrations if robot in (d, "")]
        demo_stats[d] = agent_stats(recs).to_dict()
    per_seed = {str(o.seed): {
        "lp": {d: round(v, 4) for d, v in o.lp.items()},
        "ranking": Ranking(o.lp).order(),
        "repertoire": [e.name for e in o.kept() if e.source != "self"],
        "candidates": [e.name for e in o.repertoire if e.model == CANDIDATE_MODEL],
        "loops_in_main_repertoire": list(o.loops),
        "imitator": agent_stats(r for r in o.records if r.agent == "imitator").to_dict(),
        "best_demonstrator": o.best_demonstrator,
        "bc_samples": o.bc_samples,
        "mimic_demonstrations": dict(o.mimic_demonstrations),
        "gaps": o.summary["gaps"],
        "wall_seconds": {k: round(v, 1) for k, v in o.seconds.items()},
    } for o in seeds}
    extra = {
        "experiment_seeds": [o.seed for o in seeds], "demo_episodes": params.demo_episodes,
        "eval_episodes": params.eval_episodes, "time_limit": plan.time_limit, "together": plan.together,
        "truth": params.truth, "self_model": self_model_source, "modes": modes,
        "starts": {"pinned": sum(o.pinned for o in seeds), "drawn": sum(o.drawn for o in seeds),
                   **start_offsets(records),
                   "note": ("demonstrators placed exactly at the imitator's starts" if params.in_process else
                            "demonstrators placed by the sim from the same seeds (same draw for their body)")},
        "gaps": gaps, "demonstrations": demo_stats, "per_seed": per_seed, "shown_seed": shown.seed,
        "recognition_labels": "true labels: each demonstrator's own command at the piece's midpoint, in the "
                              "imitator's vocabulary (gap: a primitive its body cannot do; idle: no command)",
    }
    return ExperimentResults(mode=params.mode, seeds=sorted({r.seed for r in records}), agents=stats, lp=lp,
                             repertoire=shown.kept(), roles=roles, lp_history=history,
                             prediction_accuracy=acc, recognition=recognition, goals=goals, episodes=records,
                             team=plan.team.name, extra=extra)


def start_offsets(records: Sequence[EpisodeRecord], reference: str = "imitator") -> dict[str, float]:
    """How far every agent's starts were from the reference agent's start of the same seed (m): 0 = the same."""
    ref = {r.seed: r.start for r in records if r.agent == reference}
    robot = ball = 0.0
    for r in records:
        s = ref.get(r.seed)
        if s is None:
            continue
        robot = max(robot, math.hypot(r.start.robot[0] - s.robot[0], r.start.robot[1] - s.robot[1]))
        ball = max(ball, math.hypot(r.start.ball[0] - s.ball[0], r.start.ball[1] - s.ball[1]))
    return {"max_robot_offset_m": round(robot, 4), "max_ball_offset_m": round(ball, 4)}


def _seed_goals(plan: Plan, seeds: Sequence[SeedSummary], low: Sequence[str]) -> list[GoalCheck]:
    out = []
    if low and len(plan.demonstrators) > len(low):
        held = [o.seed for o in seeds if set(Ranking(o.lp).lowest(len(low))) == set(low)]
        out.append(GoalCheck(f"{' and '.join(low)} end with the lowest LPs in every seed", float(len(held)),
                             float(len(seeds)), len(held) == len(seeds), f"held in seeds {held or 'none'}"))
    loopers = [d for d in plan.demonstrators if plan.skills[d] in LOOP_SKILLS]
    if loopers:
        n = sum(bool(o.loops) for o in seeds)
        out.append(GoalCheck(f"{', '.join(loopers)}'s loop never enters the main repertoire", float(n), 0.0, n == 0,
                             "seeds with a loop: " + (", ".join(f"{o.seed} ({', '.join(o.loops)})" for o in seeds
                                                               if o.loops) or "none")))
    return out


# ====================================================================== the report


def default_folder(team: Team, params: ExperimentParams) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"experiment-{team.name}-{params.mode}{'-truth' if params.truth else ''}-{stamp}"


def write_experiment(results: ExperimentResults, folder: str | Path,
                     params: ExperimentParams = ExperimentParams()) -> ReportFiles:
    """The report (report.write_report), then what the table alone does not say: how each row was produced."""
    files = write_report(results, folder, params.report)
    modes = results.extra.get("modes", {})
    lines = ["", "## How each row was produced", "",
             f"Headline figures: the **{results.mode}** run{' on truth poses' if results.extra.get('truth') else ''}."
             f" Self-model: {results.extra.get('self_model', '?')}.", "", "| agent | mode |", "|---|---|"]
    lines += [f"| {a} | {modes.get(a, results.mode)} |" for a in results.agents]
    st = results.extra.get("starts", {})
    lines += ["", f"Starts: every agent played the same evaluation seeds; {st.get('note', '')}: robot starts at "
                  f"most {st.get('max_robot_offset_m', 0.0) * 100:.1f} cm and ball starts at most "
                  f"{st.get('max_ball_offset_m', 0.0) * 100:.1f} cm from the imitator's.",
              f"Demonstrations: K = {results.extra.get('demo_episodes')} per demonstrator"
              f"{' (all at once on one ball)' if results.extra.get('together') else ' (one at a time)'}, "
              f"E = {results.extra.get('eval_episodes')} evaluation starts per seed, experiment seeds "
              f"{results.extra.get('experiment_seeds')}, {results.extra.get('time_limit')} s per episode.", ""]
    g = results.extra.get("gaps", {})
    if g:
        by = ", ".join(f"{k} {v}" for k, v in sorted(g.get("by", {}).items())) or "none"
        rest = ", ".join(f"{k} {v}" for k, v in g.items() if k not in ("seen", "bridged", "unbridged", "by"))
        lines.append(f"Gaps in the recognised streams (the learner's count): {g.get('seen', 0)} seen, "
                     f"{g.get('bridged', 0)} bridged (by {by}), {g.get('unbridged', 0)} left unbridged"
                     f"{'; ' + rest if rest else ''}.")
    lines += ["", "| seed | LP ranking | loops in main repertoire | imitator | main repertoire |", "|---|---|---|---|---|"]
    for s, row in results.extra.get("per_seed", {}).items():
        im = row["imitator"]
        lines.append(f"| {s} | {' > '.join(row['ranking'])} | {', '.join(row['loops_in_main_repertoire']) or 'none'}"
                     f" | {im['goals']}/{im['episodes']} | {len(row['repertoire'])} behaviours |")
    with files.markdown.open("a") as fh:
        fh.write("\n".join(lines) + "\n")
    return files


def table(results: ExperimentResults) -> str:
    """The agents table and the goals, as the terminal shows them at the end."""
    from .report import markdown

    text = markdown(results)
    keep, skip = [], False
    for line in text.splitlines():
        if line.startswith("## "):
            skip = not line.startswith("## Goals")
        if not skip:
            keep.append(line)
    return "\n".join(keep)


# ====================================================================== command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="protege experiment",
                                description="Watch, learn, play, compare against every baseline, report "
                                            "(docs/experiment.md).")
    p.add_argument("team_file")
    p.add_argument("--in-process", action="store_true", help="one process (the runner) instead of the launched team")
    p.add_argument("--truth", action="store_true", help="everything on truth poses (with --in-process: fast sweeps)")
    p.add_argument("--quick", action="store_true", help=f"a short run: {QUICK}")
    p.add_argument("--seeds", help="experiment seeds, e.g. 1,2,3 (default: 1..5)")
    p.add_argument("--demos", type=int, help="K: demonstration episodes per demonstrator")
    p.add_argument("--evals", type=int, help="E: evaluation starts per seed")
    p.add_argument("--time-limit", type=float, help="s per episode (default: the team file's)")
    p.add_argument("--together", action="store_true", default=None,
                   help="every demonstrator at once on one ball (default: the team file's rotation decides)")
    p.add_argument("--baselines", help=f"comma-separated subset of {','.join(BASELINE_NAMES)}")
    p.add_argument("--self-model", help="a recogniser file to use as is (default: a matching saved one, or observe)")
    p.add_argument("--out", help="report folder (default: runs/experiment-<team>-<mode>-<time>)")
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a team-file field")
    return p


def params_from_args(args: argparse.Namespace) -> ExperimentParams:
    kw: dict[str, Any] = dict(QUICK) if args.quick else {}
    if args.seeds:
        kw["seeds"] = tuple(int(s) for s in args.seeds.split(",") if s.strip())
    for flag, name in (("demos", "demo_episodes"), ("evals", "eval_episodes"), ("time_limit", "time_limit"),
                       ("self_model", "self_model"), ("out", "out")):
        if getattr(args, flag) is not None:
            kw[name] = getattr(args, flag)
    if args.baselines is not None:
        kw["baselines"] = tuple(b for b in args.baselines.split(",") if b.strip())
    return ExperimentParams(in_process=args.in_process, truth=args.truth, together=args.together, **kw)


def main(argv: Sequence[str] | None = None) -> int:
    """``protege experiment``: exit 0 with the report written, 1 when a phase failed, 2 for bad arguments."""
    args = build_parser().parse_args(argv)
    try:
        params = params_from_args(args)
        team = load_team(args.team_file, args.set or [])
        problems = team.check()
        if problems:
            for pr in problems:
                print(f"protege experiment: {pr}", file=sys.stderr)
            return 2
    except (ConfigError, ValueError) as exc:
        print(f"protege experiment: {exc}", file=sys.stderr)
        return 2
    folder = Path(params.out) if params.out else default_folder(team, params)
    progress = Progress(0)
    try:
        results = run_experiment(team, params, folder=folder, progress=progress)
    except ExperimentError as exc:
        print(f"protege experiment: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\nprotege experiment: interrupted", file=sys.stderr)
        argv_list = list(sys.argv[1:] if argv is None else argv)
        again = shlex.join(["protege", "experiment", *argv_list] + ([] if params.out else ["--out", str(folder)]))
        _, lines = write_summary(folder, "interrupted", progress, command=again)
        print("\n".join(lines))
        return 130
    files = write_experiment(results, folder, params)
    print()
    print(table(results))
    write_summary(folder, "complete", progress,
                  report={"markdown": str(files.markdown), "results": str(files.folder / "results.json"),
                          "pictures": ", ".join(str(p) for p in files.pictures)})
    print(f"\nreport: {files.markdown} (results.json, pictures: "
          f"{', '.join(p.name for p in files.pictures)}) in {files.folder}; summary: {folder / SUMMARY_NAME}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

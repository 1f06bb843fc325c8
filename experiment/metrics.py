"""The experiment's figures, computed from plain per-episode records (pure: no sim, no zenoh).

Whoever runs episodes (the in-process runner or the launched team's evaluator)
turns each one into an :class:`EpisodeRecord`; this module folds them into
per-agent :class:`AgentStats` (success rate with its 95 % Wilson interval, time
to goal over every start with a miss counted as never beside the successful-only
median, own goals, path length, why the misses missed), compares agents on the
starts they share (:func:`paired`), scores recognition against the
demonstrators' own command logs (:class:`Confusion`, per body) and measures the
gap fraction. Every result is a frozen dataclass with ``to_dict()`` giving
JSON-able values, so the report can write it as is.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

from .stats import Paired, all_starts_times, mcnemar, sign_test, wilson

#: What can end an episode (the referee's event kinds).
OUTCOMES: tuple[str, ...] = ("goal", "own_goal", "timeout")

#: The recogniser's label for motion none of the imitator's primitives explains.
GAP_LABEL = "gap"


@dataclass(frozen=True)
class MetricsParams:
    """Defaults of the figures (one place, so a report can say what it used)."""

    gap_label: str = GAP_LABEL  # the recognised label counted by gap_fraction
    ignore_true_labels: tuple[str, ...] = ()  # true labels left out of recognition accuracy (e.g. "idle")


@dataclass(frozen=True)
class Start:
    """Where an episode started: the playing robot's pose and the ball (field metres, rad)."""

    robot: tuple[float, float, float]
    ball: tuple[float, float]

    def to_dict(self) -> dict[str, list[float]]:
        return {"robot": [float(v) for v in self.robot], "ball": [float(v) for v in self.ball]}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Start":
        rx, ry, rt = (float(v) for v in data["robot"])
        bx, by = (float(v) for v in data["ball"])
        return cls((rx, ry, rt), (bx, by))


@dataclass(frozen=True)
class TrajectoryPoint:
    """One sample of an episode: time since its start, the playing robot's pose and the ball."""

    t: float
    x: float
    y: float
    theta: float
    ball_x: float
    ball_y: float

    def to_list(self) -> list[float]:
        return [self.t, self.x, self.y, self.theta, self.ball_x, self.ball_y]


@dataclass(frozen=True)
class EpisodeRecord:
    """One episode of one agent, as the evaluator saw it (ground truth is allowed here).

    ``path_length`` may be left None: it is then measured from the trajectory.
    """

    agent: str
    seed: int
    start: Start
    outcome: str  # one of OUTCOMES
    time: float  # s of episode time until the outcome
    trajectory: tuple[TrajectoryPoint, ...] = ()
    path_length: float | None = None  # m the robot travelled
    body: str = ""
    mode: str = ""  # how it was played: "in-process, vision", "launched, vision", "... truth" (one table, one mode)
    limit: float = 0.0  # s, the episode's time limit (a miss counts as this in the capped mean)
    cause: str = ""  # why it missed (failure_cause); "" for a goal

    def __post_init__(self) -> None:
        if self.outcome not in OUTCOMES:
            raise ValueError(f"episode of {self.agent!r}: outcome {self.outcome!r} is not one of {', '.join(OUTCOMES)}")
        if not math.isfinite(self.time) or self.time < 0:
            raise ValueError(f"episode of {self.agent!r}: time {self.time!r} must be a finite number >= 0")

    @property
    def travelled(self) -> float:
        """Metres the robot travelled: the recorded figure, else measured from the trajectory."""
        if self.path_length is not None:
            return float(self.path_length)
        return path_length(self.trajectory)

    def to_dict(self, with_trajectory: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {"agent": self.agent, "seed": int(self.seed), "start": self.start.to_dict(),
                               "outcome": self.outcome, "time": float(self.time),
                               "path_length": float(self.travelled), "body": self.body, "mode": self.mode,
                               "limit": float(self.limit), "cause": self.cause}
        if with_trajectory:
            out["trajectory"] = [p.to_list() for p in self.trajectory]
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "EpisodeRecord":
        traj = tuple(TrajectoryPoint(*(float(v) for v in row)) for row in data.get("trajectory", ()))
        pl = data.get("path_length")
        return cls(agent=str(data["agent"]), seed=int(data["seed"]), start=Start.from_dict(data["start"]),
                   outcome=str(data["outcome"]), time=float(data["time"]), trajectory=traj,
                   path_length=None if pl is None else float(pl), body=str(data.get("body", "")),
                   mode=str(data.get("mode", "")), limit=float(data.get("limit", 0.0)),
                   cause=str(data.get("cause", "")))


def path_length(trajectory: Sequence[TrajectoryPoint]) -> float:
    """Sum of the straight steps between consecutive robot positions (m)."""
    total = 0.0
    for a, b in zip(trajectory, trajectory[1:]):
        total += math.hypot(b.x - a.x, b.y - a.y)
    return total


@dataclass(frozen=True)
class AgentStats:
    """One agent's results over its episodes.

    ``median_time_all`` and ``mean_time_capped`` count every start (a miss is never / the limit); the
    ``*_time_to_goal`` figures are over successful episodes only (survivorship: shown beside, labelled).
    """

    episodes: int
    goals: int
    success_rate: float
    median_time_to_goal: float | None
    mean_time_to_goal: float | None
    own_goals: int
    path_length: float | None  # mean metres travelled per episode (None without episodes)
    timeouts: int = 0
    success_low: float = 0.0  # 95 % Wilson interval of the success rate
    success_high: float = 1.0
    median_time_all: float | None = None  # over every start, a miss = never (None unless more than half scored)
    mean_time_capped: float | None = None  # mean of min(time, limit) over every start
    causes: dict[str, int] = field(default_factory=dict)  # why the misses missed (failure_cause), counted

    def to_dict(self) -> dict[str, Any]:
        return {"episodes": self.episodes, "goals": self.goals, "success_rate": self.success_rate,
                "success_interval": [self.success_low, self.success_high],
                "median_time_all_starts": self.median_time_all, "mean_time_capped": self.mean_time_capped,
                "median_time_to_goal": self.median_time_to_goal, "mean_time_to_goal": self.mean_time_to_goal,
                "own_goals": self.own_goals, "path_length": self.path_length, "timeouts": self.timeouts,
                "causes": dict(self.causes)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "AgentStats":
        def opt(key: str) -> float | None:
            v = data.get(key)
            return None if v is None else float(v)

        low, high = data.get("success_interval", (0.0, 1.0))
        return cls(episodes=int(data["episodes"]), goals=int(data["goals"]),
                   success_rate=float(data["success_rate"]), median_time_to_goal=opt("median_time_to_goal"),
                   mean_time_to_goal=opt("mean_time_to_goal"), own_goals=int(data["own_goals"]),
                   path_length=opt("path_length"), timeouts=int(data.get("timeouts", 0)), success_low=float(low),
                   success_high=float(high), median_time_all=opt("median_time_all_starts"),
                   mean_time_capped=opt("mean_time_capped"),
                   causes={str(k): int(v) for k, v in (data.get("causes") or {}).items()})


def agent_stats(records: Iterable[EpisodeRecord]) -> AgentStats:
    """Fold one agent's episodes into its figures (a record without its limit counts the longest time seen)."""
    recs = list(records)
    goal_times = [r.time for r in recs if r.outcome == "goal"]
    n = len(recs)
    limit = max([r.limit for r in recs] + [r.time for r in recs] + [0.0])
    times = all_starts_times([r.time for r in recs], [r.outcome == "goal" for r in recs], limit)
    low, high = wilson(len(goal_times), n)
    causes: dict[str, int] = {}
    for r in recs:
        if r.outcome != "goal":
            key = r.cause or r.outcome
            causes[key] = causes.get(key, 0) + 1
    return AgentStats(
        episodes=n,
        goals=len(goal_times),
        success_rate=len(goal_times) / n if n else 0.0,
        median_time_to_goal=float(statistics.median(goal_times)) if goal_times else None,
        mean_time_to_goal=float(statistics.fmean(goal_times)) if goal_times else None,
        own_goals=sum(r.outcome == "own_goal" for r in recs),
        path_length=float(statistics.fmean(r.travelled for r in recs)) if recs else None,
        timeouts=sum(r.outcome == "timeout" for r in recs),
        success_low=low, success_high=high, median_time_all=times.median_all, mean_time_capped=times.mean_capped,
        causes=dict(sorted(causes.items(), key=lambda kv: (-kv[1], kv[0]))),
    )


def stats_by_agent(records: Iterable[EpisodeRecord]) -> dict[str, AgentStats]:
    """Per-agent figures, agents in the order they first appear."""
    grouped: dict[str, list[EpisodeRecord]] = {}
    for r in records:
        grouped.setdefault(r.agent, []).append(r)
    return {agent: agent_stats(recs) for agent, recs in grouped.items()}


@dataclass(frozen=True)
class Comparison:
    """Agent A against agent B on the starts both played: success (McNemar) and time (sign test)."""

    a: str
    b: str
    success: Paired
    time: Paired

    def to_dict(self) -> dict[str, Any]:
        return {"a": self.a, "b": self.b, "success": self.success.to_dict(), "time": self.time.to_dict(),
                "success_verdict": self.success.verdict(self.a, self.b),
                "time_verdict": self.time.verdict(self.a, self.b)}


def paired(records: Sequence[EpisodeRecord], a: str, b: str) -> Comparison | None:
    """A against B on the (seed) starts both played (None when they share none); a miss is slower than a goal."""
    mine = {r.seed: r for r in records if r.agent == a}
    theirs = {r.seed: r for r in records if r.agent == b}
    shared = sorted(set(mine) & set(theirs))
    if not shared:
        return None
    ra, rb = [mine[s] for s in shared], [theirs[s] for s in shared]
    time = lambda r: r.time if r.outcome == "goal" else math.inf  # noqa: E731
    return Comparison(a, b, mcnemar([r.outcome == "goal" for r in ra], [r.outcome == "goal" for r in rb]),
                      sign_test([time(r) for r in ra], [time(r) for r in rb]))


# ---------------------------------------------------------------- why an episode failed

#: Failure causes, in the order they are tested (the first that fits names the miss). Where the ball ended comes
#: before "stalled": a robot that stopped against a ball in a corner missed because of the corner.
CAUSES: tuple[str, ...] = ("own_goal", "ball_in_corner", "ball_at_wall", "stalled", "ball_unseen", "elsewhere")


@dataclass(frozen=True)
class CauseParams:
    """What each failure cause means (m, s)."""

    wall: float = 0.10  # the ball within this of a side or end wall is "at the wall"
    stall_seconds: float = 10.0  # the robot moved less than stall_distance over the last this many seconds ...
    stall_distance: float = 0.05  # ... is "stalled"
    unseen_fraction: float = 0.5  # the camera saw no ball in more than this fraction of the last unseen_seconds
    unseen_seconds: float = 5.0


def failure_cause(record: EpisodeRecord, half_length: float, half_width: float,
                  ball_seen: Sequence[float] | None = None, frame_period: float = 1.0 / 30.0,
                  params: CauseParams = CauseParams()) -> str:
    """Why an episode that did not score missed (see :data:`CAUSES`), from its truth trajectory and the times
    (since the episode's start) at which vision saw the ball (None: not known, on truth); "" for a goal."""
    if record.outcome == "goal":
        return ""
    if record.outcome == "own_goal":
        return "own_goal"
    traj = record.trajectory
    if not traj:
        return "elsewhere"
    end = traj[-1]
    near_end = abs(end.ball_x) > half_length - params.wall
    near_side = abs(end.ball_y) > half_width - params.wall
    if near_end and near_side:
        return "ball_in_corner"
    if near_end or near_side:
        return "ball_at_wall"
    recent = [p for p in traj if p.t >= end.t - params.stall_seconds]
    if end.t >= params.stall_seconds and recent and max(
            math.hypot(p.x - recent[0].x, p.y - recent[0].y) for p in recent) < params.stall_distance:
        return "stalled"
    if ball_seen is not None:
        window = [t for t in ball_seen if t >= end.t - params.unseen_seconds]
        frames = params.unseen_seconds / frame_period
        if len(window) < (1.0 - params.unseen_fraction) * frames:
            return "ball_unseen"
    return "elsewhere"


# ---------------------------------------------------------------- recognition


@dataclass(frozen=True)
class LabelPair:
    """One recognised piece (or frame) beside the label the demonstrator's command log gives it."""

    body: str
    recognised: str
    true: str
    demonstrator: str = ""


@dataclass(frozen=True)
class Confusion:
    """Recognition against truth for one body: rows are true labels, columns recognised labels."""

    body: str
    true_labels: tuple[str, ...]
    recognised_labels: tuple[str, ...]
    counts: tuple[tuple[int, ...], ...]
    accuracy: float | None  # share of pairs whose recognised label equals the true one (None without pairs)
    gap_fraction: float | None  # share of pairs recognised as a gap
    pairs: int = 0

    def count(self, true: str, recognised: str) -> int:
        return self.counts[self.true_labels.index(true)][self.recognised_labels.index(recognised)]

    def to_dict(self) -> dict[str, Any]:
        return {"body": self.body, "true_labels": list(self.true_labels),
                "recognised_labels": list(self.recognised_labels), "counts": [list(r) for r in self.counts],
                "accuracy": self.accuracy, "gap_fraction": self.gap_fraction, "pairs": self.pairs}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Confusion":
        return cls(body=str(data["body"]), true_labels=tuple(data["true_labels"]),
                   recognised_labels=tuple(data["recognised_labels"]),
                   counts=tuple(tuple(int(c) for c in row) for row in data["counts"]),
                   accuracy=None if data.get("accuracy") is None else float(data["accuracy"]),
                   gap_fraction=None if data.get("gap_fraction") is None else float(data["gap_fraction"]),
                   pairs=int(data.get("pairs", 0)))


def confusion(body: str, pairs: Iterable[LabelPair], params: MetricsParams = MetricsParams()) -> Confusion:
    """The confusion matrix, accuracy and gap fraction of one body's pairs (others are ignored)."""
    mine = [p for p in pairs if p.body == body and p.true not in params.ignore_true_labels]
    true_labels = tuple(sorted({p.true for p in mine}))
    rec_labels = tuple(sorted({p.recognised for p in mine} | set(true_labels)))
    ti = {lab: i for i, lab in enumerate(true_labels)}
    ri = {lab: i for i, lab in enumerate(rec_labels)}
    grid = [[0] * len(rec_labels) for _ in true_labels]
    for p in mine:
        grid[ti[p.true]][ri[p.recognised]] += 1
    n = len(mine)
    return Confusion(
        body=body, true_labels=true_labels, recognised_labels=rec_labels,
        counts=tuple(tuple(row) for row in grid),
        accuracy=sum(p.recognised == p.true for p in mine) / n if n else None,
        gap_fraction=gap_fraction([p.recognised for p in mine], params.gap_label) if n else None,
        pairs=n,
    )


def confusion_by_body(pairs: Iterable[LabelPair], params: MetricsParams = MetricsParams()) -> dict[str, Confusion]:
    """One :class:`Confusion` per body seen in `pairs`, bodies in order of first appearance."""
    items = list(pairs)
    bodies = list(dict.fromkeys(p.body for p in items))
    return {b: confusion(b, items, params) for b in bodies}


def gap_fraction(recognised: Sequence[str], gap_label: str = GAP_LABEL) -> float:
    """Share of recognised labels (pieces or frames) that are gaps; 0.0 for none at all."""
    return sum(lab == gap_label for lab in recognised) / len(recognised) if recognised else 0.0


# ---------------------------------------------------------------- goals of the experiment


@dataclass(frozen=True)
class GoalCheck:
    """One goal of the experiment with its measured value and target, and whether it was met."""

    name: str
    measured: float | None
    target: float | None
    met: bool
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "measured": self.measured, "target": self.target, "met": bool(self.met),
                "detail": self.detail}


@dataclass(frozen=True)
class Ranking:
    """Final learning preference per demonstrator, highest first."""

    lp: Mapping[str, float] = field(default_factory=dict)

    def order(self) -> list[str]:
        return sorted(self.lp, key=lambda k: (-self.lp[k], k))

    def lowest(self, n: int) -> list[str]:
        return self.order()[-n:] if n > 0 else []


def best_agent(stats: Mapping[str, AgentStats], among: Iterable[str]) -> str | None:
    """The agent with the highest success rate, ties broken by the shorter median time to goal."""
    names = [a for a in among if a in stats]
    if not names:
        return None

    def key(a: str) -> tuple[float, float, str]:
        s = stats[a]
        med = s.median_time_to_goal if s.median_time_to_goal is not None else math.inf
        return (-s.success_rate, med, a)

    return min(names, key=key)

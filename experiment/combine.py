"""Folding every seed's parts into the report's results: stats, paired comparisons, LPs, recognition, why the
misses missed, what decided, and the goals.

One table, one mode: every row must have been played the same way (the oracle's row alone on truth, marked);
:func:`check_one_mode` refuses a mix.
"""

from __future__ import annotations

import math
import statistics
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..agents.imitator.learning import LearningPart, effects_from
from ..agents.imitator.store import learning_part
from ..agents.recognition.evaluation import PRIMITIVE_MAP, imitator_label
from ..agents.recognition.recognizer import PrimitiveRecognizer
from .checkpoints import Demonstrations, Watched
from .metrics import (
    AgentStats, EpisodeRecord, GoalCheck, LabelPair, Ranking, Start, agent_stats, confusion_by_body, paired,
)
from .params import ExperimentError, ExperimentParams, seed_role
from .parts import best_demonstrator, training_from
from .plan import Plan
from .report import ExperimentResults, RepertoireEntry

#: Skills whose demonstrator should end with the lowest LPs, and skills that drive pointless loops.
LOW_LP_SKILLS: tuple[str, ...] = ("saboteur", "clumsy")
LOOP_SKILLS: tuple[str, ...] = ("looping",)
EXPERT_SKILLS: tuple[str, ...] = ("expert",)
#: The repertoire entries' model for behaviours still in the main model's candidate buffer.
CANDIDATE_MODEL = "main (candidate)"


@dataclass
class SeedResult:
    """One seed's parts, read for the report."""

    seed: int
    demo: Demonstrations
    evaluations: dict[str, dict[str, Any]]  # agent (or "team") -> its evaluation part's payload
    learning: LearningPart = field(repr=False, default=None)  # type: ignore[assignment]

    def records(self) -> list[EpisodeRecord]:
        return [EpisodeRecord.from_dict(r) for part in self.evaluations.values() for r in part["records"]]


def load_learning(plan: Plan, rec: PrimitiveRecognizer, state: bytes) -> LearningPart:
    """A learning part from a state file's bytes."""
    with tempfile.TemporaryDirectory(prefix="protege-state-") as tmp:
        path = Path(tmp) / "state.npz"
        path.write_bytes(state)
        ip = plan.imitator_params
        part, _ = learning_part(path, effects_from(rec), plan.demonstrators, ip.learning, ip.acting, plan.field,
                                body=plan.body)
    return part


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


def check_one_mode(records: Sequence[EpisodeRecord]) -> str:
    """The mode every row of one table was played in; ExperimentError when the rows mix modes (the oracle's
    row, on truth and marked, is the one row allowed its own)."""
    modes = {r.mode for r in records if r.agent != "oracle"}
    if len(modes) > 1:
        by = {m: sorted({r.agent for r in records if r.mode == m}) for m in modes}
        raise ExperimentError("one table, one mode: its rows were played in " +
                              "; ".join(f"{m} ({', '.join(a)})" for m, a in sorted(by.items())))
    return next(iter(modes), "")


def decision_breakdown(parts: Mapping[str, Mapping[str, Any]], records: Sequence[EpisodeRecord]
                       ) -> dict[str, dict[str, Any]]:
    """Per agent that published decisions: how often each path decided, the share of behaviours among its
    choices and of its played time, how its items ended, whose model decided."""
    out: dict[str, dict[str, Any]] = {}
    played = {}
    for r in records:
        played[r.agent] = played.get(r.agent, 0.0) + r.time
    for agent, part in parts.items():
        decisions = [d for ds in part.get("decisions", {}).values() for d in ds]
        if not decisions:
            continue
        name = "imitator" if agent == "team" else agent
        paths: dict[str, int] = {}
        ended: dict[str, int] = {}
        models: dict[str, int] = {}
        behaviour_time = 0.0
        for d in decisions:
            paths[d["path"]] = paths.get(d["path"], 0) + 1
            ended[d["ended"]] = ended.get(d["ended"], 0) + 1
            if d.get("model"):
                models[d["model"]] = models.get(d["model"], 0) + 1
            if d["behaviour"]:
                behaviour_time += max(0.0, float(d["t_end"]) - float(d["t"]))
        n = len(decisions)
        total = played.get(name, 0.0)
        out[name] = {"decisions": n, "paths": paths, "behaviours": sum(d["behaviour"] for d in decisions),
                     "behaviour_share": sum(d["behaviour"] for d in decisions) / n,
                     "behaviour_time_share": behaviour_time / total if total > 0 else 0.0,
                     "ended": ended, "models": models}
    return out


def combine(plan: Plan, params: ExperimentParams, seeds: Sequence[SeedResult], rec: PrimitiveRecognizer, *,
            self_model_source: str = "") -> ExperimentResults:
    """Fold every seed into the report's results."""
    demos = list(plan.demonstrators)
    agents_in = ["imitator", *demos, *params.baselines]
    records = sorted((r for o in seeds for r in o.records()),
                     key=lambda r: (agents_in.index(r.agent) if r.agent in agents_in else len(agents_in), r.seed))
    mode = check_one_mode(records)
    for o in seeds:
        if o.learning is None:
            o.learning = load_learning(plan, rec, o.demo.state)
    roles = {"imitator": "imitator", **{d: "demonstrator" for d in demos}, **{b: "baseline" for b in params.baselines}}
    shown = next((o for o in seeds if o.seed == params.lp_history_seed), seeds[0])
    lps = {o.seed: {d: float(v) for d, v in o.learning.learner.lp.items()} for o in seeds}
    lp = {d: float(statistics.fmean(lps[o.seed].get(d, 0.0) for o in seeds)) for d in demos}
    history: dict[str, list[tuple[float, float]]] = {d: [] for d in demos}
    for t, values in shown.demo.lp_history:
        for d, v in values.items():
            if d in history:
                history[d].append((t, v))
    summaries = {o.seed: o.learning.learner.summary() for o in seeds}
    acc: dict[str, float] = {}
    for d in demos:
        rates = [s["accuracy"][d]["rate"] for s in summaries.values()
                 if d in s["accuracy"] and s["accuracy"][d]["rate"] is not None]
        if rates:
            acc[d] = float(statistics.fmean(rates))
    pairs = [p for o in seeds for p in recognition_pairs(o.demo.watched, plan.bodies, params.recognition_latency)]
    recognition = confusion_by_body(pairs, params.metrics)
    results = ExperimentResults.from_records(mode, records)
    stats = results.agents
    comparisons = {}
    for other in [*params.baselines, *demos]:
        if other != "imitator" and other in stats:
            c = paired(records, "imitator", other)
            if c is not None:
                comparisons[other] = c.to_dict()
    goals = experiment_goals(plan, stats, comparisons, lps, seeds, params)
    gaps: dict[str, Any] = {"by": {}}
    for s in summaries.values():
        for k, v in s["gaps"].items():
            if k == "by":
                for m, n in v.items():
                    gaps["by"][m] = gaps["by"].get(m, 0) + int(n)
            else:
                gaps[k] = gaps.get(k, 0) + int(v)
    demo_stats = {}
    for d in demos:
        recs = [EpisodeRecord(d, w.seed, Start((0.0, 0.0, 0.0), (0.0, 0.0)), w.outcome, w.time)
                for o in seeds for w in o.demo.watched if w.robot in (d, "") and w.outcome in ("goal", "own_goal",
                                                                                              "timeout")]
        demo_stats[d] = agent_stats(recs).to_dict()
    parts_all: dict[str, dict[str, Any]] = {}
    missed: dict[str, dict[str, list[dict[str, Any]]]] = {}  # agent -> placement seed -> decisions of a miss
    lost = {(r.agent, str(r.seed)) for r in records if r.outcome != "goal"}
    for o in seeds:
        for agent, part in o.evaluations.items():
            merged = parts_all.setdefault(agent, {"decisions": {}})
            merged["decisions"].update({f"{o.seed}:{k}": v for k, v in part.get("decisions", {}).items()})
            name = "imitator" if agent == "team" else agent
            for k, v in part.get("decisions", {}).items():
                if (name, k) in lost:
                    missed.setdefault(name, {})[k] = v
    per_seed = {}
    for o in seeds:
        kept = repertoire_entries(o.learning)
        best = best_demonstrator(o.demo.watched, demos)
        training = training_from(o.demo.watched, plan, params)
        per_seed[str(o.seed)] = {
            "lp": {d: round(v, 4) for d, v in lps[o.seed].items()},
            "ranking": Ranking(lps[o.seed]).order(),
            "repertoire": [e.name for e in kept if e.source != "self"],
            "candidates": [e.name for e in repertoire_entries(o.learning, with_candidates=True)
                           if e.model == CANDIDATE_MODEL],
            "loops_in_main_repertoire": loops_in(o.learning, params.loop_turn),
            "imitator": agent_stats(r for r in o.records() if r.agent == "imitator").to_dict(),
            "best_demonstrator": best, "bc_samples": len(training.samples),
            "bc_best_samples": len(training.of([best]).samples),
            "gaps": summaries[o.seed]["gaps"],
            "wall_seconds": {"demonstrations": round(o.demo.seconds, 1),
                             **{a: round(float(p.get("seconds", 0.0)), 1) for a, p in o.evaluations.items()}},
        }
    modes = {}
    for r in records:
        modes.setdefault(r.agent, r.mode)
    role = seed_role(seeds[0].seed)
    results.lp = lp
    results.repertoire = repertoire_entries(shown.learning)
    results.roles = roles
    results.lp_history = history
    results.prediction_accuracy = acc
    results.recognition = recognition
    results.goals = goals
    results.team = plan.team.name
    results.extra = {
        "seed_role": role, "experiment_seeds": [o.seed for o in seeds], "demo_episodes": params.demo_episodes,
        "eval_episodes": params.eval_episodes, "time_limit": plan.time_limit, "together": plan.together,
        "truth": params.truth, "self_model": self_model_source, "modes": modes,
        "comparisons": comparisons, "decisions": decision_breakdown(parts_all, records),
        "episode_decisions": missed,
        "starts": {"pinned": sum(int(p.get("pinned", 0)) for o in seeds for p in o.evaluations.values()),
                   "drawn": sum(int(p.get("drawn", 0)) for o in seeds for p in o.evaluations.values()),
                   **start_offsets(records),
                   "note": ("demonstrators placed exactly at the imitator's starts" if params.in_process else
                            "demonstrators placed by the sim from the same seeds (same draw for their body)")},
        "gaps": gaps, "demonstrations": demo_stats, "per_seed": per_seed, "shown_seed": shown.seed,
        "recognition_labels": "true labels: each demonstrator's own command at the piece's midpoint, in the "
                              "imitator's vocabulary (gap: a primitive its body cannot do; idle: no command)",
        **params.extra,
    }
    return results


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


def experiment_goals(plan: Plan, stats: Mapping[str, AgentStats], comparisons: Mapping[str, Any],
                     lps: Mapping[int, Mapping[str, float]], seeds: Sequence[SeedResult],
                     params: ExperimentParams) -> list[GoalCheck]:
    """The mission's goals, each measured on this table with its target (missing agents: missed, said so)."""
    out: list[GoalCheck] = []
    me = stats.get("imitator")
    demos = [d for d in plan.demonstrators if d in stats]
    best = max(demos, key=lambda d: (stats[d].success_rate, -(stats[d].median_time_all or math.inf)), default=None)
    if me is None or best is None:
        out.append(GoalCheck("success >= the best demonstrator's, interval's lower bound >= 80 %", None, None, False,
                             "missing the imitator or the demonstrators"))
    else:
        b = stats[best]
        out.append(GoalCheck("success >= the best demonstrator's", me.success_rate, b.success_rate,
                             me.success_rate >= b.success_rate, f"best demonstrator: {best}"))
        out.append(GoalCheck("success interval's lower bound >= 80 %", me.success_low, 0.8, me.success_low >= 0.8,
                             f"95 % Wilson interval {me.success_low:.0%}-{me.success_high:.0%}"))
    o = stats.get("oracle")
    if me is None or o is None or o.median_time_all is None:
        out.append(GoalCheck("median time over all starts <= 1.25 x the oracle's", None, None, False,
                             "no oracle median over all starts"))
    else:
        target = 1.25 * o.median_time_all
        mt = me.median_time_all
        out.append(GoalCheck("median time over all starts <= 1.25 x the oracle's", mt, target,
                             mt is not None and mt <= target,
                             "a miss counts as never: the median exists when more than half scored"))
    for base in ("awknn", "pooled", "bc", "bc_best", "primitives_only"):
        c = comparisons.get(base)
        if me is None or base not in stats or c is None:
            continue
        s = stats[base]
        # met only when the paired test tells the two apart: a higher count on a small sample is not a win
        higher = me.success_rate > s.success_rate and bool(c["success"]["distinguishable"])
        out.append(GoalCheck(f"higher success than {base}, distinguishable", me.success_rate, s.success_rate,
                             higher, c["success_verdict"]))
    low = [d for d in plan.demonstrators if plan.skills[d] in LOW_LP_SKILLS]
    if low and len(plan.demonstrators) > len(low):
        held = [s for s, lp in lps.items() if set(Ranking(lp).lowest(len(low))) == set(low)]
        out.append(GoalCheck(f"{' and '.join(low)} end with the lowest LPs in every seed", float(len(held)),
                             float(len(lps)), len(held) == len(lps), f"held in seeds {held or 'none'}"))
    experts = [d for d in plan.demonstrators if plan.skills[d] in EXPERT_SKILLS]
    loopers = [d for d in plan.demonstrators if plan.skills[d] in LOOP_SKILLS]
    if experts and loopers:
        held = [s for s, lp in lps.items() if all(lp.get(e, 0) > lp.get(lo, 0) for e in experts for lo in loopers)]
        out.append(GoalCheck(f"{', '.join(experts)} above {', '.join(loopers)} in LP in every seed", float(len(held)),
                             float(len(lps)), len(held) == len(lps), f"held in seeds {held or 'none'}"))
    if loopers:
        n = sum(bool(loops_in(o.learning, params.loop_turn)) for o in seeds)
        out.append(GoalCheck(f"{', '.join(loopers)}'s loop never enters the main repertoire", float(n), 0.0, n == 0,
                             f"seeds with a loop: {n}"))
    return out

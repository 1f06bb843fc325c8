"""Benchmark of the imitator's decision: what one choice of the predictive policy costs, and its approach map.

    .venv/bin/python bench/bench_decision.py [--quick] [--demos K] [--plays E] [--seed S] [--vision]

The default team's imitator (deploy/teams/soccer.toml) watches each demonstrator for K episodes in the
in-process runner (sim/runner.py; truth poses stand in for vision unless ``--vision``), learning online as in
the experiment, then plays E episodes of its own, still learning. Every call of
:meth:`PredictivePolicy.choose` (roll out every candidate on its models, the approach map's values, the
forward models' predictions) and every build of the approach map (value iteration) is timed with
``time.perf_counter`` around the real code; the candidates per decision are counted.

Goal (issue #19): a decision under 5 ms p99 on this machine, so that it fits in one 30 Hz tick beside vision.
The map's build is not per decision: once per policy (a new episode) whose learned models changed.

Prints a table, then one JSON line with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from typing import Any

import numpy as np

from bench_learning import recognizer, team_demonstrators
from protege.agents.acting.approach import ApproachMap
from protege.agents.acting.predictive import PredictivePolicy
from protege.agents.demonstrators.skills import make_skill
from protege.agents.imitator.brain import ImitatorBrain, ImitatorParams
from protege.agents.robot_node import RobotBrain
from protege.hardware.profiles import profile
from protege.sim.config import SimConfig
from protege.sim.runner import RunnerParams, run_episodes

DECISION_GOAL_MS = 5.0


class Timings:
    """Wall time of every decision and map build, by wrapping the real methods (restored by :meth:`close`)."""

    def __init__(self) -> None:
        self.decisions: list[float] = []
        self.candidates: list[int] = []
        self.builds: list[float] = []
        self._choose = PredictivePolicy.choose
        self._build = ApproachMap.build.__func__  # type: ignore[attr-defined]
        timings = self

        def choose(policy: PredictivePolicy, view: Any) -> Any:
            t0 = time.perf_counter()
            out = timings._choose(policy, view)
            timings.decisions.append(time.perf_counter() - t0)
            timings.candidates.append(len(policy.candidates))
            return out

        def build(cls: type, *args: Any, **kwargs: Any) -> ApproachMap:
            t0 = time.perf_counter()
            out = timings._build(cls, *args, **kwargs)
            timings.builds.append(time.perf_counter() - t0)
            return out

        PredictivePolicy.choose = choose  # type: ignore[method-assign]
        ApproachMap.build = classmethod(build)  # type: ignore[method-assign, assignment]

    def close(self) -> None:
        PredictivePolicy.choose = self._choose  # type: ignore[method-assign]
        ApproachMap.build = classmethod(self._build)  # type: ignore[method-assign, assignment]


def run(demos_per: int, plays: int, seed: int, vision: bool, time_limit: float) -> dict[str, Any]:
    """Demonstrations, then the imitator's own episodes; every decision's and map build's time."""
    demos, imitator, team = team_demonstrators()
    spec = next(s for s in team.node_specs() if s.name == "sim")
    cfg = json.loads(json.dumps(spec.config))
    rotation = [d for d in demos for _ in range(demos_per)] + [imitator] * plays
    cfg["sim"]["episode_robots"] = rotation
    cfg["episodes"] = {"count": len(rotation), "time_limit": time_limit, "seed": seed}
    sim = SimConfig.from_dict(cfg)
    rec, _ = recognizer()
    agents: dict[str, Any] = {d: RobotBrain(d, profile(x.body), make_skill(x.skill), seed=seed)
                              for d, x in demos.items()}
    agents[imitator] = ImitatorBrain(imitator, profile(team.robots[imitator].body), ImitatorParams(),
                                     demonstrators=list(demos), recognizer=rec, frame_period=sim.clock.dt,
                                     field_spec=sim.sim.field)
    timings = Timings()
    t0 = time.perf_counter()
    try:
        result = run_episodes(sim, agents, RunnerParams(vision=vision, seed=seed))
    finally:
        timings.close()
    ms = np.array(timings.decisions) * 1e3
    played = [e for e in result.episodes if e.robot == imitator]
    return {"seed": seed, "demos_per_demonstrator": demos_per, "plays": plays, "vision": vision,
            "seconds": time.perf_counter() - t0, "decisions": int(ms.size),
            "decision_ms": {"p50": float(np.percentile(ms, 50)) if ms.size else None,
                            "p99": float(np.percentile(ms, 99)) if ms.size else None,
                            "max": float(ms.max()) if ms.size else None,
                            "mean": float(ms.mean()) if ms.size else None},
            "candidates": {"min": min(timings.candidates, default=0), "max": max(timings.candidates, default=0)},
            "map_builds": len(timings.builds),
            "map_build_s": {"median": statistics.median(timings.builds) if timings.builds else None,
                            "max": max(timings.builds, default=None)},
            "imitator_goals": sum(e.outcome == "goal" for e in played), "imitator_episodes": len(played),
            "load_average": os.getloadavg()[0]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 demonstration each, 2 plays, 40 s episodes")
    ap.add_argument("--demos", type=int, default=3, help="K: episodes per demonstrator (default 3)")
    ap.add_argument("--plays", type=int, default=5, help="E: the imitator's own episodes (default 5)")
    ap.add_argument("--seed", type=int, default=101, help="placement seed (default 101: a tuning seed)")
    ap.add_argument("--vision", action="store_true", help="rendered frames through the vision pipeline")
    args = ap.parse_args(argv)
    demos_per, plays, limit = (1, 2, 40.0) if args.quick else (args.demos, args.plays, 60.0)
    r = run(demos_per, plays, args.seed, args.vision, limit)
    d, b = r["decision_ms"], r["map_build_s"]
    if not r["decisions"]:
        print("bench_decision: the imitator made no decision", file=sys.stderr)
        return 1
    met = d["p99"] < DECISION_GOAL_MS
    print(f"bench_decision: seed {r['seed']}, K={demos_per}, {plays} plays ({'vision' if args.vision else 'truth'}), "
          f"{r['seconds']:.0f} s, load {r['load_average']:.2f}")
    print("| figure | value | goal |")
    print("|---|---:|---|")
    print(f"| decisions | {r['decisions']} | |")
    print(f"| candidates per decision | {r['candidates']['min']}–{r['candidates']['max']} | |")
    print(f"| decision p50 / p99 / max | {d['p50']:.2f} / {d['p99']:.2f} / {d['max']:.2f} ms | p99 < "
          f"{DECISION_GOAL_MS:g} ms: {'met' if met else 'missed'} |")
    print(f"| approach map builds, median / max | {r['map_builds']}: {b['median'] or 0:.2f} / {b['max'] or 0:.2f} s | "
          "once per changed model |")
    print(f"| imitator goals | {r['imitator_goals']}/{r['imitator_episodes']} | (a check that it played) |")
    print(json.dumps({"bench": "decision", **r, "goal_p99_ms": DECISION_GOAL_MS, "met": met}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

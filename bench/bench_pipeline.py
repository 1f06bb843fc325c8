"""Benchmark of recognition through the FULL pipeline: rendered frames -> vision -> segmentation.

    .venv/bin/python bench/bench_pipeline.py [--quick] [--seed N] [--link ir|direct]

1. Self-observation in-process (agents/imitator/learn_self.py): the wheeled
   imitator's brain executes balanced random primitives from seeded random
   starts; the sim renders each frame, the vision server's pipeline
   calibrates from the field markers and detects the hat; the recogniser is
   trained on that.
2. Demonstrations: each demonstrator (twin: wheeled "looping", tank
   "expert", humanoid "humanoid", clumsy: wheeled "clumsy") plays seeded
   episodes alone in the in-process runner (sim/runner.py),
   its skill deciding from what *vision* reports (the robot node's
   RobotBrain), through the lossy IR link. Its
   command log is the ground truth, as the evaluator sees it: each
   change-frame is labelled with the primitive running at its start (the
   humanoid's side steps and step-over are "gap", its steps map to the
   imitator's forward/backward/turns), "idle" when nothing runs.
3. All demonstrators' vision streams go through one MultiSegmenter,
   interleaved frame by frame, episode by episode; scored per body.

Prints a table, then one JSON line with every figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time


from protege.agents.demonstrators.skills import make_skill
from protege.sim.runner import RunnerParams, run_episodes
from protege.agents.imitator.learn_self import observe_in_process
from protege.agents.recognition.evaluation import score_against_logs
from protege.agents.recognition.recognizer import RecognizerParams
from protege.agents.recognition.segmenter import SegmenterParams
from protege.agents.recognition.self_observation import SelfObservationParams
from protege.agents.recognition.training import train
from protege.agents.robot_node import RobotBrain, RobotNodeParams
from protege.hardware.profiles import profile
from protege.sim.config import SimConfig

#: the segmenter's previous acceptance rule, for comparison: a piece needs its HMM score above the primitive's
#: self-calibrated threshold and may hold no frame no codeword explains; no state-change cost in the decoder
PREVIOUS_RULE = SegmenterParams(acceptance="hmm", max_outlier_frames=0, change_weight=0.0)
#: demonstrator id -> (body, skill, hat)
DEMONSTRATORS = {"twin": ("wheeled", "looping", 1), "tank": ("tank", "expert", 2),
                 "humanoid": ("humanoid", "humanoid", 3), "clumsy": ("wheeled", "clumsy", 4)}
def demonstrate(robot: str, body: str, skill: str, hat: int, episodes: int, time_limit: float, seed: int,
                link: str) -> list[dict]:
    """Seeded episodes of one demonstrator in the in-process runner; per episode its vision poses and command log."""
    cfg = SimConfig.from_dict({"robots": {robot: {"body": body, "hat": hat,
                                                  "adapter": "sim-ir" if link == "ir" else "sim-can"}},
                               "episodes": {"count": episodes, "time_limit": time_limit, "seed": seed * 1000}})
    brain = RobotBrain(robot, profile(body), make_skill(skill), RobotNodeParams(), seed=seed)
    result = run_episodes(cfg, {robot: brain}, RunnerParams(seed=seed))
    return [{"poses": ep.seen[robot], "log": ep.commands[robot]} for ep in result.episodes]


def _pct(v) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{100 * v:.1f} %"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer executions and episodes (about a minute)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--link", choices=("ir", "direct"), default="ir", help="demonstrators' wire (default: lossy IR)")
    args = ap.parse_args(argv)
    executions, episodes, limit = (20, 2, 12.0) if args.quick else (40, 5, 20.0)
    t0 = time.perf_counter()
    sp = SelfObservationParams(executions=executions, seed=args.seed)
    obs = observe_in_process(sp)
    t_self = time.perf_counter() - t0
    rec = train(obs, params=sp)
    rec_world = train(obs, RecognizerParams(frame="world"), sp)
    t1 = time.perf_counter()
    demos = {d: demonstrate(d, b, s, hat, episodes, limit, args.seed + i, args.link)
             for i, (d, (b, s, hat)) in enumerate(DEMONSTRATORS.items())}
    t_demo = time.perf_counter() - t1
    robot = score_against_logs(rec, demos)
    world = score_against_logs(rec_world, demos)
    previous = score_against_logs(rec, demos, PREVIOUS_RULE)

    print(f"pipeline recognition bench: rendered frames -> vision -> segmentation; seed {args.seed}, "
          f"{executions} self executions per primitive, {episodes} episodes x {limit:.0f} s per demonstrator, "
          f"{args.link} link")
    print(f"self-observation: {obs.summary()} ({t_self:.1f} s)")
    print(f"held-out self accuracy: robot frame {_pct(rec.report.accuracy)}, world frame "
          f"{_pct(rec_world.report.accuracy)}; confusion (robot) {rec.report.confusion.tolist()}")
    head = ("demonstrator", "body", "frames", "segments", "segment acc", "frame acc", "boundary err (fr)",
            "gap frac", "idle R", "world: seg acc", "world: gap frac", "previous rule: seg acc",
            "previous rule: gap frac")
    print(" | ".join(head))
    for d, (body, _skill, _hat) in DEMONSTRATORS.items():
        r, w, lo = robot["per_demonstrator"][d], world["per_demonstrator"][d], previous["per_demonstrator"][d]
        print(" | ".join([d, body, str(r["frames"]), str(r["segments_true"]), _pct(r["segment_accuracy"]),
                          _pct(r["frame_accuracy"]), f"{r['boundary_error_frames']:.2f}", _pct(r["gap_fraction"]),
                          _pct(r["idle_recall"]), _pct(w["segment_accuracy"]), _pct(w["gap_fraction"]),
                          _pct(lo["segment_accuracy"]), _pct(lo["gap_fraction"])]))
    print("humanoid, by its true primitive (expected label: step_forward -> forward, step_backward -> backward, "
          "turns -> turns, side steps and step_over -> gap):")
    print(" | ".join(("true primitive", "frames", "as expected", "gap", "idle", "previous rule: as expected",
                      "previous rule: gap")))
    hum = robot["per_demonstrator"]["humanoid"]["recognition_by_true_primitive"]
    hum_prev = previous["per_demonstrator"]["humanoid"]["recognition_by_true_primitive"]
    for k, v in hum.items():
        print(" | ".join((k, str(v["frames"]), _pct(v["as_true"]), _pct(v["gap"]), _pct(v["idle"]),
                          _pct(hum_prev[k]["as_true"]), _pct(hum_prev[k]["gap"]))))
    print(f"online: {robot['us_per_frame_per_demo']:.0f} us per frame per demonstrator, "
          f"{robot['frames_per_s_all']:.0f} frames/s with {len(DEMONSTRATORS)} demonstrators interleaved "
          f"(world frame {world['us_per_frame_per_demo']:.0f} us)")
    print(f"demonstrations generated in {t_demo:.1f} s")
    twin = robot["per_demonstrator"]["twin"]["segment_accuracy"]
    tank = robot["per_demonstrator"]["tank"]["segment_accuracy"]
    goals = {"heldout_accuracy>=0.98": rec.report.accuracy >= 0.98, "twin_segment_accuracy>=0.95": twin >= 0.95,
             "tank_segment_accuracy>=0.95": tank >= 0.95,
             "online_us_per_frame_per_demo<1000": robot["us_per_frame_per_demo"] < 1000}
    print("goals: " + ", ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in goals.items()))
    summary = {"bench": "pipeline", "quick": args.quick, "seed": args.seed, "link": args.link,
               "self_observation": obs.counts(), "heldout_accuracy": rec.report.accuracy,
               "heldout_accuracy_world": rec_world.report.accuracy, "robot": robot, "world": world,
               "previous_rule": {"segmenter": dataclasses.asdict(PREVIOUS_RULE), **previous},
               "goals_met": goals, "seconds": {"self_observation": t_self, "demonstrations": t_demo}}
    print(json.dumps(summary, default=lambda o: None if isinstance(o, float) and not math.isfinite(o) else
                     (o.item() if hasattr(o, "item") else str(o))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

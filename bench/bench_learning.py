"""Benchmark of the learning core on the default team's real demonstration streams.

    .venv/bin/python bench/bench_learning.py [--quick] [--seeds 1,2,3] [--episodes N] [--vision] [--regen]

1. The recogniser: in-process self-observation (rendered frames through the vision pipeline), trained once
   and cached under runs/bench-learning/.
2. Demonstrations: deploy/teams/soccer.toml's team in the in-process runner (sim/runner.py):
   tank (expert), twin (looping), humanoid, clumsy, saboteur take turns, N episodes each, with the imitator
   in observe mode recognising every one of them online (truth poses standing in for vision, or with
   ``--vision`` the rendered frames through the real vision pipeline). What the imitator's LearningPart
   would be fed (every recognised piece with the situations vision showed at its start and end, then the
   referee's events, in the brain's order) is recorded and cached as JSON under runs/bench-learning/, so
   a tuning run replays it in seconds.
3. Replay: the recorded stream feeds a fresh :class:`~protege.agents.learning.Learner` exactly as
   LearningPart does, and the bench reports the online cost per recognised item, the repertoire size per
   model over time, each demonstrator's top-1 next-item prediction accuracy over time (its own model's
   prediction checked by the learner's rule), the final LPs and what the main repertoire holds.

Goals (issue #9): top-1 accuracy of each expert (skill "expert": the tank) >= 70 % over the last third of
its demonstrations; LP ranks expert > clumsy > saboteur in every seed; the twin's loop never permanent in
the main repertoire; the main repertoire holds more than primitives; < 1 ms per recognised item. The
"prim bigram" column is a reference: an online most-frequent-successor counter over single primitives.

Prints a table, then one JSON line with every figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from protege.agents.demonstrators.skills import make_skill
from protege.sim.runner import RunnerParams, run_episodes
from protege.agents.imitator.learn_self import observe_in_process
from protege.agents.imitator.brain import ImitatorBrain, ImitatorParams
from protege.agents.imitator.learning import LEARNER_EVENTS, effects_from
from protege.agents.learning import Behaviour, Learner, LearningParams, Piece, Situation
from protege.agents.learning.items import PrimitiveEffect
from protege.agents.recognition.recognizer import PrimitiveRecognizer
from protege.agents.recognition.self_observation import SelfObservationParams
from protege.agents.recognition.training import train
from protege.agents.robot_node import RobotBrain
from protege.hardware.profiles import profile
from protege.runtime.messages import DetectionFrame, EpisodeEvent, Message
from protege.console.team import load_team
from protege.sim.config import SimConfig

ROOT = Path(__file__).resolve().parent.parent
TEAM_FILE = ROOT / "deploy" / "teams" / "soccer.toml"
CACHE = ROOT / "runs" / "bench-learning"
CACHE_VERSION = 1
ACCURACY_GOAL = 0.70
LATE_FRACTION = 1.0 / 3.0  # "after its demonstrations": the last third of each demonstrator's episodes


# ====================================================================== recording


@dataclass(frozen=True)
class Demo:
    robot: str
    body: str
    skill: str


def team_demonstrators(team_file: Path = TEAM_FILE) -> tuple[dict[str, Demo], str, Any]:
    """The team's demonstrators (in its episode rotation order), the imitator's id, and the loaded team."""
    team = load_team(team_file)
    imitator = next(r for r, e in team.robots.items() if e.role == "imitator")
    order = list(team.sections.get("sim", {}).get("episode_robots", [])) or \
        [r for r, e in team.robots.items() if e.role != "imitator"]
    demos = {r: Demo(r, team.robots[r].body, team.robots[r].skill) for r in order}
    return demos, imitator, team


def sim_config(team: Any, episodes: int, time_limit: float, seed: int) -> SimConfig:
    """The team's sim config with `episodes` turns per demonstrator from `seed`."""
    spec = next(s for s in team.node_specs() if s.name == "sim")
    cfg = json.loads(json.dumps(spec.config))
    rotation = cfg["sim"].get("episode_robots") or []
    cfg["episodes"] = {"count": episodes * max(1, len(rotation)), "time_limit": time_limit, "seed": seed}
    return SimConfig.from_dict(cfg)


def recognizer(seed: int = 0) -> tuple[PrimitiveRecognizer, Path]:
    """The imitator's recogniser from in-process self-observation (rendered frames through vision), cached:
    the streams are recorded with it, and their cache names carry a hash of it."""
    path = CACHE / f"self-model-s{seed}.npz"
    if path.exists():
        return PrimitiveRecognizer.load(path), path
    path.parent.mkdir(parents=True, exist_ok=True)
    obs = observe_in_process(SelfObservationParams(seed=seed))
    rec = train(obs)
    rec.save(path)
    return rec, path


class _Recorder:
    """Hears what LearningPart would hear, in the same order: pieces (a PieceListener) and referee events."""

    def __init__(self, demonstrators: Sequence[str]) -> None:
        self.demonstrators = sorted(demonstrators)
        self.events: list[list[Any]] = []

    def on_piece(self, demonstrator: str, piece: Piece, host: Any) -> None:
        sit = lambda s: None if s is None else s.to_list()  # noqa: E731
        self.events.append(["piece", demonstrator, piece.label, piece.start_t, piece.end_t, list(piece.change),
                            sit(piece.before), sit(piece.after)])

    def on_episode(self, event: EpisodeEvent, demonstrators: frozenset[str]) -> None:
        if event.event not in LEARNER_EVENTS:
            return
        for d in ([event.robot] if event.robot in demonstrators else self.demonstrators):
            self.events.append(["referee", d, event.event])

    def finish(self) -> None:
        for d in self.demonstrators:
            self.events.append(["flush", d])


class _RecordingImitator:
    """The observing imitator (a Brain, by delegation); referee events are recorded after the brain flushed."""

    def __init__(self, brain: ImitatorBrain, recorder: _Recorder) -> None:
        self.inner = brain
        self.robot = brain.robot
        self.recorder = recorder
        brain.add_listener(recorder)

    def on_detections(self, frame: DetectionFrame) -> None:
        self.inner.on_detections(frame)

    def on_episode(self, event: EpisodeEvent) -> None:
        self.inner.on_episode(event)  # the segmenters flush first: their pieces precede the event
        self.recorder.on_episode(event, self.inner.demonstrators)

    def on_pose(self, pose: Any) -> None:
        self.inner.on_pose(pose)

    def control(self, now: float) -> list[str]:
        return list(self.inner.control(now))

    def clock_reset(self) -> None:
        self.inner.clock_reset()

    def executed(self, name: str, t_sent: float, t_end: float) -> None:
        self.inner.executed(name, t_sent, t_end)

    def take_outputs(self) -> list[Message]:
        self.inner.take_outputs()
        return []

    def finish(self) -> None:
        self.inner.finish()
        self.recorder.finish()


def record(seed: int, episodes: int, time_limit: float, vision: bool, rec: PrimitiveRecognizer) -> dict:
    """Run the team's demonstrations with an observing imitator; what its learner would be fed."""
    demos, imitator, team = team_demonstrators()
    cfg = sim_config(team, episodes, time_limit, seed)
    agents: dict[str, Any] = {d: RobotBrain(d, profile(x.body), make_skill(x.skill), seed=seed)
                              for d, x in demos.items()}
    brain = ImitatorBrain(imitator, profile(team.robots[imitator].body), ImitatorParams(learn=False),
                          demonstrators=list(demos), recognizer=rec, frame_period=cfg.clock.dt,
                          field_spec=cfg.sim.field)
    recorder = _Recorder(list(demos))
    agents[imitator] = _RecordingImitator(brain, recorder)
    t0 = time.perf_counter()
    res = run_episodes(cfg, agents, RunnerParams(vision=vision, seed=seed))
    return {"version": CACHE_VERSION, "seed": seed, "episodes": episodes, "time_limit": time_limit,
            "vision": vision, "seconds": time.perf_counter() - t0,
            "demonstrators": {d: dataclasses.asdict(x) for d, x in demos.items()},
            "field": dataclasses.asdict(cfg.sim.field),
            "results": [[e.robot, e.outcome, e.episode_t] for e in res.episodes],
            "effects": {n: [list(e.change), e.duration] for n, e in effects_from(rec).items()},
            "events": recorder.events}


def load_or_record(seed: int, episodes: int, time_limit: float, vision: bool, rec_seed: int = 0,
                   regen: bool = False) -> tuple[dict, Path, bool]:
    """The recorded stream of that run, from the cache if it is there (recorded now otherwise)."""
    rec, rec_path = recognizer(rec_seed)
    tag = hashlib.sha1(rec_path.read_bytes()).hexdigest()[:8]
    path = CACHE / f"stream-{'vision' if vision else 'truth'}-s{seed}-e{episodes}-t{time_limit:g}-{tag}.json"
    if path.exists() and not regen:
        data = json.loads(path.read_text())
        if data.get("version") == CACHE_VERSION:
            return data, path, True
    data = record(seed, episodes, time_limit, vision, rec)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)
    return data, path, False


# ====================================================================== replay


def effects_of(data: Mapping) -> dict[str, PrimitiveEffect]:
    return {n: PrimitiveEffect(n, tuple(v[0]), float(v[1])) for n, v in data["effects"].items()}


def _situation(v: Sequence | None) -> Situation | None:
    return None if v is None else Situation.from_list(list(v))


def is_loop(b: Behaviour) -> bool:
    """The twin's pointless loop, or a piece of it: drives alternating with turns that all go one way."""
    prims = b.primitives(4) if b.repeat else b.sequence
    turns = sum(1 if p == "turn_left" else -1 if p == "turn_right" else 0 for p in prims)
    forwards = sum(p == "forward" for p in prims)
    alternations = sum((a == "forward") != (c == "forward") for a, c in zip(prims, prims[1:]))
    return forwards >= 2 and abs(turns) >= 3 and alternations >= 4


@dataclass
class _Tally:
    right: int = 0
    total: int = 0

    def add(self, ok: bool) -> None:
        self.right += int(ok)
        self.total += 1

    @property
    def rate(self) -> float | None:
        return self.right / self.total if self.total else None


def replay(data: Mapping, params: LearningParams = LearningParams()) -> dict:
    """Feed the recorded stream to a fresh learner as LearningPart does; every figure the bench reports."""
    from protege.runtime.geometry import FieldSpec  # the run's field (the team's [field])

    field_spec = FieldSpec(**data["field"])
    demos = list(data["demonstrators"])
    learner = Learner(effects_of(data), sorted(demos), params, field_spec)
    episode = {d: -1 for d in demos}  # index of the demonstrator's running episode
    per_episode: dict[str, list[_Tally]] = {d: [] for d in demos}
    overall = {d: _Tally() for d in demos}
    items = {d: 0 for d in demos}
    pieces = 0
    seconds = 0.0
    timeline: list[dict] = []  # one row per finished episode: repertoire sizes and LPs
    clock = time.process_time  # CPU time of this process: the figure holds on a machine shared with others
    for ev in data["events"]:
        kind, d = ev[0], ev[1]
        t0 = clock()
        if kind == "piece":
            seen = learner.observe(d, Piece(ev[2], ev[3], ev[4], tuple(ev[5]), _situation(ev[6]),
                                            _situation(ev[7])))
            pieces += 1
        elif kind == "referee":
            seen = learner.referee(d, ev[2])
        else:
            seen = learner.flush(d)
        seconds += clock() - t0
        for s in seen:
            if s.amends:
                continue
            items[d] += 1
            if s.right is not None:
                overall[d].add(s.right)
                if episode[d] >= 0:
                    per_episode[d][episode[d]].add(s.right)
        if kind == "referee" and ev[2] == "start":
            episode[d] += 1
            per_episode[d].append(_Tally())
        if kind == "referee" and ev[2] in ("goal", "own_goal", "timeout"):
            models = learner.models()
            main = models["main"]
            timeline.append({"episode": len(timeline), "robot": d,
                             "behaviours": {k: len(m.behaviours) for k, m in models.items()},
                             "main_permanent": sum(b.permanent for b in main.behaviours.values()),
                             "main_candidates": sum(b.candidate for b in main.behaviours.values()),
                             "lp": {k: round(v, 4) for k, v in learner.lp.items()}})
    n_items = sum(items.values())
    acc = {}
    for d in demos:
        eps = per_episode[d]
        late_n = max(1, math.ceil(len(eps) * LATE_FRACTION))
        late = _Tally(sum(t.right for t in eps[-late_n:]), sum(t.total for t in eps[-late_n:]))
        acc[d] = {"overall": overall[d].rate, "late": late.rate, "late_episodes": late_n,
                  "per_episode": [None if t.rate is None else round(t.rate, 3) for t in eps],
                  "predictions": overall[d].total, "items": items[d]}
    main = learner.models()["main"]
    main_items = [{"name": b.name, "permanent": b.permanent, "candidate": b.candidate, "source": b.source,
                   "permanency": round(b.permanency, 3), "loop": is_loop(b)} for b in learner.main_repertoire()]
    summary = learner.summary()
    return {"learner": learner, "pieces": pieces, "items": n_items, "seconds": seconds,
            "us_per_item": 1e6 * seconds / max(1, n_items), "us_per_piece": 1e6 * seconds / max(1, pieces),
            "accuracy": acc, "main_accuracy": {d: summary["accuracy"][d]["main_rate"] for d in demos},
            "lp": dict(learner.lp), "timeline": timeline, "main": main_items,
            "main_size": main.n, "counts": summary["counts"], "gaps": summary["gaps"],
            "model_sizes": {k: len(m.behaviours) for k, m in learner.models().items()}}


def primitive_bigram(data: Mapping) -> dict[str, float | None]:
    """Reference: an online most-frequent-successor predictor over each stream's primitives (gaps as tokens,
    idle skipped, context broken at referee events) - what first-order prediction of single primitives gets."""
    out: dict[str, float | None] = {}
    for d in data["demonstrators"]:
        counts: dict[str, dict[str, int]] = {}
        prev, right, total = None, 0, 0
        for ev in data["events"]:
            if ev[1] != d:
                continue
            if ev[0] == "referee":
                prev = None
                continue
            if ev[0] != "piece" or ev[2] == "idle":
                continue
            lab = ev[2]
            if prev is not None:
                row = counts.setdefault(prev, {})
                if row:
                    total += 1
                    right += int(max(row, key=lambda n: (row[n], n)) == lab)
                row[lab] = row.get(lab, 0) + 1
            prev = lab
        out[d] = right / total if total else None
    return out


# ====================================================================== report


def _pct(v: float | None) -> str:
    return "  n/a" if v is None else f"{100 * v:4.0f}%"


def _thirds(series: Sequence[float | None]) -> str:
    n = len(series)
    if n == 0:
        return "-"
    cuts = [0, math.ceil(n / 3), math.ceil(2 * n / 3), n]
    parts = []
    for a, b in zip(cuts, cuts[1:]):
        vals = [v for v in series[a:b] if v is not None]
        parts.append(_pct(statistics.fmean(vals)) if vals else "  n/a")
    return " ".join(parts)


def seed_goals(r: Mapping, demos: Mapping[str, Mapping]) -> dict[str, bool]:
    """The issue's goals for one seed."""
    by_skill: dict[str, list[str]] = {}
    for d, x in demos.items():
        by_skill.setdefault(x["skill"], []).append(d)
    experts = [d for d in demos if demos[d]["skill"] == "expert"]
    late = {d: r["accuracy"][d]["late"] for d in demos}
    lp = r["lp"]
    order = [by_skill.get(s, []) for s in ("expert", "clumsy", "saboteur")]
    ranked = all(order) and min(lp[d] for d in order[0]) > max(lp[d] for d in order[1]) and \
        min(lp[d] for d in order[1]) > max(lp[d] for d in order[2])
    return {"expert_late_accuracy>=0.70": bool(experts) and all((late[d] or 0.0) >= ACCURACY_GOAL for d in experts),
            "lp_expert>clumsy>saboteur": bool(ranked),
            "no_loop_in_main": not any(m["loop"] and m["permanent"] for m in r["main"]),
            "main_holds_behaviours": any(m["permanent"] for m in r["main"]),
            "us_per_item<1000": r["us_per_item"] < 1000.0}


def print_seed(seed: int, data: Mapping, r: Mapping, bigram: Mapping[str, float | None]) -> None:
    demos = data["demonstrators"]
    outcomes: dict[str, list[str]] = {}
    for robot, result, _t in data["results"]:
        outcomes.setdefault(robot, []).append(result)
    print(f"\n-- seed {seed}: {len(data['results'])} episodes ({data['episodes']} per demonstrator, "
          f"{data['time_limit']:g} s limit, {'vision' if data['vision'] else 'truth poses'}), "
          f"{r['pieces']} pieces -> {r['items']} items")
    head = ("demonstrator", "skill", "goals", "items", "preds", "top-1 all", "top-1 late", "by thirds",
            "main model", "prim bigram", "LP")
    print(" | ".join(head))
    for d, x in demos.items():
        a = r["accuracy"][d]
        goals = sum(o == "goal" for o in outcomes.get(d, []))
        print(" | ".join([d, x["skill"], f"{goals}/{len(outcomes.get(d, []))}", str(a["items"]),
                          str(a["predictions"]), _pct(a["overall"]), _pct(a["late"]), _thirds(a["per_episode"]),
                          _pct(r["main_accuracy"][d]), _pct(bigram[d]), f"{r['lp'][d]:.3f}"]))
    models = list(r["model_sizes"])
    tl = r["timeline"]
    marks = sorted({min(len(tl) - 1, round(i * (len(tl) - 1) / 4)) for i in range(5)}) if tl else []
    print("repertoire size (behaviours per model) after episode: " + " | ".join(
        f"{tl[i]['episode'] + 1}: " + ", ".join(f"{m} {tl[i]['behaviours'][m]}" for m in models)
        + f" (main permanent {tl[i]['main_permanent']})" for i in marks))
    print("main repertoire: " + (", ".join(
        f"{m['name']} [{'permanent' if m['permanent'] else 'candidate'}, from {m['source']}"
        f"{', LOOP' if m['loop'] else ''}]" for m in r["main"]) or "primitives only"))
    g = r["gaps"]
    print(f"mechanisms: {r['counts']}; gaps: {g['seen']} seen, {g['bridged']} bridged, {g.get('still', 0)} as a "
          f"pause, {g['unbridged']} unbridged")
    print(f"cost: {r['us_per_item']:.0f} us per recognised item, {r['us_per_piece']:.0f} us per piece "
          f"({len(demos)} demonstrators)")


def parse_params(text: str) -> LearningParams:
    """`name=value,name=value` (values as JSON) over the defaults."""
    kw: dict[str, Any] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, value = part.partition("=")
        kw[name.strip()] = json.loads(value)
    return LearningParams.from_dict(kw)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one seed, 3 episodes per demonstrator")
    ap.add_argument("--seeds", default="1,2,3", help="comma-separated episode seeds (default 1,2,3)")
    ap.add_argument("--episodes", type=int, default=0, help="episodes per demonstrator (default 10; quick 3)")
    ap.add_argument("--time-limit", type=float, default=0.0, help="s per episode (default: the team file's)")
    ap.add_argument("--vision", action="store_true", help="rendered frames through the vision pipeline")
    ap.add_argument("--regen", action="store_true", help="record the demonstrations again (ignore the cache)")
    ap.add_argument("--set", default="", help="learning parameters over the defaults: name=value,...")
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    episodes = args.episodes or (3 if args.quick else 10)
    if args.quick and args.seeds == ap.get_default("seeds"):
        seeds = seeds[:1]
    _demos, _imitator, team = team_demonstrators()
    time_limit = args.time_limit or float(team.episodes.time_limit)
    params = parse_params(args.set)
    print(f"learning bench: {TEAM_FILE.relative_to(ROOT)}, seeds {seeds}, {episodes} episodes per demonstrator, "
          f"{time_limit:g} s limit, {'vision' if args.vision else 'truth poses'}; params: "
          f"{args.set or 'defaults'}")
    per_seed: dict[int, dict] = {}
    for seed in seeds:
        t0 = time.perf_counter()
        data, path, cached = load_or_record(seed, episodes, time_limit, args.vision, regen=args.regen)
        t_rec = time.perf_counter() - t0
        r = replay(data, params)
        bigram = primitive_bigram(data)
        print_seed(seed, data, r, bigram)
        goals = seed_goals(r, data["demonstrators"])
        print(f"stream: {path.relative_to(ROOT)} ({'cached' if cached else f'recorded in {t_rec:.0f} s'}); "
              f"replayed in {r['seconds']:.2f} s of learner time; goals: "
              + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in goals.items()))
        r.pop("learner")
        per_seed[seed] = {**r, "prim_bigram": bigram, "goals": goals, "stream": str(path.relative_to(ROOT)),
                          "cached": cached, "demonstrators": data["demonstrators"]}
    all_goals = {k: all(s["goals"][k] for s in per_seed.values()) for k in next(iter(per_seed.values()))["goals"]}
    print("\ngoals over every seed: " + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in all_goals.items()))
    print(json.dumps({"bench": "learning", "quick": args.quick, "seeds": seeds, "episodes": episodes,
                      "time_limit": time_limit, "vision": args.vision, "params": dataclasses.asdict(params),
                      "goals_met": all_goals, "per_seed": {str(k): v for k, v in per_seed.items()}},
                     default=lambda o: o.item() if hasattr(o, "item") else str(o)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The experiment: watch, learn, play, compare against every baseline, report (docs/experiment.md).

``protege experiment TEAM.toml`` runs the protocol on a team file, once per experiment seed:

(a) **self-observation**: the imitator's recogniser, from a saved self-model when one matches the imitator's
    body, hat, camera, field and self-observation settings (a cache keyed by all of them), else trained now by
    in-process self-observation (the same sim, renderer and vision pipeline);
(b) **demonstrations**: K episodes per demonstrator from seeded random starts, one demonstrator on the field
    at a time (the team file's ``sim.episode_robots`` rotation), or all of them at once on one ball
    (``--together``), the imitator learning online from what vision shows;
(c) **evaluation**: E episodes of every agent from the seed's evaluation starts, its learning frozen: the
    imitator, every demonstrator with its own body, and every baseline on the imitator's body
    (experiment/params.py BASELINE_NAMES; docs/experiment.md says what each is).

Each seed's parts run in the order their inputs allow, serially, in ``--jobs`` processes or on a Ray cluster
(experiment/sweep.py); every finished part is saved, so a stopped run resumes where it stopped. Every row of
one table is played one way (``in-process`` through the runner, or ``launched`` over the real team; vision or
``--truth``), the oracle's row alone on truth and marked.
"""

from __future__ import annotations

import copy
import time
from datetime import datetime
from pathlib import Path
from typing import Callable, Iterable

from ..console.team import Team
from ..runtime.modelfile import write_atomically
from .checkpoints import Checkpoints, Demonstrations, demonstrations_key, run_key
from .combine import SeedResult, combine
from .params import ExperimentParams
from .parts import LAUNCHED_TEAM, POLICY_AGENTS, PartJob, PartOutput
from .plan import Plan, plan_team, self_model, self_model_key
from .progress import Progress
from .report import ExperimentResults
from .sweep import backend_for, run_parts


def default_folder(team: Team, params: ExperimentParams) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    mode = params.mode.replace(", ", "-").replace(" ", "-")
    return Path("runs") / f"experiment-{team.name}-{params.role}-{mode}-{stamp}"


def evaluation_parts(plan: Plan, params: ExperimentParams) -> list[str]:
    """Every evaluation part of a seed: one per agent (launched: the imitator and the demonstrators in one)."""
    others = [b for b in params.baselines]
    if params.in_process:
        return ["imitator", *plan.demonstrators, *others]
    return [LAUNCHED_TEAM, *others]


def episode_total(plan: Plan, params: ExperimentParams) -> int:
    demo = params.demo_episodes * (1 if plan.together else len(plan.demonstrators))
    agents = 1 + len(plan.demonstrators) + len(params.baselines)
    practising = sum(POLICY_AGENTS[a].practises for a in ("imitator", *params.baselines) if a in POLICY_AGENTS)
    return len(params.run_seeds) * (demo + params.eval_episodes * agents + params.practice_episodes * practising)


def run_experiment(team: Team, params: ExperimentParams = ExperimentParams(), *,
                   out: Callable[[str], None] | None = print, folder: str | Path | None = None,
                   progress: Progress | None = None) -> ExperimentResults:
    """Run the protocol (module docstring) on `team`; every figure, ready for the report.

    `folder` holds what the parts write (their payloads, a launched part's logs and state). `progress` (made
    here if not given) keeps every finished episode, for a summary if the run is stopped.
    """
    plan = plan_team(team, params)
    folder = Path(folder or params.out or default_folder(team, params))
    folder.mkdir(parents=True, exist_ok=True)
    if progress is None:
        progress = Progress(0, out)
    progress.total = max(1, episode_total(plan, params))
    seeds = params.run_seeds
    progress.say(f"team {team.name}: imitator {plan.imitator} ({plan.body}); demonstrators "
                 f"{', '.join(f'{d} ({plan.bodies[d]}, {plan.skills[d]})' for d in plan.demonstrators)}; "
                 f"{params.mode}; {params.role} seeds {list(seeds)}; K={params.demo_episodes}, "
                 f"E={params.eval_episodes}, {plan.time_limit:g} s per episode; "
                 f"{'Ray cluster ' + params.cluster if params.cluster else f'{params.jobs} job(s)'}")
    t0 = time.monotonic()
    rec, model, source = self_model(plan, params, progress.say)
    progress.say(f"self-model: {source}")
    model_bytes = Path(model).read_bytes()
    model_key = self_model_key(plan)[1] if not params.self_model else str(model)
    key = run_key(team.raw, params, model_key, plan.together)
    watching = demonstrations_key(team.raw, params, model_key, plan.together)
    parts = evaluation_parts(plan, params)
    checkpoints = {s: Checkpoints(folder, s, key, watching) for s in seeds}
    found: dict[int, SeedResult] = {}

    def job(seed: int, part: str, demo: Demonstrations | None = None) -> PartJob:
        return PartJob(team=copy.deepcopy(team.raw), source=str(team.source or ""), params=params, seed=seed,
                       part=part, model=model_bytes, demonstrations=demo.to_dict() if demo is not None else None,
                       state=demo.state if demo is not None else b"",
                       folder=str((folder / f"seed-{seed}" / part).resolve()) if not params.in_process else "")

    def evaluations(seed: int, demo: Demonstrations) -> Iterable[PartJob]:
        result = found.setdefault(seed, SeedResult(seed, demo, {}))
        for part in parts:
            done = checkpoints[seed].load(f"eval-{part}")
            if done is not None:
                result.evaluations[part] = done
                progress.skip(params.eval_episodes * (1 + len(plan.demonstrators) if part == LAUNCHED_TEAM else 1),
                              f"seed {seed}: evaluation of {part}", checkpoints[seed].path(f"eval-{part}"))
            else:
                yield job(seed, part, demo)

    ready: list[PartJob] = []
    own = {s: checkpoints[s].demonstrations() for s in seeds}
    borrowed = {s: checkpoints[s].borrow(Checkpoints(Path(params.demonstrations_from), s, key, watching))
                for s in seeds if params.demonstrations_from and own[s] is None}
    for seed, demo in borrowed.items():  # every seed's checked before any is copied
        checkpoints[seed].save_demonstrations(demo)
        progress.total = max(1, progress.total - len(demo.watched))
        progress.say(f"seed {seed}: demonstrations: reused from {demo.copied_from} (watched with the same "
                     f"settings), copied to {checkpoints[seed].path('demonstrations')}")
    for seed in seeds:
        demo = own[seed]
        if seed in borrowed:
            ready.extend(evaluations(seed, borrowed[seed]))
        elif demo is None:
            ready.append(job(seed, "demonstrations"))
        else:
            progress.skip(len(demo.watched), f"seed {seed}: demonstrations", checkpoints[seed].path("demonstrations"))
            ready.extend(evaluations(seed, demo))

    def on_done(finished: PartJob, output: PartOutput) -> Iterable[PartJob]:
        progress.absorb(output.played)
        ck = checkpoints[finished.seed]
        if finished.part == "demonstrations":
            demo = Demonstrations.from_dict(output.payload, output.state)
            ck.save_demonstrations(demo)
            return list(evaluations(finished.seed, demo))
        ck.save(f"eval-{finished.part}", output.payload)
        found[finished.seed].evaluations[finished.part] = output.payload
        return []

    run_parts(backend_for(params.jobs, params.cluster, out, progress), ready, on_done)
    results = combine(plan, params, [found[s] for s in seeds], rec, self_model_source=source)
    results.extra["wall_seconds"] = round(time.monotonic() - t0, 1)
    copied = {s: found[s].demo.copied_from for s in seeds}
    if any(copied.values()):
        results.extra["demonstrations_from"] = {
            "folders": sorted({f for f in copied.values() if f}), "seeds": [s for s in seeds if copied[s]]}
    write_atomically(folder / "run-key.txt", key + "\n")
    return results

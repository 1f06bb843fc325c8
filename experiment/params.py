"""Every setting of the experiment in one place, and the roles of its seeds.

Seeds have roles. **Tuning** seeds (100–999; default 101–110) are for every parameter search and every "tried,
no better" table; **headline** seeds (1–99; default 1–5) only for reported figures. A parameter chosen by
looking at headline results is a defect however good it looks: results.json names the role of the seeds it
reports, and one run never mixes roles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from ..sim.runner import RunnerParams
from .baselines import BaselineParams
from .metrics import CauseParams, MetricsParams
from .report import ReportParams

#: Seed roles: headline seeds carry the reported figures, tuning seeds every parameter choice.
HEADLINE_SEEDS: tuple[int, ...] = (1, 2, 3, 4, 5)
TUNING_SEEDS: tuple[int, ...] = tuple(range(101, 111))
ROLE_RANGES: dict[str, range] = {"headline": range(1, 100), "tuning": range(100, 1000)}
#: A headline seed s practises from the starts of tuning seed PRACTICE_BASE + s (never an evaluation start).
PRACTICE_BASE = 900

#: Every agent the experiment knows besides the imitator and the demonstrators, in table order.
BASELINE_NAMES: tuple[str, ...] = ("no_behaviours", "no_practice", "no_conditioning", "pooled", "primitives_only",
                                   "awknn", "bc", "bc_best", "mimic_best", "random", "oracle")


def seed_role(seed: int) -> str:
    """'headline' or 'tuning' (ValueError for a seed in neither range)."""
    for role, seeds in ROLE_RANGES.items():
        if seed in seeds:
            return role
    raise ValueError(f"seed {seed} has no role: headline seeds are 1-99, tuning seeds 100-999")


class ExperimentError(RuntimeError):
    """The experiment cannot run as asked (a bad team for it, a launch that failed)."""


def in_process_mode(truth: bool, frame_delay: int) -> str:
    """What an in-process row says of how it was played: truth or vision, and the runner's frame delay when it is
    not the default (the launched team's)."""
    mode = "in-process, truth" if truth else "in-process, vision"
    if frame_delay == RunnerParams.frame_delay:
        return mode
    return mode + (", no frame delay" if frame_delay == 0 else f", {frame_delay} frames late")


@dataclass(frozen=True)
class ExperimentParams:
    """Every default of the experiment (the CLI's flags override them by name)."""

    seeds: tuple[int, ...] = ()  # experiment seeds; () = the role's defaults
    role: Literal["headline", "tuning"] = "headline"  # what the seeds are for (see the module docstring)
    demo_episodes: int = 6  # K: demonstration episodes per demonstrator (together: K episodes in all)
    eval_episodes: int = 10  # E: evaluation starts per seed (every agent plays each)
    time_limit: float = 0.0  # s per episode; 0 = the team file's episodes.time_limit
    in_process: bool = False  # one process (the runner) instead of the launched team
    truth: bool = False  # everything on truth poses (in-process sweeps; the report says so)
    together: bool | None = None  # demonstrators all at once; None = the team file decides (no rotation = together)
    baselines: tuple[str, ...] = BASELINE_NAMES
    jobs: int = 1  # parts of the protocol run at once in this machine's processes (seeds, then agents)
    cluster: str = ""  # a Ray cluster's address ("local": start one here) to run the parts on instead
    seed_stride: int = 1000  # placement seeds of experiment seed s start at s * seed_stride
    demo_offset: int = 1  # ... demonstrations at + demo_offset
    eval_offset: int = 500  # ... evaluation at + eval_offset (never a demonstration's start)
    practice_episodes: int = 10  # P: episodes the imitator (and each ablation that practises) plays, learning from
    # its own play, before its evaluation (0: none; the evaluation itself is always frozen)
    practice_offset: int = 800  # practice placements at + practice_offset, of a tuning-role seed (practice_seed)
    out: str = ""  # report folder; "" = runs/experiment-<team>-<mode>-<time>
    self_model: str = ""  # a recogniser file to use as is ("" = the cache, else self-observation now)
    demonstrations_from: str = ""  # a run folder whose demonstrations of these seeds this run reuses, when they
    # were watched with the same settings (only how the imitator plays or is evaluated may differ)
    cache_dir: str = "runs/experiment-cache"  # where matching self-models are kept
    trajectory_every: int = 3  # keep every n-th frame of the truth trajectories (runner and evaluator)
    lp_history_seed: int | None = None  # whose LP history and repertoire the pictures show (None = the first seed)
    launch_wall_factor: float = 6.0  # launched: a launch is given up after this x its sim seconds (+ slack)
    launch_slack: float = 120.0  # s of wall time added to that bound (start-up, shutdown)
    loop_turn: float = 1.5 * math.pi  # rad: a behaviour turning this much in all is a loop
    recognition_latency: float = 0.3  # s after a command's nominal end its motion may still be seen
    runner: RunnerParams = RunnerParams()
    baseline: BaselineParams = BaselineParams()
    metrics: MetricsParams = MetricsParams()
    causes: CauseParams = CauseParams()
    report: ReportParams = ReportParams()
    extra: dict[str, str] = field(default_factory=dict)  # free notes written into results.json (e.g. a command)

    def __post_init__(self) -> None:
        if self.role not in ROLE_RANGES:
            raise ValueError(f"experiment: role must be one of {', '.join(ROLE_RANGES)}, not {self.role!r}")
        roles = {seed_role(s) for s in self.seeds}
        if roles - {self.role}:
            wrong = [s for s in self.seeds if seed_role(s) != self.role]
            raise ValueError(f"experiment: seeds {wrong} are not {self.role} seeds ({self.role} seeds are "
                             f"{ROLE_RANGES[self.role].start}-{ROLE_RANGES[self.role].stop - 1}); a run has one role")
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
        if self.practice_episodes < 0:
            raise ValueError("experiment: practice_episodes must be >= 0")
        if not (self.eval_offset + self.eval_episodes <= self.practice_offset
                and self.practice_offset + self.practice_episodes <= self.seed_stride):
            raise ValueError("experiment: the practice starts must come after the evaluation starts and fit in "
                             "seed_stride (practice_offset, practice_episodes)")
        if self.jobs < 1:
            raise ValueError("experiment: jobs must be >= 1")

    @property
    def run_seeds(self) -> tuple[int, ...]:
        """The seeds this run plays: the given ones, else the role's defaults."""
        return self.seeds or (HEADLINE_SEEDS if self.role == "headline" else TUNING_SEEDS)

    @property
    def mode(self) -> str:
        """How every row of this run's table is played (the oracle's own row says truth)."""
        if self.in_process:
            return in_process_mode(self.truth, self.runner.frame_delay)
        return "launched, truth" if self.truth else "launched, vision"

    def demo_seed(self, seed: int) -> int:
        """Placement seed of the first demonstration round of experiment seed `seed`."""
        return seed * self.seed_stride + self.demo_offset

    def eval_seed(self, seed: int) -> int:
        """Placement seed of the first evaluation start of experiment seed `seed`."""
        return seed * self.seed_stride + self.eval_offset

    def practice_seed(self, seed: int) -> int:
        """Placement seed of the first practice start of experiment seed `seed`: always of a tuning-role seed
        (a headline seed s practises on tuning seed 900 + s), at an offset no demonstration or evaluation uses."""
        base = seed if seed_role(seed) == "tuning" else PRACTICE_BASE + seed
        return base * self.seed_stride + self.practice_offset


#: --quick: one seed, few short episodes (make demo).
QUICK = {"seeds": (1,), "demo_episodes": 2, "eval_episodes": 2, "practice_episodes": 2, "time_limit": 45.0}

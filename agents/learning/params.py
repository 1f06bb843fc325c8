"""Every constant of the learning core, in one frozen dataclass (the team file's ``[imitator]`` table sets them).

Units: metres, radians, seconds; confidences and permanencies are unitless. docs/learning.md says what each
one does and which of them the paper leaves open.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping


@dataclass(frozen=True)
class LearningParams:
    # ---- forward model: the prediction matrix
    confidence_step: float = 0.1  # confidence change per evaluated prediction (right: times the LP / main_rate)
    creation_threshold: float = 0.5  # a confidence above this creates the pair behaviour (then resets to 1/n)
    main_rate: float = 0.5  # the imitator's own fixed learning rate: its main model's "LP" for confidence steps
    right_tol_xy: float = 0.02  # m: a prediction is right if it is the observed item, or its predicted change
    right_tol_theta: float = 0.15  # rad: ... lands within these of the observed change (position, heading)
    max_sequence: int = 12  # primitives in a non-parameterized behaviour; a longer pair is not created
    max_k: int = 60  # longest run a parameterized behaviour matches as one item (a longer run is split): the
    # tank's 1.7 cm steps cross a metre in 60
    lookahead: int = 64  # pending primitive pieces held while a longer match may still come (>= max_k)
    freeze_k: bool = False  # a pair whose first item is parameterized is created with that item at the k it
    # had (True), or not at all (False: one behaviour per k of it is what parameterized behaviours avoid)
    max_behaviours: int = 64  # per model; beyond it the least permanent non-permanent behaviour is dropped
    # ---- permanency
    perm_max: float = 1.0  # permanency lies in [0, perm_max]; new and buffered behaviours start at the midpoint
    perm_upper: float = 0.9  # above this a behaviour is permanent in its model (no longer decays)
    perm_step: float = 0.05  # permanency gained when its model predicts the behaviour right
    decay_scale: float = 0.01  # a demonstrator model's decay per prediction step: decay_scale * (1 - LP)
    main_decay: float = 0.0005  # the candidate buffer's fixed decay per main-model step (the imitator's own rate)
    main_useful_only: bool = True  # the main model raises a candidate's permanency only if it is useful
    compare_step: float = 0.03  # permanency the faster behaviour gains and the slower loses in a comparison
    same_outcome_tol: float = 0.03  # m (weighted change distance): two predicted changes are "the same outcome"
    unused_steps: int = 30  # a sub-behaviour absorbed into a newer one and not matched on its own for this
    # many items of its demonstrator's stream is removed
    # ---- learning preference
    lp_default: float = 0.5  # LP of a demonstrator first seen
    lp_accuracy_rate: float = 0.01  # LP moves this fraction toward 1 (right) or 0 (wrong) per evaluated prediction
    lp_outcome_rate: float = 0.2  # LP moves this fraction (times the clipped usefulness) toward 1 or 0 per item
    lp_buffer_rate: float = 0.1  # LP moves this fraction toward 1 (promoted) or 0 (killed) per buffer decision
    lp_fixed: float = -1.0  # >= 0: every demonstrator's LP is this and never moves (the pooled baseline: 1.0)
    compare: bool = True  # same-outcome behaviours predicted together are compared (off: the pooled baseline)
    # ---- usefulness of an outcome (goal >> ball toward the goal >> robot toward the ball; own goal worst)
    goal_value: float = 1.0  # a goal in the attacked net
    own_goal_value: float = 1.0  # a goal in the own net (counted negative; at least goal_value)
    ball_weight: float = 0.8  # per metre the ball came closer to the attacked goal
    robot_weight: float = 0.2  # per metre the robot came closer to the ball
    useful_min: float = 0.002  # an item whose mean usefulness is above this is "useful"
    usefulness_memory: int = 20  # items in an item's running mean of usefulness (older ones fade)
    # ---- gaps
    angle_length: float = 0.1  # m per rad: heading error in the weighted change distance (gaps, comparisons)
    gap_max_distance: float = 0.05  # m: a gap no item comes this close to stays unbridged (breaks the context)
    gap_tie_tol: float = 0.01  # m: items this close to the best distance tie; the shortest duration wins
    # ---- bounds
    max_demonstrators: int = 16  # models kept (one per demonstrator) besides the main model

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"{f.name} must be finite, got {v!r}")
        positive = ("confidence_step", "main_rate", "right_tol_xy", "right_tol_theta", "perm_max", "perm_step",
                    "angle_length", "goal_value")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        nonneg = ("decay_scale", "main_decay", "compare_step", "same_outcome_tol", "gap_max_distance",
                  "gap_tie_tol", "robot_weight", "useful_min")
        for name in nonneg:
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        unit = ("creation_threshold", "main_rate", "lp_default", "lp_accuracy_rate", "lp_outcome_rate",
                "lp_buffer_rate")
        for name in unit:
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        if not self.perm_max / 2.0 < self.perm_upper < self.perm_max:
            raise ValueError("perm_upper must lie between the midpoint of [0, perm_max] and perm_max")
        if self.main_rate == 0:
            raise ValueError("main_rate must be > 0")
        if self.max_sequence < 2:
            raise ValueError("max_sequence must be >= 2 (a pair of primitives)")
        if self.max_k < 2:
            raise ValueError("max_k must be >= 2")
        if self.lookahead < self.max_k:
            raise ValueError("lookahead must be >= max_k, or a run of max_k could never be seen whole")
        if self.max_behaviours < 1 or self.max_demonstrators < 1:
            raise ValueError("max_behaviours and max_demonstrators must be >= 1")
        if self.unused_steps < 1 or self.usefulness_memory < 1:
            raise ValueError("unused_steps and usefulness_memory must be >= 1")
        # the paper's order of usefulness: an own goal is the worst, a goal outweighs pushing the ball a metre,
        # and a metre of ball toward the goal outweighs a metre of robot toward the ball
        if self.lp_fixed > 1.0:
            raise ValueError("lp_fixed must be in [0, 1] (or < 0: LP learned)")
        if self.own_goal_value < self.goal_value:
            raise ValueError("own_goal_value must be >= goal_value (an own goal is the worst outcome)")
        if not self.goal_value > self.ball_weight > self.robot_weight:
            raise ValueError("need goal_value > ball_weight > robot_weight (goal >> ball to goal >> robot to ball)")

    @property
    def perm_mid(self) -> float:
        """Where new and newly buffered behaviours start: the midpoint of the permanency range."""
        return self.perm_max / 2.0

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "LearningParams":
        """Build from a (team-file) mapping; an unknown key is an error that names the known ones."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"unknown learning parameter(s) {', '.join(unknown)}; known: {', '.join(known)}")
        kw: dict[str, Any] = {}
        for k, v in data.items():
            default = getattr(cls, k)
            if isinstance(default, bool):
                if not isinstance(v, bool):
                    raise ValueError(f"{k} must be true or false, got {v!r}")
            elif isinstance(default, int):
                if isinstance(v, bool) or not isinstance(v, int):
                    raise ValueError(f"{k} must be an integer, got {v!r}")
            elif isinstance(default, float):
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ValueError(f"{k} must be a number, got {v!r}")
                v = float(v)
            kw[k] = v
        return cls(**kw)

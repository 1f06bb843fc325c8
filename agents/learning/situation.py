"""What vision showed at an instant, and what an item did: the only facts the learning may judge by.

A situation comes from vision (a robot's pose and the ball, field frame), an outcome from two situations
and the referee's episode events; never from ground truth or a teammate's message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ...runtime.geometry import DEFAULT_FIELD, FieldSpec
from .params import LearningParams


def _finite(*values: object) -> bool:
    try:
        return all(not isinstance(v, bool) and math.isfinite(float(v)) for v in values)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False


@dataclass(frozen=True)
class Situation:
    """What a robot knows of the field at an instant: its pose and the ball, as vision saw them (field frame, +x
    toward the attacked goal). The one situation type: learning judges items by it, acting decides in it."""

    x: float
    y: float
    theta: float
    ball: tuple[float, float] | None = None  # None: the ball was not seen (nor is its track trusted)
    t: float = 0.0  # s (sim time under a sim clock): when
    ball_age: float = 0.0  # s since the ball was last actually seen (0: seen now; more: the tracker's estimate)

    def __post_init__(self) -> None:
        if not _finite(self.x, self.y, self.theta, self.t, self.ball_age):
            raise ValueError(f"non-finite robot pose in a situation: {(self.x, self.y, self.theta, self.t)!r}")
        for name in ("x", "y", "theta", "t", "ball_age"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.ball is not None:
            if len(self.ball) != 2 or not _finite(*self.ball):
                raise ValueError(f"the ball must be a finite (x, y) pair or None, got {self.ball!r}")
            object.__setattr__(self, "ball", (float(self.ball[0]), float(self.ball[1])))

    def ball_goal_distance(self, field: FieldSpec = DEFAULT_FIELD) -> float | None:
        """Distance (m) from the ball to the centre of the attacked goal's mouth (+half_length, 0)."""
        if self.ball is None:
            return None
        return math.hypot(field.half_length - self.ball[0], self.ball[1])

    def robot_ball_distance(self) -> float | None:
        """Distance (m) from the robot's centre to the ball."""
        if self.ball is None:
            return None
        return math.hypot(self.ball[0] - self.x, self.ball[1] - self.y)

    def to_list(self) -> list[float | None]:
        """Plain values for a save file: [x, y, theta, ball_x, ball_y, ball_age] (ball entries None when unseen)."""
        bx, by = self.ball if self.ball is not None else (None, None)
        return [self.x, self.y, self.theta, bx, by, self.ball_age]

    @classmethod
    def from_list(cls, v: list[float | None]) -> "Situation":
        ball = None if v[3] is None else (float(v[3]), float(v[4]))  # type: ignore[arg-type]
        age = float(v[5]) if len(v) > 5 and v[5] is not None else 0.0  # type: ignore[arg-type]
        return cls(float(v[0]), float(v[1]), float(v[2]), ball, ball_age=age)  # type: ignore[arg-type]

    def state(self) -> tuple[float, ...]:
        """[x, y, theta, ball_x, ball_y, ball_age] as acting reads a situation (NaN ball when there is none)."""
        bx, by = self.ball if self.ball is not None else (math.nan, math.nan)
        return (self.x, self.y, self.theta, bx, by, self.ball_age)


@dataclass(frozen=True)
class Outcome:
    """What an item did, from vision and the referee only."""

    d_ball_goal: float = 0.0  # after - before (m); negative = the ball came closer to the attacked goal (useful)
    d_robot_ball: float = 0.0  # after - before (m); negative = the robot came closer to the ball (useful)
    goal: bool = False  # the referee said goal (attacked net) right after or during the item
    own_goal: bool = False  # the referee said goal in the own net

    def __post_init__(self) -> None:
        if not _finite(self.d_ball_goal, self.d_robot_ball):
            raise ValueError(f"non-finite outcome {self!r}")
        object.__setattr__(self, "d_ball_goal", float(self.d_ball_goal))
        object.__setattr__(self, "d_robot_ball", float(self.d_robot_ball))


def outcome(before: Situation | None, after: Situation | None, *, goal: bool = False, own_goal: bool = False,
            field: FieldSpec = DEFAULT_FIELD) -> Outcome:
    """The outcome between two situations; a distance not measurable at both ends counts as no change."""
    d_bg = d_rb = 0.0
    if before is not None and after is not None:
        b0, b1 = before.ball_goal_distance(field), after.ball_goal_distance(field)
        if b0 is not None and b1 is not None:
            d_bg = b1 - b0
        r0, r1 = before.robot_ball_distance(), after.robot_ball_distance()
        if r0 is not None and r1 is not None:
            d_rb = r1 - r0
    return Outcome(d_bg, d_rb, bool(goal), bool(own_goal))


def usefulness(o: Outcome, p: LearningParams) -> float:
    """> 0 useful, < 0 harmful. The weights keep the paper's order: goal >> ball to goal >> robot to ball,
    an own goal the worst (LearningParams validates it)."""
    u = -p.ball_weight * o.d_ball_goal - p.robot_weight * o.d_robot_ball
    if o.goal:
        u += p.goal_value
    if o.own_goal:
        u -= p.own_goal_value
    return u

"""The acting policy on a small kinematic soccer world whose answers are known.

The world here is deliberately simple (a disc robot that pushes a ball it drives
into); the demonstrator that fills the policy's memory is a hand-written
controller of this test. The policy itself only ever sees its options' predicted
changes and the demonstrator's experiences.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from protege.agents.learning.situation import Situation

from protege.agents.acting.policy import (
    ActingParams, EpisodeItem, Executor, ExperienceMemory, Option, Policy, compose, compose_changes, make_option,
    situation_features,
)
from protege.runtime.geometry import DEFAULT_FIELD, wrap_angle

EFFECTS = {"forward": ((0.045, 0.0, 0.0), 0.3), "backward": ((-0.045, 0.0, 0.0), 0.3),
           "turn_left": ((0.0, 0.0, 0.4), 0.3), "turn_right": ((0.0, 0.0, -0.4), 0.3)}
HL, HW = DEFAULT_FIELD.half_length, DEFAULT_FIELD.half_width
REACH = 0.075 + 0.021  # robot radius + ball radius


def usefulness(d_ball_goal: float, d_robot_ball: float) -> float:
    return -1.0 * d_ball_goal - 0.3 * d_robot_ball


class ToyWorld:
    """Kinematic: a primitive moves the robot by its nominal change; the ball is pushed out of the robot's disc."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.ball = (float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.5, 0.5)))
        while True:
            x, y = float(rng.uniform(-1.2, 1.2)), float(rng.uniform(-0.65, 0.65))
            if math.hypot(x - self.ball[0], y - self.ball[1]) > 0.3:
                break
        self.robot = (x, y, float(rng.uniform(-math.pi, math.pi)))
        self.t = 0.0
        self.outcome = ""

    def execute(self, name: str) -> None:
        change, dur = EFFECTS[name]
        x0, y0, _ = self.robot
        n = 5
        for i in range(n):
            x, y, th = compose(*self.robot, tuple(c / n for c in change))
            x, y = min(max(x, -HL + 0.02), HL - 0.02), min(max(y, -HW + 0.08), HW - 0.08)
            self.robot = (x, y, th)
            bx, by = self.ball
            d = math.hypot(bx - x, by - y)
            if d < REACH:
                ux, uy = ((bx - x) / d, (by - y) / d) if d > 1e-9 else (math.cos(th), math.sin(th))
                bx, by = x + ux * REACH, y + uy * REACH
                if abs(by) > 0.25:
                    bx = min(bx, HL - 0.021)
                by = min(max(by, -HW + 0.021), HW - 0.021)
                self.ball = (bx, by)
        self.t += dur
        if self.ball[0] > HL - 0.12 and abs(self.ball[1]) < 0.25:  # the toy goal line
            self.outcome = "goal"

    def view(self) -> Situation:
        return Situation(*self.robot, self.ball)


def expert(view: Situation) -> str:
    """The test's demonstrator: get behind the ball on the goal line, then push."""
    bx, by = view.ball
    gx, gy = HL + 0.1, 0.0
    ang = math.atan2(gy - by, gx - bx)
    tx, ty = bx - 0.13 * math.cos(ang), by - 0.13 * math.sin(ang)
    behind = math.hypot(view.x - tx, view.y - ty) < 0.06
    target = (gx, gy) if behind else (tx, ty)
    want = math.atan2(target[1] - view.y, target[0] - view.x)
    err = wrap_angle(want - view.theta)
    if abs(err) > 0.45:
        return "turn_left" if err > 0 else "turn_right"
    return "forward"


def demonstrate(memory: ExperienceMemory, seeds, limit: float = 60.0) -> int:
    goals = 0
    for seed in seeds:
        w = ToyWorld(seed)
        items = []
        while w.t < limit and not w.outcome:
            v = w.view()
            name = expert(v)
            d0 = DEFAULT_FIELD.half_length - v.ball[0], v.ball[1]
            bg0, rb0 = math.hypot(*d0), math.hypot(v.ball[0] - v.x, v.ball[1] - v.y)
            t0 = w.t
            w.execute(name)
            v1 = w.view()
            bg1 = math.hypot(DEFAULT_FIELD.half_length - v1.ball[0], v1.ball[1])
            rb1 = math.hypot(v1.ball[0] - v1.x, v1.ball[1] - v1.y)
            u = usefulness(bg1 - bg0, rb1 - rb0) + (3.0 if w.outcome == "goal" else 0.0)
            bx, by = v1.ball[0] - v.ball[0], v1.ball[1] - v.ball[1]
            c, s = math.cos(v.theta), math.sin(v.theta)
            items.append(EpisodeItem((name,), situation_features(v.x, v.y, v.theta, v.ball), t0, 0.3, u,
                                     (c * bx + s * by, -s * bx + c * by)))
        goals += w.outcome == "goal"
        memory.add_episode("expert", items)
    return goals


def options() -> list[Option]:
    opts = [make_option(n, (n,), EFFECTS) for n in EFFECTS]
    opts += [make_option(f"forward x{k}", ("forward",) * k, EFFECTS) for k in (2, 4, 6)]
    return opts


def play(policy: Policy, seed: int, limit: float = 60.0) -> tuple[str, float]:
    w = ToyWorld(seed)
    ex = Executor(policy.params)
    ex_option = None
    while w.t < limit and not w.outcome:
        v = w.view()
        name, why = ex.next_primitive(v)
        if why == "robot":
            policy.failed(ex_option)
        if name is None:
            choice = policy.choose(v)
            ex_option = choice.option
            ex.begin(choice, v)
            name, _ = ex.next_primitive(v)
        w.execute(name)
    return w.outcome, w.t


def test_compose_changes_is_se2_not_a_sum():
    quarter = (0.0, 0.0, math.pi / 2)
    x, y, th = compose_changes([(0.1, 0.0, 0.0), quarter, (0.1, 0.0, 0.0)])
    assert (x, y) == pytest.approx((0.1, 0.1))
    assert th == pytest.approx(math.pi / 2)


def test_situation_features_body_invariant():
    # the same situation seen from a rotated and translated field position gives the same range and bearing
    a = situation_features(0.0, 0.0, 0.0, (0.3, 0.0))
    b = situation_features(0.5, 0.2, math.pi / 2, (0.5, 0.5))
    assert a[0] == pytest.approx(b[0]) and a[1] == pytest.approx(b[1])
    assert situation_features(0.0, 0.0, 0.0, None) is None


def test_returns_discount_what_follows():
    mem = ExperienceMemory(ActingParams(discount_half_life=1.0))
    f = np.zeros(4)
    mem.add_episode("d", [EpisodeItem(("forward",), f, 0.0, 1.0, 0.0), EpisodeItem(("forward",), f, 1.0, 1.0, 2.0)])
    first, second = mem.experiences[1], mem.experiences[0]  # stored last to first
    assert second.ret == pytest.approx(2.0)
    assert first.ret == pytest.approx(1.0)  # half of 2, one half-life later


def test_memory_refuses_non_finite():
    mem = ExperienceMemory()
    with pytest.raises(ValueError):
        mem.add_episode("d", [EpisodeItem(("forward",), np.array([np.nan, 0, 0, 0]), 0.0, 0.3, 1.0)])


def test_primitives_only_approaches_the_ball():
    policy = Policy(options(), usefulness, params=ActingParams())
    v = Situation(0.0, 0.0, 0.0, (0.5, 0.0))  # ball straight ahead
    assert policy.choose(v).option.primitives[0] == "forward"


def test_executor_departs_when_the_robot_leaves_its_path():
    """Off the predicted path by more than depart_distance: decide again (a turn made the robot veer)."""
    ex = Executor(ActingParams(depart_progress=0.0))
    opt = make_option("forward x3", ("forward",) * 3, EFFECTS)
    policy = Policy([opt], usefulness)
    v = Situation(0.0, 0.0, 0.0, (1.0, 0.0))
    ex.begin(policy.choose(v), v)
    assert ex.next_primitive(v) == ("forward", "")
    assert ex.next_primitive(Situation(0.045, 0.0, 0.0, (1.0, 0.0))) == ("forward", "")
    name, why = ex.next_primitive(Situation(0.045, 0.0, 0.0, (1.0, 0.0)))  # stuck: 4.5 cm short, within tolerance
    assert (name, why) == ("forward", "")
    name, why = ex.next_primitive(Situation(0.045, 0.0, 0.0, (1.0, 0.0)))  # still stuck: 9 cm short of the prediction
    assert name is None and why == "robot"


def test_executor_departs_when_a_primitive_makes_no_progress():
    """A primitive that moved the robot less than depart_progress of its predicted step failed (a wall, a pinned
    ball), however near the path it still is; one that made most of its step goes on. Turns alike."""
    ex = Executor(ActingParams(depart_progress=0.4))
    policy = Policy([make_option("forward x3", ("forward",) * 3, EFFECTS)], usefulness)
    v = Situation(0.0, 0.0, 0.0, (1.0, 0.0))
    ex.begin(policy.choose(v), v)
    assert ex.next_primitive(v) == ("forward", "")
    assert ex.next_primitive(Situation(0.030, 0.0, 0.0, (1.0, 0.0))) == ("forward", "")  # 2/3 of its step
    name, why = ex.next_primitive(Situation(0.035, 0.0, 0.0, (1.0, 0.0)))  # 0.5 cm of 4.5: blocked
    assert name is None and why == "robot"
    turn = Policy([make_option("turn_left x2", ("turn_left",) * 2, EFFECTS)], usefulness)
    ex.begin(turn.choose(v), v)
    assert ex.next_primitive(v) == ("turn_left", "")
    assert ex.next_primitive(Situation(0.0, 0.0, 0.05, (1.0, 0.0))) == (None, "robot")  # 0.05 of 0.4 rad


def test_learning_is_used_learned_scores_more_than_primitives_only():
    memory = ExperienceMemory()
    demo_goals = demonstrate(memory, range(100, 125))
    assert demo_goals >= 20  # the test's demonstrator really plays
    learned = Policy(options(), usefulness, memory=memory, weights={"expert": 1.0})
    ablation = Policy(options(), usefulness, params=ActingParams())
    starts = range(12)
    learned_goals = sum(play(learned, s)[0] == "goal" for s in starts)
    ablation_goals = sum(play(ablation, s)[0] == "goal" for s in starts)
    assert learned_goals >= ablation_goals + 5, (learned_goals, ablation_goals)
    assert learned_goals >= 8, learned_goals


def test_low_weight_demonstrator_counts_less():
    good = ExperienceMemory()
    f = situation_features(0.0, 0.0, 0.0, (0.3, 0.0))
    good.add_episode("saboteur", [EpisodeItem(("forward",), f, 0.0, 0.3, -1.0)])
    good.add_episode("expert", [EpisodeItem(("forward",), f, 0.0, 0.3, 1.0)])
    trusting = Policy(options(), usefulness, memory=good, weights={"saboteur": 0.05, "expert": 1.0})
    pooled = Policy(options(), usefulness, memory=good, weights={"saboteur": 1.0, "expert": 1.0})
    v = Situation(0.0, 0.0, 0.0, (0.3, 0.0))
    assert trusting.value(v) > pooled.value(v) + 0.2


def test_a_stuck_policy_tries_something_else():
    params = ActingParams(stall_decisions=4)
    policy = Policy(options(), usefulness, params=params, rng=np.random.default_rng(0))
    v = Situation(0.0, 0.0, 0.0, (0.5, 0.0))  # the same view every time: nothing it does changes anything
    names = [policy.choose(v).option.name for _ in range(40)]
    assert policy.stalls >= 5
    assert len(set(names)) > 1  # without the stall rule it would drive "forward" forever
    moving = Policy(options(), usefulness, params=params)
    for i in range(20):
        moving.choose(Situation(0.05 * i, 0.0, 0.0, (1.5, 0.0)))
    assert moving.stalls == 0


def _credit_memory(params: ActingParams) -> ExperienceMemory:
    """Two episodes from the same situation: "forward" set up a goal 12 s later after slow progress; "turn_left"
    pushed the ball quickly toward the goal but into a corner, where it stayed (no goal)."""
    mem = ExperienceMemory(params)
    here = situation_features(0.0, 0.0, 0.0, (0.3, 0.0))
    far = situation_features(0.0, 0.0, 0.0, (2.0, 0.0))  # later items: nowhere near `here`
    slow = [EpisodeItem(("forward",), far, t, 1.0, 0.1) for t in (2.0, 4.0, 6.0, 8.0, 10.0)]
    mem.add_episode("d", [EpisodeItem(("forward",), here, 0.0, 1.0, 0.1), *slow,
                          EpisodeItem(("forward",), far, 12.0, 0.5, 1.0)])  # the goal
    fast = [EpisodeItem(("forward",), far, t, 1.0, 0.4) for t in (1.0, 2.0)]
    mem.add_episode("d", [EpisodeItem(("turn_left",), here, 0.0, 1.0, 0.1), *fast])
    return mem


def test_credit_reaches_the_goal_a_push_set_up():
    # the default half-life credits a goal to the choices that set it up, seconds before
    params = ActingParams()
    policy = Policy(options(), usefulness, memory=_credit_memory(params), weights={"d": 1.0}, params=params)
    assert policy.choose(Situation(0.0, 0.0, 0.0, (0.3, 0.0))).option.name == "forward"
    # a short one (the former 4 s) prefers the quick progress into the corner
    short = ActingParams(discount_half_life=4.0)
    policy = Policy(options(), usefulness, memory=_credit_memory(short), weights={"d": 1.0}, params=short)
    assert policy.choose(Situation(0.0, 0.0, 0.0, (0.3, 0.0))).option.name == "turn_left"

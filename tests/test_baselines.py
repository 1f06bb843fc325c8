"""Baselines as skills, on hand-made demonstrations (no sim)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from protege.agents.demonstrators.skills import Skill
from protege.experiment.baselines import (
    BASELINES,
    BaselineParams,
    BehaviouralCloning,
    Demonstration,
    MimicBest,
    Sample,
    Training,
    make_baseline,
    samples_from_pieces,
    situation_vector,
)
from protege.agents.worldview import WorldView
from protege.hardware.profiles import profile
from protege.runtime.geometry import DEFAULT_FIELD

WHEELED = profile("wheeled")
P = BaselineParams()


@dataclass
class Piece:
    label: str
    start_t: float
    end_t: float


def view(me: tuple[float, float, float], ball: tuple[float, float], t: float = 1.0) -> WorldView:
    v = WorldView()
    v.observe_robot("me", *me, t=t)
    v.observe_ball(*ball, t=t)
    return v


def sit(me: tuple[float, float, float], ball: tuple[float, float]) -> np.ndarray:
    return situation_vector(*me, *ball)


def test_situation_is_the_ball_and_the_goal_in_my_frame():
    s = situation_vector(0.0, 0.0, 0.0, 0.3, 0.0)
    assert s[:2] == pytest.approx([0.3 / P.ball_scale, 0.0])
    assert s[2:4] == pytest.approx([1.0 / P.angle_scale, 0.0])  # the goal dead ahead
    assert s[4] == pytest.approx(DEFAULT_FIELD.half_length / P.goal_scale)
    turned = situation_vector(0.0, 0.0, math.pi / 2, 0.0, 0.3)  # facing +y with the ball at +y: still ahead
    assert turned[:2] == pytest.approx([0.3 / P.ball_scale, 0.0])
    assert turned[3] < 0  # the goal (+x) is now to my right


def test_samples_take_the_situation_at_each_piece_start_and_drop_gaps():
    poses = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 0.1, 0.0, 0.0], [2.0, 0.2, 0.0, 0.0]])
    ball = np.array([[0.0, 0.5, 0.0], [2.0, 0.5, 0.0]])
    pieces = [Piece("forward", 0.0, 1.0), Piece("gap", 1.0, 1.5), Piece("idle", 1.5, 2.0), Piece("turn_left", 2.0, 2.5)]
    got = samples_from_pieces(pieces, poses, ball, source="tank")
    assert [s.primitive for s in got] == ["forward", "turn_left"]
    assert got[0].situation == pytest.approx(sit((0.0, 0.0, 0.0), (0.5, 0.0)))
    assert got[1].situation == pytest.approx(sit((0.2, 0.0, 0.0), (0.5, 0.0)))
    assert got[0].source == "tank"


def _steering_samples() -> list[Sample]:
    """Ball ahead -> forward, ball to the left -> turn_left, to the right -> turn_right (a few of each)."""
    out = []
    for d in (0.2, 0.3, 0.4):
        out.append(Sample(sit((0, 0, 0), (d, 0.0)), "forward"))
        out.append(Sample(sit((0, 0, 0), (0.0, d)), "turn_left"))
        out.append(Sample(sit((0, 0, 0), (0.0, -d)), "turn_right"))
    return out


def test_bc_votes_the_primitive_of_the_nearest_recorded_situations():
    bc = BehaviouralCloning(samples=_steering_samples())
    rng = np.random.default_rng(0)
    assert bc.decide(view((0, 0, 0), (0.35, 0.02)), "me", WHEELED, rng) == "forward"
    assert bc.decide(view((0, 0, 0), (0.02, 0.25)), "me", WHEELED, rng) == "turn_left"
    assert bc.decide(view((0, 0, 0), (0.0, -0.3)), "me", WHEELED, rng) == "turn_right"
    # the same situation elsewhere on the field, turned: ball to my left is still turn_left
    assert bc.decide(view((0.5, 0.2, math.pi / 2), (0.2, 0.2)), "me", WHEELED, rng) == "turn_left"
    assert bc.phase == "clone"


def test_bc_majority_wins_over_one_odd_sample():
    samples = [Sample(sit((0, 0, 0), (0.3, 0.0)), "forward")] * 4 + [Sample(sit((0, 0, 0), (0.3, 0.001)), "backward")]
    bc = BehaviouralCloning(BaselineParams(k=5, distance_weighted=False), samples)
    assert bc.decide(view((0, 0, 0), (0.3, 0.001)), "me", WHEELED, None) == "forward"
    assert BehaviouralCloning(BaselineParams(k=1), samples).decide(
        view((0, 0, 0), (0.3, 0.001)), "me", WHEELED, None) == "backward"


def test_bc_never_picks_what_the_body_lacks_and_idles_without_a_ball():
    samples = [Sample(sit((0, 0, 0), (0.0, 0.3)), "side_step_left")] * 3 + [Sample(sit((0, 0, 0), (0.3, 0.0)), "forward")]
    bc = BehaviouralCloning(samples=samples)
    assert bc.decide(view((0, 0, 0), (0.0, 0.3)), "me", WHEELED, None) == "forward"
    v = WorldView()
    v.observe_robot("me", 0, 0, 0, t=1.0)
    assert bc.decide(v, "me", WHEELED, None) is None and bc.phase == "blind"
    assert BehaviouralCloning().decide(view((0, 0, 0), (0.3, 0)), "me", WHEELED, None) is None
    with pytest.raises(ValueError, match="k"):
        BehaviouralCloning(BaselineParams(k=0))


def test_mimic_best_replays_the_demonstration_with_the_nearest_start():
    near = Demonstration(sit((0, 0, 0), (0.3, 0.0)), ("forward", "step_over", "forward", "turn_left"), "tank")
    far = Demonstration(sit((0, 0, 0), (0.0, 0.3)), ("turn_left", "forward"), "tank")
    m = MimicBest(demonstrations=[far, near])
    v = view((-0.5, 0.1, 0.0), (-0.2, 0.11))  # ball 0.3 ahead: like `near`
    picks = [m.decide(v, "me", WHEELED, None) for _ in range(5)]
    assert m.chosen is near
    assert picks == ["forward", "forward", "turn_left", None, None]  # step_over skipped: not a wheeled primitive
    assert m.phase == "done"
    m.reset()
    assert m.chosen is None
    assert m.decide(view((0, 0, 0), (0.0, 0.3)), "me", WHEELED, None) == "turn_left" and m.chosen is far
    again = MimicBest(BaselineParams(replay_idle_at_end=False), [far])
    assert [again.decide(view((0, 0, 0), (0.0, 0.3)), "me", WHEELED, None) for _ in range(3)] == \
        ["turn_left", "forward", "turn_left"]


def test_training_pools_samples_and_keeps_demonstrations_per_source():
    tr = Training()
    poses = np.array([[0.0, -0.5, 0.0, 0.0], [1.0, -0.4, 0.0, 0.0]])
    ball = np.array([[0.0, -0.2, 0.0]])
    tr.add("tank", [Piece("forward", 0.0, 0.5), Piece("gap", 0.5, 1.0)], poses, ball, seed=3)
    tr.add("twin", [Piece("turn_left", 0.0, 0.5)], poses, ball, seed=3)
    assert [s.primitive for s in tr.samples] == ["forward", "turn_left"]
    assert tr.demonstrations["tank"][0].primitives == ("forward",) and tr.demonstrations["tank"][0].seed == 3
    mimic = make_baseline("mimic_best", demonstrations=tr.demonstrations["tank"])
    assert mimic.decide(view((-0.5, 0.0, 0.0), (-0.2, 0.0)), "me", WHEELED, None) == "forward"


def test_every_baseline_is_a_skill_with_reset():
    for name in BASELINES:
        s = make_baseline(name, samples=_steering_samples())
        assert isinstance(s, Skill) and callable(getattr(s, "reset", None)), name
        s.reset()
        choice = s.decide(view((0, 0, 0), (0.3, 0.0)), "me", WHEELED, np.random.default_rng(1))
        assert choice is None or choice in WHEELED.primitives
    assert BASELINES["oracle"].truth and not BASELINES["bc"].truth
    with pytest.raises(ValueError, match="pooled"):
        make_baseline("pooled")

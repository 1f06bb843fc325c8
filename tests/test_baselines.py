"""Baselines as skills, on hand-made demonstrations (no sim)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from protege.agents.demonstrators.skills import Skill, make_skill
from protege.agents.acting.policy import features_of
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
    read_training,
    situation_distances,
    write_training,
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


def test_the_cloners_see_the_situation_as_the_imitator_s_policy_does():
    s = situation_vector(0.0, 0.0, 0.0, 0.3, 0.0)
    assert s == pytest.approx(features_of(np.array([[0.0, 0.0, 0.0, 0.3, 0.0]]))[0])
    assert s == pytest.approx([0.3, 0.0, 0.0, DEFAULT_FIELD.half_length - 0.3])  # ahead, lined up with the goal
    turned = situation_vector(0.0, 0.0, math.pi / 2, 0.0, 0.3)  # facing +y with the ball at +y: still ahead
    assert turned[:2] == pytest.approx([0.3, 0.0]) and turned[2] < -1.0  # ... but not lined up with the goal
    # a situation a full turn away in angle is the same situation
    assert situation_distances(np.array([[0.3, math.pi - 0.01, 0.0, 1.0]]), np.array([0.3, -math.pi + 0.01, 0.0,
                                                                                          1.0]))[0] < 0.2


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
    mimic = make_baseline("mimic_best", tr, best="tank")
    assert mimic.decide(view((-0.5, 0.0, 0.0), (-0.2, 0.0)), "me", WHEELED, None) == "forward"
    assert [s.source for s in tr.of(["twin"]).samples] == ["twin"]  # bc_best's share: the best one's only
    assert make_baseline("bc_best", tr, best="twin").size == 1 and make_baseline("bc", tr).size == 2


def test_a_launched_robot_loads_what_it_clones_from_the_training_file(tmp_path):
    tr = Training(_steering_samples())
    path = write_training(tr, tmp_path / "bc.json")
    skill = make_skill("protege.experiment.baselines:BehaviouralCloning", {"data": str(path)})
    assert skill.size == len(tr.samples)  # what the robot node builds from its team-file entry
    assert skill.decide(view((0, 0, 0), (0.35, 0.02)), "me", WHEELED, None) == "forward"
    assert read_training(path).to_dict() == tr.to_dict()
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json"):
        read_training(tmp_path / "bad.json")


def test_every_baseline_is_a_skill_with_reset():
    for name in BASELINES:
        s = make_baseline(name, Training(_steering_samples()), best="")
        assert isinstance(s, Skill) and callable(getattr(s, "reset", None)), name
        s.reset()
        choice = s.decide(view((0, 0, 0), (0.3, 0.0)), "me", WHEELED, np.random.default_rng(1))
        assert choice is None or choice in WHEELED.primitives
    assert BASELINES["oracle"].truth and not BASELINES["bc"].truth
    with pytest.raises(ValueError, match="pooled"):  # a setting of the imitator's own policy, not a skill
        make_baseline("pooled")

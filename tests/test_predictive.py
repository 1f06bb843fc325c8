"""The predictive decision rule (agents/acting/predictive.py, approach.py) on hand-made worlds: each rule of
docs/acting.md, "Deciding by prediction"."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protege.agents.acting.approach import ApproachMap, ApproachParams
from protege.agents.acting.policy import ActingParams, Executor
from protege.agents.acting.predictive import (
    ContactModel, PredictivePolicy, Seen, SituationCodes, build_predictions, candidates_for, goals,
    situation_features, walls,
)
from protege.agents.learning.situation import Situation
from protege.runtime.geometry import DEFAULT_FIELD

EFFECTS = {"forward": ((0.045, 0.0, 0.0), 0.3), "backward": ((-0.045, 0.0, 0.0), 0.3),
           "turn_left": ((0.0, 0.0, 0.4), 0.3), "turn_right": ((0.0, 0.0, -0.4), 0.3)}
RADIUS, BALL = 0.075, DEFAULT_FIELD.ball_radius
TOUCH = RADIUS + BALL


def _pushes(n: int = 40, rng: np.random.Generator | None = None) -> list[Seen]:
    """A demonstrator of the imitator's size pushing a ball straight ahead of it: the ball goes 1.2x as far
    as the robot (it rolls on a little)."""
    rng = rng or np.random.default_rng(0)
    out = []
    for _ in range(n):
        x, y = rng.uniform(-0.8, 0.5), rng.uniform(-0.4, 0.4)
        lat, gap = rng.uniform(-0.015, 0.015), rng.uniform(0.0, 0.012)
        bx, by = x + TOUCH + gap, y + lat
        out.append(Seen("demo", "forward", "", ("forward",), (x, y, 0.0, bx, by, 0.0),
                        (x + 0.045, y, 0.0, bx + 0.054, by, 0.0), (0.045, 0.0, 0.0), 0.3, 0.0))
    return out


def _items(behaviours: bool = True) -> list:
    items = [(n, [(n, (n,))]) for n in EFFECTS]
    if behaviours:
        items.append(("turn_left+(forward x k)", [(f"turn_left+(forward x{k})", ("turn_left",) + ("forward",) * k)
                                                  for k in range(1, 5)]))
    return items


def _policy(behaviours: bool = True, **acting) -> PredictivePolicy:
    params = ActingParams(behaviours=behaviours, **acting)
    return PredictivePolicy(candidates_for(_items(behaviours), EFFECTS), EFFECTS, [], {"demo": 1.0}, params,
                            radius=RADIUS, pieces=_pushes())


def test_the_contact_model_learns_the_push_and_nothing_where_nothing_was_seen():
    policy = _policy()
    push = policy.contact.predict("forward", np.array([0.006, 0.15]), np.array([0.0, 0.0]), 0.045)
    assert push[0] == pytest.approx([0.054, 0.0], abs=1e-9)  # in contact: the learned 1.2 m per m travelled
    assert push[1] == pytest.approx([0.0, 0.0])  # 15 cm ahead: never seen, nothing predicted
    assert policy.radii["demo"] == pytest.approx(RADIUS, abs=0.004)  # its body read off where it moved the ball


def test_the_approach_map_values_behind_the_ball_above_in_front_of_it():
    """Value iteration on the learned models: a robot behind the ball facing the goal is worth more than one
    the same distance in front of it, and one in front is worth more than nothing (it can go around)."""
    m = _policy().approach
    goal = (DEFAULT_FIELD.half_length, 0.0)
    behind = m.value(np.array([[0.0 - TOUCH - 0.01, 0.0, 0.0, 0.0, 0.0]]), goal)[0]
    in_front = m.value(np.array([[0.0 + TOUCH + 0.01, 0.0, math.pi, 0.0, 0.0]]), goal)[0]
    assert behind > 2 * in_front > 0
    # ... because pushing from the front moves the ball the wrong way: a map with no learned push has no such
    # difference
    flat = ApproachMap.build(EFFECTS, ContactModel(), radius=RADIUS, ball_radius=BALL, ball_weight=0.8,
                             robot_weight=0.2, params=ApproachParams(0.6, 0.03, 16, 4.0, 150))
    assert flat.value(np.array([[-TOUCH - 0.01, 0.0, 0.0, 0.0, 0.0]]), goal)[0] == pytest.approx(
        flat.value(np.array([[TOUCH + 0.01, 0.0, math.pi, 0.0, 0.0]]), goal)[0], abs=1e-6)


def test_a_behaviour_is_chosen_over_its_first_primitive_when_its_predicted_effect_is_better():
    """Behind the ball but turned one step right: turning left then pushing does more per second than the turn
    alone, so the behaviour wins, at the k its rollout likes best; without behaviours the turn comes first."""
    policy = _policy()
    view = Situation(0.3 - TOUCH - 0.002, 0.0, -0.4, (0.3, 0.0))
    choice = policy.choose(view)
    scores = dict(choice.scores)
    assert choice.item == "turn_left+(forward x k)" and choice.option.primitives[0] == "turn_left"
    assert scores[choice.option.name] > scores["turn_left"]
    assert len(choice.option.primitives) > 2  # the k its predicted effect likes best, not the shortest
    # the option carries the ball's predicted path: the executor checks the ball against it
    assert len(choice.option.ball_path) == len(choice.option.primitives)
    assert choice.option.ball_path[-1][0] > 0.3 + 0.04
    plain = _policy(behaviours=False).choose(view)
    assert plain.option.primitives == ("turn_left",)


def test_a_running_behaviour_departs_when_the_ball_leaves_its_predicted_path():
    policy = _policy()
    view = Situation(0.3 - TOUCH - 0.002, 0.0, -0.4, (0.3, 0.0))
    choice = policy.choose(view)
    ex = Executor(ActingParams())
    ex.begin(choice, view)
    assert ex.next_primitive(view) == ("turn_left", "")
    turned = Situation(view.x, view.y, 0.0, (0.3, 0.0))
    assert ex.next_primitive(turned) == ("forward", "")
    pushed_aside = Situation(view.x + 0.045, view.y, 0.0, (0.33, 0.12))  # the ball went elsewhere
    assert ex.next_primitive(pushed_aside) == (None, "ball")


def test_the_conditioned_prediction_differs_by_situation():
    """After a forward, this demonstrator turned left when the ball was far and went on forward when it was
    close: the prediction conditioned on the situation's code says so; the bare n x n row cannot."""
    rng = np.random.default_rng(3)
    seen = []
    for _ in range(40):
        for far in (True, False):
            x, y = rng.uniform(-0.5, 0.0), rng.uniform(-0.3, 0.3)
            d = 0.8 if far else TOUCH + 0.005
            seen.append(Seen("demo", "turn_left" if far else "forward", "forward", ("x",),
                             (x, y, 0.0, x + d, y, 0.0), (), (0.0, 0.0, 0.0), 0.3, 0.0))
    feats = situation_features(np.array([s.situation for s in seen]), RADIUS)
    codes = SituationCodes.fit(feats, 8)
    assert codes is not None
    c = codes.codes(feats)
    pred = build_predictions(seen, c, {"demo": 1.0}, main_weight=1.0, self_weight=1.0)
    items = ["forward", "turn_left"]
    far_code, near_code = int(c[0]), int(c[1])
    assert far_code != near_code
    far, model = pred.share("forward", far_code, items)
    near, _ = pred.share("forward", near_code, items)
    assert far[1] > 0.9 and near[0] > 0.9 and model in ("demo", "main")
    bare_far, _ = pred.share("forward", -1, items)
    assert bare_far == pytest.approx([0.5, 0.5], abs=0.02)  # unconditioned: half and half


def test_lp_weights_each_model_and_the_main_model_counts_the_imitators_own_play():
    seen = [Seen("good", "forward", "", ("forward",), (0, 0, 0, 0.5, 0, 0), (), (0, 0, 0), 0.3, 0),
            Seen("bad", "backward", "", ("backward",), (0, 0, 0, 0.5, 0, 0), (), (0, 0, 0), 0.3, 0),
            Seen("self", "turn_left", "", ("turn_left",), (0, 0, 0, 0.5, 0, 0), (), (0, 0, 0), 0.3, 0)]
    pred = build_predictions(seen, np.zeros(3, dtype=int), {"good": 0.9, "bad": 0.1}, main_weight=1.0,
                             self_weight=0.5)
    main = pred.tables["main"][("", 0)]
    assert main == pytest.approx({"forward": 0.9, "backward": 0.1, "turn_left": 0.5})
    assert pred.weights == {"good": 0.9, "bad": 0.1, "main": 1.0}  # "self" is in the main model only
    share, model = pred.share("", 0, ["forward", "backward", "turn_left"])
    assert share[0] > share[2] > share[1]
    assert model == "good"  # the model whose prediction is the most confident, times its weight


def _habit(n: int = 60) -> list[Seen]:
    """A demonstrator that only ever turns left after turning left, wherever it is and the ball."""
    rng = np.random.default_rng(1)
    out = []
    for _ in range(n):
        x, y, th = rng.uniform(-0.8, 0.5), rng.uniform(-0.4, 0.4), rng.uniform(-3.0, 3.0)
        bx, by = rng.uniform(-0.5, 0.8), rng.uniform(-0.5, 0.5)
        out.append(Seen("demo", "turn_left", "turn_left", ("turn_left",), (x, y, th, bx, by, 0.0),
                        (x, y, th + 0.4, bx, by, 0.0), (0.0, 0.0, 0.4), 0.3, 0.0))
    return out


def test_the_prediction_gate_keeps_a_predicted_habit_from_spinning_the_robot_in_place():
    """The spin trap: after a turn, the models predict another turn so strongly that the share outweighs the
    gain of driving at the ball it faces; gated, a share counts only for an item predicted to gain."""
    facing_the_ball = Situation(-0.5, 0.0, 0.0, (0.2, 0.0), t=0.0)
    chosen = {}
    for gate in (False, True):
        policy = PredictivePolicy(candidates_for(_items(), EFFECTS), EFFECTS, _habit(), {"demo": 1.0},
                                  ActingParams(prediction_gate=gate), radius=RADIUS, pieces=_pushes())
        policy.executed("turn_left")
        chosen[gate] = policy.choose(facing_the_ball).option.name
    assert chosen == {False: "turn_left", True: "forward"}


def test_walls_stop_the_robot_and_the_ball_but_the_goal_mouth_lets_them_in():
    f = DEFAULT_FIELD
    x, y = walls(np.array([2.0, 2.0, 0.0]), np.array([0.0, 0.6, 2.0]), RADIUS)
    assert x[0] == pytest.approx(f.half_length + f.goal_depth - RADIUS)  # into the goal, up to its net
    assert x[1] == pytest.approx(f.half_length - RADIUS) and y[2] == pytest.approx(f.half_width - RADIUS)
    scored, own = goals(np.array([f.half_length + BALL + 0.001, f.half_length, -f.half_length - BALL - 0.001]),
                        np.array([0.0, 0.0, 0.1]))
    assert list(scored) == [True, False, False] and list(own) == [False, False, True]


def test_a_ball_already_past_the_line_scores_for_no_item():
    """Vision can put a ball wedged at the post a centimetre inside the mouth, where the referee has called
    nothing: every rollout would start 'in the goal', so every item would score and the choice be a coin toss.
    A goal is the ball crossing the line during the rollout."""
    f = DEFAULT_FIELD
    policy = _policy()
    ball = (f.half_length + BALL + 0.002, -(f.goal_width / 2 - BALL - 0.002))
    view = Situation(ball[0] - TOUCH - 0.15, ball[1], 0.0, ball)
    _end, useful, _path = policy.rollout(view, policy.candidates)
    assert np.all(useful < policy.goal_v / 2)  # no item credited with the goal the ball is already "in"
    outside = Situation(f.half_length - TOUCH - 0.01, 0.0, 0.0, (f.half_length - BALL - 0.002, 0.0))
    _end, useful, _path = policy.rollout(outside, policy.candidates)
    names = [c.option.name for c in policy.candidates]
    assert useful[names.index("forward")] > policy.goal_v / 2  # a push across the line is still a goal


def test_a_decision_records_what_decided_it():
    choice = _policy().choose(Situation(0.0, 0.0, 0.0, (0.5, 0.2)))
    assert choice.path == "prediction" and choice.scores and len(choice.features) == 8
    assert choice.candidates == len(EFFECTS) + 1  # one candidate per item, its best k


"""The learning core on hand-made streams whose right answer is known in advance.

Pieces are built by a small walker that composes the primitives' nominal effects from a start pose, so every
piece carries consistent situations (robot and ball) and the outcomes follow from the geometry.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from protege.agents.learning import (MAIN, Behaviour, ForwardModel, ItemSeen, Learner, LearningParams, Outcome,
                                     Piece, PrimitiveEffect, Situation, compose, compose_all, outcome, usefulness)
from protege.agents.learning.forward_model import ItemStats
from protege.agents.learning.matching import StreamMatcher

TURN = 2 * math.pi / 16  # sixteen turns make a full circle: a spin in place changes nothing
EFFECTS = {
    "forward": PrimitiveEffect("forward", (0.045, 0.0, 0.0), 0.3),
    "backward": PrimitiveEffect("backward", (-0.045, 0.0, 0.0), 0.3),
    "turn_left": PrimitiveEffect("turn_left", (0.0, 0.0, TURN), 0.3),
    "turn_right": PrimitiveEffect("turn_right", (0.0, 0.0, -TURN), 0.3),
}
F, B, TL, TR = "forward", "backward", "turn_left", "turn_right"
FIXED_LP = dict(lp_accuracy_rate=0.0, lp_outcome_rate=0.0)  # LP stays at lp_default: counts follow from params


class Walker:
    """A robot on the field executing primitives exactly; emits pieces with their before/after situations."""

    def __init__(self, x: float = -1.0, y: float = 0.0, th: float = 0.0, ball: tuple[float, float] | None = (0.5, 0.0)):
        self.pose = (x, y, th)
        self.ball = ball
        self.t = 0.0

    def piece(self, label: str, ball_delta: tuple[float, float] = (0.0, 0.0),
              change: tuple[float, float, float] | None = None, duration: float = 0.3) -> Piece:
        ch = EFFECTS[label].change if change is None else change
        before = Situation(*self.pose, self.ball)
        self.pose = compose(self.pose, ch)
        if self.ball is not None:
            self.ball = (self.ball[0] + ball_delta[0], self.ball[1] + ball_delta[1])
        p = Piece(label, self.t, self.t + duration, ch, before, Situation(*self.pose, self.ball))
        self.t += duration
        return p

    def run(self, labels: list[str]) -> list[Piece]:
        return [self.piece(lab) for lab in labels]


def feed(lr: Learner, d: str, pieces: list[Piece], event: str | None = None) -> list[ItemSeen]:
    out: list[ItemSeen] = []
    for p in pieces:
        out += lr.observe(d, p)
    if event is not None:
        out += lr.referee(d, event)
    return out


def check_models(lr: Learner) -> None:
    """Every model's matrix has exactly one row and column per item it knows."""
    for key, m in lr.models().items():
        items = m.items
        assert m.matrix.shape == (len(items), len(items)), key
        assert len(set(items)) == len(items)
        assert set(items) == set(EFFECTS) | set(m.behaviours), key
        assert np.all((m.matrix >= 0) & (m.matrix <= 1))


# ==================================================================== params, situations, items


def test_params_validate_and_load_from_a_table():
    with pytest.raises(ValueError, match="creation_threshold"):
        LearningParams(creation_threshold=1.5)
    with pytest.raises(ValueError, match="perm_upper"):
        LearningParams(perm_upper=0.3)
    with pytest.raises(ValueError, match="goal_value > ball_weight"):
        LearningParams(robot_weight=0.9)
    with pytest.raises(ValueError, match="own_goal_value"):
        LearningParams(own_goal_value=0.5)
    with pytest.raises(ValueError, match="lookahead"):
        LearningParams(max_k=40, lookahead=32)
    with pytest.raises(ValueError, match="finite"):
        LearningParams(perm_step=float("nan"))
    p = LearningParams.from_dict({"creation_threshold": 0.6, "max_k": 10, "main_useful_only": False})
    assert (p.creation_threshold, p.max_k, p.main_useful_only) == (0.6, 10, False)
    with pytest.raises(ValueError, match="unknown learning parameter.*bogus"):
        LearningParams.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="integer"):
        LearningParams.from_dict({"max_k": 2.5})


def test_usefulness_orders_goal_then_ball_then_robot_and_own_goal_worst():
    p = LearningParams()
    before = Situation(-0.5, 0.0, 0.0, (0.0, 0.0))
    assert before.ball_goal_distance() == pytest.approx(1.35)
    assert before.robot_ball_distance() == pytest.approx(0.5)
    ball_moved = outcome(before, Situation(-0.5, 0.0, 0.0, (0.1, 0.0)))
    robot_moved = outcome(before, Situation(-0.4, 0.0, 0.0, (0.0, 0.0)))
    assert ball_moved.d_ball_goal == pytest.approx(-0.1) and robot_moved.d_robot_ball == pytest.approx(-0.1)
    goal, own = Outcome(goal=True), Outcome(own_goal=True)
    u = {k: usefulness(o, p) for k, o in [("goal", goal), ("ball", ball_moved), ("robot", robot_moved),
                                           ("own", own), ("none", Outcome())]}
    assert u["goal"] > u["ball"] > u["robot"] > u["none"] == 0.0
    assert usefulness(Outcome(d_ball_goal=0.1), p) < 0 and usefulness(Outcome(d_robot_ball=0.1), p) < 0
    assert u["own"] < usefulness(Outcome(d_ball_goal=1.0), p)  # worse than pushing the ball a metre away
    assert outcome(before, Situation(0, 0, 0, None)) == Outcome()  # ball unseen: no measurable change
    for bad in ((float("nan"), 0.0, 0.0, None), (0.0, 0.0, 0.0, (float("inf"), 0.0))):
        with pytest.raises(ValueError):
            Situation(*bad)


def test_behaviour_change_composes_rigid_motions_and_parameterized_ones_take_k():
    turn_then_drive = Behaviour.of((TL, F))
    drive_then_turn = Behaviour.of((F, TL))
    a, b = turn_then_drive.change(EFFECTS), drive_then_turn.change(EFFECTS)
    assert a[2] == pytest.approx(b[2]) == pytest.approx(TURN)
    assert a[:2] == pytest.approx((0.045 * math.cos(TURN), 0.045 * math.sin(TURN)))
    assert b[:2] == pytest.approx((0.045, 0.0))  # summing would have made the two equal
    fk = Behaviour.of((F,), repeat=True)
    assert fk.name == "forward x k" and fk.primitives(3) == (F, F, F)
    assert fk.change(EFFECTS, 4) == pytest.approx((0.18, 0.0, 0.0)) and fk.duration(EFFECTS, 4) == pytest.approx(1.2)
    spin = Behaviour.of((TL,) * 16 + (F,))
    assert spin.name == "turn_left*16+forward"
    assert spin.change(EFFECTS) == pytest.approx((0.045, 0.0, 0.0), abs=1e-9)
    assert Behaviour.of((TL, F), repeat=True).name == "(turn_left+forward) x k"
    with pytest.raises(ValueError):
        PrimitiveEffect("a+b", (0, 0, 0), 0.3)


# ==================================================================== forward model and matching


def test_forward_model_grows_and_shrinks_in_place_keeping_confidences():
    m = ForwardModel("d", list(EFFECTS))
    names = []
    for i in range(40):  # past the initial capacity: the array doubles
        b = Behaviour.of((TL,) + (F,) * (i + 1))
        m.add(b)
        names.append(b.name)
        assert m.matrix.shape == (4 + i + 1,) * 2
        assert m.confidence(b.name, F) == pytest.approx(1 / m.n) == m.confidence(F, b.name)
    m.adjust(names[3], names[7], 0.4)
    m.adjust(names[39], names[3], 0.3)
    m.adjust(TL, names[39], 0.2)
    before = {(a, b): m.confidence(a, b) for a in m.items for b in m.items if names[10] not in (a, b)}
    m.remove(names[10])  # the last item moves into its slot
    assert names[10] not in m and m.matrix.shape == (43, 43)
    assert all(m.confidence(a, b) == v for (a, b), v in before.items())
    with pytest.raises(ValueError):
        m.remove(F)


def test_matching_is_greedy_longest_with_bounded_lookahead():
    sm = StreamMatcher()
    sm.rebuild([Behaviour.of((TL, F, F)), Behaviour.of((F,), repeat=True)], key=1)
    assert sm.match([TL, F], final=False, max_k=5) is None  # TL F F may still come
    assert sm.match([TL, F], final=True, max_k=5) == (TL, 1, 1)
    assert sm.match([TL, F, F, F], final=False, max_k=5) == ("turn_left+forward*2", 1, 3)
    assert sm.match([F, F, F], final=False, max_k=5) is None  # the run may go on
    assert sm.match([F, F, F], final=True, max_k=5) == ("forward x k", 3, 3)
    assert sm.match([F, F, TL], final=False, max_k=5) == ("forward x k", 2, 2)
    assert sm.match([F, F, F], final=False, max_k=3) == ("forward x k", 3, 3)  # max_k reached: split
    assert sm.match([F, TL], final=False, max_k=5) == (F, 1, 1)


# ==================================================================== the mechanisms on streams


def test_a_repeated_pair_becomes_a_behaviour_after_the_number_of_right_predictions_the_params_imply():
    p = LearningParams(**FIXED_LP)
    lr = Learner(EFFECTS, ["d"], p)
    # a fresh entry starts at 1/n; each right prediction moves it the fraction step * LP of the way to 1
    c, needed = 1.0 / len(EFFECTS), 0
    while c <= p.creation_threshold:
        c += p.confidence_step * p.lp_default * (1.0 - c)
        needed += 1
    assert needed >= 3
    w, rights, prev, created = Walker(), 0, None, False
    for _ in range(100):
        for lab in (TL, F):
            for s in lr.observe("d", w.piece(lab)):
                if prev == TL and s.item == F and s.predicted == F:
                    assert s.right
                    rights += 1
                prev = s.item
            created = "turn_left+forward" in lr.models()["d"]
            if created:
                break
            assert rights < needed
        if created:
            break
    assert created and rights == needed
    b = lr.models()["d"].behaviours["turn_left+forward"]
    assert b.sequence == (TL, F) and not b.repeat and b.source == "d"
    assert b.permanency == pytest.approx(p.perm_mid - p.decay_scale * (1 - p.lp_default))  # born, then one decay
    assert lr.models()["d"].confidence(TL, F) == pytest.approx(1 / lr.models()["d"].n)  # reset to the default


def test_runs_of_forwards_become_one_parameterized_behaviour_for_every_k():
    p = LearningParams(**FIXED_LP, max_k=8, lookahead=8)
    lr = Learner(EFFECTS, ["d"], p)
    runs = [3, 5, 7, 4, 9, 6]
    last: dict[int, list[tuple[str, int]]] = {}
    for _ in range(8):
        for n in runs:
            w = Walker()
            last[n] = [(s.item, s.k) for s in feed(lr, "d", w.run([F] * n), "reset")]
    m = lr.models()["d"]
    param = [b for b in m.behaviours.values() if b.repeat]
    assert [b.name for b in param] == ["forward x k"]
    assert not [b for b in m.behaviours.values() if set(b.sequence) == {F} and not b.repeat]
    for n in (3, 4, 5, 6, 7):
        assert last[n] == [("forward x k", n)]
    assert last[9] == [("forward x k", 8), (F, 1)]  # longer than max_k: split
    assert {3, 4, 5, 6, 7, 8} <= set(param[0].ks)


def test_behaviours_of_behaviours_form_and_their_sub_behaviours_go_when_unused():
    p = LearningParams(**FIXED_LP, unused_steps=5)
    lr = Learner(EFFECTS, ["d"], p)
    whole = "turn_left+forward+turn_right+backward"
    ever: set[str] = set()
    m = lr.models()["d"]
    for _ in range(300):
        feed(lr, "d", Walker().run([TL, F, TR, B]), "reset")
        ever |= set(m.behaviours)
        if whole in m and not {"turn_left+forward", "turn_right+backward"} & set(m.behaviours):
            break
    assert {"turn_left+forward", "turn_right+backward"} <= ever  # the sub-behaviours existed first
    assert whole in m and m.behaviours[whole].sequence == (TL, F, TR, B)  # flattened, not referencing them
    assert not {"turn_left+forward", "turn_right+backward"} & set(m.behaviours)
    assert lr.counts["removed_unused"] >= 2
    items = feed(lr, "d", Walker().run([TL, F, TR, B]), "reset")
    assert [s.item for s in items] == [whole]
    check_models(lr)


def test_permanency_decays_faster_for_a_low_lp_demonstrator():
    p = LearningParams(**FIXED_LP)
    lr = Learner(EFFECTS, ["good", "poor"], p)
    lr.lp.update(good=0.9, poor=0.2)
    for d in ("good", "poor"):
        lr.models()[d].add(Behaviour.of((B, TR), permanency=p.perm_mid, source=d))  # never in the stream
    steps = {"good": 0, "poor": 0}
    for _ in range(10):
        for d in ("good", "poor"):
            steps[d] += len(feed(lr, d, Walker().run([TL, F, F, TL]), "reset"))
    perm = {d: lr.models()[d].behaviours["backward+turn_right"].permanency for d in steps}
    for d in steps:  # one decay of decay_scale * (1 - LP) per prediction step (item) of its stream
        assert perm[d] == pytest.approx(p.perm_mid - steps[d] * p.decay_scale * (1 - lr.lp[d]))
    loss = {d: (p.perm_mid - perm[d]) / steps[d] for d in steps}
    assert loss["poor"] > 5 * loss["good"] and perm["poor"] < perm["good"]


def _approach(loop: bool) -> list[Piece]:
    """Turn toward the ball, drive, turn, drive; the looper spins a full circle on the way."""
    w = Walker(-1.0, 0.1, -TURN, (0.6, 0.0))
    return w.run([TL] + [F] * 6 + ([TL] * 16 if loop else []) + [TR] + [F] * 6)


def _has_loop(b: Behaviour) -> bool:
    return (b.repeat and b.sequence == (TL,)) or "turn_left*16" in b.name


def test_a_pointless_loop_never_reaches_the_main_model_while_the_straight_path_does():
    lr = Learner(EFFECTS, ["straight", "looper"])
    killed_lp = None
    for _ in range(600):  # a useless candidate dies after perm_mid / main_decay main-model steps (~200 rounds)
        feed(lr, "straight", _approach(False), "reset")
        lp_before = lr.lp["looper"]
        killed = lr.counts["killed"]
        feed(lr, "looper", _approach(True), "reset")
        assert not [b for b in lr.main_repertoire() if b.permanent and _has_loop(b)]
        if lr.counts["killed"] > killed:
            killed_lp = (lp_before, lr.lp["looper"])
        permanent = [b for b in lr.main_repertoire() if b.permanent]
        if killed_lp and any(b.source == "straight" for b in permanent):
            break
    assert killed_lp is not None, "the loop should have entered the buffer and died there"
    assert not any(_has_loop(b) for b in lr.main_repertoire())
    straight = [b for b in lr.main_repertoire() if b.permanent and b.source == "straight"]
    assert straight and all(F in b.sequence for b in straight)
    assert lr.models()["looper"].behaviours["turn_left x k"].permanent  # the looper's own model keeps it
    assert lr.counts["buffered"] >= 2 and lr.counts["promoted"] >= 1
    check_models(lr)


def test_the_faster_of_two_same_outcome_predictions_gains_permanency_the_slower_loses_it():
    p = LearningParams(**FIXED_LP)
    lr = Learner(EFFECTS, ["a", "b"], p)
    fast, slow = Behaviour.of((F, F)), Behaviour.of((TL,) * 16 + (F, F))  # the same change, 2.4 s slower
    for d, beh in (("a", fast), ("b", slow)):
        m = lr.models()[d]
        m.add(beh)
        m.adjust(TR, beh.name, 0.9)  # both models predict their behaviour after a right turn ...
        m.stats[beh.name].add(0.05, p.usefulness_memory)  # ... and both have seen it be useful
    lr.observe("a", Walker().piece(TR))
    assert lr.counts["comparisons"] == 1
    assert fast.permanency == pytest.approx(p.perm_mid - p.decay_scale * (1 - p.lp_default) + p.compare_step)
    assert slow.permanency == pytest.approx(p.perm_mid - p.compare_step)  # b's model does not decay on a's stream
    lr.models()["b"].stats[slow.name].add(-1.0, 1)  # not useful any more: no comparison
    lr.observe("a", Walker().piece(TR))
    assert lr.counts["comparisons"] == 1


def test_a_wrong_prediction_teaches_the_model_what_followed_and_no_row_gets_stuck():
    p = LearningParams(**FIXED_LP, creation_threshold=1.0)  # no behaviours: the matrix alone
    lr = Learner(EFFECTS, ["d"], p)
    m = lr.models()["d"]
    w = Walker()
    for _ in range(30):  # after a left turn comes a forward ...
        feed(lr, "d", [w.piece(TL), w.piece(F)])
    r = p.confidence_step * p.lp_default  # each step moves the row the fraction r toward what followed
    c_f = 1 - (1 - 1 / len(EFFECTS)) * (1 - r) ** 30  # from 1/n, thirty forwards after a left turn
    c_tr = (1 - c_f) / (len(EFFECTS) - 1)
    assert m.confidence(TL, F) == pytest.approx(c_f) and m.confidence(TL, TR) == pytest.approx(c_tr)
    expected = 0
    while c_tr <= c_f:  # when the right turn's entry overtakes the forward's
        c_f, c_tr = c_f * (1 - r), c_tr * (1 - r) + r
        expected += 1
    switched_after = None
    for i in range(40):  # ... then, from now on, a right turn: the model follows what it sees
        out = feed(lr, "d", [w.piece(TL), w.piece(TR)])
        if switched_after is None and out[-1].predicted == TR:
            switched_after = i
    assert switched_after == expected
    assert out[-1].right and m.confidence(TL, TR) > 0.5 > m.confidence(TL, F)
    # rows stay distributions: each entry is how often that item followed, never a stuck row of zeros
    assert np.allclose(m.matrix.sum(axis=1), 1.0)


def test_tied_durations_equal_to_the_nanosecond_go_by_matrix_order():
    m = ForwardModel("d", [F, B])
    durations = {F: 0.30000000000000004, B: 0.3}  # two self-observed means that differ in the last bit
    assert m.predict(F, durations.__getitem__) == (F, 0.5)


def test_an_item_predicted_at_another_k_is_right_and_a_turn_then_any_drive_is_one_behaviour():
    p = LearningParams(**FIXED_LP)
    lr = Learner(EFFECTS, ["d"], p)
    m = lr.models()["d"]
    runs = [2, 5, 3, 1, 4, 6, 2, 3]
    for _ in range(12):
        for n in runs:
            feed(lr, "d", Walker().run([TL] + [F] * n), "reset")
    name = "turn_left+(forward x k)"
    assert name in m
    b = m.behaviours[name]
    assert b.repeat and b.head == 1 and b.unit == (F,) and b.primitives(3) == (TL, F, F, F)
    assert not [x for x in m.behaviours.values() if not x.repeat and x.sequence[0] == TL]  # no fixed variants left
    for n in (1, 3, 6):
        assert [(s.item, s.k) for s in feed(lr, "d", Walker().run([TL] + [F] * n), "reset")] == [(name, n)]
    assert set(runs) <= set(b.ks)
    # the same item up to its repeat count: predicting `forward x k` when one forward follows is right
    lr2 = Learner(EFFECTS, ["e"], p)
    m2 = lr2.models()["e"]
    m2.add(Behaviour.of((F,), repeat=True))
    m2.learn(TL, "forward x k", 0.5)
    out = feed(lr2, "e", Walker().run([TL, F, TR]))
    assert (out[1].item, out[1].predicted, out[1].right) == (F, "forward x k", True)
    m2.learn(TR, F, 0.5)
    out = feed(lr2, "e", Walker().run([F, F, F, TL]))
    assert (out[0].item, out[0].k, out[0].predicted, out[0].right) == ("forward x k", 3, F, True)


def test_a_pair_after_a_parameterized_item_is_not_frozen_at_one_k_and_its_confidence_keeps():
    def run(freeze: bool) -> Learner:
        lr = Learner(EFFECTS, ["d"], LearningParams(**FIXED_LP, freeze_k=freeze))
        for _ in range(40):
            feed(lr, "d", Walker().run([F, F, F, TR]), "reset")
        return lr

    lr = run(False)
    m = lr.models()["d"]
    assert set(m.behaviours) == {"forward x k"}  # forward x k then turn_right would stand for k = 3 only
    assert m.confidence("forward x k", TR) > lr.params.creation_threshold  # not reset: nothing was created
    frozen = run(True).models()["d"]
    assert "forward*3+turn_right" in frozen.behaviours  # the colleague's rule, as a setting


def test_a_gap_that_goes_nowhere_is_a_pause_not_a_spin_and_keeps_the_context():
    lr = Learner(EFFECTS, ["h"])
    lr.models()["h"].add(Behaviour.of((TL,), repeat=True))  # turn_left x 16 spins on the spot: no change either
    w = Walker()
    out = feed(lr, "h", [w.piece(F), w.piece(F), w.piece("gap", change=(0.0, 0.004, 0.0), duration=0.4),
                         w.piece(F), w.piece(F), w.piece(TL)])
    assert [(s.item, s.k) for s in out] == [(F, 1), (F, 1), (F, 1), (F, 1)]  # one stream, nothing bridged in
    assert lr.summary()["gaps"] == {"seen": 1, "bridged": 0, "unbridged": 0, "still": 1, "by": {}}
    assert all(s.predicted is not None for s in out[1:])  # the pause did not break the context
    # a gap that does go somewhere is still bridged by the closest item
    out = lr.observe("h", w.piece("gap", change=EFFECTS[TR].change, duration=0.4))
    assert [s.item for s in out][-1] == TR and lr.gaps["bridged"] == 1


def test_the_main_model_weighs_what_it_sees_by_who_did_it():
    s = ItemStats()
    s.add(0.05, 20, weight=0.9)
    s.add(-0.05, 20, weight=0.1)
    assert s.usefulness == pytest.approx(0.04)  # (0.9 * 0.05 - 0.1 * 0.05) / 1.0
    lr = Learner(EFFECTS, ["good", "bad"])
    lr.lp.update(good=0.9, bad=0.1)
    tl_f = Behaviour.of((TL, F))
    lr.models()[MAIN].add(tl_f)
    toward = Walker(-1.0, 0.0, -TURN, (0.5, 0.0))  # turns to the ball and drives at it: the robot gets closer
    away = Walker(-1.0, 0.0, math.pi - TURN, (0.5, 0.0))  # the same motion, away from the ball
    for _ in range(3):
        feed(lr, "good", toward.run([TL, F]), "reset")
        feed(lr, "bad", away.run([TL, F]), "reset")
    main = lr.models()[MAIN].stats[tl_f.name]
    own = lr.models()["bad"].stats[tl_f.name]
    assert own.usefulness < 0 < main.usefulness  # harmful in the bad one's hands, useful in the imitator's eyes


def _expert(mirror: bool) -> tuple[list[Piece], str]:
    """Approach the ball and push it toward the attacked goal (mirror: toward the own goal)."""
    s = -1.0 if mirror else 1.0
    w = Walker(-0.9 * s, 0.15 * s, (math.pi if mirror else 0.0) - TURN, (-0.3 * s, 0.0))
    ps = w.run([TL] + [F] * 6 + [TR]) + [w.piece(F, ball_delta=(0.045 * s, 0.0)) for _ in range(6)]
    return ps, "own_goal" if mirror else "goal"


def _clumsy(rng: np.random.Generator) -> tuple[list[Piece], str]:
    """Random moves near the ball, sometimes nudging it either way."""
    w = Walker(-0.9, 0.1, float(rng.uniform(-1, 1)), (-0.3, 0.0))
    ps = []
    for _ in range(14):
        lab = (F, B, TL, TR)[int(rng.integers(4))]
        nudge = (float(rng.normal(0, 0.03)), 0.0) if lab in (F, B) and rng.random() < 0.3 else (0.0, 0.0)
        ps.append(w.piece(lab, ball_delta=nudge))
    return ps, "timeout"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_saboteur_ends_with_the_lowest_lp(seed):
    rng = np.random.default_rng(seed)
    lr = Learner(EFFECTS, ["expert", "clumsy", "saboteur"])
    for _ in range(40):
        feed(lr, "expert", *_expert(False))
        feed(lr, "clumsy", *_clumsy(rng))
        feed(lr, "saboteur", *_expert(True))
    acc = lr.summary()["accuracy"]
    assert acc["saboteur"]["rate"] > acc["clumsy"]["rate"]  # predictable, yet ...
    assert lr.lp["saboteur"] < lr.lp["clumsy"] < lr.lp["expert"]  # ... its outcomes rank it last


def test_a_gap_around_the_ball_is_bridged_by_turn_drive_turn_not_by_a_slower_loop():
    ttt = Behaviour.of((TL, F, F, F, TR))  # steer out, pass the ball, steer back
    loop = Behaviour.of((TR,) * 16 + (TL, F, F, F, TR))  # the same change after a pointless spin
    gap_change = compose_all(EFFECTS[q].change for q in ttt.sequence)
    assert loop.change(EFFECTS) == pytest.approx(gap_change, abs=1e-9)

    def learner(*seeded: Behaviour) -> Learner:
        lr = Learner(EFFECTS, ["humanoid"])
        for b in seeded:
            lr.models()["humanoid"].add(b.copy())
        lr.models()["humanoid"].add(Behaviour.of((F,), repeat=True))
        return lr

    lr = learner(loop, ttt)
    w = Walker(-0.5, -0.05, 0.0, (-0.35, 0.0))
    lr.observe("humanoid", w.piece(F))
    out = lr.observe("humanoid", w.piece("gap", change=gap_change, duration=1.2))
    assert [(s.item, s.bridged_gap, s.primitives) for s in out][-1] == (ttt.name, True, ttt.sequence)
    assert lr.summary()["gaps"] == {"seen": 1, "bridged": 1, "unbridged": 0, "still": 0, "by": {ttt.name: 1}}
    assert lr.prediction("humanoid") is not None  # the bridge is the context the models continue from
    # the loop was a real contender: alone, it bridges the same gap
    alone = learner(loop)
    out = alone.observe("humanoid", Walker().piece("gap", change=gap_change, duration=1.2))
    assert [s.item for s in out] == [loop.name]
    # a step over the ball (straight ahead) is bridged by the parameterized drive at its best k
    out = lr.observe("humanoid", w.piece("gap", change=(0.135, 0.0, 0.0), duration=1.2))
    assert [(s.item, s.k) for s in out] == [("forward x k", 3)]
    # nothing comes close to a jump across the field: unbridged, and the context is broken
    assert lr.observe("humanoid", w.piece("gap", change=(0.6, 0.5, 0.0))) == []
    assert lr.prediction("humanoid") is None
    assert lr.summary()["gaps"]["unbridged"] == 1


def test_a_gap_bridged_by_a_main_model_behaviour_brings_it_into_the_demonstrators_model():
    lr = Learner(EFFECTS, ["humanoid"])
    ttt = Behaviour.of((TL, F, F, F, TR), candidate=True, source="other")
    lr.models()[MAIN].add(ttt)
    out = lr.observe("humanoid", Walker().piece("gap", change=ttt.change(EFFECTS), duration=1.2))
    assert [s.item for s in out] == [ttt.name]
    assert ttt.name in lr.models()["humanoid"] and lr.counts["adopted"] == 1
    assert lr.models()["humanoid"].behaviours[ttt.name].source == "other"


def test_the_buffer_promotes_and_kills_as_specified_and_moves_lp():
    p = LearningParams(**FIXED_LP, creation_threshold=1.0, lp_buffer_rate=0.2, main_decay=0.01)
    lr = Learner(EFFECTS, ["good", "bad"], p)
    good, bad = Behaviour.of((TL, F), permanency=0.88, source="good"), Behaviour.of((B, TR), permanency=0.88,
                                                                                   source="bad")
    lr.models()["good"].add(good)
    lr.models()["bad"].add(bad)
    main = lr.models()[MAIN]

    def good_cycle() -> None:  # turn-and-drive toward the ball, then a correction: useful
        w = Walker(-1.0, 0.0, -TURN, (0.5, 0.1))
        feed(lr, "good", w.run([TL, F, TR] * 3), "reset")

    for _ in range(20):  # both become permanent in their models: candidates at the midpoint
        good_cycle()
        feed(lr, "bad", Walker().run([B, TR, TL] * 3), "reset")
        if good.permanent and bad.permanent:
            break
    assert good.permanent and bad.permanent and lr.counts["buffered"] == 2
    assert main.behaviours[good.name].candidate and main.behaviours[bad.name].candidate
    assert lr.lp == {"good": p.lp_default, "bad": p.lp_default}
    for _ in range(60):  # the main model learns to predict the good one; the bad one is no longer seen
        good_cycle()
        feed(lr, "bad", Walker().run([F, TL, F] * 3), "reset")
        if lr.counts["promoted"] and lr.counts["killed"]:
            break
    promoted = main.behaviours[good.name]
    assert promoted.permanent and not promoted.candidate
    assert [b.name for b in lr.main_repertoire()] == [good.name]
    assert bad.name not in main and lr.counts["killed"] == 1 and lr.counts["promoted"] == 1
    assert lr.lp["good"] == pytest.approx(p.lp_default + p.lp_buffer_rate * (1 - p.lp_default))
    assert lr.lp["bad"] == pytest.approx(p.lp_default * (1 - p.lp_buffer_rate))
    check_models(lr)


def test_a_goal_is_credited_to_the_item_just_seen_and_breaks_the_context():
    lr = Learner(EFFECTS, ["d"])
    for _ in range(10):
        ps, _ = _expert(False)
        out = feed(lr, "d", ps, "goal")
        assert out[-1].outcome.goal and not out[-1].amends
        assert not any(s.outcome.goal for s in out[:-1])
        assert lr.prediction("d") is None
    # every item already final: the credit re-issues the last one
    lr2 = Learner(EFFECTS, ["d"])
    items = feed(lr2, "d", Walker().run([TL, F]))
    credited = lr2.referee("d", "own_goal")
    assert len(credited) == 1 and credited[0].amends and credited[0].outcome.own_goal
    assert credited[0].start_t == items[-1].start_t and credited[0].item == items[-1].item


def test_bad_input_is_refused():
    lr = Learner(EFFECTS, ["d"])
    with pytest.raises(ValueError):
        Piece(F, 0.0, 0.3, (float("nan"), 0.0, 0.0))
    with pytest.raises(ValueError):
        Piece(F, 0.3, 0.0, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="unknown label"):
        lr.observe("d", Piece("step_over", 0.0, 0.3, (0.1, 0.0, 0.0)))
    with pytest.raises(TypeError):
        lr.observe("d", (F, 0.0, 0.3))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        lr.referee("d", "penalty")
    with pytest.raises(ValueError):
        lr.observe(MAIN, Walker().piece(F))
    small = Learner(EFFECTS, (), LearningParams(max_demonstrators=2))
    small.observe("a", Walker().piece(F))
    small.observe("b", Walker().piece(F))
    with pytest.raises(ValueError, match="max_demonstrators"):
        small.observe("c", Walker().piece(F))
    assert lr.observe("d", Walker().piece("idle", change=(0.0, 0.0, 0.0))) == []


# ==================================================================== bounded, consistent, saved


def _mixed_stream(lr: Learner, rng: np.random.Generator, episodes: int, check: bool = False) -> list:
    log: list = []
    for _ in range(episodes):
        for d, (ps, ev) in (("expert", _expert(False)), ("clumsy", _clumsy(rng)), ("saboteur", _expert(True))):
            if d == "clumsy":
                ps = ps[:5] + [Piece("gap", ps[5].start_t, ps[5].end_t, (0.13, 0.0, 0.0))] + ps[5:]
            for piece in ps:
                log.append(lr.observe(d, piece))
                log.append(lr.prediction(d))
                if check:
                    check_models(lr)
            log.append(lr.referee(d, ev))
    return log


def test_the_matrix_shape_follows_the_items_and_memory_stays_bounded():
    p = LearningParams(max_behaviours=3)
    lr = Learner(EFFECTS, [], p)
    _mixed_stream(lr, np.random.default_rng(5), 30, check=True)
    assert all(len(m.behaviours) <= 3 for m in lr.models().values())
    assert all(lr.pending(d) <= p.lookahead for d in lr.demonstrators())
    assert lr.counts["created"] > 3 and lr.counts["removed_evicted"] + lr.counts["removed_decay"] > 0


def _plain(v: object) -> object:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        assert all(isinstance(k, str) for k in v)
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_plain(x) for x in v]
    assert v is None or isinstance(v, (str, int, float, bool)), type(v)
    return v


def test_state_round_trips_exactly():
    rng = np.random.default_rng(11)
    lr = Learner(EFFECTS)
    _mixed_stream(lr, rng, 25)
    feed(lr, "expert", Walker().run([TL, F, F]))  # something pending and a live context
    saved = lr.state()
    restored = Learner.from_state(json.loads(json.dumps(_plain(saved))), EFFECTS)
    assert restored.summary() == lr.summary()
    assert json.loads(json.dumps(lr.summary())) == lr.summary()  # the summary is json-able as it is
    state_rng = rng.bit_generator.state
    a = _mixed_stream(lr, rng, 10)
    rng.bit_generator.state = state_rng
    b = _mixed_stream(restored, rng, 10)
    assert a == b and restored.summary() == lr.summary()
    assert restored.state()["models"]["expert"]["items"] == lr.state()["models"]["expert"]["items"]
    with pytest.raises(ValueError, match="version"):
        Learner.from_state({**saved, "version": 99}, EFFECTS)
    with pytest.raises(ValueError, match="primitives"):
        Learner.from_state(saved, {k: v for k, v in EFFECTS.items() if k != B})
    broken = dict(saved)
    del broken["streams"]
    with pytest.raises(ValueError, match="malformed"):
        Learner.from_state(broken, EFFECTS)

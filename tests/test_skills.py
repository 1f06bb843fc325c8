"""Skills and the world view, on hand-built views (no sim, no zenoh)."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from protege.agents.demonstrators import skills as sk
from protege.agents.worldview import (
    Observation,
    WorldView,
    attacked_goal,
    ball_bearing,
    ball_distance,
    ball_frame,
    ball_to_goal_distance,
    behind_ball_point,
    own_goal,
)
from protege.hardware.profiles import profile
from protege.runtime.config import ConfigError
from protege.runtime.geometry import DEFAULT_FIELD, Pose2D
from protege.runtime.messages import BallDetection, DetectionFrame, RobotDetection, RobotPose

from support.skills import view_of

WHEELED, TANK, HUMANOID = profile("wheeled"), profile("tank"), profile("humanoid")


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def det(rid: str, x: float, y: float, th: float = 0.0, conf: float = 0.9, hat: int = 1) -> RobotDetection:
    return RobotDetection(id=rid, hat=hat, x=x, y=y, theta=th, confidence=conf, px=0.0, py=0.0)


# ---------------------------------------------------------------- world view


def test_view_folds_detection_frames_and_skips_unnamed_and_unsure_robots():
    v = WorldView()
    v.update_detections(DetectionFrame(seq=1, t_capture=2.0, t_sent=2.01, camera="main",
                                       robots=[det("tank", 0.1, 0.2, 0.3), det("", 1.0, 1.0), det("twin", 0, 0, conf=0.05)],
                                       balls=[BallDetection(0.5, -0.1, 0.8)]))
    assert set(v.robots) == {"tank"}
    assert v.robots["tank"].x == pytest.approx(0.1) and v.robots["tank"].t == 2.0
    assert v.ball is not None and (v.ball.x, v.ball.y) == (0.5, -0.1)
    assert v.now == 2.0 and v.frames == 1 and v.rejected == 2
    assert v.ignored == {"unnamed": 1, "low_confidence/twin": 1}  # why, by robot: what `protege show` lists
    v.observe_robot("tank", 0.1, 0.2, 0.3, 1.0)  # older than what the view holds
    v.observe_ball(float("nan"), 0.0, 2.1)
    assert v.ignored == {"unnamed": 1, "low_confidence/twin": 1, "out_of_order/tank": 1, "not_finite/ball": 1}
    assert v.rejected == sum(v.ignored.values())


def test_view_keeps_the_newest_observation_and_reports_staleness():
    v = WorldView()
    v.update_pose(RobotPose(robot="tank", seq=2, t_capture=3.0, x=1.0, y=0.0, theta=0.0, confidence=1.0))
    v.update_pose(RobotPose(robot="tank", seq=1, t_capture=2.5, x=9.0, y=9.0, theta=0.0, confidence=1.0))  # late
    assert v.robots["tank"].x == 1.0
    v.advance(3.4)
    assert v.staleness()["tank"] == pytest.approx(0.4)
    assert v.robot("tank", max_age=0.5) is not None
    assert v.robot("tank", max_age=0.3) is None  # too old
    assert v.robot("nobody") is None
    v.advance(1.0)  # time never goes back
    assert v.now == 3.4


def test_view_follows_the_ball_track_when_several_orange_blobs_are_seen():
    v = WorldView()
    v.observe_ball(0.0, 0.0, t=1.0)
    v.update_detections(DetectionFrame(seq=2, t_capture=1.1, t_sent=1.1, camera="main",
                                       balls=[BallDetection(1.2, 0.6, 0.95), BallDetection(0.03, 0.01, 0.6)]))
    assert (v.ball.x, v.ball.y) == (0.03, 0.01)


def test_forget_before_keeps_only_observations_of_the_new_placement():
    v = WorldView()
    v.observe_robot("a", 0, 0, 0, t=1.0)
    v.observe_robot("b", 0, 0, 0, t=5.0)
    v.observe_ball(0, 0, t=1.0)
    v.forget(before=4.0)
    assert set(v.robots) == {"b"} and v.ball is None
    v.forget()
    assert not v.robots


def test_geometry_helpers():
    ball = Observation(0.0, 0.0, 0.0, 0.0)
    goal = attacked_goal()
    assert goal == (DEFAULT_FIELD.half_length, 0.0) and own_goal() == (-DEFAULT_FIELD.half_length, 0.0)
    px, py = behind_ball_point(ball, goal, 0.2)
    assert (px, py) == pytest.approx((-0.2, 0.0))
    # a ball by the side wall: the ideal point is outside, the clamped one inside
    wall_ball = Observation(0.5, 0.74, 0.0, 0.0)
    raw = behind_ball_point(wall_ball, goal, 0.2)
    clamped = behind_ball_point(wall_ball, goal, 0.2, DEFAULT_FIELD, margin=0.08)
    assert raw[1] > DEFAULT_FIELD.half_width and clamped[1] <= DEFAULT_FIELD.half_width - 0.08 + 1e-12
    me = Pose2D(-0.3, 0.1, 0.0)
    along, lateral = ball_frame(me, ball, goal)
    assert along == pytest.approx(-0.3) and lateral == pytest.approx(0.1)
    assert ball_distance(me, ball) == pytest.approx(math.hypot(0.3, 0.1))
    assert ball_bearing(Pose2D(0, -1, 0.0), ball) == pytest.approx(math.pi / 2)  # ball to my left
    assert ball_to_goal_distance(ball) == pytest.approx(DEFAULT_FIELD.half_length)


# ---------------------------------------------------------------- expert


@pytest.mark.parametrize("body", [WHEELED, TANK])
def test_expert_pushes_when_lined_up_behind_the_ball(body):
    s = sk.make_skill("expert")
    gap = body.radius + DEFAULT_FIELD.ball_radius + s.params.approach_gap  # at the approach point
    assert s.decide(view_of((-gap, 0.0, 0.0), (0.0, 0.0)), "me", body, rng()) == "forward"
    assert s.pushing and s.phase == "push"


@pytest.mark.parametrize("body", [WHEELED, TANK])
def test_expert_turns_toward_the_side_the_ball_is_on(body):
    left = view_of((-0.6, 0.0, -math.pi / 2), (0.0, 0.0))  # facing -y: the ball, at +x, is on my left
    right = view_of((-0.6, 0.0, math.pi / 2), (0.0, 0.0))
    assert sk.make_skill("expert").decide(left, "me", body, rng()) == "turn_left"
    assert sk.make_skill("expert").decide(right, "me", body, rng()) == "turn_right"


def test_expert_does_not_push_the_ball_toward_its_own_goal():
    # between ball and goal, facing the ball: driving on would push it to -x
    v = view_of((0.25, 0.0, math.pi), (0.0, 0.0))
    s = sk.make_skill("expert")
    first = s.decide(v, "me", WHEELED, rng())
    assert first in ("turn_left", "turn_right")
    assert s.phase == "aside" and not s.pushing


def test_expert_goes_round_the_ball_on_the_side_it_is_on():
    # beside the ball (to its left, seen from the goal direction), facing -x: goes back behind it, not through it
    s = sk.make_skill("expert")
    p = s.params
    offset = WHEELED.radius + DEFAULT_FIELD.ball_radius + p.approach_gap
    side = WHEELED.radius + DEFAULT_FIELD.ball_radius + p.side_clearance
    waypoint = (-offset, side)  # behind the ball on my (+y) side
    heading = math.atan2(waypoint[1] - 0.3, waypoint[0] - 0.0)
    assert s.decide(view_of((0.0, 0.3, heading), (0.0, 0.0)), "me", WHEELED, rng()) == "forward"
    assert s.phase == "round"
    # facing the ball instead, it turns toward that waypoint rather than driving into the ball
    s2 = sk.make_skill("expert")
    assert s2.decide(view_of((0.0, 0.3, -math.pi / 2), (0.0, 0.0)), "me", WHEELED, rng()) == "turn_right"


def test_expert_idles_without_a_fresh_pose_of_itself_or_the_ball():
    s = sk.make_skill("expert")
    v = view_of((-0.2, 0.0, 0.0), (0.0, 0.0), t=1.0)
    v.advance(1.0 + s.params.max_pose_age + 0.1)
    assert s.decide(v, "me", WHEELED, rng()) is None and s.phase == "blind"
    assert s.decide(view_of((-0.2, 0, 0), (0, 0), robot="other"), "me", WHEELED, rng()) is None


def test_expert_backs_off_and_turns_when_the_ball_is_out_of_sight_but_it_is_not():
    s = sk.make_skill("expert")
    v = view_of((-0.2, 0.0, 0.0), (0.0, 0.0), t=1.0)
    # I am seen; the ball was last seen 9 s ago, longer than the view predicts a hidden ball (ball_hold_time)
    v.observe_robot("me", -0.2, 0.0, 0.0, t=10.0)
    picks = [s.decide(v, "me", WHEELED, rng()) for _ in range(7)]
    assert picks == ["backward"] * 3 + ["turn_left"] * 2 + ["backward"] * 2 and s.phase == "search"
    v.observe_ball(0.1, 0.0, t=10.0)  # seen again: back to the plan
    assert s.decide(v, "me", WHEELED, rng()) != "backward" or s.phase != "search"
    assert s.phase != "search"
    off = sk.make_skill("expert", {"search_cycle": 0})
    assert off.decide(view_of((-0.2, 0, 0), (0, 0), t=1.0), "me", WHEELED, rng()) is not None
    v2 = view_of((-0.2, 0.0, 0.0), (0.0, 0.0), t=1.0)
    v2.observe_robot("me", -0.2, 0.0, 0.0, t=10.0)
    assert off.decide(v2, "me", WHEELED, rng()) is None


def test_expert_backs_off_when_driving_gets_it_nowhere():
    s = sk.make_skill("expert", {"stuck_window": 4, "stuck_backoff": 2})
    v = view_of((-0.6, 0.0, 0.0), (0.0, 0.0))  # far behind the ball, facing it: the expert drives forward
    r = rng(2)
    picks = []
    for i in range(7):
        v.observe_robot("me", -0.6, 0.0, 0.0, t=1.0 + i)  # ... but vision sees it stay put (against a post?)
        v.observe_ball(0.0, 0.0, t=1.0 + i)
        picks.append(s.decide(v, "me", WHEELED, r))
    assert picks[:3] == ["forward"] * 3
    assert picks[3:5] == ["backward", "backward"] and picks[5] in ("turn_left", "turn_right")
    assert picks[6] == "forward"  # then it tries again
    # a robot that gets somewhere is never "stuck"
    moving = sk.make_skill("expert", {"stuck_window": 4})
    for i in range(10):
        v.observe_robot("me", -1.0 + 0.04 * i, 0.0, 0.0, t=10.0 + i)
        v.observe_ball(0.0, 0.0, t=10.0 + i)
        assert moving.decide(v, "me", WHEELED, r) == "forward"


def test_expert_aims_straight_in_when_the_ball_sits_between_the_posts_at_the_goal_line():
    spec = DEFAULT_FIELD
    p = sk.ExpertParams()
    far = sk.push_geometry(view_of((-0.8, 0.4, 0.0), (-0.5, 0.2)), "me", WHEELED, p)
    assert far.goal[1] == pytest.approx(spec.goal_width / 2 - p.aim_post_margin)  # far away: well inside the post
    near = sk.push_geometry(view_of((1.1, -0.2, 0.0), (spec.half_length - 0.01, -0.2)), "me", WHEELED, p)
    assert near.goal[1] == pytest.approx(-0.2)  # at the line, inside the posts: straight in
    assert near.goal[0] > spec.half_length  # always aimed into the net, never at the mouth


def test_tank_tolerates_a_heading_error_its_coarse_turn_cannot_fix():
    # the tank turns ~0.8 rad a step; a 0.3 rad error is within half a step: it drives on
    v = view_of((-0.6, 0.0, 0.3), (0.0, 0.0))
    assert sk.make_skill("expert").decide(v, "me", TANK, rng()) == "forward"
    assert sk.make_skill("expert").decide(v, "me", WHEELED, rng()) == "turn_right"


def test_saboteur_aims_at_its_own_goal():
    # ball at the centre, robot at +x of it facing -x: the saboteur is lined up for the -x goal and pushes
    v = view_of((0.2, 0.0, math.pi), (0.0, 0.0))
    sab = sk.make_skill("saboteur")
    assert sab.params.target_goal == "own"
    assert sab.decide(v, "me", WHEELED, rng()) == "forward" and sab.pushing
    # and refuses the expert's good position (behind the ball relative to +x)
    v2 = view_of((-0.2, 0.0, 0.0), (0.0, 0.0))
    assert sk.make_skill("saboteur").decide(v2, "me", WHEELED, rng()) != "forward"


def test_expert_rejects_an_unknown_target_goal():
    with pytest.raises(sk.SkillError, match="target_goal"):
        sk.make_skill("expert", {"target_goal": "theirs"})


# ---------------------------------------------------------------- humanoid


def test_humanoid_side_steps_onto_the_line_and_then_walks_the_ball_in():
    s = sk.make_skill("humanoid")
    # behind the ball, facing the goal, 6 cm to the right of the ball's line
    assert s.decide(view_of((-0.25, -0.06, 0.0), (0.0, 0.0)), "me", HUMANOID, rng()) == "side_step_left"
    assert s.phase == "line_up"
    s2 = sk.make_skill("humanoid")
    assert s2.decide(view_of((-0.25, 0.06, 0.0), (0.0, 0.0)), "me", HUMANOID, rng()) == "side_step_right"
    s3 = sk.make_skill("humanoid")
    assert s3.decide(view_of((-0.25, 0.0, 0.0), (0.0, 0.0)), "me", HUMANOID, rng()) == "step_forward"


def test_humanoid_steps_over_the_ball_between_it_and_its_approach_point():
    s = sk.make_skill("humanoid")
    contact = HUMANOID.radius + DEFAULT_FIELD.ball_radius
    # in front of the ball (goal side), facing the approach point behind it, ball just ahead
    v = view_of((0.0 + contact + 0.03, 0.0, math.pi), (0.0, 0.0))
    assert s.decide(v, "me", HUMANOID, rng()) == "step_over"
    # farther away it walks up first, and does not step over thin air
    far = view_of((0.5, 0.0, math.pi), (0.0, 0.0))
    assert sk.make_skill("humanoid").decide(far, "me", HUMANOID, rng()) == "step_forward"
    # the ball off to the side is not in the way: no step over
    aside = view_of((0.15, 0.3, math.pi), (0.0, 0.0))
    assert sk.make_skill("humanoid").decide(aside, "me", HUMANOID, rng()) != "step_over"


def test_humanoid_skill_refuses_a_wheeled_body_but_expert_drives_a_humanoid():
    with pytest.raises(sk.SkillError, match="legged"):
        sk.make_skill("humanoid").decide(view_of((-0.2, 0, 0), (0, 0)), "me", WHEELED, rng())
    choice = sk.make_skill("expert").decide(view_of((-0.2, 0, 0), (0, 0)), "me", HUMANOID, rng())
    assert choice in HUMANOID.primitives


# ---------------------------------------------------------------- looping, clumsy, random


def test_looping_drives_a_full_loop_after_its_interval_then_carries_on():
    s = sk.make_skill("looping", {"loop_interval": 3, "max_loops": 1})
    v = view_of((-1.0, 0.5, 0.0), (0.6, -0.2))  # far from the ball: approaching
    r = rng(1)
    seq = [s.decide(v, "me", WHEELED, r) for _ in range(60)]
    n = math.ceil(2 * math.pi / sk.Moves.of(WHEELED).turn_step)
    start = next(i for i, m in enumerate(seq) if i >= 2 and s.loops)  # the loop starts at the 3rd decision
    loop = seq[2:2 + 2 * n]
    assert loop[0::2] == ["forward"] * n
    turns = set(loop[1::2])
    assert len(turns) == 1 and turns <= {"turn_left", "turn_right"}
    assert s.loops == 1 and start >= 0
    # after the loop it behaves like the expert again (same view, same decision)
    assert seq[2 + 2 * n] == sk.make_skill("expert").decide(v, "me", WHEELED, r)


def test_looping_does_not_loop_next_to_the_ball():
    s = sk.make_skill("looping", {"loop_interval": 1, "stuck_window": 0})  # a frozen view is not "stuck" here
    v = view_of((-0.2, 0.0, 0.0), (0.0, 0.0))
    assert all(s.decide(v, "me", WHEELED, rng()) == "forward" for _ in range(10))
    assert s.loops == 0


def test_clumsy_replaces_a_fraction_of_decisions_with_other_primitives():
    v = view_of((-0.2, 0.0, 0.0), (0.0, 0.0))  # the expert says "forward" here (the view is frozen: no stuck check)
    always = sk.make_skill("clumsy", {"wrong_move_probability": 1.0, "stuck_window": 0})
    r = rng(3)
    picks = [always.decide(v, "me", WHEELED, r) for _ in range(200)]
    assert "forward" not in picks and set(picks) == {"backward", "turn_left", "turn_right"}
    never = sk.make_skill("clumsy", {"wrong_move_probability": 0.0, "stuck_window": 0})
    assert all(never.decide(v, "me", WHEELED, r) == "forward" for _ in range(50))
    some = sk.make_skill("clumsy", {"wrong_move_probability": 0.3, "stuck_window": 0})
    wrong = sum(some.decide(v, "me", WHEELED, r) != "forward" for _ in range(1000))
    assert 230 < wrong < 370
    with pytest.raises(sk.SkillError):
        sk.make_skill("clumsy", {"wrong_move_probability": 1.5})


@pytest.mark.parametrize("body", [WHEELED, HUMANOID])
def test_random_is_uniform_over_the_body_primitives(body):
    s = sk.make_skill("random")
    r = rng(5)
    counts = Counter(s.decide(WorldView(), "me", body, r) for _ in range(3500))
    assert set(counts) == set(body.primitives)
    expected = 3500 / len(body.primitives)
    chi2 = sum((c - expected) ** 2 / expected for c in counts.values())
    assert chi2 < 25  # df <= 6: far beyond the 99.9 % point of a fair die only if it is not uniform


def test_random_accepts_a_stdlib_generator_and_idles_on_request():
    import random

    s = sk.make_skill("random", {"idle_probability": 1.0})
    assert s.decide(WorldView(), "me", WHEELED, random.Random(1)) is None
    assert sk.make_skill("random").decide(WorldView(), "me", WHEELED, random.Random(1)) in WHEELED.primitives


# ---------------------------------------------------------------- registry


def test_registry_names_and_params_overrides():
    assert sk.known_skills() == ["clumsy", "expert", "humanoid", "looping", "random", "saboteur"]
    s = sk.make_skill("expert", {"approach_gap": 0.1, "max_pose_age": 1})
    assert s.params.approach_gap == 0.1 and s.params.max_pose_age == 1.0
    assert isinstance(s, sk.Skill)


def test_registry_errors_name_the_bad_field_and_the_allowed_values():
    with pytest.raises(ConfigError, match=r"skill_params\.approach_gapp: unknown field \(allowed: .*approach_gap"):
        sk.make_skill("expert", {"approach_gapp": 0.1})
    with pytest.raises(ConfigError, match=r"skill_params\.loop_interval: expected an integer"):
        sk.make_skill("looping", {"loop_interval": 2.5})
    with pytest.raises(sk.SkillError, match=r"unknown skill 'pro'.*expert.*module:Class"):
        sk.make_skill("pro")


def test_custom_skill_by_module_and_class():
    s = sk.make_skill("protege.agents.demonstrators.skills:SaboteurSkill", {"approach_gap": 0.05})
    assert isinstance(s, sk.SaboteurSkill) and s.params.approach_gap == 0.05
    with pytest.raises(sk.SkillError, match="its module cannot be imported"):
        sk.make_skill("no_such_module_xyz:Thing")
    with pytest.raises(sk.SkillError, match="has no .Nope."):
        sk.make_skill("protege.agents.demonstrators.skills:Nope")
    with pytest.raises(sk.SkillError, match="no decide"):
        sk.make_skill("protege.agents.demonstrators.skills:Moves")

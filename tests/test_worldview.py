"""The world view's ball track: a hidden ball is predicted (rolling, bouncing, pushed), with its age and sureness."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from protege.agents.demonstrators.skills import make_skill
from protege.agents.worldview import WorldView, WorldViewParams
from protege.hardware.profiles import profile
from protege.runtime.geometry import DEFAULT_FIELD
from protege.runtime.messages import BallDetection, DetectionFrame, RobotDetection

DT = 1.0 / 30.0
SPEC = DEFAULT_FIELD


def frame(t: float, robots: dict[str, tuple[float, float, float]] = {},
          ball: tuple[float, float, float] | None = None) -> DetectionFrame:
    """One camera frame: robots by id -> (x, y, theta), and the ball (x, y, confidence) or nothing."""
    dets = [RobotDetection(rid, i + 1, x, y, th, 0.95, 0.0, 0.0) for i, (rid, (x, y, th)) in enumerate(robots.items())]
    balls = [BallDetection(*ball)] if ball is not None else []
    return DetectionFrame(seq=int(round(t / DT)), t_capture=t, t_sent=t, camera="main", robots=dets, balls=balls)


def rolling(view: WorldView, x0: float, y0: float, vx: float, vy: float, frames: int, t0: float = 0.0) -> float:
    """Feed `frames` sightings of a ball rolling at constant velocity; the last capture time."""
    t = t0
    for i in range(frames):
        t = t0 + i * DT
        view.update_detections(frame(t, ball=(x0 + vx * (t - t0), y0 + vy * (t - t0), 0.95)))
    return t


def test_a_seen_ball_is_the_sighting():
    v = WorldView()
    v.update_detections(frame(1.0, ball=(0.3, -0.2, 0.95)))
    b = v.ball
    assert b is not None and (b.x, b.y) == (0.3, -0.2)
    assert not b.predicted and b.seen_age(1.0) == 0.0 and b.t == 1.0
    assert 0.0 < b.sigma < 0.01


def test_a_hidden_ball_at_rest_stays_put_and_says_how_old_and_how_sure_it_is():
    v = WorldView()
    v.update_detections(frame(1.0, ball=(0.3, -0.2, 0.95)))
    v.advance(3.0)  # two seconds without a sighting
    b = v.ball_seen(max_age=0.5)  # what a skill asks for: a fresh ball
    assert b is not None and b.predicted
    assert (b.x, b.y) == pytest.approx((0.3, -0.2), abs=1e-9)
    assert b.t == 3.0 and b.age(3.0) == 0.0 and b.seen_age(3.0) == pytest.approx(2.0)
    assert b.sigma > v.ball_seen(max_age=0.5).sigma - 1e-12  # (same query, same answer)
    v.advance(5.0)
    later = v.ball
    assert later.sigma > b.sigma and later.confidence < b.confidence  # less sure the longer it is unseen
    assert v.staleness()["ball"] == pytest.approx(4.0)  # staleness: time since actually seen


def test_a_rolling_ball_rolls_on_out_of_sight_and_slows_to_a_stop():
    v = WorldView()
    t = rolling(v, -0.5, 0.0, 0.6, 0.0, frames=10)
    last_x = -0.5 + 0.6 * t
    v.advance(t + 0.5)
    half = v.ball
    assert half.predicted and half.x > last_x + 0.15  # it kept going ...
    assert half.x < last_x + 0.6 * 0.5  # ... slower than at constant velocity
    assert 0.0 < half.vx < 0.6 and half.y == pytest.approx(0.0, abs=1e-6)
    v.advance(t + 3.0)
    stopped = v.ball
    assert stopped.vx == 0.0  # friction stopped it
    v.advance(t + 6.0)
    assert v.ball.x == pytest.approx(stopped.x)  # and it stays there


def test_a_predicted_ball_bounces_off_a_wall_and_stays_in_the_field():
    v = WorldView()
    t = rolling(v, 0.0, 0.6, 0.0, 1.5, frames=4)
    ys = []
    for k in range(1, 40):
        v.advance(t + k * 0.05)
        b = v.ball
        if b.predicted:
            ys.append(b.y)
    assert ys and max(ys) <= SPEC.half_width - SPEC.ball_radius + 1e-9
    assert ys[-1] < max(ys)  # it came back off the wall


def test_a_predicted_ball_may_roll_into_the_goal_mouth_but_not_through_the_net():
    v = WorldView()
    t = rolling(v, 1.2, 0.0, 1.0, 0.0, frames=4)
    v.advance(t + 0.4)
    b = v.ball
    assert SPEC.half_length < b.x <= SPEC.half_length + SPEC.goal_depth


def test_a_hidden_ball_is_pushed_along_by_the_robot_walking_into_it():
    v = WorldView()
    v.radii["me"] = 0.07
    v.update_detections(frame(0.0, robots={"me": (-0.3, 0.0, 0.0)}, ball=(0.0, 0.0, 0.95)))
    t, x = 0.0, -0.3
    speed = 0.08  # m/s, a humanoid's walk
    while x < 0.2:
        t += DT
        x += speed * DT
        v.update_detections(frame(t, robots={"me": (x, 0.002 * math.sin(7 * t), 0.0)}))  # the ball is hidden
    b = v.ball_seen(max_age=0.5)
    assert b is not None and b.predicted
    contact = 0.07 + SPEC.ball_radius
    assert b.x == pytest.approx(x + contact, abs=0.005)  # just ahead of the robot, where it pushed it
    assert abs(b.y) < 0.01
    assert b.sigma > 0.05  # the push moved it 0.3 m unseen: much less sure than at rest


def test_a_hidden_ball_is_given_up_after_the_hold_time():
    params = WorldViewParams()
    v = WorldView()
    v.update_detections(frame(1.0, ball=(0.3, -0.2, 0.95)))
    v.advance(1.0 + params.ball_hold_time + 0.5)
    assert v.ball_seen(max_age=0.5) is None  # a skill now knows it does not know
    b = v.ball
    assert b is not None and not b.predicted and b.t == 1.0  # the last sighting, with its own time


def test_a_half_hidden_sighting_only_nudges_a_good_estimate_but_a_clear_far_one_replaces_it():
    v = WorldView()
    for i in range(5):
        v.update_detections(frame(i * DT, ball=(0.5, 0.1, 0.95)))
    t = 5 * DT
    v.update_detections(frame(t, ball=(0.513, 0.1, 0.33)))  # a third of the ball visible: its centroid is off
    assert 0.5 < v.ball.x < 0.5 + 0.013 * 0.5
    v.update_detections(frame(t + DT, ball=(0.7, 0.1, 0.95)))  # kicked: far from the prediction, sure
    assert v.ball.x == pytest.approx(0.7)


def test_tracking_off_keeps_the_last_sighting():
    v = WorldView(params=dataclasses.replace(WorldViewParams(), track_ball=False))
    v.update_detections(frame(1.0, ball=(0.3, -0.2, 0.95)))
    v.advance(3.0)
    assert v.ball_seen(max_age=0.5) is None and v.ball.t == 1.0


def test_forget_drops_the_track_of_an_old_placement():
    v = WorldView()
    v.update_detections(frame(1.0, ball=(0.3, -0.2, 0.95)))
    v.forget(before=2.0)
    assert v.ball is None
    v.update_detections(frame(2.5, ball=(-0.4, 0.1, 0.95)))
    assert (v.ball.x, v.ball.y) == (-0.4, 0.1)


def test_the_expert_keeps_playing_a_ball_it_hides_instead_of_searching():
    s = make_skill("expert")
    v = WorldView()
    v.update_detections(frame(1.0, robots={"me": (-0.3, 0.0, 0.0)}, ball=(0.0, 0.0, 0.95)))
    v.update_detections(frame(2.5, robots={"me": (-0.3, 0.0, 0.0)}))  # 1.5 s without the ball: hidden by me
    choice = s.decide(v, "me", profile("wheeled"), np.random.default_rng(0))
    assert s.phase != "search" and choice == "forward"

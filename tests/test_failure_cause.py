"""Why a miss missed: the ball's place names it before the robot's stillness (experiment/metrics.py)."""

from __future__ import annotations

from protege.experiment.metrics import CAUSES, EpisodeRecord, Start, TrajectoryPoint, failure_cause

HALF_LENGTH, HALF_WIDTH = 1.5, 1.0


def record(outcome: str, ball: tuple[float, float], robot_moves: bool, seconds: float = 30.0) -> EpisodeRecord:
    """An episode whose robot either drives along x or stands still (turning), the ball parked at `ball`."""
    points = tuple(TrajectoryPoint(t, -1.0 + (0.02 * t if robot_moves else 0.0), 0.0, 0.3 * t, *ball)
                   for t in (0.5 * i for i in range(int(seconds / 0.5) + 1)))
    return EpisodeRecord("imitator", 1, Start((-1.0, 0.0, 0.0), ball), outcome, seconds, points)


def test_a_goal_has_no_cause_and_an_own_goal_is_named_first() -> None:
    assert failure_cause(record("goal", (0.0, 0.0), True), HALF_LENGTH, HALF_WIDTH) == ""
    assert failure_cause(record("own_goal", (1.45, 0.95), False), HALF_LENGTH, HALF_WIDTH) == "own_goal"


def test_a_robot_stopped_beside_a_ball_in_a_corner_missed_because_of_the_corner() -> None:
    assert failure_cause(record("timeout", (1.45, 0.95), False), HALF_LENGTH, HALF_WIDTH) == "ball_in_corner"
    assert failure_cause(record("timeout", (0.2, -0.95), False), HALF_LENGTH, HALF_WIDTH) == "ball_at_wall"


def test_a_robot_turning_in_place_with_the_ball_in_the_open_is_stalled() -> None:
    assert failure_cause(record("timeout", (0.3, 0.2), False), HALF_LENGTH, HALF_WIDTH) == "stalled"
    assert failure_cause(record("timeout", (0.3, 0.2), True), HALF_LENGTH, HALF_WIDTH) == "elsewhere"


def test_a_ball_the_camera_lost_is_named_when_nothing_else_fits() -> None:
    seen_early = [i / 30.0 for i in range(300)]  # frames with the ball in the first 10 s only
    assert failure_cause(record("timeout", (0.3, 0.2), True), HALF_LENGTH, HALF_WIDTH,
                         ball_seen=seen_early) == "ball_unseen"


def test_the_documented_order_is_the_tested_one() -> None:
    assert CAUSES.index("ball_in_corner") < CAUSES.index("stalled") < CAUSES.index("ball_unseen")

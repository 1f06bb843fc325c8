"""World: seeded resets, walls and goals, the referee, top-down friction, scene export."""

from __future__ import annotations

import math

import pytest

from protege.hardware.profiles import MotorCommand, profile
from protege.runtime.geometry import DEFAULT_FIELD, Pose2D
from protege.sim.world import PlacementError, RobotSpec, Scenario, World, WorldParams

TEAM = [RobotSpec("twin", "wheeled", 1), RobotSpec("tank", "tank", 2), RobotSpec("sapien", "humanoid", 3),
        RobotSpec("me", "wheeled", 4), RobotSpec("tank2", "tank", 5)]
F = DEFAULT_FIELD


def _world(robots=TEAM, **params) -> World:
    return World(robots, F, WorldParams(**params))


def test_reset_is_reproducible_from_the_seed_and_differs_between_seeds():
    a, b = _world(), _world()
    pa, pb = a.reset(42), b.reset(42)
    assert pa.robots == pb.robots and pa.ball == pb.ball
    assert a.reset(43).robots != pa.robots


def test_random_starts_are_inside_the_field_and_do_not_overlap():
    w = _world()
    for seed in range(60):
        pl = w.reset(seed)
        items = [(p.x, p.y, w.bodies[rid].radius) for rid, p in pl.robots.items()] + [(*pl.ball, F.ball_radius)]
        for x, y, r in items:
            assert F.inside(x, y, margin=r), (seed, x, y)
        for i in range(len(items)):
            for j in range(i + 1, len(items)):
                (xi, yi, ri), (xj, yj, rj) = items[i], items[j]
                assert math.hypot(xi - xj, yi - yj) >= ri + rj, (seed, i, j)
        assert abs(pl.ball[0]) <= F.half_length - 0.3 + 1e-9  # not starting in front of a goal


def test_an_episode_replays_exactly_given_seed_and_actuations():
    def play(seed: int) -> tuple:
        w = _world()
        w.reset(seed)
        for k in range(90):
            if k % 10 == 0:
                w.actuate("twin", MotorCommand(0.15, 0.12))
                w.actuate("tank", MotorCommand(-0.08, 0.08))
            w.step()
        return tuple((p.x, p.y, p.theta) for p in w.poses().values()), w.ball

    assert play(7) == play(7)
    assert play(7) != play(8)


def test_fixed_starts_are_kept_and_bad_ones_are_refused():
    w = _world()
    pl = w.reset(1, Scenario(robot_starts={"me": Pose2D(-1.0, 0.2, 0.5)}, ball_start=(0.3, -0.1)))
    assert pl.robots["me"] == Pose2D(-1.0, 0.2, 0.5) and pl.ball == (0.3, -0.1)
    assert w.robot_pose("me").x == pytest.approx(-1.0)
    with pytest.raises(PlacementError, match="not inside the field"):
        w.reset(1, Scenario(robot_starts={"me": Pose2D(2.0, 0.0, 0.0)}))
    with pytest.raises(PlacementError, match="overlap"):
        w.reset(1, Scenario(robot_starts={"me": Pose2D(0.0, 0.0, 0.0), "twin": Pose2D(0.05, 0.0, 0.0)}))
    with pytest.raises(PlacementError, match="not in the world"):
        w.reset(1, Scenario(robot_starts={"nobody": Pose2D(0.0, 0.0, 0.0)}))
    crowd = [RobotSpec(f"r{i}", "wheeled", i) for i in range(80)]
    with pytest.raises(PlacementError, match="too crowded"):
        World(crowd).reset(0, Scenario(max_tries=200))


def _kick(w: World, start: tuple[float, float], velocity: tuple[float, float], seconds: float = 3.0):
    w.reset(0, Scenario(ball_start=start, time_limit=0,
                        robot_starts={r.robot_id: Pose2D(-0.9 + 0.3 * i, 0.55, 0.0) for i, r in enumerate(TEAM)}))
    w.ball_body.velocity = velocity
    events = []
    for _ in range(round(seconds / w.params.dt)):
        events += w.step()
    return events


def test_goal_own_goal_and_a_shot_beside_the_goal():
    w = _world()
    events = _kick(w, (F.half_length - 0.3, 0.05), (1.5, 0.0))
    assert [e.kind for e in events] == ["goal"]
    bx, by = w.ball
    assert F.half_length < bx <= F.half_length + F.goal_depth  # held by the net
    events = _kick(w, (-F.half_length + 0.3, -0.1), (-1.5, 0.0))
    assert [e.kind for e in events] == ["own_goal"]
    assert -F.half_length - F.goal_depth <= w.ball[0] < -F.half_length
    events = _kick(w, (F.half_length - 0.3, 0.5), (1.5, 0.0))  # beside the goal: off the end wall
    assert events == []
    assert w.ball[0] < F.half_length and w.ball_body.velocity.x <= 0.0


def test_a_ball_half_over_the_line_is_not_a_goal():
    w = _world()
    w.reset(0, Scenario(ball_start=(F.half_length - 0.15, 0.0), time_limit=0))
    w.ball_body.position = (F.half_length + F.ball_radius * 0.5, 0.0)  # centre past the line, ball not fully in
    assert w.step() == []
    w.ball_body.position = (F.half_length + F.ball_radius * 1.5, 0.0)
    assert [e.kind for e in w.step()] == ["goal"]


def test_timeout_fires_once_at_the_time_limit():
    w = _world()
    w.reset(3, Scenario(time_limit=0.5))
    events = []
    for _ in range(40):
        events += w.step()
    assert [e.kind for e in events] == ["timeout"]
    assert events[0].episode_t == pytest.approx(0.5, abs=w.params.dt / 2)
    w.reset(4, Scenario(time_limit=0.5))  # a reset starts a new episode clock
    assert w.over is None and w.episode_t == 0.0


def test_the_ball_rolls_to_a_stop_and_walls_keep_it_in():
    w = _world()
    _kick(w, (0.0, -0.3), (0.6, 0.0), seconds=4.0)
    assert w.ball_body.velocity.length == 0.0
    travelled = w.ball[0]
    assert 0.2 < travelled < 1.0  # rolled a while, then stopped by rolling resistance
    _kick(w, (0.0, -0.3), (0.0, -3.0), seconds=1.0)
    assert abs(w.ball[1]) <= F.half_width  # bounced off the side wall, did not tunnel


def test_robots_stay_inside_the_walls_when_driving_into_them():
    w = _world([RobotSpec("twin", "wheeled", 1)])
    w.reset(0, Scenario(robot_starts={"twin": Pose2D(0.0, 0.0, math.pi / 2)}, ball_start=(1.0, -0.6), time_limit=0))
    w.actuate("twin", MotorCommand(0.25, 0.25))
    for _ in range(150):  # 5 s at 0.25 m/s would be 1.25 m: the wall is 0.75 m away
        w.step()
    y = w.robot_pose("twin").y
    r = profile("wheeled").radius
    assert F.half_width - r - 0.01 < y <= F.half_width - r + 0.002


def test_top_down_friction_stops_a_shoved_robot_and_cancels_lateral_drift():
    w = _world([RobotSpec("twin", "wheeled", 1)])
    w.reset(0, Scenario(robot_starts={"twin": Pose2D(0.0, 0.0, 0.0)}, ball_start=(1.0, -0.6), time_limit=0))
    body = w.bodies["twin"].body
    body.velocity = (0.0, 0.5)  # shoved sideways
    for _ in range(3):  # 0.1 s
        w.step()
    assert body.velocity.length < 1e-3
    assert w.robot_pose("twin").y < 0.02
    w.actuate("twin", MotorCommand(0.15, 0.15))
    for _ in range(15):
        w.step()
        vx, vy = body.velocity
        lateral = abs(-math.sin(body.angle) * vx + math.cos(body.angle) * vy)
        assert lateral < 0.01


def test_step_with_a_substep_hook_runs_it_at_substep_times():
    w = _world([RobotSpec("twin", "wheeled", 1)], substeps=4)
    w.reset(0)
    seen = []
    w.step(seen.append)
    w.step(seen.append)
    assert seen == pytest.approx([k * w.params.dt / 4 for k in range(8)])


def test_scene_exports_hats_at_their_body_heights():
    w = _world()
    w.reset(5)
    scene = w.scene()
    assert scene.ball == w.ball
    by_hat = {r.hat_id: r for r in scene.robots}
    assert set(by_hat) == {1, 2, 3, 4, 5}
    assert by_hat[3].hat_height == profile("humanoid").hat_height
    assert by_hat[2].hat_size == profile("tank").hat_size
    tank = w.robot_pose("tank")
    assert (by_hat[2].x, by_hat[2].y, by_hat[2].theta) == (tank.x, tank.y, tank.theta)


def test_world_refuses_duplicate_ids_and_hats():
    with pytest.raises(ValueError, match="duplicate robot ids"):
        World([RobotSpec("a", "wheeled", 1), RobotSpec("a", "tank", 2)])
    with pytest.raises(ValueError, match="share a hat"):
        World([RobotSpec("a", "wheeled", 1), RobotSpec("b", "tank", 1)])
    with pytest.raises(ValueError, match="unknown body"):
        World([RobotSpec("a", "hovercraft", 1)])


def test_a_benched_robot_must_stand_clear_of_the_walls():
    world = World([RobotSpec("a", "wheeled", 1), RobotSpec("b", "tank", 2)])
    with pytest.raises(PlacementError, match="benched 'a'.*not clear of the walls"):
        world.reset(1, Scenario(benched={"a": Pose2D(0.0, 0.70, 0.0)}))
    with pytest.raises(PlacementError, match="both benched and given a start"):
        world.reset(1, Scenario(robot_starts={"a": Pose2D(0.0, 0.0, 0.0)}, benched={"a": Pose2D(0.0, 0.9, 0.0)}))
    placed = world.reset(1, Scenario(benched={"a": Pose2D(0.0, 0.9, 0.0)}))
    assert placed.robots["a"] == Pose2D(0.0, 0.9, 0.0) and abs(placed.robots["b"].y) < 0.75

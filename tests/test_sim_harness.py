"""The in-process harness and the sim config."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from protege.hardware.ir_link import IRLinkParams
from protege.hardware.profiles import profile
from protege.runtime.config import ConfigError
from protege.runtime.geometry import Pose2D
from protege.sim.config import SimConfig
from protege.sim.harness import DirectLink, Harness, IRLossLink
from protege.sim.world import Scenario

SMALL_CAMERA = {"width": 320, "height": 180}


def _config(**extra) -> SimConfig:
    return SimConfig.from_dict({"robots": {"me": {"body": "wheeled", "hat": 1}, "tank": {"body": "tank", "hat": 2}},
                                "cameras": {"main": SMALL_CAMERA}, **extra})


def test_harness_renders_the_camera_and_reports_truth():
    h = Harness(_config(), seed=3)
    image = h.frame()
    assert image.shape == (180, 320, 3) and image.dtype == np.uint8
    assert image is h.frame()  # cached within a step
    h.run_primitive("me", "forward")
    truth = h.truth()
    assert truth.tick == h.world.tick and truth.t == pytest.approx(h.t)
    me = next(r for r in truth.robots if r.id == "me")
    assert (me.x, me.y, me.theta) == tuple(h.world.robot_pose("me").__dict__.values())
    assert (truth.ball_x, truth.ball_y) == h.world.ball
    assert not np.array_equal(h.frame(), image)  # the picture changed with the world


def test_observer_sees_every_frame_with_its_time():
    seen = []

    def observer(image, t, seq):
        seen.append((image.shape, t, seq))
        return seq * 10

    h = Harness(_config(), seed=1, observer=observer, keep_observations=5)
    h.run(0.2)
    assert [s[2] for s in seen] == [1, 2, 3, 4, 5, 6]
    assert seen[-1][1] == pytest.approx(0.2)
    assert h.last_observation == 60 and list(h.observations) == [20, 30, 40, 50, 60]


def test_execute_holds_for_the_duration_then_stops():
    h = Harness(_config(), seed=2, scenario=Scenario(robot_starts={"me": Pose2D(0, 0, 0)}, ball_start=(1.0, 0.6)))
    ex = h.execute("me", "forward")
    assert ex.t_end - ex.t_start == pytest.approx(profile("wheeled").primitives["forward"].duration)
    assert h.busy("me")
    h.run(1.0)
    assert not h.busy("me")
    x = h.world.robot_pose("me").x
    h.run(0.5)
    assert h.world.robot_pose("me").x == pytest.approx(x, abs=1e-6)  # stopped, and stays stopped
    assert x == pytest.approx(0.045, rel=0.15)


def _ir_moves(link: IRLossLink, n: int = 8) -> int:
    h = Harness(_config(), seed=4, link=link, scenario=Scenario(
        robot_starts={"me": Pose2D(-0.5, 0, 0), "tank": Pose2D(0.5, 0, 0)}, ball_start=(1.0, 0.6), time_limit=0))
    moved = 0
    for _ in range(n):
        before = h.world.robot_pose("me")
        h.run_primitive("me", "forward", settle=0.1)
        moved += before.to_local(h.world.robot_pose("me")).x > 0.02
    return moved


def test_ir_loss_link_loses_commands_as_the_link_model_says():
    robots = {"me": profile("wheeled"), "tank": profile("tank")}
    clean = IRLinkParams(loss=0.0, burst_enter=0.0, bit_error=0.0)
    assert _ir_moves(IRLossLink(robots, clean, seed=1)) == 8
    dead = IRLinkParams(loss=1.0, burst_enter=0.0)
    assert _ir_moves(IRLossLink(robots, dead, seed=1)) == 0
    lossy = IRLossLink.from_config(_config(sim={"ir": {"loss": 0.5, "repeats": 1, "burst_enter": 0.0}}), seed=2)
    assert lossy.params.loss == 0.5 and lossy.rx["tank"].channel == 1
    assert 0 < _ir_moves(lossy, n=16) < 16  # some commands lost: the robot simply did not move


def test_send_rejects_what_the_body_cannot_take():
    from protege.hardware.profiles import ActionCommand

    h = Harness(_config(), seed=0, link=DirectLink())
    with pytest.raises(ValueError, match="takes MotorCommand"):
        h.send("me", ActionCommand("step_forward"))
    assert h.rejected == 1
    with pytest.raises(ValueError, match="no robot 'ghost'"):
        h.execute("ghost", "forward")


# ------------------------------------------------------------------ config


def test_config_from_the_launchers_json_shape(tmp_path):
    data = {
        "team": "demo", "node": "sim",
        "clock": {"mode": "lockstep", "dt": 0.05},
        "robots": {"tank": {"body": "tank", "hat": 3, "role": "demonstrator", "adapter": "sim-can",
                            "skill": "expert", "adapter_options": {"can_node": 2}, "skill_params": {},
                            "start": [0.2, -0.1, 1.0]},
                   "me": {"body": "wheeled", "hat": 1, "role": "imitator", "adapter": "sim-ir", "start": None}},
        "cameras": {"main": {"width": 640, "height": 360, "position": [0.0, -2.0, 1.9], "fps": 20.0}},
        "episodes": {"count": 2, "time_limit": 5.0, "seed": 9},
        "sim": {"world": {"substeps": 5}, "bodies": {"tank": {"slip_mean": 0.2}}, "frame_format": "gray8",
                "ir": {"loss": 0.1}, "ball_start": [0.0, 0.0]},
        "expect_lockstep": ["vision-main", "tank", "me"],
    }
    path = tmp_path / "sim.json"
    path.write_text(json.dumps(data))
    c = SimConfig.from_json_file(path)
    assert c.team == "demo" and c.clock.dt == 0.05 and c.world_params.dt == 0.05 and c.world_params.substeps == 5
    assert c.robots["tank"].start == Pose2D(0.2, -0.1, 1.0) and c.robots["me"].start is None
    assert c.robots["tank"].adapter_options == {"can_node": 2}
    assert c.cameras["main"].position == (0.0, -2.0, 1.9) and c.cameras["main"].fps == 20.0
    assert c.body_params("tank").slip_mean == 0.2
    assert c.scenario().robot_starts == {"tank": Pose2D(0.2, -0.1, 1.0)} and c.scenario().time_limit == 5.0
    assert c.expect_lockstep == ("vision-main", "tank", "me")


@pytest.mark.parametrize("patch, message", [
    ({"robots": {}}, "robots: at least one robot is needed"),
    ({"robots": {"me": {"hat": 1}}}, "robots.me.body: missing"),
    ({"robots": {"me": {"body": "wheeled", "hat": 44}}}, "robots.me.hat: 44 is outside the hat ids"),
    ({"robots": {"me": {"body": "wheeled", "hat": 1, "start": [5.0, 0.0, 0.0]}}}, "robots.me.start"),
    ({"robots": {"Me!": {"body": "wheeled", "hat": 1}}}, "robots.Me!"),
    ({"clock": {"mode": "warp"}}, "clock.mode"),
    ({"clock": {"dt": "fast"}}, "clock.dt: expected a number"),
    ({"cameras": {"main": {"position": [0.0, 1.0]}}}, "cameras.main.position: expected 3 items"),
    ({"sim": {"frame_format": "webp"}}, "sim.frame_format"),
    ({"sim": {"world": {"gravity": 9.8}}}, "sim.world.gravity: unknown field"),
    ({"sim": {"bodies": {"tank": {"grip": 1}}}}, "sim.bodies.tank"),
    ({"sim": {"ir": {"loss": 2.0}}}, "sim.ir"),
    ({"episodes": {"count": -1}}, "episodes"),
    ({"surprise": 1}, "surprise: unknown field"),
])
def test_config_errors_name_the_bad_field(patch, message):
    data = {"robots": {"me": {"body": "wheeled", "hat": 1}}}
    data.update(patch)
    with pytest.raises(ConfigError) as info:
        SimConfig.from_dict(data)
    assert message in str(info.value)


def test_the_launchers_sim_node_config_is_accepted():
    from protege.console.team import parse_team

    team = parse_team({"team": "demo", "robots": {
        "tank": {"body": "tank", "hat": 3, "adapter": "sim-can", "adapter_options": {"can_node": 1}},
        "me": {"body": "wheeled", "hat": 1, "role": "imitator"}},
        "episodes": {"count": 4}, "sim": {"frame_format": "jpeg", "world": {"substeps": 6}}})
    spec = next(s for s in team.node_specs() if s.module == "protege.sim.node")
    config = SimConfig.from_dict(json.loads(json.dumps(spec.config)))  # as written to and read from the file
    assert config.team == "demo" and config.episodes.count == 4
    assert config.robots["tank"].adapter == "sim-can" and config.robots["tank"].adapter_options == {"can_node": 1}
    assert config.robots["me"].start is None
    assert config.sim.frame_format == "jpeg" and config.world_params.substeps == 6
    assert set(config.expect_lockstep) == {"vision-main", "tank", "me"}


def test_the_launcher_passes_a_fixed_start_through():
    from protege.console.team import parse_team

    team = parse_team({"team": "demo", "robots": {"me": {"body": "wheeled", "hat": 1, "start": [0.1, 0.2, 0.0]}}})
    spec = next(s for s in team.node_specs() if s.module == "protege.sim.node")
    config = SimConfig.from_dict(json.loads(json.dumps(spec.config)))
    assert config.robots["me"].start == Pose2D(0.1, 0.2, 0.0)


def test_episode_rotation_gives_every_robot_the_same_starts():
    c = _config(sim={"episode_robots": ["me", "tank"]}, episodes={"seed": 10})
    assert [c.episode_plan(i) for i in range(4)] == [(10, "me"), (10, "tank"), (11, "me"), (11, "tank")]
    assert _config(sim={"episode_robot": "tank"}).episode_plan(2) == (3, "tank")
    assert _config().episode_plan(2) == (3, "")
    with pytest.raises(ConfigError, match=r"sim.episode_robots\[1\]: 'ghost' is not a robot"):
        _config(sim={"episode_robots": ["me", "ghost"]})


def test_a_reset_mid_command_leaves_the_ir_link_consistent_with_the_bodies():
    robots = {"me": profile("wheeled"), "tank": profile("tank")}
    link = IRLossLink(robots, IRLinkParams(loss=0.0, burst_enter=0.0, bit_error=0.0), seed=1)
    scenario = Scenario(robot_starts={"me": Pose2D(-0.5, 0, 0), "tank": Pose2D(0.5, 0, 0)}, ball_start=(1.0, 0.6))
    h = Harness(_config(), seed=4, link=link, scenario=scenario)
    h.execute("me", "forward")
    h.run(0.1)  # reset while "forward" runs
    h.reset(5)
    h.run_primitive("me", "forward", settle=0.1)  # the same command again must move the robot
    assert h.world.robot_pose("me").x > -0.5 + 0.03


def test_episodes_about_one_robot_bench_the_others_behind_the_far_wall():
    from protege.sim.world import World

    c = _config(sim={"episode_robots": ["me", "tank"]})
    scenario = c.scenario("tank")
    assert set(scenario.benched) == set(c.robots) - {"tank"} and not scenario.robot_starts
    world = World(c.robot_specs(), c.sim.field, c.world_params)
    placement = world.reset(3, scenario)
    wall = c.sim.field.half_width + 2 * c.world_params.wall_thickness
    for r in scenario.benched:
        pose = placement.robots[r]
        assert pose.y - world.bodies[r].radius >= wall and world.off_pitch(pose.x, pose.y, world.bodies[r].radius)
    assert c.sim.field.inside(placement.robots["tank"].x, placement.robots["tank"].y)  # the one playing: on it
    assert c.scenario("").benched == {} and c.scenario("").robot_starts == {}  # about everyone: nobody sits out


def test_a_benched_robot_is_out_of_play_and_hides_no_calibration_marker():
    from protege.runtime.geometry import default_field_markers
    from protege.sim.config import BENCH_MARKER_CLEARANCE
    from protege.sim.world import World

    robots = {f"r{i}": {"body": body, "hat": i + 1} for i, body in enumerate(["wheeled", "tank", "humanoid"] * 2)}
    c = SimConfig.from_dict({"robots": robots, "sim": {"bench": ["r0", "r2"]}})
    scenario = c.scenario("r1")
    assert set(scenario.benched) == set(robots) - {"r1"}
    far = [m.x for m in default_field_markers(c.sim.field) if m.y > 0]
    for pose in scenario.benched.values():
        assert min(abs(pose.x - x) for x in far) >= BENCH_MARKER_CLEARANCE
    assert set(c.scenario("").benched) == {"r0", "r2"}  # everyone plays but the bench
    # the ball driven hard along the far wall passes every benched robot without touching one
    world = World(c.robot_specs(), c.sim.field, c.world_params)
    world.reset(1, dataclasses.replace(scenario, ball_start=(-1.2, c.sim.field.half_width - 0.03)))
    before = {r: world.robot_pose(r) for r in scenario.benched}
    world.ball_body.velocity = (2.0, 0.3)
    for _ in range(60):
        world.step()
    assert world.ball_body.position.x > 0.5
    assert all(abs(world.robot_pose(r).x - before[r].x) + abs(world.robot_pose(r).y - before[r].y) < 1e-6 for r in before)


def test_the_bench_is_checked_by_name():
    with pytest.raises(ConfigError, match=r"sim\.bench\[0\].*'nobody' is not a robot"):
        _config(sim={"bench": ["nobody"]})
    with pytest.raises(ConfigError, match=r"sim\.bench\[0\].*plays episodes"):
        _config(sim={"bench": ["me"], "episode_robots": ["me", "tank"]})
    crowd = {f"r{i}": {"body": "wheeled", "hat": i + 1} for i in range(11)}
    with pytest.raises(ConfigError, match=r"sim\.bench_others.*10 robots would sit out.*seats 9"):
        SimConfig.from_dict({"robots": crowd, "sim": {"episode_robot": "r0"}})
    SimConfig.from_dict({"robots": crowd})  # everyone plays: nobody sits out
    SimConfig.from_dict({"robots": crowd, "sim": {"episode_robot": "r0", "bench_others": False}})

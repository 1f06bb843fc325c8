"""Bodies: each primitive moves its body as its profile says, with the body's own noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protege.hardware.profiles import ActionCommand, MotorCommand, profile
from protege.runtime.geometry import Pose2D
from protege.sim.bodies import (
    DEFAULT_BODY_PARAMS,
    HumanoidBody,
    TankParams,
    WheeledParams,
    body_params,
    make_body,
)
from protege.sim.config import SimConfig
from protege.sim.harness import Harness
from protege.sim.world import Scenario

BALL_FAR = (1.2, -0.62)  # a corner where no test start comes near
SEEDS = range(12)
# per body: (relative magnitude tolerance, direction tolerance rad, turn tolerance relative) for ONE execution
TOLERANCE = {"wheeled": (0.15, 0.12, 0.15), "tank": (0.40, 0.35, 0.40), "humanoid": (0.50, 0.45, 0.40)}
# per body: how far a turn in place may wander (m): a walker shuffles, treads skid
TURN_WANDER = {"wheeled": 0.005, "tank": 0.01, "humanoid": 0.02}


def _harness(body: str, **sim) -> Harness:
    return Harness(SimConfig.from_dict({"robots": {"r": {"body": body, "hat": 1}}, "sim": sim}), seed=0)


def _start(seed: int) -> Pose2D:
    rng = np.random.default_rng(1000 + seed)  # away from the walls: |x| < 0.8, |y| < 0.35
    return Pose2D(float(rng.uniform(-0.8, 0.8)), float(rng.uniform(-0.35, 0.35)), float(rng.uniform(-math.pi, math.pi)))


def _run(h: Harness, seed: int, primitive: str) -> tuple[float, float, float]:
    start = _start(seed)
    h.reset(seed, Scenario(robot_starts={"r": start}, ball_start=BALL_FAR, time_limit=0))
    h.run_primitive("r", primitive, settle=0.1)
    d = start.to_local(h.world.robot_pose("r"))
    return d.x, d.y, d.theta


@pytest.mark.parametrize("body", ["wheeled", "tank", "humanoid"])
def test_every_primitive_moves_as_its_nominal(body):
    h = _harness(body)
    mag_tol, dir_tol, turn_tol = TOLERANCE[body]
    for name, prim in profile(body).primitives.items():
        fx, fy, ft = prim.nominal
        results = np.array([_run(h, seed, name) for seed in SEEDS])
        for dx, dy, dth in results:
            if math.hypot(fx, fy) > 0:  # a translation: right direction, right size, little turning
                nominal = math.hypot(fx, fy)
                assert abs(math.hypot(dx, dy) - nominal) <= mag_tol * nominal, (body, name, dx, dy)
                err = math.atan2(fx * dy - fy * dx, fx * dx + fy * dy)
                assert abs(err) <= dir_tol, (body, name, dx, dy)
                assert abs(dth) <= 0.12, (body, name, dth)
            else:  # a turn in place: right sign and size, little translation
                assert abs(dth - ft) <= turn_tol * abs(ft), (body, name, dth)
                assert math.hypot(dx, dy) <= TURN_WANDER[body], (body, name, dx, dy)
        # and on average close to the nominal (noise is zero-mean up to slip)
        mean = results.mean(axis=0)
        if math.hypot(fx, fy) > 0:
            ratio = math.hypot(mean[0], mean[1]) / math.hypot(fx, fy)
        else:
            ratio = mean[2] / ft
        assert 0.75 <= ratio <= 1.1, (body, name, ratio)


def _forward_spread(body: str, n: int = 30) -> tuple[float, float]:
    h = _harness(body)
    fwd = profile(body).primitives["forward"].nominal[0]
    res = np.array([_run(h, seed, "forward") for seed in range(n)])
    return float(np.std(res[:, 0] / fwd)), float(np.std(res[:, 2]))


def test_tank_slips_more_than_wheeled():
    wheeled_len, wheeled_heading = _forward_spread("wheeled")
    tank_len, tank_heading = _forward_spread("tank")
    assert tank_len > 2.0 * wheeled_len, (tank_len, wheeled_len)
    assert tank_heading > 2.0 * wheeled_heading, (tank_heading, wheeled_heading)
    assert wheeled_len > 0.0  # the twin is not noise-free either


def test_tank_is_slower_straight_and_faster_turning_than_wheeled():
    w, t = _harness("wheeled"), _harness("tank")
    assert _run(t, 1, "forward")[0] < 0.7 * _run(w, 1, "forward")[0]
    assert _run(t, 1, "turn_left")[2] > 1.3 * _run(w, 1, "turn_left")[2]


def test_humanoid_sways_sideways_during_a_step_and_returns():
    h = _harness("humanoid", bodies={"humanoid": {"sway_noise": 0.0, "step_lateral_noise": 0.0,
                                                  "step_heading_noise": 0.0}})
    start = Pose2D(0.0, 0.0, 0.3)
    h.reset(3, Scenario(robot_starts={"r": start}, ball_start=BALL_FAR, time_limit=0))
    h.execute("r", "step_forward")
    lateral = []
    while h.busy("r"):
        h.step()
        lateral.append(start.to_local(h.world.robot_pose("r")).y)
    amp = profile("humanoid").extra["sway_amplitude"]
    quarter = len(lateral) // 4
    assert max(lateral) == pytest.approx(amp, rel=0.25)  # sways left first ...
    assert min(lateral) == pytest.approx(-amp, rel=0.25)  # ... then right
    assert int(np.argmax(lateral)) < int(np.argmin(lateral))
    assert abs(lateral[quarter - 1]) > 0.6 * amp
    assert abs(lateral[-1]) < 0.15 * amp  # and ends back on its line


def test_humanoid_side_steps_are_lateral():
    h = _harness("humanoid")
    dx, dy, _ = _run(h, 4, "side_step_left")
    assert dy > 0.03 and abs(dx) < 0.015
    dx, dy, _ = _run(h, 4, "side_step_right")
    assert dy < -0.03 and abs(dx) < 0.015


def _humanoid_facing_ball(seed: int = 0) -> Harness:
    h = _harness("humanoid")
    r = profile("humanoid").radius
    h.reset(seed, Scenario(robot_starts={"r": Pose2D(-0.3, 0.1, 0.0)}, ball_start=(-0.3 + r + 0.021 + 0.004, 0.1),
                           time_limit=0))
    return h


def test_step_over_passes_the_ball_without_touching_it():
    h = _humanoid_facing_ball()
    ball0 = h.world.ball
    start = h.world.robot_pose("r")
    h.run_primitive("r", "step_over", settle=0.2)
    moved = start.to_local(h.world.robot_pose("r"))
    assert moved.x == pytest.approx(0.14, rel=0.35)
    assert h.world.robot_pose("r").x > ball0[0]  # it is past the ball's centre
    assert math.dist(h.world.ball, ball0) < 1e-6  # the ball did not move at all
    body = h.world.bodies["r"]
    assert isinstance(body, HumanoidBody) and not body.collides_with_ball()  # still straddling it
    for _ in range(3):
        h.run_primitive("r", "step_forward")
    assert body.collides_with_ball()  # clear of the ball: contact is back
    assert math.dist(h.world.ball, ball0) < 1e-6


def test_walking_into_the_ball_pushes_it():
    h = _humanoid_facing_ball()
    ball0 = h.world.ball
    for _ in range(3):
        h.run_primitive("r", "step_forward")
    assert h.world.ball[0] - ball0[0] > 0.02


def test_bad_actuations_are_rejected_with_clear_errors_and_the_world_keeps_running():
    h = Harness(SimConfig.from_dict({"robots": {"w": {"body": "wheeled", "hat": 1},
                                                "h": {"body": "humanoid", "hat": 2}}}), seed=2)
    w, hb = h.world.bodies["w"], h.world.bodies["h"]
    before = (w.pose, hb.pose)
    with pytest.raises(ValueError, match="takes MotorCommand"):
        h.world.actuate("w", ActionCommand("step_forward"))
    with pytest.raises(ValueError, match="takes ActionCommand"):
        h.world.actuate("h", MotorCommand(0.1, 0.1))
    with pytest.raises(ValueError, match="has no action 'fly'.*step_over"):
        h.world.actuate("h", ActionCommand("fly"))
    with pytest.raises(ValueError, match="exceed the motor limit"):
        h.world.actuate("w", MotorCommand(5.0, 5.0))
    with pytest.raises(ValueError, match="not a number"):
        h.world.actuate("w", MotorCommand(float("nan"), 0.0))
    with pytest.raises(ValueError, match="no robot 'ghost'"):
        h.world.actuate("ghost", MotorCommand(0.0, 0.0))
    with pytest.raises(ValueError, match="has no primitive 'jump'"):
        h.execute("w", "jump")
    with pytest.raises(ValueError, match="hold must be a positive"):
        h.world.actuate("w", MotorCommand(0.1, 0.1), hold=-1.0)
    assert w.rejected == 4 and hb.rejected == 2  # "jump" never reached the body
    h.run(0.5)  # nothing was applied, nothing moves, the world runs on
    assert w.pose == before[0] and hb.pose == before[1]
    h.run_primitive("w", "forward")
    assert w.pose != before[0]


def test_a_repeated_command_keeps_its_noise_draw_and_a_new_one_redraws():
    body = make_body("tank", "t", rng=np.random.default_rng(0))
    body.actuate(MotorCommand(0.09, 0.09))
    first = (body._left, body._right)
    body.actuate(MotorCommand(0.09, 0.09))  # an IR repeat / keep-alive
    assert (body._left, body._right) == first
    body.actuate(MotorCommand(0.0, 0.0))
    body.actuate(MotorCommand(0.09, 0.09))
    assert (body._left, body._right) != first


def test_body_params_have_one_default_place_and_checked_overrides():
    assert isinstance(DEFAULT_BODY_PARAMS["tank"], TankParams)
    assert DEFAULT_BODY_PARAMS["tank"].slip_mean > WheeledParams().slip_mean
    assert body_params("tank", {"mass": 0.3}).mass == 0.3
    with pytest.raises(ValueError, match="bodies.tank.grip: no such parameter"):
        body_params("tank", {"grip": 1.0})
    with pytest.raises(ValueError, match="unknown body 'hover'"):
        body_params("hover")
    with pytest.raises(ValueError, match="tank body 't' needs TankParams, got HumanoidParams"):
        make_body("tank", "t", DEFAULT_BODY_PARAMS["humanoid"])

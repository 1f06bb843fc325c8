"""Closed-loop checks of the skills in the in-process episode runner.

STAND-IN VIEW: these run the robot node's brain with the runner's
``vision=False`` mode, in which the truth poses stand in for the vision
server, so they test the controllers and the physics, not the detector.
Robot processes never do this: the robot node only ever reads vision keys.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from protege.agents.demonstrators.skills import make_skill
from protege.sim.runner import RunnerParams, run_episodes
from protege.agents.robot_node import RobotBrain, RobotNodeParams
from protege.hardware.profiles import profile
from protege.sim.config import SimConfig


def play(body: str, skill: str, seed: int, time_limit: float = 60.0, params: dict | None = None):
    """One episode of one robot; returns (outcome, episode time, [(primitive, t, ball before, ball after)])."""
    cfg = SimConfig.from_dict({"robots": {"me": {"body": body, "hat": 1, "adapter": "sim-can"}},  # a perfect wire
                               "episodes": {"count": 1, "time_limit": time_limit, "seed": seed}})
    brain = RobotBrain("me", profile(body), make_skill(skill, params), RobotNodeParams(), seed=seed)
    result = run_episodes(cfg, {"me": brain}, RunnerParams(vision=False, seed=seed, trajectory_every=1))
    (ep,) = result.episodes
    t, ball = ep.ball[:, 0], ep.ball[:, 1:]

    def ball_at(when: float) -> tuple[float, float]:
        i = min(int(np.searchsorted(t, when - 1e-9)), len(t) - 1)  # the first frame at or after `when`
        return float(ball[i, 0]), float(ball[i, 1])

    log = [(c.primitive, c.t_start, ball_at(c.t_start), ball_at(c.t_start + c.duration)) for c in ep.commands["me"]]
    return ep.outcome, ep.episode_t, log


@pytest.mark.parametrize("body", ["wheeled", "tank"])
def test_expert_scores_from_random_starts(body):
    results = [play(body, "expert", seed) for seed in range(5)]
    kinds = [k for k, _, _ in results]
    assert kinds.count("own_goal") == 0
    assert kinds.count("goal") >= 4, results  # measured: wheeled 50/50, tank 45/50 within 60 s (seeds 0..49)
    assert all(t < 60.0 for k, t, _ in results if k == "goal")


def test_saboteur_scores_in_its_own_goal():
    kinds = [play("wheeled", "saboteur", seed)[0] for seed in range(3)]
    assert kinds.count("own_goal") >= 2 and "goal" not in kinds


def test_humanoid_steps_over_the_ball_without_touching_it_and_scores():
    # seeds 3 and 4 start the humanoid on the goal side of the ball, so the ball is in its way
    stepped = 0
    goals = 0
    for seed in (3, 4):
        kind, _, log = play("humanoid", "humanoid", seed)
        goals += kind == "goal"
        overs = [entry for entry in log if entry[0] == "step_over"]
        for _name, _t, before, after in overs:
            assert math.dist(before, after) < 0.005  # stepped over, not kicked
        stepped += len(overs)
        assert {"side_step_left", "side_step_right"} & {e[0] for e in log}  # it lines up by side-stepping
    assert stepped >= 1
    assert goals >= 1

"""Closed-loop checks of the skills in the in-process episode runner.

STAND-IN VIEW: these run the robot node's brain with the runner's
``vision=False`` mode, in which the truth poses stand in for the vision
server, so they test the controllers and the physics, not the detector.
Robot processes never do this: the robot node only ever reads vision keys.
"""

from __future__ import annotations

import math

import pytest

from support.skills import play


# measured within 60 s, placement seeds 0..49, each frame seen a frame late (the runner's default, as in a launched
# team): wheeled 49/50, tank 33/50; with the frame of the instant it acts the tank scored 46/50 (docs/experiment.md)
@pytest.mark.parametrize("body, at_least", [("wheeled", 4), ("tank", 3)])
def test_expert_scores_from_random_starts(body, at_least):
    results = [play(body, "expert", seed) for seed in range(5)]
    kinds = [k for k, _, _ in results]
    assert kinds.count("own_goal") == 0
    assert kinds.count("goal") >= at_least, results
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

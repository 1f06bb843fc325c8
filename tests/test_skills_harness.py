"""Closed-loop checks of the skills in the in-process sim harness.

STAND-IN VIEW: these tests feed each skill a WorldView built from the harness's
ground truth (``Harness.truth()``), in place of the vision server, so they test
the controllers and the physics, not the detector. Robot processes never do
this: the robot node only ever reads vision keys.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from protege.agents.demonstrators.skills import make_skill
from protege.agents.worldview import WorldView
from protege.hardware.profiles import profile

harness_mod = pytest.importorskip("protege.sim.harness")
config_mod = pytest.importorskip("protege.sim.config")


def play(body: str, skill: str, seed: int, time_limit: float = 60.0, params: dict | None = None):
    """One episode of one robot; returns (event kind, episode time, [(primitive, t, ball before, ball after)])."""
    cfg = config_mod.SimConfig.from_dict({"robots": {"me": {"body": body, "hat": 1}},
                                          "episodes": {"time_limit": time_limit}})
    h = harness_mod.Harness(cfg, seed=seed)
    prof = profile(body)
    s = make_skill(skill, params)
    rng = np.random.default_rng(seed)
    view = WorldView()
    log: list[tuple[str, float, tuple[float, float], tuple[float, float]]] = []
    current: list | None = None
    while True:
        if not h.busy("me"):
            truth = h.truth()  # the stand-in for vision (see the module docstring)
            if current is not None:
                current[3] = (truth.ball_x, truth.ball_y)
                log.append(tuple(current))
                current = None
            me = next(r for r in truth.robots if r.id == "me")
            view.observe_robot("me", me.x, me.y, me.theta, truth.t)
            view.observe_ball(truth.ball_x, truth.ball_y, truth.t)
            name = s.decide(view, "me", prof, rng)
            if name is not None:
                h.execute("me", name)
                current = [name, truth.t, (truth.ball_x, truth.ball_y), None]
        events = h.step()
        if events:
            return events[0].kind, events[0].episode_t, log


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

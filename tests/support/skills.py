"""Helpers shared by the skill tests: a hand-built world view, and one closed-loop episode in the runner."""

from __future__ import annotations

import numpy as np

from protege.agents.demonstrators.skills import make_skill
from protege.agents.robot_node import RobotBrain, RobotNodeParams
from protege.agents.worldview import WorldView
from protege.hardware.profiles import profile
from protege.sim.config import SimConfig
from protege.sim.runner import RunnerParams, run_episodes


def view_of(me: tuple[float, float, float], ball: tuple[float, float], t: float = 1.0, robot: str = "me") -> WorldView:
    v = WorldView()
    v.observe_robot(robot, *me, t=t)
    v.observe_ball(*ball, t=t)
    return v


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

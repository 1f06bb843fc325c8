"""No truth where a robot listens: every message a robot or the imitator subscribes to carries, of where things
are, only what vision saw; the referee's placement goes to truth/episode, for the evaluator alone."""

from __future__ import annotations

import math
import threading

import pytest

from protege.console.launcher import Launcher
from protege.console.team import load_team
from protege.runtime.bounds import InputBounds
from protege.runtime.messages import (
    CameraFrame, Clock, DetectionFrame, EpisodeEvent, EpisodeTruth, Message, RobotPose, decode_any,
)
from protege.runtime.zconfig import client_settings, open_session

from conftest import TEAMS, run_to_end

#: What the referee may say on `episode`: its announcement, never a place.
REFEREE_WORDS = {"time_limit", "episode_t", "episodes"}


def test_every_node_refuses_an_episode_event_that_says_where_things_are():
    refused: list[str] = []
    forged = EpisodeEvent(0, "start", 1.0, robot="tank", detail={"robots": {"tank": [0.1, 0.2, 0.0]}})
    assert InputBounds().check(forged, refused.append) is None and refused == ["placement"]
    fine = EpisodeEvent(0, "start", 1.0, robot="tank", detail={"time_limit": 30.0})
    assert InputBounds().check(fine, refused.append) is fine


def _numbers(value) -> list[float]:
    if isinstance(value, bool):
        return []
    if isinstance(value, (int, float)):
        return [float(value)]
    if isinstance(value, dict):
        return [n for v in value.values() for n in _numbers(v)]
    if isinstance(value, (list, tuple)):
        return [n for v in value for n in _numbers(v)]
    return []


@pytest.mark.integration
def test_what_robots_hear_carries_no_placement(tmp_path, self_model):
    """A launched small team plays two episodes; everything on the keys a robot or the imitator subscribes to is
    recorded beside the sim's placements on truth/episode: no episode event or clock tick carries a placement
    coordinate, and only vision's detections and poses say where anything is."""
    team = load_team(TEAMS / "small.toml", ["episodes.count=2", "episodes.time_limit=4", "sim.publish_truth=true",
                                            f"imitator.model_path=\"{self_model}\""])
    launcher = Launcher(team, tmp_path / "run", quiet=True)
    launcher.start()
    heard: list[tuple[str, Message]] = []
    placements: list[EpisodeTruth] = []
    lock = threading.Lock()

    def keep(sample) -> None:
        try:
            m = decode_any(sample.payload.to_bytes())
        except Exception:
            return
        with lock:
            if isinstance(m, EpisodeTruth):
                placements.append(m)
            else:
                heard.append((str(sample.key_expr), m))

    session = open_session(client_settings(launcher.endpoint))
    prefix = f"protege/{team.name}"
    # the robot node's and the imitator's subscriptions (agents/robot_node.py, agents/imitator/node.py)
    subs = [session.declare_subscriber(f"{prefix}/{k}", keep)
            for k in ("episode", "clock", "vision/*/detections", "robot/*/pose", "truth/episode")]
    try:
        result = run_to_end(launcher, 120)
        assert result is not None, "the team did not finish its two episodes"
    finally:
        launcher.stop()
        for s in subs:
            s.undeclare()
        session.close()
    starts = [p for p in placements if p.event == "start"]
    assert len(starts) == 2 and all(p.robots and len(p.ball) == 2 for p in starts)
    events = [m for _, m in heard if isinstance(m, EpisodeEvent)]
    assert {e.event for e in events} >= {"reset", "start", "end"}
    for e in events:
        assert set(e.detail) <= REFEREE_WORDS, f"{e.event} says {sorted(e.detail)}"
    places = [v for p in starts for v in [*_numbers(p.robots), *p.ball] if abs(v) > 1e-3]
    for key, m in heard:
        if isinstance(m, (DetectionFrame, RobotPose, CameraFrame)):
            continue  # vision's to say
        assert isinstance(m, (EpisodeEvent, Clock)), f"{key} carries a {m.KIND}"
        for n in _numbers(m.to_dict()):
            assert not any(math.isclose(n, p, abs_tol=1e-9) for p in places), f"{key}: {m} names a placement"
    assert any(isinstance(m, DetectionFrame) for _, m in heard)  # the listener really heard the team

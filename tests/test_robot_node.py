"""The robot process's pure core (RobotBrain) and its config (RobotConfig), without zenoh."""

from __future__ import annotations

import json

import pytest

from protege.agents.robot_node import RobotBrain, RobotConfig, RobotNodeParams, RobotStatus, _cli, main
from protege.agents.demonstrators.skills import SkillError, make_skill
from protege.hardware.profiles import profile
from protege.runtime.config import ConfigError
from protege.runtime.messages import DetectionFrame, EpisodeEvent, RobotDetection, BallDetection

from conftest import TEAMS

WHEELED = profile("wheeled")


def frame(t: float, me=(-0.2, 0.0, 0.0), ball=(0.0, 0.0), robot: str = "twin") -> DetectionFrame:
    return DetectionFrame(seq=int(t * 30), t_capture=t, t_sent=t, camera="main",
                          robots=[RobotDetection(robot, 1, *me, 0.9, 0.0, 0.0)],
                          balls=[BallDetection(*ball, 0.9)])


def start(episode: int = 0, robot: str = "", t: float = 0.0, seed: int = 7) -> EpisodeEvent:
    return EpisodeEvent(episode=episode, event="start", t=t, seed=seed, robot=robot)


def brain(skill: str = "expert", **params) -> RobotBrain:
    return RobotBrain("twin", WHEELED, make_skill(skill), RobotNodeParams(**params))


# ---------------------------------------------------------------- brain


def test_waits_for_an_episode_start_then_plays():
    b = brain()
    b.on_detections(frame(0.1))
    assert b.state == "waiting" and b.control(0.1) == []
    assert b.on_episode(start(t=0.0))
    assert b.playing and b.control(0.1) == ["forward"]


def test_autostart_plays_from_launch():
    b = brain(autostart=True)
    b.on_detections(frame(0.1))
    assert b.control(0.1) == ["forward"]


def test_only_the_named_robot_plays_an_episode():
    b = brain()
    b.on_detections(frame(0.5))
    b.on_episode(start(robot="tank"))
    assert b.state == "paused" and b.control(0.5) == []
    b.on_episode(start(episode=1, robot="twin"))
    assert b.playing and b.episode == 1
    b.on_detections(frame(0.6))
    assert b.control(0.6) != []


@pytest.mark.parametrize("event", ["goal", "own_goal", "timeout", "reset", "end"])
def test_episode_end_events_pause_the_robot(event):
    b = brain()
    b.on_episode(start())
    b.on_detections(frame(0.1))
    assert b.on_episode(EpisodeEvent(episode=0, event=event, t=1.0))
    assert b.state == "paused" and b.control(1.0) == []


def test_unknown_events_are_counted_and_change_nothing():
    b = brain()
    b.on_episode(start())
    assert not b.on_episode(EpisodeEvent(episode=0, event="halftime", t=1.0))
    assert b.playing and b.ignored_events == 1


def test_decides_again_only_when_the_primitive_has_finished():
    b = brain()
    b.on_episode(start())
    b.on_detections(frame(0.0))
    assert b.control(0.0) == ["forward"]
    b.executed("forward", 0.0, 0.3)
    b.on_detections(frame(0.2))
    assert b.control(0.2) == []  # still running
    b.on_detections(frame(0.3))
    assert b.control(0.3) == ["forward"]
    assert b.executed_count == 1 and b.last_primitive == "forward"


def test_settle_delays_the_next_decision():
    b = brain(settle=0.1)
    b.on_episode(start())
    b.on_detections(frame(0.0))
    b.executed("forward", 0.0, 0.3)
    b.on_detections(frame(0.35))
    assert b.control(0.35) == [] and b.control(0.4) != []


def test_blind_robot_idles_and_retries_later():
    b = brain(idle_retry=0.2)
    b.on_episode(start())
    assert b.control(1.0) == [] and b.idle == 1  # no pose of me, no ball
    b.on_detections(frame(1.05))
    assert b.control(1.1) == []  # still waiting out idle_retry
    assert b.control(1.2) == ["forward"]


def test_adapter_failure_backs_off_and_is_counted():
    b = brain(error_backoff=0.5)
    b.on_episode(start())
    b.on_detections(frame(0.0))
    assert b.control(0.0) == ["forward"]
    b.failed(0.0, RuntimeError("bus off"))
    assert b.errors == 1 and "bus off" in b.last_error
    b.on_detections(frame(0.3))
    assert b.control(0.3) == [] and b.control(0.5) == ["forward"]


def test_start_forgets_poses_of_the_previous_placement():
    b = brain()
    b.on_detections(frame(1.0))
    b.on_episode(start(episode=1, t=2.0))
    assert b.control(2.0) == []  # the old pose is not trusted
    b.on_detections(frame(2.05))
    assert b.control(2.2) == ["forward"]


def test_each_episode_reseeds_the_skill_reproducibly():
    picks = []
    for _ in range(2):
        b = brain("random")
        b.on_episode(start(seed=11))
        seq = []
        for i in range(20):
            seq += b.control(i * 0.3)
            b.executed(seq[-1], 0.0, i * 0.3 + 0.3)
        picks.append(seq)
    assert picks[0] == picks[1]
    b = brain("random")
    b.on_episode(start(seed=12))
    other = []
    for i in range(20):
        other += b.control(i * 0.3)
        b.executed(other[-1], 0.0, i * 0.3 + 0.3)
    assert other != picks[0]


def test_a_skill_choosing_a_primitive_the_body_lacks_is_an_error():
    class Bad:
        name = "bad"

        def decide(self, view, me, profile, rng):
            return "kick"

    b = RobotBrain("twin", WHEELED, Bad(), RobotNodeParams(autostart=True))
    with pytest.raises(SkillError, match="kick"):
        b.control(0.0)


def test_status_reports_state_counts_and_ages():
    b = brain()
    b.on_episode(start(episode=3))
    b.on_detections(frame(1.0))
    b.control(1.0)
    b.executed("forward", 1.0, 1.3)
    st = b.status(1.5, "sim-ir")
    assert isinstance(st, RobotStatus)
    assert (st.state, st.episode, st.executed, st.last_primitive, st.adapter) == ("playing", 3, 1, "forward", "sim-ir")
    assert st.pose_age == pytest.approx(0.5) and st.ball_age == pytest.approx(0.5)
    assert RobotStatus.decode(st.encode()) == st


# ---------------------------------------------------------------- config


def launcher_configs() -> dict[str, dict]:
    """The robot configs the launcher writes for the default team file."""
    from protege.console.team import load_team

    team = load_team(TEAMS / "soccer.toml")
    return {s.name: s.config for s in team.node_specs() if s.module == "protege.agents.robot_node"}


def test_config_accepts_what_the_launcher_writes():
    configs = launcher_configs()
    assert configs, "the default team has demonstrators"
    for name, data in configs.items():
        cfg = RobotConfig.from_dict(json.loads(json.dumps(data)))
        assert cfg.robot == name and cfg.node_name == name and cfg.team == data["team"]
        assert cfg.clock.mode == "lockstep"
    tank = RobotConfig.from_dict(configs["tank"])
    assert (tank.body, tank.adapter, tank.skill) == ("tank", "sim-ir", "expert")


def test_config_minimal_and_shorthands():
    cfg = RobotConfig.from_dict({"team": "demo", "robot": "r1", "body": "tank", "clock": "real",
                                 "skill": "clumsy", "skill_params": {"wrong_move_probability": 0.1},
                                 "node_params": {"autostart": True, "vision": "poses"}})
    assert cfg.clock.mode == "real" and cfg.node_params.autostart and cfg.node_params.vision == "poses"
    assert cfg.adapter == "sim-ir" and cfg.node_name == "r1"


@pytest.mark.parametrize("patch, message", [
    ({"body": "hovercraft"}, r"body: unknown body 'hovercraft' \(allowed: humanoid, tank, wheeled\)"),
    ({"adapter": "sim-irr"}, r"adapter: 'sim-irr' is not a known adapter \(allowed: .*sim-ir"),
    ({"skill": "pro"}, r"skill: 'pro' is not a known skill \(allowed: clumsy, expert.*module:Class"),
    ({"clock": {"mode": "warp"}}, r"clock.mode: 'warp' is not a clock mode \(allowed: lockstep, sim, real\)"),
    ({"colour": "red"}, r"colour: unknown field \(allowed: .*skill_params"),
    ({"skill_params": {"approach_gap": "far"}}, r"skill_params.approach_gap: expected a number"),
    ({"skill_params": {"loops": 3}}, r"skill_params.loops: unknown field"),
    ({"node_params": {"vision": "truth"}}, r"node_params.vision: 'truth' is not a vision source"),
    ({"node_params": {"idle_retry": 0}}, r"node_params.idle_retry: must be > 0"),
    ({"robot": "Tank 1"}, r"robot: robot name 'Tank 1' cannot be used"),
    ({"adapter_options": [1]}, r"adapter_options: expected a table"),
    ({"seed": 1.5}, r"seed: expected an integer"),
])
def test_config_errors_name_the_field_and_the_allowed_values(patch, message):
    data = {"team": "demo", "robot": "r1", "body": "wheeled", **patch}
    with pytest.raises(ConfigError, match=message):
        RobotConfig.from_dict(data)


def test_config_requires_team_robot_and_body():
    with pytest.raises(ConfigError, match="body: missing"):
        RobotConfig.from_dict({"team": "demo", "robot": "r1"})


def test_main_exits_2_on_a_bad_config_file(tmp_path, capsys):
    bad = tmp_path / "robot.json"
    bad.write_text(json.dumps({"team": "demo", "robot": "r1", "body": "wheeled", "skill": "nope"}))
    assert _cli(["--config", str(bad)]) == 2
    assert "skill: 'nope' is not a known skill" in capsys.readouterr().err
    (tmp_path / "junk.json").write_text("{not json")
    assert _cli(["--config", str(tmp_path / "junk.json")]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert _cli(["--config", str(tmp_path / "missing.json")]) == 2
    assert main({"team": "demo", "robot": "r1"}) == 2  # a mapping is validated the same way
    assert "body: missing" in capsys.readouterr().err

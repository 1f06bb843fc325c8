"""The sim's episode schedule and referee (sim/referee.py) and the in-process episode runner built on it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protege.agents.demonstrators.skills import make_skill
from protege.sim.runner import (EpisodeRunner, RunnerParams, _PerRobotLink, mixed_link,
                                              run_episodes)
from protege.agents.robot_node import RobotBrain, RobotNodeParams
from protege.hardware.profiles import profile
from protege.runtime.geometry import Pose2D
from protege.sim.config import SimConfig
from protege.sim.harness import DirectLink, IRLossLink
from protege.sim.referee import Referee
from protege.sim.world import Placement, WorldEvent

SMALL_CAMERA = {"width": 640, "height": 360}


def _two(**extra) -> SimConfig:
    return SimConfig.from_dict({"robots": {"me": {"body": "wheeled", "hat": 1, "adapter": "sim-can"},
                                           "tank": {"body": "tank", "hat": 2, "adapter": "sim-can"}}, **extra})


# ------------------------------------------------------------------ referee


def test_the_referee_schedules_episodes_reports_outcomes_pauses_and_ends():
    cfg = _two(episodes={"count": 2, "seed": 5, "time_limit": 3.0},
               sim={"episode_robots": ["me", "tank"], "reset_pause": 0.5})
    placed = []

    def place(seed, scenario):
        placed.append((seed, dict(scenario.benched)))
        return Placement(seed, {"me": Pose2D(0, 0, 0), "tank": Pose2D(1, 0, 0)}, (0.2, 0.1))

    ref = Referee(cfg, place, stamp=lambda t: t + 100.0)
    first = ref.start(0.0)
    assert [e.event for e in first] == ["reset", "start"] and ref.running
    assert first[1].robot == "me" and first[1].seed == 5 and first[1].t == 100.0
    assert first[1].detail == {"time_limit": 3.0} and first[0].detail == {}  # the referee's word, no place
    assert ref.placement is not None and ref.placement.ball == (0.2, 0.1)  # the placement stays the evaluator's
    assert "tank" in placed[0][1]  # the robot the episode is not about sits out
    assert ref.step(1.0, []) == []
    goal = ref.step(2.0, [WorldEvent("goal", 2.0, 2.0, {"ball": [1.6, 0.0]})])
    assert [e.event for e in goal] == ["goal"] and goal[0].detail == {"episode_t": 2.0} and not ref.running
    assert ref.end_ball == (1.6, 0.0)  # where the ball ended: the evaluator's too, never on the event
    assert ref.step(2.2, []) == []  # the reset pause
    second = ref.step(2.5, [])
    assert [e.event for e in second] == ["reset", "start"] and second[1].robot == "tank" and second[1].seed == 5
    assert "me" in placed[1][1]
    end = ref.step(5.5, [WorldEvent("timeout", 5.5, 3.0)]) + ref.step(6.0, [])
    assert [e.event for e in end] == ["timeout", "end"] and ref.done
    assert [(o.episode, o.robot, o.kind) for o in ref.outcomes] == [(0, "me", "goal"), (1, "tank", "timeout")]


# ------------------------------------------------------------------ runner


def _demonstrator(robot: str, body: str, skill: str, seed: int = 0) -> RobotBrain:
    return RobotBrain(robot, profile(body), make_skill(skill), RobotNodeParams(), seed=seed)


def test_the_runner_plays_the_schedule_and_reports_each_episode_fast_mode():
    cfg = _two(episodes={"count": 3, "seed": 7, "time_limit": 4.0}, sim={"episode_robots": ["me", "tank"]})
    agents = {"me": _demonstrator("me", "wheeled", "expert"), "tank": _demonstrator("tank", "tank", "random")}
    seen = []
    result = run_episodes(cfg, agents, RunnerParams(vision=False, seed=1), on_episode=seen.append)
    assert result.stopped == "" and [e.episode for e in result.episodes] == [0, 1, 2] and seen == result.episodes
    assert [e.robot for e in result.episodes] == ["me", "tank", "me"]
    assert [e.seed for e in result.episodes] == [7, 7, 8]  # a rotation replays one start for every robot
    dt = cfg.clock.dt
    for ep in result.episodes:
        assert ep.outcome in ("goal", "own_goal", "timeout") and 0 < ep.episode_t <= 4.0 + 1e-6
        other = "tank" if ep.robot == "me" else "me"
        assert ep.commands[ep.robot] and not ep.commands[other]  # the parked robot never moves
        prof = profile(cfg.robots[ep.robot].body)
        for c in ep.commands[ep.robot]:
            assert c.duration == pytest.approx(prof.primitive(c.primitive).duration)
        traj = ep.trajectory[ep.robot]
        assert set(ep.trajectory) == {ep.robot}
        assert traj.shape[1] == 4 and ep.ball.shape == (traj.shape[0], 3)
        assert np.allclose(np.diff(traj[:, 0]), 3 * dt)  # every third frame (trajectory_every)
        start = ep.start.robots[ep.robot]
        assert (traj[0, 1], traj[0, 2]) == pytest.approx((start.x, start.y), abs=1e-6)
        assert ep.seen[ep.robot].shape[0] >= traj.shape[0]  # the stand-in 'vision' saw it on every frame
    timeouts = [e for e in result.episodes if e.outcome == "timeout"]
    assert all(e.episode_t == pytest.approx(4.0, abs=dt) for e in timeouts)


def test_with_vision_the_brains_see_what_the_camera_saw():
    cfg = SimConfig.from_dict({"robots": {"me": {"body": "wheeled", "hat": 1, "adapter": "sim-can"}},
                               "cameras": {"main": SMALL_CAMERA},
                               "episodes": {"count": 1, "seed": 3, "time_limit": 2.0}})
    runner = EpisodeRunner(cfg, {"me": _demonstrator("me", "wheeled", "random")}, RunnerParams(trajectory_every=1))
    result = runner.run()
    (ep,) = result.episodes
    assert runner.pipeline is not None and runner.pipeline.detector is not None  # calibrated before episode 0
    assert result.frames == runner.seq and result.vision_seconds > 0
    seen, traj = ep.seen["me"], ep.trajectory["me"]
    assert seen.shape[0] >= 0.9 * traj.shape[0]  # the hat was found on (nearly) every frame
    truth_at = {round(t, 6): (x, y) for t, x, y, _ in traj}
    errors = [math.dist((x, y), truth_at[round(t, 6)]) for t, x, y, _ in seen if round(t, 6) in truth_at]
    assert len(errors) == seen.shape[0] and float(np.median(errors)) < 0.03
    assert len(ep.commands["me"]) >= 3


def test_vision_in_process_calibrates_on_a_non_default_field():
    field = {"length": 2.4, "width": 1.6}
    cfg = SimConfig.from_dict({"robots": {"me": {"body": "wheeled", "hat": 1, "adapter": "sim-can"}},
                               "cameras": {"main": SMALL_CAMERA}, "sim": {"field": field},
                               "episodes": {"count": 1, "seed": 4, "time_limit": 1.0}})
    assert cfg.sim.field.length == 2.4
    runner = EpisodeRunner(cfg, {"me": _demonstrator("me", "wheeled", "random")}, RunnerParams(trajectory_every=1))
    (ep,) = runner.run().episodes
    assert runner.pipeline.config.field == cfg.sim.field
    truth = {round(t, 6): (x, y) for t, x, y, _ in ep.trajectory["me"]}
    errors = [math.dist((x, y), truth[round(t, 6)]) for t, x, y, _ in ep.seen["me"]]
    assert len(errors) >= 0.9 * len(truth) and float(np.median(errors)) < 0.03  # poses in this field's frame


def test_a_callback_or_max_seconds_stops_the_run():
    cfg = _two(episodes={"count": 0, "time_limit": 1.0})  # count 0: episodes until stopped
    agents = {"me": _demonstrator("me", "wheeled", "random")}
    result = run_episodes(cfg, agents, RunnerParams(vision=False), on_episode=lambda ep: ep.episode < 2)
    assert len(result.episodes) == 3 and "callback" in result.stopped
    result = run_episodes(cfg, agents, RunnerParams(vision=False, max_seconds=2.5))
    assert [e.outcome for e in result.episodes] == ["timeout", "timeout", "stopped"] and "max_seconds" in result.stopped
    assert result.episodes[-1].episode_t == pytest.approx(0.5, abs=cfg.clock.dt)


def test_each_robot_gets_the_wire_its_adapter_says():
    assert isinstance(mixed_link(_two(), 0), DirectLink)
    ir_only = SimConfig.from_dict({"robots": {"me": {"body": "wheeled", "hat": 1}}})  # sim-ir by default
    assert isinstance(mixed_link(ir_only, 0), IRLossLink)
    mixed = SimConfig.from_dict({"robots": {"me": {"body": "wheeled", "hat": 1, "adapter": "sim-ir"},
                                            "tank": {"body": "tank", "hat": 2, "adapter": "sim-can"}},
                                 "sim": {"ir": {"loss": 1.0, "burst_enter": 0.0}}})
    link = mixed_link(mixed, 0)
    assert isinstance(link, _PerRobotLink) and link.ir_robots == {"me"}
    # everything on the IR wire is lost, the CAN robot's commands all arrive
    go = profile("wheeled").primitive("forward").command
    link.send("me", go, 0.0)
    link.send("tank", profile("tank").primitive("forward").command, 0.0)
    got = [robot for t in np.arange(0.0, 0.5, 0.01) for robot, _ in link.poll(float(t))]
    assert "tank" in got and "me" not in got


def test_agents_must_be_robots_of_the_config():
    with pytest.raises(ValueError, match="ghost"):
        EpisodeRunner(_two(), {"ghost": _demonstrator("ghost", "wheeled", "random")})


class _Watcher:
    """A brain that only records, at each control call, the capture time of the newest frame it was given."""

    def __init__(self) -> None:
        self.newest = math.nan
        self.seen: list[tuple[float, float]] = []  # (now, t_capture of the newest frame)
        self.given: list[float] = []  # t_capture of every frame given
        self.events: list[tuple[str, float, float]] = []  # (event, t, t_capture of the newest frame then)

    def on_detections(self, frame) -> None:
        self.newest = frame.t_capture
        self.given.append(frame.t_capture)

    def on_pose(self, pose) -> None: ...

    def on_episode(self, event) -> None:
        self.events.append((event.event, event.t, self.newest))

    def control(self, now: float) -> list[str]:
        self.seen.append((now, self.newest))
        return []

    def executed(self, name: str, t_sent: float, t_end: float) -> None: ...

    def take_outputs(self) -> list:
        return []

    def clock_reset(self) -> None: ...

    def finish(self) -> None: ...


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_the_agents_see_each_frame_frame_delay_frames_after_its_capture(delay):
    cfg = SimConfig.from_dict({"robots": {"me": {"body": "wheeled", "hat": 1, "adapter": "sim-can"}},
                               "episodes": {"count": 1, "seed": 2, "time_limit": 1.0}})
    watcher = _Watcher()
    (ep,) = run_episodes(cfg, {"me": watcher}, RunnerParams(vision=False, frame_delay=delay)).episodes
    dt = cfg.clock.dt
    lags = [round((now - t) / dt) for now, t in watcher.seen if not math.isnan(t)]
    assert len(lags) >= 25 and set(lags) == {delay}  # as a launched team's robot sees a frame a tick late (delay 1)
    assert sum(math.isnan(t) for _, t in watcher.seen) == delay  # nothing to see before the first frame arrives
    # the episode's recorded vision is what the agent was given (what a replay of its stream must see) ...
    start = next(t for event, t, _ in watcher.events if event == "start")
    assert ep.seen["me"][:, 0].tolist() == [t for t in watcher.given if t >= start - 1e-9]
    # ... and a frame late, the frame captured in the episode's last step still arrives before its end
    (_, t_end, newest), = [e for e in watcher.events if e[0] == "timeout"]
    assert round((t_end - newest) / dt) == (1 if delay <= 1 else delay)
    with pytest.raises(ValueError, match="frame_delay"):
        RunnerParams(frame_delay=-1)

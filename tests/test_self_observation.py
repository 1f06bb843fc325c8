"""Self-observation: cutting the imitator's own vision stream into executions, filters, in-process training."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protege.agents.recognition.features import MIN_TRANSLATION
from protege.agents.imitator.learn_self import observe_in_process
from protege.agents.recognition.self_observation import SelfObservationParams, SelfObserver, near_wall
from protege.agents.recognition.training import format_report, train

from conftest import TEAMS

DT = 1.0 / 30.0
PRIMS = {"forward": 0.3, "turn_left": 0.3}


def test_an_execution_is_cut_from_lead_frames_before_the_command_to_its_end():
    obs = SelfObserver(PRIMS, SelfObservationParams(lead_frames=1), frame_period=DT)
    for i in range(25):
        t = i * DT
        x = 0.15 * max(0.0, min(t, 4 * DT + 0.3) - 4 * DT)
        obs.add_pose(t, x, 0.0, 0.0)
        if i == 4:
            obs.commanded("forward", t)
    outcomes = obs.collect()
    assert outcomes and outcomes[0][1] == "kept"
    run = obs.result.kept["forward"][0]
    assert run[0, 0] == pytest.approx(3 * DT) and run[-1, 0] == pytest.approx(4 * DT + 0.3, abs=1e-9)
    assert run.shape == (11, 4)  # lead frame + command frame + 9 frames of motion
    assert run[-1, 1] == pytest.approx(0.045, abs=1e-6)
    obs = SelfObserver(PRIMS, SelfObservationParams(), frame_period=DT)  # default: from the command's own frame
    for i in range(25):
        obs.add_pose(i * DT, 0.15 * max(0.0, min(i * DT, 4 * DT + 0.3) - 4 * DT), 0.0, 0.0)
        if i == 4:
            obs.commanded("forward", i * DT)
    obs.collect()
    assert obs.result.kept["forward"][0].shape == (10, 4) and obs.result.kept["forward"][0][0, 0] == pytest.approx(4 * DT)


def test_no_move_missing_frames_walls_and_contact_are_dropped_and_counted():
    p = SelfObservationParams(wall_margin=0.15)
    obs = SelfObserver(PRIMS, p, frame_period=DT, robot_radius=0.075)
    # 1: lost command -- nothing moves
    for i in range(15):
        obs.add_pose(i * DT, 0.0, 0.0, 0.0)
    obs.commanded("forward", 2 * DT)
    obs.collect(final=True)
    # 2: vision missed two frames inside the execution
    obs.reset_stream()
    t0 = 10.0
    for i in range(15):
        if i not in (6, 7):
            obs.add_pose(t0 + i * DT, 0.01 * i, 0.0, 0.0)
    obs.commanded("forward", t0 + 2 * DT)
    obs.collect(final=True)
    # 3: starts 5 cm from the +y wall
    obs.reset_stream()
    t0 = 20.0
    for i in range(15):
        obs.add_pose(t0 + i * DT, 0.01 * i, 0.70, 0.0)
    obs.commanded("forward", t0 + 2 * DT)
    obs.collect(final=True)
    # 4: drives into the ball
    obs.reset_stream()
    t0 = 30.0
    for i in range(15):
        obs.add_pose(t0 + i * DT, 0.01 * i, 0.0, 0.0)
        obs.add_obstacle(t0 + i * DT, 0.16, 0.0, 0.0215)
    obs.commanded("forward", t0 + 2 * DT)
    obs.collect(final=True)
    d = obs.result.dropped["forward"]
    assert (d["no_move"], d["incomplete"], d["near_wall"], d["contact"]) == (1, 1, 1, 1)
    assert obs.result.kept["forward"] == []
    assert len(obs.result.lost["forward"]) == 1  # kept aside: vision's view of standing still
    assert len(obs.result.training_data()["forward"]) == 1


def test_near_wall_uses_both_side_walls_and_end_lines():
    assert near_wall(1.25, 0.0, 0.15) and near_wall(0.0, -0.65, 0.15)
    assert not near_wall(1.15, 0.55, 0.15)


def test_primitives_are_chosen_balanced():
    obs = SelfObserver({"a": 0.3, "b": 0.3, "c": 0.3}, SelfObservationParams(), frame_period=DT)
    rng = np.random.default_rng(0)
    counts = {"a": 0, "b": 0, "c": 0}
    for k in range(30):
        name = obs.next_primitive(rng)
        obs.commanded(name, float(k))
        counts[name] += 1
    assert counts == {"a": 10, "b": 10, "c": 10}


def test_bad_params_are_refused_with_the_field_named():
    with pytest.raises(ValueError, match="executions"):
        SelfObservationParams(executions=1)
    with pytest.raises(ValueError, match="wall_margin"):
        SelfObservationParams(wall_margin=-0.1)
    with pytest.raises(ValueError, match="not one of the primitives"):
        SelfObserver(PRIMS).commanded("jump", 0.0)


def test_in_process_self_observation_from_rendered_frames_trains_an_accurate_recognizer():
    params = SelfObservationParams(executions=12, seed=3)
    lines: list[str] = []
    obs = observe_in_process(params, progress=lines.append)
    assert all(len(v) == 12 for v in obs.kept.values())
    assert lines  # progress was reported
    rec = train(obs, params=params)
    assert rec.report.accuracy >= 0.9, format_report(rec, obs)  # measured 12/12 (seeds 0..3)
    fwd, left = rec.summaries["forward"].mean_change, rec.summaries["turn_left"].mean_change
    assert 0.03 < fwd[0] < 0.05 and abs(fwd[1]) < 0.005  # wheeled forward: 0.15 m/s x 0.3 s, less slip
    assert 0.25 < left[2] < 0.45 and math.hypot(left[0], left[1]) < 0.01
    text = format_report(rec, obs)
    assert "held-out accuracy" in text and "turn_right" in text


def test_lost_ir_commands_are_dropped_and_counted():
    params = SelfObservationParams(executions=4, seed=5, attempts_factor=6.0)
    obs = observe_in_process(params, ir={"loss": 0.8, "repeats": 1, "burst_enter": 0.0, "keepalive_period": 5.0},
                             camera={"width": 960, "height": 540})
    lost = obs.counts()["dropped"]["no_move"]
    assert lost >= 3, obs.summary()
    for runs in obs.kept.values():
        for run in runs:  # every kept execution moved
            assert math.hypot(run[-1, 1] - run[0, 1], run[-1, 2] - run[0, 2]) >= MIN_TRANSLATION or \
                abs(run[-1, 3] - run[0, 3]) >= 0.08
    rec = train(obs, params=params)
    assert sum(s.n_dropped for s in rec.summaries.values()) == lost  # fit_poses drops exactly those again


def _cli_args(tmp_path, **kw):
    import argparse

    base = dict(out=str(tmp_path / "model.npz"), executions=3, seed=0, in_process=False, team="soccer",
                robot="imitator", router=None, zenoh_config=None)
    return argparse.Namespace(**{**base, **kw})


def test_learn_self_in_process_saves_a_model_and_prints_the_report(tmp_path, capsys):
    from protege.agents.recognition.recognizer import PrimitiveRecognizer
    from protege.console.learn_self import learn_self_command

    assert learn_self_command(_cli_args(tmp_path, executions=4, in_process=True)) == 0
    out = capsys.readouterr().out
    assert "held-out accuracy" in out and "model saved" in out
    rec = PrimitiveRecognizer.load(tmp_path / "model.npz")
    assert set(rec.primitives) == {"forward", "backward", "turn_left", "turn_right"}


def test_the_learn_self_team_makes_the_imitator_its_main_node():
    from protege.console.team import load_team

    team = load_team(TEAMS / "learn-self.toml")
    specs = {s.name: s for s in team.node_specs()}
    assert set(specs) == {"sim", "vision-main", "imitator"}
    assert specs["imitator"].main and not specs["sim"].main
    assert specs["imitator"].config["imitator"]["mode"] == "self-observe"


@pytest.mark.integration
def test_learn_self_trains_and_saves_from_a_launched_team(tmp_path, capsys, monkeypatch):
    from protege.agents.recognition.recognizer import PrimitiveRecognizer
    from protege.console.learn_self import learn_self_command
    from protege.console.team import load_team
    from protege.vision_server.node import config_from_dict

    team = load_team(_learn_self_team())
    vision = next(s for s in team.node_specs() if s.module == "protege.vision_server.node")
    config_from_dict(vision.config)  # the launcher writes what the vision node reads
    monkeypatch.chdir(tmp_path)  # the launcher writes runs/ here
    assert learn_self_command(_cli_args(tmp_path, executions=3)) == 0
    out = capsys.readouterr().out
    assert "held-out accuracy" in out and "model saved" in out
    assert PrimitiveRecognizer.load(tmp_path / "model.npz").report.confusion.sum() >= 4


def _learn_self_team():
    return TEAMS / "learn-self.toml"

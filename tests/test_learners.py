"""A baseline's learner replays the recorded demonstration streams: with the imitator's own settings it learns
exactly what the imitator learned online; pooled trusts everyone alike and compares nothing."""

from __future__ import annotations

import dataclasses

import pytest

from protege.agents.imitator.learning import effects_from
from protege.experiment.combine import load_learning
from protege.experiment.learners import pooled_params, replay_learning
from protege.experiment.params import ExperimentParams
from protege.experiment.parts import PartJob, run_part
from protege.experiment.checkpoints import Demonstrations
from protege.experiment.plan import plan_team
from protege.console.team import load_team

from conftest import TEAMS


@pytest.fixture(scope="module")
def demonstrations(self_model):
    """The small team's demonstrations, in-process on truth (the tank and the saboteur, two episodes each)."""
    team = load_team(TEAMS / "small.toml", ["episodes.time_limit=20"])
    params = ExperimentParams(seeds=(4,), demo_episodes=2, in_process=True, truth=True)
    plan = plan_team(team, params)
    out = run_part(PartJob(team=team.raw, source="", params=params, seed=4, part="demonstrations",
                           model=self_model.read_bytes()), out=None)
    from protege.agents.recognition.recognizer import PrimitiveRecognizer

    rec = PrimitiveRecognizer.load(self_model)
    return plan, rec, Demonstrations.from_dict(out.payload, out.state)


def test_a_replay_with_the_imitator_s_settings_learns_what_it_learned_online(demonstrations):
    plan, rec, demo = demonstrations
    live = load_learning(plan, rec, demo.state)
    ip = plan.imitator_params
    again = replay_learning(demo.watched, effects_from(rec), plan.demonstrators, ip.learning, ip.acting, plan.field,
                            frame_period=plan.team.clock.dt)
    assert again.learner.lp == pytest.approx(live.learner.lp)
    assert again.learner.summary()["counts"] == live.learner.summary()["counts"]
    assert len(again.memory) == len(live.memory) > 0
    assert [b.name for b in again.learner.main_repertoire()] == [b.name for b in live.learner.main_repertoire()]


def test_pooled_trusts_every_demonstrator_alike_and_compares_nothing(demonstrations):
    plan, rec, demo = demonstrations
    ip = plan.imitator_params
    pooled = replay_learning(demo.watched, effects_from(rec), plan.demonstrators, pooled_params(ip.learning),
                             ip.acting, plan.field, frame_period=plan.team.clock.dt)
    assert set(pooled.learner.lp.values()) == {1.0}  # the saboteur as trusted as the tank
    assert pooled.learner.counts["comparisons"] == 0
    assert dataclasses.replace(ip.learning, lp_fixed=1.0, compare=False) == pooled_params(ip.learning)
    live = load_learning(plan, rec, demo.state)
    assert live.learner.lp["saboteur"] < live.learner.lp["tank"]  # the imitator's own learning told them apart

"""The imitator brain learns from a demonstrator in the in-process runner, then plays with what it learned.

Truth poses stand in for vision (the runner's fast mode): what is tested here is the chain recognised
pieces -> learner -> experiences -> policy -> primitives executed, not the camera.
"""

from __future__ import annotations

import numpy as np
import pytest

from protege.agents.demonstrators.skills import make_skill
from protege.sim.runner import RunnerParams, run_episodes
from protege.agents.imitator.brain import ImitatorBrain, ImitatorParams
from protege.agents.robot_node import RobotBrain
from protege.hardware.profiles import profile
from protege.runtime.messages import LearningPreference, Prediction, Recognized
from protege.sim.config import SimConfig

WHEELED = profile("wheeled")


def _config(rotation: list[str], count: int, seed: int) -> SimConfig:
    return SimConfig.from_dict({
        "robots": {"imitator": {"body": "wheeled", "hat": 0, "adapter": "sim-can"},
                   "twin": {"body": "wheeled", "hat": 1, "adapter": "sim-can", "skill": "expert"}},
        "episodes": {"count": count, "time_limit": 40.0, "seed": seed},
        "sim": {"episode_robots": rotation}})


@pytest.fixture(scope="module")
def learned(recognizer):
    """An imitator that watched an expert twin for three episodes, then played one of its own."""
    imitator = ImitatorBrain("imitator", WHEELED, ImitatorParams(), demonstrators=["twin"], recognizer=recognizer)
    twin = RobotBrain("twin", WHEELED, make_skill("expert"), seed=1)
    result = run_episodes(_config(["twin", "twin", "twin", "imitator"], 4, 21), {"twin": twin, "imitator": imitator},
                          RunnerParams(vision=False))
    return imitator, result


def test_it_learns_from_what_it_watched(learned):
    imitator, result = learned
    watched = [e for e in result.episodes if e.robot == "twin"]
    outputs = [m for e in watched for m in e.outputs["imitator"]]
    assert sum(isinstance(m, Recognized) for m in outputs) > 50
    assert any(isinstance(m, Prediction) and m.demonstrator == "twin" for m in outputs)
    lps = [m for m in outputs if isinstance(m, LearningPreference)]
    assert lps and set(lps[-1].lp) == {"twin"}
    part = imitator.learning
    assert part is not None and part.items > 20
    assert len(part.memory) > 100  # every piece it watched, and its mirror image
    assert not part.episode_items and not part.episode_pieces  # each episode closed into experiences


def test_it_plays_its_own_episode_only_with_primitives_it_has(learned):
    imitator, result = learned
    mine = [e for e in result.episodes if e.robot == "imitator"]
    assert len(mine) == 1
    commands = mine[0].commands["imitator"]
    assert len(commands) > 20 and {c.primitive for c in commands} <= set(WHEELED.primitives)
    assert not any(e.commands["imitator"] for e in result.episodes if e.robot == "twin")  # it only watched then
    path = mine[0].trajectory["imitator"]
    assert np.hypot(*(path[-1, 1:3] - path[0, 1:3])) > 0.1  # its body moved
    assert imitator.acting is not None and imitator.acting.decisions > 0 and not imitator.playing


def test_primitives_only_plays_the_same_episode_without_the_memory(recognizer, learned):
    imitator, _ = learned
    ablation = ImitatorBrain("imitator", WHEELED, ImitatorParams(repertoire="primitives_only", learn=False),
                             demonstrators=["twin"], recognizer=recognizer, learning=imitator.learning)
    before = len(imitator.learning.memory)
    result = run_episodes(_config(["imitator"], 1, 24), {"imitator": ablation}, RunnerParams(vision=False))
    assert result.episodes[0].commands["imitator"]
    assert ablation.acting.policy is not None and not ablation.acting.policy.learned
    assert len(imitator.learning.memory) == before  # learn=False: playing adds nothing


def test_practice_changes_the_main_model_and_a_frozen_imitator_changes_nothing(learned, recognizer, tmp_path):
    """Its own play, learning on, is predicted, checked and credited like a demonstrator's: the main model's
    links and usefulness move, its items and pieces join the memory as "self", and the next policy is built from
    them. With learning off the same episode leaves everything as it was."""
    from protege.agents.imitator.learning import effects_from
    from protege.agents.imitator.store import learning_part, save_learning

    imitator, _ = learned
    path = tmp_path / "state.npz"
    save_learning(path, imitator.learning, robot="imitator", body="wheeled", t=0.0)

    def copy():
        part, _ = learning_part(path, effects_from(recognizer), ["twin"], imitator.params.learning,
                                imitator.params.acting)
        return part

    for learn in (True, False):
        part = copy()
        before_self = sum(e.demonstrator == "self" for e in part.memory.stream)
        main_before = {n: (s.uses, s.usefulness) for n, s in part.learner.models()["main"].stats.items()}
        pieces_before = sum(e.demonstrator == "self" for e in part.memory.experiences)
        practised_before = part.learner.counts.get("practised", 0)
        brain = ImitatorBrain("imitator", WHEELED, ImitatorParams(learn=learn), demonstrators=["twin"],
                              recognizer=recognizer, learning=part)
        result = run_episodes(_config(["imitator"], 1, 33), {"imitator": brain}, RunnerParams(vision=False))
        played = result.episodes[0].commands["imitator"]
        assert len(played) > 10
        own = [e for e in part.memory.stream if e.demonstrator == "self"]
        main_after = {n: (s.uses, s.usefulness) for n, s in part.learner.models()["main"].stats.items()}
        if learn:
            assert len(own) > before_self and part.learner.counts["practised"] > practised_before
            assert sum(e.demonstrator == "self" for e in part.memory.experiences) > pieces_before
            assert main_after != main_before  # usefulness and uses of what it played moved
            policy = part.policy("learned", imitator.params.acting, radius=WHEELED.radius)
            assert "self" in policy.radii and policy.predictions is not None
            assert any(k[0] == own[-1].previous for k in policy.predictions.tables["self"])
        else:
            assert len(own) == before_self and main_after == main_before
            assert part.learner.counts.get("practised", 0) == practised_before

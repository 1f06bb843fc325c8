"""The imitator's learned state file (agents/imitator/store.py): what is saved comes back exactly, so a
resumed imitator predicts and chooses as the one that saved it would; a corrupt or foreign file is refused
with its name, by the store and by the node's start-up (exit 2), never replaced by a fresh start."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from protege.agents.learning.situation import Situation

from protege.agents.imitator.brain import ImitatorBrain, ImitatorParams
from protege.agents.imitator.node import ImitatorConfig, main, resume_learning
from protege.agents.imitator.learning import effects_from
from protege.agents.imitator.store import FORMAT, learning_part, load_learning, save_learning
from protege.agents.recognition import synthetic as syn
from protege.hardware.profiles import profile
from protege.runtime.messages import BallDetection, DetectionFrame, EpisodeEvent, LearningPreference, Prediction, \
    RobotDetection
from protege.runtime.modelfile import ModelFileError, load as load_modelfile

WHEELED = profile("wheeled")
DEMOS = ("ace", "dud")


class Demonstrations:
    """Seeded synthetic episodes: `ace` repeats a pattern (behaviours form), `dud` does random primitives."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.t = 1.0
        self.frame = 0
        self.episode = 0

    def run(self, brain: ImitatorBrain, episodes: int) -> list:
        out = []
        for _ in range(episodes):
            d = DEMOS[self.episode % 2]
            labels = (["forward", "forward", "turn_left"] * 5 if d == "ace"
                      else syn.random_pieces(WHEELED, 12, self.rng, gap_prob=0.0, idle_prob=0.0))
            stream = syn.demo_stream(WHEELED, labels, self.rng, start=(-0.8, 0.0, 0.0), t0=self.t)
            brain.on_episode(EpisodeEvent(self.episode, "start", self.t - 0.01, robot=d))
            for t, x, y, th in stream.poses:
                ball = (0.2 + 0.02 * (t - self.t), 0.1)  # rolls slowly: every instant has its own situation
                brain.on_detections(DetectionFrame(self.frame, t, t, "main", [RobotDetection(d, 1, x, y, th, 1.0, 0, 0)],
                                                   [BallDetection(ball[0], ball[1], 0.9)]))
                self.frame += 1
            self.t = float(stream.poses[-1, 0]) + 0.05
            brain.on_episode(EpisodeEvent(self.episode, "timeout", self.t, robot=d))
            self.t += 0.5
            self.episode += 1
            out += [m.to_dict() for m in brain.take_outputs() if isinstance(m, (Prediction, LearningPreference))]
        return out


def _brain(recognizer, learning=None) -> ImitatorBrain:
    return ImitatorBrain("imitator", WHEELED, ImitatorParams(), demonstrators=DEMOS, recognizer=recognizer,
                         learning=learning)


def _learned(recognizer) -> tuple[ImitatorBrain, Demonstrations]:
    brain = _brain(recognizer)
    demos = Demonstrations(seed=1)
    demos.run(brain, 8)
    return brain, demos


def _choices(brain: ImitatorBrain, seed: int = 5) -> list[tuple[str, float, float]]:
    policy = brain.learning.policy(brain.params.repertoire, brain.params.acting, seed)
    out = []
    for x, y, th, ball in [(-0.8, 0.0, 0.0, (0.2, 0.1)), (0.3, -0.4, 1.2, (0.1, 0.2)), (1.0, 0.5, -2.0, (0.9, 0.0)),
                           (-1.2, 0.6, 0.4, (-0.5, 0.3))]:
        c = policy.choose(Situation(x, y, th, ball))
        out.append((c.option.name, round(float(c.gain), 12), round(float(c.value), 12)))
    return out


def test_a_saved_state_resumes_with_the_same_predictions_and_policy_choices(tmp_path, recognizer):
    brain, demos = _learned(recognizer)
    learner = brain.learning.learner
    summary = learner.summary()
    assert summary["counts"]["created"] >= 1 and len(brain.learning.memory) > 50  # something worth saving
    path = tmp_path / "state" / "imitator-state.npz"
    save_learning(path, brain.learning, robot="imitator", body="wheeled", t=brain.now)
    assert path.is_file() and not path.with_name(path.name + ".tmp").exists()  # written, then renamed
    header, _ = load_modelfile(path, FORMAT, 1)
    assert header["robot"] == "imitator" and header["body"] == "wheeled"

    part, info = learning_part(path, effects_from(recognizer), DEMOS, brain.params.learning, brain.params.acting,
                               body="wheeled")
    assert info.experiences == len(brain.learning.memory) and info.lp == learner.lp
    resumed = _brain(recognizer, learning=part)
    assert resumed.learning.learner.summary() == summary
    for d in DEMOS:
        assert resumed.learning.learner.prediction(d) == learner.prediction(d)
    a, b = brain.learning.memory.experiences, resumed.learning.memory.experiences
    assert [(e.demonstrator, e.primitives, e.ret, e.duration, e.ball_shift) for e in a] == \
           [(e.demonstrator, e.primitives, e.ret, e.duration, e.ball_shift) for e in b]
    assert all(np.array_equal(x.features, y.features) for x, y in zip(a, b))
    assert _choices(resumed) == _choices(brain)

    # and both go on alike: the same demonstrations give the same predictions and LPs, and the same state
    rng_state = demos.rng.bit_generator.state
    t, frame, episode = demos.t, demos.frame, demos.episode
    more_a = demos.run(brain, 4)
    demos.rng.bit_generator.state = rng_state
    demos.t, demos.frame, demos.episode = t, frame, episode
    more_b = demos.run(resumed, 4)
    assert sum(m["kind"] == "prediction" for m in more_a) > 20 and more_a == more_b
    assert resumed.learning.learner.summary() == brain.learning.learner.summary()
    assert _choices(resumed, 9) == _choices(brain, 9)


def test_the_check_can_fail_a_fresh_brain_predicts_and_chooses_otherwise(recognizer):
    brain, demos = _learned(recognizer)
    fresh = _brain(recognizer)
    assert fresh.learning.learner.summary() != brain.learning.learner.summary()
    assert _choices(fresh) != _choices(brain)
    rng_state = demos.rng.bit_generator.state
    t, frame, episode = demos.t, demos.frame, demos.episode
    learned = demos.run(brain, 2)
    demos.rng.bit_generator.state = rng_state
    demos.t, demos.frame, demos.episode = t, frame, episode
    assert demos.run(fresh, 2) != learned


def test_corrupt_foreign_and_mismatched_files_are_refused_naming_the_file(tmp_path, recognizer):
    brain, _ = _learned(recognizer)
    effects = effects_from(recognizer)
    p = brain.params
    good = tmp_path / "good.npz"
    save_learning(good, brain.learning, robot="imitator", body="wheeled", t=1.0)

    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    foreign = tmp_path / "recognizer.npz"
    recognizer.save(foreign)  # a real model file, of the other format
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a state file at all")
    for bad, why in [(truncated, "corrupt|unreadable"), (foreign, FORMAT), (garbage, "corrupt|unreadable"),
                     (tmp_path / "absent.npz", "no such file")]:
        with pytest.raises(ModelFileError, match=why) as info:
            load_learning(bad, effects, p.learning, p.acting, body="wheeled")
        assert str(bad) in str(info.value)
    with pytest.raises(ModelFileError, match="tank") as info:  # learned by another body
        load_learning(good, effects, p.learning, p.acting, body="tank")
    assert str(good) in str(info.value)
    fewer = {k: v for k, v in effects.items() if k != "backward"}  # another self-model
    with pytest.raises(ModelFileError, match="primitives"):
        load_learning(good, fewer, p.learning, p.acting, body="wheeled")
    load_learning(good, effects, p.learning, p.acting, body="wheeled")  # the good one still loads


def _node_config(tmp_path, recognizer, state_path) -> ImitatorConfig:
    model = tmp_path / "self-model.npz"
    recognizer.save(model)
    return ImitatorConfig.from_dict({
        "team": "storetest", "robot": "imitator", "body": "wheeled", "adapter": "sim-can",
        "clock": {"mode": "lockstep"}, "robots": {"imitator": {"hat": 0}, "ace": {"hat": 1}, "dud": {"hat": 2}},
        "imitator": {"model_path": str(model), "state_path": str(state_path)}})


def test_the_node_refuses_to_start_on_a_corrupt_state_file(tmp_path, recognizer, capsys):
    bad = tmp_path / "imitator-state.npz"
    bad.write_bytes(b"\x00" * 64)
    cfg = _node_config(tmp_path, recognizer, bad)
    with pytest.raises(ModelFileError) as info:
        resume_learning(cfg, recognizer)
    assert str(bad) in str(info.value) and "start over" in str(info.value)
    assert main(cfg) == 2  # before any zenoh session: the error is the whole story
    assert bad.read_bytes() == b"\x00" * 64  # and the file is left as it was


def test_the_node_resumes_a_good_state_file_and_starts_fresh_without_one(tmp_path, recognizer):
    brain, _ = _learned(recognizer)
    path = tmp_path / "imitator-state.npz"
    cfg = _node_config(tmp_path, recognizer, path)
    assert resume_learning(cfg, recognizer) == (None, None)  # no file yet: from scratch
    save_learning(path, brain.learning, robot="imitator", body="wheeled", t=brain.now)
    part, info = resume_learning(cfg, recognizer)
    assert part is not None and info.path == path
    assert part.learner.summary() == brain.learning.learner.summary()
    off = replace(cfg, imitator=replace(cfg.imitator, state_path=""))
    assert resume_learning(off, recognizer) == (None, None)  # state_path "" = neither read nor written
    assert math.isfinite(info.t)

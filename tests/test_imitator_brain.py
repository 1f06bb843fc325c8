"""The imitator's brain driven without zenoh: recognition, episode bookkeeping, the piece hook, self-observation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protege.agents.imitator.brain import Counts, History, ImitatorBrain, ImitatorParams, ObserveMode
from protege.agents.imitator.self_observe import SelfObserveMode
from protege.agents.learning import Piece
from protege.agents.recognition import synthetic as syn
from protege.agents.recognition.self_observation import SelfObservationParams
from protege.hardware.profiles import profile
from protege.runtime.messages import (BallDetection, DetectionFrame, EpisodeEvent, LearningPreference, Prediction, Recognized,
                                     RobotDetection, RobotPose)

WHEELED = profile("wheeled")
DT = 1.0 / 30.0


def _frame(i: int, t: float, robots: list[tuple[str, float, float, float]], ball=None) -> DetectionFrame:
    dets = [RobotDetection(rid, k, x, y, th, 1.0, 0.0, 0.0) for k, (rid, x, y, th) in enumerate(robots)]
    balls = [BallDetection(ball[0], ball[1], 0.9)] if ball is not None else []
    return DetectionFrame(i, t, t, "main", dets, balls)


def _ball_at(t: float) -> tuple[float, float]:
    return (0.1 * t, -0.2 + 0.05 * t)  # rolls slowly: every instant has its own position


class Recorder:
    def __init__(self) -> None:
        self.pieces: list[Piece] = []
        self.demonstrators: list[str] = []

    def on_piece(self, demonstrator: str, piece: Piece, host) -> None:
        self.pieces.append(piece)
        self.demonstrators.append(demonstrator)


def test_observe_mode_recognises_a_demonstrator_and_hands_every_piece_with_its_situation(recognizer):
    stream = syn.demo_stream(WHEELED, ["forward"] * 4 + ["turn_left"] * 3 + ["backward"] * 3,
                             np.random.default_rng(8), start=(0.0, 0.0, 0.3), t0=5.0)
    brain = ImitatorBrain("imitator", WHEELED, ImitatorParams(), demonstrators=["twin"], recognizer=recognizer)
    assert isinstance(brain.mode, ObserveMode)
    heard = Recorder()
    brain.add_listener(heard)
    brain.on_episode(EpisodeEvent(0, "start", 4.9, robot="twin"))
    out: list = []
    for i, (t, x, y, th) in enumerate(stream.poses):
        brain.on_detections(_frame(i, t, [("twin", x, y, th), ("imitator", 0.5, 0.5, 0.0), ("stranger", 1, 1, 0)],
                                   ball=_ball_at(t)))
        assert brain.control(t) == []  # observe mode never moves
        out += brain.take_outputs()
    brain.on_episode(EpisodeEvent(0, "timeout", float(stream.poses[-1, 0]) + 0.01, robot="twin"))
    out += brain.take_outputs()
    assert brain.take_outputs() == []  # drained
    learned = [m for m in out if isinstance(m, (Prediction, LearningPreference))]
    out = [m for m in out if isinstance(m, Recognized)]
    assert out and len(learned) >= len([m for m in out if m.label not in ("idle",)]) // 2  # the learning speaks too
    assert {m.demonstrator for m in out} == {"twin"} and {m.imitator for m in out} == {"imitator"}
    assert sum(m.frames for m in out) == len(stream.labels)  # the flush at the episode's end explains the rest
    labels = [m.label for m in out if m.label not in ("idle", "gap")]
    assert labels[:4] == ["forward"] * 4 and labels.count("turn_left") >= 2 and labels.count("backward") >= 2
    assert all(m.t >= m.end_t for m in out)  # stamped when the brain knew the piece, not before it ended
    assert brain.counters.get("frames/twin") == len(stream.poses)
    assert brain.counters.get("ignored_poses") == len(stream.poses)  # the stranger; itself is not counted
    # the hook: the same pieces, each with the demonstrator's pose and the ball at its start and end
    assert [p.label for p in heard.pieces] == [m.label for m in out] and set(heard.demonstrators) == {"twin"}
    times = stream.poses[:, 0]
    for piece in heard.pieces:
        for sit in (piece.before, piece.after):
            assert sit is not None and sit.ball is not None
            k = int(np.argmin(np.abs(times - sit.t)))
            assert (sit.x, sit.y, sit.theta) == pytest.approx(tuple(stream.poses[k, 1:]), abs=1e-9)
            # the one tracker's estimate of the ball (what play uses too): within mm of the sighting
            assert sit.ball == pytest.approx(_ball_at(times[k]), abs=5e-3)
        assert piece.before.t == piece.start_t and piece.after.t == piece.end_t


def _recognized(messages):
    return [m for m in messages if isinstance(m, Recognized)]


def test_poses_from_before_a_reset_are_stale_and_an_end_flushes_the_stream(recognizer):
    brain = ImitatorBrain("imitator", WHEELED, ImitatorParams(), demonstrators=["twin", "tank"],
                          recognizer=recognizer)
    stream = syn.demo_stream(WHEELED, ["forward"] * 3, np.random.default_rng(2), start=(0.0, 0.0, 0.0), t0=0.0)
    for i, (t, x, y, th) in enumerate(stream.poses):
        brain.on_pose(RobotPose("twin", i, t, x, y, th, 1.0, "main"))
    before = _recognized(brain.take_outputs())
    t_reset = float(stream.poses[-1, 0]) + 0.5
    brain.on_episode(EpisodeEvent(1, "reset", t_reset))  # about everyone: both streams flushed
    flushed = _recognized(brain.take_outputs())
    assert sum(m.frames for m in before + flushed) == len(stream.labels)
    assert flushed, "the reset flushed what the segmenter still held"
    late = [(t_reset - 0.2, 0.3, 0.0, 0.0), (t_reset - 0.1, 0.31, 0.0, 0.0)]  # delivered late, old placement
    for k, (t, x, y, th) in enumerate(late):
        brain.on_pose(RobotPose("twin", 100 + k, t, x, y, th, 1.0, "main"))
    assert brain.counters.get("stale_poses") == 2
    assert brain.situation("twin", t_reset - 0.2) is None  # the history forgot the old placement too
    brain.on_pose(RobotPose("twin", 200, t_reset + DT, 0.0, 0.0, 0.0, 1.0, "main"))
    assert brain.counters.get("frames/twin") == len(stream.poses) + 1


def test_low_confidence_and_other_cameras_are_ignored(recognizer):
    params = ImitatorParams(camera="main", min_confidence=0.5)
    brain = ImitatorBrain("imitator", WHEELED, params, demonstrators=["twin"], recognizer=recognizer)
    brain.on_pose(RobotPose("twin", 0, 1.0, 0.0, 0.0, 0.0, 0.9, "side"))
    brain.on_pose(RobotPose("twin", 1, 1.1, 0.0, 0.0, 0.0, 0.2, "main"))
    assert brain.counters.get("frames/twin") == 0
    brain.on_pose(RobotPose("twin", 2, 1.2, 0.0, 0.0, 0.0, 0.9, "main"))
    assert brain.counters.get("frames/twin") == 1


def test_observe_mode_needs_a_recogniser():
    with pytest.raises(ValueError, match="recogniser"):
        ImitatorBrain("imitator", WHEELED, ImitatorParams())


def test_history_looks_samples_up_by_time_and_keeps_a_bounded_window():
    h = History(seconds=1.0)
    for i in range(100):
        h.add(i * 0.1, float(i))
    assert len(h) <= 11  # 1 s of samples at 10 Hz
    assert h.at(9.0, 0.05) == (90.0,)
    assert h.at(9.04, 0.05) == (90.0,) and h.at(9.06, 0.05) == (91.0,)
    assert h.at(5.0, 0.05) is None  # fell out of the window
    h.add(9.5, -1.0)  # out of order: ignored
    assert h.at(9.5, 0.01) == (95.0,)


# ------------------------------------------------------------------ self-observe mode


class FakeBody:
    """Kinematics for the brain's own body: an executed primitive moves it along its nominal change."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.p = syn.SyntheticParams(lost_fraction=0.0)
        self.pose = (0.0, 0.0, 0.0)
        self.plan: list[tuple[float, float, float]] = []

    def place(self, pose: tuple[float, float, float]) -> None:
        self.pose, self.plan = pose, []

    def execute(self, name: str, t: float) -> None:
        changes = syn.piece_changes(WHEELED, name, self.rng, self.p)
        poses = syn.integrate(self.pose, changes, t, self.p, self.rng)
        self.plan = [tuple(q[1:]) for q in poses[1:]]

    def step(self) -> tuple[float, float, float]:
        if self.plan:
            self.pose = self.plan.pop(0)
        return self.pose


def test_self_observe_mode_executes_one_balanced_primitive_per_episode_and_trains():
    rng = np.random.default_rng(11)
    params = ImitatorParams(mode="self-observe", self_observation=SelfObservationParams(executions=8, seed=1))
    counts = Counts()
    brain = ImitatorBrain("imitator", WHEELED, params, demonstrators=["twin"], counters=counts)
    assert isinstance(brain.mode, SelfObserveMode)
    body = FakeBody(rng)
    t, seq, asked = 0.0, 0, []
    for episode in range(200):
        start = (float(rng.uniform(-1.0, 1.0)), float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-3, 3)))
        if episode == 0:
            start = (1.45, 0.0, 0.0)  # against the end line: the brain must not act from here
        body.place(start)
        brain.on_episode(EpisodeEvent(episode, "reset", t))
        brain.on_episode(EpisodeEvent(episode, "start", t, robot="imitator"))
        for _ in range(20):
            x, y, th = body.step()
            brain.on_detections(_frame(seq, t, [("imitator", x, y, th), ("twin", -1.2, 0.7, 0.0)], ball=(1.0, -0.7)))
            for name in brain.control(t):
                asked.append((episode, name))
                body.execute(name, t)
                brain.executed(name, t, t + WHEELED.primitive(name).duration)
            seq += 1
            t += DT
        brain.on_episode(EpisodeEvent(episode, "timeout", t, robot="imitator"))
        brain.control(t)
        if brain.finished:
            break
    assert brain.finished == "every primitive has its usable executions"
    assert all(e != 0 for e, _ in asked)  # the start by the wall was skipped, not used
    assert counts.get("self/skipped_near_wall") == 1
    per_episode = {}
    for e, _ in asked:
        per_episode[e] = per_episode.get(e, 0) + 1
    assert set(per_episode.values()) == {1}  # one primitive per episode, never more
    names = [n for _, n in asked]
    assert {names.count(n) for n in WHEELED.primitives} == {8}  # balanced: nothing was dropped
    assert brain.take_outputs() == []  # self-observation publishes nothing
    rec, result = brain.train()
    assert all(len(v) == 8 for v in result.kept.values())
    assert rec.report.accuracy >= 0.9
    assert brain.recognizer is rec
    fwd = rec.summaries["forward"].mean_change
    assert fwd[0] == pytest.approx(WHEELED.primitive("forward").nominal[0], rel=0.2)
    assert math.isfinite(rec.summaries["turn_left"].mean_change[2])


def test_the_end_event_finishes_self_observation_early():
    params = ImitatorParams(mode="self-observe", self_observation=SelfObservationParams(executions=8))
    brain = ImitatorBrain("imitator", WHEELED, params)
    assert brain.finished == ""
    brain.on_episode(EpisodeEvent(3, "end", 10.0))
    assert brain.finished == "the sim's episodes ended"
    with pytest.raises(ValueError):
        brain.train()  # nothing was observed: not enough to train


def test_a_clock_reset_forgets_old_times_but_keeps_what_was_learned(recognizer):
    brain = ImitatorBrain("imitator", WHEELED, ImitatorParams(), demonstrators=["twin"], recognizer=recognizer)
    stream = syn.demo_stream(WHEELED, ["forward"] * 6 + ["turn_left"] * 3, np.random.default_rng(3),
                             start=(0.0, 0.0, 0.0), t0=100.0)
    for i, (t, x, y, th) in enumerate(stream.poses):
        brain.on_detections(_frame(i, t, [("twin", x, y, th)], ball=(0.5, 0.0)))
    brain.on_episode(EpisodeEvent(0, "timeout", float(stream.poses[-1, 0]) + 0.01, robot="twin"))
    learned = len(brain.learning.memory)
    assert learned > 0 and brain.now > 100.0
    brain.clock_reset()
    assert brain.now == -math.inf and len(brain.histories["twin"]) == 0 and brain.view.track is None
    assert len(brain.learning.memory) == learned  # what was learned stays
    brain.on_detections(_frame(0, 0.1, [("twin", 0.0, 0.0, 0.0)], ball=(0.5, 0.0)))  # time starts again
    assert brain.counters.get("stale_poses") == 0 and len(brain.histories["twin"]) == 1


def test_a_resuming_imitator_keeps_the_start_it_was_told_when_the_older_reset_arrives_after(recognizer):
    brain = ImitatorBrain("imitator", WHEELED, ImitatorParams(), demonstrators=["twin"], recognizer=recognizer)
    start = EpisodeEvent(3, "start", 10.0, robot="imitator")
    brain.on_episode(start)  # the sim's answer to the query at start-up
    brain.on_episode(EpisodeEvent(3, "reset", 10.0, robot="imitator"))  # the subscription, late
    brain.on_episode(start)  # ... and the same start again
    assert brain.playing and brain.counters.get("stale_events") == 2
    brain.on_episode(EpisodeEvent(3, "timeout", 20.0, robot="imitator"))
    assert not brain.playing

"""Online segmentation of synthetic demonstrator streams with known boundaries, gaps and idle runs."""

import math
import time

import numpy as np
import pytest

from protege.agents.recognition import synthetic as syn
from protege.agents.recognition.evaluation import (TruthStream, evaluate, frame_labels, segment_bounds, segment_metrics,
                                                   segment_streams)
from protege.agents.recognition.recognizer import PrimitiveRecognizer
from protege.agents.recognition.segmenter import GAP, IDLE, MultiSegmenter, OnlineSegmenter, Segment, SegmenterParams
from protege.hardware.profiles import profile
from protege.runtime.bounds import InputBounds
from protege.runtime.geometry import body_frame_delta
from protege.runtime.messages import Recognized


WHEELED = profile("wheeled")
PIECES = ["forward", "forward", "turn_left", "backward", (GAP, 12), "turn_right", (IDLE, 15), "forward",
          "turn_right", "turn_left", (GAP, 8), "backward", "backward", "turn_left", (IDLE, 10), "forward"]


@pytest.fixture(scope="module")
def recognizer():
    return PrimitiveRecognizer.fit_poses(syn.self_observation(WHEELED, 80, np.random.default_rng(7)))


@pytest.fixture(scope="module")
def stream():
    return syn.demo_stream(WHEELED, PIECES, np.random.default_rng(8))


def _run(recognizer, poses, params=SegmenterParams()):
    seg = OnlineSegmenter(recognizer, params)
    out = []
    for row in poses:
        out.extend(seg.push(*row))
    return out + seg.flush(), seg


def test_segments_match_known_boundaries_gaps_and_idle(recognizer, stream):
    segs, _ = _run(recognizer, stream.poses)
    pred = frame_labels(segs, stream.poses)
    m = segment_metrics(stream.labels, pred, stream.boundaries, segment_bounds(segs, stream.poses))
    assert m["frame_accuracy"] >= 0.95
    assert m["segment_accuracy"] == 1.0
    assert m["boundary_error_frames"] <= 1.0
    assert m["gap_recall"] >= 0.8 and m["gap_precision"] >= 0.8
    assert m["idle_recall"] >= 0.8
    labels = [s.label for s in segs]
    assert labels.count(GAP) == 2 and labels.count(IDLE) == 2


def test_segments_tile_the_stream_and_carry_their_state_change(recognizer, stream):
    segs, _ = _run(recognizer, stream.poses)
    assert sum(s.frames for s in segs) == len(stream.labels)
    assert segs[0].start_t == stream.poses[0, 0] and segs[-1].end_t == stream.poses[-1, 0]
    by_t = {row[0]: row for row in stream.poses}
    for a, b in zip(segs, segs[1:]):
        assert a.end_t == b.start_t
    for s in segs:
        p0, p1 = by_t[s.start_t], by_t[s.end_t]
        assert np.allclose((s.dx, s.dy, s.dtheta), body_frame_delta(*p0[1:], *p1[1:]), atol=1e-12)
        if s.label in WHEELED.primitives:
            off = np.abs(np.subtract((s.dx, s.dy, s.dtheta), WHEELED.primitive(s.label).nominal))
            assert np.all(off < (0.015, 0.015, 0.1))
            assert s.score >= recognizer.thresholds[recognizer.primitives.index(s.label)]
    gap = next(s for s in segs if s.label == GAP)
    assert abs(gap.dy) > 0.03 and abs(gap.dx) < 0.02  # 12 frames sideways at 0.12 m/s = 0.048 m
    assert gap.score < max(recognizer.thresholds)


def test_work_per_frame_is_bounded(recognizer):
    rng = np.random.default_rng(9)
    st = syn.demo_stream(WHEELED, [(GAP, 200), "forward", (IDLE, 200)] + ["turn_left"] * 20, rng)
    seg = OnlineSegmenter(recognizer)
    bound = 2 * seg.max_len + seg.lag + recognizer.idle.window + 1
    worst = 0
    for row in st.poses:
        seg.push(*row)
        worst = max(worst, seg.buffered)
    assert worst <= bound
    assert len(seg._poses) <= 256 + bound + SegmenterParams().max_run_frames + 2


def test_greedy_mode_also_segments(recognizer, stream):
    segs, _ = _run(recognizer, stream.poses, SegmenterParams(lookahead_frames=0))
    pred = frame_labels(segs, stream.poses)
    m = segment_metrics(stream.labels, pred, stream.boundaries, segment_bounds(segs, stream.poses))
    assert m["segment_accuracy"] >= 0.9
    assert sum(s.frames for s in segs) == len(stream.labels)


def test_long_runs_are_split_and_reported_while_ongoing(recognizer):
    rng = np.random.default_rng(10)
    st = syn.demo_stream(WHEELED, [(IDLE, 150)], rng)
    seg = OnlineSegmenter(recognizer, SegmenterParams(max_run_frames=40))
    early = []
    for row in st.poses[:120]:
        early.extend(seg.push(*row))
    assert [s.label for s in early] == [IDLE, IDLE]
    assert all(s.frames == 40 for s in early)


def test_missing_frames_are_interpolated_and_long_losses_restart(recognizer, stream):
    keep = np.ones(len(stream.poses), dtype=bool)
    keep[5::7] = False  # drop every 7th camera frame
    segs, seg = _run(recognizer, stream.poses[keep])
    assert seg.stats.filled == int((~keep).sum())
    pred = frame_labels(segs, stream.poses)
    m = segment_metrics(stream.labels, pred, stream.boundaries, segment_bounds(segs, stream.poses))
    assert m["segment_accuracy"] >= 0.9

    lost = np.concatenate([stream.poses[:60], stream.poses[90:]])
    segs, seg = _run(recognizer, lost)
    assert seg.stats.restarts == 1
    t_gap = (stream.poses[59, 0], stream.poses[90, 0])
    assert not any(s.start_t < t_gap[1] and s.end_t > t_gap[0] + 1e-9 for s in segs)  # nothing spans the loss


def test_bad_poses_are_dropped_or_rejected(recognizer, stream):
    seg = OnlineSegmenter(recognizer)
    for row in stream.poses[:20]:
        seg.push(*row)
    seg.push(*stream.poses[10])  # stale
    assert seg.stats.out_of_order == 1
    with pytest.raises(ValueError):
        seg.push(float("nan"), 0.0, 0.0, 0.0)


def test_short_stream_is_explained_on_flush(recognizer):
    st = syn.demo_stream(WHEELED, ["turn_left"], np.random.default_rng(11))
    segs, _ = _run(recognizer, st.poses)
    assert [s.label for s in segs] == ["turn_left"]
    assert segs[0].frames == 9


def test_multi_segmenter_keeps_demonstrators_apart(recognizer):
    rng = np.random.default_rng(12)
    a = syn.demo_stream(WHEELED, ["forward", "turn_left", (GAP, 10), "backward"], rng)
    b = syn.demo_stream(WHEELED, ["turn_right", (IDLE, 12), "forward", "forward"], rng)
    alone_a, _ = _run(recognizer, a.poses)
    alone_b, _ = _run(recognizer, b.poses)
    t0 = time.perf_counter()
    got, elapsed = segment_streams(recognizer, {"a": a.poses, "b": b.poses})
    around = time.perf_counter() - t0
    assert got["a"] == alone_a and got["b"] == alone_b
    assert 0 < elapsed <= around  # the time reported is the segmenting itself, inside the call
    multi = MultiSegmenter(recognizer)
    multi.push("x", 0.0, 0.0, 0.0, 0.0)
    assert set(multi.segmenters) == {"x"} and multi.flush("y") == {}


def test_segment_becomes_a_recognized_message():
    s = Segment("forward", 1.0, 1.3, 9, 0.045, 0.0, 0.01, -1.2)
    msg = s.to_recognized("imitator", "twin")
    back = Recognized.decode(msg.encode())
    assert back.label == "forward" and back.demonstrator == "twin" and back.frames == 9
    assert back.t == 1.3 and back.dx == pytest.approx(0.045)
    gap = Segment(GAP, 2.0, 2.4, 12, 0.0, 0.05, 0.0, -math.inf).to_recognized("imitator", "humanoid", t=2.5)
    assert Recognized.decode(gap.encode()).score == Recognized.NO_SCORE  # finite: the bounds would refuse -inf
    assert InputBounds().check(Recognized.decode(gap.encode()), lambda reason: None) is not None


def test_segment_metrics_on_hand_made_labels():
    true = ["a"] * 5 + ["b"] * 5 + [GAP] * 3
    assert segment_metrics(true, true, [0, 5, 10], [0, 5, 10])["frame_accuracy"] == 1.0
    shifted = ["a"] * 7 + ["b"] * 3 + [GAP] * 3
    m = segment_metrics(true, shifted, [0, 5, 10], [0, 7, 10])
    assert m["boundary_error_frames"] == pytest.approx(1.0)  # 2 off at 5, exact at 10
    assert m["frame_accuracy"] == pytest.approx(0.8)
    assert m["gap_recall"] == 1.0


def test_evaluate_entry_point_reports_figures(recognizer):
    rng = np.random.default_rng(13)
    st = syn.demo_stream(WHEELED, syn.random_pieces(WHEELED, 20, rng), rng)
    res = evaluate({}, {"twin": TruthStream(st.poses, st.labels)}, recognizer=recognizer)
    assert res["overall"]["frame_accuracy"] >= 0.9
    assert res["heldout_accuracy"] >= 0.98
    assert res["frames_total"] == st.poses.shape[0] and res["demonstrators"] == 1
    assert res["segment_seconds"] > 0
    assert res["us_per_frame_per_demo"] == pytest.approx(res["segment_seconds"] / st.poses.shape[0] * 1e6)
    assert res["segments"]["twin"] >= 20  # 20 pieces went in; a split one or idle runs only add to them
    with pytest.raises(ValueError):
        evaluate({}, {"twin": TruthStream(st.poses, st.labels[:-1])}, recognizer=recognizer)
    assert math.isfinite(res["overall"]["boundary_error_frames"])


def test_invalid_params():
    assert SegmenterParams() == SegmenterParams.from_dict({})
    assert SegmenterParams.from_dict({"lookahead_frames": 0}).lookahead_frames == 0
    with pytest.raises(ValueError, match="unknown"):
        SegmenterParams.from_dict({"look_ahead": 0})
    with pytest.raises(ValueError):
        SegmenterParams(max_run_frames=0)
    with pytest.raises(ValueError):
        SegmenterParams(lookahead_frames=-2)


def test_net_change_gate_rejects_drift_but_accepts_a_shorter_forward():
    rng = np.random.default_rng(14)
    p = syn.SyntheticParams(pose_noise=0.002)  # vision-like noise: per-frame codes blur
    noisy = PrimitiveRecognizer.fit_poses(syn.self_observation(WHEELED, 60, rng, p))
    drift = syn.piece_changes(WHEELED, "forward", rng, p)
    drift[:, 1] += 0.007  # sideways drift: the net change points ~55 degrees off "forward"
    short = syn.piece_changes(WHEELED, "forward", rng, p) * np.array([0.6, 1.0, 1.0])  # a slower body
    found = {}
    for name, changes in (("drift", drift), ("short", short)):
        still = syn.piece_changes(WHEELED, IDLE, rng, p, 20)
        poses = syn.integrate((0.0, 0.0, 0.3), np.concatenate([still, changes, still]), 0.0, p, rng)
        for angle in (30.0, 180.0):
            segs, _ = _run(noisy, poses, SegmenterParams(max_change_angle=angle))
            found[name, angle] = "forward" in [s.label for s in segs]
    assert found["drift", 180.0] and not found["drift", 30.0]  # the HMM alone accepts the drift; the gate does not
    assert found["short", 30.0]


def _walker_steps(steps, rng, p=syn.SyntheticParams(), frames=18, sway=0.012):
    """Per-frame changes of a legged walker: each step follows s(u) = u - sin(2 pi u) / (2 pi) and sways
    sideways by sway * sin(2 pi u) (back to zero at the step's end), as the sim's humanoid body does."""
    u = np.linspace(0.0, 1.0, frames + 1)
    s = u - np.sin(2.0 * np.pi * u) / (2.0 * np.pi)
    ds, dsway = np.diff(s), sway * np.diff(np.sin(2.0 * np.pi * u))
    chunks, labels = [], []
    for name, (fwd, left, turn) in steps:
        a = max(0.0, 1.0 + rng.normal(0.0, 0.2))  # the sway amplitude varies per step
        ch = np.column_stack([fwd * ds, left * ds + a * dsway, turn * ds]) + syn._noise(rng, frames, p)
        chunks.append(ch)
        labels += [name] * frames
    return np.concatenate(chunks), labels


WALK = ([("forward", (0.05, 0.0, 0.0))] * 4 + [(GAP, (0.0, 0.05, 0.0))] * 2 + [("turn_left", (0.0, 0.0, 0.35))] * 2
        + [(GAP, (0.0, -0.05, 0.0))] * 2 + [("backward", (-0.04, 0.0, 0.0))] * 2 + [("turn_right", (0.0, 0.0, -0.35))] * 2)


def test_a_swaying_walker_is_recognised_by_its_net_change_and_side_steps_stay_gaps(recognizer):
    """Another body's per-frame nuisance (sway, half the speed, twice the cadence) must not hide a plain forward
    or turn; a side step, which the wheeled imitator cannot make, must still be a gap."""
    rng = np.random.default_rng(15)
    ch, labels = _walker_steps(WALK, rng)
    still = syn.piece_changes(WHEELED, IDLE, rng, syn.SyntheticParams(), 15)
    p = syn.SyntheticParams()
    poses = syn.integrate((0.0, 0.0, 0.4), np.concatenate([still, ch, still]), 0.0, p, rng)
    labels = [IDLE] * 15 + labels + [IDLE] * 15

    def shares(segs):
        """Per true step kind: share of its frames labelled as each of right primitive, another primitive, gap."""
        pred = frame_labels(segs, poses)
        out = {}
        for name in ("forward", "backward", "turn_left", "turn_right", GAP):
            got = [pred[i] for i, lab in enumerate(labels) if lab == name]
            out[name] = {"right": float(np.mean([g == name for g in got])),
                         "gap": float(np.mean([g == GAP for g in got])),
                         "primitive": float(np.mean([g not in (GAP, IDLE) for g in got])),
                         "wrong": float(np.mean([g not in (GAP, IDLE, name) for g in got]))}
        return out

    robust = shares(_run(recognizer, poses)[0])
    assert robust["forward"]["right"] >= 0.75, robust
    for name in ("forward", "backward", "turn_left", "turn_right"):
        # never another primitive, rarely a gap; the rest is idle: between two steps the walker nearly
        # stops, and a slow half-turn that sways sideways at the same time is the least clear case
        assert robust[name]["right"] >= 0.25 and robust[name]["gap"] <= 0.2 and robust[name]["wrong"] <= 0.05, robust
    assert robust[GAP]["primitive"] <= 0.1, robust  # the side steps are no primitive of the imitator
    # the strict rule (HMM threshold, outlier frames veto) explains the walker's forward steps far less
    strict = shares(_run(recognizer, poses, SegmenterParams(acceptance="hmm", max_outlier_frames=0))[0])
    assert strict["forward"]["right"] < 0.3 and strict["forward"]["gap"] > 0.6, strict


def test_change_cost_keeps_primitives_from_swallowing_a_neighbouring_gap(recognizer, stream):
    def gap_recall(params):
        segs, _ = _run(recognizer, stream.poses, params)
        pred = frame_labels(segs, stream.poses)
        return segment_metrics(stream.labels, pred, stream.boundaries, segment_bounds(segs, stream.poses))["gap_recall"]

    assert gap_recall(SegmenterParams()) >= 0.9
    assert gap_recall(SegmenterParams(change_weight=0.0)) < gap_recall(SegmenterParams())


def test_acceptance_params_are_checked(recognizer):
    assert SegmenterParams.from_dict({"acceptance": "hmm"}).acceptance == "hmm"
    assert OnlineSegmenter(recognizer).acceptance == "change"
    # without the net-change gate there is nothing to accept on but the HMM threshold
    assert OnlineSegmenter(recognizer, SegmenterParams(max_change_angle=180.0)).acceptance == "hmm"
    with pytest.raises(ValueError, match="acceptance"):
        SegmenterParams(acceptance="vibes")
    with pytest.raises(ValueError):
        SegmenterParams(change_weight=-1.0)
    with pytest.raises(ValueError):
        SegmenterParams(max_outlier_frames=-2)

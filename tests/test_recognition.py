"""Features, the primitive recogniser (training, held-out report, thresholds) and its model file."""

import json
import math
import zipfile

import numpy as np
import pytest

from protege.agents.recognition import synthetic as syn
from protege.agents.recognition.features import compose_changes, frame_change, moved, net_change, pose_changes
from protege.agents.recognition.hmm import HMMParams
from protege.agents.recognition.recognizer import MODEL_VERSION, PrimitiveRecognizer, RecognizerParams
from protege.runtime.modelfile import ModelFileError
from protege.agents.recognition.vq import VQParams
from protege.hardware.profiles import profile
from protege.runtime.geometry import body_frame_delta

WHEELED = profile("wheeled")


@pytest.fixture(scope="module")
def self_data():
    return syn.self_observation(WHEELED, 100, np.random.default_rng(42))


@pytest.fixture(scope="module")
def recognizer(self_data):
    return PrimitiveRecognizer.fit_poses(self_data)


# ---------------------------------------------------------------- features


def test_robot_frame_changes_match_body_frame_delta_and_wrap_theta():
    rng = np.random.default_rng(0)
    n = 50
    poses = np.column_stack([np.arange(n) / 30.0, rng.uniform(-1, 1, n), rng.uniform(-1, 1, n),
                             rng.uniform(-math.pi, math.pi, n)])
    ch = pose_changes(poses)
    for i in range(n - 1):
        ref = body_frame_delta(*poses[i, 1:], *poses[i + 1, 1:])
        assert np.allclose(ch[i], ref, atol=1e-12)
        assert np.allclose(frame_change(poses[i, 1:], poses[i + 1, 1:]), ref, atol=1e-12)
    assert np.all(np.abs(ch[:, 2]) <= math.pi)
    across = np.array([[0.0, 0.0, 0.0, math.pi - 0.01], [1 / 30, 0.0, 0.0, -math.pi + 0.01]])
    assert pose_changes(across)[0, 2] == pytest.approx(0.02)
    assert pose_changes(across, "world")[0, 2] == pytest.approx(0.02)


def test_forward_looks_the_same_at_any_heading_only_in_the_robot_frame():
    rows = []
    for th in (0.0, 1.0, 2.5, -2.0):
        poses = np.array([[0.0, 0.3, -0.2, th], [1 / 30, 0.3 + 0.005 * math.cos(th), -0.2 + 0.005 * math.sin(th), th]])
        rows.append((pose_changes(poses, "robot")[0], pose_changes(poses, "world")[0]))
    for robot, _ in rows:
        assert np.allclose(robot, [0.005, 0.0, 0.0], atol=1e-12)
    assert not np.allclose(rows[0][1], rows[2][1])


def test_compose_changes_is_the_net_change():
    rng = np.random.default_rng(1)
    stream = syn.demo_stream(WHEELED, ["turn_left", "forward", "turn_left", "forward"], rng)
    assert np.allclose(compose_changes(pose_changes(stream.poses)), net_change(stream.poses), atol=1e-9)


def test_moved_filter_drops_lost_commands():
    rng = np.random.default_rng(2)
    p = syn.SyntheticParams()
    still = syn.integrate((0.0, 0.0, 0.0), syn.piece_changes(WHEELED, "idle", rng, p, 9), 0.0, p, rng)
    fwd = syn.integrate((0.0, 0.0, 1.0), syn.piece_changes(WHEELED, "forward", rng, p), 0.0, p, rng)
    turn = syn.integrate((0.0, 0.0, 1.0), syn.piece_changes(WHEELED, "turn_right", rng, p), 0.0, p, rng)
    assert not moved(still)
    assert moved(fwd) and moved(turn)
    assert not moved(fwd, min_translation=1.0, min_rotation=1.0)
    assert not moved(fwd[:1])


def test_bad_pose_streams_are_rejected():
    with pytest.raises(ValueError):
        pose_changes(np.zeros((4, 3)))
    with pytest.raises(ValueError):
        pose_changes(np.array([[0.0, 0, 0, 0], [0.0, 1, 0, 0]]))  # time does not advance
    with pytest.raises(ValueError):
        pose_changes(np.array([[0.0, 0, 0, 0], [1.0, np.nan, 0, 0]]))
    with pytest.raises(ValueError):
        pose_changes(np.zeros((2, 4)) + np.arange(2)[:, None], frame="polar")


# ---------------------------------------------------------------- recogniser


def test_heldout_self_accuracy_and_trained_flags(recognizer):
    rep = recognizer.report
    assert rep.confusion.shape == (4, 4)
    assert rep.confusion.sum() == sum(s.n_heldout for s in recognizer.summaries.values())
    assert rep.accuracy >= 0.98
    assert all(recognizer.trained().values())


def test_summaries_record_mean_change_and_duration(recognizer):
    for name, s in recognizer.summaries.items():
        nominal = WHEELED.primitive(name).nominal
        assert np.allclose(s.mean_change, nominal, atol=0.01)
        assert s.mean_frames == pytest.approx(9.0)
        assert s.mean_seconds == pytest.approx(0.3, abs=1e-6)
        assert s.n_dropped > 0  # the lost executions were filtered out
        assert s.n_train + s.n_heldout + s.n_dropped == 100
    assert recognizer.frame_period == pytest.approx(1 / 30)


def test_threshold_accepts_own_data_and_rejects_sideways_motion(recognizer):
    rng = np.random.default_rng(3)
    accepted = 0
    for name in recognizer.primitives:
        for _ in range(20):
            label, scores = recognizer.classify(syn.piece_changes(WHEELED, name, rng, syn.SyntheticParams()))
            i = recognizer.primitives.index(name)
            accepted += recognizer.accepts(i, scores[i])
    assert accepted >= 76  # >= 95 %
    side = syn.piece_changes(WHEELED, "gap", rng, syn.SyntheticParams(), frames=9)
    _, scores = recognizer.classify(side)
    assert not any(recognizer.accepts(i, s) for i, s in enumerate(scores))
    still = syn.piece_changes(WHEELED, "idle", rng, syn.SyntheticParams(), frames=9)
    _, scores = recognizer.classify(still)
    assert not any(recognizer.accepts(i, s) for i, s in enumerate(scores))


def test_idle_model_separates_standing_still_from_every_primitive(recognizer):
    rng = np.random.default_rng(4)
    p = syn.SyntheticParams()
    W = recognizer.idle.window
    for name in recognizer.primitives:
        poses = syn.integrate((0, 0, 0), syn.piece_changes(WHEELED, name, rng, p), 0.0, p, rng)
        assert not recognizer.idle.is_still(poses[: W + 1, 1:])
    still = syn.integrate((0, 0, 0), syn.piece_changes(WHEELED, "idle", rng, p, W), 0.0, p, rng)
    assert recognizer.idle.is_still(still[:, 1:])
    # a turn right then left: net change ~0 but not still
    wiggle = np.concatenate([syn.piece_changes(WHEELED, "turn_right", rng, p, 3),
                             syn.piece_changes(WHEELED, "turn_left", rng, p, 3)])
    wiggle[:, 2] = np.r_[[-0.044] * 3, [0.044] * 3]
    poses = syn.integrate((0, 0, 0), wiggle, 0.0, p, rng)
    assert not recognizer.idle.is_still(poses[:, 1:])


def test_world_frame_ablation_confuses_forward_and_backward(self_data, recognizer):
    world = PrimitiveRecognizer.fit_poses(self_data, RecognizerParams(frame="world"))
    assert world.frame == "world"
    assert world.report.accuracy < recognizer.report.accuracy - 0.1
    f, b = world.primitives.index("forward"), world.primitives.index("backward")
    assert world.report.confusion[f, b] + world.report.confusion[b, f] > 0


def test_fit_changes_matches_fit_poses(self_data, recognizer):
    changes = {n: [pose_changes(r) for r in runs if moved(r)] for n, runs in self_data.items()}
    again = PrimitiveRecognizer.fit_changes(changes, frame_period=1 / 30)
    assert np.allclose(again.thresholds, recognizer.thresholds)
    assert np.array_equal(again.report.confusion, recognizer.report.confusion)


def test_training_rejects_unusable_data():
    rng = np.random.default_rng(5)
    p = syn.SyntheticParams()
    still = [syn.integrate((0, 0, 0), syn.piece_changes(WHEELED, "idle", rng, p, 9), 0.0, p, rng) for _ in range(5)]
    with pytest.raises(ValueError, match="moved"):
        PrimitiveRecognizer.fit_poses({"forward": still})
    good = syn.self_observation(WHEELED, 10, rng)
    with pytest.raises(ValueError, match="turn_left"):
        PrimitiveRecognizer.fit_poses({**good, "turn_left": still})


def test_params_from_team_file_mapping():
    p = RecognizerParams.from_dict({"frame": "world", "vq": {"size": 8}, "hmm": {"n_states": 3}})
    assert p.frame == "world" and p.vq == VQParams(size=8) and p.hmm == HMMParams(n_states=3)
    with pytest.raises(ValueError, match="unknown"):
        RecognizerParams.from_dict({"vq": {"sise": 8}})
    with pytest.raises(ValueError):
        RecognizerParams(frame="polar")


# ---------------------------------------------------------------- model file


def test_save_load_round_trip(recognizer, tmp_path):
    path = tmp_path / "rec.npz"
    recognizer.save(path)
    back = PrimitiveRecognizer.load(path)
    assert back.primitives == recognizer.primitives
    assert back.params == recognizer.params
    assert np.array_equal(back.thresholds, recognizer.thresholds)
    assert back.summaries == recognizer.summaries
    assert back.idle == recognizer.idle
    assert np.array_equal(back.report.confusion, recognizer.report.confusion)
    rng = np.random.default_rng(6)
    ch = syn.piece_changes(WHEELED, "turn_left", rng, syn.SyntheticParams())
    assert np.array_equal(back.encode(ch), recognizer.encode(ch))
    assert np.allclose(back.classify(ch)[1], recognizer.classify(ch)[1])
    assert not (tmp_path / "rec.npz.tmp").exists()


def _rewrite(src, dst, change):
    """Copy an npz archive, letting ``change(name, bytes)`` alter members."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = change(item.filename, zin.read(item.filename))
            if data is not None:
                zout.writestr(item.filename, data)


def _header_with(src, **changes):
    def change(name, data):
        if name != "header.npy":
            return data
        import io
        arr = np.load(io.BytesIO(data))
        h = json.loads(arr.tobytes().decode())
        h.update(changes)
        buf = io.BytesIO()
        np.save(buf, np.frombuffer(json.dumps(h).encode(), dtype=np.uint8))
        return buf.getvalue()
    return change


def test_corrupt_and_foreign_model_files_are_rejected(recognizer, tmp_path):
    good = tmp_path / "good.npz"
    recognizer.save(good)
    raw = good.read_bytes()

    cases = {}
    cases["missing"] = tmp_path / "nope.npz"
    (tmp_path / "garbage.npz").write_bytes(b"this is not a model")
    cases["garbage"] = tmp_path / "garbage.npz"
    (tmp_path / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    cases["truncated"] = tmp_path / "truncated.npz"
    np.savez(tmp_path / "other.npz", weights=np.zeros(3))
    cases["other npz"] = tmp_path / "other.npz"
    _rewrite(good, tmp_path / "v99.npz", _header_with(good, version=MODEL_VERSION + 98))
    cases["version"] = tmp_path / "v99.npz"
    _rewrite(good, tmp_path / "fmt.npz", _header_with(good, format="someone-else"))
    cases["format"] = tmp_path / "fmt.npz"

    def flip(name, data):
        if name == "hmm_B.npy":
            b = bytearray(data)
            b[-3] ^= 0xFF
            return bytes(b)
        return data
    _rewrite(good, tmp_path / "flipped.npz", flip)
    cases["flipped array byte"] = tmp_path / "flipped.npz"
    _rewrite(good, tmp_path / "nohmm.npz", lambda n, d: None if n == "hmm_A.npy" else d)
    cases["missing array"] = tmp_path / "nohmm.npz"
    with np.load(good) as z:  # every array present, but the header is a pickled object
        arrays = {k: z[k] for k in z.files if k != "header"}
    np.savez(tmp_path / "pickled.npz", header=np.array([{"format": "protege-recognizer"}], dtype=object), **arrays)
    cases["pickle"] = tmp_path / "pickled.npz"

    messages = {}
    for what, path in cases.items():
        with pytest.raises(ModelFileError) as err:
            PrimitiveRecognizer.load(path)
        messages[what] = str(err.value)
        assert str(path) in messages[what]
    assert "version" in messages["version"]
    assert "checksum" in messages["flipped array byte"]
    assert "no such" in messages["missing"]
    assert "pickle" in messages["pickle"].lower()

import msgpack
import pytest

from protege.runtime import messages as m


def sample_messages():
    return [
        m.Clock(tick=3, t=0.1, dt=1 / 30, lockstep=True),
        m.Ack(node="vision-main", tick=3),
        m.CameraFrame(seq=1, t_capture=0.5, camera="main", width=2, height=1, format="gray8", data=b"\x00\xff"),
        m.DetectionFrame(seq=7, t_capture=0.2, t_sent=0.21, camera="main",
                         robots=[m.RobotDetection("tank", 2, 0.1, -0.2, 1.5, 0.9, 640.5, 300.25)],
                         balls=[m.BallDetection(0.3, 0.4, 0.8, 10.0, 20.0)]),
        m.RobotPose(robot="tank", seq=7, t_capture=0.2, x=0.1, y=-0.2, theta=1.5, confidence=0.9, camera="main"),
        m.EpisodeEvent(episode=2, event="goal", t=12.5, seed=3, robot="tank", detail={"episode_t": 11.0}),
        m.EpisodeTruth(episode=2, event="start", t=1.5, seed=3, robot="tank", robots={"tank": [0.1, -0.2, 1.5]},
                       ball=[0.3, 0.4]),
        m.Truth(tick=1, t=0.03, robots=[m.TruthRobot("tank", 0.0, 0.1, 0.2)], ball_x=0.5, ball_y=0.0,
                views=[m.TruthView("main", 4, [2, 3], True)]),
        m.CameraCalibration(camera="main", width=1280, height=720, K=[900.0, 0, 639.5, 0, 900.0, 359.5, 0, 0, 1],
                            dist=[-0.25, 0.05, 0.0, 0.0, 0.0], R=[1.0, 0, 0, 0, 1, 0, 0, 0, 1], t=[0.0, 0.1, 2.9],
                            position=[0.0, -0.1, -2.9], reprojection_error_px=0.8, markers=[40, 41],
                            intrinsics_error_px=0.15, intrinsics_source="charuco", t_calibrated=1.0, changes=1),
        m.CommandRecord(robot="tank", primitive="forward", t_start=1.0, duration=0.25, skill="expert"),
        m.Prediction(t=1.0, imitator="imitator", demonstrator="tank", item="forward", confidence=0.4),
        m.Recognized(t=1.0, imitator="imitator", demonstrator="tank", label="gap", start_t=0.5, end_t=1.0,
                     frames=15, dx=0.1, dy=0.05, dtheta=0.0, score=-3.2),
        m.LearningPreference(t=2.0, imitator="imitator", lp={"tank": 0.7, "twin": 0.4}),
        m.Decision(t=2.0, imitator="imitator", episode=1, item="turn_left+(forward x3)",
                   primitives=["turn_left", "forward", "forward", "forward"], behaviour=True, path="vote",
                   score=0.4, candidates=[m.DecisionCandidate("turn_left+(forward x3)", 0.4),
                                          m.DecisionCandidate("forward", 0.2)],
                   features=[0.3, 0.1, 0.2, 1.1], pose=[0.1, 0.2, 0.3], ball=[0.4, 0.2],
                   predicted=[0.2, 0.01, 0.3], actual=[0.19, 0.0, 0.31], ended="done", t_end=3.2, model="main"),
        m.ImitatorModel(t=3.0, imitator="imitator", mode="observe", repertoire="learned", learning=True,
                        primitives=["forward", "turn_left"], lp={"tank": 0.6},
                        models=[m.ModelTable("main", 3, [m.ModelItem("forward x k", ["forward"], True, 0.5, False,
                                                                     True, "tank", 4, 0.1, {"2": 3})])],
                        accuracy=[m.ModelAccuracy("tank", 7, 10, 5, 10)], counts={"created": 1},
                        gaps=m.GapBridges(2, 1, 1, {"turn_left": 1}), experiences=12, saves=1),
        m.NodeStatus(node="sim", role="sim", state="running", pid=12, t_wall=1.0, uptime=2.0,
                     counters={"dropped/x": 1}),
        m.RobotStatus(robot="tank", t=2.0, state="playing", episode=1, body="tank", skill="expert", adapter="sim-can",
                      phase="push", last_primitive="forward", executed=3, pose_age=0.03, ball_age=0.1),
        m.IRPacket(robot="twin", t_sent=1.5, sender="remote-1", data=b"\x12\x34", repeat=1),
        m.CanFrame(arbitration_id=0x0AD, is_extended_id=False, dlc=8, data=bytes(range(8)), timestamp=1.7e9,
                   sender="bus-1"),
    ]


@pytest.mark.parametrize("message", sample_messages(), ids=lambda x: x.KIND)
def test_round_trip(message):
    payload = message.encode()
    assert type(message).decode(payload) == message
    assert m.decode_any(payload) == message
    assert type(message).zenoh_encoding() == f"application/msgpack;protege.{message.KIND}/{message.VERSION}"


def test_every_catalogue_entry_is_sampled():
    assert {type(x) for x in sample_messages()} == set(m.CATALOGUE)


def _raw(**fields):
    return msgpack.packb(fields, use_bin_type=True)


@pytest.mark.parametrize(
    "payload, needle",
    [
        (b"", "not msgpack"),
        (b"\xc1", "not msgpack"),
        (msgpack.packb([1, 2]), "not a map"),
        (_raw(v=1, kind="ack", node="a"), "missing field 'tick'"),
        (_raw(v=2, kind="ack", node="a", tick=1), "unknown schema version 2"),
        (_raw(kind="ack", node="a", tick=1), "unknown schema version None"),
        (_raw(v=1, kind="clock", node="a", tick=1), "expected kind 'ack'"),
        (_raw(v=1, kind="ack", node=5, tick=1), "ack.node: expected a string"),
        (_raw(v=1, kind="ack", node="a", tick=1.5), "ack.tick: expected an integer"),
        (_raw(v=1, kind="ack", node="a", tick=True), "ack.tick: expected an integer"),
    ],
)
def test_malformed_ack_is_rejected_with_a_reason(payload, needle):
    with pytest.raises(m.DecodeError, match=needle.replace("(", r"\(")):
        m.Ack.decode(payload)


def test_nested_fields_are_checked():
    good = sample_messages()[3].to_dict()
    bad = dict(good, robots=[{"id": "tank"}])
    with pytest.raises(m.DecodeError, match=r"detection_frame.robots\[0\]: missing field 'hat'"):
        m.DetectionFrame.from_dict(bad)
    bad = dict(good, balls="nope")
    with pytest.raises(m.DecodeError, match="expected a list"):
        m.DetectionFrame.from_dict(bad)


def test_extra_fields_from_newer_writers_are_ignored():
    payload = _raw(v=1, kind="ack", node="a", tick=1, added_later="x")
    assert m.Ack.decode(payload) == m.Ack("a", 1)


def test_ints_are_accepted_for_floats():
    assert m.Clock.decode(_raw(v=1, kind="clock", tick=1, t=2, dt=1)).t == 2.0


def test_decode_any_rejects_unknown_kind():
    with pytest.raises(m.DecodeError, match="unknown kind"):
        m.decode_any(_raw(v=1, kind="nope"))

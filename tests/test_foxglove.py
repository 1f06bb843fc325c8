"""Foxglove: every key of a launched team is readable and plottable in a recording, checked by readers that are not
protege's (the mcap package and jsonschema); the live bridge serves the same channels and schemas (a WebSocket
client); the scene, the transforms and the camera calibration put each robot where the vision server saw it; the
layouts name recorded topics; a minute of `--camera jpeg` fits in 60 MB; a malformed sample is dropped, counted."""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import math
import threading
import typing

import msgpack
import pytest
from mcap.reader import make_reader

from protege.console.foxglove import (FOXGLOVE_SCHEMAS, SCENE_TOPIC, TF_TOPIC, FoxgloveParams, Translator,
                                      camera_transform, json_message, layout_text, message_schema, project,
                                      schema_for, snapshot)
from protege.console.launcher import Launcher
from protege.console.record import record
from protege.console.team import load_team
from protege.runtime.messages import CATALOGUE, DetectionFrame, Message, RobotDetection, RobotPose
from protege.runtime.zconfig import DEFAULT_PORT, client_settings, open_session

from conftest import PACKAGE, TEAMS, wait_until

jsonschema = pytest.importorskip("jsonschema", reason="jsonschema (a test extra) checks the recorded schemas")

#: The small team on the sim clock, never-ending episodes about the tank, which the imitator watches.
TEAM_OVERRIDES = ["clock.mode=sim", "clock.join_timeout=1", "episodes.count=0", 'sim.episode_robots=["tank"]']
TEAM_NODES = ["sim", "vision-main", "tank", "imitator"]
PREFIX = "protege/small"


# ------------------------------------------------------------------ the schemas, on their own


def _example(hint: typing.Any) -> typing.Any:
    """A value of a message field's type, for a message built from its dataclass alone."""
    origin = typing.get_origin(hint)
    if hint is float:
        return 0.5
    if hint is int:
        return 3
    if hint is bool:
        return True
    if hint is str:
        return "x"
    if hint is bytes:
        return b"\x01\x02"
    if hint is typing.Any:
        return {"any": [1, "two"]}
    if origin is list:
        return [_example(typing.get_args(hint)[0])]
    if origin is dict:
        return {"k": _example(typing.get_args(hint)[1])}
    if dataclasses.is_dataclass(hint):
        hints = typing.get_type_hints(hint)
        return hint(**{f.name: _example(hints[f.name]) for f in dataclasses.fields(hint)})
    raise AssertionError(f"no example for {hint!r}")


def test_every_kind_has_a_schema_its_messages_meet_and_a_wrong_one_fails():
    for cls in CATALOGUE:
        message: Message = _example(cls)
        kind, data = json_message(message.encode())
        schema = message_schema(cls)
        jsonschema.Draft202012Validator.check_schema(schema)
        jsonschema.validate(data, schema)
        assert kind == cls.KIND and schema["title"] == f"protege.{cls.KIND}" and data["kind"] == cls.KIND
        required = next(f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING)
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({**data, required: {"not": "this"}}, schema)
    for schema in FOXGLOVE_SCHEMAS.values():
        jsonschema.Draft202012Validator.check_schema(schema)
    # JSON has no NaN or infinity: null, which the schema allows (a message a node refuses can still be recorded)
    pose = RobotPose(robot="a", seq=1, t_capture=1.0, x=float("nan"), y=0.0, theta=float("-inf"), confidence=1.0)
    _, data = json_message(pose.encode())
    assert data["x"] is None and data["theta"] is None
    jsonschema.validate(data, message_schema(RobotPose))


def test_a_malformed_sample_is_dropped_and_counted_never_raised():
    translator = Translator()
    good = RobotPose(robot="a", seq=1, t_capture=1.0, x=0.0, y=0.0, theta=0.0, confidence=1.0).encode()
    wrong_shape = msgpack.packb({"v": 1, "kind": "robot_pose", "robot": 5})
    frame = msgpack.packb({"v": 1, "kind": "camera_frame", "seq": 1, "t_capture": 0.0, "camera": "main",
                           "width": 64, "height": 48, "format": "bgr8", "data": b"\x00" * 10})  # not 64x48 pixels
    huge = msgpack.packb({"v": 1, "kind": "detection_frame", "seq": 1, "t_capture": 0.0, "t_sent": 0.0,
                          "camera": "main", "robots": [{}] * 100_000})  # a node refuses it before parsing it
    for key, payload in (("protege/t/robot/a/pose", b"\xc1"), ("protege/t/robot/a/pose", wrong_shape),
                         ("protege/t/robot/a/pose", msgpack.packb({"kind": "nobody_knows", "v": 1})),
                         ("protege/t/camera/main/frame", frame), ("protege/t/vision/main/detections", b""),
                         ("protege/t/vision/main/detections", huge)):
        assert translator.views(key, payload) == []
    assert sum(translator.dropped.values()) == 6
    assert [v.topic for v in translator.views("protege/t/robot/a/pose", good)] == ["/protege/t/robot/a/pose"]
    # a detection at NaN: its JSON view keeps it (null), the scene, poses and transforms leave it out, counted
    nan = DetectionFrame(seq=1, t_capture=1.0, t_sent=1.0, camera="main",
                         robots=[RobotDetection("a", 1, float("nan"), 0.0, 0.0, 0.9, 1.0, 1.0)])
    views = translator.views("protege/t/vision/main/detections", nan.encode())
    assert [v.topic for v in views] == ["/protege/t/vision/main/detections"] and translator.dropped[
        "protege/t/vision/main/detections"] == 3
    assert views[0].message["robots"][0]["x"] is None


def test_the_channels_a_bridge_advertises_first_are_those_the_samples_are_shown_on():
    """channels_of (what the bridge creates before any client connects) names the topics and schemas the
    translation then uses for each kind, so an early client's subscription is to the channel the data goes on."""
    from protege.console.foxglove import channels_of
    from protege.runtime.messages import BallDetection, CameraCalibration, CameraFrame

    calibration = dataclasses.replace(_example(CameraCalibration), camera="main", K=[500.0, 0, 320, 0, 500, 240, 0, 0, 1],
                                      R=[1.0, 0, 0, 0, 1, 0, 0, 0, 1], t=[0.0, 0.0, 2.0], width=640, height=480)
    samples = {
        "protege/t/camera/main/calibration": calibration,
        "protege/t/vision/main/detections": DetectionFrame(seq=1, t_capture=1.0, t_sent=1.0, camera="main",
                                                           robots=[RobotDetection("a", 1, 0.1, 0.2, 0.0, 0.9, 1, 1)],
                                                           balls=[BallDetection(0.0, 0.0, 0.9)]),
        "protege/t/camera/main/frame": CameraFrame(seq=1, t_capture=1.0, camera="main", width=8, height=4,
                                                   format="gray8", data=bytes(32)),
        "protege/t/robot/a/pose": RobotPose(robot="a", seq=1, t_capture=1.0, x=0.0, y=0.0, theta=0.0, confidence=1.0),
    }
    translator = Translator()
    for key, message in samples.items():
        views = translator.views(key, message.encode())
        assert views and {(v.topic, v.schema) for v in views} == set(channels_of(key, message.KIND)), key


# ------------------------------------------------------------------ a launched team, recorded and bridged


@pytest.fixture(scope="module")
def team(tmp_path_factory):
    """The small team's sim, vision server, tank and imitator on the sim clock, running once the imitator predicts
    the tank's next item (so every kind of traffic flows): (launcher, settings)."""
    launcher = Launcher(load_team(TEAMS / "small.toml", TEAM_OVERRIDES), tmp_path_factory.mktemp("team") / "run",
                        echo=io.StringIO(), only=TEAM_NODES)
    launcher.start()
    try:
        settings = client_settings(launcher.endpoint)
        predicted = threading.Event()
        with open_session(settings) as session:
            sub = session.declare_subscriber(f"{PREFIX}/imitator/*/prediction", lambda sample: predicted.set())
            assert predicted.wait(240), launcher.echo.getvalue()[-3000:]
            sub.undeclare()
        yield launcher, settings
    finally:
        launcher.stop()


@pytest.fixture(scope="module")
def recording(team, tmp_path_factory):
    """The team recorded, camera frames as JPEG, until the vision server has published its calibration twice since
    the recording began (it does every 5 s): so the recorder heard one at least. (path, stats)."""
    launcher, settings = team
    path = tmp_path_factory.mktemp("rec") / "small.mcap"
    stop, calibrations = threading.Event(), []
    with open_session(settings) as session:
        sub = session.declare_subscriber(f"{PREFIX}/camera/main/calibration",
                                         lambda sample: calibrations.append(1) if len(calibrations) < 1 else stop.set())
        stats = record(settings, path, team="small", camera="jpeg", duration=240, stop=stop, run=launcher.run_dir)
        sub.undeclare()
    assert stop.is_set() and stats.messages > 300, stats.summary()
    return path, stats


def _messages(path):
    """(schema, channel, message) of every message of an MCAP file, with the mcap package."""
    with open(path, "rb") as f:
        return list(make_reader(f).iter_messages(log_time_order=True))


@pytest.mark.integration
def test_every_recorded_channel_decodes_with_its_schema_by_readers_not_ours(recording):
    path, stats = recording
    messages = _messages(path)
    validators: dict[int, jsonschema.protocols.Validator] = {}
    counts: dict[str, int] = {}
    kinds: dict[str, str] = {}
    for schema, channel, message in messages:
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        kinds[channel.topic] = channel.metadata["protege.kind"]
        if channel.message_encoding == "json":
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            if schema.id not in validators:
                validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
            data = json.loads(message.data)
            errors = list(validators[schema.id].iter_errors(data))
            assert not errors, f"{channel.topic}: {errors[0].message} at {list(errors[0].path)}"
            if schema.name.startswith("protege."):
                assert data["kind"] == channel.metadata["protege.kind"] == schema.name.removeprefix("protege.")
        else:
            assert channel.message_encoding == "msgpack"
            data = msgpack.unpackb(message.data, raw=False)
            # the kind named right, from the zenoh encoding the publisher gave (not "?can_frame")
            assert data["kind"] == channel.metadata["protege.kind"], channel.topic
            assert channel.metadata["zenoh.encoding"].endswith(f";protege.{data['kind']}/{data['v']}")
    msgpack_topics = {c.topic for _, c, _ in messages if c.message_encoding == "msgpack"}
    for topic in msgpack_topics:  # every replayable key has its Foxglove twin, message for message
        assert counts.get("/" + topic) == counts[topic], topic
    assert stats.unviewed == 0 and not any(k.startswith("?") for k in kinds.values()), kinds
    heard = {kinds[t] for t in msgpack_topics}
    assert {"clock", "detection_frame", "robot_pose", "truth", "node_status", "robot_status", "ir_packet", "can_frame",
            "camera_calibration", "recognized", "prediction", "learning_preference"} <= heard, heard
    assert not any("/camera/" in t and t.endswith("/frame") for t in msgpack_topics)  # --camera jpeg: image only
    assert {SCENE_TOPIC, TF_TOPIC, "/foxglove/main/image", "/foxglove/main/calibration"} <= set(counts)
    # sim time on every channel once the clock ticks, the image's too
    first = next(i for i, (_, c, _) in enumerate(messages) if c.topic == f"{PREFIX}/clock")
    late = {c.topic for _, c, m in messages[first:] if m.publish_time >= 10**15}
    assert not late, f"wall-time publish_time after the first clock tick on {sorted(late)}"
    can = [json.loads(m.data) for _, c, m in messages if c.topic == f"/{PREFIX}/robot/imitator/can"]
    assert any(frame["decoded"].get("cmd") == "heartbeat" for frame in can)  # plottable by command


@pytest.mark.integration
def test_the_scene_labels_each_robot_with_id_hat_and_body_and_shows_the_predictions(recording):
    path, _ = recording
    scenes = [json.loads(m.data) for _, c, m in _messages(path) if c.topic == SCENE_TOPIC]
    texts = {t["text"] for s in scenes for e in s["entities"] for t in e["texts"]}
    assert {"tank · hat 2 · tank", "imitator · hat 0 · wheeled"} <= texts, sorted(texts)[:20]
    assert any(t.startswith("next: ") for t in texts), "no prediction of the tank drawn"
    last = scenes[-1]
    ids = {e["id"] for e in last["entities"]}
    assert "field" in ids and last["deletions"][0]["type"] == 1  # the whole scene, replacing the last one
    field = next(e for e in last["entities"] if e["id"] == "field")
    assert len(field["cubes"]) == 3 and len(field["lines"]) == 3  # the surface and the two goals; the lines
    tank = next(e for s in scenes for e in s["entities"] if e["id"] == "robot/tank")
    assert {"key": "body", "value": "tank"} in tank["metadata"] and tank["cylinders"][0]["size"]["z"] == 0.06


@pytest.mark.integration
def test_the_calibration_and_transforms_put_each_robot_where_the_vision_server_saw_it(recording):
    """Each detected hat, projected from the field through the recorded foxglove.CameraCalibration and the field ->
    camera transform (what Foxglove's image panel does), lands on the pixel the vision server found it at."""
    from protege.hardware.profiles import profile

    path, _ = recording
    calibration, camera, checked = None, None, 0
    scale = FoxgloveParams().image_scale
    for _, channel, message in _messages(path):
        data = json.loads(message.data) if channel.message_encoding == "json" else None
        if channel.topic == "/foxglove/main/calibration":
            calibration = data
        elif channel.topic == TF_TOPIC:
            camera = camera_transform(data, "main") or camera
            robots = {t["child_frame_id"]: t for t in data["transforms"] if t["child_frame_id"].startswith("robot/")}
            for frame_id, t in robots.items():
                assert t["parent_frame_id"] == "field" and math.isclose(
                    math.hypot(t["rotation"]["z"], t["rotation"]["w"]), 1.0, rel_tol=1e-9)
        elif channel.topic == f"/{PREFIX}/vision/main/detections" and calibration and camera:
            bodies = {"tank": "tank", "imitator": "wheeled", "saboteur": "wheeled"}
            seen = [r for r in data["robots"] if r["id"] in bodies]
            pixels = project(calibration, camera, [(r["x"], r["y"], profile(bodies[r["id"]]).hat_height) for r in seen])
            for r, (u, v) in zip(seen, pixels):
                expected = ((r["px"] + 0.5) * scale - 0.5, (r["py"] + 0.5) * scale - 0.5)
                assert math.hypot(u - expected[0], v - expected[1]) < 3.0, (r, (u, v), expected)
                checked += 1
    assert checked >= 20, checked
    assert calibration["width"] == 640 and calibration["height"] == 360  # the image's size (half the frame's)


@pytest.mark.integration
def test_a_minute_of_jpeg_camera_recording_is_under_60_mb(recording):
    path, _ = recording
    frames = sum(1 for _, c, _ in _messages(path) if c.topic == "/foxglove/main/image")
    per_minute = path.stat().st_size / frames * 30 * 60  # everything recorded, per camera frame, at 30 frames a second
    assert frames >= 30 and per_minute < 60e6, (frames, per_minute)


@pytest.mark.integration
def test_the_layouts_are_the_teams_and_plot_fields_a_recording_holds(recording):
    for name in ("small", "soccer"):  # the shipped layouts are what --layout writes for their team files
        assert (PACKAGE / "deploy" / "foxglove" / f"{name}.json").read_text() == layout_text(TEAMS / f"{name}.toml")
    layout = json.loads(layout_text(TEAMS / "small.toml"))
    path, _ = recording
    last = {c.topic: json.loads(m.data) for _, c, m in _messages(path) if c.message_encoding == "json"}
    config = layout["configById"]
    assert set(config["3D!scene"]["topics"]) <= set(last)
    assert {config["Image!camera"]["imageMode"]["imageTopic"], config["Image!camera"]["imageMode"]["calibrationTopic"]} \
        <= set(last)
    for panel in ("Plot!lp", "Plot!poses"):
        assert config[panel]["paths"]
        for entry in config[panel]["paths"]:
            topic, _, fields = entry["value"].partition(".")
            assert topic in last, entry["value"]
            value = last[topic]
            for name in fields.split("."):
                value = value[name]
            assert isinstance(value, float), entry["value"]


@pytest.mark.integration
def test_a_snapshot_draws_the_recorded_scene(recording, tmp_path):
    import cv2

    path, _ = recording
    out = snapshot(path, tmp_path / "scene.png")
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > 1000 and image.std() > 10
    empty = tmp_path / "empty.mcap"  # a recording without a vision server: said, not drawn
    from protege.console.record import _McapSink, RecordParams

    with open(empty, "wb") as f:
        _McapSink(f, RecordParams(), {"team": "x"}).finish()
    with pytest.raises(ValueError, match="holds no /foxglove/scene"):
        snapshot(empty, tmp_path / "none.png")


@pytest.mark.integration
def test_the_bridge_serves_the_recorded_channels_and_schemas_to_a_websocket_client(team, recording):
    """A Foxglove WebSocket client (the `websockets` package offering the subprotocols Foxglove's app offers) on the
    bridge of the launched team: the server announces the time capability, advertises JSON channels whose schemas
    are the recording's, and sends messages that meet them, stamped with the team's sim time."""
    pytest.importorskip("foxglove", reason="the bridge uses foxglove-sdk (the foxglove extra)")
    websockets = pytest.importorskip("websockets.sync.client", reason="websockets (a test extra) is the client")
    import struct

    from protege.console.foxglove import Bridge

    launcher, settings = team
    path, _ = recording
    recorded = {c.topic: (s.name, json.loads(s.data)) for s, c, _ in _messages(path) if c.message_encoding == "json"}
    wanted = {SCENE_TOPIC, TF_TOPIC, "/foxglove/main/image", f"/{PREFIX}/clock", f"/{PREFIX}/robot/tank/pose",
              f"/{PREFIX}/robot/imitator/can", f"/{PREFIX}/imitator/imitator/lp"}
    with Bridge(settings, PREFIX, run_dir=launcher.run_dir, port=0) as bridge:
        assert bridge.url.startswith("ws://127.0.0.1:") and bridge.port not in (0, DEFAULT_PORT)
        with websockets.connect(bridge.url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                proxy=None, max_size=None) as ws:
            info = json.loads(ws.recv(timeout=30))
            assert info["op"] == "serverInfo" and "time" in info["capabilities"], info
            channels: dict[int, dict] = {}
            got: dict[str, dict] = {}
            times: list[int] = []

            def heard_everything() -> bool:
                message = ws.recv(timeout=30)
                if isinstance(message, str):
                    op = json.loads(message)
                    if op["op"] == "advertise":
                        fresh = [c for c in op["channels"] if c["id"] not in channels]
                        channels.update({c["id"]: c for c in fresh})
                        ws.send(json.dumps({"op": "subscribe",
                                            "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in fresh]}))
                elif message[0] == 1:  # message data: subscription id, log time, payload
                    sub, stamp = struct.unpack_from("<IQ", message, 1)
                    got.setdefault(channels[sub]["topic"], {"stamp": stamp, "data": json.loads(message[13:])})
                elif message[0] == 2:  # the server's time
                    times.append(struct.unpack_from("<Q", message, 1)[0])
                return wanted <= set(got) and len(times) >= 2
            assert wait_until(heard_everything, 120, interval=0.0), (sorted(wanted - set(got)), len(times),
                                                                    launcher.echo.getvalue()[-2000:])
    for channel in channels.values():
        topic = channel["topic"]
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema", channel
        schema = json.loads(channel["schema"])
        assert schema == schema_for(channel["schemaName"]), topic
        if topic in recorded:  # the recording's channel: the same schema, by name and text
            assert recorded[topic] == (channel["schemaName"], schema), topic
        if topic in got:
            jsonschema.validate(got[topic]["data"], schema)
            assert got[topic]["stamp"] < 10**15  # sim time, not wall time
    assert sorted(times) == times and times[-1] < 10**15
    assert any(t["text"] == "tank · hat 2 · tank" for e in got[SCENE_TOPIC]["data"]["entities"] for t in e["texts"])
    image = base64.b64decode(got["/foxglove/main/image"]["data"]["data"])
    assert image[:2] == b"\xff\xd8"  # a JPEG


@pytest.mark.integration
def test_show_gives_the_nodes_resolved_config(team):
    from protege.console.tools import show

    launcher, settings = team
    out = io.StringIO()
    info = show(settings, PREFIX, "tank", listen=2.0, config_dir=str(launcher.run_dir / "config"), out=out)
    assert info is not None and "resolved config" in out.getvalue(), out.getvalue()
    handed, resolved = info["config"], info["resolved_config"]
    assert "node_params" not in handed and resolved["node_params"]["status_period"] > 0  # a default, filled in
    assert resolved["robot"] == handed["robot"] == "tank" and resolved["body"] == "tank"


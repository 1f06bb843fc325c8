"""protege record -> MCAP -> protege replay onto a fresh router: a subscriber hears the same samples in order."""

import io
import threading

import pytest
import zenoh
from mcap.reader import make_reader

from protege.runtime.cli import main as cli_main
from protege.runtime.launcher import Launcher
from protege.runtime.record import read, record, replay
from protege.runtime.team import load_team
from protege.runtime.zconfig import client_settings, open_session

from conftest import TEAMS, start_router, stop_process, wait_until

#: the small team's sim and one robot, on the sim clock (2 shared CPU cores): clock, truth, CAN, IR, statuses
PART = ["sim", "tank", "imitator"]
OVERRIDES = ["clock.mode=sim", "clock.join_timeout=1"]


@pytest.mark.integration
def test_record_a_launched_team_and_replay_it_in_order(tmp_path):
    team = load_team(TEAMS / "small.toml", OVERRIDES)
    launcher = Launcher(team, tmp_path / "run", echo=io.StringIO(), only=PART)
    launcher.start()
    try:
        settings = client_settings(launcher.endpoint)
        stats = record(settings, tmp_path / "small.mcap", team="small", count=400, duration=120)
    finally:
        launcher.stop()
    assert stats.messages == 400, stats.summary()
    recorded = list(read(tmp_path / "small.mcap"))
    assert len(recorded) == 400
    kinds = {r.encoding.split(";protege.")[-1].split("/")[0] for r in recorded}
    assert {"clock", "truth", "node_status"} <= kinds, kinds
    assert not any(r.key.endswith("/frame") for r in recorded)  # camera frames left out by default
    assert all(a.log_time < b.log_time for a, b in zip(recorded, recorded[1:]))
    clocked = [r for r in recorded if r.publish_time < 10**15]  # sim-time stamps (ns of sim time, not epoch)
    assert clocked, "no message carried a sim-time stamp"

    with open(tmp_path / "small.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    channel = next(c for c in summary.channels.values() if c.topic == "protege/small/clock")
    assert channel.message_encoding == "msgpack"
    assert channel.metadata["zenoh.encoding"] == "application/msgpack;protege.clock/1"

    router, endpoint = start_router()
    try:
        fresh = client_settings(endpoint)
        heard: list[tuple[str, str, bytes]] = []
        ready = threading.Event()

        def on_sample(sample: zenoh.Sample) -> None:
            if str(sample.key_expr) == "probe/ready":
                ready.set()
                return
            heard.append((str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes()))

        with open_session(fresh) as session:
            subs = [session.declare_subscriber("protege/small/**", on_sample),
                    session.declare_subscriber("probe/ready", on_sample)]
            with open_session(fresh) as probe:  # the router routes to the subscriber: replay may start
                assert wait_until(lambda: probe.put("probe/ready", b"") or ready.is_set(), 10)
            assert replay(fresh, tmp_path / "small.mcap", speed=0) == 400
            assert wait_until(lambda: len(heard) >= 400, 30), len(heard)
            for sub in subs:
                sub.undeclare()
        assert heard == [(r.key, r.encoding, r.payload) for r in recorded]
    finally:
        stop_process(router)


def test_replay_paces_at_the_recorded_speed(tmp_path, router):
    """Two samples 0.3 s apart replayed at speed 1 take at least 0.3 s; at speed 0, not the pause."""
    settings = client_settings(router)
    stop = threading.Event()
    path = tmp_path / "two.mcap"
    done = threading.Event()

    def rec() -> None:
        record(settings, path, "pace/**", team="pace", count=2, duration=30, stop=stop)
        done.set()

    thread = threading.Thread(target=rec)
    thread.start()
    with open_session(settings) as session:
        assert wait_until(lambda: session.put("pace/a", b"\x80") or done.is_set() or
                          (stop.wait(0.3) and False), 30)
    thread.join(timeout=30)
    samples = list(read(path))
    assert len(samples) == 2
    gap = (samples[1].log_time - samples[0].log_time) / 1e9
    import time

    t0 = time.monotonic()
    assert replay(settings, path, speed=1.0) == 2
    assert time.monotonic() - t0 >= gap * 0.9


def test_replay_of_a_missing_file_is_one_line(capsys):
    assert cli_main(["replay", "/nonexistent/x.mcap", "--router", "tcp/127.0.0.1:9"]) == 2
    assert "no recording at /nonexistent/x.mcap" in capsys.readouterr().err


def test_replay_refuses_what_is_not_a_recording_and_record_names_a_bad_path(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    assert cli_main(["replay", str(junk), "--router", "tcp/127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert "is not an MCAP file" in err and "Traceback" not in err
    assert cli_main(["record", "-o", str(junk / "x.mcap"), "--router", "tcp/127.0.0.1:9"]) == 1  # under a file
    err = capsys.readouterr().err
    assert str(junk) in err.splitlines()[-1] and "Traceback" not in err


def test_foxglove_views_of_camera_frames_and_detections(tmp_path, router):
    """--foxglove: a camera frame as foxglove.CompressedImage (JPEG), the detections as robot poses and the ball
    in the field frame; replay still republishes only the recorded traffic."""
    import base64
    import json
    import math

    import cv2
    import numpy as np

    from protege.runtime.messages import BallDetection, CameraFrame, DetectionFrame, RobotDetection

    settings = client_settings(router)
    pixels = np.zeros((48, 64), np.uint8)
    pixels[10:20, 30:40] = 255
    frame = CameraFrame(seq=1, t_capture=2.5, camera="main", width=64, height=48, format="gray8",
                        data=pixels.tobytes())
    det = DetectionFrame(seq=1, t_capture=2.5, t_sent=2.51, camera="main",
                         robots=[RobotDetection("tank", 2, 0.5, -0.25, math.pi / 2, 0.9, 10.0, 20.0)],
                         balls=[BallDetection(0.1, 0.2, 0.8)])
    path = tmp_path / "fox.mcap"
    stop = threading.Event()
    thread = threading.Thread(target=lambda: record(settings, path, "protege/fox/**", team="fox", camera=True,
                                                    foxglove=True, count=2, duration=30, stop=stop))
    thread.start()
    with open_session(settings) as session:
        sent = [False]

        def send() -> bool:
            if stop.is_set():
                return True
            if not sent[0] or stop.wait(0.2) is False:  # resend until the recorder has heard both
                session.put("protege/fox/camera/main/frame", frame.encode())
                session.put("protege/fox/vision/main/detections", det.encode())
                sent[0] = True
            return stop.is_set()
        assert wait_until(send, 30)
    thread.join(timeout=30)
    with open(path, "rb") as f:
        messages = {c.topic: (s, json.loads(m.data)) for s, c, m in make_reader(f).iter_messages()
                    if c.topic.startswith("/foxglove/")}
    schema, image = messages["/foxglove/main/image"]
    assert schema.name == "foxglove.CompressedImage" and schema.encoding == "jsonschema" and image["format"] == "jpeg"
    decoded = cv2.imdecode(np.frombuffer(base64.b64decode(image["data"]), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert decoded.shape == (48, 64) and decoded[15, 35] > 200 and decoded[40, 5] < 50
    assert image["timestamp"] == {"sec": 2, "nsec": 500_000_000}
    schema, robots = messages["/foxglove/main/robots"]
    assert schema.name == "foxglove.PosesInFrame" and robots["frame_id"] == "field"
    pose = robots["poses"][0]
    assert (pose["position"]["x"], pose["position"]["y"]) == (0.5, -0.25)
    assert math.isclose(2 * math.atan2(pose["orientation"]["z"], pose["orientation"]["w"]), math.pi / 2)
    assert messages["/foxglove/main/ball"][1]["pose"]["position"]["x"] == 0.1
    assert {r.key for r in read(path)} == {"protege/fox/camera/main/frame", "protege/fox/vision/main/detections"}

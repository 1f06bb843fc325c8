"""protege record -> MCAP -> protege replay onto a fresh router: a subscriber hears the same samples in order."""

import contextlib
import io
import os
import subprocess
import sys
import threading
from typing import Iterator

import pytest
import zenoh
from mcap.reader import make_reader

from protege.console.cli import main as cli_main
from protege.console.launcher import Launcher
from protege.runtime.messages import Clock
from protege.console.record import (RecordParams, ReplayCursor, StepCommand, _McapSink, _stepped, parse_step, read,
                                    record, recorded_count, replay)
from protege.console.team import load_team
from protege.runtime.zconfig import client_settings, open_session

from conftest import TEAMS, start_router, stop_process, wait_until

#: the small team's sim and one robot, on the sim clock (2 shared CPU cores): clock, truth, CAN, IR, statuses
PART = ["sim", "tank", "imitator"]
OVERRIDES = ["clock.mode=sim", "clock.join_timeout=1"]


class _Heard(list):
    """What a subscriber heard: (key, encoding, payload) in order. `sync()` returns once a probe sent after
    everything else came back through the router (so the router routes to the subscriber, and all sent before
    the probe was heard)."""

    def __init__(self, settings) -> None:
        super().__init__()
        self.settings = settings
        self.ready = threading.Event()

    def on_sample(self, sample: zenoh.Sample) -> None:
        if str(sample.key_expr) == "probe/ready":
            self.ready.set()
            return
        self.append((str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes()))

    def sync(self) -> None:
        self.ready.clear()
        with open_session(self.settings) as probe:
            assert wait_until(lambda: probe.put("probe/ready", b"") or self.ready.is_set(), 10)


@contextlib.contextmanager
def _listening(settings, key_expr: str) -> Iterator[_Heard]:
    """A subscriber on `key_expr` the router already routes to; undeclared on the way out."""
    heard = _Heard(settings)
    with open_session(settings) as session:
        subs = [session.declare_subscriber(key_expr, heard.on_sample),
                session.declare_subscriber("probe/ready", heard.on_sample)]
        heard.sync()
        try:
            yield heard
        finally:
            for sub in subs:
                sub.undeclare()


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
        with _listening(fresh, "protege/small/**") as heard:  # the router routes to it: replay may start
            assert replay(fresh, tmp_path / "small.mcap", speed=0) == 400
            assert wait_until(lambda: len(heard) >= 400, 30), len(heard)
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


def test_record_without_a_router_leaves_no_file_and_keeps_the_previous(tmp_path, capsys, unreachable_router):
    fresh, previous = tmp_path / "new.mcap", tmp_path / "old.mcap"
    previous.write_bytes(b"an earlier recording")
    for path in (fresh, previous):
        assert cli_main(["record", "-o", str(path), "--count", "1"]) == 1
        assert capsys.readouterr().err.strip().splitlines()[-1].endswith("is it running?")
    assert not fresh.exists() and previous.read_bytes() == b"an earlier recording"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.mcap", "unreachable.json5"]  # no part file left


def test_replay_says_how_far_it_is_while_it_runs_and_how_it_ended(tmp_path, router, capsys):
    """A paced replay: a progress line every progress_period s (here 0.05 s, across a 0.3 s pause between two
    samples), and on the command line a first line on stderr and a closing one."""
    from protege.console.record import _McapSink

    path = tmp_path / "paused.mcap"
    with open(path, "wb") as out:
        sink = _McapSink(out, RecordParams(), {"team": "prog"})
        sink.clock(1.5)
        sink.add("protege/prog/clock", "application/msgpack;protege.clock/1", Clock(tick=15, t=1.5, dt=0.1).encode())
        sink.last_log += 300_000_000  # the second sample heard 0.3 s of wall time later
        sink.add("protege/prog/clock", "application/msgpack;protege.clock/1", Clock(tick=16, t=1.6, dt=0.1).encode())
        sink.finish()
    settings = client_settings(router)
    progress = io.StringIO()
    assert replay(settings, path, speed=1.0, progress=progress, params=RecordParams(progress_period=0.05)) == 2
    lines = progress.getvalue().splitlines()
    assert len(lines) >= 2 and all(line == "protege replay: 1/2 messages, sim 1.5 s so far" for line in lines), lines
    assert cli_main(["replay", str(path), "--speed", "0", "--router", router]) == 0
    captured = capsys.readouterr()
    assert f"protege replay: {path}, 2 messages, as fast as possible (Ctrl-C stops)" in captured.err
    assert captured.out.startswith(f"protege replay: 2 messages from {path} in ")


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


@pytest.mark.parametrize("camera", ["raw", "jpeg"])
def test_foxglove_views_of_camera_frames_and_detections(tmp_path, router, camera):
    """Every recording: a camera frame as foxglove.CompressedImage (JPEG, half size), the detections as robot poses
    and the ball in the field frame; replay republishes only the recorded traffic (--camera jpeg: no frames)."""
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
    thread = threading.Thread(target=lambda: record(settings, path, "protege/fox/**", team="fox", camera=camera,
                                                    count=2, duration=30, stop=stop))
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
    assert decoded.shape == (24, 32) and decoded[7, 17] > 200 and decoded[20, 3] < 50  # half size (image_scale)
    assert image["timestamp"] == {"sec": 2, "nsec": 500_000_000}
    schema, robots = messages["/foxglove/main/robots"]
    assert schema.name == "foxglove.PosesInFrame" and robots["frame_id"] == "field"
    pose = robots["poses"][0]
    assert (pose["position"]["x"], pose["position"]["y"]) == (0.5, -0.25)
    assert math.isclose(2 * math.atan2(pose["orientation"]["z"], pose["orientation"]["w"]), math.pi / 2)
    assert messages["/foxglove/main/ball"][1]["pose"]["position"]["x"] == 0.1
    replayed = {"protege/fox/vision/main/detections"} | ({"protege/fox/camera/main/frame"} if camera == "raw" else set())
    assert {r.key for r in read(path)} == replayed


# ------------------------------------------------------------------ replay --step

#: (sim time or None before any clock, samples heard at it): a recording's ticks
STEPPED = [(None, 1), (None, 1), (0.1, 3), (0.2, 2), (0.3, 1), (0.4, 2), (0.5, 1)]


def _stepped_recording(path) -> list:
    """A recording written by record's own MCAP sink, with known sim-time stamps: STEPPED's ticks on two keys."""
    with open(path, "wb") as out:
        sink = _McapSink(out, RecordParams(), {"team": "stept"})
        n = 0
        for tick, (t, count) in enumerate(STEPPED):
            if t is not None:
                sink.clock(t)
            for _ in range(count):
                key = "protege/stept/clock" if n % 2 else "protege/stept/robot/a/status"
                sink.add(key, "application/msgpack;protege.clock/1", Clock(tick=n, t=t or 0.0, dt=0.1).encode())
                n += 1
        sink.finish()
    return list(read(path))


def test_a_cursor_steps_by_tick_and_up_to_a_sim_time(tmp_path):
    samples = _stepped_recording(tmp_path / "s.mcap")
    assert recorded_count(tmp_path / "s.mcap") == len(samples) == 11
    assert [s.sim_time for s in samples[:3]] == [None, None, 0.1]
    cursor = ReplayCursor(samples, len(samples))
    assert cursor.where() == "at the start, 0/11 samples"
    assert cursor.tick() == samples[0:1] and cursor.tick() == samples[1:2]  # no sim time: one sample a tick
    assert "(no sim time yet), 2/11 samples" in cursor.where()
    assert cursor.tick() == samples[2:5]  # the three heard at sim time 0.1
    assert cursor.where() == "sim 0.100 s, 5/11 samples"
    assert cursor.ticks(2) == samples[5:8]  # 0.2 and 0.3
    assert cursor.until(0.35) == [] and cursor.until(0.4) == samples[8:10]
    assert cursor.ticks(5) == samples[10:] and cursor.finished
    assert cursor.where() == "sim 0.500 s, 11/11 samples, end of recording"
    assert cursor.tick() == [] and cursor.until(99) == []
    # before any clock, `t` counts s from the first sample
    fresh = ReplayCursor(samples)
    assert fresh.until(0.0)[0] == samples[0] and fresh.total is None and "/? samples" in fresh.where()


def test_step_lines_parse_and_bad_ones_say_what_is_accepted():
    assert parse_step("\n") == StepCommand("ticks", 1)
    assert parse_step("12") == StepCommand("ticks", 12)
    assert parse_step("t 12.5") == StepCommand("until", until=12.5)
    assert parse_step(" c ") == StepCommand("continue") and parse_step("q") == StepCommand("quit")
    for bad in ("0", "-3", "t", "t x", "t nan", "go", "2 3"):
        with pytest.raises(ValueError, match="Enter = one tick"):
            parse_step(bad)


class _Sent:
    def __init__(self) -> None:
        self.samples: list = []

    def put(self, sample) -> None:
        self.samples.append(sample)


def test_stepping_continues_quits_and_ends_at_eof(tmp_path):
    samples = _stepped_recording(tmp_path / "s.mcap")
    reports = {}
    for lines, sent in (("\n3\nc\n", 11), ("\nq\n\n", 1), ("\nbogus\n", 1), ("", 0), ("t 0.2\n", 7)):
        out, report = _Sent(), io.StringIO()
        _stepped(ReplayCursor(samples, 11), 0.0, threading.Event(), out, io.StringIO(lines), report, RecordParams())
        assert out.samples == samples[:sent], (lines, report.getvalue())
        reports[lines] = report.getvalue().splitlines()
    assert reports["\n3\nc\n"][-1].endswith("sim 0.500 s, 11/11 samples, end of recording")
    assert "not a step: 'bogus'" in reports["\nbogus\n"][-1] and len(reports[""]) == 1


@pytest.mark.integration
def test_replay_step_publishes_each_step_and_waits_for_the_next_line(tmp_path):
    """`protege replay --step` on a fresh router: after each line the subscriber has heard exactly that step's
    samples, in order, and the replay says where it is; EOF ends it, the rest unsent."""
    path = tmp_path / "stepped.mcap"
    samples = _stepped_recording(path)
    expected = [(s.key, s.encoding, s.payload) for s in samples]
    router, endpoint = start_router()
    proc = None
    try:
        settings = client_settings(endpoint)
        with _listening(settings, "protege/stept/**") as heard:  # the router routes to it: replay may start
            env = {k: v for k, v in os.environ.items() if k not in ("PROTEGE_ROUTER", "ZENOH_CONFIG")}
            proc = subprocess.Popen([sys.executable, "-m", "protege.console.cli", "replay", str(path), "--step",
                                     "--router", endpoint], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, env=env)
            first = proc.stdout.readline()
            assert first.startswith("protege replay --step: at the start, 0/11 samples"), \
                first + proc.stderr.read() if proc.poll() is not None else first
            assert heard == []  # paused: nothing before the first line
            steps = [("\n", 1, "0.000 s into the recording (no sim time yet), 1/11 samples"),
                     ("\n", 2, "(no sim time yet), 2/11 samples"),
                     ("2\n", 7, "sim 0.200 s, 7/11 samples"),
                     ("t 0.4\n", 10, "sim 0.400 s, 10/11 samples")]
            for line, total, where in steps:
                proc.stdin.write(line)
                proc.stdin.flush()
                said = proc.stdout.readline()
                assert where in said, said
                assert wait_until(lambda: len(heard) >= total, 10), (line, heard)
                assert heard == expected[:total], line  # that step's samples, in order, and no more
            rest, err = proc.communicate(timeout=30)  # closes stdin, EOF: it ends cleanly without the last tick
            assert proc.returncode == 0, err
            assert "protege replay: 10 messages from" in rest and "Traceback" not in err
            heard.sync()  # the last tick was not sent: a probe put after the replay's end arrives with nothing before it
            assert heard == expected[:10]
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        stop_process(router)

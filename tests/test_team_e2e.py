"""A launched team, end to end: robots move over both sim backends, the vision server's traffic is readable
with only zenoh-python + msgpack, and python-can's own logger sees the CAN robot's frames."""

import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from io import StringIO

import pytest

from protege.runtime.geometry import wrap_angle
from protege.console.launcher import Launcher
from protege.console.team import parse_team

from conftest import run_to_end, start_router, stop_process, wait_until

pytestmark = pytest.mark.integration

# A subscriber written with zenoh-python and msgpack only, from docs/protocol.md: no protege import.
PLAIN_SUBSCRIBER = textwrap.dedent("""
    import json, signal, sys, threading
    import msgpack, zenoh
    endpoint, keyexprs, seconds, out_path = sys.argv[1], sys.argv[2].split(","), float(sys.argv[3]), sys.argv[4]
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    out = open(out_path, "w", buffering=1)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        def on_sample(sample):
            msg = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            if isinstance(msg.get("data"), bytes):
                msg["data"] = len(msg["data"])
            print(json.dumps({"key": str(sample.key_expr), "encoding": str(sample.encoding), "msg": msg}), file=out)
        subscribers = [session.declare_subscriber(k, on_sample) for k in keyexprs]
        print("ready", flush=True)
        stop.wait(seconds)  # until the test says stop (SIGINT); `seconds` only bounds a forgotten subscriber
""")


def _can_logger_env(tmp_path):
    # python-can finds interfaces through the `can.interface` entry point; an installed protege declares it
    # in pyproject.toml. Declare the same entry point here so the test does not depend on how it was installed.
    dist = tmp_path / "protege_can_entry-0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: protege-can-entry\nVersion: 0\n")
    (dist / "entry_points.txt").write_text("[can.interface]\nprotege = protege.hardware.backends.zenoh_can:ZenohCanBus\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "PYTHONUNBUFFERED": "1"}
    env.pop("PROTEGE_ROUTER", None)
    return env


def test_launched_team_moves_robots_over_ir_and_can_and_is_readable_with_plain_tools(tmp_path):
    router, endpoint = start_router()
    team = parse_team({
        "team": "e2e", "zenoh": {"router": endpoint},
        "clock": {"mode": "lockstep"}, "episodes": {"count": 1, "time_limit": 6.0, "seed": 5},
        "robots": {
            "twin": {"body": "wheeled", "hat": 1, "adapter": "sim-ir", "skill": "random"},
            "tank": {"body": "tank", "hat": 2, "adapter": "sim-can", "skill": "random"},
        },
    })
    keys = ",".join(f"protege/e2e/{k}" for k in ("vision/**", "robot/**", "truth/**", "episode"))
    received = tmp_path / "plain.jsonl"
    plain = subprocess.Popen([sys.executable, "-c", PLAIN_SUBSCRIBER, endpoint, keys, "90", str(received)],
                             stdout=subprocess.PIPE, text=True)
    can_log_path = tmp_path / "can.log"
    can_log_file = open(can_log_path, "w")
    logger = subprocess.Popen(  # output to a file: a pipe read only at the end could fill and stall the logger
        [sys.executable, "-m", "can.logger", "-i", "protege", "-c", "e2e/tank", "--bus-kwargs", f"router={endpoint}"],
        stdout=can_log_file, stderr=subprocess.STDOUT, text=True, env=_can_logger_env(tmp_path))
    guard = threading.Timer(90.0, lambda: (logger.kill(), plain.kill()))
    guard.start()
    out = StringIO()
    launcher = Launcher(team, tmp_path / "run", echo=out)
    try:
        assert plain.stdout.readline().strip() == "ready"
        assert wait_until(lambda: "Connected to ZenohCanBus" in can_log_path.read_text(), 20), can_log_path.read_text()
        launcher.start()
        result = run_to_end(launcher, 75)
        assert result is not None and result.exit_code == 0, out.getvalue()[-3000:]
        # the sim's last episode event has reached the plain subscriber: so has everything published before it
        assert wait_until(lambda: '"event": "end"' in received.read_text(), 20)
    finally:
        if launcher.children:
            launcher.stop()
        logger.send_signal(signal.SIGINT)
        logger.wait(timeout=10)
        can_log_file.close()
        can_log = can_log_path.read_text()
        plain.send_signal(signal.SIGINT)
        plain.communicate(timeout=10)
        guard.cancel()
        stop_process(router)
    samples = [json.loads(line) for line in received.read_text().splitlines() if line.endswith("}")]
    by_kind: dict[str, list] = {}
    for s in samples:
        assert s["encoding"] == f"application/msgpack;protege.{s['msg']['kind']}/{s['msg']['v']}", s["key"]
        by_kind.setdefault(s["msg"]["kind"], []).append(s)

    # vision: one detection frame per camera frame, fields as docs/protocol.md says, both hats found
    frames = by_kind["detection_frame"]
    assert len(frames) >= 100
    seen = {r["id"] for f in frames for r in f["msg"]["robots"]}
    assert seen == {"twin", "tank"}
    for f in frames[-20:]:
        m = f["msg"]
        assert f["key"] == "protege/e2e/vision/main/detections"
        assert set(m) >= {"v", "kind", "seq", "t_capture", "t_sent", "camera", "robots", "balls"}
        for r in m["robots"]:
            assert set(r) >= {"id", "hat", "x", "y", "theta", "confidence", "px", "py"}
            assert abs(r["x"]) < 1.4 and abs(r["y"]) < 0.8 and -math.pi <= r["theta"] <= math.pi
    poses = {s["msg"]["robot"] for s in by_kind["robot_pose"]}
    assert poses == {"twin", "tank"}

    # both robots moved, one over the IR link, one over CAN (ground truth, as the evaluator sees it)
    truths = [s["msg"] for s in by_kind["truth"]]
    first, last = truths[0], truths[-1]
    for rid in ("twin", "tank"):
        a = next(r for r in first["robots"] if r["id"] == rid)
        b = next(r for r in last["robots"] if r["id"] == rid)
        moved = math.hypot(b["x"] - a["x"], b["y"] - a["y"]) + abs(wrap_angle(b["theta"] - a["theta"]))
        assert moved > 0.05, f"{rid} did not move: {a} -> {b}"
    assert by_kind["ir_packet"] and all(s["key"] == "protege/e2e/robot/twin/ir" for s in by_kind["ir_packet"])
    assert by_kind["can_frame"] and all(s["key"] == "protege/e2e/robot/tank/can" for s in by_kind["can_frame"])
    assert {e["msg"]["event"] for e in by_kind["episode_event"]} >= {"start", "timeout", "end"}

    # python-can's own logger recorded the tank's wheel set-points and its controller's feedback
    ids = {int(m, 16) for m in re.findall(r"ID:\s+([0-9a-f]+)", can_log)}
    assert {0x00D, 0x02D, 0x001, 0x009} <= ids, can_log[-2000:]


def test_launched_team_in_real_time_mode(tmp_path):
    """Wall-clock mode (what hardware runs): no lockstep, epoch timestamps, robots still move."""
    router, endpoint = start_router()
    team = parse_team({
        "team": "e2ereal", "zenoh": {"router": endpoint},
        "clock": {"mode": "real"}, "episodes": {"count": 1, "time_limit": 4.0, "seed": 2},
        "robots": {"twin": {"body": "wheeled", "hat": 1, "adapter": "sim-can", "skill": "random"}},
    })
    received = tmp_path / "plain.jsonl"
    keys = ",".join(f"protege/e2ereal/{k}" for k in ("vision/**", "truth/**"))
    plain = subprocess.Popen([sys.executable, "-c", PLAIN_SUBSCRIBER, endpoint, keys, "60", str(received)],
                             stdout=subprocess.PIPE, text=True)
    out = StringIO()
    launcher = Launcher(team, tmp_path / "run", echo=out)
    t_before = time.time()
    try:
        assert plain.stdout.readline().strip() == "ready"
        launcher.start()
        result = run_to_end(launcher, 45)
        assert result is not None and result.exit_code == 0, out.getvalue()[-3000:]
        t_after = time.time()
    finally:
        if launcher.children:
            launcher.stop()
        plain.send_signal(signal.SIGINT)
        plain.communicate(timeout=10)
        stop_process(router)
    samples = [json.loads(line)["msg"] for line in received.read_text().splitlines() if line.endswith("}")]
    frames = [m for m in samples if m["kind"] == "detection_frame"]
    truths = [m for m in samples if m["kind"] == "truth"]
    # epoch seconds taken during the run (not sim time), in order
    assert len(frames) > 30 and all(t_before <= f["t_capture"] <= t_after for f in frames)
    assert [f["t_capture"] for f in frames] == sorted(f["t_capture"] for f in frames)
    assert any(r["id"] == "twin" for f in frames for r in f["robots"])
    a = next(r for r in truths[0]["robots"] if r["id"] == "twin")
    b = next(r for r in truths[-1]["robots"] if r["id"] == "twin")
    assert math.hypot(b["x"] - a["x"], b["y"] - a["y"]) + abs(wrap_angle(b["theta"] - a["theta"])) > 0.05

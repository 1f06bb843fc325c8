"""The vision node end to end over zenoh: camera frames in, detections and poses out."""

import math
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from protege.runtime.clock import ClockMaster, ClockParams
from protege.runtime.geometry import CameraSpec
from protege.runtime.keys import Keys
from protege.runtime.messages import DetectionFrame, NodeStatus, RobotPose
from protege.runtime.node import Node
from protege.sim.render import Scene, SceneRobot, render
from protege.vision_server.node import parse_hats, run
from protege.vision_server.pipeline import VisionConfig, VisionParams
from protege.vision_server.sources import encode_camera_frame

from conftest import node_env, wait_until

pytestmark = pytest.mark.integration

ROBOTS = (SceneRobot(1, -0.5, 0.2, 0.8, 0.08, 0.12, 0.075), SceneRobot(3, 0.6, -0.3, -2.0, 0.05, 0.06, 0.035),
          SceneRobot(4, 0.1, 0.4, 2.5, 0.08, 0.34, 0.07))
HATS = "r1:1:0.12,r3:3:0.06,r4:4:0.34"


def _frames(n):
    rng = np.random.default_rng(0)
    scene = Scene(ball=(0.3, -0.1), robots=ROBOTS)
    return [render(CameraSpec(), scene, rng) for _ in range(n)]


def _check(det: DetectionFrame):
    by_hat = {r.hat: r for r in det.robots}
    assert set(by_hat) == {1, 3, 4}
    for truth in ROBOTS:
        r = by_hat[truth.hat_id]
        assert r.id == f"r{truth.hat_id}"
        assert math.hypot(r.x - truth.x, r.y - truth.y) < 0.01
        assert abs(math.remainder(r.theta - truth.theta, 2 * math.pi)) < math.radians(3)
    assert len(det.balls) == 1 and math.hypot(det.balls[0].x - 0.3, det.balls[0].y + 0.1) < 0.01


def _junk_counted(status: NodeStatus) -> bool:
    """Two undecodable payloads dropped by the source, one wrong-size frame refused by the pipeline."""
    c = status.counters
    return c.get("frames_dropped", 0) + c.get("frames_skipped", 0) >= 2 and c.get("frames_bad", 0) >= 1


def test_node_process_publishes_detections_and_poses_and_survives_junk(router_endpoint, zenoh_client, tmp_path):
    keys = Keys("visiontest")
    log_path = tmp_path / "vision.log"  # a file, not a pipe: nobody reads a pipe while the node runs
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "protege.vision_server.node", "--team", "visiontest",
                                 "--camera", "main", "--hats", HATS, "--hfov", "70", "--duration", "60"],
                                env=node_env(router_endpoint), stdout=log, stderr=subprocess.STDOUT)
    detections, poses, status = [], [], []
    images = _frames(4)
    try:
        with Node("feeder", keys=keys, zenoh_settings=zenoh_client) as feeder:
            feeder.subscribe(keys.detections("main"), DetectionFrame, lambda m, k: detections.append(m))
            feeder.subscribe(keys.poses(), RobotPose, lambda m, k: poses.append(m))
            feeder.subscribe(keys.status("vision-main"), NodeStatus, lambda m, k: status.append(m))
            alive = []
            feeder.session.liveliness().declare_subscriber(keys.alive("vision-main"), lambda s: alive.append(s),
                                                           history=True)
            assert wait_until(lambda: alive, 20.0), "vision node did not come up"
            key = keys.camera_frame("main")
            raw = feeder.session.declare_publisher(key)
            # the junk must reach the node to be counted: wait until our publisher matches its subscription
            assert wait_until(lambda: raw.matching_status.matching, 10), "the vision node's subscription never matched"
            junk = [b"", b"\x93\x01\x02", encode_camera_frame(np.zeros((48, 64, 3), np.uint8), 0, 0.0, "main").encode()]
            for payload in junk:
                raw.put(payload)
                time.sleep(0.02)
            seq = 100
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not any(d.seq >= 110 for d in detections):
                msg = encode_camera_frame(images[seq % 4], seq, seq / 30.0, "main")
                raw.put(msg.encode())
                seq += 1
                feeder.spin_once(0.05)
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end and not any(_junk_counted(s) for s in status):
                feeder.spin_once(0.05)
            raw.undeclare()
        assert detections, "no detections received"
        for det in detections:
            assert det.camera == "main" and 100 <= det.seq < seq
            assert det.t_capture == pytest.approx(det.seq / 30.0)
            _check(det)
        assert {p.robot for p in poses} == {"r1", "r3", "r4"}
        assert any(_junk_counted(s) for s in status), [s.counters for s in status[-1:]]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=15)
    assert proc.returncode == 0, log_path.read_text(errors="replace")[-2000:]


def test_lockstep_acks_each_tick_after_its_frame(zenoh_client):
    keys = Keys("visionlock")
    config = VisionConfig(team="visionlock", hats=parse_hats(HATS),
                          vision=VisionParams(hfov_deg=70.0, calibration_frames=1, lockstep=True))
    stop = threading.Event()
    result = {}
    worker = threading.Thread(target=lambda: result.update(run(config, zenoh_client, stop=stop)), daemon=True)
    worker.start()
    got: dict[int, DetectionFrame] = {}
    images = _frames(2)
    try:
        with Node("sim", keys=keys, zenoh_settings=zenoh_client) as sim:
            master = ClockMaster(sim, ClockParams(mode="lockstep", dt=1 / 30, ack_timeout=5.0))
            sim.subscribe(keys.detections("main"), DetectionFrame, lambda m, k: got.__setitem__(m.seq, m))
            frames = sim.publisher(keys.camera_frame("main"), type(encode_camera_frame(images[0], 0, 0.0, "main")))
            assert not master.wait_for({"vision-main"}, timeout=20.0)
            for _ in range(6):
                tick = master.publish_tick()
                frames.put(encode_camera_frame(images[tick.tick % 2], tick.tick, tick.t, "main"))
                deadline = time.monotonic() + 5.0
                while not master.ready() and time.monotonic() < deadline:
                    sim.spin_once(0.01)
                assert master.ready() and not master.dropped()
                # the ack came after the frame of this tick was processed and published (tick 0's frame may
                # calibrate the camera instead of publishing)
                if tick.tick > 0:
                    assert wait_until(lambda: (sim.spin_once(0.0), tick.tick in got)[1], 10.0), tick.tick
        # tick 0's frame may calibrate instead of publishing (or miss a subscription still being routed): the
        # ticks after it must each have theirs
        assert sorted(set(got) - {0}) == list(range(1, 6)), sorted(got)
        for seq, det in got.items():
            if seq > 0:
                _check(det)
    finally:
        stop.set()
        worker.join(timeout=10)
    assert not worker.is_alive()

"""`protege vision` on files and over zenoh: loud failures (status, log, exit code), the calibration on its own
key, file timestamps, and the sim's truth saying what each frame could show."""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from protege.runtime.geometry import CameraSpec, PinholeModel
from protege.runtime.keys import Keys
from protege.runtime.messages import CameraCalibration, CameraFrame, DetectionFrame, NodeStatus, Truth
from protege.runtime.node import Node
from protege.runtime.zconfig import client_settings
from protege.sim.render import Renderer, Scene, SceneRobot
from protege.vision_server.calibration import Intrinsics
from protege.vision_server.node import parse_hats, run
from protege.vision_server.pipeline import VisionConfig, VisionParams
from protege.vision_server.sources import encode_camera_frame, write_video

from conftest import node_env, wait_until

pytestmark = pytest.mark.integration

LENS = (-0.25, 0.05, 0.0, 0.0, 0.0)
ROBOTS = (SceneRobot(1, -0.5, 0.2, 0.8, 0.08, 0.12, 0.075), SceneRobot(3, 0.6, -0.3, -2.0, 0.05, 0.06, 0.035))
HATS = "r1:1:0.12:0.08,r3:3:0.06:0.05"


def _frames(spec: CameraSpec, n: int, scene: Scene | None = None) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    renderer = Renderer()
    return [renderer.render(spec, scene or Scene(ball=(0.3, -0.1), robots=ROBOTS), rng) for _ in range(n)]


def _vision(args: list[str], endpoint: str, log_path) -> subprocess.Popen:
    log = open(log_path, "wb")  # a file, not a pipe: nobody reads a pipe while the node runs
    return subprocess.Popen([sys.executable, "-m", "protege.console.cli", "vision", *args],
                            env=node_env(endpoint), stdout=log, stderr=subprocess.STDOUT)


def test_a_file_with_nothing_to_publish_exits_1_with_the_reason(router_endpoint, tmp_path):
    video = tmp_path / "blank.mkv"
    write_video(str(video), [np.full((120, 160, 3), 90, np.uint8)] * 8)
    log_path = tmp_path / "vision.log"
    proc = _vision(["--source", str(video), "--hats", HATS, "--team", "clifail", "--router", router_endpoint],
                   router_endpoint, log_path)
    assert proc.wait(timeout=60) == 1
    text = log_path.read_text(errors="replace")
    assert "ended after 8 frame(s) with none published" in text, text[-2000:]
    assert "field marker" in text  # why: no calibration markers in view


def test_a_video_file_is_served_with_its_lens_its_own_timestamps_and_its_calibration(router_endpoint, tmp_path):
    spec = CameraSpec(dist=LENS)
    model = PinholeModel.from_spec(spec)
    lens_path = tmp_path / "lens.json"
    Intrinsics.from_matrix(model.K.ravel(), LENS, spec.width, spec.height, "test lens").save(lens_path)
    video = tmp_path / "field.mkv"
    write_video(str(video), _frames(spec, 12), fps=20.0)
    keys = Keys("clifile")
    detections: list[DetectionFrame] = []
    calibrations: list[CameraCalibration] = []
    with Node("watcher", keys=keys, zenoh_settings=client_settings(router_endpoint)) as watcher:
        watcher.subscribe(keys.detections("main"), DetectionFrame, lambda m, k: detections.append(m))
        watcher.subscribe(keys.camera_calibration("main"), CameraCalibration, lambda m, k: calibrations.append(m))
        qos: list[tuple] = []  # how each pose was sent: poses must never be dropped silently, nor wait behind frames
        raw = watcher.session.declare_subscriber(keys.poses(), lambda smp: qos.append((smp.congestion_control,
                                                                                      smp.priority)))
        t0 = time.time()
        proc = _vision(["--source", str(video), "--hats", HATS, "--team", "clifile", "--intrinsics", str(lens_path),
                        "--realtime", "--router", router_endpoint], router_endpoint, tmp_path / "vision.log")
        try:
            assert wait_until(lambda: (watcher.spin_once(0.0), proc.poll() is not None)[1], 60)
            watcher.spin(0.5)  # what was sent before the exit is delivered
        finally:
            if proc.poll() is None:
                proc.kill()
        raw.undeclare()
    assert proc.returncode == 0, (tmp_path / "vision.log").read_text(errors="replace")[-2000:]
    assert len(detections) >= 6  # 12 frames, the first 5 calibrate
    assert qos and all(c == zenoh.CongestionControl.BLOCK and p == zenoh.Priority.INTERACTIVE_HIGH for c, p in qos)
    for det in detections:
        by_hat = {r.hat: r for r in det.robots}
        assert set(by_hat) == {1, 3}
        for truth in ROBOTS:
            assert math.hypot(by_hat[truth.hat_id].x - truth.x, by_hat[truth.hat_id].y - truth.y) < 0.005
    # --realtime: frames 1/20 s apart in the file, stamped with the wall time each was due
    steps = np.diff([d.t_capture for d in sorted(detections, key=lambda d: d.seq)])
    assert np.allclose(steps, 0.05, atol=1e-3)
    assert abs(detections[0].t_capture - t0) < 30
    assert calibrations, "no calibration on camera/main/calibration"
    cal = calibrations[0]
    assert cal.dist[:2] == pytest.approx(LENS[:2]) and cal.K[0] == pytest.approx(model.K[0, 0])
    assert np.linalg.norm(np.array(cal.position) - model.centre) < 0.01
    assert cal.reprojection_error_px < 1.0 and cal.changes == 1 and cal.intrinsics_source == "test lens"


def test_an_uncalibrated_server_says_why_on_its_status_and_in_its_log(zenoh_client, caplog):
    """A wide lens nobody measured: the start-up calibration fails, and the server says so, repeatedly."""
    keys = Keys("cliuncal")
    config = VisionConfig(team="cliuncal", hats=parse_hats(HATS),
                          vision=VisionParams(hfov_deg=70.0, calibration_frames=2, uncalibrated_log_period=0.2))
    stop = threading.Event()
    worker = threading.Thread(target=lambda: run(config, zenoh_client, stop=stop), daemon=True)
    statuses: list[NodeStatus] = []
    images = _frames(CameraSpec(dist=LENS), 2)
    caplog.set_level(logging.WARNING, logger="protege.vision")
    worker.start()
    try:
        with Node("camera", keys=keys, zenoh_settings=zenoh_client) as cam:
            cam.subscribe(keys.status("vision-main"), NodeStatus, lambda m, k: statuses.append(m))
            pub = cam.publisher(keys.camera_frame("main"), CameraFrame)
            seq = 0

            def uncalibrated() -> bool:
                nonlocal seq
                pub.put(encode_camera_frame(images[seq % 2], seq, seq / 30.0, "main"))
                seq += 1
                cam.spin_once(0.05)
                return any(s.state == "uncalibrated" for s in statuses)

            assert wait_until(uncalibrated, 30), [(s.state, s.detail) for s in statuses[-3:]]
            status = next(s for s in statuses if s.state == "uncalibrated")
            assert "reprojection error" in status.detail and "calibrate-intrinsics" in status.detail
            assert wait_until(lambda: sum("uncalibrated, publishing nothing" in r.getMessage()
                                          for r in caplog.records) >= 2, 10)  # said again, not once
    finally:
        stop.set()
        worker.join(timeout=10)
    assert not worker.is_alive()


def test_the_sims_truth_says_which_hats_and_whether_the_ball_each_frame_could_show(router):
    from protege.sim.config import SimConfig
    from protege.sim.node import SimNode

    keys = Keys("clitruth")
    config = SimConfig.from_dict({
        "team": "clitruth",
        "robots": {"a": {"body": "wheeled", "hat": 1, "start": [-0.4, 0.1, 0.0]},
                   "b": {"body": "tank", "hat": 2, "start": [0.3, -0.2, 1.0]}},
        "cameras": {"main": {"width": 640, "height": 360}},
        "sim": {"ball_start": [0.0, 0.3]},
    })
    truths: list[Truth] = []
    with Node("sim", keys=keys, zenoh_settings=client_settings(router)) as node, \
            Node("evaluator", keys=keys, zenoh_settings=client_settings(router)) as evaluator:
        evaluator.subscribe(keys.truth("world"), Truth, lambda m, k: truths.append(m))
        sim = SimNode(config, node)
        try:
            sim.start_episode()
            assert wait_until(lambda: (sim.publish_state(), evaluator.spin_once(0.05), bool(truths))[2], 20)
        finally:
            sim.close()
    view = truths[0].views[0]
    assert view.camera == "main" and view.seq >= 0
    scene = sim.world.scene()
    expected = Renderer().visible_hats(CameraSpec(name="main", width=640, height=360), scene)
    assert view.hats == sorted(h for h, ok in expected.items() if ok) == [1, 2]
    assert view.ball is True

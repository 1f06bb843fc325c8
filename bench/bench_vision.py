"""Vision benchmark: accuracy, speed and end-to-end latency of the hat and ball detector.

Five robots (two wheeled, two tanks, one humanoid: hat heights 0.12/0.06/0.34 m)
drive around the field; the sim camera renders every frame and the detector
measures it. Reported: detection ms/frame and frames/s on one core, detection
rate of the hats that are wholly in view and unoccluded, position error (ours
and a ground-plane homography's), heading error, ball error, and the latency
from publishing a camera frame on zenoh to receiving its DetectionFrame in
another process (the vision node runs as a subprocess; loopback router).

    .venv/bin/python bench/bench_vision.py [--quick] [--frames N] [--camera default|low]
        [--set FIELD=VALUE ...]   (DetectorParams overrides, e.g. --set track=false --set full_search_every=5)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from protege.runtime.geometry import DEFAULT_FIELD, CameraSpec, wrap_angle
from protege.runtime.keys import Keys
from protege.runtime.messages import DetectionFrame
from protege.runtime.zconfig import ROUTER_ENV, open_session, router_settings
from protege.sim.render import Renderer, RenderParams, Scene, SceneRobot
from protege.vision_server.calibration import calibrate_from_frames
from protege.vision_server.detect import Detector, DetectorParams
from protege.vision_server.sources import encode_camera_frame

ROOT = Path(__file__).resolve().parents[1]
# (name, hat_id, hat_size, hat_height, body_radius, speed m/s)
ROBOTS = [("twin", 1, 0.08, 0.12, 0.075, 0.15), ("imitator", 2, 0.08, 0.12, 0.075, 0.15),
          ("tank", 3, 0.05, 0.06, 0.035, 0.09), ("tank2", 5, 0.05, 0.06, 0.035, 0.09),
          ("sapien", 4, 0.08, 0.34, 0.07, 0.08)]
CAMERAS = {"default": CameraSpec(), "low": CameraSpec(position=(0.0, -2.0, 1.9), target=(0.0, 0.05, 0.0))}
DT = 1.0 / 30.0


class Motion:
    """Robots wander: forward speed and turn rate change now and then; walls turn them back."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        f = DEFAULT_FIELD
        self.state = []
        for i, (_n, _id, _s, _h, r, v) in enumerate(ROBOTS):
            x = -1.0 + 0.5 * i
            self.state.append([x, rng.uniform(-0.5, 0.5), rng.uniform(-math.pi, math.pi), v, 0.0])
        self.ball = [0.0, 0.0, 0.3, 0.2]
        self.limits = (f.half_length - 0.1, f.half_width - 0.1)

    def step(self) -> Scene:
        hx, hy = self.limits
        for s, spec in zip(self.state, ROBOTS):
            if self.rng.random() < 0.05:
                s[4] = self.rng.uniform(-2.0, 2.0)
            s[2] = wrap_angle(s[2] + s[4] * DT)
            s[0] += spec[5] * math.cos(s[2]) * DT
            s[1] += spec[5] * math.sin(s[2]) * DT
            if abs(s[0]) > hx or abs(s[1]) > hy:
                s[0], s[1] = max(-hx, min(hx, s[0])), max(-hy, min(hy, s[1]))
                s[2] = wrap_angle(math.atan2(-s[1], -s[0]) + self.rng.uniform(-0.5, 0.5))
        b = self.ball
        b[0] += b[2] * DT
        b[1] += b[3] * DT
        if abs(b[0]) > hx:
            b[2] = -b[2]
        if abs(b[1]) > hy:
            b[3] = -b[3]
        robots = tuple(SceneRobot(spec[1], s[0], s[1], s[2], spec[2], spec[3], spec[4])
                       for s, spec in zip(self.state, ROBOTS))
        return Scene(ball=(b[0], b[1]), robots=robots)


def detector_overrides(items: list[str]) -> dict:
    """FIELD=VALUE strings (VALUE as JSON, else a string) for DetectorParams; unknown fields are refused."""
    known = set(DetectorParams.__dataclass_fields__)
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in known:
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(known))}")
        try:
            out[name] = json.loads(value)
        except json.JSONDecodeError:
            out[name] = value
    return out


def accuracy(camera: CameraSpec, frames: int, seed: int, overrides: dict | None = None) -> tuple[dict, object]:
    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed)
    renderer = Renderer()
    calibration = calibrate_from_frames([renderer.render(camera, Scene(), rng) for _ in range(5)], camera.name,
                                        hfov_deg=camera.hfov_deg)
    params = DetectorParams(**(overrides or {}))
    detector = Detector(calibration, {r[1]: (r[0], r[3], r[2]) for r in ROBOTS}, params)
    motion = Motion(rng)
    times, cpu, pos, ground, head, ball = [], [], [], [], [], []
    visible = found = false_ids = ball_visible = ball_found = 0
    for _ in range(frames):
        scene = motion.step()
        img = renderer.render(camera, scene, rng, RenderParams())
        vis = renderer.visible_hats(camera, scene)
        t0, c0 = time.perf_counter(), time.thread_time()
        robots, balls = detector.detect(img)
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        got = {r.hat_id: r for r in robots}
        false_ids += sum(1 for r in robots if r.hat_id not in vis)
        for truth in scene.robots:
            d = got.get(truth.hat_id)
            if vis[truth.hat_id]:
                visible += 1
                found += d is not None
            if d is not None:
                pos.append(math.hypot(d.x - truth.x, d.y - truth.y))
                ground.append(math.hypot(d.x_ground - truth.x, d.y_ground - truth.y))
                head.append(abs(math.degrees(wrap_angle(d.theta - truth.theta))))
        if renderer.ball_visible(camera, scene):
            ball_visible += 1
            ball_found += bool(balls)
        if balls:
            ball.append(math.hypot(balls[0].x - scene.ball[0], balls[0].y - scene.ball[1]))
    ms, cpu_ms = np.array(times) * 1000, np.array(cpu) * 1000
    pos_mm, ground_mm, ball_mm = np.array(pos) * 1000, np.array(ground) * 1000, np.array(ball) * 1000
    return {
        "frames": frames,
        "calibration_error_px": round(calibration.reprojection_error_px, 3),
        "detect_ms_mean": round(float(ms.mean()), 2), "detect_ms_p99": round(float(np.percentile(ms, 99)), 2),
        "fps_one_core": round(float(1000.0 / ms.mean()), 1),
        "detect_cpu_ms_mean": round(float(cpu_ms.mean()), 2),
        "detect_cpu_ms_p99": round(float(np.percentile(cpu_ms, 99)), 2),
        "detection_rate": round(found / max(visible, 1), 5), "visible_hats": visible, "false_ids": false_ids,
        "pos_err_mm_median": round(float(np.median(pos_mm)), 2), "pos_err_mm_p95": round(float(np.percentile(pos_mm, 95)), 2),
        "pos_err_mm_max": round(float(pos_mm.max()), 2),
        "ground_plane_err_mm_median": round(float(np.median(ground_mm)), 1),
        "ground_plane_err_mm_p95": round(float(np.percentile(ground_mm, 95)), 1),
        "heading_err_deg_median": round(float(np.median(head)), 3),
        "heading_err_deg_p95": round(float(np.percentile(head, 95)), 3),
        "ball_rate": round(ball_found / max(ball_visible, 1), 4), "ball_visible_frames": ball_visible, "ball_err_mm_median": round(float(np.median(ball_mm)), 2),
        "ball_err_mm_p95": round(float(np.percentile(ball_mm, 95)), 2),
        "tracking": params.track, "full_searches": detector.stats["full_searches"],
        "forced_full_searches": detector.stats["forced_full_searches"],
        "ball_full_searches": detector.stats["ball_full_searches"],
    }, calibration


def latency(camera: CameraSpec, calibration, frames: int, seed: int, node_threads: int = 1,
            overrides: dict | None = None) -> dict:
    """Publish frames at 30 fps; the vision node (another process) detects; we time the round trip."""
    rng = np.random.default_rng(seed + 1)
    renderer = Renderer()
    motion = Motion(rng)
    pool = [encode_camera_frame(renderer.render(camera, motion.step(), rng), 0, 0.0, camera.name) for _ in range(60)]
    team = "benchvision"
    keys = Keys(team)
    settings = router_settings()
    with tempfile.TemporaryDirectory() as tmp, open_session(settings) as session:
        cal_path = os.path.join(tmp, "cal.json")
        calibration.save(cal_path)
        env = dict(os.environ, **{ROUTER_ENV: settings.listen[0], "PROTEGE_LOG_LEVEL": "WARNING"})
        hats = ",".join(f"{r[0]}:{r[1]}:{r[3]}:{r[2]}" for r in ROBOTS)
        config_path = os.path.join(tmp, "vision.json")
        Path(config_path).write_text(json.dumps({"vision": {"cv_threads": node_threads},
                                                 "detector": overrides or {}}))
        proc = subprocess.Popen([sys.executable, "-m", "protege.vision_server.node", "--config", config_path,
                                 "--team", team, "--camera", camera.name, "--hats", hats, "--calibration", cal_path],
                                env=env, cwd=str(ROOT))
        sent: dict[int, float] = {}
        received: dict[int, float] = {}
        lock = threading.Lock()

        def on_det(sample) -> None:
            t = time.perf_counter()
            try:
                det = DetectionFrame.decode(sample.payload.to_bytes())
            except Exception:
                return
            with lock:
                received[det.seq] = t

        sub = session.declare_subscriber(keys.detections(camera.name), on_det)
        pub = session.declare_publisher(keys.camera_frame(camera.name))
        try:
            # warm up until the node answers
            deadline = time.monotonic() + 30
            seq = 0
            while time.monotonic() < deadline:
                msg = pool[0]
                msg.seq, msg.t_capture = seq, seq * DT
                pub.put(msg.encode())
                seq += 1
                time.sleep(0.1)
                with lock:
                    if received:
                        break
            if not received:
                raise RuntimeError("the vision node never answered")
            time.sleep(0.3)
            start_seq = seq + 1000
            t_next = time.perf_counter()
            for i in range(frames):
                msg = pool[i % len(pool)]
                msg.seq, msg.t_capture = start_seq + i, (start_seq + i) * DT
                payload = msg.encode()
                now = time.perf_counter()
                if now < t_next:
                    time.sleep(t_next - now)
                sent[msg.seq] = time.perf_counter()
                pub.put(payload)
                t_next += DT
            time.sleep(0.5)
        finally:
            sub.undeclare()
            pub.undeclare()
            proc.terminate()
            proc.wait(timeout=10)
    with lock:
        lat = np.array([(received[s] - t) * 1000 for s, t in sent.items() if s in received])
    return {"latency_frames": frames, "latency_received": int(len(lat)),
            "latency_ms_p50": round(float(np.percentile(lat, 50)), 2) if len(lat) else None,
            "latency_ms_p99": round(float(np.percentile(lat, 99)), 2) if len(lat) else None,
            "latency_ms_max": round(float(lat.max()), 2) if len(lat) else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a few hundred frames")
    ap.add_argument("--frames", type=int, help="frames for the accuracy run (default 3000, quick 300)")
    ap.add_argument("--latency-frames", type=int, help="frames for the latency run (default 1500, quick 300)")
    ap.add_argument("--camera", choices=sorted(CAMERAS), default="default")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--node-threads", type=int, default=1, help="OpenCV threads of the vision node (0 = default)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a DetectorParams field (repeatable), e.g. track=false")
    a = ap.parse_args(argv)
    overrides = detector_overrides(a.set)
    frames = a.frames or (300 if a.quick else 3000)
    lat_frames = a.latency_frames or (300 if a.quick else 1500)
    camera = CAMERAS[a.camera]
    acc, calibration = accuracy(camera, frames, a.seed, overrides)
    lat = latency(camera, calibration, lat_frames, a.seed, a.node_threads, overrides)
    out = {"bench": "vision", "camera": a.camera, "node_threads": a.node_threads, "detector_overrides": overrides,
           **acc, **lat}
    rows = [
        ("camera", f"{a.camera} {camera.width}x{camera.height} at {camera.position}"),
        ("calibration reprojection error", f"{acc['calibration_error_px']} px"),
        ("detection time (1 core)", f"{acc['detect_ms_mean']} ms mean, {acc['detect_ms_p99']} ms p99"),
        ("detection CPU time (this thread)", f"{acc['detect_cpu_ms_mean']} ms mean, {acc['detect_cpu_ms_p99']} ms p99"),
        ("frames/s (1 core)", f"{acc['fps_one_core']}"),
        ("whole-image searches", f"{acc['full_searches']} of {frames} frames ({acc['forced_full_searches']} forced "
                                 f"by a lost hat), ball {acc['ball_full_searches']}" if acc["tracking"] else "every frame"),
        ("detection rate of visible hats", f"{acc['detection_rate'] * 100:.2f} % of {acc['visible_hats']}"),
        ("hats reported that are not there", f"{acc['false_ids']}"),
        ("position error (hat height)", f"{acc['pos_err_mm_median']} mm median, {acc['pos_err_mm_p95']} mm p95, "
                                        f"{acc['pos_err_mm_max']} mm max"),
        ("position error (ground homography)", f"{acc['ground_plane_err_mm_median']} mm median, "
                                               f"{acc['ground_plane_err_mm_p95']} mm p95"),
        ("heading error", f"{acc['heading_err_deg_median']} deg median, {acc['heading_err_deg_p95']} deg p95"),
        ("ball", f"found in {acc['ball_rate'] * 100:.2f} % of {acc['ball_visible_frames']} frames where visible, "
                 f"{acc['ball_err_mm_median']} mm median, "
                 f"{acc['ball_err_mm_p95']} mm p95"),
        ("latency publish -> detection", f"{lat['latency_ms_p50']} ms p50, {lat['latency_ms_p99']} ms p99, "
                                         f"max {lat['latency_ms_max']} ({lat['latency_received']}/{lat_frames} frames)"),
    ]
    w = max(len(r[0]) for r in rows)
    print(f"vision benchmark: {frames} frames, 5 robots moving")
    for k, v in rows:
        print(f"  {k:<{w}}  {v}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

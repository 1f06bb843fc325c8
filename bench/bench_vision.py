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
    .venv/bin/python bench/bench_vision.py --conditions [--frames 300] [--only NAME,...]
        (one row per real-camera condition beside the clean one: lens distortion with the lens known,
         blur, camera shake, body motion during the exposure, a native 640x480 camera, pixel noise, low
         light, and the ball close to a robot; hats found per body, errors, ms/frame, calibration)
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
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from protege.runtime.geometry import DEFAULT_FIELD, CameraSpec, wrap_angle
from protege.runtime.keys import Keys
from protege.runtime.messages import DetectionFrame
from protege.runtime.zconfig import ROUTER_ENV, open_session
from protege.runtime.geometry import PinholeModel
from protege.sim.render import Renderer, RenderParams, Scene, SceneRobot, random_scene
from protege.vision_server.calibration import CalibrationError, Intrinsics, calibrate_from_frames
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
        vel = []
        for s, spec in zip(self.state, ROBOTS):
            if self.rng.random() < 0.05:
                s[4] = self.rng.uniform(-2.0, 2.0)
            s[2] = wrap_angle(s[2] + s[4] * DT)
            s[0] += spec[5] * math.cos(s[2]) * DT
            s[1] += spec[5] * math.sin(s[2]) * DT
            if abs(s[0]) > hx or abs(s[1]) > hy:
                s[0], s[1] = max(-hx, min(hx, s[0])), max(-hy, min(hy, s[1]))
                s[2] = wrap_angle(math.atan2(-s[1], -s[0]) + self.rng.uniform(-0.5, 0.5))
            vel.append((spec[5] * math.cos(s[2]), spec[5] * math.sin(s[2]), s[4]))
        b = self.ball
        b[0] += b[2] * DT
        b[1] += b[3] * DT
        if abs(b[0]) > hx:
            b[2] = -b[2]
        if abs(b[1]) > hy:
            b[3] = -b[3]
        robots = tuple(SceneRobot(spec[1], s[0], s[1], s[2], spec[2], spec[3], spec[4], vx=v[0], vy=v[1], omega=v[2])
                       for s, spec, v in zip(self.state, ROBOTS, vel))
        return Scene(ball=(b[0], b[1]), robots=robots, ball_velocity=(b[2], b[3]))


def detector_overrides(items: list[str]) -> dict:
    """FIELD=VALUE strings (VALUE as JSON, else a string) for DetectorParams, nested tables dotted
    (fit.enabled=false, markers.threshold_constant_per_noise=0); unknown fields are refused."""
    out: dict = {}
    for item in items:
        name, sep, value = item.partition("=")
        parts = name.split(".")
        cls, table = DetectorParams, out
        for i, part in enumerate(parts):
            known = cls.__dataclass_fields__
            if not sep or part not in known:
                raise SystemExit(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(known))}")
            if i < len(parts) - 1:
                cls = known[part].type if isinstance(known[part].type, type) else type(getattr(cls(), part))
                table = table.setdefault(part, {})
        try:
            table[parts[-1]] = json.loads(value)
        except json.JSONDecodeError:
            table[parts[-1]] = value
    return out


def detector_params(overrides: dict | None) -> DetectorParams:
    from protege.runtime.config import build_params

    return build_params(DetectorParams, overrides or {}, "detector")


def accuracy(camera: CameraSpec, frames: int, seed: int, overrides: dict | None = None) -> tuple[dict, object]:
    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed)
    renderer = Renderer()
    calibration = calibrate_from_frames([renderer.render(camera, Scene(), rng) for _ in range(5)], camera.name,
                                        hfov_deg=camera.hfov_deg)
    params = detector_params(overrides)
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


#: How camera frames reach the vision server (the --latency table's rows).
TRANSPORTS = {
    "tcp": "bgr8 over the router, zenoh shared memory off (what two hosts get)",
    "shm": "bgr8, zenoh 1.x default: large puts go through a 16 MB shared-memory pool",
    "shm-64MB": "bgr8, shared-memory pool of 64 MB (frames not dropped for want of pool)",
    "jpeg": "JPEG q90 (encode + decode counted), shared memory on",
    "inproc": "the vision server in the camera driver's process: no frame transport",
}


def _zenoh_json(mode: str, transport: str, endpoint: str) -> dict:
    shm = {"enabled": transport != "tcp"}
    if transport == "shm-64MB":
        shm["transport_optimization"] = {"enabled": True, "pool_size": 64 * 1024 * 1024}
    conf = {"mode": mode, "scouting": {"multicast": {"enabled": False}}, "transport": {"shared_memory": shm}}
    conf["listen" if mode == "router" else "connect"] = {"endpoints": [endpoint]}
    return conf


def latency(camera: CameraSpec, calibration, frames: int, seed: int, node_threads: int = 1,
            overrides: dict | None = None, transport: str = "shm") -> dict:
    """Frames at 30 fps to a vision server; time from handing over a frame (before any encoding) to its
    DetectionFrame arriving here. The server is another process (`inproc`: a thread of this one, fed directly)."""
    from protege.runtime.zconfig import ZenohSettings, free_port, tcp_endpoint
    from protege.vision_server.pipeline import HatSpec, VisionConfig, VisionParams, VisionPipeline
    from protege.vision_server.sources import Frame

    if transport not in TRANSPORTS:
        raise SystemExit(f"--transport {transport!r}: one of {', '.join(TRANSPORTS)}")
    rng = np.random.default_rng(seed + 1)
    renderer = Renderer()
    motion = Motion(rng)
    images = [renderer.render(camera, motion.step(), rng) for _ in range(60)]
    # played forward and back (0..59, 58..1, 0..): the robots turn round at the ends instead of jumping back to
    # where they were 2 s before, which no camera sees and which costs a tracker a whole-image search each time
    images += images[-2:0:-1]
    fmt = "jpeg" if transport == "jpeg" else "bgr8"
    team = "benchvision"
    keys = Keys(team)
    endpoint = tcp_endpoint(free_port())
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for mode in ("router", "client"):
            paths[mode] = os.path.join(tmp, f"{mode}.json5")
            Path(paths[mode]).write_text(json.dumps(_zenoh_json(mode, transport, endpoint)))
        router = open_session(ZenohSettings(mode="router", config_file=paths["router"]))
        session = open_session(ZenohSettings(config_file=paths["client"]))
        cal_path = os.path.join(tmp, "cal.json")
        calibration.save(cal_path)
        hats = ",".join(f"{r[0]}:{r[1]}:{r[3]}:{r[2]}" for r in ROBOTS)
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
        proc = None
        inproc_queue: list = []
        inproc_cond = threading.Condition()
        stop = threading.Event()
        worker = None
        try:
            if transport == "inproc":
                config = VisionConfig(team=team, hats=tuple(HatSpec(r[0], r[1], r[3], r[2]) for r in ROBOTS),
                                      vision=VisionParams(calibration=cal_path, cv_threads=node_threads),
                                      detector=detector_params(overrides))
                pipeline = VisionPipeline(config)
                det_pub = session.declare_publisher(keys.detections(camera.name), express=True)

                def serve() -> None:  # the camera driver's own thread: frames in memory, detections out on zenoh
                    while not stop.is_set():
                        with inproc_cond:
                            while not inproc_queue and not stop.is_set():
                                inproc_cond.wait(0.1)
                            if stop.is_set():
                                return
                            frame = inproc_queue.pop()
                            inproc_queue.clear()  # newest first, as the zenoh source does
                        out = pipeline.process(frame)
                        if out is not None:
                            det_pub.put(out[0].encode())

                worker = threading.Thread(target=serve, daemon=True)
                worker.start()

                def hand_over(seq: int, image: np.ndarray) -> None:
                    with inproc_cond:
                        inproc_queue.append(Frame(seq, seq * DT, image, camera.name))
                        inproc_cond.notify()
            else:
                env = dict(os.environ, PROTEGE_LOG_LEVEL="WARNING")
                env.pop(ROUTER_ENV, None)
                config_path = os.path.join(tmp, "vision.json")
                Path(config_path).write_text(json.dumps({"vision": {"cv_threads": node_threads},
                                                         "detector": overrides or {}}))
                proc = subprocess.Popen([sys.executable, "-m", "protege.vision_server.node", "--config", config_path,
                                         "--team", team, "--camera", camera.name, "--hats", hats, "--calibration",
                                         cal_path, "--zenoh-config", paths["client"]], env=env, cwd=str(ROOT))
                pub = session.declare_publisher(keys.camera_frame(camera.name))

                def hand_over(seq: int, image: np.ndarray) -> None:
                    pub.put(encode_camera_frame(image, seq, seq * DT, camera.name, fmt, jpeg_quality=90).encode())

            # warm up until the server answers
            deadline = time.monotonic() + 60
            seq = 0
            while time.monotonic() < deadline:
                hand_over(seq, images[0])
                seq += 1
                time.sleep(0.1)
                with lock:
                    if received:
                        break
            if not received:
                raise RuntimeError("the vision server never answered")
            time.sleep(0.3)
            start_seq = seq + 1000
            cpu0 = _server_cpu(proc)
            t_next = time.perf_counter()
            for i in range(frames):
                now = time.perf_counter()
                if now < t_next:
                    time.sleep(t_next - now)
                sent[start_seq + i] = time.perf_counter()
                hand_over(start_seq + i, images[i % len(images)])
                t_next += DT
            time.sleep(0.5)
            cpu = _server_cpu(proc) - cpu0
        finally:
            stop.set()
            if worker is not None:
                worker.join(timeout=5)
            sub.undeclare()
            if proc is not None:
                proc.terminate()
                proc.wait(timeout=10)
            session.close()
            router.close()
    with lock:
        lat = np.array([(received[s] - t) * 1000 for s, t in sent.items() if s in received])
    return {"transport": transport, "latency_frames": frames, "latency_received": int(len(lat)),
            "server_cpu_ms_per_frame": round(1000 * cpu / max(len(lat), 1), 2) if proc is not None else None,
            "latency_ms_p50": round(float(np.percentile(lat, 50)), 2) if len(lat) else None,
            "latency_ms_p99": round(float(np.percentile(lat, 99)), 2) if len(lat) else None,
            "latency_ms_max": round(float(lat.max()), 2) if len(lat) else None}


def _server_cpu(proc: subprocess.Popen | None) -> float:
    """CPU seconds the vision server's process has used (user + system; 0 when it is a thread of this one).

    Beside a latency it says what the latency is made of: on a busy machine the wait for a core, not the work."""
    if proc is None:
        return 0.0
    fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pose_delivery(setting: str, frames: int = 300) -> dict:
    """Six robots' poses and one camera's frames on one link to a subscriber too slow for the frames
    (a `protege spy` decoding everything): how many poses arrive with zenoh's default (drop, data priority)
    and with what the vision server uses (block, interactive_high). Shared memory off: the link congests."""
    import zenoh

    from protege.runtime.zconfig import build_config, client_settings, router_settings

    rs = router_settings()
    settings = client_settings(rs.listen[0])
    router = zenoh.open(build_config(rs))
    sessions = []
    for _ in range(2):
        conf = build_config(settings)
        conf.insert_json5("transport/shared_memory/enabled", "false")
        sessions.append(zenoh.open(conf))
    pubs, subs = sessions
    got = {"pose": 0, "frame": 0}

    def on_sample(sample) -> None:
        if str(sample.key_expr).endswith("/frame"):
            got["frame"] += 1
            time.sleep(0.045)  # slower than 30 fps: the router's queue to this subscriber fills
        else:
            got["pose"] += 1

    sub = subs.declare_subscriber("benchposes/**", on_sample)
    kw = {} if setting == "drop" else {"congestion_control": zenoh.CongestionControl.BLOCK,
                                       "priority": zenoh.Priority.INTERACTIVE_HIGH}
    frame_pub = pubs.declare_publisher("benchposes/camera/main/frame", express=True)
    pose_pubs = [pubs.declare_publisher(f"benchposes/robot/r{i}/pose", express=True, **kw) for i in range(6)]
    time.sleep(0.5)
    frame, pose = bytes(1280 * 720 * 3), bytes(120)
    sent = 0
    t_next = time.perf_counter()
    for _ in range(frames):
        frame_pub.put(frame)
        for p in pose_pubs:
            p.put(pose)
            sent += 1
        t_next += DT
        delay = t_next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    deadline = time.monotonic() + 10
    while got["pose"] < sent and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)
    sub.undeclare()
    for sess in (pubs, subs, router):
        sess.close()
    return {"setting": setting, "poses_sent": sent, "poses_received": got["pose"],
            "pose_loss": round(1 - got["pose"] / sent, 4), "frames_received": got["frame"], "frames_sent": frames}


def print_latency(rows: list[dict], camera: CameraSpec) -> None:
    print(f"frame latency, hand-over -> DetectionFrame received, {camera.width}x{camera.height} frames at 30 fps "
          f"(loopback router, vision server on 1 OpenCV thread):")
    w = max(len(t) for t in TRANSPORTS)
    print(f"  {'transport':<{w}}  {'p50 ms':>7}  {'p99 ms':>7}  {'max ms':>7}  {'received':>9}  {'CPU ms':>6}  how")
    for r in rows:
        print(f"  {r['transport']:<{w}}  {r['latency_ms_p50']!s:>7}  {r['latency_ms_p99']!s:>7}  "
              f"{r['latency_ms_max']!s:>7}  {r['latency_received']:>4}/{r['latency_frames']:<4}  "
              f"{r['server_cpu_ms_per_frame'] if r['server_cpu_ms_per_frame'] is not None else '-'!s:>6}  "
              f"{TRANSPORTS[r['transport']]}")
    print("  (CPU ms: the vision server process' mean CPU per frame, zenoh's threads included; a latency above it is "
          "transport and the wait for a core)")


# ------------------------------------------------------------------ real-camera conditions

BODY_OF = {1: "wheeled", 2: "wheeled", 3: "tank", 5: "tank", 4: "humanoid"}


@dataclass(frozen=True)
class Condition:
    """One way a real camera differs from the clean sim camera (a row of the --conditions table)."""

    name: str
    camera: CameraSpec = CameraSpec()
    render: RenderParams = RenderParams()
    lens_known: bool = True  # calibration is given the camera's K and dist (what calibrate-intrinsics measures)
    scenes: str = "motion"  # "motion": five robots wander | "ball_near": the ball 0.15 m or closer to a robot


CONDITIONS = (
    Condition("clean"),
    Condition("lens k1=-0.25", CameraSpec(dist=(-0.25, 0.0, 0.0, 0.0, 0.0))),
    Condition("lens k1=+0.10", CameraSpec(dist=(0.10, 0.0, 0.0, 0.0, 0.0))),
    Condition("gaussian blur 2px", render=RenderParams(blur_sigma=2.0)),
    Condition("shake 5px", render=RenderParams(shake_px=5.0, shake_angle_deg=30.0)),
    Condition("body motion 1/10s", render=RenderParams(exposure_s=0.1)),
    Condition("defocus r=2px", render=RenderParams(defocus_radius_px=2.0)),
    Condition("native 640x480", CameraSpec(width=640, height=480)),
    Condition("noise sigma=10", render=RenderParams(noise_sigma=10.0)),
    Condition("low light gain 4", render=RenderParams(noise_sigma=6.0, shot_noise=4.0)),
    Condition("ball near a robot", scenes="ball_near"),
)


def _ball_near_scene(rng: np.random.Generator) -> Scene:
    """Five robots at random, the ball 0.15 m or closer (centre to centre) to one of them."""
    bodies = [(r[1], r[2], r[3], r[4]) for r in ROBOTS]
    for _ in range(100):
        scene = random_scene(rng, bodies, ball=False)
        host = scene.robots[int(rng.integers(len(scene.robots)))]
        d = rng.uniform(host.body_radius + DEFAULT_FIELD.ball_radius + 0.005, 0.15)
        a = rng.uniform(-math.pi, math.pi)
        bx, by = host.x + d * math.cos(a), host.y + d * math.sin(a)
        clear = all(math.hypot(bx - r.x, by - r.y) > r.body_radius + DEFAULT_FIELD.ball_radius + 0.003
                    for r in scene.robots)
        if clear and DEFAULT_FIELD.inside(bx, by, margin=0.03):
            return Scene(ball=(bx, by), robots=scene.robots)
    raise RuntimeError("could not place the ball near a robot")


def run_condition(cond: Condition, frames: int, seed: int, overrides: dict | None = None) -> dict:
    """Calibrate (with the lens known, as a user who ran calibrate-intrinsics would) and detect `frames` frames."""
    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed)
    renderer = Renderer()
    cam = cond.camera
    model = PinholeModel.from_spec(cam)
    row: dict = {"condition": cond.name, "frames": frames}
    empty = [renderer.render(cam, Scene(), rng, cond.render) for _ in range(5)]
    if model.dist is not None:  # what happens without the lens: the "refused"
        try:
            plain = calibrate_from_frames(empty, cam.name, hfov_deg=cam.hfov_deg)
            row["pinhole_calibration"] = f"ok ({plain.reprojection_error_px:.2f} px)"
        except CalibrationError as exc:
            row["pinhole_calibration"] = f"refused ({str(exc).split(':')[0]})"
    lens = Intrinsics.from_matrix(model.K.ravel(), list(cam.distortion()), cam.width, cam.height, "known") \
        if cond.lens_known else None
    try:
        calibration = calibrate_from_frames(empty, cam.name, intrinsics=lens, hfov_deg=cam.hfov_deg)
    except CalibrationError as exc:
        row.update(calibration="refused", calibration_reason=str(exc))
        return row
    row["calibration"] = f"ok ({calibration.reprojection_error_px:.2f} px)"
    row["calibration_error_px"] = round(calibration.reprojection_error_px, 3)
    detector = Detector(calibration, {r[1]: (r[0], r[3], r[2]) for r in ROBOTS}, detector_params(overrides))
    motion = Motion(rng) if cond.scenes == "motion" else None
    times, cpu, pos, head, ball_err = [], [], [], [], []
    visible: dict[str, int] = {}
    found: dict[str, int] = {}
    ball_vis = ball_found = false_ids = wrong = ball_in_view = ball_in_view_found = 0
    ball_near_err = []
    for _ in range(frames):
        scene = motion.step() if motion is not None else _ball_near_scene(rng)
        img = renderer.render(cam, scene, rng, cond.render)
        vis = renderer.visible_hats(cam, scene, params=cond.render)
        t0, c0 = time.perf_counter(), time.thread_time()
        robots, balls = detector.detect(img)
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        got = {r.hat_id: r for r in robots}
        false_ids += sum(1 for r in robots if not vis.get(r.hat_id, False))
        truth_at = {t.hat_id: t for t in scene.robots}
        # reported where that robot is not (5 cm off): a wrong id or an invented hat
        wrong += sum(1 for r in robots if r.hat_id not in truth_at
                     or math.hypot(r.x - truth_at[r.hat_id].x, r.y - truth_at[r.hat_id].y) > 0.05)
        for truth in scene.robots:
            body = BODY_OF[truth.hat_id]
            d = got.get(truth.hat_id)
            if vis[truth.hat_id]:
                visible[body] = visible.get(body, 0) + 1
                found[body] = found.get(body, 0) + (d is not None)
            if d is not None:
                pos.append(math.hypot(d.x - truth.x, d.y - truth.y))
                head.append(abs(math.degrees(wrap_angle(d.theta - truth.theta))))
        if renderer.ball_visible(cam, scene, params=cond.render):
            ball_vis += 1
            ball_found += bool(balls)
            if balls:
                ball_err.append(math.hypot(balls[0].x - scene.ball[0], balls[0].y - scene.ball[1]))
        if scene.ball is not None and renderer.ball_visible(cam, scene, max_hidden=1.0, params=cond.render):
            ball_in_view += 1  # in the frame, however much a robot hides it
            ball_in_view_found += bool(balls)
            near = min((math.hypot(scene.ball[0] - t.x, scene.ball[1] - t.y) for t in scene.robots), default=9.0)
            if balls and near < 0.15:
                ball_near_err.append(math.hypot(balls[0].x - scene.ball[0], balls[0].y - scene.ball[1]))
    ms = np.array(times) * 1000
    pos_mm, ball_mm = np.array(pos) * 1000, np.array(ball_err) * 1000
    row.update({
        "hats_found": round(sum(found.values()) / max(sum(visible.values()), 1), 4),
        **{f"found_{b}": round(found.get(b, 0) / max(visible.get(b, 0), 1), 4) for b in ("wheeled", "tank", "humanoid")},
        "visible_hats": sum(visible.values()), "false_ids": false_ids, "wrong_place": wrong,
        "ball_found_in_view": round(ball_in_view_found / max(ball_in_view, 1), 4),
        "ball_near_robot_mm_median": round(float(np.median(ball_near_err)) * 1000, 2) if ball_near_err else None,
        "pos_mm_median": round(float(np.median(pos_mm)), 2) if len(pos_mm) else None,
        "pos_mm_p95": round(float(np.percentile(pos_mm, 95)), 2) if len(pos_mm) else None,
        "heading_deg_median": round(float(np.median(head)), 3) if head else None,
        "heading_deg_p95": round(float(np.percentile(head, 95)), 3) if head else None,
        "ball_found": round(ball_found / max(ball_vis, 1), 4), "ball_visible_frames": ball_vis,
        "ball_mm_median": round(float(np.median(ball_mm)), 2) if len(ball_mm) else None,
        "ball_mm_p95": round(float(np.percentile(ball_mm, 95)), 2) if len(ball_mm) else None,
        "ms_per_frame": round(float(ms.mean()), 2), "ms_p99": round(float(np.percentile(ms, 99)), 2),
        "cpu_ms_per_frame": round(float(np.mean(cpu)) * 1000, 2),
        "fitted": detector.stats["hats_fitted"] + detector.stats["hats_fitted_new"],
    })
    return row


def conditions_table(frames: int, seed: int, overrides: dict, only: list[str] | None = None) -> list[dict]:
    rows = []
    for cond in CONDITIONS:
        if only and cond.name not in only:
            continue
        rows.append(run_condition(cond, frames, seed, overrides))
    clean = next((r for r in rows if r["condition"] == "clean" and "ms_per_frame" in r), None)
    for r in rows:  # CPU time of the detecting thread: steadier than wall time on shared cores
        if clean is not None and "ms_per_frame" in r:
            r["time_vs_clean"] = round(r["cpu_ms_per_frame"] / clean["cpu_ms_per_frame"], 2)
    return rows


def print_conditions(rows: list[dict], frames: int) -> None:
    def pct(v: float | None) -> str:
        return "-" if v is None else f"{100 * v:.1f}"

    head = ("condition", "calibration", "hats %", "wheeled", "tank", "humanoid", "pos mm med/p95", "head deg",
            "ball % / mm (in view %)", "cpu ms", "x clean", "seen hidden", "wrong")
    lines = [head]
    for r in rows:
        cal = r.get("calibration", "")
        if "pinhole_calibration" in r:
            cal += f"; pinhole {r['pinhole_calibration'].split(' (')[0]}"
        if r.get("calibration") == "refused":
            lines.append((r["condition"], cal, "-", "-", "-", "-", "-", "-", "-", "-", "-", "-", "-"))
            continue
        lines.append((r["condition"], cal, pct(r["hats_found"]), pct(r["found_wheeled"]), pct(r["found_tank"]),
                      pct(r["found_humanoid"]), f"{r['pos_mm_median']} / {r['pos_mm_p95']}",
                      f"{r['heading_deg_median']}",
                      f"{pct(r['ball_found'])} / {r['ball_mm_median']} ({pct(r['ball_found_in_view'])})",
                      f"{r['cpu_ms_per_frame']}", f"{r.get('time_vs_clean', '-')}", f"{r['false_ids']}",
                      f"{r['wrong_place']}"))
    widths = [max(len(str(line[i])) for line in lines) for i in range(len(head))]
    print(f"vision under real-camera conditions: {frames} frames each, 5 robots (2 wheeled, 2 tanks, 1 humanoid); "
          f"lens known from its intrinsics; hats % of those wholly in view and unoccluded; ball % of frames with "
          f"it at most 1/4 hidden (in view %: however hidden); 'seen hidden' = hats read though the truth calls "
          f"them partly hidden or cut by the edge; 'wrong' = hats reported 5 cm or more from that robot")
    for k, line in enumerate(lines):
        print("  " + "  ".join(f"{str(c):<{w}}" for c, w in zip(line, widths)))
        if k == 0:
            print("  " + "  ".join("-" * w for w in widths))
    for r in rows:
        if r.get("calibration") == "refused":
            print(f"  {r['condition']}: calibration refused: {r['calibration_reason']}")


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
    ap.add_argument("--conditions", action="store_true", help="the real-camera conditions table (no latency run)")
    ap.add_argument("--only", help="with --conditions: comma-separated condition names")
    ap.add_argument("--latency", action="store_true", help="the frame latency table: one row per transport")
    ap.add_argument("--transports", default=",".join(TRANSPORTS), help="with --latency: which transports")
    a = ap.parse_args(argv)
    overrides = detector_overrides(a.set)
    if a.conditions:
        frames = a.frames or (60 if a.quick else 300)
        rows = conditions_table(frames, a.seed, overrides, a.only.split(",") if a.only else None)
        print_conditions(rows, frames)
        print(json.dumps({"bench": "vision_conditions", "frames": frames, "detector_overrides": overrides,
                          "rows": rows}))
        return 0
    if a.latency:
        camera = CAMERAS[a.camera]
        cv2.setNumThreads(1)
        rng = np.random.default_rng(a.seed)
        renderer = Renderer()
        cal = calibrate_from_frames([renderer.render(camera, Scene(), rng) for _ in range(5)], camera.name,
                                    hfov_deg=camera.hfov_deg)
        n = a.latency_frames or (150 if a.quick else 600)
        rows = [latency(camera, cal, n, a.seed, a.node_threads, overrides, t) for t in a.transports.split(",")]
        print_latency(rows, camera)
        loss = [pose_delivery(setting, 150 if a.quick else 300) for setting in ("drop", "block")]
        print("pose delivery on a link congested by frames (6 robots x 30 Hz, a subscriber slower than the frames):")
        for r in loss:
            how = "drop, data priority (zenoh's default)" if r["setting"] == "drop" else \
                "block, interactive_high (the vision server's)"
            print(f"  {how:<48} poses {r['poses_received']}/{r['poses_sent']} ({100 * r['pose_loss']:.1f} % lost), "
                  f"frames {r['frames_received']}/{r['frames_sent']}")
        load = os.getloadavg()[0]
        print(f"  (load average {load:.1f} on {os.cpu_count()} cores while measuring)")
        print(json.dumps({"bench": "vision_latency", "camera": a.camera, "rows": rows, "pose_delivery": loss,
                          "load_average": round(load, 2)}))
        return 0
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

"""The vision core: detection accuracy on rendered frames, calibration, sources, bad input."""

import json
import math

import cv2
import msgpack
import numpy as np
import pytest

from protege.runtime.geometry import CameraSpec, PinholeModel, wrap_angle
from protege.runtime.messages import CameraFrame
from protege.sim.render import RenderParams, Scene, SceneRobot, random_scene, render, visible_hats
from protege.vision_server.calibration import (Calibration, CalibrationError, CalibrationFileError,
                                               CalibrationMonitor, calibrate_from_frames)
from protege.vision_server.detect import Detector, diagonal_intersection
from protege.vision_server.markers import FrameError
from protege.vision_server.node import parse_hats
from protege.vision_server.pipeline import VisionConfig, VisionPipeline
from protege.vision_server.sources import (ArraySource, Frame, VideoCaptureSource, ZenohFrameSource,
                                           decode_camera_frame, encode_camera_frame, write_video)

# (hat_id, hat_size, hat_height, body_radius): two wheeled, two tanks, one humanoid
BODIES = [(1, 0.08, 0.12, 0.075), (2, 0.08, 0.12, 0.075), (3, 0.05, 0.06, 0.035), (5, 0.05, 0.06, 0.035),
          (4, 0.08, 0.34, 0.07)]
HATS = {b[0]: (f"r{b[0]}", b[2]) for b in BODIES}
CAMERAS = {
    "default": CameraSpec(),
    "corner": CameraSpec(position=(-0.8, -1.1, 2.7), target=(0.1, 0.05, 0.0), hfov_deg=78.0),
    "end": CameraSpec(position=(-1.6, 0.2, 2.5), target=(0.2, 0.0, 0.0), width=1280, height=960, hfov_deg=75.0),
}


def _calibrated(cam, rng):
    frames = [render(cam, Scene(), rng) for _ in range(3)]
    return calibrate_from_frames(frames, cam.name, hfov_deg=cam.hfov_deg)


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_detects_every_robot_with_small_errors(name):
    cam = CAMERAS[name]
    rng = np.random.default_rng(11)
    detector = Detector(_calibrated(cam, rng), HATS)
    pos, ground, head, visible, missed, ball_err = [], [], [], 0, 0, []
    for _ in range(25):
        scene = random_scene(rng, BODIES)
        robots, balls = detector.detect(render(cam, scene, rng))
        got = {r.hat_id: r for r in robots}
        assert all(r.hat_id in HATS for r in robots), [(r.hat_id, r.px, r.py, r.side_px, r.confidence) for r in robots]  # no invented hats
        for truth, vis in zip(scene.robots, (visible_hats(cam, scene)[r.hat_id] for r in scene.robots)):
            if not vis:
                continue
            visible += 1
            if truth.hat_id not in got:
                missed += 1
                continue
            d = got[truth.hat_id]
            assert d.robot == f"r{truth.hat_id}"
            pos.append(math.hypot(d.x - truth.x, d.y - truth.y))
            ground.append(math.hypot(d.x_ground - truth.x, d.y_ground - truth.y))
            head.append(abs(math.degrees(wrap_angle(d.theta - truth.theta))))
        if scene.ball is not None and balls:
            ball_err.append(math.hypot(balls[0].x - scene.ball[0], balls[0].y - scene.ball[1]))
    assert visible >= 100
    assert missed / visible <= 0.03, f"{missed}/{visible} visible hats missed"
    pos_mm = np.array(pos) * 1000
    assert np.median(pos_mm) <= 5.0 and np.percentile(pos_mm, 95) <= 15.0, pos_mm
    assert np.median(head) <= 1.0 and np.percentile(head, 95) <= 5.0
    # the hat-height correction is what makes it work: the floor homography is far off
    assert np.median(np.array(ground) * 1000) > 5 * np.median(pos_mm)
    assert len(ball_err) >= 20 and np.median(ball_err) < 0.005


def test_calibration_recovers_the_camera_pose_and_focal_length():
    cam = CAMERAS["corner"]
    truth = PinholeModel.from_spec(cam)
    frames = [render(cam, Scene(), np.random.default_rng(i)) for i in range(3)]
    known = calibrate_from_frames(frames, "corner", hfov_deg=cam.hfov_deg)
    assert known.reprojection_error_px < 1.0
    assert np.linalg.norm(known.model().centre - truth.centre) < 0.01
    assert len(known.markers) >= 4 and not known.focal_estimated
    unknown = calibrate_from_frames(frames, "corner")
    assert unknown.focal_estimated
    assert abs(unknown.K[0][0] / cam.fx - 1.0) < 0.02
    assert np.linalg.norm(unknown.model().centre - truth.centre) < 0.05


def test_calibration_needs_markers():
    blank = np.full((720, 1280, 3), 90, np.uint8)
    with pytest.raises(CalibrationError, match="field marker"):
        calibrate_from_frames([blank], hfov_deg=70.0)


def test_calibration_file_round_trip_and_clear_errors(tmp_path):
    cam = CameraSpec()
    cal = _calibrated(cam, np.random.default_rng(0))
    path = tmp_path / "cal.json"
    cal.save(path)
    back = Calibration.load(path)
    assert back == cal
    assert np.allclose(back.model().centre, cal.model().centre)
    with pytest.raises(CalibrationFileError, match="does not exist"):
        Calibration.load(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationFileError, match="not valid JSON"):
        Calibration.load(bad)
    obj = json.loads(path.read_text())
    for change, message in [({"version": 99}, "unsupported version"), ({"format": "x"}, "format"),
                            ({"K": [[1, 0], [0, 1]]}, "'K'"), ({"R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}, "rotation")]:
        bad.write_text(json.dumps({**obj, **change}))
        with pytest.raises(CalibrationFileError, match=message):
            Calibration.load(bad)
    del obj["t"]
    bad.write_text(json.dumps(obj))
    with pytest.raises(CalibrationFileError, match="missing field 't'"):
        Calibration.load(bad)


def test_monitor_recalibrates_after_the_camera_moves():
    cam = CameraSpec(position=(0.0, -1.4, 2.8), target=(0.0, 0.05, 0.0))
    rng = np.random.default_rng(5)
    detector = Detector(_calibrated(cam, rng), HATS)
    monitor = CalibrationMonitor(detector.calibration)
    moved = CameraSpec(position=(0.04, -1.43, 2.78), target=(0.03, 0.08, 0.0))
    for _ in range(5):  # still camera: nothing happens
        assert monitor.update(detector.detect_all(render(cam, Scene(), rng)).field_markers) is None
    new = None
    for _ in range(monitor.params.recalibrate_after_frames + 1):
        new = new or monitor.update(detector.detect_all(render(moved, Scene(), rng)).field_markers)
    assert new is not None and monitor.recalibrations == 1
    assert np.linalg.norm(new.model().centre - PinholeModel.from_spec(moved).centre) < 0.01
    assert new.reprojection_error_px < 1.0


def test_touching_hats_partly_out_of_view_noise_and_lighting():
    cam = CameraSpec()
    rng = np.random.default_rng(3)
    detector = Detector(_calibrated(cam, rng), HATS)
    touching = (SceneRobot(1, 0.0, 0.0, 0.3, 0.08, 0.12, 0.075), SceneRobot(2, 0.15, 0.0, -1.0, 0.08, 0.12, 0.075))
    for params in (RenderParams(), RenderParams(noise_sigma=8.0), RenderParams(gain=0.6, bias=-10),
                   RenderParams(gain=1.3, bias=15), RenderParams(blur_sigma=0.8)):
        robots, _ = detector.detect(render(cam, Scene(robots=touching), rng, params))
        got = {r.hat_id: r for r in robots}
        assert set(got) == {1, 2}, params
        for t in touching:
            assert math.hypot(got[t.hat_id].x - t.x, got[t.hat_id].y - t.y) < 0.01
    # a hat cut by the image edge is absent, never a pose from a partial marker
    model = PinholeModel.from_spec(cam)
    edge_y = float(model.pixel_to_plane(np.array([[1279.0, 400.0]]), 0.12)[0, 1])
    edge_x = float(model.pixel_to_plane(np.array([[1279.0, 400.0]]), 0.12)[0, 0])
    cut = SceneRobot(1, edge_x, edge_y, 0.0, 0.08, 0.12, 0.075)
    robots, _ = detector.detect(render(cam, Scene(robots=(cut,)), rng))
    assert robots == []


def test_a_short_robot_in_front_of_a_tall_one_keeps_its_hat():
    # drawn far to near by the distance along the floor: a tall body just behind a short one is drawn first
    # (by the distance in 3-D to each body's middle it came out nearer and covered the short robot's hat)
    cam = CameraSpec()
    rng = np.random.default_rng(8)
    detector = Detector(_calibrated(cam, rng), HATS)
    centre = PinholeModel.from_spec(cam).centre
    away = np.array([-centre[0], -centre[1]]) / math.hypot(centre[0], centre[1])  # along the floor, from the camera
    tall, short = BODIES[4], BODIES[0]
    behind = np.array([0.0, 0.3])
    front = behind - away * (tall[3] + short[3] + 0.002)  # touching, on the camera's side
    scene = Scene(robots=(SceneRobot(tall[0], *behind, 0.0, *tall[1:]), SceneRobot(short[0], *front, 0.7, *short[1:])))
    assert visible_hats(cam, scene) == {tall[0]: True, short[0]: True}
    robots, _ = detector.detect(render(cam, scene, rng))
    got = {r.hat_id: r for r in robots}
    assert set(got) == {tall[0], short[0]}
    assert math.hypot(got[short[0]].x - front[0], got[short[0]].y - front[1]) < 0.01


def test_bad_frames_are_refused_clearly():
    detector = Detector(PinholeModel.from_spec(CameraSpec()), HATS)
    for bad, message in [(np.zeros((480, 640, 3), np.uint8), "640x480"), (np.zeros((720, 1280, 3), np.float32), "dtype"),
                         (np.zeros((720, 1280, 5), np.uint8), "shape"), (np.zeros((0,), np.uint8), "empty")]:
        with pytest.raises(FrameError, match=message):
            detector.detect(bad)
    with pytest.raises(ValueError, match="field markers"):
        Detector(PinholeModel.from_spec(CameraSpec()), {41: ("x", 0.1)})


def test_pipeline_survives_and_counts_wrong_size_frames():
    cam = CameraSpec()
    rng = np.random.default_rng(4)
    config = VisionConfig(hats=parse_hats("r1:1:0.12,r3:3:0.06"))
    pipeline = VisionPipeline(config, _calibrated(cam, rng))
    scene = random_scene(rng, [BODIES[0], BODIES[2]])
    good = render(cam, scene, rng)
    assert pipeline.process(Frame(0, 0.0, np.zeros((100, 100, 3), np.uint8))) is None
    det, poses = pipeline.process(Frame(1, 0.033, good))
    assert pipeline.counters["bad_frames"] == 1
    assert det.seq == 1 and {r.hat for r in det.robots} == {1, 3}
    assert {p.robot for p in poses} == {"r1", "r3"}


def test_pipeline_calibrates_itself_from_its_first_frames():
    cam = CameraSpec()
    rng = np.random.default_rng(6)
    config = VisionConfig(hats=parse_hats("r1:1:0.12"))
    from dataclasses import replace
    config = replace(config, vision=replace(config.vision, hfov_deg=70.0, calibration_frames=3))
    pipeline = VisionPipeline(config)
    scene = Scene(robots=(SceneRobot(1, 0.2, 0.1, 1.0, 0.08, 0.12, 0.075),))
    outs = [pipeline.process(Frame(i, i / 30, render(cam, scene, rng))) for i in range(4)]
    assert outs[:2] == [None, None] and outs[2] is not None and outs[3] is not None
    r = outs[3][0].robots[0]
    assert math.hypot(r.x - 0.2, r.y - 0.1) < 0.005


@pytest.mark.parametrize("fmt", ["bgr8", "gray8", "png", "jpeg"])
def test_camera_frame_formats_round_trip(fmt):
    img = render(CameraSpec(), random_scene(np.random.default_rng(1), BODIES), np.random.default_rng(1))
    msg = CameraFrame.decode(encode_camera_frame(img, 3, 0.1, "main", fmt).encode())
    frame = decode_camera_frame(msg, (1280, 720))
    assert frame.seq == 3 and frame.image.shape[:2] == (720, 1280)
    if fmt in ("bgr8", "png"):
        assert np.array_equal(frame.image, img)
    elif fmt == "gray8":
        assert np.array_equal(frame.image, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    else:
        assert np.abs(frame.image.astype(int) - img).mean() < 3


class _Sample:
    def __init__(self, payload):
        self.payload = type("P", (), {"to_bytes": lambda _self: payload})()


class _Session:
    def declare_subscriber(self, key, callback):
        self.callback = callback
        return type("S", (), {"undeclare": lambda _self: None})()


def test_zenoh_source_drops_and_counts_malformed_frames_and_skips_stale_ones():
    session = _Session()
    src = ZenohFrameSource(session, "protege/t/camera/main/frame", expected_size=(64, 48))
    good = encode_camera_frame(np.full((48, 64, 3), 7, np.uint8), 1, 0.0, "main")
    bad = [
        b"\xc1 not msgpack",
        msgpack.packb({"v": 1, "kind": "camera_frame"}),  # missing fields
        CameraFrame(2, 0.0, "main", 64, 48, "bgr8", b"\x00" * 10).encode(),  # payload too short
        CameraFrame(3, 0.0, "main", 640, 480, "bgr8", b"\x00" * 640 * 480 * 3).encode(),  # wrong size
        CameraFrame(4, 0.0, "main", 64, 48, "jpeg", b"\xff\xd8 garbage").encode(),  # corrupt jpeg
        CameraFrame(5, 0.0, "main", 64, 48, "yuv", b"\x00" * 100).encode(),  # unknown format
    ]
    for payload in bad:
        session.callback(_Sample(payload))
        assert src.read(timeout=0.01) is None
    assert src.dropped == len(bad)
    session.callback(_Sample(good.encode()))
    frame = src.read(timeout=0.01)
    assert frame is not None and frame.seq == 1 and frame.image.shape == (48, 64, 3)
    for seq in (10, 11, 12):  # three arrive before one read: only the newest is processed
        session.callback(_Sample(encode_camera_frame(np.zeros((48, 64, 3), np.uint8), seq, 0.0, "main").encode()))
    assert src.read(timeout=0.01).seq == 12 and src.skipped == 2
    assert src.read(timeout=0.01) is None


def test_array_source_drops_bad_entries():
    good = np.zeros((48, 64, 3), np.uint8)
    src = ArraySource([good, np.zeros((10, 10, 3), np.uint8), "junk", good], expected_size=(64, 48))
    frames = list(src)
    assert [f.seq for f in frames] == [0, 3] and src.dropped == 2 and src.exhausted


def test_video_file_gives_the_same_detections_as_arrays(tmp_path):
    cam = CameraSpec()
    rng = np.random.default_rng(8)
    images = [render(cam, random_scene(rng, BODIES), rng) for _ in range(6)]
    path = str(tmp_path / "clip.mkv")
    write_video(path, images, fourcc="FFV1")
    calibration = _calibrated(cam, rng)
    video_detector, array_detector = Detector(calibration, HATS), Detector(calibration, HATS)  # no shared hints
    with VideoCaptureSource(path) as video:
        from_video = [video_detector.detect(f.image) for f in video]
    assert video.exhausted and len(from_video) == len(images)
    from_arrays = [array_detector.detect(f.image) for f in ArraySource(images)]
    assert sum(len(r) for r, _ in from_arrays) >= 5 * len(images) - 2  # the comparison is not of empty lists
    for (rv, bv), (ra, ba) in zip(from_video, from_arrays):
        assert [(r.hat_id, r.x, r.y, r.theta) for r in rv] == [(r.hat_id, r.x, r.y, r.theta) for r in ra]
        assert [(b.x, b.y) for b in bv] == [(b.x, b.y) for b in ba]
    with pytest.raises(OSError, match="could not open"):
        VideoCaptureSource(str(tmp_path / "missing.mkv"))


def test_diagonal_intersection_is_the_perspective_centre():
    model = PinholeModel.from_spec(CameraSpec())
    from protege.runtime.geometry import hat_corners
    quad = model.project(hat_corners(0.9, 0.6, 0.7, 0.08, 0.34))
    centre = model.project(np.array([[0.9, 0.6, 0.34]]))[0]
    assert np.linalg.norm(diagonal_intersection(quad) - centre) < 1e-6
    assert np.linalg.norm(quad.mean(axis=0) - centre) > 0.01  # the corner mean is not


def test_calibrate_command_from_a_video_file(tmp_path):
    from protege.vision_server.calibration import main as calibrate_main

    cam = CameraSpec()
    rng = np.random.default_rng(9)
    video = str(tmp_path / "still.mkv")
    write_video(video, [render(cam, random_scene(rng, BODIES), rng) for _ in range(8)])
    out = tmp_path / "cal" / "main.json"
    assert calibrate_main(["--source", video, "--out", str(out), "--hfov", "70", "--frames", "8"]) == 0
    cal = Calibration.load(out)
    assert cal.width == 1280 and cal.reprojection_error_px < 1.0
    assert np.linalg.norm(cal.model().centre - PinholeModel.from_spec(cam).centre) < 0.01
    blank = str(tmp_path / "blank.mkv")
    write_video(blank, [np.full((720, 1280, 3), 80, np.uint8)] * 3)
    assert calibrate_main(["--source", blank, "--out", str(tmp_path / "x.json"), "--hfov", "70"]) == 1
    assert not (tmp_path / "x.json").exists()


def test_vision_config_from_toml_and_flags(tmp_path):
    from protege.runtime.config import ConfigError
    from protege.vision_server.node import load_config, main as node_main

    path = tmp_path / "vision.toml"
    path.write_text('team = "demo"\nhats = [{robot = "tank", hat_id = 3, hat_height = 0.06, hat_size = 0.05}]\n'
                    '[vision]\ncamera = "side"\nhfov_deg = 70.0\n[detector]\nmax_balls = 2\n'
                    '[detector.markers]\ncorner_refinement = "subpix"\n')
    cfg = load_config(path)
    assert cfg.team == "demo" and cfg.node_name == "vision-side"
    assert cfg.hat_table() == {3: ("tank", 0.06, 0.05)}
    assert cfg.detector.max_balls == 2 and cfg.detector.markers.corner_refinement == "subpix"
    path.write_text('[vision]\ncamera_fps = 3\n')
    with pytest.raises(ConfigError, match="camera_fps"):
        load_config(path)
    with pytest.raises(ConfigError, match="robot:hat_id:hat_height"):
        parse_hats("tank:3")
    with pytest.raises(ConfigError, match="worn by both"):
        VisionConfig(hats=parse_hats("a:1:0.1,b:1:0.2")).hat_table()
    assert node_main(["--team", "demo"]) == 2  # no hats: a clear refusal, before any zenoh session
    assert node_main(["--team", "Bad Team", "--hats", "a:1:0.1"]) == 2
    missing = str(tmp_path / "none.json")
    assert node_main(["--team", "demo", "--hats", "a:1:0.1", "--calibration", missing]) == 1


# ------------------------------------------------------------------ tracking windows


def _moving_scenes(n, rng, bodies=BODIES, speed=0.01):
    """n scenes of robots driving on straight-ish lines (about 0.3 m/s at 30 fps) and a rolling ball."""
    state = [[-1.0 + 0.5 * i, rng.uniform(-0.4, 0.4), rng.uniform(-math.pi, math.pi)] for i in range(len(bodies))]
    scenes = []
    for k in range(n):
        robots = []
        for s, (hat_id, size, height, radius) in zip(state, bodies):
            s[2] = wrap_angle(s[2] + 0.05)
            s[0] = max(-1.2, min(1.2, s[0] + speed * math.cos(s[2])))
            s[1] = max(-0.6, min(0.6, s[1] + speed * math.sin(s[2])))
            robots.append(SceneRobot(hat_id, s[0], s[1], s[2], size, height, radius))
        scenes.append(Scene(ball=(-0.3 + 0.008 * k, 0.2 - 0.004 * k), robots=tuple(robots)))
    return scenes


def _tracking_pair(cam, rng, **params):
    from dataclasses import replace

    from protege.vision_server.detect import DetectorParams

    cal = _calibrated(cam, rng)
    full = Detector(cal, HATS, replace(DetectorParams(), track=False))
    tracked = Detector(cal, HATS, replace(DetectorParams(), **params))
    return full, tracked


def test_tracking_windows_give_the_same_detections_as_the_whole_image():
    cam = CameraSpec()
    rng = np.random.default_rng(21)
    full, tracked = _tracking_pair(cam, rng)
    compared = 0
    for scene in _moving_scenes(40, rng):
        img = render(cam, scene, rng)
        (ra, ba), (rb, bb) = full.detect(img), tracked.detect(img)
        ids = [r.hat_id for r in rb]
        assert len(ids) == len(set(ids)), ids  # never the same robot twice
        assert ids == [r.hat_id for r in ra]  # never one more or one fewer
        for a, b in zip(ra, rb):
            assert math.hypot(a.x - b.x, a.y - b.y) <= 0.0005
            assert abs(math.degrees(wrap_angle(a.theta - b.theta))) <= 0.1
            compared += 1
        assert len(ba) == len(bb) == 1 and math.hypot(ba[0].x - bb[0].x, ba[0].y - bb[0].y) <= 0.0005
    assert compared >= 190
    # the windows did the work: whole-image searches at the start, every full_search_every frames, and when a
    # hat vanished from its window (here: a tank driving behind the humanoid, at most a couple of times)
    every = tracked.params.full_search_every
    forced = tracked.stats["forced_full_searches"]
    assert forced <= 2 and tracked.stats["full_searches"] <= 1 + 40 // every + forced
    assert tracked.stats["ball_full_searches"] == 1


def test_tracking_finds_a_robot_that_jumps_in_the_same_frame():
    cam = CameraSpec()
    rng = np.random.default_rng(22)
    full, tracked = _tracking_pair(cam, rng, full_search_every=1000)
    scenes = _moving_scenes(6, rng)
    for scene in scenes:
        tracked.detect(render(cam, scene, rng))
    forced = tracked.stats["forced_full_searches"]
    last = scenes[-1]
    moved = tuple(SceneRobot(r.hat_id, -r.x * 0.8, -r.y, r.theta + 2.0, r.hat_size, r.hat_height, r.body_radius)
                  if r.hat_id == 1 else r for r in last.robots)  # a reset: robot 1 teleported across the field
    robots, _ = tracked.detect(render(cam, Scene(ball=last.ball, robots=moved), rng))
    got = {r.hat_id: r for r in robots}
    truth = {r.hat_id: r for r in moved}
    assert set(got) == set(truth)
    assert math.hypot(got[1].x - truth[1].x, got[1].y - truth[1].y) < 0.005
    assert tracked.stats["forced_full_searches"] == forced + 1
    # a robot taken off the field is absent, never held over
    robots, _ = tracked.detect(render(cam, Scene(ball=last.ball, robots=moved[1:]), rng))
    assert {r.hat_id for r in robots} == set(truth) - {moved[0].hat_id}


@pytest.mark.parametrize("bands", [False, True])
def test_tracking_finds_a_new_robot_within_the_full_search_period(bands):
    cam = CameraSpec()
    rng = np.random.default_rng(23)
    every = 6
    _, tracked = _tracking_pair(cam, rng, full_search_every=every, full_search_in_bands=bands)
    scenes = _moving_scenes(3 + every, rng)
    first = None
    for k, scene in enumerate(scenes):
        robots = scene.robots if k >= 3 else scene.robots[:2]  # robots 3.. enter at frame 3
        found, _ = tracked.detect(render(cam, Scene(ball=scene.ball, robots=robots), rng))
        ids = {r.hat_id for r in found}
        assert ids <= {r.hat_id for r in robots}
        if k >= 3 and ids == {r.hat_id for r in robots} and first is None:
            first = k
    assert first is not None and first - 3 < every, first
    if not bands:
        assert tracked.stats["full_searches"] >= 2


def test_touching_hats_in_overlapping_windows_are_reported_once():
    cam = CameraSpec()
    rng = np.random.default_rng(24)
    full, tracked = _tracking_pair(cam, rng)
    for k in range(8):
        pair = (SceneRobot(1, 0.005 * k, 0.0, 0.3, 0.08, 0.12, 0.075),
                SceneRobot(2, 0.15 + 0.005 * k, 0.0, -1.0, 0.08, 0.12, 0.075))
        img = render(cam, Scene(robots=pair), rng)
        d = tracked.detect_all(img)
        assert [r.hat_id for r in d.robots] == [1, 2] and d.duplicates == 0
        for a, b in zip(full.detect(img)[0], d.robots):
            assert math.hypot(a.x - b.x, a.y - b.y) <= 0.0005
    assert tracked.stats["full_searches"] == 1

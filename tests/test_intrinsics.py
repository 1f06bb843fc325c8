"""Lens intrinsics end to end on rendered frames of known optics: board views -> camera matrix and distortion
-> field pose; the printable board; the calibration file's two stages and its errors."""

import json
import math

import cv2
import numpy as np
import pytest

from protege.console.cli import main as protege_main
from protege.runtime.geometry import CameraSpec, PinholeModel
from protege.sim.render import Renderer, RenderParams, Scene, SceneBoard
from protege.vision_server.calibration import (Calibration, CalibrationError, CalibrationFileError, Intrinsics,
                                               calibrate_from_frames)
from protege.vision_server.intrinsics import (BoardFinder, BoardParams, IntrinsicsError, board_corners_facing, calibrate_intrinsics, png_dpi, write_board_png,
                                              write_team_markers)
from protege.vision_server.sources import write_video

WEBCAM = (-0.25, 0.06, 0.0008, -0.0005, 0.0)  # a wide webcam: strong barrel distortion, a little tangential


def _board_views(spec: CameraSpec, board: BoardParams, n: int, seed: int, px_per_mm: float = 4.0,
                 tilt_deg: float = 35.0, distance: tuple[float, float] = (0.45, 0.7),
                 params: RenderParams = RenderParams()) -> list[np.ndarray]:
    """Someone waving the printed board in front of the camera: n frames, the board all over the image."""
    model = PinholeModel.from_spec(spec)
    bitmap = board.image(px_per_mm)
    size = (board.size_mm[0] / 1000.0, board.size_mm[1] / 1000.0)
    rng = np.random.default_rng(seed)
    renderer = Renderer()
    frames = []
    for _ in range(n):
        pixel = (rng.uniform(0.15, 0.85) * spec.width, rng.uniform(0.15, 0.85) * spec.height)
        tilt = (rng.uniform(-tilt_deg, tilt_deg), rng.uniform(-tilt_deg, tilt_deg))
        corners = board_corners_facing(model.centre, model.R, model.t, model.K, pixel, rng.uniform(*distance), size,
                                       tilt, rng.uniform(-20, 20))
        frames.append(renderer.render(spec, Scene(boards=(SceneBoard(bitmap, corners),)), rng, params))
    return frames


def _displacement(K: np.ndarray, dist, width: int, height: int) -> np.ndarray:
    """How far the lens moves each pixel of a grid over the image (px): the distortion's visible effect."""
    model = PinholeModel(K, np.eye(3), np.zeros(3), width, height, np.asarray(dist, dtype=float))
    grid = np.stack(np.meshgrid(np.linspace(0, width - 1, 17), np.linspace(0, height - 1, 11)), -1).reshape(-1, 2)
    ideal = model.to_ideal(grid)
    return np.linalg.norm(ideal - grid, axis=1)


def test_charuco_views_recover_a_wide_webcams_focal_length_and_distortion():
    spec = CameraSpec(dist=WEBCAM)
    truth = PinholeModel.from_spec(spec)
    board = BoardParams(squares_x=9, squares_y=6)
    lens = calibrate_intrinsics(_board_views(spec, board, 24, seed=1), board)
    K = lens.matrix()
    assert lens.rms_px < 0.5 and lens.views >= 20
    assert abs(K[0, 0] / truth.K[0, 0] - 1) < 0.01 and abs(K[1, 1] / truth.K[1, 1] - 1) < 0.01
    assert np.abs(K[:2, 2] - truth.K[:2, 2]).max() < 3.0  # principal point within a few px
    d = lens.coefficients()
    assert abs(d[0] / WEBCAM[0] - 1) < 0.10, d  # k1 within 10 %
    # the distortion's effect over the whole image (up to ~60 px in the corners) within 10 % of the truth's
    true_shift = _displacement(truth.K, WEBCAM, spec.width, spec.height)
    got_shift = _displacement(K, d, spec.width, spec.height)
    assert true_shift.max() > 30
    assert np.abs(got_shift - true_shift).max() < 0.10 * true_shift.max()


def test_chessboard_views_recover_a_pincushion_lens_at_640x480():
    spec = CameraSpec(width=640, height=480, dist=(0.10, 0.0, 0.0, 0.0, 0.0))
    truth = PinholeModel.from_spec(spec)
    board = BoardParams(kind="chessboard", squares_x=8, squares_y=6)
    # a whole chessboard must be in view, so the views hug the centre: steep tilts carry the focal length
    views = _board_views(spec, board, 20, seed=2, px_per_mm=3.0, tilt_deg=45.0, distance=(0.5, 0.8))
    lens = calibrate_intrinsics(views, board)
    assert abs(lens.matrix()[0, 0] / truth.K[0, 0] - 1) < 0.01
    assert abs(lens.coefficients()[0] / 0.10 - 1) < 0.10


def test_board_png_prints_at_its_stated_size_and_is_readable(tmp_path):
    board = BoardParams(squares_x=7, squares_y=5, square_mm=30.0, marker_mm=22.0, margin_mm=10.0)
    path = tmp_path / "board.png"
    w, h = write_board_png(path, board, dpi=200.0)
    data = path.read_bytes()
    assert abs(png_dpi(data) - 200.0) < 0.1  # the PNG says its resolution: printed at 100 % it has the right size
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (h, w)
    assert abs(w / 200.0 * 25.4 - board.size_mm[0]) < 0.3 and abs(h / 200.0 * 25.4 - board.size_mm[1]) < 0.3
    found = BoardFinder(board).find(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    assert found is not None and len(found[0]) == (7 - 1) * (5 - 1)  # every inner corner
    # the printed corner pitch is the stated square size
    obj, px = found
    order = np.lexsort((obj[:, 0], obj[:, 1]))
    pitch_px = np.median(np.diff(px[order][:6, 0]))
    assert abs(pitch_px / 200.0 * 25.4 - 30.0) < 0.2


def test_printed_markers_have_their_stated_size_and_read_as_their_id(tmp_path):
    paths = write_team_markers(tmp_path, dpi=150.0)
    names = {p.name for p in paths}
    assert {"field-40-120mm.png", "field-45-120mm.png", "hat-3-50mm.png", "hat-0-80mm.png"} <= names
    for name, marker_id, side_mm in (("hat-3-50mm.png", 3, 50.0), ("field-42-120mm.png", 42, 120.0)):
        data = (tmp_path / name).read_bytes()
        img = cv2.imread(str(tmp_path / name), cv2.IMREAD_COLOR)
        black_px = img.shape[0] * 6 / 8  # the margin is one cell of eight
        assert black_px / png_dpi(data) * 25.4 == pytest.approx(side_mm, rel=0.002)
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
        _, ids, _ = det.detectMarkers(cv2.copyMakeBorder(img, 20, 20, 20, 20, cv2.BORDER_CONSTANT, value=(90, 90, 90)))
        assert ids is not None and ids.ravel().tolist() == [marker_id]


def test_too_few_views_or_the_wrong_board_are_refused_with_the_reason():
    spec = CameraSpec(width=640, height=360)
    board = BoardParams(squares_x=9, squares_y=6)
    frames = _board_views(spec, board, 4, seed=3, px_per_mm=3.0)
    with pytest.raises(IntrinsicsError, match=r"distinct view\(s\).*at least 10"):
        calibrate_intrinsics(frames, board)
    with pytest.raises(IntrinsicsError, match="found in 0 distinct"):  # told another board than the one shown
        calibrate_intrinsics(frames, BoardParams(squares_x=9, squares_y=6, dictionary="DICT_6X6_50"))
    still = [frames[0]] * 12  # a board that never moves is one view, however many frames
    with pytest.raises(IntrinsicsError, match="in 1 distinct"):
        calibrate_intrinsics(still, board)


def test_intrinsics_scale_with_the_resolution_but_refuse_another_aspect_ratio():
    lens = Intrinsics.from_matrix([900.0, 900.0, 639.5, 359.5], [-0.2, 0.05, 0, 0, 0], 1280, 720)
    half = lens.scaled_to(640, 360)
    assert np.allclose(half.matrix()[:2], [[450.0, 0, 319.5], [0, 450.0, 179.5]])
    assert half.dist == lens.dist
    with pytest.raises(CalibrationError, match="aspect ratio"):
        lens.scaled_to(640, 480)


def test_the_cli_calibrates_the_lens_then_the_field_pose_on_rendered_frames(tmp_path, capsys):
    """calibrate-intrinsics on a folder of board images, then calibrate on a video of the field, one file."""
    spec = CameraSpec(dist=WEBCAM)
    truth = PinholeModel.from_spec(spec)
    board = BoardParams(squares_x=9, squares_y=6)
    folder = tmp_path / "board"
    folder.mkdir()
    for i, img in enumerate(_board_views(spec, board, 20, seed=4)):
        cv2.imwrite(str(folder / f"{i:03d}.png"), img)
    cal_path = tmp_path / "cam.json"
    assert protege_main(["calibrate-intrinsics", "--source", str(folder), "--out", str(cal_path),
                         "--squares", "9x6"]) == 0
    assert "fx =" in capsys.readouterr().out
    with pytest.raises(CalibrationFileError, match="only the lens intrinsics.*protege calibrate --intrinsics"):
        Calibration.load(cal_path)
    assert abs(Intrinsics.load(cal_path).matrix()[0, 0] / truth.K[0, 0] - 1) < 0.01
    # a plain pinhole assumption cannot explain this lens: refused, with the way out in the message
    rng = np.random.default_rng(5)
    field = [Renderer().render(spec, Scene(), rng) for _ in range(3)]
    with pytest.raises(CalibrationError, match="calibrate-intrinsics"):
        calibrate_from_frames(field, hfov_deg=spec.hfov_deg)
    video = tmp_path / "field.mkv"
    write_video(str(video), field)
    assert protege_main(["calibrate", "--source", str(video), "--out", str(cal_path), "--frames", "3"]) == 0
    cal = Calibration.load(cal_path)  # the lens of --out itself, then the pose: one complete file
    assert cal.reprojection_error_px < 1.0
    assert np.linalg.norm(cal.model().centre - truth.centre) < 0.01
    assert cal.intrinsics_error_px > 0 and "charuco" in cal.intrinsics_source
    saved = json.loads(cal_path.read_text())
    assert saved["intrinsics_error_px"] == pytest.approx(cal.intrinsics_error_px)
    assert math.isclose(saved["K"][0][0], Intrinsics.load(cal_path).K[0][0])


def test_the_vision_pipeline_uses_a_lens_only_calibration_file_and_solves_the_pose(tmp_path):
    from protege.sim.render import SceneRobot
    from protege.vision_server.pipeline import HatSpec, VisionConfig, VisionParams, VisionPipeline
    from protege.vision_server.sources import ArraySource

    spec = CameraSpec(dist=WEBCAM)
    truth = PinholeModel.from_spec(spec)
    lens_path = tmp_path / "cam.json"
    Intrinsics.from_matrix(truth.K.ravel(), WEBCAM, spec.width, spec.height, "measured").save(lens_path)
    robot = SceneRobot(2, 0.9, 0.5, 1.0, 0.08, 0.12, 0.075)  # towards a corner: where the lens bends most
    rng = np.random.default_rng(6)
    frames = [Renderer().render(spec, Scene(robots=(robot,)), rng) for _ in range(6)]
    config = VisionConfig(hats=(HatSpec("twin", 2, 0.12, 0.08),),
                          vision=VisionParams(calibration=str(lens_path), calibration_frames=3))
    pipeline = VisionPipeline(config)
    assert pipeline.state == "calibrating"
    out = [pipeline.process(f) for f in ArraySource(frames)]
    assert out[:2] == [None, None] and pipeline.state == "calibrated"
    assert np.linalg.norm(pipeline.calibration.model().centre - truth.centre) < 0.01
    det = out[-1][0]
    assert math.hypot(det.robots[0].x - robot.x, det.robots[0].y - robot.y) < 0.002
    # the same frames without the lens: refused, and the state says why
    blind = VisionPipeline(VisionConfig(hats=config.hats, vision=VisionParams(hfov_deg=70.0, calibration_frames=3)))
    assert all(blind.process(f) is None for f in ArraySource(frames))
    assert blind.state == "uncalibrated" and "calibrate-intrinsics" in blind.reason

"""The sim camera's real optics: lens distortion exactly as OpenCV models it, motion blur from the bodies' own
velocity, shake, defocus, signal-dependent noise, and printed boards in the scene."""

import math

import cv2
import numpy as np
import pytest

from protege.runtime.geometry import (CameraSpec, PinholeModel, distort_normalized, hat_corners,
                                      undistort_normalized)
from protege.sim.render import Renderer, RenderParams, Scene, SceneBoard, SceneRobot

SHARP = RenderParams(noise_sigma=0.0)


def _aruco(img: np.ndarray) -> dict[int, np.ndarray]:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    corners, ids, _ = det.detectMarkers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    return {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}


@pytest.mark.parametrize("dist", [(-0.25, 0.0, 0.0, 0.0, 0.0), (0.10, 0.0, 0.0, 0.0, 0.0),
                                  (-0.2, 0.05, 0.002, -0.001, 0.0), (-0.1, 0.01, 0, 0, 0.002, 0.05, 0.0, 0.0)])
def test_the_lens_model_matches_opencv_and_inverts_exactly(dist):
    model = PinholeModel.from_spec(CameraSpec(dist=dist))
    pts = np.random.default_rng(0).uniform([-1.3, -0.7, 0.0], [1.3, 0.7, 0.35], (200, 3))
    ours = model.project_image(pts)
    theirs, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), cv2.Rodrigues(model.R)[0], model.t, model.K, model.dist)
    assert np.abs(ours - theirs.reshape(-1, 2)).max() < 1e-6
    xy = np.random.default_rng(1).uniform(-0.6, 0.6, (500, 2))
    back = undistort_normalized(distort_normalized(xy, dist), dist)
    assert np.nanmax(np.abs(back - xy)) < 1e-9 and not np.isnan(back).any()


def test_a_barrel_lens_puts_the_hat_where_opencv_projects_it_and_shows_more_field():
    spec = CameraSpec(dist=(-0.25, 0.0, 0.0, 0.0, 0.0))
    model = PinholeModel.from_spec(spec)
    renderer = Renderer()
    robot = SceneRobot(7, 1.15, 0.62, 0.4, 0.08, 0.12, 0.075)  # near a corner of the image: strong distortion
    img = renderer.render(spec, Scene(robots=(robot,)), np.random.default_rng(0), SHARP)
    expected = model.project_image(hat_corners(robot.x, robot.y, robot.theta, robot.hat_size, robot.hat_height))
    found = _aruco(img)
    assert 7 in found
    assert np.linalg.norm(found[7].mean(axis=0) - expected.mean(axis=0)) < 0.5
    assert np.abs(found[7] - expected).max() < 1.5  # the marker's edges are slightly curved by the lens
    # a hat just outside a pinhole's view: the barrel lens pulls it into the frame, and the truth says so
    beyond = SceneRobot(8, 0.0, -1.10, 0.0, 0.08, 0.12, 0.075)
    pinhole = CameraSpec()
    assert not renderer.visible_hats(pinhole, Scene(robots=(beyond,)))[8]
    assert renderer.visible_hats(spec, Scene(robots=(beyond,)))[8]
    assert 8 in _aruco(renderer.render(spec, Scene(robots=(beyond,)), np.random.default_rng(0), SHARP))


def test_motion_blur_smears_a_moving_ball_along_its_velocity_by_speed_times_exposure():
    spec = CameraSpec()
    model = PinholeModel.from_spec(spec)
    renderer = Renderer()
    u, v = model.project(np.array([[0.0, 0.0, 0.021]]))[0].astype(int)

    def spread(scene: Scene, params: RenderParams) -> np.ndarray:
        """Variance (px^2) along u and v of how much of each pixel's exposure saw the ball."""
        img = renderer.render(spec, scene, np.random.default_rng(0), params)[v - 40:v + 40, u - 40:u + 40]
        cover = np.clip((img[:, :, 2].astype(float) - img[:, :, 0] - 10.0) / 245.0, 0, 1)  # red over blue
        out = []
        for axis in (0, 1):  # marginal along u (sum over rows), then along v
            m = cover.sum(axis=axis)
            x = np.arange(len(m))
            mean = (m * x).sum() / m.sum()
            out.append((m * (x - mean) ** 2).sum() / m.sum())
        return np.array(out)

    params = RenderParams(noise_sigma=0.0, exposure_s=0.05)
    still = spread(Scene(ball=(0.0, 0.0)), params)
    moving = Scene(ball=(0.0, 0.0), ball_velocity=(1.0, 0.0))  # 1 m/s along +x: image +u at the centre
    smeared = spread(moving, params)
    travel = model.project(np.array([[0.025, 0, 0.021]]))[0, 0] - model.project(np.array([[-0.025, 0, 0.021]]))[0, 0]
    assert travel > 10
    # a smear is the still ball convolved with a box of the travel: its variance grows by travel^2 / 12
    assert math.sqrt(12 * (smeared[0] - still[0])) == pytest.approx(travel, rel=0.05)  # 5 cm in 1/20 s
    assert abs(smeared[1] - still[1]) < 0.3  # nothing across the motion
    assert np.allclose(spread(moving, SHARP), still, atol=0.05)  # velocity alone changes nothing


def test_a_turning_robot_blurs_its_hat_but_a_still_one_does_not():
    spec = CameraSpec()
    renderer = Renderer()
    still = SceneRobot(3, 0.2, 0.1, 0.3, 0.05, 0.06, 0.035)
    turning = SceneRobot(3, 0.2, 0.1, 0.3, 0.05, 0.06, 0.035, omega=6.0)
    params = RenderParams(noise_sigma=0.0, exposure_s=0.1)
    a = renderer.render(spec, Scene(robots=(still,)), np.random.default_rng(0), params)
    b = renderer.render(spec, Scene(robots=(turning,)), np.random.default_rng(0), params)
    c = renderer.render(spec, Scene(robots=(still,)), np.random.default_rng(0), SHARP)
    assert np.array_equal(a, c)  # exposure with nothing moving is a sharp frame
    u, v = PinholeModel.from_spec(spec).project(np.array([[still.x, still.y, still.hat_height]]))[0].astype(int)
    sharpness = [cv2.Laplacian(cv2.cvtColor(x[v - 20:v + 20, u - 20:u + 20], cv2.COLOR_BGR2GRAY), cv2.CV_32F).var()
                 for x in (a, b)]
    assert sharpness[1] < 0.5 * sharpness[0]  # 0.6 rad in the exposure: the hat's cells smear


def test_shot_noise_grows_with_the_signal_and_defocus_and_shake_keep_the_brightness():
    spec = CameraSpec(width=320, height=180)
    renderer = Renderer()
    flat = renderer.render(spec, Scene(), np.random.default_rng(0), SHARP)
    noisy = renderer.render(spec, Scene(), np.random.default_rng(0), RenderParams(noise_sigma=0.0, shot_noise=2.0))
    diff = noisy.astype(float) - flat.astype(float)
    for level in (70, 130):  # grey surround and green carpet channels: variance = 2 * level
        sel = (flat > level - 8) & (flat < level + 8)
        assert sel.sum() > 500
        assert diff[sel].std() == pytest.approx(math.sqrt(2.0 * level), rel=0.2)
    for params in (RenderParams(noise_sigma=0.0, defocus_radius_px=2.5),
                   RenderParams(noise_sigma=0.0, shake_px=6.0, shake_angle_deg=20.0)):
        blurred = renderer.render(spec, Scene(), np.random.default_rng(0), params)
        assert abs(float(blurred.mean()) - float(flat.mean())) < 1.0
        lap = [cv2.Laplacian(cv2.cvtColor(x, cv2.COLOR_BGR2GRAY), cv2.CV_32F).var() for x in (flat, blurred)]
        assert lap[1] < 0.5 * lap[0]


def test_a_board_is_drawn_where_its_corners_project_even_through_a_lens():
    spec = CameraSpec(dist=(-0.2, 0.05, 0.0, 0.0, 0.0))
    model = PinholeModel.from_spec(spec)
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100)
    board = cv2.aruco.CharucoBoard((5, 4), 0.04, 0.03, dictionary)
    bitmap = board.generateImage((400, 320), marginSize=0)
    # hang the board flat, 1.2 m under the camera, facing it
    centre = model.centre + 1.2 * model.R[2]
    a, b = model.R[0] * 0.1, model.R[1] * 0.08
    corners = np.array([centre - a - b, centre + a - b, centre + a + b, centre - a + b])
    img = Renderer().render(spec, Scene(boards=(SceneBoard(bitmap, corners),)), np.random.default_rng(0), SHARP)
    ch_corners, ch_ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    assert ch_ids is not None and len(ch_ids) == 4 * 3
    obj = board.getChessboardCorners()[ch_ids.ravel()]
    # board coordinates (x right, y down on the sheet, metres) to the world, through the lens
    world = corners[0] + obj[:, :1] / 0.2 * (corners[1] - corners[0]) + obj[:, 1:2] / 0.16 * (corners[3] - corners[0])
    assert np.abs(model.project_image(world) - ch_corners.reshape(-1, 2)).max() < 0.5

"""The simulated camera: geometry, speed, caching, visibility."""

import time

import cv2
import numpy as np
import pytest

from protege.runtime.geometry import CameraSpec, PinholeModel, default_field_markers, hat_corners
from protege.sim.render import Renderer, RenderParams, Scene, SceneRobot, random_scene, render, visible_hats

BODIES = [(1, 0.08, 0.12, 0.075), (2, 0.08, 0.12, 0.075), (3, 0.05, 0.06, 0.035), (4, 0.08, 0.34, 0.07),
          (5, 0.05, 0.06, 0.035)]


def test_frame_shape_type_and_determinism():
    scene = random_scene(np.random.default_rng(1), BODIES)
    a = render(CameraSpec(), scene, np.random.default_rng(7))
    b = render(CameraSpec(), scene, np.random.default_rng(7))
    c = render(CameraSpec(), scene, np.random.default_rng(8))
    assert a.shape == (720, 1280, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)  # noise differs with the seed


def test_hat_is_drawn_where_the_camera_projects_it():
    model = PinholeModel.from_spec(CameraSpec())
    robot = SceneRobot(7, 0.3, -0.2, 0.4, 0.08, 0.12, 0.075)
    img = render(model, Scene(robots=(robot,)), np.random.default_rng(0), RenderParams(noise_sigma=0))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    corners, ids, _ = detector.detectMarkers(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    found = {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}
    expected = model.project(hat_corners(robot.x, robot.y, robot.theta, robot.hat_size, robot.hat_height))
    assert 7 in found
    # same corner order (the marker's 'up' is the heading), and centred where projected; corner finders
    # place each corner up to ~1 px inside a blurred edge, so the corners themselves get a looser bound
    assert np.abs(found[7] - expected).max() < 1.0
    assert np.linalg.norm(found[7].mean(axis=0) - expected.mean(axis=0)) < 0.3
    for marker in default_field_markers():  # the calibration markers that are in view are drawn on the floor
        q = model.project(marker.corners())
        if q[:, 0].min() > 0 and q[:, 0].max() < 1279 and q[:, 1].max() < 719:
            assert marker.marker_id in found


def test_ball_is_orange_at_its_projection():
    model = PinholeModel.from_spec(CameraSpec())
    img = render(model, Scene(ball=(0.4, 0.2)), np.random.default_rng(0), RenderParams(noise_sigma=0))
    u, v = model.project(np.array([[0.4, 0.2, 0.021]]))[0]
    b, g, r = img[int(round(v)), int(round(u))]
    assert r > 200 and 80 < g < 160 and b < 40


def test_the_static_background_is_drawn_once_per_camera():
    # what keeps a 5-robot frame at a few ms (bench/bench_sim.py measures it): moving things only per frame
    renderer = Renderer()
    rng = np.random.default_rng(3)
    scenes = [random_scene(rng, BODIES) for _ in range(5)]
    first = renderer.render(CameraSpec(), scenes[0], rng, RenderParams(noise_sigma=0.0, blur_sigma=0.0))
    cached = next(iter(renderer._backgrounds.values()))
    for s in scenes[1:]:
        renderer.render(CameraSpec(), s, rng, RenderParams(blur_sigma=0.7))
    assert len(renderer._backgrounds) == 1 and next(iter(renderer._backgrounds.values())) is cached
    renderer.render(CameraSpec(position=(0.5, -1.5, 2.5)), scenes[0], rng)
    assert len(renderer._backgrounds) == 2
    assert not np.array_equal(first, cached)  # robots and ball were drawn on a copy, not on the cache


def test_occluded_and_out_of_view_hats_are_not_visible():
    cam = CameraSpec()
    # a tall humanoid right in front of (nearer the camera than) a small tank
    tank = SceneRobot(3, 0.0, 0.40, 0.0, 0.05, 0.06, 0.035)
    humanoid = SceneRobot(4, 0.0, 0.22, 0.0, 0.08, 0.34, 0.07)
    outside = SceneRobot(5, 3.0, 0.0, 0.0, 0.05, 0.06, 0.035)
    vis = visible_hats(cam, Scene(robots=(tank, humanoid, outside)))
    assert vis == {3: False, 4: True, 5: False}
    assert visible_hats(cam, Scene(robots=(tank,))) == {3: True}


def test_camera_behind_the_field_edge_does_not_crash():
    # a camera inside the carpet: polygons cross its near plane and must be clipped, not wrapped
    cam = CameraSpec(position=(0.0, -0.9, 0.4), target=(0.0, 0.5, 0.0))
    img = render(cam, random_scene(np.random.default_rng(2), BODIES), np.random.default_rng(0))
    assert img.shape == (720, 1280, 3)


@pytest.mark.parametrize("gain", [0.6, 1.4])
def test_lighting_gain_changes_brightness(gain):
    scene = Scene()
    base = render(CameraSpec(), scene, np.random.default_rng(0), RenderParams(noise_sigma=0)).mean()
    lit = render(CameraSpec(), scene, np.random.default_rng(0), RenderParams(noise_sigma=0, gain=gain)).mean()
    assert (lit - base) * (gain - 1.0) > 0

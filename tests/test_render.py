"""The simulated camera: geometry, speed, caching, visibility, and that its fast paths draw the plain definition."""


import cv2
import numpy as np
import pytest

from protege.runtime.geometry import DEFAULT_FIELD, CameraSpec, PinholeModel, default_field_markers, hat_corners
from protege.sim.render import (Renderer, RenderParams, Scene, SceneRobot, random_scene, render, sphere_silhouette,
                                visible_hats)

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


# ------------------------------------------------------------------ the fast paths draw what the plain definition draws


def _reference_frame(renderer: Renderer, model: PinholeModel, scene: Scene, params: RenderParams) -> np.ndarray:
    """A frame drawn the plain way (noise off): the cached background, then far to near each robot projected
    on its own through PinholeModel.project / hat_corners, its hat warped full-float and alpha-blended."""

    def fill(img, uv, colour):
        cv2.fillConvexPoly(img, np.round(np.asarray(uv) * 16).astype(np.int32), colour, cv2.LINE_AA, 4)

    img = renderer.background(model, scene.field, scene.field_markers(), params).copy()
    cam, n = model.centre, params.circle_segments // 2
    angles = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    cells = (6 + 2 * params.marker_margin_cells) / 6
    things = [(float(np.linalg.norm(np.array([r.x, r.y, r.hat_height / 2]) - cam)), r) for r in scene.robots]
    if scene.ball is not None:
        ball = (scene.ball[0], scene.ball[1], scene.field.ball_radius)
        things.append((float(np.linalg.norm(np.array(ball) - cam)), None))
    for _, r in sorted(things, key=lambda t: -t[0]):
        if r is None:
            fill(img, sphere_silhouette(model, ball, ball[2], params.circle_segments), params.ball_bgr)
            continue
        rings = [np.stack([r.x + r.body_radius * np.cos(angles), r.y + r.body_radius * np.sin(angles),
                           np.full(n, z)], axis=1) for z in (0.0, r.hat_height)]
        if np.any((np.vstack(rings) @ model.R.T + model.t)[:, 2] < 0.02):
            continue  # touching the near plane: not drawn
        uv = model.project(np.vstack(rings))
        fill(img, cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2), r.body_bgr)
        fill(img, model.project(rings[1]), tuple(min(255, c + params.hat_top_bgr_delta) for c in r.body_bgr))
        quad = model.project(hat_corners(r.x, r.y, r.theta, r.hat_size * cells, r.hat_height))
        side = max(np.linalg.norm(quad[i] - quad[i - 1]) for i in range(4))
        bitmap = renderer._bitmap_set(params).pick(r.hat_id, side)
        s = bitmap.shape[0]
        x0, y0 = np.maximum(np.floor(quad.min(axis=0)).astype(int) - 1, 0)
        x1, y1 = np.minimum(np.ceil(quad.max(axis=0)).astype(int) + 2, (model.width, model.height))
        if x1 <= x0 or y1 <= y0:
            continue
        src = np.float32([[-0.5, -0.5], [s - 0.5, -0.5], [s - 0.5, s - 0.5], [-0.5, s - 0.5]])
        hom = cv2.getPerspectiveTransform(src, (quad - [x0, y0]).astype(np.float32))
        warped = cv2.warpPerspective(bitmap, hom, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0)).astype(np.float32)
        alpha = warped[:, :, 3:] / 255.0
        roi = img[y0:y1, x0:x1]
        roi[:] = np.clip(roi * (1.0 - alpha) + warped[:, :, :3] * alpha + 0.5, 0, 255).astype(np.uint8)
    return img


FIXED_SCENE = Scene(ball=(0.35, -0.1), robots=(
    SceneRobot(1, -0.6, 0.3, 0.3, 0.08, 0.12, 0.075), SceneRobot(2, 0.5, -0.05, -2.0, 0.08, 0.12, 0.075),
    SceneRobot(3, 0.25, -0.08, 1.0, 0.05, 0.06, 0.035), SceneRobot(4, 0.0, 0.45, 2.8, 0.08, 0.34, 0.07),
    SceneRobot(5, 1.2, 0.65, -0.7, 0.05, 0.06, 0.035)))


@pytest.mark.parametrize("camera", [CameraSpec(), CameraSpec(position=(0.0, -0.9, 0.4), target=(0.0, 0.5, 0.0)),
                                    CameraSpec(position=(1.6, 0.2, 0.6), target=(0.0, 0.0, 0.0))])
def test_frame_matches_the_plain_reference_drawing(camera):
    renderer = Renderer()
    model = PinholeModel.from_spec(camera)
    params = RenderParams(noise_sigma=0.0)
    fast = renderer.render(camera, FIXED_SCENE, np.random.default_rng(0), params)
    ref = _reference_frame(renderer, model, FIXED_SCENE, params)
    diff = np.abs(fast.astype(int) - ref)
    assert not np.array_equal(ref, renderer.background(model, FIXED_SCENE.field, FIXED_SCENE.field_markers(),
                                                       params))  # something moving is in view
    # only the hat blend's rounding may differ (uint8 vs float), by one grey level at a few edge pixels
    assert diff.max() <= 1 and np.count_nonzero(diff) <= 20


def test_ball_centroid_lies_at_the_projected_outline_centroid():
    model = PinholeModel.from_spec(CameraSpec())
    img = render(model, Scene(ball=(-0.7, 0.35)), np.random.default_rng(0), RenderParams(noise_sigma=0))
    outline = sphere_silhouette(model, (-0.7, 0.35, DEFAULT_FIELD.ball_radius), DEFAULT_FIELD.ball_radius)
    x0, y0 = np.floor(outline.min(axis=0)).astype(int) - 3
    x1, y1 = np.ceil(outline.max(axis=0)).astype(int) + 4
    patch = img[y0:y1, x0:x1].astype(float)
    # orange coverage per pixel from the red-minus-blue contrast (anti-aliased edges count in part)
    floor, ball = np.subtract(*RenderParams().floor_bgr[2::-2]), np.subtract(*RenderParams().ball_bgr[2::-2])
    cover = np.clip((patch[:, :, 2] - patch[:, :, 0] - floor) / (ball - floor), 0.0, 1.0)
    m = cv2.moments(cover.astype(np.float32))
    assert m["m00"] > 20
    centroid = np.array([m["m10"], m["m01"]]) / m["m00"] + (x0, y0)
    assert np.linalg.norm(centroid - outline.mean(axis=0)) < 0.25


def test_the_working_canvas_leaves_nothing_behind_between_frames():
    renderer = Renderer()
    params = RenderParams(noise_sigma=0.0)
    cam = CameraSpec()
    first = renderer.render(cam, FIXED_SCENE, np.random.default_rng(0), params)
    first_kept = first.copy()
    other = random_scene(np.random.default_rng(5), BODIES)
    renderer.render(cam, other, np.random.default_rng(0), params)
    first[:] = 0  # the caller owns its frame: scribbling on it must not reach the renderer
    again = renderer.render(cam, FIXED_SCENE, np.random.default_rng(0), params)
    assert np.array_equal(again, first_kept)
    assert np.array_equal(again, Renderer().render(cam, FIXED_SCENE, np.random.default_rng(0), params))
    empty = renderer.render(cam, Scene(), np.random.default_rng(0), params)
    model = PinholeModel.from_spec(cam)
    assert np.array_equal(empty, renderer.background(model, DEFAULT_FIELD, default_field_markers(), params))


@pytest.mark.parametrize("sigma", [3.0, 12.0])
def test_noise_is_a_saturated_signed_add_of_the_configured_sigma(sigma):
    # the default sigma takes the single wrapping add plus saturated fix-up boxes; a large one the plain adds
    renderer = Renderer()
    cam = CameraSpec()
    clean = renderer.render(cam, FIXED_SCENE, np.random.default_rng(0), RenderParams(noise_sigma=0.0))
    noisy = renderer.render(cam, FIXED_SCENE, np.random.default_rng(11), RenderParams(noise_sigma=sigma))
    bank = renderer._noise
    pad = RenderParams().noise_bank_pad
    dy, dx = np.random.default_rng(11).integers(0, pad + 1, size=2)
    signed = bank.pos.astype(int) - bank.neg
    expected = np.clip(clean.astype(int) + signed[dy:dy + 720, dx:dx + 1280], 0, 255)
    assert np.array_equal(noisy, expected)
    assert (clean == 0).any() and (clean == 255).any()  # saturation was at stake (markers, hats, ball)
    flat = (noisy.astype(int) - clean)[300:420, 500:780]  # a patch of plain carpet: noise unclipped
    assert abs(flat.mean()) < 0.1 * sigma and abs(flat.std() / sigma - 1.0) < 0.05

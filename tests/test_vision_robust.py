"""Detection on frames degraded as real cameras degrade them (the lens known from its intrinsics): the small tank
hat under blur, camera shake and a 640x480 sensor, lens distortion, sensor noise; nothing invented."""

import math

import numpy as np
import pytest

from protege.runtime.geometry import CameraSpec, PinholeModel, wrap_angle
from protege.sim.render import Renderer, RenderParams, Scene, SceneRobot
from protege.vision_server.calibration import Intrinsics, calibrate_from_frames
from protege.vision_server.detect import Detector, DetectorParams
from protege.vision_server.hatfit import HatFitParams

# (hat id, hat size, hat height, body radius, start x, y, theta): two wheeled, two tanks, a humanoid
BODIES = [(1, 0.08, 0.12, 0.075, -0.9, 0.3, 0.3), (2, 0.08, 0.12, 0.075, 0.8, -0.4, 2.0),
          (3, 0.05, 0.06, 0.035, -0.2, -0.3, -1.0), (5, 0.05, 0.06, 0.035, 0.4, 0.45, 2.5),
          (4, 0.08, 0.34, 0.07, 0.0, 0.05, 1.2)]
HATS = {b[0]: (f"r{b[0]}", b[2], b[1]) for b in BODIES}


def _scenes(n: int) -> list[Scene]:
    """The robots drive slowly along curves (what tracking sees), the ball rolls."""
    out = []
    for k in range(n):
        robots = []
        for i, (hat, size, height, radius, x, y, th) in enumerate(BODIES):
            a = th + 0.03 * k * (1 if i % 2 else -1)
            robots.append(SceneRobot(hat, x + 0.004 * k * math.cos(a), y + 0.004 * k * math.sin(a), a, size, height,
                                     radius, vx=0.12 * math.cos(a), vy=0.12 * math.sin(a), omega=0.9))
        out.append(Scene(ball=(-0.5 + 0.01 * k, -0.05), robots=tuple(robots), ball_velocity=(0.3, 0.0)))
    return out


def _run(spec: CameraSpec, params: RenderParams, frames: int = 24, detector: DetectorParams = DetectorParams()):
    rng = np.random.default_rng(3)
    renderer = Renderer()
    model = PinholeModel.from_spec(spec)
    lens = Intrinsics.from_matrix(model.K.ravel(), list(spec.distortion()), spec.width, spec.height)
    cal = calibrate_from_frames([renderer.render(spec, Scene(), rng, params) for _ in range(3)], intrinsics=lens)
    det = Detector(cal, HATS, detector)
    visible: dict[int, int] = {}
    found: dict[int, int] = {}
    errors, headings, invented = [], [], 0
    for scene in _scenes(frames):
        vis = renderer.visible_hats(spec, scene, params=params)
        robots, _ = det.detect(renderer.render(spec, scene, rng, params))
        got = {r.hat_id: r for r in robots}
        invented += sum(1 for h in got if not vis.get(h, False))
        for truth in scene.robots:
            if not vis[truth.hat_id]:
                continue
            visible[truth.hat_id] = visible.get(truth.hat_id, 0) + 1
            d = got.get(truth.hat_id)
            if d is not None:
                found[truth.hat_id] = found.get(truth.hat_id, 0) + 1
                errors.append(math.hypot(d.x - truth.x, d.y - truth.y))
                headings.append(abs(math.degrees(wrap_angle(d.theta - truth.theta))))
    rates = {h: found.get(h, 0) / n for h, n in visible.items()}
    return rates, np.array(errors) * 1000, np.array(headings), invented, det


@pytest.mark.parametrize("name, spec, params", [
    ("gaussian blur 2 px", CameraSpec(), RenderParams(blur_sigma=2.0)),
    ("shake 5 px", CameraSpec(), RenderParams(shake_px=5.0, shake_angle_deg=30.0)),
    ("native 640x480", CameraSpec(width=640, height=480), RenderParams()),
])
def test_every_hat_is_found_where_aruco_alone_loses_the_tanks(name, spec, params):
    rates, err_mm, head, invented, det = _run(spec, params)
    assert invented == 0
    assert len(rates) == 5
    assert min(rates.values()) >= 0.95, rates  # the tank hats (3, 5) included
    assert np.median(err_mm) < 2.0 and np.percentile(err_mm, 95) < 5.0
    assert np.median(head) < 1.5
    assert det.stats["hats_fitted"] + det.stats["hats_fitted_new"] > 0  # found by fitting, not by ArUco
    # the lever matters: without fitting, ArUco misses tank hats under this condition
    plain, *_ = _run(spec, params, frames=8, detector=DetectorParams(fit=HatFitParams(enabled=False)))
    assert min(plain.get(3, 0.0), plain.get(5, 0.0)) < 0.9, plain


@pytest.mark.parametrize("dist", [(-0.25, 0.0, 0.0, 0.0, 0.0), (0.10, 0.0, 0.0, 0.0, 0.0)])
def test_a_measured_lens_gives_every_hat_within_a_millimetre(dist):
    rates, err_mm, head, invented, _ = _run(CameraSpec(dist=dist), RenderParams(), frames=12)
    assert invented == 0 and min(rates.values()) >= 0.99, rates
    assert np.median(err_mm) <= 1.0 and np.median(head) < 1.0


def test_noise_raises_arucos_threshold_so_specks_are_not_candidates():
    _, err_mm, _, invented, det = _run(CameraSpec(), RenderParams(noise_sigma=10.0), frames=6)
    assert invented == 0 and np.median(err_mm) < 1.5
    assert det.noise == pytest.approx(10.0 * 0.67, rel=0.15)  # a grey pixel's share of per-channel noise
    assert det._finder.threshold_constant > 20  # 3.5 x the noise, not OpenCV's fixed 7

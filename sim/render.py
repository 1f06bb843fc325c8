"""The simulated camera: a pure renderer of the field as an oblique pinhole camera sees it.

The vision server must not be able to tell this camera from a real one, so the
image is drawn with true perspective (every shape is a 3-D polygon projected
through :class:`~protege.runtime.geometry.PinholeModel`), anti-aliased at
sub-pixel precision, and then degraded with pixel noise, optional blur and a
lighting gain. Hats are real ArUco markers at each body's hat height, so hat
height parallax is in the picture exactly as a real camera would record it.

Speed matters (the sim renders every camera frame): the static background
(floor, lines, goals, calibration markers) is drawn once per camera and
cached; each frame copies it and draws only the robots and the ball, far to
near (painter's order). Noise comes from a per-shape bank of pre-drawn noise
read at a random offset, two saturating uint8 operations instead of millions of
fresh normal draws per frame.

Walls are not drawn: the calibration markers lie just outside them and a
solid wall would hide their near edges from a low camera.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from ..runtime.geometry import (
    ARUCO_DICTIONARY,
    DEFAULT_FIELD,
    CameraSpec,
    FieldMarker,
    FieldSpec,
    PinholeModel,
    default_field_markers,
    hat_corners,
    sphere_outline,
)

BGR = tuple[int, int, int]

#: Cells across an ArUco 4x4 marker including its one-cell black border.
MARKER_CELLS = 6
#: Fixed-point bits used for sub-pixel polygon vertices (cv2 `shift`).
_SHIFT = 4
_SCALE = float(1 << _SHIFT)
#: Near-plane distance (m, camera z) against which polygons are clipped before projection.
_NEAR = 0.02


@dataclass(frozen=True)
class RenderParams:
    """Everything about how the camera image looks, with defaults for a plain indoor field."""

    noise_sigma: float = 3.0  # gaussian pixel noise, grey levels (0 = none)
    blur_sigma: float = 0.0  # gaussian blur in px after drawing (0 = sharp)
    gain: float = 1.0  # lighting: pixel values are multiplied by this ...
    bias: float = 0.0  # ... and this is added (grey levels), before noise
    floor_bgr: BGR = (48, 128, 58)  # green carpet
    surround_bgr: BGR = (70, 72, 75)  # grey floor beyond the carpet
    carpet_margin: float = 0.40  # m the carpet extends beyond the field boundary
    line_bgr: BGR = (235, 235, 235)  # field lines
    goal_area_depth: float = 0.25  # m, goal area box in front of each goal
    goal_area_width: float = 0.80  # m
    attack_goal_bgr: BGR = (30, 200, 230)  # yellow goal at +x
    own_goal_bgr: BGR = (200, 120, 30)  # blue goal at -x
    marker_margin_cells: float = 1.0  # white margin around every ArUco marker, in marker cells
    ball_bgr: BGR = (0, 120, 255)  # orange
    hat_top_bgr_delta: int = 25  # a body's top disc is this much lighter than its sides
    circle_segments: int = 48  # polygon segments for circles (centre circle, ball, bodies)
    noise_bank_pad: int = 64  # px of extra noise around the frame, for random offsets


@dataclass(frozen=True)
class SceneRobot:
    """One robot as the camera sees it: a dark cylinder with an ArUco hat on top."""

    hat_id: int
    x: float
    y: float
    theta: float
    hat_size: float  # m, side of the black ArUco square
    hat_height: float  # m above the floor
    body_radius: float  # m
    body_bgr: BGR = (45, 45, 50)


@dataclass(frozen=True)
class Scene:
    """The moving things in one frame; the field itself is static."""

    ball: tuple[float, float] | None = None
    robots: tuple[SceneRobot, ...] = ()
    field: FieldSpec = DEFAULT_FIELD
    markers: tuple[FieldMarker, ...] | None = None  # None: geometry.default_field_markers(field)

    def field_markers(self) -> tuple[FieldMarker, ...]:
        return default_field_markers(self.field) if self.markers is None else self.markers


# ------------------------------------------------------------------ helpers


def _as_model(camera: CameraSpec | PinholeModel) -> PinholeModel:
    return PinholeModel.from_spec(camera) if isinstance(camera, CameraSpec) else camera


def _camera_key(model: PinholeModel) -> tuple:
    return (model.width, model.height, model.K.tobytes(), model.R.tobytes(), model.t.tobytes())


def _clip_near(model: PinholeModel, pts: np.ndarray) -> np.ndarray:
    """Clip a closed 3-D polygon against the camera's near plane (Sutherland-Hodgman); returns camera coords."""
    cam = pts @ model.R.T + model.t
    z = cam[:, 2]
    if np.all(z >= _NEAR):
        return cam
    out = []
    n = len(cam)
    for i in range(n):
        a, b = cam[i], cam[(i + 1) % n]
        a_in, b_in = a[2] >= _NEAR, b[2] >= _NEAR
        if a_in:
            out.append(a)
        if a_in != b_in:
            s = (_NEAR - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out) if out else np.empty((0, 3))


def _project_polygon(model: PinholeModel, pts: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of a 3-D polygon after near-plane clipping (empty when wholly behind)."""
    cam = _clip_near(model, np.asarray(pts, dtype=float))
    if len(cam) < 3:
        return np.empty((0, 2))
    uv = cam @ model.K.T
    return uv[:, :2] / uv[:, 2:3]


def _fixed(uv: np.ndarray) -> np.ndarray:
    lim = 1 << 26  # keep far-off vertices inside int32 after the shift
    return np.clip(np.round(uv * _SCALE), -lim, lim).astype(np.int32)


def _fill(img: np.ndarray, uv: np.ndarray, colour: BGR, convex: bool = True) -> None:
    if len(uv) < 3:
        return
    pts = _fixed(uv)
    if convex:
        cv2.fillConvexPoly(img, pts, colour, cv2.LINE_AA, _SHIFT)
    else:
        cv2.fillPoly(img, [pts], colour, cv2.LINE_AA, _SHIFT)


def _circle3d(cx: float, cy: float, z: float, r: float, n: int) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a), np.full(n, z)], axis=1)


def _rect3d(x0: float, y0: float, x1: float, y1: float, z: float = 0.0) -> np.ndarray:
    return np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=float)


def sphere_silhouette(model: PinholeModel, centre: Sequence[float], radius: float, n: int = 48) -> np.ndarray:
    """Pixels of a sphere's outline: the circle where rays from the camera graze the sphere."""
    ring = sphere_outline(model.centre, centre, radius, n)
    if ring is None:
        return np.empty((0, 2))
    return _project_polygon(model, ring)


# ------------------------------------------------------------------ marker bitmaps


class _MarkerBitmaps:
    """ArUco bitmaps with a white margin, as a mipmap, so warping never aliases.

    Bilinear warping from a bitmap much larger than its footprint aliases its
    edges (and biases corner positions); picking the level that is just larger
    than the footprint makes bilinear sampling close to area sampling.
    """

    BASE_CELL_PX = 32

    def __init__(self, margin_cells: float) -> None:
        self.margin_cells = margin_cells
        self._dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, ARUCO_DICTIONARY))
        self._levels: dict[int, list[np.ndarray]] = {}

    def total_cells(self) -> float:
        return MARKER_CELLS + 2.0 * self.margin_cells

    def levels(self, marker_id: int) -> list[np.ndarray]:
        levels = self._levels.get(marker_id)
        if levels is None:
            cell = self.BASE_CELL_PX
            core = cv2.aruco.generateImageMarker(self._dictionary, marker_id, MARKER_CELLS * cell, borderBits=1)
            m = int(round(self.margin_cells * cell))
            img = cv2.copyMakeBorder(core, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
            bgra = np.dstack([img, img, img, np.full_like(img, 255)])
            levels = [bgra]
            while levels[-1].shape[0] > 12:
                s = levels[-1].shape[0] // 2
                levels.append(cv2.resize(levels[-1], (s, s), interpolation=cv2.INTER_AREA))
            self._levels[marker_id] = levels
        return levels

    def pick(self, marker_id: int, footprint_px: float) -> np.ndarray:
        best = None
        for level in self.levels(marker_id):  # largest first
            if level.shape[0] >= footprint_px or best is None:
                best = level
            else:
                break
        return best


def _warp_bitmap(img: np.ndarray, bitmap: np.ndarray, quad_px: np.ndarray) -> None:
    """Warp a BGRA bitmap onto the image so its corners land on quad_px (TL, TR, BR, BL), alpha-blended."""
    h, w = img.shape[:2]
    x0 = max(int(math.floor(quad_px[:, 0].min())) - 1, 0)
    y0 = max(int(math.floor(quad_px[:, 1].min())) - 1, 0)
    x1 = min(int(math.ceil(quad_px[:, 0].max())) + 2, w)
    y1 = min(int(math.ceil(quad_px[:, 1].max())) + 2, h)
    if x1 <= x0 or y1 <= y0:
        return
    s = bitmap.shape[0]
    src = np.array([[-0.5, -0.5], [s - 0.5, -0.5], [s - 0.5, s - 0.5], [-0.5, s - 0.5]], dtype=np.float32)
    dst = (quad_px - np.array([x0, y0])).astype(np.float32)
    hom = cv2.getPerspectiveTransform(src, dst)
    warped = cv2.warpPerspective(bitmap, hom, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
    roi = img[y0:y1, x0:x1]
    alpha = warped[:, :, 3:4].astype(np.float32) * (1.0 / 255.0)
    blended = roi.astype(np.float32) * (1.0 - alpha) + warped[:, :, :3].astype(np.float32) * alpha
    roi[:] = np.clip(blended + 0.5, 0, 255).astype(np.uint8)


# ------------------------------------------------------------------ the renderer


@dataclass
class _Drawable:
    depth: float
    kind: str  # "robot" | "ball"
    robot: SceneRobot | None = None
    silhouette: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))


class Renderer:
    """Draws frames; holds the per-camera background cache and the noise bank."""

    def __init__(self, max_cached_cameras: int = 8) -> None:
        self._backgrounds: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._max = max_cached_cameras
        self._bitmaps: dict[float, _MarkerBitmaps] = {}
        self._noise: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    # ---------------------------------------------------------- public
    def render(self, camera: CameraSpec | PinholeModel, scene: Scene, rng: np.random.Generator,
               params: RenderParams = RenderParams()) -> np.ndarray:
        """One BGR uint8 frame (H, W, 3) of `scene` seen by `camera`."""
        model = _as_model(camera)
        img = self.background(model, scene.field, scene.field_markers(), params).copy()
        for item in self._drawables(model, scene, params):
            if item.kind == "ball":
                _fill(img, item.silhouette, params.ball_bgr)
            else:
                self._draw_robot(img, model, item.robot, params)
        if params.gain != 1.0 or params.bias != 0.0:
            img = cv2.convertScaleAbs(img, alpha=params.gain, beta=params.bias)
        if params.blur_sigma > 0.0:
            img = cv2.GaussianBlur(img, (0, 0), params.blur_sigma)
        if params.noise_sigma > 0.0:
            self._add_noise(img, rng, params)
        return img

    def visible_hats(self, camera: CameraSpec | PinholeModel, scene: Scene, min_margin_px: float = 2.0,
                     params: RenderParams = RenderParams()) -> dict[int, bool]:
        """For each hat: wholly inside the image (with a margin) and not overlapped by anything nearer.

        This is the ground truth of what a detector can be asked to find.
        """
        model = _as_model(camera)
        items = self._drawables(model, scene, params)  # far to near
        bitmaps = self._bitmap_set(params)
        out: dict[int, bool] = {}
        for i, item in enumerate(items):
            if item.kind != "robot":
                continue
            r = item.robot
            quad = model.project(hat_corners(r.x, r.y, r.theta, r.hat_size * bitmaps.total_cells() / MARKER_CELLS,
                                             r.hat_height))
            ok = bool(np.all(np.isfinite(quad)))
            if ok:
                ok = bool(np.all(quad[:, 0] >= min_margin_px) and np.all(quad[:, 0] <= model.width - 1 - min_margin_px)
                          and np.all(quad[:, 1] >= min_margin_px)
                          and np.all(quad[:, 1] <= model.height - 1 - min_margin_px))
            if ok:
                hat_poly = quad.astype(np.float32)
                for nearer in items[i + 1:]:
                    if len(nearer.silhouette) < 3:
                        continue
                    area, _ = cv2.intersectConvexConvex(hat_poly, nearer.silhouette.astype(np.float32))
                    if area > 0.5:
                        ok = False
                        break
            out[r.hat_id] = ok
        return out

    def ball_visible(self, camera: CameraSpec | PinholeModel, scene: Scene, max_hidden: float = 0.25,
                     params: RenderParams = RenderParams()) -> bool:
        """The ball is in the image and at most `max_hidden` of its outline is covered by nearer things."""
        model = _as_model(camera)
        items = self._drawables(model, scene, params)
        for i, item in enumerate(items):
            if item.kind != "ball":
                continue
            sil = item.silhouette.astype(np.float32)
            if len(sil) < 3 or sil[:, 0].min() < 0 or sil[:, 1].min() < 0 or sil[:, 0].max() > model.width - 1 \
                    or sil[:, 1].max() > model.height - 1:
                return False
            area = abs(cv2.contourArea(sil))
            hidden = 0.0
            for nearer in items[i + 1:]:
                if len(nearer.silhouette) >= 3:
                    hidden += cv2.intersectConvexConvex(sil, nearer.silhouette.astype(np.float32))[0]
            return hidden <= max_hidden * area
        return False

    def background(self, model: PinholeModel, spec: FieldSpec, markers: Sequence[FieldMarker],
                   params: RenderParams) -> np.ndarray:
        """The static picture for one camera (cached; do not modify the returned array)."""
        key = (_camera_key(model), spec, tuple(markers), params.floor_bgr, params.surround_bgr, params.carpet_margin,
               params.line_bgr, params.goal_area_depth, params.goal_area_width, params.attack_goal_bgr,
               params.own_goal_bgr, params.marker_margin_cells, params.circle_segments)
        bg = self._backgrounds.get(key)
        if bg is not None:
            self._backgrounds.move_to_end(key)
            return bg
        bg = self._draw_background(model, spec, markers, params)
        bg.setflags(write=False)
        self._backgrounds[key] = bg
        while len(self._backgrounds) > self._max:
            self._backgrounds.popitem(last=False)
        return bg

    # ---------------------------------------------------------- static parts
    def _draw_background(self, model: PinholeModel, spec: FieldSpec, markers: Sequence[FieldMarker],
                         params: RenderParams) -> np.ndarray:
        img = np.empty((model.height, model.width, 3), np.uint8)
        img[:] = params.surround_bgr
        hl, hw, lw = spec.half_length, spec.half_width, spec.line_width
        m = params.carpet_margin
        _fill(img, _project_polygon(model, _rect3d(-hl - m, -hw - m, hl + m, hw + m)), params.floor_bgr)
        # goals: coloured floor of the net and its three low walls
        for sign, colour in ((1.0, params.attack_goal_bgr), (-1.0, params.own_goal_bgr)):
            gx0, gx1 = sign * hl, sign * (hl + spec.goal_depth)
            gy = spec.goal_width / 2.0
            _fill(img, _project_polygon(model, _rect3d(min(gx0, gx1), -gy, max(gx0, gx1), gy)),
                  tuple(int(c * 0.6) for c in colour))
        # lines: boundary, halfway line, goal areas, centre circle
        lines = [
            _rect3d(-hl, hw - lw, hl, hw), _rect3d(-hl, -hw, hl, -hw + lw),
            _rect3d(-hl, -hw, -hl + lw, hw), _rect3d(hl - lw, -hw, hl, hw),
            _rect3d(-lw / 2, -hw, lw / 2, hw),
        ]
        ad, aw = params.goal_area_depth, params.goal_area_width / 2.0
        for sign in (1.0, -1.0):
            x_line = sign * (hl - ad)
            lines.append(_rect3d(min(x_line, x_line - sign * lw), -aw, max(x_line, x_line - sign * lw), aw))
            xa, xb = sorted((sign * hl, x_line))
            lines.append(_rect3d(xa, aw - lw, xb, aw))
            lines.append(_rect3d(xa, -aw, xb, -aw + lw))
        for rect in lines:
            _fill(img, _project_polygon(model, rect), params.line_bgr)
        n = max(params.circle_segments * 2, 32)
        r = spec.centre_circle_radius
        _fill(img, _project_polygon(model, _circle3d(0, 0, 0, r, n)), params.line_bgr, convex=False)
        _fill(img, _project_polygon(model, _circle3d(0, 0, 0, r - lw, n)), params.floor_bgr, convex=False)
        _fill(img, _project_polygon(model, _circle3d(0, 0, 0, lw, 16)), params.line_bgr)
        # goal walls (3-D), far ones first
        walls = []
        for sign, colour in ((1.0, params.attack_goal_bgr), (-1.0, params.own_goal_bgr)):
            gx0, gx1, gy, h = sign * hl, sign * (hl + spec.goal_depth), spec.goal_width / 2.0, spec.wall_height
            walls.append((np.array([[gx1, -gy, 0], [gx1, gy, 0], [gx1, gy, h], [gx1, -gy, h]]), colour))
            for y in (-gy, gy):
                walls.append((np.array([[gx0, y, 0], [gx1, y, 0], [gx1, y, h], [gx0, y, h]]), colour))
        walls.sort(key=lambda w: -float(np.linalg.norm(w[0].mean(axis=0) - model.centre)))
        for quad, colour in walls:
            _fill(img, _project_polygon(model, quad), colour)
        # calibration markers lying on the floor
        bitmaps = self._bitmap_set(params)
        for marker in markers:
            total = marker.size * bitmaps.total_cells() / MARKER_CELLS
            corners = FieldMarker(marker.marker_id, marker.x, marker.y, total).corners()
            if np.any((corners @ model.R.T + model.t)[:, 2] < _NEAR):
                continue
            quad = model.project(corners)
            side = float(np.max(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1)))
            _warp_bitmap(img, bitmaps.pick(marker.marker_id, side), quad)
        return img

    # ---------------------------------------------------------- moving parts
    def _bitmap_set(self, params: RenderParams) -> _MarkerBitmaps:
        b = self._bitmaps.get(params.marker_margin_cells)
        if b is None:
            b = self._bitmaps[params.marker_margin_cells] = _MarkerBitmaps(params.marker_margin_cells)
        return b

    def _drawables(self, model: PinholeModel, scene: Scene, params: RenderParams) -> list[_Drawable]:
        items: list[_Drawable] = []
        cam = model.centre
        n = params.circle_segments // 2
        for r in scene.robots:
            pts = np.vstack([_circle3d(r.x, r.y, 0.0, r.body_radius, n),
                             _circle3d(r.x, r.y, r.hat_height, r.body_radius, n)])
            uv = model.project(pts)
            sil = np.empty((0, 2))
            if np.all(np.isfinite(uv)):
                sil = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(float)
            depth = float(np.linalg.norm(np.array([r.x, r.y, r.hat_height / 2.0]) - cam))
            items.append(_Drawable(depth, "robot", r, sil))
        if scene.ball is not None:
            br = scene.field.ball_radius
            centre = (scene.ball[0], scene.ball[1], br)
            sil = sphere_silhouette(model, centre, br, params.circle_segments)
            items.append(_Drawable(float(np.linalg.norm(np.asarray(centre) - cam)), "ball", None, sil))
        items.sort(key=lambda d: -d.depth)
        return items

    def _draw_robot(self, img: np.ndarray, model: PinholeModel, r: SceneRobot, params: RenderParams) -> None:
        n = params.circle_segments // 2
        bottom = _circle3d(r.x, r.y, 0.0, r.body_radius, n)
        top = _circle3d(r.x, r.y, r.hat_height, r.body_radius, n)
        cam = np.vstack([bottom, top]) @ model.R.T + model.t
        if np.any(cam[:, 2] < _NEAR):
            return  # a body touching the camera's near plane is not drawn
        uv = model.project(np.vstack([bottom, top]))
        hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(float)
        _fill(img, hull, r.body_bgr)
        d = params.hat_top_bgr_delta
        _fill(img, model.project(top), tuple(min(255, c + d) for c in r.body_bgr))
        bitmaps = self._bitmap_set(params)
        total = r.hat_size * bitmaps.total_cells() / MARKER_CELLS
        quad = model.project(hat_corners(r.x, r.y, r.theta, total, r.hat_height))
        side = float(np.max(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1)))
        _warp_bitmap(img, bitmaps.pick(r.hat_id, side), quad)

    def _add_noise(self, img: np.ndarray, rng: np.random.Generator, params: RenderParams) -> None:
        h, w = img.shape[:2]
        pad = params.noise_bank_pad
        key = (h, w, img.shape[2] if img.ndim == 3 else 1, params.noise_sigma, pad)
        bank = self._noise.get(key)
        if bank is None:
            # drawn once per shape from a fixed seed; frames differ by a random offset into it
            gen = np.random.default_rng(0x5EED)
            noise = gen.normal(0.0, params.noise_sigma, size=(h + pad, w + pad) + img.shape[2:])
            noise = np.clip(np.round(noise), -255, 255)
            bank = (np.maximum(noise, 0).astype(np.uint8), np.maximum(-noise, 0).astype(np.uint8))
            self._noise = {key: bank}  # keep one bank: frames of one shape dominate
        dy, dx = (int(v) for v in rng.integers(0, pad + 1, size=2))
        pos, neg = bank[0][dy:dy + h, dx:dx + w], bank[1][dy:dy + h, dx:dx + w]
        cv2.add(img, pos, dst=img)
        cv2.subtract(img, neg, dst=img)


_DEFAULT_RENDERER = Renderer()


def render(camera: CameraSpec | PinholeModel, scene: Scene, rng: np.random.Generator,
           params: RenderParams = RenderParams()) -> np.ndarray:
    """One BGR uint8 frame of `scene` seen by `camera` (module-level renderer with a shared cache)."""
    return _DEFAULT_RENDERER.render(camera, scene, rng, params)


def visible_hats(camera: CameraSpec | PinholeModel, scene: Scene, min_margin_px: float = 2.0) -> dict[int, bool]:
    """Which hats a detector can be expected to find (wholly in view, not occluded)."""
    return _DEFAULT_RENDERER.visible_hats(camera, scene, min_margin_px)


def ball_visible(camera: CameraSpec | PinholeModel, scene: Scene, max_hidden: float = 0.25) -> bool:
    """Whether a detector can be expected to find the ball (in view, mostly unoccluded)."""
    return _DEFAULT_RENDERER.ball_visible(camera, scene, max_hidden)


def random_scene(rng: np.random.Generator, bodies: Sequence[tuple[int, float, float, float]],
                 spec: FieldSpec = DEFAULT_FIELD, margin: float = 0.1, ball: bool = True) -> Scene:
    """A scene with robots at random, non-overlapping places (for tests and benchmarks).

    `bodies` lists (hat_id, hat_size, hat_height, body_radius) per robot.
    """
    robots: list[SceneRobot] = []
    for hat_id, size, height, radius in bodies:
        for _ in range(1000):
            x = rng.uniform(-spec.half_length + margin, spec.half_length - margin)
            y = rng.uniform(-spec.half_width + margin, spec.half_width - margin)
            if all(math.hypot(x - r.x, y - r.y) > r.body_radius + radius + 0.05 for r in robots):
                break
        else:
            raise ValueError("cannot place the robots without overlap")
        robots.append(SceneRobot(hat_id, x, y, float(rng.uniform(-math.pi, math.pi)), size, height, radius))
    ball_xy = None
    if ball:
        for _ in range(1000):
            bx = rng.uniform(-spec.half_length + margin, spec.half_length - margin)
            by = rng.uniform(-spec.half_width + margin, spec.half_width - margin)
            if all(math.hypot(bx - r.x, by - r.y) > r.body_radius + spec.ball_radius + 0.03 for r in robots):
                ball_xy = (float(bx), float(by))
                break
    return Scene(ball=ball_xy, robots=tuple(robots), field=spec)

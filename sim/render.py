"""The simulated camera: a pure renderer of the field as an oblique pinhole camera sees it.

The vision server must not be able to tell this camera from a real one, so the
image is drawn with true perspective (every shape is a 3-D polygon projected
through :class:`~protege.runtime.geometry.PinholeModel`), anti-aliased at
sub-pixel precision, and then degraded with pixel noise, optional blur and a
lighting gain. Hats are real ArUco markers at each body's hat height, so hat
height parallax is in the picture exactly as a real camera would record it.

Speed matters (the sim renders every camera frame): the static background
(floor, lines, goals, calibration markers) is drawn once per camera and
cached. Each frame draws only the robots and the ball, far to near (painter's
order), onto a per-camera canvas that is the background except where the
previous frame drew (those boxes are restored first, so no full-frame copy).
All robots' points are projected in one batch. Noise comes from a per-shape
bank of pre-drawn noise read at a random offset, instead of millions of new
normal draws per frame: one wrapping uint8 add writes the fresh output frame,
and the few boxes whose pixels could over- or underflow (markers, hats, the
ball) are redone with saturating adds, so the result is exactly a saturated
signed add.

Walls are not drawn: the calibration markers lie just outside them and a
solid wall would hide their near edges from a low camera.

Real optics are camera and render options, so the vision server can be
tested against what a real camera records: lens distortion (the camera's
``dist``: the scene is drawn on an ideal pinhole canvas large enough for the
lens's view, then remapped through OpenCV's distortion model), motion blur
from each body's own velocity during the exposure (``exposure_s``: the moving
things are drawn at several instants of the exposure and averaged), camera
shake (a linear blur of the whole frame), defocus (a disc), Gaussian blur,
and sensor noise that grows with the signal (``shot_noise``) on top of the
constant read noise. A printed calibration board (a ChArUco or chessboard
bitmap at a 3-D pose) can be put in the scene, so intrinsics calibration is
tested end to end on frames of known intrinsics.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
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
    merge_rects,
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
    # real-camera degradations (all off by default)
    exposure_s: float = 0.0  # s the shutter is open: moving bodies and the ball smear along their velocity
    motion_blur_step_px: float = 0.5  # sub-frames are drawn this many px of motion apart (more = cheaper, coarser)
    motion_blur_max_steps: int = 24  # at most this many sub-frames per frame
    shake_px: float = 0.0  # linear blur of the whole frame (camera shake), length in px (0 = none)
    shake_angle_deg: float = 0.0  # direction of the shake in the image, deg from +x
    defocus_radius_px: float = 0.0  # defocus: the frame is convolved with a disc of this radius (0 = in focus)
    shot_noise: float = 0.0  # signal-dependent noise: variance grows by this many grey levels^2 per grey level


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
    vx: float = 0.0  # m/s, field frame: with RenderParams.exposure_s the body smears along this
    vy: float = 0.0
    omega: float = 0.0  # rad/s


@dataclass(frozen=True, eq=False)
class SceneBoard:
    """A flat printed board (a ChArUco or chessboard calibration target) somewhere in front of the camera.

    `bitmap` is the printed sheet (gray or BGR uint8, margins included) and `corners` the world positions
    (4, 3) of its top-left, top-right, bottom-right and bottom-left edges. It is drawn in front of everything.
    """

    bitmap: np.ndarray
    corners: np.ndarray


@dataclass(frozen=True)
class Scene:
    """The moving things in one frame; the field itself is static."""

    ball: tuple[float, float] | None = None
    robots: tuple[SceneRobot, ...] = ()
    field: FieldSpec = DEFAULT_FIELD
    markers: tuple[FieldMarker, ...] | None = None  # None: geometry.default_field_markers(field)
    ball_velocity: tuple[float, float] = (0.0, 0.0)  # m/s: with RenderParams.exposure_s the ball smears
    boards: tuple[SceneBoard, ...] = ()  # calibration boards held up in front of the camera

    def field_markers(self) -> tuple[FieldMarker, ...]:
        return _default_markers(self.field) if self.markers is None else self.markers


@functools.lru_cache(maxsize=8)
def _default_markers(spec: FieldSpec) -> tuple[FieldMarker, ...]:
    return default_field_markers(spec)  # the same few fields every frame: built once each


# ------------------------------------------------------------------ helpers


def _as_model(camera: CameraSpec | PinholeModel) -> PinholeModel:
    return PinholeModel.from_spec(camera) if isinstance(camera, CameraSpec) else camera


def _camera_key(model: PinholeModel) -> tuple:
    dist = b"" if model.dist is None else model.dist.tobytes()
    return (model.width, model.height, model.K.tobytes(), model.R.tobytes(), model.t.tobytes(), dist)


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
    px = np.rint(uv * _SCALE)
    if not np.abs(px).max() < lim:  # rare: only vertices far outside the image
        np.clip(px, -lim, lim, out=px)
    return px.astype(np.int32)


def _fill(img: np.ndarray, uv: np.ndarray, colour: BGR, convex: bool = True) -> None:
    if len(uv) < 3:
        return
    pts = _fixed(uv)
    if convex:
        cv2.fillConvexPoly(img, pts, colour, cv2.LINE_AA, _SHIFT)
    else:
        cv2.fillPoly(img, [pts], colour, cv2.LINE_AA, _SHIFT)


_UNIT_CIRCLES: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _unit_circle(n: int) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of n angles evenly around the circle (cached: every frame uses the same few n)."""
    cs = _UNIT_CIRCLES.get(n)
    if cs is None:
        a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
        cs = _UNIT_CIRCLES[n] = (np.cos(a), np.sin(a))
    return cs


def _circle3d(cx: float, cy: float, z: float, r: float, n: int) -> np.ndarray:
    cos, sin = _unit_circle(n)
    return np.stack([cx + r * cos, cy + r * sin, np.full(n, z)], axis=1)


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


_BITMAP_SRC: dict[int, np.ndarray] = {}


def _bitmap_corners(side: int, height: int | None = None) -> np.ndarray:
    """Outer pixel corners of a bitmap (TL, TR, BR, BL), cached per size (square unless `height` differs)."""
    key = side if height is None or height == side else (side, height)
    src = _BITMAP_SRC.get(key)
    if src is None:
        s, t = side - 0.5, (side if height is None else height) - 0.5
        src = _BITMAP_SRC[key] = np.array([[-0.5, -0.5], [s, -0.5], [s, t], [-0.5, t]], dtype=np.float32)
    return src


def _longest_side(quad_px: np.ndarray) -> float:
    d = quad_px - quad_px[[3, 0, 1, 2]]
    return float(np.sqrt((d * d).sum(axis=1).max()))


def _warp_bitmap(img: np.ndarray, bitmap: np.ndarray, quad_px: np.ndarray) -> None:
    """Warp a BGRA bitmap onto the image so its corners land on quad_px (TL, TR, BR, BL), alpha-blended.

    Only the quad's bounding box is warped and blended (in OpenCV, uint8 in and out).
    """
    h, w = img.shape[:2]
    xs, ys = quad_px[:, 0], quad_px[:, 1]
    x0 = max(int(math.floor(xs.min())) - 1, 0)
    y0 = max(int(math.floor(ys.min())) - 1, 0)
    x1 = min(int(math.ceil(xs.max())) + 2, w)
    y1 = min(int(math.ceil(ys.max())) + 2, h)
    if x1 <= x0 or y1 <= y0:
        return
    dst = (quad_px - np.array([x0, y0])).astype(np.float32)
    hom = cv2.getPerspectiveTransform(_bitmap_corners(bitmap.shape[1], bitmap.shape[0]), dst)
    warped = cv2.warpPerspective(bitmap, hom, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
    alpha = cv2.extractChannel(warped, 3).astype(np.float32)
    alpha *= np.float32(1.0 / 255.0)
    roi = img[y0:y1, x0:x1]
    cv2.blendLinear(roi, cv2.cvtColor(warped, cv2.COLOR_BGRA2BGR), 1.0 - alpha, alpha, dst=roi)


def _boxes(uv: np.ndarray, width: int, height: int) -> list[tuple[int, int, int, int] | None]:
    """Per point set uv[i] (K, 2): the pixel box (x0, y0, x1, y1), clipped to the image, holding everything
    drawn from those points; None when off-image (or not finite).

    The margin covers anti-aliasing (1 px) and the hat warp's own box (-1/+2 px).
    """
    lo, hi = uv.min(axis=1), uv.max(axis=1)
    ok = np.all(np.isfinite(lo), axis=1) & np.all(np.isfinite(hi), axis=1)
    lo = np.floor(np.where(ok[:, None], lo, 0.0)) - 2
    hi = np.ceil(np.where(ok[:, None], hi, 0.0)) + 3
    size = (width, height)
    lo = np.clip(lo, 0, size).astype(int).tolist()
    hi = np.clip(hi, 0, size).astype(int).tolist()
    return [(x0, y0, x1, y1) if good and x1 > x0 and y1 > y0 else None
            for good, (x0, y0), (x1, y1) in zip(ok.tolist(), lo, hi)]


# ------------------------------------------------------------------ the renderer

#: Hat corners (TL, TR, BR, BL) in half-sides along (forward, left), as geometry.hat_corners orders them.
_HAT_FORWARD = np.array([1.0, 1.0, -1.0, -1.0])
_HAT_LEFT = np.array([1.0, -1.0, -1.0, 1.0])


@dataclass
class _Drawable:
    depth: float
    kind: str  # "robot" | "ball"
    robot: SceneRobot | None = None
    silhouette: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    box: tuple[int, int, int, int] | None = None  # pixels drawing touches; None: nothing is drawn
    top: np.ndarray | None = None  # robot: pixels of the top disc
    hat_quad: np.ndarray | None = None  # robot: pixels of the hat's corners (margin included)


@dataclass
class _Canvas:
    """A camera's working image: its background plus the last frame's moving things, inside `dirty`."""

    background: np.ndarray
    image: np.ndarray
    dirty: list[tuple[int, int, int, int]] = field(default_factory=list)
    risky: tuple[tuple, list[tuple[int, int, int, int]] | None] | None = None  # (bank key, boxes) of the background

    def risky_boxes(self, bank: "_NoiseBank") -> list[tuple[int, int, int, int]] | None:
        """Boxes of the background a wrapping add of `bank` could overflow (None: too many, add saturated)."""
        if self.risky is None or self.risky[0] != bank.key:
            self.risky = (bank.key, _risky_boxes(self.background, bank.max_pos, bank.max_neg))
        return self.risky[1]

    def clean(self) -> np.ndarray:
        bg, img = self.background, self.image
        for x0, y0, x1, y1 in self.dirty:
            img[y0:y1, x0:x1] = bg[y0:y1, x0:x1]
        self.dirty.clear()
        return img


@dataclass
class _Optics:
    """How a camera with lens distortion makes its frame from an ideal pinhole canvas."""

    ideal: PinholeModel  # the canvas: the camera's focal length, big enough for everything the lens sees
    offset: np.ndarray  # (2,) canvas pixel = ideal pixel of the camera - offset
    map1: np.ndarray  # cv2.remap maps (fixed point): for each frame pixel, where on the canvas to read
    map2: np.ndarray


_OPTICS_CACHE: OrderedDict[tuple, _Optics] = OrderedDict()  # shared by every renderer: solving a lens takes ~1 s
_OPTICS_LOCK = threading.Lock()


def _cached_optics(model: PinholeModel) -> _Optics:
    key = _camera_key(model)
    with _OPTICS_LOCK:
        optics = _OPTICS_CACHE.get(key)
        if optics is not None:
            _OPTICS_CACHE.move_to_end(key)
            return optics
    optics = _optics(model)
    with _OPTICS_LOCK:
        _OPTICS_CACHE[key] = optics
        while len(_OPTICS_CACHE) > 8:
            _OPTICS_CACHE.popitem(last=False)
    return optics


def _optics(model: PinholeModel, max_canvas_scale: float = 3.0) -> _Optics:
    """The canvas and remap of a distorted camera: every frame pixel is traced back through the lens
    (exact inverse of OpenCV's model); pixels with no inverse (beyond a strong barrel lens's fold) stay black."""
    w, h = model.width, model.height
    ideal = _ideal_map(model).reshape(-1, 2)
    ok = np.all(np.isfinite(ideal), axis=1)
    if not ok.any():
        raise ValueError("the lens distortion maps no pixel of the frame back to the scene")
    lo = np.floor(ideal[ok].min(axis=0)) - 2.0
    hi = np.ceil(ideal[ok].max(axis=0)) + 2.0
    # a lens so strong that the canvas would be huge only sees its centre sharply anyway: clamp
    lo = np.maximum(lo, [-(max_canvas_scale - 1) / 2 * w, -(max_canvas_scale - 1) / 2 * h])
    hi = np.minimum(hi, [(max_canvas_scale + 1) / 2 * w, (max_canvas_scale + 1) / 2 * h])
    K = model.K.copy()
    K[0, 2] -= lo[0]
    K[1, 2] -= lo[1]
    canvas = PinholeModel(K, model.R, model.t, int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1)
    maps = np.where(ok[:, None], ideal - lo, -16.0).astype(np.float32).reshape(h, w, 2)
    map1, map2 = cv2.convertMaps(maps[:, :, 0], maps[:, :, 1], cv2.CV_16SC2)
    return _Optics(canvas, lo, map1, map2)


def _ideal_map(model: PinholeModel, step: int = 4) -> np.ndarray:
    """For every frame pixel (H, W, 2), the ideal pinhole pixel the lens took it from.

    The lens's inverse is smooth, so it is solved exactly on a grid every `step` px and interpolated
    bilinearly in between (error < 0.02 px, far below what a detector resolves); pixels
    within two grid cells of where the lens has no inverse, or bends too fast for that, are solved exactly.
    """
    w, h = model.width, model.height
    xs = np.append(np.arange(0, w - 1, step, dtype=float), w - 1.0)
    ys = np.append(np.arange(0, h - 1, step, dtype=float), h - 1.0)
    coarse = model.to_ideal(np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)).reshape(len(ys), len(xs), 2)
    u, v = np.arange(w, dtype=float), np.arange(h, dtype=float)
    iu = np.minimum(np.searchsorted(xs, u, side="right") - 1, len(xs) - 2)
    iv = np.minimum(np.searchsorted(ys, v, side="right") - 1, len(ys) - 2)
    fu = ((u - xs[iu]) / (xs[iu + 1] - xs[iu]))[None, :, None]
    fv = ((v - ys[iv]) / (ys[iv + 1] - ys[iv]))[:, None, None]
    rows = coarse[:, iu] * (1 - fu) + coarse[:, iu + 1] * fu  # along x on the grid's rows: small
    out = rows[iv] * (1 - fv) + rows[iv + 1] * fv  # then along y: separable bilinear
    # near the fold of a strong barrel lens the inverse bends sharply: solve the cells around it exactly
    # (and wherever the grid's second differences say bilinear interpolation would be off by > 0.02 px)
    curvy = ~np.all(np.isfinite(coarse), axis=2)
    with np.errstate(invalid="ignore"):
        d2u = np.abs(coarse[:, 2:] - 2 * coarse[:, 1:-1] + coarse[:, :-2]).max(axis=2)
        d2v = np.abs(coarse[2:] - 2 * coarse[1:-1] + coarse[:-2]).max(axis=2)
    curvy[:, 1:-1] |= ~(d2u < 0.16)
    curvy[1:-1] |= ~(d2v < 0.16)
    fold = cv2.dilate(curvy.astype(np.uint8), np.ones((5, 5), np.uint8))
    lost = fold[iv][:, iu].astype(bool) | ~np.all(np.isfinite(out), axis=2)
    if lost.any():
        vv, uu = np.nonzero(lost)
        out[vv, uu] = model.to_ideal(np.stack([uu, vv], axis=1).astype(float))
    return out


def _disc_kernel(radius: float, samples: int = 8) -> np.ndarray:
    """A normalised anti-aliased disc (defocus blur): each tap is the disc's coverage of that pixel."""
    n = int(math.ceil(radius))
    sub = (np.arange(samples) + 0.5) / samples - 0.5
    offs = np.arange(-n, n + 1, dtype=float)
    xs = (offs[:, None] + sub[None, :]).ravel()
    inside = (xs[None, :] ** 2 + xs[:, None] ** 2) <= radius * radius
    k = inside.reshape(2 * n + 1, samples, 2 * n + 1, samples).mean(axis=(1, 3)).astype(np.float32)
    return k / k.sum()


def _line_kernel(length: float, angle_deg: float) -> np.ndarray:
    """A normalised linear blur of `length` px along `angle_deg` (camera shake), splatted bilinearly."""
    n = int(math.ceil(length / 2.0)) + 1
    k = np.zeros((2 * n + 1, 2 * n + 1), np.float64)
    a = math.radians(angle_deg)
    for s in np.linspace(-length / 2.0, length / 2.0, max(int(length * 16), 2)):
        x, y = n + s * math.cos(a), n - s * math.sin(a)  # image y points down
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - x0, y - y0
        k[y0, x0] += (1 - fx) * (1 - fy)
        k[y0, x0 + 1] += fx * (1 - fy)
        k[y0 + 1, x0] += (1 - fx) * fy
        k[y0 + 1, x0 + 1] += fx * fy
    return (k / k.sum()).astype(np.float32)


def _moved(scene: Scene, dt: float) -> Scene:
    """The scene `dt` seconds later (or earlier), every body and the ball carried along its velocity."""
    robots = tuple(r if (r.vx == 0.0 and r.vy == 0.0 and r.omega == 0.0) else
                   dataclasses.replace(r, x=r.x + r.vx * dt, y=r.y + r.vy * dt, theta=r.theta + r.omega * dt)
                   for r in scene.robots)
    ball = scene.ball
    if ball is not None:
        ball = (ball[0] + scene.ball_velocity[0] * dt, ball[1] + scene.ball_velocity[1] * dt)
    return dataclasses.replace(scene, robots=robots, ball=ball)


def _degraded(params: RenderParams) -> bool:
    """True when the frame goes through the slow path of real-camera effects."""
    return (params.shake_px > 0.0 or params.defocus_radius_px > 0.0 or params.shot_noise > 0.0)


class Renderer:
    """Draws frames; holds the per-camera background cache and the noise bank."""

    def __init__(self, max_cached_cameras: int = 8) -> None:
        self._backgrounds: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._canvases: OrderedDict[tuple, _Canvas] = OrderedDict()
        self._models: OrderedDict[CameraSpec, PinholeModel] = OrderedDict()
        self._max = max_cached_cameras
        self._bitmaps: dict[float, _MarkerBitmaps] = {}
        self._noise: _NoiseBank | None = None  # one bank: frames of one shape dominate
        self._unit_noise: tuple[tuple, np.ndarray] | None = None  # (shape, pad) -> unit gaussian bank (shot noise)
        self._optics: OrderedDict[tuple, _Optics] = OrderedDict()  # distorted cameras: canvas and remap
        self._board_levels: OrderedDict[int, tuple[np.ndarray, list[np.ndarray]]] = OrderedDict()
        self._lock = threading.Lock()  # the canvases are shared working state: one frame at a time
        self._last_drawn: tuple[PinholeModel, Scene, RenderParams, list[_Drawable]] | None = None

    # ---------------------------------------------------------- public
    def render(self, camera: CameraSpec | PinholeModel, scene: Scene, rng: np.random.Generator,
               params: RenderParams = RenderParams()) -> np.ndarray:
        """One BGR uint8 frame (H, W, 3) of `scene` seen by `camera` (a new array the caller owns)."""
        with self._lock:
            return self._render(camera, scene, rng, params)

    def _render(self, camera: CameraSpec | PinholeModel, scene: Scene, rng: np.random.Generator,
                params: RenderParams) -> np.ndarray:
        model = self._model(camera)
        optics = self.optics(model)
        canvas_model = model if optics is None else optics.ideal
        canvas = self._canvas(canvas_model, scene.field, scene.field_markers(), params)
        img = canvas.clean()
        self._draw_moving(img, canvas, canvas_model, scene, params)
        adjust = params.gain != 1.0 or params.bias != 0.0
        if optics is None and not adjust and params.blur_sigma <= 0.0 and not _degraded(params):
            if params.noise_sigma > 0.0:
                bank = self._noise_bank(img, params)
                risky = canvas.risky_boxes(bank) if bank.wrapped is not None else None
                fix = None if risky is None else risky + canvas.dirty
                return self._add_noise(img, rng, params, out=np.empty_like(img), fix=fix)
            return img.copy()
        # the lens first (it bends what the scene looks like), then what happens on the sensor
        out = img
        if optics is not None:
            out = cv2.remap(img, optics.map1, optics.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=(0, 0, 0))
        if params.defocus_radius_px > 0.0:
            out = cv2.filter2D(out, -1, _disc_kernel(params.defocus_radius_px), borderType=cv2.BORDER_REFLECT)
        if params.shake_px > 0.0:
            out = cv2.filter2D(out, -1, _line_kernel(params.shake_px, params.shake_angle_deg),
                               borderType=cv2.BORDER_REFLECT)
        if params.blur_sigma > 0.0:
            out = cv2.GaussianBlur(out, (0, 0), params.blur_sigma)
        if adjust:
            out = cv2.convertScaleAbs(out, alpha=params.gain, beta=params.bias)
        if out is img:
            out = img.copy()  # the canvas is working state: never hand it out
        if params.shot_noise > 0.0:
            self._add_shot_noise(out, rng, params)
        elif params.noise_sigma > 0.0:
            self._add_noise(out, rng, params)
        return out

    def optics(self, camera: CameraSpec | PinholeModel) -> _Optics | None:
        """The ideal canvas and remap of a camera with lens distortion (None for a pinhole camera); cached."""
        model = self._model(camera)
        if model.dist is None:
            return None
        key = _camera_key(model)
        optics = self._optics.get(key)
        if optics is None:
            optics = self._optics[key] = _cached_optics(model)
            while len(self._optics) > self._max:
                self._optics.popitem(last=False)
        else:
            self._optics.move_to_end(key)
        return optics

    def _draw_moving(self, img: np.ndarray, canvas: _Canvas, model: PinholeModel, scene: Scene,
                     params: RenderParams) -> None:
        """The robots and the ball (smeared over the exposure when they move), then any boards."""
        steps = self._motion_steps(model, scene, params)
        if steps <= 1:
            self._draw_items(img, canvas, self._drawables(model, scene, params), params)
        else:
            e = params.exposure_s
            instants = ((np.arange(steps) + 0.5) / steps - 0.5) * e  # centred on the capture time
            frames = [self._drawables(model, _moved(scene, float(dt)), params) for dt in instants]
            rects = merge_rects([it.box for items in frames for it in items if it.box is not None])
            acc = [np.zeros((y1 - y0, x1 - x0, img.shape[2]), np.float32) for x0, y0, x1, y1 in rects]
            for k, items in enumerate(frames):
                if k:
                    canvas.clean()
                self._draw_items(img, canvas, items, params)
                for a, (x0, y0, x1, y1) in zip(acc, rects):
                    a += img[y0:y1, x0:x1]
            canvas.dirty.extend(rects)  # the averaged pixels are restored next frame like any drawing
            for a, (x0, y0, x1, y1) in zip(acc, rects):
                img[y0:y1, x0:x1] = np.clip(a * np.float32(1.0 / steps) + np.float32(0.5), 0, 255).astype(np.uint8)
        for board in scene.boards:
            self._draw_board(img, canvas, model, board)

    def _draw_items(self, img: np.ndarray, canvas: _Canvas, items: list[_Drawable], params: RenderParams) -> None:
        for item in items:
            if item.box is None:
                continue
            canvas.dirty.append(item.box)  # before drawing: a failed draw is still cleaned up next frame
            if item.kind == "ball":
                _fill(img, item.silhouette, params.ball_bgr)
            else:
                self._draw_robot(img, item, params)

    def _motion_steps(self, model: PinholeModel, scene: Scene, params: RenderParams) -> int:
        """Sub-frames needed so that nothing moves more than `motion_blur_step_px` between two of them."""
        e = params.exposure_s
        if e <= 0.0:
            return 1
        pts0, pts1 = [], []
        total_cells = self._bitmap_set(params).total_cells()
        for r in scene.robots:
            if r.vx == 0.0 and r.vy == 0.0 and r.omega == 0.0:
                continue
            reach = max(r.hat_size * total_cells / MARKER_CELLS / math.sqrt(2.0), r.body_radius)
            for sign, out in ((-0.5, pts0), (0.5, pts1)):
                x, y, th = r.x + sign * e * r.vx, r.y + sign * e * r.vy, r.theta + sign * e * r.omega
                for a in (0.0, math.pi / 2, math.pi, 1.5 * math.pi):  # points on the rim sweep the most
                    out.append((x + reach * math.cos(th + a), y + reach * math.sin(th + a), r.hat_height))
        if scene.ball is not None and scene.ball_velocity != (0.0, 0.0):
            (bx, by), (vx, vy), z = scene.ball, scene.ball_velocity, scene.field.ball_radius
            pts0.append((bx - 0.5 * e * vx, by - 0.5 * e * vy, z))
            pts1.append((bx + 0.5 * e * vx, by + 0.5 * e * vy, z))
        if not pts0:
            return 1
        with np.errstate(invalid="ignore"):
            d = np.linalg.norm(model.project(np.array(pts1)) - model.project(np.array(pts0)), axis=1)
        d = d[np.isfinite(d)]
        if len(d) == 0:
            return 1
        return int(min(max(math.ceil(float(d.max()) / max(params.motion_blur_step_px, 1e-3)) + 1, 1),
                       max(params.motion_blur_max_steps, 1)))

    def _draw_board(self, img: np.ndarray, canvas: _Canvas, model: PinholeModel, board: SceneBoard) -> None:
        corners = np.asarray(board.corners, dtype=float).reshape(4, 3)
        if np.any((corners @ model.R.T + model.t)[:, 2] < _NEAR):
            return  # touching the near plane: not drawn
        quad = model.project(corners)
        box = _boxes(quad[None], model.width, model.height)[0]
        if box is None:
            return
        canvas.dirty.append(box)
        _warp_bitmap(img, self._board_level(board.bitmap, _longest_side(quad)), quad)

    def _board_level(self, bitmap: np.ndarray, footprint_px: float) -> np.ndarray:
        """A BGRA mip level of a board bitmap just larger than its footprint (no aliasing), cached per bitmap."""
        entry = self._board_levels.get(id(bitmap))
        if entry is None or entry[0] is not bitmap:
            src = bitmap if bitmap.ndim == 3 else cv2.cvtColor(bitmap, cv2.COLOR_GRAY2BGR)
            levels = [np.dstack([src[:, :, :3], np.full(src.shape[:2], 255, np.uint8)])]
            while max(levels[-1].shape[:2]) > 16:
                h, w = levels[-1].shape[:2]
                levels.append(cv2.resize(levels[-1], (max(w // 2, 1), max(h // 2, 1)), interpolation=cv2.INTER_AREA))
            entry = self._board_levels[id(bitmap)] = (bitmap, levels)  # holding the bitmap keeps its id unique
            while len(self._board_levels) > 4 * self._max:
                self._board_levels.popitem(last=False)
        best = entry[1][0]
        for level in entry[1]:
            if max(level.shape[:2]) >= footprint_px:
                best = level
            else:
                break
        return best

    def visible_hats(self, camera: CameraSpec | PinholeModel, scene: Scene, min_margin_px: float = 2.0,
                     params: RenderParams = RenderParams()) -> dict[int, bool]:
        """For each hat: wholly inside the image (with a margin) and not overlapped by anything nearer.

        This is the ground truth of what a detector can be asked to find.
        """
        model = self._model(camera)
        optics = self.optics(model)
        items = self._drawables(model if optics is None else optics.ideal, scene, params)  # far to near
        out: dict[int, bool] = {}
        for i, item in enumerate(items):
            if item.kind != "robot":
                continue
            quad = self._in_frame(item.hat_quad, model, optics)
            ok = bool(np.all(np.isfinite(quad)))
            if ok:
                ok = bool(np.all(quad[:, 0] >= min_margin_px) and np.all(quad[:, 0] <= model.width - 1 - min_margin_px)
                          and np.all(quad[:, 1] >= min_margin_px)
                          and np.all(quad[:, 1] <= model.height - 1 - min_margin_px))
            if ok:
                hat_poly = item.hat_quad.astype(np.float32)  # occlusion is the same on the ideal canvas
                for nearer in items[i + 1:]:
                    if len(nearer.silhouette) < 3:
                        continue
                    area, _ = cv2.intersectConvexConvex(hat_poly, nearer.silhouette.astype(np.float32))
                    if area > 0.5:
                        ok = False
                        break
            out[item.robot.hat_id] = ok
        return out

    def ball_visible(self, camera: CameraSpec | PinholeModel, scene: Scene, max_hidden: float = 0.25,
                     params: RenderParams = RenderParams()) -> bool:
        """The ball is in the image and at most `max_hidden` of its outline is covered by nearer things."""
        model = self._model(camera)
        optics = self.optics(model)
        items = self._drawables(model if optics is None else optics.ideal, scene, params)
        for i, item in enumerate(items):
            if item.kind != "ball":
                continue
            sil = item.silhouette.astype(np.float32)
            seen = self._in_frame(item.silhouette, model, optics)
            if len(sil) < 3 or not np.all(np.isfinite(seen)) or seen[:, 0].min() < 0 or seen[:, 1].min() < 0 \
                    or seen[:, 0].max() > model.width - 1 or seen[:, 1].max() > model.height - 1:
                return False
            area = abs(cv2.contourArea(sil))
            hidden = 0.0
            for nearer in items[i + 1:]:
                if len(nearer.silhouette) >= 3:
                    hidden += cv2.intersectConvexConvex(sil, nearer.silhouette.astype(np.float32))[0]
            return hidden <= max_hidden * area
        return False

    @staticmethod
    def _in_frame(canvas_px: np.ndarray, model: PinholeModel, optics: _Optics | None) -> np.ndarray:
        """Canvas pixels to where they land in the camera's frame (through the lens when there is one)."""
        if optics is None or len(canvas_px) == 0:
            return canvas_px
        return model.to_image(canvas_px + optics.offset)

    def background(self, model: PinholeModel, spec: FieldSpec, markers: Sequence[FieldMarker],
                   params: RenderParams) -> np.ndarray:
        """The static picture for one camera (cached; do not modify the returned array)."""
        return self._background(self._background_key(model, spec, markers, params), model, spec, markers, params)

    # ---------------------------------------------------------- caches
    def _model(self, camera: CameraSpec | PinholeModel) -> PinholeModel:
        """The pinhole model of a camera spec, built once per spec (specs are frozen, so hashable)."""
        if isinstance(camera, PinholeModel):
            return camera
        try:
            model = self._models.get(camera)
        except TypeError:  # a spec holding lists: not hashable, build it every time
            return PinholeModel.from_spec(camera)
        if model is None:
            model = self._models[camera] = PinholeModel.from_spec(camera)
            while len(self._models) > self._max:
                self._models.popitem(last=False)
        return model

    @staticmethod
    def _background_key(model: PinholeModel, spec: FieldSpec, markers: Sequence[FieldMarker],
                        params: RenderParams) -> tuple:
        return (_camera_key(model), spec, tuple(markers), params.floor_bgr, params.surround_bgr, params.carpet_margin,
                params.line_bgr, params.goal_area_depth, params.goal_area_width, params.attack_goal_bgr,
                params.own_goal_bgr, params.marker_margin_cells, params.circle_segments)

    def _background(self, key: tuple, model: PinholeModel, spec: FieldSpec, markers: Sequence[FieldMarker],
                    params: RenderParams) -> np.ndarray:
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

    def _canvas(self, model: PinholeModel, spec: FieldSpec, markers: Sequence[FieldMarker],
                params: RenderParams) -> _Canvas:
        key = self._background_key(model, spec, markers, params)
        bg = self._background(key, model, spec, markers, params)
        canvas = self._canvases.get(key)
        if canvas is None or canvas.background is not bg:  # new, or its background was evicted and redrawn
            canvas = self._canvases[key] = _Canvas(bg, bg.copy())
        self._canvases.move_to_end(key)
        while len(self._canvases) > self._max:
            self._canvases.popitem(last=False)
        return canvas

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
        """:meth:`_project_drawables`, once per scene: the sim renders a frame and then asks what it shows
        (visible_hats, ball_visible) of the same scene, camera and params; the last answer is kept (with the
        objects it is for, so their ids cannot be reused) and nobody changes the items it hands out."""
        last = self._last_drawn
        if last is not None and last[0] is model and last[1] is scene and last[2] is params:
            return last[3]
        items = self._project_drawables(model, scene, params)
        self._last_drawn = (model, scene, params, items)
        return items

    def _project_drawables(self, model: PinholeModel, scene: Scene, params: RenderParams) -> list[_Drawable]:
        """Everything that moves, far to near, with its pixels; all robots' points go through one projection."""
        items: list[_Drawable] = []
        cam_centre = model.centre
        width, height = model.width, model.height
        robots = scene.robots
        if robots:
            n = params.circle_segments // 2
            cos, sin = _unit_circle(n)
            total_cells = self._bitmap_set(params).total_cells()
            x, y, theta, radius, hat_h, hat_s = (np.array(v, dtype=float) for v in zip(*(
                (r.x, r.y, r.theta, r.body_radius, r.hat_height, r.hat_size) for r in robots)))
            # per robot: bottom ring (n), top ring (n), hat corners (4), in world coordinates
            pts = np.empty((len(robots), 2 * n + 4, 3))
            pts[:, :n, 0] = x[:, None] + radius[:, None] * cos
            pts[:, :n, 1] = y[:, None] + radius[:, None] * sin
            pts[:, :n, 2] = 0.0
            pts[:, n:2 * n, :2] = pts[:, :n, :2]
            pts[:, n:2 * n, 2] = hat_h[:, None]
            half = (hat_s * total_cells / MARKER_CELLS / 2.0)[:, None]
            forward, left = half * _HAT_FORWARD, half * _HAT_LEFT
            c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
            pts[:, 2 * n:, 0] = x[:, None] + c * forward - s * left
            pts[:, 2 * n:, 1] = y[:, None] + s * forward + c * left
            pts[:, 2 * n:, 2] = hat_h[:, None]
            cam = pts.reshape(-1, 3) @ model.R.T + model.t
            z = cam[:, 2].reshape(len(robots), -1)
            with np.errstate(divide="ignore", invalid="ignore"):
                uvw = cam @ model.K.T
                uv = uvw[:, :2] / uvw[:, 2:3]
            uv[cam[:, 2] <= 1e-9] = np.nan  # behind the camera, as PinholeModel.project
            uv = uv.reshape(len(robots), -1, 2)
            rings_seen = np.all(z[:, :2 * n] > 1e-9, axis=1)
            drawn = np.all(z[:, :2 * n] >= _NEAR, axis=1)  # a body touching the near plane is not drawn
            rings32 = uv[:, :2 * n].astype(np.float32)
            # painter's order by the distance along the floor from the point under the camera: a ray from above
            # meets upright bodies in that order, whatever their heights (by the distance in 3-D to the body's
            # middle, a tall body just behind a short one came out nearer and was drawn over its hat)
            depth = np.hypot(x - cam_centre[0], y - cam_centre[1])
            with np.errstate(invalid="ignore"):
                boxes = _boxes(uv, width, height)
            for i, r in enumerate(robots):
                sil = cv2.convexHull(rings32[i]).reshape(-1, 2).astype(float) if rings_seen[i] else np.empty((0, 2))
                box = boxes[i] if drawn[i] else None
                items.append(_Drawable(float(depth[i]), "robot", r, sil, box, uv[i, n:2 * n], uv[i, 2 * n:]))
        if scene.ball is not None:
            br = scene.field.ball_radius
            centre = (scene.ball[0], scene.ball[1], br)
            sil = sphere_silhouette(model, centre, br, params.circle_segments)
            box = _boxes(sil[None], width, height)[0] if len(sil) >= 3 else None
            items.append(_Drawable(float(np.hypot(centre[0] - cam_centre[0], centre[1] - cam_centre[1])), "ball", None,
                                   sil, box))
        items.sort(key=lambda d: -d.depth)
        return items

    def _draw_robot(self, img: np.ndarray, item: _Drawable, params: RenderParams) -> None:
        r = item.robot
        _fill(img, item.silhouette, r.body_bgr)
        d = params.hat_top_bgr_delta
        _fill(img, item.top, tuple(min(255, c + d) for c in r.body_bgr))
        quad = item.hat_quad
        _warp_bitmap(img, self._bitmap_set(params).pick(r.hat_id, _longest_side(quad)), quad)

    def _noise_bank(self, img: np.ndarray, params: RenderParams) -> "_NoiseBank":
        key = (img.shape, params.noise_sigma, params.noise_bank_pad)
        if self._noise is None or self._noise.key != key:
            self._noise = _NoiseBank(key)
        return self._noise

    def _add_noise(self, img: np.ndarray, rng: np.random.Generator, params: RenderParams,
                   out: np.ndarray | None = None, fix: list[tuple[int, int, int, int]] | None = None) -> np.ndarray:
        """img plus gaussian noise, saturated, into `out` (default: in place); returns the noisy image.

        With `fix` (boxes holding every pixel a wrapping add could over- or underflow) the frame is one
        wrapping add, then those boxes are redone saturated; the result is the same.
        """
        h, w = img.shape[:2]
        bank = self._noise_bank(img, params)
        pad = params.noise_bank_pad
        dy, dx = (int(v) for v in rng.integers(0, pad + 1, size=2))
        pos, neg = bank.pos[dy:dy + h, dx:dx + w], bank.neg[dy:dy + h, dx:dx + w]
        out = img if out is None else out
        if fix is None or bank.wrapped is None or out is img:
            cv2.add(img, pos, dst=out)  # the positive and negative parts never overlap: one signed add
            cv2.subtract(out, neg, dst=out)
            return out
        np.add(img, bank.wrapped[dy:dy + h, dx:dx + w], out=out)  # uint8 wraps: exact where nothing overflows
        for x0, y0, x1, y1 in fix:
            o = out[y0:y1, x0:x1]
            cv2.add(img[y0:y1, x0:x1], pos[y0:y1, x0:x1], dst=o)
            cv2.subtract(o, neg[y0:y1, x0:x1], dst=o)
        return out


    def _add_shot_noise(self, img: np.ndarray, rng: np.random.Generator, params: RenderParams) -> None:
        """Read noise plus noise that grows with the signal (photon shot noise, amplified by the gain), in place."""
        h, w = img.shape[:2]
        pad = params.noise_bank_pad
        key = (img.shape, pad)
        if self._unit_noise is None or self._unit_noise[0] != key:
            gen = np.random.default_rng(0x5A07)
            self._unit_noise = (key, gen.standard_normal((h + pad, w + pad) + img.shape[2:]).astype(np.float32))
        dy, dx = (int(v) for v in rng.integers(0, pad + 1, size=2))
        unit = self._unit_noise[1][dy:dy + h, dx:dx + w]
        f = img.astype(np.float32)
        sigma = np.sqrt(np.float32(params.noise_sigma ** 2) + np.float32(params.shot_noise) * f)
        f += unit * sigma
        np.clip(f + np.float32(0.5), 0, 255, out=f)
        img[:] = f.astype(np.uint8)


class _NoiseBank:
    """Gaussian pixel noise for one frame shape, drawn once from a fixed seed; frames read it at an offset."""

    def __init__(self, key: tuple) -> None:
        shape, sigma, pad = key
        self.key = key
        gen = np.random.default_rng(0x5EED)
        noise = gen.normal(0.0, sigma, size=(shape[0] + pad, shape[1] + pad) + tuple(shape[2:]))
        noise = np.clip(np.round(noise), -255, 255)
        self.pos = np.maximum(noise, 0).astype(np.uint8)
        self.neg = np.maximum(-noise, 0).astype(np.uint8)
        self.max_pos, self.max_neg = int(self.pos.max()), int(self.neg.max())
        # the signed noise as int8 bytes, for a wrapping uint8 add (None when it does not fit in int8)
        self.wrapped = noise.astype(np.int8).view(np.uint8) if max(self.max_pos, self.max_neg) <= 127 else None


#: A background whose risky pixels need more boxes, or more area, than this is noised with saturating adds.
_MAX_RISKY_BOXES = 64
_MAX_RISKY_AREA = 0.25


def _risky_boxes(bg: np.ndarray, max_pos: int, max_neg: int) -> list[tuple[int, int, int, int]] | None:
    """Boxes covering every pixel that adding noise in [-max_neg, max_pos] could push outside 0..255."""
    lo, hi = (bg.min(axis=2), bg.max(axis=2)) if bg.ndim == 3 else (bg, bg)
    mask = ((hi.astype(np.int16) + max_pos > 255) | (lo.astype(np.int16) - max_neg < 0)).astype(np.uint8)
    if not mask.any():
        return []
    mask = cv2.dilate(mask, np.ones((9, 9), np.uint8))  # neighbours merge: a few boxes, not many specks
    count, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    boxes = [(int(x), int(y), int(x + w), int(y + h)) for x, y, w, h, _ in stats[1:count]]
    area = sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in boxes)
    if len(boxes) > _MAX_RISKY_BOXES or area > _MAX_RISKY_AREA * mask.size:
        return None
    return boxes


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

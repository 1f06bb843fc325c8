"""Shared geometry: the field, planar poses, the pinhole camera, the fiducial layout.

Both the simulator (which renders) and the vision server (which measures) use
these definitions, so the two agree on what a metre, a marker id and a camera
pose mean. Units: metres, radians, seconds. Field frame: origin at the centre
of the field, +x toward the goal the team attacks, +y to the left when looking
along +x, +z up; theta counter-clockwise from +x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

# ---------------------------------------------------------------- field


@dataclass(frozen=True)
class FieldSpec:
    """RoboCup E-League field: 2.7 m x 1.5 m playing area, walls, a goal at each end."""

    length: float = 2.7  # along x
    width: float = 1.5  # along y
    goal_width: float = 0.5  # opening in the end wall, centred on y = 0
    goal_depth: float = 0.12  # how far the net reaches behind the end line
    wall_height: float = 0.10
    line_width: float = 0.02
    centre_circle_radius: float = 0.25
    ball_radius: float = 0.021  # a golf-ball-sized orange ball

    def __post_init__(self) -> None:
        # a team file's [field] table builds one: refuse a field nobody could play on, by name
        for name in ("length", "width", "goal_width", "ball_radius"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} = {getattr(self, name)!r} must be > 0")
        if self.goal_width > self.width:
            raise ValueError(f"goal_width = {self.goal_width} is wider than the field (width = {self.width})")
        if self.goal_depth < 0:
            raise ValueError(f"goal_depth = {self.goal_depth} must be >= 0")

    @property
    def half_length(self) -> float:
        return self.length / 2.0

    @property
    def half_width(self) -> float:
        return self.width / 2.0

    def in_goal(self, x: float, y: float, attacking: bool = True) -> bool:
        """True when (x, y) is inside the net at +x (attacking) or -x (own goal)."""
        if abs(y) > self.goal_width / 2.0:
            return False
        if attacking:
            return self.half_length < x <= self.half_length + self.goal_depth
        return -self.half_length - self.goal_depth <= x < -self.half_length

    def inside(self, x: float, y: float, margin: float = 0.0) -> bool:
        return abs(x) <= self.half_length - margin and abs(y) <= self.half_width - margin


DEFAULT_FIELD = FieldSpec()

# ---------------------------------------------------------------- poses


def wrap_angle(theta: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (theta + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Pose2D:
    x: float
    y: float
    theta: float

    def to_local(self, other: "Pose2D") -> "Pose2D":
        """`other` expressed in this pose's frame (the change from self to other, body frame)."""
        dx, dy = other.x - self.x, other.y - self.y
        c, s = math.cos(self.theta), math.sin(self.theta)
        return Pose2D(c * dx + s * dy, -s * dx + c * dy, wrap_angle(other.theta - self.theta))

    def compose(self, delta: "Pose2D") -> "Pose2D":
        """Apply a body-frame change `delta` to this pose."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        return Pose2D(
            self.x + c * delta.x - s * delta.y,
            self.y + s * delta.x + c * delta.y,
            wrap_angle(self.theta + delta.theta),
        )


def body_frame_delta(x0: float, y0: float, th0: float, x1: float, y1: float, th1: float) -> tuple[float, float, float]:
    """Change from pose 0 to pose 1 in pose 0's own frame: (forward, left, turn)."""
    d = Pose2D(x0, y0, th0).to_local(Pose2D(x1, y1, th1))
    return d.x, d.y, d.theta


# ---------------------------------------------------------------- fiducials

#: Dictionary for hats and field markers (cv2.aruco predefined dictionary name).
ARUCO_DICTIONARY = "DICT_4X4_50"
#: Hat markers use ids below this; field (calibration) markers use ids from it.
FIELD_MARKER_ID_BASE = 40
#: Side of a printed field marker, metres (black square, without the white margin).
FIELD_MARKER_SIZE = 0.12


@dataclass(frozen=True)
class FieldMarker:
    """A flat ArUco marker lying on the floor at a known place, used for calibration."""

    marker_id: int
    x: float
    y: float
    size: float = FIELD_MARKER_SIZE

    def corners(self) -> np.ndarray:
        """The 4 corners in field coordinates (z = 0), in ArUco order:
        top-left, top-right, bottom-right, bottom-left when the marker is seen
        with +y up and +x to the right (the marker's 'up' points to +y)."""
        h = self.size / 2.0
        return np.array(
            [
                [self.x - h, self.y + h, 0.0],
                [self.x + h, self.y + h, 0.0],
                [self.x + h, self.y - h, 0.0],
                [self.x - h, self.y - h, 0.0],
            ]
        )


def default_field_markers(spec: FieldSpec = DEFAULT_FIELD) -> tuple[FieldMarker, ...]:
    """Six markers just outside the playing area: the four corners and the two halfway points."""
    off = 0.10 + FIELD_MARKER_SIZE / 2.0
    hx, hy = spec.half_length + off, spec.half_width + off
    places = [(-hx, hy), (0.0, hy), (hx, hy), (hx, -hy), (0.0, -hy), (-hx, -hy)]
    return tuple(FieldMarker(FIELD_MARKER_ID_BASE + i, x, y) for i, (x, y) in enumerate(places))


def hat_corners(x: float, y: float, theta: float, size: float, height: float) -> np.ndarray:
    """The 4 corners of a hat marker (ArUco order) in field coordinates.

    The marker's 'up' direction points along the robot's heading, so the
    detector reads the heading as the direction from the bottom edge to the
    top edge of the marker.
    """
    h = size / 2.0
    local = np.array([[h, h], [h, -h], [-h, -h], [-h, h]])  # (forward, left): TL, TR, BR, BL
    c, s = math.cos(theta), math.sin(theta)
    world = np.empty((4, 3))
    world[:, 0] = x + c * local[:, 0] - s * local[:, 1]
    world[:, 1] = y + s * local[:, 0] + c * local[:, 1]
    world[:, 2] = height
    return world


# ---------------------------------------------------------------- camera


def look_at_rotation(position: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera rotation (OpenCV convention: x right, y down, z forward)."""
    p, t, u = (np.asarray(v, dtype=float) for v in (position, target, up))
    z = t - p
    z /= np.linalg.norm(z)
    x = np.cross(z, u)
    if np.linalg.norm(x) < 1e-9:  # looking straight down: pick +y as image up
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


@dataclass(frozen=True)
class CameraSpec:
    """A camera placed by position and look-at target: a pinhole, plus OpenCV lens distortion when `dist` is set."""

    name: str = "main"
    width: int = 1280
    height: int = 720
    hfov_deg: float = 70.0
    position: tuple[float, float, float] = (0.0, -1.4, 2.8)  # oblique: 27 deg from vertical, all 6 field markers in view
    target: tuple[float, float, float] = (0.0, 0.05, 0.0)
    fps: float = 30.0
    # OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]); () = none. The simulated camera
    # renders with them, so a real lens (k1 = -0.25 is a typical wide webcam) can be tested.
    dist: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if len(self.dist) not in (0, 4, 5, 8) or not all(math.isfinite(float(v)) for v in self.dist):
            raise ValueError(f"dist = {list(self.dist)!r}: give 4, 5 or 8 finite OpenCV coefficients "
                             "(k1, k2, p1, p2[, k3[, k4, k5, k6]]), or none")

    def distortion(self) -> np.ndarray:
        """The distortion coefficients as OpenCV takes them (5 zeros when there are none)."""
        return dist_coeffs(self.dist)

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    def intrinsics(self) -> np.ndarray:
        f = self.fx
        return np.array([[f, 0.0, (self.width - 1) / 2.0], [0.0, f, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]])

    def rotation(self) -> np.ndarray:
        return look_at_rotation(self.position, self.target)

    def extrinsics(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) such that x_cam = R @ x_world + t."""
        r = self.rotation()
        return r, -r @ np.asarray(self.position, dtype=float)


@dataclass
class PinholeModel:
    """Intrinsics K and pose (R, t) of a camera; projects and back-projects points.

    `project` and `pixel_to_plane` work in *ideal* (undistorted) pixels. A
    real lens is described by `dist` (OpenCV coefficients): `to_image` and
    `to_ideal` move pixels between the ideal pinhole and the lens's image,
    and `project_image` projects straight into the lens's image.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    dist: np.ndarray | None = None  # OpenCV distortion coefficients; None (or all zero) = a perfect pinhole
    _K_inv: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=float)
        self.R = np.asarray(self.R, dtype=float)
        self.t = np.asarray(self.t, dtype=float).reshape(3)
        self._K_inv = np.linalg.inv(self.K)
        if self.dist is not None:
            d = dist_coeffs(self.dist)
            self.dist = d if np.any(d != 0.0) else None

    @classmethod
    def from_spec(cls, spec: CameraSpec) -> "PinholeModel":
        r, t = spec.extrinsics()
        return cls(spec.intrinsics(), r, t, spec.width, spec.height, spec.distortion())

    @property
    def distorted(self) -> bool:
        return self.dist is not None

    def to_image(self, ideal_px: np.ndarray) -> np.ndarray:
        """Ideal pinhole pixels (N, 2) to where the lens puts them in the image."""
        return distort_pixels(ideal_px, self.K, self.dist)

    def to_ideal(self, image_px: np.ndarray) -> np.ndarray:
        """Image pixels (N, 2) to the ideal pinhole pixels they came from (the inverse of `to_image`)."""
        return undistort_pixels(image_px, self.K, self.dist)

    def project_image(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) to pixels of the lens's image (distortion applied)."""
        return self.to_image(self.project(points))

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) to pixel coordinates (N, 2). Points behind the camera give NaN."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        cam = pts @ self.R.T + self.t
        z = cam[:, 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam @ self.K.T)[:, :2] / z
        uv[z[:, 0] <= 1e-9] = np.nan
        return uv

    def pixel_to_plane(self, pixels: np.ndarray, height: float = 0.0) -> np.ndarray:
        """Back-project pixels (N, 2) onto the horizontal plane z = height: (N, 2) field x, y.

        This is the hat-height correction: a hat raised above the floor is
        intersected with its own plane, not the floor's.
        """
        px = np.atleast_2d(np.asarray(pixels, dtype=float))
        rays_cam = np.hstack([px, np.ones((len(px), 1))]) @ self._K_inv.T
        rays = rays_cam @ self.R  # rotate to world: R.T @ ray for each row
        c = self.centre
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (height - c[2]) / rays[:, 2]
        out = c[None, :2] + s[:, None] * rays[:, :2]
        out[~np.isfinite(s) | (s <= 0)] = np.nan
        return out


def sphere_outline(camera_centre: np.ndarray, centre: Sequence[float], radius: float, n: int = 48) -> np.ndarray | None:
    """World points (n, 3) of a sphere's outline as a camera at `camera_centre` sees it: the circle where
    rays from the camera graze the sphere. None when the camera is inside the sphere.

    The renderer draws the ball from it and the detector uses it to find where the ball's image centroid
    lies, so both agree on what a ball looks like under perspective.
    """
    c = np.asarray(centre, dtype=float)
    to_cam = np.asarray(camera_centre, dtype=float) - c
    d = float(np.linalg.norm(to_cam))
    if d <= radius * 1.001:
        return None
    axis = to_cam / d
    ring_centre = c + axis * (radius * radius / d)
    ring_radius = radius * math.sqrt(1.0 - (radius / d) ** 2)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return ring_centre + ring_radius * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v)


# ---------------------------------------------------------------- lens distortion
#
# OpenCV's model (the one cv2.calibrateCamera fits): for normalised ideal coordinates (x, y), r2 = x^2 + y^2,
#   radial = (1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3)
#   x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2),   y_d = y radial + p1 (r2 + 2 y^2) + 2 p2 x y
# Written out here so the simulator and the vision server share one definition, and so the inverse can be
# checked against it.


def dist_coeffs(dist: Sequence[float] | np.ndarray | None) -> np.ndarray:
    """Distortion coefficients as a float array of 5 (or 8, for the rational model); zeros for none."""
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=float).ravel()
    if len(d) == 0:
        return np.zeros(5)
    if len(d) not in (4, 5, 8, 12, 14):
        raise ValueError(f"{len(d)} distortion coefficients: OpenCV takes 4, 5, 8, 12 or 14")
    if len(d) == 4:
        d = np.concatenate([d, [0.0]])
    if len(d) > 8 and np.any(d[8:] != 0.0):
        raise ValueError("thin-prism and tilted-sensor coefficients (beyond the 8th) are not supported")
    return d[:8].copy() if len(d) > 8 else d


def _padded(dist: np.ndarray) -> np.ndarray:
    return np.concatenate([dist, np.zeros(8 - len(dist))]) if len(dist) < 8 else dist


def distort_normalized(xy: np.ndarray, dist: Sequence[float] | np.ndarray | None) -> np.ndarray:
    """Normalised ideal coordinates (N, 2) to normalised distorted ones (OpenCV's model)."""
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    if dist is None:
        return xy.copy()
    k1, k2, p1, p2, k3, k4, k5, k6 = _padded(dist_coeffs(dist))
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def undistort_normalized(xy_d: np.ndarray, dist: Sequence[float] | np.ndarray | None, iterations: int = 40,
                         tolerance: float = 1e-12) -> np.ndarray:
    """The inverse of :func:`distort_normalized` by Gauss-Newton on each point (numeric Jacobian-free:
    the 2x2 Jacobian is written out). Points where the lens folds over (no inverse) come back NaN."""
    xy_d = np.atleast_2d(np.asarray(xy_d, dtype=float))
    if dist is None or not np.any(dist_coeffs(dist) != 0.0):
        return xy_d.copy()
    k1, k2, p1, p2, k3, k4, k5, k6 = _padded(dist_coeffs(dist))
    xy = xy_d.copy()  # start at the distorted point: good for the moderate distortion of real lenses
    active = np.arange(len(xy))
    for _ in range(iterations):
        x, y = xy[active, 0], xy[active, 1]
        r2 = x * x + y * y
        num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        radial = num / den
        dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d num / d r2
        dden = k4 + r2 * (2 * k5 + 3 * k6 * r2)
        drad = (dnum * den - num * dden) / (den * den)  # d radial / d r2
        fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xy_d[active, 0]
        fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - xy_d[active, 1]
        # Jacobian of (x_d, y_d) with respect to (x, y); d r2 / dx = 2x
        jxx = radial + x * drad * 2 * x + 2 * p1 * y + p2 * 6 * x
        jxy = x * drad * 2 * y + 2 * p1 * x + p2 * 2 * y
        jyx = y * drad * 2 * x + p1 * 2 * x + 2 * p2 * y
        jyy = radial + y * drad * 2 * y + p1 * 6 * y + 2 * p2 * x
        det = jxx * jyy - jxy * jyx
        with np.errstate(divide="ignore", invalid="ignore"):
            xy[active, 0] = x - (jyy * fx - jxy * fy) / det
            xy[active, 1] = y - (-jyx * fx + jxx * fy) / det
        with np.errstate(invalid="ignore"):
            # only points still moving (and not lost) take another step
            keep = (np.maximum(np.abs(fx), np.abs(fy)) > tolerance) & np.all(np.isfinite(xy[active]), axis=1) \
                & (np.abs(xy[active]).max(axis=1) < 1e3)
        active = active[keep]
        if len(active) == 0:
            break
    # a point whose residual did not vanish, or that sits where the lens folds over, has no inverse
    back = distort_normalized(xy, dist)
    bad = ~np.all(np.isfinite(xy), axis=1) | (np.abs(back - xy_d).max(axis=1) > 1e-7) | ~_monotonic(xy, dist)
    xy[bad] = np.nan
    return xy


def _monotonic(xy: np.ndarray, dist: Sequence[float] | np.ndarray) -> np.ndarray:
    """True where the radial part still grows with the radius (inside the fold of a strong barrel lens)."""
    k1, k2, _p1, _p2, k3, k4, k5, k6 = _padded(dist_coeffs(dist))
    r2 = (xy * xy).sum(axis=1)
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    dden = k4 + r2 * (2 * k5 + 3 * k6 * r2)
    # d (r * radial) / d r = radial + 2 r2 * d radial / d r2
    return (num / den + 2 * r2 * (dnum * den - num * dden) / (den * den)) > 0


def distort_pixels(ideal_px: np.ndarray, K: np.ndarray, dist: Sequence[float] | np.ndarray | None) -> np.ndarray:
    """Ideal pinhole pixels (N, 2) under intrinsics K to the pixels a lens with `dist` records.
    Points outside the lens's fold (a strong barrel lens maps them back inwards) come back NaN."""
    uv = np.atleast_2d(np.asarray(ideal_px, dtype=float))
    if dist is None or not np.any(dist_coeffs(dist) != 0.0):
        return uv.copy()
    K = np.asarray(K, dtype=float)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (uv[:, 1] - cy) / fy
    x = (uv[:, 0] - cx - skew * y) / fx
    n = np.stack([x, y], axis=1)
    d = distort_normalized(n, dist)
    out = np.stack([fx * d[:, 0] + skew * d[:, 1] + cx, fy * d[:, 1] + cy], axis=1)
    with np.errstate(invalid="ignore"):
        out[~_monotonic(n, dist)] = np.nan
    return out


def undistort_pixels(image_px: np.ndarray, K: np.ndarray, dist: Sequence[float] | np.ndarray | None) -> np.ndarray:
    """Image pixels (N, 2) of a lens with `dist` to ideal pinhole pixels under the same K."""
    uv = np.atleast_2d(np.asarray(image_px, dtype=float))
    if dist is None or not np.any(dist_coeffs(dist) != 0.0):
        return uv.copy()
    K = np.asarray(K, dtype=float)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (uv[:, 1] - cy) / fy
    x = (uv[:, 0] - cx - skew * y) / fx
    n = undistort_normalized(np.stack([x, y], axis=1), dist)
    return np.stack([fx * n[:, 0] + skew * n[:, 1] + cx, fy * n[:, 1] + cy], axis=1)


def merge_rects(rects: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Overlapping pixel boxes (x0, y0, x1, y1) joined into their bounding boxes, so a pixel is in at most one
    (no marker split or read twice by the detector, no pixel blurred twice by the renderer)."""
    out = list(rects)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    out[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return out


def parse_cameras(table: object, where: str) -> dict[str, CameraSpec]:
    """A table of cameras by name (a team file's [camera.<name>], the sim's "cameras"), checked; missing = one
    default camera "main". Every reader of cameras goes through here, so all refuse the same values."""
    from .config import ConfigError, build_params
    from .keys import check_chunk

    if table is None:
        table = {"main": {}}
    if not isinstance(table, Mapping) or not table:
        raise ConfigError(where, "expected one or more cameras by name (a [camera.<name>] table each)")
    cameras = {}
    for name, fields_ in table.items():
        try:
            check_chunk("camera", name)
        except ValueError as exc:
            raise ConfigError(f"{where}.{name}", str(exc)) from None
        if fields_ is not None and not isinstance(fields_, Mapping):
            raise ConfigError(f"{where}.{name}", "expected a table of CameraSpec fields")
        cam = build_params(CameraSpec, {**(fields_ or {}), "name": name}, f"{where}.{name}")
        if cam.fps <= 0 or cam.width <= 0 or cam.height <= 0:
            raise ConfigError(f"{where}.{name}", "fps, width and height must be positive")
        cameras[name] = cam
    return cameras

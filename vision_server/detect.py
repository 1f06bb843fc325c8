"""The pure detector: one camera image in, robot poses and ball positions (field frame) out.

Hats are ArUco markers. A hat's position is the centre of its marker (the
intersection of the corner diagonals, which perspective preserves) back-
projected onto the hat's *own* plane z = hat_height: under an oblique camera a
ground-plane homography alone puts a raised hat centimetres off, so the
ground-plane estimate is also computed, but only for comparison. The heading is
measured in field coordinates: all four corners are back-projected to the hat
plane and the marker's bottom->top and left->right axes are combined.

The ball is found by colour (HSV threshold on orange) on a half-size image,
then measured on the full-size pixels (sub-pixel centroid) and back-projected
at ball-radius height, with the small offset between a sphere's silhouette
centroid and its centre's projection removed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Mapping, Union

import cv2
import numpy as np

from ..runtime.geometry import DEFAULT_FIELD, FIELD_MARKER_ID_BASE, PinholeModel, sphere_outline, wrap_angle
from .markers import FrameError, MarkerFinder, MarkerParams, to_gray

if TYPE_CHECKING:
    from .calibration import Calibration


@dataclass(frozen=True)
class DetectorParams:
    """Detector tuning; team files override fields by name."""

    markers: MarkerParams = MarkerParams()  # ArUco tuning, shared with calibration
    min_side_px: float = 5.0  # a marker whose shortest side is below this is ignored
    full_confidence_side_px: float = 20.0  # shortest side at which size no longer lowers confidence
    shape_tolerance: float = 0.12  # relative misfit of the back-projected square at which confidence halves
    team_hats_only: bool = True  # read only the team's hat ids (and field markers): fewer misread ids
    unknown_hat_height: float = 0.0  # m, plane for hat ids not in the team (reported with id ""), if read at all
    ball: bool = True  # look for the ball at all
    ball_radius: float = DEFAULT_FIELD.ball_radius  # m
    ball_hue_min: int = 4  # OpenCV hue (0..180) range of the ball's orange
    ball_hue_max: int = 21
    ball_saturation_min: int = 110  # 0..255
    ball_value_min: int = 80  # 0..255
    ball_search_scale: int = 2  # the colour search runs on an image this many times smaller
    ball_min_area_px: float = 4.0  # full-size pixels; smaller blobs are noise
    ball_area_ratio_max: float = 3.0  # a blob this many times larger/smaller than a ball there is rejected
    max_balls: int = 1  # report at most this many balls, best first


@dataclass(frozen=True)
class HatDetection:
    """One hat seen in one image."""

    hat_id: int
    robot: str  # team name of the robot wearing the hat ("" when the id is not in the team)
    x: float  # m, field frame, hat centre back-projected at the hat's height
    y: float
    theta: float  # rad, heading read from the marker's orientation in the field frame
    confidence: float  # 0..1
    px: float  # image position of the marker centre
    py: float
    x_ground: float  # m, the same centre through the ground-plane homography (z = 0), for comparison
    y_ground: float
    side_px: float  # shortest side of the marker in the image
    corners: np.ndarray = field(repr=False, compare=False, default_factory=lambda: np.empty((4, 2)))


@dataclass(frozen=True)
class BallSighting:
    x: float  # m, field frame
    y: float
    confidence: float  # 0..1
    px: float
    py: float
    area_px: float


@dataclass
class Detections:
    """Everything found in one image, including the field markers (for calibration monitoring)."""

    robots: list[HatDetection] = field(default_factory=list)
    balls: list[BallSighting] = field(default_factory=list)
    field_markers: dict[int, np.ndarray] = field(default_factory=dict)
    duplicates: int = 0  # hats seen more than once (only the most confident kept)


HatTable = Mapping[int, Union[tuple[str, float], tuple[str, float, float]]]


def diagonal_intersection(quad: np.ndarray) -> np.ndarray:
    """Where the diagonals TL-BR and TR-BL cross: the true centre of a square seen in perspective."""
    p0, p1, p2, p3 = quad
    d1, d2 = p2 - p0, p3 - p1
    denom = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(denom) < 1e-12:
        return quad.mean(axis=0)
    r = p1 - p0
    s = (r[0] * d2[1] - r[1] * d2[0]) / denom
    return p0 + s * d1


def heading_from_plane_corners(plane: np.ndarray) -> float:
    """Heading of a marker from its corners on its own plane (ArUco order; 'up' = heading)."""
    tl, tr, br, bl = plane
    up = (tl + tr) - (bl + br)
    right = (tr + br) - (tl + bl)
    up_from_right = np.array([-right[1], right[0]])  # right turned +90 deg is 'up'
    n_up, n_right = np.linalg.norm(up), np.linalg.norm(up_from_right)
    if n_up < 1e-12 or n_right < 1e-12:
        return float("nan")
    v = up / n_up + up_from_right / n_right
    return math.atan2(v[1], v[0])


class Detector:
    """Finds hats and the ball in images of one calibrated camera.

    The only state kept between images is where each hat was last seen: when
    a hat is missing, unread marker candidates near that place get a second,
    enlarged read first. It orders the search; it never produces a pose.
    """

    def __init__(self, calibration: "Calibration | PinholeModel", hats: HatTable,
                 params: DetectorParams = DetectorParams()) -> None:
        self.params = params
        self._hats: dict[int, tuple[str, float, float | None]] = {}
        for hat_id, spec in hats.items():
            if not 0 <= int(hat_id) < FIELD_MARKER_ID_BASE:
                raise ValueError(f"hat id {hat_id} is outside 0..{FIELD_MARKER_ID_BASE - 1} (ids from "
                                 f"{FIELD_MARKER_ID_BASE} are field markers)")
            if len(spec) not in (2, 3):
                raise ValueError(f"hat {hat_id}: expected (robot, hat_height) or (robot, hat_height, hat_size)")
            size = float(spec[2]) if len(spec) == 3 else None
            self._hats[int(hat_id)] = (str(spec[0]), float(spec[1]), size)
        n_ids = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, params.markers.dictionary)).bytesList.shape[0]
        field_ids = range(FIELD_MARKER_ID_BASE, n_ids)
        self._finder = MarkerFinder(params.markers, [*self._hats, *field_ids] if params.team_hats_only else None)
        self._last_seen: dict[int, HatDetection] = {}
        self.calibration = calibration

    # ------------------------------------------------------------ calibration
    @property
    def calibration(self) -> "Calibration | PinholeModel":
        return self._calibration

    @calibration.setter
    def calibration(self, calibration: "Calibration | PinholeModel") -> None:
        """Swap the camera model (after a recalibration) without rebuilding the detector."""
        if isinstance(calibration, PinholeModel):
            self._model = calibration
            self._dist = None
        else:
            self._model = calibration.model()
            dist = np.asarray(calibration.dist, dtype=float)
            self._dist = dist if np.any(dist != 0.0) else None
        self._calibration = calibration
        self._rays_from_px = (self._model.R.T @ np.linalg.inv(self._model.K)).T  # pixel (u, v, 1) row -> world ray
        self._centre = self._model.centre

    @property
    def model(self) -> PinholeModel:
        return self._model

    # ------------------------------------------------------------ public
    def detect(self, image: np.ndarray) -> tuple[list[HatDetection], list[BallSighting]]:
        """Robots and balls in one image; a robot not seen is absent."""
        d = self.detect_all(image)
        return d.robots, d.balls

    def detect_all(self, image: np.ndarray) -> Detections:
        """Like :meth:`detect`, plus the field markers and a duplicate count. Raises FrameError on a bad frame."""
        gray = to_gray(image)
        h, w = gray.shape[:2]
        if (w, h) != (self._model.width, self._model.height):
            raise FrameError(f"frame is {w}x{h} but the camera is calibrated for "
                             f"{self._model.width}x{self._model.height}")
        out = Detections()
        best: dict[int, HatDetection] = {}
        hints = {i: np.array([r.px, r.py, r.side_px]) for i, r in self._last_seen.items()}
        for marker_id, quad in self._finder.find_with_retry(gray, self._hats, hints):
            if marker_id >= FIELD_MARKER_ID_BASE:
                out.field_markers[marker_id] = quad
                continue
            hat = self._hat(marker_id, quad)
            if hat is None:
                continue
            if marker_id in best:
                out.duplicates += 1
                if best[marker_id].confidence >= hat.confidence:
                    continue
            best[marker_id] = hat
        out.robots = sorted(best.values(), key=lambda r: r.hat_id)
        self._last_seen.update(best)  # where to look first if a hat goes missing (a search hint only)
        if self.params.ball and image.ndim == 3 and image.shape[2] >= 3:
            out.balls = self._balls(image[:, :, :3])
        return out

    # ------------------------------------------------------------ hats
    def _undistort(self, pts: np.ndarray) -> np.ndarray:
        if self._dist is None:
            return pts
        und = cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), self._model.K, self._dist,
                                  P=self._model.K)
        return und.reshape(-1, 2)

    def _hat(self, hat_id: int, quad_px: np.ndarray) -> HatDetection | None:
        p = self.params
        sides_px = np.linalg.norm(quad_px - np.roll(quad_px, -1, axis=0), axis=1)
        side_px = float(sides_px.min())
        if side_px < p.min_side_px:
            return None
        robot, height, size = self._hats.get(hat_id, ("", p.unknown_hat_height, None))
        quad = self._undistort(quad_px)
        centre_px = diagonal_intersection(quad)
        pts = np.vstack([quad, centre_px[None, :]])
        plane, ground = self._to_planes(pts, height)
        if plane is None:
            return None  # a marker above the horizon of its plane: not a real hat
        corners, centre = plane[:4], plane[4]
        theta = heading_from_plane_corners(corners)
        if not math.isfinite(theta):
            return None
        confidence = self._hat_confidence(corners, side_px, size)
        if robot == "":
            confidence *= 0.5  # height unknown: the position is only as good as the guess
        raw_centre_px = diagonal_intersection(quad_px)
        return HatDetection(hat_id, robot, float(centre[0]), float(centre[1]), wrap_angle(theta), confidence,
                            float(raw_centre_px[0]), float(raw_centre_px[1]), float(ground[0]), float(ground[1]),
                            side_px, quad_px)

    def _to_planes(self, pixels: np.ndarray, height: float) -> tuple[np.ndarray | None, np.ndarray]:
        """Back-project pixels onto z = height, and the last pixel also onto the floor (one set of rays).

        Same as PinholeModel.pixel_to_plane, computed once for both planes.
        """
        rays = np.hstack([pixels, np.ones((len(pixels), 1))]) @ self._rays_from_px
        c = self._centre
        dz = rays[:, 2]
        if np.any(np.abs(dz) < 1e-12):
            return None, np.empty(2)
        s = (height - c[2]) / dz
        s0 = -c[2] / dz[-1]
        if np.any(s <= 0) or s0 <= 0:
            return None, np.empty(2)
        return c[:2] + s[:, None] * rays[:, :2], c[:2] + s0 * rays[-1, :2]

    def _hat_confidence(self, corners: np.ndarray, side_px: float, size: float | None) -> float:
        """Small markers and markers that do not back-project to a square are trusted less."""
        p = self.params
        span = max(p.full_confidence_side_px - p.min_side_px, 1e-6)
        c_size = min(1.0, max(0.0, (side_px - p.min_side_px) / span)) * 0.5 + 0.5
        sides = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)
        mean_side = float(sides.mean())
        diags = np.array([np.linalg.norm(corners[2] - corners[0]), np.linalg.norm(corners[3] - corners[1])])
        misfit = float(sides.std() / mean_side + np.abs(diags / (mean_side * math.sqrt(2.0)) - 1.0).mean())
        if size is not None:
            misfit += abs(mean_side / size - 1.0)
        c_shape = 1.0 / (1.0 + (misfit / p.shape_tolerance) ** 2)
        return round(float(c_size * c_shape), 4)

    # ------------------------------------------------------------ ball
    def _balls(self, bgr: np.ndarray) -> list[BallSighting]:
        p = self.params
        k = max(1, int(p.ball_search_scale))
        h, w = bgr.shape[:2]
        small = cv2.resize(bgr, (w // k, h // k), interpolation=cv2.INTER_AREA) if k > 1 else bgr
        lo = np.array([p.ball_hue_min, p.ball_saturation_min, p.ball_value_min], np.uint8)
        hi = np.array([p.ball_hue_max, 255, 255], np.uint8)
        mask = cv2.inRange(cv2.cvtColor(small, cv2.COLOR_BGR2HSV), lo, hi)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        found = []
        for contour in contours:
            x, y, cw, ch = cv2.boundingRect(contour)
            if cw * ch * k * k < p.ball_min_area_px * 0.5:
                continue
            x0, y0 = max(x * k - 2 * k, 0), max(y * k - 2 * k, 0)
            x1, y1 = min((x + cw) * k + 2 * k, w), min((y + ch) * k + 2 * k, h)
            roi = bgr[y0:y1, x0:x1]
            m = cv2.inRange(cv2.cvtColor(roi, cv2.COLOR_BGR2HSV), lo, hi)
            mo = cv2.moments(m, binaryImage=True)
            area = mo["m00"]
            if area < p.ball_min_area_px:
                continue
            cx, cy = x0 + mo["m10"] / area, y0 + mo["m01"] / area
            sighting = self._ball_at(np.array([cx, cy]), area)
            if sighting is not None:
                found.append(sighting)
        found.sort(key=lambda b: -b.confidence)
        return found[: p.max_balls]

    def _ball_at(self, centroid_px: np.ndarray, area: float) -> BallSighting | None:
        p = self.params
        r = p.ball_radius
        px = self._undistort(centroid_px[None, :])[0]
        xy = self._model.pixel_to_plane(px[None, :], r)[0]
        if not np.all(np.isfinite(xy)):
            return None
        # the silhouette's centroid is not quite the centre's projection: remove the predicted offset once
        sil_centroid, expected_area = self._sphere_image(np.array([xy[0], xy[1], r]), r)
        if sil_centroid is None:
            return None
        centre_proj = self._model.project(np.array([[xy[0], xy[1], r]]))[0]
        corrected = px - (sil_centroid - centre_proj)
        xy = self._model.pixel_to_plane(corrected[None, :], r)[0]
        if not np.all(np.isfinite(xy)):
            return None
        ratio = area / max(expected_area, 1e-9)
        if not (1.0 / p.ball_area_ratio_max <= ratio <= p.ball_area_ratio_max):
            return None
        confidence = round(float(math.exp(-abs(math.log(ratio)))), 4)
        return BallSighting(float(xy[0]), float(xy[1]), confidence, float(centroid_px[0]), float(centroid_px[1]),
                            float(area))

    def _sphere_image(self, centre: np.ndarray, radius: float, n: int = 32) -> tuple[np.ndarray | None, float]:
        """Centroid and area (px) of a sphere's silhouette."""
        ring = sphere_outline(self._model.centre, centre, radius, n)
        if ring is None:
            return None, 0.0
        uv = self._model.project(ring)
        if not np.all(np.isfinite(uv)):
            return None, 0.0
        mo = cv2.moments(uv.astype(np.float32))
        if abs(mo["m00"]) < 1e-9:
            return None, 0.0
        return np.array([mo["m10"] / mo["m00"], mo["m01"] / mo["m00"]]), abs(float(mo["m00"]))

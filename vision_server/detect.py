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

from ..runtime.geometry import (DEFAULT_FIELD, FIELD_MARKER_ID_BASE, PinholeModel, sphere_outline, undistort_pixels,
                                merge_rects, wrap_angle)
from .hatfit import HatFit, HatFitParams, HatFitter
from .markers import FrameError, MarkerFinder, MarkerParams, check_frame, estimate_noise, to_gray

if TYPE_CHECKING:
    from .calibration import Calibration


@dataclass(frozen=True)
class DetectorParams:
    """Detector tuning; team files override fields by name."""

    markers: MarkerParams = MarkerParams()  # ArUco tuning, shared with calibration
    fit: HatFitParams = HatFitParams()  # hats ArUco cannot read (blur, low resolution) fitted to the pixels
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
    ball_search_nearest: bool = True  # coarse colour search samples every k-th pixel (no averaging): cheaper
    ball_denoise_above: float = 4.0  # frame noise (grey levels) above which the ball's colour masks are median-
    #                                  filtered: noise specks would otherwise outnumber (and outscore) the ball
    ball_candidates: int = 8  # coarse orange blobs measured per whole-image search, largest first
    noise_every: int = 10  # frames between estimates of the frame's noise (ArUco threshold, ball masks)
    # tracking: read hats, field markers and the ball in windows around where they are expected
    track: bool = True  # False = search the whole image every frame
    full_search_every: int = 10  # frames; the whole image is looked at at least this often (finds new hats)
    full_search_in_bands: bool = False  # spread that look: one band of rows per frame (steady cost per frame)
    band_overlap_px: int = 40  # rows a band shares with each neighbour: more than the tallest marker
    field_markers_per_frame: int = 2  # field-marker windows read per frame, in turn (calibration monitoring)
    track_margin_m: float = 0.04  # m a hat may stray from its constant-velocity prediction in one frame
    ball_track_margin_m: float = 0.08  # m the same for the ball (kicks are sudden)
    track_pad_px: float = 10.0  # px of context around a window (ArUco's threshold and border need it)
    track_min_window_px: int = 128  # windows are at least this wide and high: ArUco misses markers in tiny crops
    track_keep_frames: int = 5  # frames a lost hat's window is still read (occlusions), without forcing searches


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


def _side_lengths(quad: np.ndarray) -> np.ndarray:
    """Lengths of a quad's four sides, TL-TR, TR-BR, BR-BL, BL-TL."""
    d = quad[[1, 2, 3, 0]] - quad
    return np.sqrt((d * d).sum(axis=1))


def _grow_rect(rect: tuple[int, int, int, int], min_side: int, size: tuple[int, int]) -> tuple[int, int, int, int]:
    """`rect` widened about its centre to at least min_side x min_side, kept inside an image of `size` (w, h)."""
    x0, y0, x1, y1 = rect
    w, h = size
    if x1 - x0 < min_side:
        x0 = max(min((x0 + x1 - min_side) // 2, w - min_side), 0)
        x1 = min(x0 + min_side, w)
    if y1 - y0 < min_side:
        y0 = max(min((y0 + y1 - min_side) // 2, h - min_side), 0)
        y1 = min(y0 + min_side, h)
    return x0, y0, x1, y1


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


@dataclass
class _Track:
    """Where a hat (or the ball) was seen, to place the next frame's search window."""

    px: float
    py: float
    vx: float  # px per frame
    vy: float
    radius_px: float  # how far the thing reaches from its centre in the image
    height: float  # m, plane used to turn the motion margin into pixels
    x: float  # m, field position at that height
    y: float
    missed: int = 0  # frames since last seen
    theta: float = 0.0  # rad, heading (hats)
    dx: float = 0.0  # m per frame, field motion (hats): where a fit starts next frame
    dy: float = 0.0
    dtheta: float = 0.0
    fitted: bool = False  # last found by fitting, not by ArUco: its absence from ArUco's read is expected


class Detector:
    """Finds hats and the ball in images of one calibrated camera.

    State kept between images only decides where to look, never what is
    reported. Where each hat was last seen: when a hat is missing, unread
    marker candidates near that place get a second, enlarged read first.
    Tracking (``params.track``): hats, field markers and the ball are read
    in windows around their predicted image positions; the whole image is
    searched at the start, every ``full_search_every`` frames, and in any
    frame in which a hat seen in the previous frame (or the ball) is not in
    its window, so a robot that jumps is found again in the same frame and a
    new one within ``full_search_every`` frames. A robot not seen is absent.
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
        self._fitter = HatFitter(params.fit, params.markers.dictionary)
        self._last_seen: dict[int, HatDetection] = {}
        self._tracks: dict[int, _Track] = {}  # hat id -> track (seen in the last track_keep_frames frames)
        self._field_tracks: dict[int, np.ndarray] = {}  # field marker id -> last quad (the camera is still)
        self._ball_track: _Track | None = None
        self._since_full = 0  # frames since the whole image was searched
        self._started = False  # the first frame is searched whole
        self._band_index = 0  # next band of the spread-out whole-image search
        self._field_turn = 0  # next field marker whose window is read
        self.noise = 0.0  # the frame's pixel noise, grey levels (estimated every noise_every frames)
        self._new_wait: dict[int, int] = {}  # hat id -> frames until fitting looks for it again (no track)
        self._new_misses: dict[int, int] = {}
        self.stats: dict[str, int] = {"frames": 0, "full_searches": 0, "forced_full_searches": 0,
                                      "ball_full_searches": 0, "hats_fitted": 0, "hats_fitted_new": 0}
        self.calibration = calibration

    # ------------------------------------------------------------ calibration
    @property
    def calibration(self) -> "Calibration | PinholeModel":
        return self._calibration

    @calibration.setter
    def calibration(self, calibration: "Calibration | PinholeModel") -> None:
        """Swap the camera model (after a recalibration) without rebuilding the detector."""
        self._model = calibration if isinstance(calibration, PinholeModel) else calibration.model()
        self._dist = self._model.dist  # None for a pinhole
        self._calibration = calibration
        if hasattr(self, "_tracks"):
            self.reset_tracking()  # image positions from the old pose would mislead the windows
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
        check_frame(image)
        h, w = image.shape[:2]
        if (w, h) != (self._model.width, self._model.height):
            raise FrameError(f"frame is {w}x{h} but the camera is calibrated for "
                             f"{self._model.width}x{self._model.height}")
        p = self.params
        self.stats["frames"] += 1
        if (self.stats["frames"] - 1) % max(p.noise_every, 1) == 0:
            self.noise = estimate_noise(image)
            self._finder.set_noise(self.noise)
        out = Detections()
        hints = {i: np.array([r.px, r.py, r.side_px]) for i, r in self._last_seen.items()}
        every = max(1, p.full_search_every)
        banded = p.full_search_in_bands and every > 1
        full = not p.track or not self._started or (not banded and self._since_full + 1 >= every)
        found = None
        if not full:
            band = None
            if banded:
                band = self._band(self._band_index % every, every)
                self._band_index += 1
            found = self._find_in_windows(image, hints, band)
            if found is None:  # a hat seen last frame is not in its window: it jumped, or left
                self.stats["forced_full_searches"] += 1
        whole = found is None
        if found is None:
            found = self._finder.find_with_retry(to_gray(image), self._hats, hints)
            self.stats["full_searches"] += 1
            self._since_full = 0
            self._started = True
        else:
            self._since_full += 1
        best: dict[int, HatDetection] = {}
        for marker_id, quad in found:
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
        fitted: set[int] = set()
        if p.fit.enabled and len(best) < len(self._hats):
            fitted = self._fit_missing(image, best, whole)
        out.robots = sorted(best.values(), key=lambda r: r.hat_id)
        self._last_seen.update(best)  # where to look first if a hat goes missing (a search hint only)
        self._update_tracks(best, out.field_markers, full, fitted)
        if p.ball and image.ndim == 3 and image.shape[2] >= 3:
            out.balls = self._find_balls(image[:, :, :3])
        return out

    # ------------------------------------------------------------ tracking
    def reset_tracking(self) -> None:
        """Forget where things were: the next frame is searched whole."""
        self._tracks.clear()
        self._field_tracks.clear()
        self._ball_track = None
        self._since_full = 0
        self._started = False

    def _band(self, i: int, n: int) -> tuple[int, int, int, int]:
        """Rows of the i-th of n bands that together cover the image, overlapping so no marker is split."""
        h, w = self._model.height, self._model.width
        y0 = max(i * h // n - self.params.band_overlap_px, 0)
        y1 = min((i + 1) * h // n + self.params.band_overlap_px, h)
        return 0, y0, w, y1

    def _px_per_m(self, x: float, y: float, z: float) -> float:
        """Image scale (px per metre) on the plane z around field point (x, y)."""
        uv = self._model.project(np.array([[x, y, z], [x + 0.05, y, z], [x, y + 0.05, z]]))
        if not np.all(np.isfinite(uv)):
            return 0.0
        return float(max(np.linalg.norm(uv[1] - uv[0]), np.linalg.norm(uv[2] - uv[0]))) / 0.05

    def _window(self, t: _Track, margin_m: float) -> tuple[int, int, int, int]:
        p = self.params
        reach = t.radius_px + margin_m * (1 + t.missed) * self._px_per_m(t.x, t.y, t.height) + p.track_pad_px
        cx, cy = t.px + t.vx * (1 + t.missed), t.py + t.vy * (1 + t.missed)
        w, h = self._model.width, self._model.height
        x0, y0 = max(int(math.floor(cx - reach)), 0), max(int(math.floor(cy - reach)), 0)
        x1, y1 = min(int(math.ceil(cx + reach)) + 1, w), min(int(math.ceil(cy + reach)) + 1, h)
        return min(x0, x1), min(y0, y1), x1, y1  # empty when predicted off the image

    def _find_in_windows(self, image: np.ndarray, hints: dict[int, np.ndarray],
                         band: tuple[int, int, int, int] | None) -> list[tuple[int, np.ndarray]] | None:
        """Markers read in the tracking windows (and `band`); None when a hat seen last frame is not found."""
        p = self.params
        rects = [self._window(t, p.track_margin_m) for t in self._tracks.values()]
        pad = int(p.track_pad_px)
        field_ids = sorted(self._field_tracks)
        n = min(max(p.field_markers_per_frame, 0), len(field_ids))
        turn = [field_ids[(self._field_turn + k) % len(field_ids)] for k in range(n)]
        self._field_turn += n
        for quad in (self._field_tracks[i] for i in turn):
            lo, hi = quad.min(axis=0), quad.max(axis=0)
            rects.append((max(int(lo[0]) - pad, 0), max(int(lo[1]) - pad, 0),
                          min(int(hi[0]) + pad + 2, self._model.width), min(int(hi[1]) + pad + 2, self._model.height)))
        size = (self._model.width, self._model.height)
        rects = merge_rects([_grow_rect(r, p.track_min_window_px, size) for r in rects])
        if band is not None:
            rects.append(band)  # not merged: a window and the band may read one marker twice (removed below)
        found: list[tuple[int, np.ndarray]] = []
        for x0, y0, x1, y1 in rects:
            if x1 - x0 < 4 or y1 - y0 < 4:
                continue
            gray = to_gray(image[y0:y1, x0:x1])
            inside = [i for i, t in self._tracks.items() if x0 <= t.px + t.vx < x1 and y0 <= t.py + t.vy < y1]
            for marker_id, quad in self._finder.find_with_retry(gray, inside, hints, (x0, y0), size):
                centre = quad.mean(axis=0)
                if not any(i == marker_id and np.abs(q.mean(axis=0) - centre).max() < 2.0 for i, q in found):
                    found.append((marker_id, quad))
        seen = {i for i, _ in found}
        if any(t.missed == 0 and not t.fitted and i not in seen for i, t in self._tracks.items()):
            return None
        return found

    def _update_tracks(self, hats: dict[int, HatDetection], field_markers: dict[int, np.ndarray],
                       full: bool, fitted: set[int] = frozenset()) -> None:
        keep = self.params.track_keep_frames
        for hat_id in list(self._tracks):
            if hat_id not in hats:
                t = self._tracks[hat_id]
                t.missed += 1
                t.vx = t.vy = 0.0  # a lost hat's window grows around where it was last seen
                if t.missed > keep:
                    del self._tracks[hat_id]
        for hat_id, d in hats.items():
            old = self._tracks.get(hat_id)
            moving = old is not None and old.missed == 0
            vx, vy = (d.px - old.px, d.py - old.py) if moving else (0.0, 0.0)
            radius = float(np.linalg.norm(d.corners - np.array([d.px, d.py]), axis=1).max())
            height = self._hats.get(hat_id, ("", self.params.unknown_hat_height, None))[1]
            # 1.6x the marker's reach: its white margin and some of the dark body around it
            self._tracks[hat_id] = _Track(
                d.px, d.py, vx, vy, 1.6 * radius, height, d.x, d.y, theta=d.theta,
                dx=d.x - old.x if moving else 0.0, dy=d.y - old.y if moving else 0.0,
                dtheta=math.remainder(d.theta - old.theta, 2 * math.pi) if moving else 0.0,
                fitted=hat_id in fitted)
        if full:
            self._field_tracks = dict(field_markers)
        else:
            self._field_tracks.update(field_markers)

    # ------------------------------------------------------------ fitted hats
    def _fit_missing(self, image: np.ndarray, best: dict[int, HatDetection], whole: bool) -> set[int]:
        """Team hats ArUco did not read: fitted where their track predicts them, and (on frames searched
        whole) looked for among bright square blobs; adds them to `best`, returns the ids fitted."""
        fp = self.params.fit
        gray = None
        fitted: set[int] = set()
        untracked: dict[int, tuple[float, float]] = {}
        for hat_id in list(self._new_wait):
            self._new_wait[hat_id] -= 1
        for hat_id, (robot, height, size) in self._hats.items():
            if hat_id in best or size is None:
                continue
            t = self._tracks.get(hat_id)
            if t is None:
                if self._new_wait.get(hat_id, 0) <= 0:
                    untracked[hat_id] = (size, height)
                continue
            k = 1 + t.missed
            x, y, th = t.x + t.dx * k, t.y + t.dy * k, t.theta + t.dtheta * k
            quad = self._fitter.corners(self._model, x, y, th, size, height)
            if not np.all(np.isfinite(quad)) or float(_side_lengths(quad).max()) > fp.max_side_px:
                continue  # big enough for ArUco: if it did not read it, it is hidden or gone
            if gray is None:
                gray = to_gray(image)
            f = self._fitter.fit(gray, self._model, hat_id, size, height, x, y, th,
                                 step_m=min(fp.step_m, 0.5 * self.params.track_margin_m * k + 0.002))
            if f.score >= fp.min_score and self._inside_image(f.corners):
                best[hat_id] = self._hat_from_fit(f, robot, height, size)
                fitted.add(hat_id)
                self.stats["hats_fitted"] += 1
        if untracked and whole:
            if gray is None:
                gray = to_gray(image)
            taken = [np.array([d.px, d.py]) for d in best.values()]
            for f in self._fitter.find_new(gray, self._model, untracked, self._image_to_plane, taken):
                if not self._inside_image(f.corners):
                    continue
                robot, height, size = self._hats[f.hat_id]
                best[f.hat_id] = self._hat_from_fit(f, robot, height, size)
                fitted.add(f.hat_id)
                self.stats["hats_fitted_new"] += 1
            every = max(self.params.full_search_every, 1)
            for hat_id in untracked:  # not there: look again later, less and less often
                if hat_id in fitted:
                    self._new_misses.pop(hat_id, None)
                    self._new_wait.pop(hat_id, None)
                else:
                    misses = self._new_misses[hat_id] = self._new_misses.get(hat_id, 0) + 1
                    self._new_wait[hat_id] = min(every * 2 ** (misses - 1), fp.new_search_backoff_max)
        for hat_id in best:  # seen (by ArUco or fitting): a later disappearance starts the back-off afresh
            self._new_misses.pop(hat_id, None)
            self._new_wait.pop(hat_id, None)
        return fitted

    def _inside_image(self, quad: np.ndarray) -> bool:
        m = self.params.markers.border_margin_px
        return bool(np.all(np.isfinite(quad)) and quad[:, 0].min() >= m and quad[:, 1].min() >= m
                    and quad[:, 0].max() <= self._model.width - 1 - m and quad[:, 1].max() <= self._model.height - 1 - m)

    def _image_to_plane(self, pixel: np.ndarray, height: float) -> tuple[float, float] | None:
        ideal = self._undistort(np.asarray(pixel, dtype=float).reshape(1, 2))
        xy = self._model.pixel_to_plane(ideal, height)[0]
        return (float(xy[0]), float(xy[1])) if np.all(np.isfinite(xy)) else None

    def _hat_from_fit(self, f: HatFit, robot: str, height: float, size: float) -> HatDetection:
        """A HatDetection from a fitted pose: the pose is the measurement; the image quad follows from it."""
        p = self.params
        centre = np.array([[f.x, f.y, height]])
        px = self._model.project_image(centre)[0]
        ideal = self._model.project(centre)
        _, ground = self._to_planes(ideal, 0.0)
        side = float(_side_lengths(f.corners).min())
        span = max(p.full_confidence_side_px - p.min_side_px, 1e-6)
        c_size = min(1.0, max(0.0, (side - p.min_side_px) / span)) * 0.5 + 0.5
        return HatDetection(f.hat_id, robot, float(f.x), float(f.y), wrap_angle(f.theta),
                            round(float(c_size * f.score), 4), float(px[0]), float(px[1]), float(ground[0]),
                            float(ground[1]), side, f.corners)

    # ------------------------------------------------------------ hats
    def _undistort(self, pts: np.ndarray) -> np.ndarray:
        """Image pixels to ideal pinhole pixels. The exact inverse of the lens model: cv2.undistortPoints'
        fixed few iterations leave ~1 px of error in the corners of a k1 = -0.25 lens."""
        if self._dist is None:
            return pts
        return undistort_pixels(pts.reshape(-1, 2), self._model.K, self._dist)

    def _hat(self, hat_id: int, quad_px: np.ndarray) -> HatDetection | None:
        p = self.params
        side_px = float(_side_lengths(quad_px).min())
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
        sides = _side_lengths(corners)
        mean_side = float(sides.mean())
        diag_vectors = corners[[2, 3]] - corners[[0, 1]]
        diags = np.sqrt((diag_vectors * diag_vectors).sum(axis=1))
        misfit = float(sides.std() / mean_side + np.abs(diags / (mean_side * math.sqrt(2.0)) - 1.0).mean())
        if size is not None:
            misfit += abs(mean_side / size - 1.0)
        c_shape = 1.0 / (1.0 + (misfit / p.shape_tolerance) ** 2)
        return round(float(c_size * c_shape), 4)

    # ------------------------------------------------------------ ball
    def _find_balls(self, bgr: np.ndarray) -> list[BallSighting]:
        """The ball in its window when it was seen last frame, else (or if not there) in the whole image."""
        p = self.params
        balls = None
        t = self._ball_track
        if p.track and t is not None and p.max_balls == 1:
            x0, y0, x1, y1 = self._window(t, p.ball_track_margin_m)
            balls = self._balls_in_window(bgr, x0, y0, x1, y1)
        if balls is None:
            balls = self._balls(bgr)
            self.stats["ball_full_searches"] += 1
        if balls:
            b = balls[0]
            vx, vy = (b.px - t.px, b.py - t.py) if t is not None else (0.0, 0.0)
            self._ball_track = _Track(b.px, b.py, vx, vy, math.sqrt(b.area_px / math.pi), p.ball_radius, b.x, b.y)
        else:
            self._ball_track = None
        return balls

    def _ball_range(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        return (np.array([p.ball_hue_min, p.ball_saturation_min, p.ball_value_min], np.uint8),
                np.array([p.ball_hue_max, 255, 255], np.uint8))

    def _orange(self, bgr: np.ndarray) -> np.ndarray:
        """The ball-coloured pixels (uint8 mask); median-filtered on a noisy frame (specks out, holes filled)."""
        lo, hi = self._ball_range()
        mask = cv2.inRange(cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV), lo, hi)
        if self.noise > self.params.ball_denoise_above and min(mask.shape[:2]) >= 3:
            mask = cv2.medianBlur(mask, 3)
        return mask

    def _balls_in_window(self, bgr: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> list[BallSighting] | None:
        """The ball measured inside one window at full size; None if it is not wholly there."""
        if x1 - x0 < 4 or y1 - y0 < 4:
            return None  # predicted out of the image
        mask = self._orange(bgr[y0:y1, x0:x1])
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if len(contours) == 0:
            return None
        xs, ys, xe, ye = [], [], [], []
        for contour in contours:
            x, y, cw, ch = cv2.boundingRect(contour)
            xs.append(x), ys.append(y), xe.append(x + cw), ye.append(y + ch)
        h, w = bgr.shape[:2]
        bx0, by0, bx1, by1 = min(xs) + x0, min(ys) + y0, max(xe) + x0, max(ye) + y0
        # an orange blob reaching the window's edge may be cut (or be more than the ball): search whole
        if (bx0 <= x0 and x0 > 0) or (by0 <= y0 and y0 > 0) or (bx1 >= x1 and x1 < w) or (by1 >= y1 and y1 < h):
            return None
        if len(contours) > 1:
            return None  # several blobs: let the whole-image search sort them out
        sighting = self._measure_blob(bgr, bx0, by0, bx1, by1, 2)
        return None if sighting is None else [sighting]

    def _balls(self, bgr: np.ndarray) -> list[BallSighting]:
        p = self.params
        k = max(1, int(p.ball_search_scale))
        h, w = bgr.shape[:2]
        if k == 1:
            small = bgr
        elif p.ball_search_nearest:
            small = cv2.resize(bgr, (w // k, h // k), interpolation=cv2.INTER_NEAREST)
        else:
            small = cv2.resize(bgr, (w // k, h // k), interpolation=cv2.INTER_AREA)
        mask = self._orange(small)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        found = []
        boxes = [cv2.boundingRect(c) for c in contours]
        boxes = [b for b in boxes if b[2] * b[3] * k * k >= p.ball_min_area_px * 0.5]
        boxes.sort(key=lambda b: -b[2] * b[3])
        for x, y, cw, ch in boxes[: max(p.ball_candidates, p.max_balls)]:
            sighting = self._measure_blob(bgr, x * k, y * k, (x + cw) * k, (y + ch) * k, 2 * k)
            if sighting is not None:
                found.append(sighting)
        found.sort(key=lambda b: -b.confidence)
        return found[: p.max_balls]

    def _measure_blob(self, bgr: np.ndarray, x0: int, y0: int, x1: int, y1: int, pad: int) -> BallSighting | None:
        """Sub-pixel centroid and area of the orange in a box (padded) at full size, as a ball sighting."""
        h, w = bgr.shape[:2]
        x0, y0, x1, y1 = max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, w), min(y1 + pad, h)
        m = self._orange(bgr[y0:y1, x0:x1])
        mo = cv2.moments(m, binaryImage=True)
        area = mo["m00"]
        if area < self.params.ball_min_area_px:
            return None
        return self._ball_at(np.array([x0 + mo["m10"] / area, y0 + mo["m01"] / area]), area)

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

"""Camera calibration from the field's ArUco markers, its file format, and automatic recalibration.

The field markers lie flat at known places (geometry.default_field_markers),
so every corner the camera sees is a known 3-D point on z = 0. With known
intrinsics the pose comes from cv2.solvePnP (IPPE, for planar targets) refined
by Levenberg-Marquardt. When the focal length is unknown it is found by a 1-D
search minimising the reprojection error, with the principal point at the
image centre and square pixels: one view of a plane fixes one focal length.

A camera that is bumped drifts away from its calibration; the
:class:`CalibrationMonitor` watches the reprojection error of the markers in
each frame and re-estimates the pose when it stays above a threshold.

A real lens must be known first (vision_server/intrinsics.py measures it from
a printed board): :class:`Intrinsics` is the camera matrix and distortion, and
the calibration file holds either the intrinsics alone (until the pose on the
field is solved) or both.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import cv2
import numpy as np

from ..runtime.geometry import FieldMarker, PinholeModel, default_field_markers
from .markers import MarkerFinder, MarkerParams, to_gray

CALIBRATION_FORMAT = "protege-camera-calibration"
CALIBRATION_VERSION = 1


class CalibrationError(RuntimeError):
    """Calibration could not be computed (too few markers, degenerate view)."""


class CalibrationFileError(ValueError):
    """A calibration file that cannot be read; the message says what is wrong and where."""


@dataclass(frozen=True)
class CalibrationParams:
    """How calibration and recalibration behave."""

    min_markers: int = 2  # field markers needed for a pose (4 corners each)
    min_markers_for_focal: int = 3  # field markers needed to also estimate the focal length
    focal_search_min: float = 0.3  # focal length search range, in multiples of the image width
    focal_search_max: float = 3.0
    focal_search_iterations: int = 60  # golden-section steps of the focal search
    max_reprojection_error_px: float = 2.0  # a calibration worse than this is refused
    recalibrate_error_px: float = 1.5  # mean marker error (px) above which a frame counts as drifted
    recalibrate_after_frames: int = 15  # consecutive drifted frames that trigger a recalibration
    recalibrate_window: int = 30  # frames of marker observations used for the new pose


@dataclass(frozen=True)
class Calibration:
    """A camera's intrinsics and pose, as measured."""

    camera: str
    width: int
    height: int
    K: tuple[tuple[float, float, float], ...]  # 3x3 intrinsics
    dist: tuple[float, ...]  # OpenCV distortion coefficients (k1, k2, p1, p2, k3); zeros for none
    R: tuple[tuple[float, float, float], ...]  # 3x3 world-to-camera rotation (x_cam = R x_world + t)
    t: tuple[float, float, float]  # m
    reprojection_error_px: float  # RMS over the corners used
    markers: tuple[int, ...]  # ids of the field markers used
    focal_estimated: bool = False  # True when the focal length was found by search, not given
    created: float = 0.0  # s since the epoch
    intrinsics_error_px: float = 0.0  # RMS px of the board calibration that gave K and dist (0: not measured)
    intrinsics_source: str = ""  # where K and dist came from (a board calibration, a team file, a field of view)

    def model(self) -> PinholeModel:
        return PinholeModel(np.array(self.K), np.array(self.R), np.array(self.t), self.width, self.height,
                            np.array(self.dist))

    def to_dict(self) -> dict:
        return {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "camera": self.camera,
            "image_size": [self.width, self.height],
            "K": [list(r) for r in self.K],
            "dist": list(self.dist),
            "R": [list(r) for r in self.R],
            "t": list(self.t),
            "camera_position": [float(v) for v in self.model().centre],
            "reprojection_error_px": self.reprojection_error_px,
            "markers": list(self.markers),
            "focal_estimated": self.focal_estimated,
            "created": self.created,
            "intrinsics_error_px": _finite_or_none(self.intrinsics_error_px),
            "intrinsics_source": self.intrinsics_source,
        }

    @classmethod
    def from_dict(cls, obj: object, where: str = "calibration") -> "Calibration":
        if not isinstance(obj, dict):
            raise CalibrationFileError(f"{where}: expected a JSON object, got {type(obj).__name__}")
        if obj.get("format") != CALIBRATION_FORMAT:
            raise CalibrationFileError(f"{where}: 'format' is {obj.get('format')!r}, expected {CALIBRATION_FORMAT!r}")
        if obj.get("version") != CALIBRATION_VERSION:
            raise CalibrationFileError(f"{where}: unsupported version {obj.get('version')!r} "
                                       f"(this reader knows {CALIBRATION_VERSION})")

        def need(name: str) -> object:
            if name not in obj:
                raise CalibrationFileError(f"{where}: missing field {name!r}")
            return obj[name]

        if "R" not in obj and "t" not in obj and "K" in obj:
            raise CalibrationFileError(f"{where} holds only the lens intrinsics, not the camera's pose on the field: "
                                       f"run `protege calibrate --intrinsics {where} --out {where}`, or give it to "
                                       f"the vision server as [vision] intrinsics")

        def matrix(name: str, shape: tuple[int, ...]) -> np.ndarray:
            raw = need(name)
            try:
                a = np.asarray(raw, dtype=float)
            except (TypeError, ValueError):
                raise CalibrationFileError(f"{where}: field {name!r} is not numeric") from None
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise CalibrationFileError(f"{where}: field {name!r} must be finite numbers of shape {shape}, "
                                           f"got shape {a.shape}")
            return a

        size = need("image_size")
        if (not isinstance(size, list) or len(size) != 2 or not all(isinstance(v, int) and v > 0 for v in size)):
            raise CalibrationFileError(f"{where}: 'image_size' must be [width, height] positive integers")
        camera = need("camera")
        if not isinstance(camera, str):
            raise CalibrationFileError(f"{where}: 'camera' must be a string")
        K, R, t = matrix("K", (3, 3)), matrix("R", (3, 3)), matrix("t", (3,))
        dist = _dist_field(obj, where)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            raise CalibrationFileError(f"{where}: 'R' is not a rotation matrix")
        markers = obj.get("markers", [])
        return cls(camera, int(size[0]), int(size[1]), _tup2(K), tuple(float(v) for v in dist), _tup2(R),
                   tuple(float(v) for v in t), float(obj.get("reprojection_error_px", float("nan"))),
                   tuple(int(m) for m in markers), bool(obj.get("focal_estimated", False)),
                   float(obj.get("created", 0.0)), _zero_if_none(obj.get("intrinsics_error_px")),
                   str(obj.get("intrinsics_source", "")))

    def save(self, path: str | Path) -> None:
        _write_json(Path(path), self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        path = Path(path)
        if not path.is_file():
            raise CalibrationFileError(f"calibration file {path} does not exist (run `protege calibrate` first)")
        try:
            obj = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise CalibrationFileError(f"calibration file {path} is not valid JSON: {exc}") from None
        return cls.from_dict(obj, str(path))

    def with_pose(self, R: np.ndarray, t: np.ndarray, error: float, markers: Sequence[int]) -> "Calibration":
        return Calibration(self.camera, self.width, self.height, self.K, self.dist, _tup2(R),
                           tuple(float(v) for v in np.ravel(t)), float(error), tuple(markers), self.focal_estimated,
                           time.time(), self.intrinsics_error_px, self.intrinsics_source)


def _tup2(a: np.ndarray) -> tuple:
    return tuple(tuple(float(v) for v in row) for row in np.asarray(a))


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) and v > 0 else None  # null in the file: not measured


def _zero_if_none(v: object) -> float:
    return 0.0 if v is None else float(v)  # type: ignore[arg-type]


def _dist_field(obj: dict, where: str) -> np.ndarray:
    raw = obj.get("dist", [0.0] * 5)
    try:
        d = np.asarray(raw, dtype=float).ravel()
    except (TypeError, ValueError):
        raise CalibrationFileError(f"{where}: field 'dist' is not numeric") from None
    if len(d) not in (0, 4, 5, 8) or not np.all(np.isfinite(d)):
        raise CalibrationFileError(f"{where}: field 'dist' must be 4, 5 or 8 finite OpenCV coefficients "
                                   f"(k1, k2, p1, p2[, k3[, k4, k5, k6]]), got {len(d)}")
    return d if len(d) else np.zeros(5)


@dataclass(frozen=True)
class Intrinsics:
    """A lens: camera matrix and distortion at one image size, and how well they were measured."""

    width: int
    height: int
    K: tuple[tuple[float, float, float], ...]
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    rms_px: float = 0.0  # RMS reprojection error of the board calibration, px (0: not measured)
    views: int = 0  # board views the fit used
    source: str = ""  # what they came from
    created: float = 0.0

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"camera matrix must be 3x3, finite, with positive focal lengths: {self.K!r}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size {self.width}x{self.height} must be positive")

    @classmethod
    def from_matrix(cls, camera_matrix: Sequence[float] | Sequence[Sequence[float]], dist: Sequence[float],
                    width: int, height: int, source: str = "") -> "Intrinsics":
        """From [fx, fy, cx, cy] or the 9 numbers (or 3 rows) of K, and OpenCV distortion coefficients."""
        a = np.asarray(camera_matrix, dtype=float).ravel()
        if len(a) == 4:
            fx, fy, cx, cy = a
            K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        elif len(a) == 9:
            K = a.reshape(3, 3)
        else:
            raise ValueError(f"camera_matrix: give fx, fy, cx, cy or the 9 numbers of K, not {len(a)} numbers")
        d = np.asarray(dist if len(dist) else [0.0] * 5, dtype=float).ravel()
        if len(d) not in (4, 5, 8):
            raise ValueError(f"dist: give 4, 5 or 8 OpenCV coefficients (k1, k2, p1, p2[, k3...]), not {len(d)}")
        return cls(int(width), int(height), _tup2(K), tuple(float(v) for v in d), source=source)

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> "Intrinsics":
        return cls(width, height, _tup2(default_intrinsics(width, height, hfov_deg)),
                   source=f"hfov {hfov_deg:g} deg, no distortion")

    def matrix(self) -> np.ndarray:
        return np.array(self.K, dtype=float)

    def coefficients(self) -> np.ndarray:
        return np.array(self.dist, dtype=float)

    def scaled_to(self, width: int, height: int) -> "Intrinsics":
        """The same lens at another resolution of the same sensor (same aspect ratio; distortion unchanged)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > 0.01 * max(sx, sy):
            raise CalibrationError(f"the intrinsics are for {self.width}x{self.height}; frames of {width}x{height} "
                                   f"have another aspect ratio (a cropped mode): calibrate the lens at this size")
        K = self.matrix().copy()
        K[0, :] *= sx
        K[1, :] *= sy
        # pixel centres: x' + 0.5 = s (x + 0.5)
        K[0, 2] += 0.5 * sx - 0.5
        K[1, 2] += 0.5 * sy - 0.5
        return Intrinsics(width, height, _tup2(K), self.dist, self.rms_px, self.views,
                          f"{self.source} (scaled from {self.width}x{self.height})", self.created)

    def to_dict(self, camera: str = "main") -> dict:
        """An intrinsics-only calibration file (no pose yet)."""
        return {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "camera": camera,
            "image_size": [self.width, self.height],
            "K": [list(r) for r in self.K],
            "dist": list(self.dist),
            "intrinsics_error_px": _finite_or_none(self.rms_px),
            "intrinsics_views": self.views,
            "intrinsics_source": self.source,
            "created": self.created,
        }

    def save(self, path: str | Path, camera: str = "main") -> None:
        _write_json(Path(path), self.to_dict(camera))

    @classmethod
    def from_dict(cls, obj: object, where: str = "intrinsics") -> "Intrinsics":
        """The lens part of any calibration file (intrinsics-only or full)."""
        if not isinstance(obj, dict):
            raise CalibrationFileError(f"{where}: expected a JSON object, got {type(obj).__name__}")
        if obj.get("format") != CALIBRATION_FORMAT:
            raise CalibrationFileError(f"{where}: 'format' is {obj.get('format')!r}, expected {CALIBRATION_FORMAT!r}")
        size = obj.get("image_size")
        if (not isinstance(size, list) or len(size) != 2 or not all(isinstance(v, int) and v > 0 for v in size)):
            raise CalibrationFileError(f"{where}: 'image_size' must be [width, height] positive integers")
        try:
            K = np.asarray(obj["K"], dtype=float)
        except KeyError:
            raise CalibrationFileError(f"{where}: missing field 'K'") from None
        except (TypeError, ValueError):
            raise CalibrationFileError(f"{where}: field 'K' is not numeric") from None
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise CalibrationFileError(f"{where}: field 'K' must be 3x3 finite numbers")
        dist = _dist_field(obj, where)
        try:
            return cls(int(size[0]), int(size[1]), _tup2(K), tuple(float(v) for v in dist),
                       _zero_if_none(obj.get("intrinsics_error_px")), int(obj.get("intrinsics_views", 0)),
                       str(obj.get("intrinsics_source", "") or f"calibration file {where}"),
                       float(obj.get("created", 0.0)))
        except ValueError as exc:
            raise CalibrationFileError(f"{where}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> "Intrinsics":
        path = Path(path)
        if not path.is_file():
            raise CalibrationFileError(f"intrinsics file {path} does not exist (run `protege calibrate-intrinsics`)")
        try:
            obj = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise CalibrationFileError(f"intrinsics file {path} is not valid JSON: {exc}") from None
        return cls.from_dict(obj, str(path))


def _write_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    tmp.replace(path)  # never leave a half-written calibration behind


def file_has_pose(path: str | Path) -> bool:
    """True when a calibration file holds the camera's pose (False: intrinsics only, or unreadable)."""
    try:
        obj = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return isinstance(obj, dict) and "R" in obj and "t" in obj


def default_intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """K for a camera of known horizontal field of view, principal point at the image centre."""
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------ pose from markers


def correspondences(seen: dict[int, np.ndarray], markers: Sequence[FieldMarker]) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """World points (N, 3) and pixels (N, 2) of the known markers in `seen` (id -> 4x2 corners)."""
    by_id = {m.marker_id: m for m in markers}
    world, pixels, used = [], [], []
    for marker_id in sorted(seen):
        if marker_id in by_id:
            world.append(by_id[marker_id].corners())
            pixels.append(np.asarray(seen[marker_id], dtype=float).reshape(4, 2))
            used.append(marker_id)
    if not used:
        return np.empty((0, 3)), np.empty((0, 2)), []
    return np.vstack(world), np.vstack(pixels), used


def _solve(world: np.ndarray, pixels: np.ndarray, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Best pose for fixed intrinsics: (R, t, RMS reprojection error px)."""
    obj = world.astype(np.float64).reshape(-1, 1, 3)
    img = pixels.astype(np.float64).reshape(-1, 1, 2)
    best = None
    for flag in (cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP):
        try:
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=flag)
        except cv2.error:
            continue
        if not ok:
            continue
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
        err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - pixels) ** 2, axis=1))))
        R, _ = cv2.Rodrigues(rvec)
        centre = -R.T @ tvec.reshape(3)
        if centre[2] <= 0:  # the mirror solution under the floor
            continue
        if best is None or err < best[2]:
            best = (R, tvec.reshape(3), err)
    if best is None:
        raise CalibrationError("solvePnP found no pose with the camera above the floor")
    return best


def estimate_pose(seen: dict[int, np.ndarray], K: np.ndarray, dist: Sequence[float] | None = None,
                  markers: Sequence[FieldMarker] | None = None, params: CalibrationParams = CalibrationParams()
                  ) -> tuple[np.ndarray, np.ndarray, float, list[int]]:
    """Camera pose from field-marker corners with known intrinsics: (R, t, RMS error px, marker ids used)."""
    markers = default_field_markers() if markers is None else markers
    world, pixels, used = correspondences(seen, markers)
    if len(used) < params.min_markers:
        raise CalibrationError(f"{len(used)} field marker(s) seen ({used}); at least {params.min_markers} are "
                               f"needed — is the whole field in view?")
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=float)
    R, t, err = _solve(world, pixels, np.asarray(K, dtype=float), d)
    return R, t, err, used


def estimate_focal_and_pose(seen: dict[int, np.ndarray], width: int, height: int,
                            markers: Sequence[FieldMarker] | None = None,
                            params: CalibrationParams = CalibrationParams()
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, list[int]]:
    """Focal length and pose when the intrinsics are unknown: (K, R, t, error px, ids).

    Golden-section search on log f of the reprojection error after the best
    pose for each f; the principal point stays at the centre, pixels square.
    """
    markers = default_field_markers() if markers is None else markers
    world, pixels, used = correspondences(seen, markers)
    if len(used) < params.min_markers_for_focal:
        raise CalibrationError(f"{len(used)} field marker(s) seen ({used}); estimating the focal length needs "
                               f"at least {params.min_markers_for_focal}")
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0

    def k_of(f: float) -> np.ndarray:
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    def cost(log_f: float) -> float:
        try:
            return _solve(world, pixels, k_of(math.exp(log_f)), np.zeros(5))[2]
        except CalibrationError:
            return float("inf")

    lo, hi = math.log(params.focal_search_min * width), math.log(params.focal_search_max * width)
    # coarse scan first: the error is not unimodal over a wide range (mirror poses)
    grid = np.linspace(lo, hi, 25)
    costs = [cost(g) for g in grid]
    i = int(np.argmin(costs))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    g = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = cost(c), cost(d)
    for _ in range(params.focal_search_iterations):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = cost(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = cost(d)
    f = math.exp((a + b) / 2.0)
    K = k_of(f)
    R, t, err = _solve(world, pixels, K, np.zeros(5))
    return K, R, t, err, used


# ------------------------------------------------------------------ from frames


def observe_field_markers(images: Iterable[np.ndarray], marker_params: MarkerParams = MarkerParams(),
                          marker_ids: set[int] | None = None) -> tuple[dict[int, np.ndarray], tuple[int, int]]:
    """Median corner positions of every field marker over a still camera's frames, and the image size."""
    ids = {m.marker_id for m in default_field_markers()} if marker_ids is None else marker_ids
    finder = MarkerFinder(marker_params, ids)
    seen: dict[int, list[np.ndarray]] = {}
    size: tuple[int, int] | None = None
    for image in images:
        gray = to_gray(image)
        s = (gray.shape[1], gray.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise CalibrationError(f"frames change size ({size[0]}x{size[1]} then {s[0]}x{s[1]})")
        for marker_id, quad in finder.find(gray):
            if marker_id in ids:
                seen.setdefault(marker_id, []).append(quad)
    if size is None:
        raise CalibrationError("no frames to calibrate from")
    return {k: np.median(np.stack(v), axis=0) for k, v in seen.items()}, size


def calibrate_from_frames(frames: Iterable[np.ndarray], camera: str = "main", *, K: np.ndarray | None = None,
                          hfov_deg: float | None = None, dist: Sequence[float] | None = None,
                          intrinsics: Intrinsics | None = None,
                          markers: Sequence[FieldMarker] | None = None,
                          params: CalibrationParams = CalibrationParams(),
                          marker_params: MarkerParams = MarkerParams()) -> Calibration:
    """A calibration from frames of a still camera looking at the field.

    Give the lens as `intrinsics` (camera matrix and distortion, scaled to the
    frames' size), as K (and `dist`), or as a horizontal field of view; with
    none, the focal length is estimated (a distortion-free lens assumed).
    Raises CalibrationError when too few markers are seen or the fit is poor.
    """
    markers = default_field_markers() if markers is None else tuple(markers)
    seen, (width, height) = observe_field_markers(frames, marker_params, {m.marker_id for m in markers})
    focal_estimated = False
    error_px, source = 0.0, ""
    if intrinsics is not None:
        lens = intrinsics.scaled_to(width, height)
        K, dist, error_px, source = lens.matrix(), lens.coefficients(), lens.rms_px, lens.source
    elif K is not None:
        source = "camera matrix given"
    if K is None and hfov_deg is not None:
        K = default_intrinsics(width, height, hfov_deg)
        source = f"hfov {hfov_deg:g} deg, no distortion"
    if K is None:
        K, R, t, err, used = estimate_focal_and_pose(seen, width, height, markers, params)
        focal_estimated = True
        source = "focal length estimated from the field markers, no distortion"
        dist = None
    else:
        R, t, err, used = estimate_pose(seen, K, dist, markers, params)
    if err > params.max_reprojection_error_px:
        lens_hint = ("; if the lens bends straight lines, measure it first (protege calibrate-intrinsics) and "
                     "give the vision server the result ([vision] intrinsics)"
                     if dist is None or not np.any(np.asarray(dist, dtype=float) != 0) else "")
        raise CalibrationError(f"field-marker reprojection error {err:.2f} px exceeds "
                               f"{params.max_reprojection_error_px} px ({source}): wrong intrinsics or markers not "
                               f"where the field says{lens_hint}")
    d = tuple(float(v) for v in (np.zeros(5) if dist is None else np.ravel(dist)))
    return Calibration(camera, width, height, _tup2(K), d, _tup2(R), tuple(float(v) for v in t), float(err),
                       tuple(used), focal_estimated, time.time(), error_px, source)


def reprojection_error(calibration: Calibration, seen: dict[int, np.ndarray],
                       markers: Sequence[FieldMarker] | None = None) -> tuple[float, int]:
    """RMS pixel error of the seen field markers under `calibration`, and how many markers were compared."""
    markers = default_field_markers() if markers is None else markers
    world, pixels, used = correspondences(seen, markers)
    if not used:
        return float("nan"), 0
    rvec, _ = cv2.Rodrigues(np.array(calibration.R))
    proj, _ = cv2.projectPoints(world.reshape(-1, 1, 3), rvec, np.array(calibration.t), np.array(calibration.K),
                                np.array(calibration.dist))
    err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - pixels) ** 2, axis=1))))
    return err, len(used)


# ------------------------------------------------------------------ automatic recalibration


@dataclass
class CalibrationMonitor:
    """Watches the field markers frame by frame and re-estimates the pose when the camera has moved."""

    calibration: Calibration
    params: CalibrationParams = CalibrationParams()
    markers: tuple[FieldMarker, ...] = field(default_factory=default_field_markers)
    last_error_px: float = float("nan")
    drifted_frames: int = 0
    recalibrations: int = 0
    failures: int = 0
    _recent: list[dict[int, np.ndarray]] = field(default_factory=list)

    def update(self, seen: dict[int, np.ndarray]) -> Calibration | None:
        """Feed one frame's field markers; returns a new Calibration when one was made, else None."""
        err, n = reprojection_error(self.calibration, seen, self.markers)
        if n == 0:
            return None
        self.last_error_px = err
        self._recent.append(seen)
        del self._recent[: -self.params.recalibrate_window]
        if err <= self.params.recalibrate_error_px:
            self.drifted_frames = 0
            return None
        self.drifted_frames += 1
        if self.drifted_frames < self.params.recalibrate_after_frames:
            return None
        # only frames since the drift began describe the camera as it is now
        frames = self._recent[-self.drifted_frames:]
        merged: dict[int, list[np.ndarray]] = {}
        for s in frames:
            for k, v in s.items():
                merged.setdefault(k, []).append(v)
        median = {k: np.median(np.stack(v), axis=0) for k, v in merged.items()}
        self.drifted_frames = 0
        try:
            R, t, new_err, used = estimate_pose(median, np.array(self.calibration.K), self.calibration.dist,
                                                self.markers, self.params)
        except CalibrationError:
            self.failures += 1
            return None
        if new_err > self.params.max_reprojection_error_px:
            self.failures += 1
            return None
        self.calibration = self.calibration.with_pose(R, t, new_err, used)
        self.recalibrations += 1
        self.last_error_px = new_err
        return self.calibration


# ------------------------------------------------------------------ CLI entry


def calibrate_command(source: str, out_path: str, *, camera: str = "main", frames: int = 30,
                      hfov_deg: float | None = None, team: str = "default", timeout: float = 10.0,
                      intrinsics: "Intrinsics | Callable[[int, int], Intrinsics] | None" = None) -> Calibration:
    """Calibrate from `frames` frames of `source` and write the calibration file (for `protege calibrate`).

    `source` is "zenoh" (camera/<camera>/frame of `team`, router from the
    environment), a device index, a URL or a video file. With `intrinsics`
    (the lens, or a function of the frames' width and height giving it),
    only the pose is solved; else `hfov_deg`, else the focal length is
    estimated.
    """
    from .sources import open_source

    images = []
    with open_source(source, team=team, camera=camera) as src:
        deadline = time.monotonic() + timeout
        while len(images) < frames and time.monotonic() < deadline:
            frame = src.read(timeout=0.2)
            if frame is not None:
                images.append(frame.image)
            elif src.exhausted:
                break
    if not images:
        raise CalibrationError(f"no frames from {source!r} within {timeout} s")
    if callable(intrinsics):
        intrinsics = intrinsics(images[0].shape[1], images[0].shape[0])
    cal = calibrate_from_frames(images, camera, hfov_deg=hfov_deg, intrinsics=intrinsics)
    cal.save(out_path)
    return cal


def _numbers(text: str, what: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.replace(" ", "").split(",") if v)
    except ValueError:
        raise SystemExit(f"{what} {text!r}: expected comma-separated numbers") from None


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="protege calibrate", description="Calibrate a camera from the field markers.")
    ap.add_argument("--source", default="zenoh", help="zenoh | device index | URL | video file")
    ap.add_argument("--camera", default="main")
    ap.add_argument("--team", default="default")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--hfov", type=float, default=None, help="known horizontal field of view, deg (else estimated)")
    ap.add_argument("--intrinsics", help="the lens: a file from `protege calibrate-intrinsics` (or a calibration "
                                         "file); default: --out itself when it holds only intrinsics")
    ap.add_argument("--camera-matrix", help="the lens as numbers: fx,fy,cx,cy (or the 9 numbers of K)")
    ap.add_argument("--dist", help="OpenCV distortion coefficients k1,k2,p1,p2[,k3] (with --camera-matrix or --hfov)")
    ap.add_argument("--timeout", type=float, default=10.0)
    ap.add_argument("--out", required=True, help="calibration JSON file to write")
    a = ap.parse_args(argv)
    try:
        lens = None
        dist = _numbers(a.dist, "--dist") if a.dist else ()
        if a.camera_matrix or (a.hfov and dist):
            matrix = _numbers(a.camera_matrix, "--camera-matrix") if a.camera_matrix else None
            lens = _lens_from_numbers(matrix, dist, a.hfov)
        elif a.intrinsics or (Path(a.out).is_file() and not file_has_pose(a.out)):
            lens = Intrinsics.load(a.intrinsics or a.out)
            if dist:
                lens = Intrinsics.from_matrix(lens.matrix().ravel(), dist, lens.width, lens.height, lens.source)
        cal = calibrate_command(a.source, a.out, camera=a.camera, frames=a.frames, hfov_deg=a.hfov, team=a.team,
                                timeout=a.timeout, intrinsics=lens)
    except (CalibrationError, CalibrationFileError, OSError, ValueError) as exc:
        print(f"calibration failed: {exc}")
        return 1
    pos = cal.model().centre
    print(f"wrote {a.out}: camera at ({pos[0]:.3f}, {pos[1]:.3f}, {pos[2]:.3f}) m, f = {cal.K[0][0]:.1f} px, "
          f"reprojection error {cal.reprojection_error_px:.3f} px over markers {list(cal.markers)} "
          f"(lens: {cal.intrinsics_source})")
    return 0


def _lens_from_numbers(matrix: tuple[float, ...] | None, dist: tuple[float, ...],
                       hfov_deg: float | None) -> "Callable[[int, int], Intrinsics]":
    """A lens given as numbers on the command line; its image size is the frames' (known once they are read)."""

    def at(width: int, height: int) -> Intrinsics:
        if matrix is None:
            base = Intrinsics.from_fov(width, height, float(hfov_deg or 0.0))
            return Intrinsics.from_matrix(base.matrix().ravel(), dist, width, height, f"hfov {hfov_deg:g} deg and --dist")
        return Intrinsics.from_matrix(matrix, dist, width, height, "--camera-matrix and --dist")

    return at


if __name__ == "__main__":
    raise SystemExit(main())

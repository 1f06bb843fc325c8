"""ArUco marker finding shared by hat detection and camera calibration.

One pass of cv2.aruco's ArucoDetector (OpenCV 5 API) finds hats and field
markers alike; this module owns its tuning so the detector and the calibrator
see markers the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterable

import cv2
import numpy as np

from ..runtime.geometry import ARUCO_DICTIONARY

_REFINEMENT = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}


class FrameError(ValueError):
    """An image the vision server cannot use (wrong size, wrong type, empty)."""


@dataclass(frozen=True)
class MarkerParams:
    """ArUco detector tuning for small, oblique markers in a 720p image."""

    dictionary: str = ARUCO_DICTIONARY  # cv2.aruco predefined dictionary name
    min_perimeter_rate: float = 0.012  # smallest marker perimeter as a fraction of max(width, height)
    threshold_window_min: int = 3  # adaptive threshold window sizes, px (min, max, step)
    threshold_window_max: int = 13
    threshold_window_step: int = 10
    threshold_constant: float = 7.0  # grey levels a pixel must be below its window's mean to count as dark ...
    threshold_constant_per_noise: float = 3.5  # ... or this many times the frame's noise, if more (0 = fixed):
    #   on a noisy sensor the fixed constant lets noise specks through as thousands of candidate contours
    corner_refinement: str = "contour"  # none | subpix | contour | apriltag (contour: line fit, best on tiny hats)
    corner_refinement_window: int = 3  # px half-window for sub-pixel corner refinement
    corner_refinement_iterations: int = 40  # max iterations of the corner refinement
    corner_refinement_accuracy: float = 0.01  # px, refinement stops below this step
    polygonal_approx_rate: float = 0.05  # contour polygon fit tolerance (fraction of perimeter)
    pixels_per_cell: int = 8  # resampling of a candidate's cells before its bits are read (tiny hats need > 4)
    error_correction_rate: float = 1.0  # fraction of the dictionary's correctable bits used (4x4_50 is sparse)
    border_margin_px: float = 1.5  # a marker with a corner this close to the image edge may be clipped: dropped
    retry_scale: int = 3  # enlarge small unread candidates this much for a second read (1 = no second read)
    retry_max_side_px: float = 18.0  # only candidates smaller than this get a second read
    retry_max_candidates: int = 12  # second reads per frame, at most


class MarkerFinder:
    """An ArucoDetector restricted to the marker ids in use, reporting ids of the full dictionary.

    Reading only the ids that exist (the team's hats and the field markers)
    widens the bit distance between candidates, so a badly sampled tiny hat is
    dropped instead of being read as another robot's id.
    """

    def __init__(self, params: MarkerParams = MarkerParams(), marker_ids: Iterable[int] | None = None) -> None:
        self.params = params
        try:
            base = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, params.dictionary))
        except AttributeError:
            raise ValueError(f"unknown ArUco dictionary {params.dictionary!r}") from None
        n = base.bytesList.shape[0]
        if marker_ids is None:
            self.ids = np.arange(n)
            dictionary = base
        else:
            self.ids = np.array(sorted(set(int(i) for i in marker_ids)), dtype=int)
            if len(self.ids) == 0 or self.ids.min() < 0 or self.ids.max() >= n:
                raise ValueError(f"marker ids must be in 0..{n - 1} for {params.dictionary}, got {self.ids.tolist()}")
            dictionary = cv2.aruco.Dictionary(base.bytesList[self.ids], base.markerSize, base.maxCorrectionBits)
        self.detector = make_aruco_detector(params, dictionary)
        self._aruco_params = self.detector.getDetectorParameters()
        self._max_perimeter_rate = float(self._aruco_params.maxMarkerPerimeterRate)
        self.threshold_constant = params.threshold_constant

    def set_noise(self, sigma: float) -> None:
        """Raise the threshold constant above the frame's noise (grey levels, as estimate_noise gives it)."""
        p = self.params
        c = max(p.threshold_constant, p.threshold_constant_per_noise * sigma) if p.threshold_constant_per_noise > 0 \
            else p.threshold_constant
        if abs(c - self.threshold_constant) > 0.1 * self.threshold_constant:  # a change worth the setter
            self.threshold_constant = c
            self._aruco_params.adaptiveThreshConstant = c
            self.detector.setDetectorParameters(self._aruco_params)

    def find(self, gray: np.ndarray) -> list[tuple[int, np.ndarray]]:
        return [(int(self.ids[i]), quad) for i, quad in find_markers(self.detector, gray, self.params)]

    def find_with_retry(self, gray: np.ndarray, wanted: Iterable[int] = (),
                        hints: dict[int, np.ndarray] | None = None, origin: tuple[int, int] = (0, 0),
                        image_size: tuple[int, int] | None = None) -> list[tuple[int, np.ndarray]]:
        """Like :meth:`find`; then, if a `wanted` id is missing, re-read small rejected candidates enlarged.

        A hat of 1.5-2 px per cell is often found as a quad whose bits cannot
        be read at full size; enlarging just that patch (cubic) recovers most
        of them. Candidates near a missing id's last image position (`hints`)
        are tried first, at most `retry_max_candidates` per frame; a missing id
        with a hint (px, py, side_px) but no candidate near it gets its last
        place re-read.

        `gray` may be a window of a larger image (tracking): `origin` is the
        window's top-left pixel and `image_size` (w, h) the whole image's
        size. The smallest marker perimeter stays the whole image's, a marker
        cut by the window's edge is dropped (the caller searches wider), and
        quads and hints are in whole-image pixels.
        """
        if image_size is None:
            return self._find_with_retry(gray, wanted, hints)
        ox, oy = origin
        shift = np.array([ox, oy], dtype=float)
        local_hints = None if hints is None else {m: np.concatenate([v[:2] - shift, v[2:]]) for m, v in hints.items()}
        found = self._find_with_retry(gray, wanted, local_hints, max(image_size) / max(gray.shape[:2]))
        w, h = image_size
        margin = self.params.border_margin_px
        out = []
        for marker_id, quad in found:
            quad = quad + shift
            if _inside(quad, w, h, margin):
                out.append((marker_id, quad))
        return out

    def _find_with_retry(self, gray: np.ndarray, wanted: Iterable[int], hints: dict[int, np.ndarray] | None,
                         window_scale: float = 1.0) -> list[tuple[int, np.ndarray]]:
        p = self.params
        if window_scale != 1.0:
            # the perimeter limits are fractions of the input's size: keep them the whole image's
            a = self._aruco_params
            a.minMarkerPerimeterRate = p.min_perimeter_rate * window_scale
            a.maxMarkerPerimeterRate = self._max_perimeter_rate * window_scale
            self.detector.setDetectorParameters(a)
            try:
                found, rejected = _find(self.detector, gray, p)
            finally:
                a.minMarkerPerimeterRate, a.maxMarkerPerimeterRate = p.min_perimeter_rate, self._max_perimeter_rate
                self.detector.setDetectorParameters(a)
        else:
            found, rejected = _find(self.detector, gray, p)
        found = [(int(self.ids[i]), quad) for i, quad in found]
        missing = set(wanted) - {i for i, _ in found}
        if not missing or p.retry_scale <= 1:
            return found
        h, w = gray.shape[:2]
        candidates = []
        for quad in rejected:
            side = float(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1).max())
            if side > p.retry_max_side_px or not _inside(quad, w, h, p.border_margin_px):
                continue
            centre = quad.mean(axis=0)
            near = [float(np.linalg.norm(centre - hints[m][:2])) for m in missing if hints and m in hints]
            candidates.append((min(near) if near else 1e9 - side, quad, side))
        candidates.sort(key=lambda c: c[0])
        patches = []
        for _, quad, side in candidates[: p.retry_max_candidates]:
            pad = int(np.ceil(side * 0.5)) + 2
            lo, hi = quad.min(axis=0), quad.max(axis=0)
            patches.append((lo - pad, hi + pad))
        # a missing hat that left no candidate at all: look where it was last seen
        for m in sorted(missing):
            if hints and m in hints and len(hints[m]) >= 3:
                r = 1.5 * float(hints[m][2]) + 6.0
                patches.append((hints[m][:2] - r, hints[m][:2] + r))
        k = p.retry_scale
        for lo, hi in patches:
            if not missing:
                break
            x0, y0 = np.floor(lo).astype(int).clip(0)
            x1, y1 = np.ceil(hi).astype(int) + 1
            patch = gray[y0:min(y1, h), x0:min(x1, w)]
            if patch.shape[0] < 4 or patch.shape[1] < 4:
                continue
            big = cv2.resize(patch, None, fx=k, fy=k, interpolation=cv2.INTER_CUBIC)
            got, _ = _find(self.detector, big, replace(p, border_margin_px=1.0))
            for i, q in got:
                marker_id = int(self.ids[i])
                if marker_id in missing:
                    q = (q + 0.5) / k - 0.5 + np.array([x0, y0], dtype=float)
                    if _inside(q, w, h, p.border_margin_px):
                        found.append((marker_id, q))
                        missing.discard(marker_id)
        return found


def make_aruco_detector(params: MarkerParams = MarkerParams(),
                        dictionary: "cv2.aruco.Dictionary | None" = None) -> cv2.aruco.ArucoDetector:
    if params.corner_refinement not in _REFINEMENT:
        raise ValueError(f"corner_refinement {params.corner_refinement!r}: use one of {', '.join(_REFINEMENT)}")
    if dictionary is None:
        try:
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, params.dictionary))
        except AttributeError:
            raise ValueError(f"unknown ArUco dictionary {params.dictionary!r}") from None
    p = cv2.aruco.DetectorParameters()
    p.minMarkerPerimeterRate = params.min_perimeter_rate
    p.adaptiveThreshWinSizeMin = params.threshold_window_min
    p.adaptiveThreshWinSizeMax = params.threshold_window_max
    p.adaptiveThreshWinSizeStep = params.threshold_window_step
    p.adaptiveThreshConstant = params.threshold_constant
    p.cornerRefinementMethod = _REFINEMENT[params.corner_refinement]
    p.cornerRefinementWinSize = params.corner_refinement_window
    p.cornerRefinementMaxIterations = params.corner_refinement_iterations
    p.cornerRefinementMinAccuracy = params.corner_refinement_accuracy
    p.polygonalApproxAccuracyRate = params.polygonal_approx_rate
    p.perspectiveRemovePixelPerCell = params.pixels_per_cell
    p.errorCorrectionRate = params.error_correction_rate
    return cv2.aruco.ArucoDetector(dictionary, p)


def estimate_noise(image: np.ndarray, row_step: int = 4) -> float:
    """The frame's pixel noise (standard deviation, grey levels) from neighbouring pixels of every
    `row_step`-th row: robust (median) and cheap, since most of a frame is flat.

    The median of the |differences| (0..255) is read off their histogram: the value np.median gives, in a
    twentieth of its time (it sorted 230 000 of them, 2 ms, on every noise_every-th frame of a 720p camera)."""
    rows = image[::row_step]
    gray = np.ascontiguousarray(to_gray(rows) if rows.ndim == 3 else rows)
    if gray.shape[1] < 2:
        return float("nan")  # what np.median of nothing gives
    d = cv2.absdiff(gray[:, 1:], gray[:, :-1])
    if d.size < 2 ** 24:  # calcHist counts in float32: exact below 2^24, and ten times faster than bincount
        counts = cv2.calcHist([d], [0], None, [256], [0, 256]).ravel().astype(np.int64)
    else:
        counts = np.bincount(d.ravel(), minlength=256)
    cum = np.cumsum(counts)
    n = int(cum[-1])
    lo, hi = np.searchsorted(cum, [(n - 1) // 2 + 1, n // 2 + 1])
    return (float(lo) + float(hi)) / 2.0 / (0.6745 * math.sqrt(2.0))


def check_frame(image: np.ndarray) -> None:
    """Raise FrameError unless `image` is a non-empty uint8 gray, BGR or BGRA image."""
    if not isinstance(image, np.ndarray) or image.size == 0:
        raise FrameError("frame is empty or not an array")
    if image.dtype != np.uint8:
        raise FrameError(f"frame has dtype {image.dtype}, expected uint8")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3, 4))):
        raise FrameError(f"frame has shape {image.shape}: expected (H, W), (H, W, 3) or (H, W, 4)")


def to_gray(image: np.ndarray) -> np.ndarray:
    """A uint8 single-channel view of a gray, BGR or BGRA image."""
    check_frame(image)
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    raise FrameError(f"frame has shape {image.shape}: expected (H, W), (H, W, 3) or (H, W, 4)")


def _inside(quad: np.ndarray, w: int, h: int, margin: float) -> bool:
    return bool(quad[:, 0].min() >= margin and quad[:, 1].min() >= margin and quad[:, 0].max() <= w - 1 - margin
                and quad[:, 1].max() <= h - 1 - margin)


def find_markers(aruco: cv2.aruco.ArucoDetector, gray: np.ndarray,
                 params: MarkerParams = MarkerParams()) -> list[tuple[int, np.ndarray]]:
    """All whole markers in the image: (id, corners (4, 2) float64 in ArUco order TL, TR, BR, BL)."""
    return _find(aruco, gray, params)[0]


def _find(aruco: cv2.aruco.ArucoDetector, gray: np.ndarray,
          params: MarkerParams) -> tuple[list[tuple[int, np.ndarray]], list[np.ndarray]]:
    corners, ids, rejected = aruco.detectMarkers(gray)
    h, w = gray.shape[:2]
    out = []
    if ids is not None:
        for c, marker_id in zip(corners, ids.ravel()):
            quad = np.asarray(c, dtype=np.float64).reshape(4, 2)
            if _inside(quad, w, h, params.border_margin_px):
                out.append((int(marker_id), quad))
    return out, [np.asarray(r, dtype=np.float64).reshape(4, 2) for r in rejected]

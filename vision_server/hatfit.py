"""Hats too blurred or too small for ArUco to read: found by fitting the known marker to the pixels.

ArUco reads a marker by thresholding each of its cells. A tank's hat is about
14 px across in a 720p frame (2.3 px per cell); a Gaussian blur of 2 px, 5 px
of camera shake or a 640x480 sensor leave its cells at a few percent of their
contrast, and ArUco finds neither the square nor the bits. The information
is still there at lower spatial frequencies, and everything else is known: the
team's few hat ids, each hat's size and height, and the camera. So a missing
hat is found by analysis by synthesis: its pose on its own plane (x, y,
theta: three numbers) is adjusted until the image, warped into the marker's
own square, best matches the marker's picture blurred like the frame
(normalised cross-correlation, the matched filter for white noise). The
match score says how sure it is, and the pose is the measurement: no corner
has to be located.

Where to start: a tracked hat starts from where its track predicts it; a hat
without a track starts from bright square blobs of the right size (the hat's
white margin against the dark robot), each tried at four headings (the
blob's edges fix the heading up to the square's quarter turns) and for every
missing id, and is accepted only if its own id fits clearly better than any
other team id.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from ..runtime.geometry import PinholeModel, hat_corners

#: Cells across an ArUco 4x4 marker including its black border; the template adds one white cell around it.
_CELLS = 6


@dataclass(frozen=True)
class HatFitParams:
    """When and how missing hats are fitted (the `[detector.fit]` table)."""

    enabled: bool = True
    px_per_cell: int = 8  # resolution of the marker square the pixels are compared in
    blur_cells: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0, 1.3)  # template blurs tried, in marker cells
    max_side_px: float = 32.0  # hats larger than this in the image are left to ArUco (it reads them)
    min_score: float = 0.72  # NCC a tracked hat's fit must reach
    min_score_new: float = 0.80  # NCC a hat without a track must reach ...
    min_margin_new: float = 0.06  # ... beating every other team id at its best pose by this much
    step_m: float = 0.006  # first pattern-search step in position (m) ...
    step_deg: float = 8.0  # ... and heading
    min_step_m: float = 0.0004  # the search stops when the position step is below this
    max_evaluations: int = 120  # per fit
    candidate_window_px: int = 21  # adaptive threshold window for bright square blobs (new hats)
    candidate_offset: float = 5.0  # grey levels above the local mean a blob must be
    max_candidates: int = 40  # bright blobs screened per search for hats without a track, largest first ...
    max_fits_new: int = 12  # ... and (blob, id) pairs fitted among them, best screened first
    min_square_score: float = 0.3  # a blob is screened for ids only if it looks like any marker's square
    new_search_backoff_max: int = 300  # frames: a hat not found by fitting is looked for again after 10, 20, 40 ...
    #                                    frames, up to this (an absent robot costs a search every 10 s, not every 10)
    candidate_area_tolerance: float = 0.5  # a blob's area may differ this much (relative) from a margin square's


@dataclass(frozen=True)
class HatFit:
    """A hat found by fitting: its pose on its plane and the corners it implies in the image."""

    hat_id: int
    x: float
    y: float
    theta: float
    score: float  # normalised cross-correlation with the blurred marker, 0..1
    blur_cells: float  # the template blur that fitted best
    corners: np.ndarray  # (4, 2) image pixels of the black square, ArUco order
    evaluations: int


class HatFitter:
    """Fits hat poses to the pixels of one camera's frames (see the module docstring)."""

    def __init__(self, params: HatFitParams = HatFitParams(), dictionary: str = "DICT_4X4_50") -> None:
        self.params = params
        self._dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        p = params.px_per_cell
        self._size = (_CELLS + 2) * p  # template side: the marker plus its one-cell white margin
        # the black square's corners in template pixels (pixel centres at integers)
        self._canon = np.array([[p, p], [(_CELLS + 1) * p, p], [(_CELLS + 1) * p, (_CELLS + 1) * p],
                                [p, (_CELLS + 1) * p]], np.float32) - 0.5
        self._crop = p // 2  # compared: the marker and half of its margin (the rest may touch the robot)
        self._templates: dict[int, np.ndarray] = {}  # hat id -> (n_blur, n, n) zero-mean unit-norm templates
        self._square: np.ndarray | None = None  # any marker: black border, white margin, grey inside
        self._area_ranges: dict[tuple, tuple[float, float]] = {}

    # ---------------------------------------------------------------- templates
    def templates(self, hat_id: int) -> np.ndarray:
        t = self._templates.get(hat_id)
        if t is None:
            p = self.params.px_per_cell
            core = cv2.aruco.generateImageMarker(self._dictionary, int(hat_id), _CELLS * p, borderBits=1)
            img = cv2.copyMakeBorder(core, p, p, p, p, cv2.BORDER_CONSTANT, value=255).astype(np.float32)
            stack = []
            for blur in self.params.blur_cells:
                b = cv2.GaussianBlur(img, (0, 0), blur * p, borderType=cv2.BORDER_REPLICATE) if blur > 0 else img
                stack.append(_normalised(b[self._crop:-self._crop, self._crop:-self._crop]))
            t = self._templates[hat_id] = np.stack(stack)
        return t

    def square_template(self) -> np.ndarray:
        """What every marker shares (black border in a white margin; the bits averaged to grey), at the
        middle blur: one look per blob says whether it is worth trying ids and headings on."""
        if self._square is None:
            p = self.params.px_per_cell
            img = np.full((self._size, self._size), 255.0, np.float32)
            img[p:-p, p:-p] = 0.0
            img[2 * p:-2 * p, 2 * p:-2 * p] = 127.5
            blur = self.params.blur_cells[len(self.params.blur_cells) // 2]
            img = cv2.GaussianBlur(img, (0, 0), blur * p, borderType=cv2.BORDER_REPLICATE)
            c = self._crop
            self._square = _normalised(img[c:-c, c:-c])
        return self._square

    # ---------------------------------------------------------------- scoring
    def corners(self, model: PinholeModel, x: float, y: float, theta: float, size: float,
                height: float) -> np.ndarray:
        """Image pixels (lens applied) of a hat's black square at this pose."""
        return model.project_image(hat_corners(x, y, theta, size, height))

    def _patch(self, gray: np.ndarray, quad: np.ndarray) -> np.ndarray | None:
        if not np.all(np.isfinite(quad)):
            return None
        h = cv2.getPerspectiveTransform(quad.astype(np.float32), self._canon)
        warped = cv2.warpPerspective(gray, h, (self._size, self._size), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
        c = self._crop
        return _normalised(warped[c:-c, c:-c].astype(np.float32))

    def scores(self, gray: np.ndarray, model: PinholeModel, hat_id: int, x: float, y: float, theta: float,
               size: float, height: float) -> np.ndarray:
        """NCC of the pixels at this pose with the marker at every template blur (zeros when off the image)."""
        patch = self._patch(gray, self.corners(model, x, y, theta, size, height))
        t = self.templates(hat_id)
        if patch is None:
            return np.zeros(len(t))
        return np.tensordot(t, patch, axes=([1, 2], [0, 1])) / patch.size

    # ---------------------------------------------------------------- fitting
    def fit(self, gray: np.ndarray, model: PinholeModel, hat_id: int, size: float, height: float,
            x: float, y: float, theta: float, step_m: float | None = None,
            step_deg: float | None = None) -> HatFit:
        """The pose near (x, y, theta) at which the pixels best match hat `hat_id` (pattern search)."""
        p = self.params
        s = self.scores(gray, model, hat_id, x, y, theta, size, height)
        k = int(np.argmax(s))
        best = float(s[k])
        t = self.templates(hat_id)[k:k + 1]
        step = p.step_m if step_m is None else step_m
        turn = math.radians(p.step_deg if step_deg is None else step_deg)
        n = 1
        while step >= p.min_step_m and n < p.max_evaluations:
            improved = False
            for dx, dy, dt in ((step, 0.0, 0.0), (-step, 0.0, 0.0), (0.0, step, 0.0), (0.0, -step, 0.0),
                               (0.0, 0.0, turn), (0.0, 0.0, -turn)):
                patch = self._patch(gray, self.corners(model, x + dx, y + dy, theta + dt, size, height))
                n += 1
                if patch is None:
                    continue
                sc = float(np.tensordot(t, patch, axes=([1, 2], [0, 1]))[0]) / patch.size
                if sc > best:
                    best, x, y, theta, improved = sc, x + dx, y + dy, theta + dt, True
            if not improved:
                step, turn = step / 2.0, turn / 2.0
        s = self.scores(gray, model, hat_id, x, y, theta, size, height)  # the blur may differ at the optimum
        k = int(np.argmax(s))
        return HatFit(hat_id, x, y, theta, float(s[k]), p.blur_cells[k],
                      self.corners(model, x, y, theta, size, height), n)

    # ---------------------------------------------------------------- new hats
    def margin_area_range(self, model: PinholeModel, wanted: dict[int, tuple[float, float]],
                          field_half: tuple[float, float] = (1.5, 0.9)) -> tuple[float, float]:
        """Smallest and largest image area (px^2) a wanted hat's white-margin square can have on the field
        (cached per camera pose and set of hats: it is the same every frame)."""
        key = (model.K.tobytes(), model.R.tobytes(), model.t.tobytes(), tuple(sorted(set(wanted.values()))),
               field_half)
        if key in self._area_ranges:
            return self._area_ranges[key]
        areas = []
        hx, hy = field_half
        for size, height in wanted.values():
            for x in np.linspace(-hx, hx, 7):
                for y in np.linspace(-hy, hy, 5):
                    q = self.corners(model, float(x), float(y), 0.0, size * (_CELLS + 2) / _CELLS, height)
                    if np.all(np.isfinite(q)):
                        areas.append(abs(cv2.contourArea(q.astype(np.float32))))
        tol = self.params.candidate_area_tolerance
        out = (min(areas) * (1.0 - tol), max(areas) * (1.0 + tol)) if areas else (0.0, 0.0)
        if len(self._area_ranges) > 64:
            self._area_ranges.clear()
        self._area_ranges[key] = out
        return out

    def candidates(self, gray: np.ndarray, window: tuple[int, int, int, int] | None = None,
                   area_range: tuple[float, float] | None = None) -> list[tuple[np.ndarray, float, float]]:
        """Places where a hat may be: (image centre, side of its white-margin square in px, image angle of
        one of its edges), most promising first.

        A hat is a bright square (its white margin) around a darker one (the marker) on a dark robot. After
        a bright-versus-local-mean threshold either outline can survive: the outer one when the hat stands
        alone, only the inner one (a hole in the bright ring) when the margin touches a field line. Both are
        tried: squarish blobs whose area, taken as the margin or as the marker, is in `area_range` (px^2).
        """
        p = self.params
        x0, y0, x1, y1 = window or (0, 0, gray.shape[1], gray.shape[0])
        roi = gray[y0:y1, x0:x1]
        if roi.shape[0] < 8 or roi.shape[1] < 8:
            return []
        win = p.candidate_window_px | 1
        mask = cv2.adaptiveThreshold(roi, 255, cv2.ADAPTIVE_THRESH_MEAN_C, cv2.THRESH_BINARY, win,
                                     -p.candidate_offset)
        contours, _ = cv2.findContours(mask, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
        lo, hi = area_range or (12.0, (p.max_side_px * (_CELLS + 2) / _CELLS) ** 2 * 1.6)
        inner = (_CELLS / (_CELLS + 2)) ** 2  # marker area / margin area
        found = []
        for c in contours:
            area = cv2.contourArea(c)
            if area < 8.0 or area > hi:
                continue
            (cx, cy), (w, h), angle = cv2.minAreaRect(c)
            if w < 2 or h < 2 or not 0.6 < w / h < 1.67 or area / (w * h) < 0.6:
                continue  # not a square seen at an angle
            for margin_area in (area, area / inner):
                if lo <= margin_area <= hi:
                    found.append((margin_area, np.array([cx + x0, cy + y0]), math.sqrt(margin_area),
                                  math.radians(angle)))
        found.sort(key=lambda f: -f[0])
        return [(c, side, a) for _, c, side, a in found[: p.max_candidates]]

    def find_new(self, gray: np.ndarray, model: PinholeModel, wanted: dict[int, tuple[float, float]],
                 ideal_to_plane, taken: Sequence[np.ndarray] = (),
                 window: tuple[int, int, int, int] | None = None) -> list[HatFit]:
        """Hats of `wanted` (id -> (size, height)) among the bright square blobs.

        Every blob is screened against every id of a plausible size at four headings (no search), the best
        pairs are fitted, and ids are given to blobs jointly: the assignment with the highest total score
        wins, and an id is accepted only if every assignment that places it elsewhere (or nowhere) scores
        `min_margin_new` less. Two tanks whose ids look alike under blur are told apart by both blobs at
        once. `ideal_to_plane(pixel (2,), height) -> (x, y) | None` back-projects an image pixel onto a hat
        plane; blobs at `taken` centres (hats already found) are skipped.
        """
        p = self.params
        blobs: list[tuple[np.ndarray, list[float], float]] = []
        for centre, side, base in self.candidates(gray, window, self.margin_area_range(model, wanted)):
            if any(np.linalg.norm(centre - c) < 4.0 for c in taken):
                continue
            same = next((b for b in blobs if np.linalg.norm(b[0] - centre) < 3.0), None)
            if same is not None:
                same[1].append(side)  # the same blob read as margin and as marker: one place, two sizes
            else:
                blobs.append((centre, [side], base))
        screened = []  # (start score, blob index, id, x, y, theta)
        for b, (centre, sides, base) in enumerate(blobs):
            for hat_id, (size, height) in wanted.items():
                xy = ideal_to_plane(centre, height)
                if xy is None:
                    continue
                expect = self.corners(model, xy[0], xy[1], 0.0, size * (_CELLS + 2) / _CELLS, height)
                if not np.all(np.isfinite(expect)):
                    continue
                area = abs(cv2.contourArea(expect.astype(np.float32)))
                if math.sqrt(area) * _CELLS / (_CELLS + 2) > p.max_side_px or \
                        all(abs(sd * sd / max(area, 1e-9) - 1.0) > p.candidate_area_tolerance for sd in sides):
                    continue  # a blob of another size than this hat would have here
                theta = _image_to_heading(model, xy, height, base)
                patch = self._patch(gray, self.corners(model, xy[0], xy[1], theta, size, height))
                if patch is None or float((patch * self.square_template()).mean()) < p.min_square_score:
                    continue  # not a marker's square (of this size) at all
                for quarter in range(4):
                    theta = _image_to_heading(model, xy, height, base + quarter * math.pi / 2)
                    s0 = float(self.scores(gray, model, hat_id, xy[0], xy[1], theta, size, height).max())
                    screened.append((s0, b, hat_id, xy[0], xy[1], theta))
        screened.sort(key=lambda c: -c[0])
        fits: dict[tuple[int, int], HatFit] = {}  # (blob, id) -> best fit
        turns: dict[tuple[int, int], float] = {}  # (blob, id) -> best score at the fit's other quarter turns
        tried: set[tuple[int, int]] = set()
        for s0, b, hat_id, x, y, theta in screened:
            if len(tried) >= p.max_fits_new or s0 < p.min_score_new - 0.3:
                break
            if (b, hat_id) in tried:
                continue
            tried.add((b, hat_id))
            size, height = wanted[hat_id]
            f = self.fit(gray, model, hat_id, size, height, x, y, theta)
            if f.score < p.min_score_new or not np.all(np.isfinite(f.corners)):
                continue
            fits[(b, hat_id)] = f
            turns[(b, hat_id)] = max(float(self.scores(gray, model, hat_id, f.x, f.y, f.theta + q * math.pi / 2,
                                                       size, height).max()) for q in (1, 2, 3))
        if not fits:
            return []
        ids = sorted({i for _, i in fits})
        best = _best_assignment(ids, fits, {})
        out = []
        for hat_id, b in best[1].items():
            f = fits[(b, hat_id)]
            if f.score - turns[(b, hat_id)] < p.min_margin_new:
                continue  # the heading is a quarter turn from ambiguous
            rival = _best_assignment(ids, fits, {hat_id: b})[0]  # the best where this id is not on this blob
            if best[0] - rival >= p.min_margin_new:
                out.append(f)
        return out


def _best_assignment(ids: list[int], fits: dict[tuple[int, int], HatFit],
                     forbid: dict[int, int]) -> tuple[float, dict[int, int]]:
    """Ids to blobs (each blob at most once, an id may stay unplaced) maximising the summed fit scores;
    `forbid` (id -> blob) excludes one placement. Brute force: a few ids and blobs per frame."""
    options = {i: [b for (b, j) in fits if j == i and forbid.get(i) != b] for i in ids}

    def search(k: int, used: frozenset) -> tuple[float, dict[int, int]]:
        if k == len(ids):
            return 0.0, {}
        i = ids[k]
        total, placed = search(k + 1, used)  # i not placed
        for b in options[i]:
            if b in used:
                continue
            sub, sub_placed = search(k + 1, used | {b})
            if sub + fits[(b, i)].score > total:
                total, placed = sub + fits[(b, i)].score, {**sub_placed, i: b}
        return total, placed

    return search(0, frozenset())


def _normalised(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float32)
    a = a - a.mean()
    sd = float(a.std())
    return a / sd if sd > 1e-6 else a


def _image_to_heading(model: PinholeModel, xy: Sequence[float], height: float, edge_angle: float,
                      ideal_centre: np.ndarray | None = None) -> float:
    """The heading at (x, y) on the plane z = height for which the marker's top edge (TL -> TR, which runs
    along heading - 90 deg on the plane) points along `edge_angle` in the image: a short step along that
    image direction, back-projected onto the plane, gives the edge's direction there."""
    x, y = xy
    c = model.project(np.array([[x, y, height]]))[0] if ideal_centre is None else ideal_centre
    step = c + 4.0 * np.array([math.cos(edge_angle), math.sin(edge_angle)])
    p = model.pixel_to_plane(np.array([c, step]), height)
    d = p[1] - p[0]
    if not np.all(np.isfinite(d)) or not np.any(d):
        return 0.0
    return math.atan2(d[1], d[0]) + math.pi / 2

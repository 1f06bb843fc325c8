"""Lens intrinsics from a printed board: `protege calibrate-intrinsics` and the printable board itself.

The field markers fix the camera's pose, but only once the lens is known: a
real webcam bends straight lines (k1 = -0.25 is typical for a wide one) and
its focal length is not on the box. This is the usual OpenCV route: hold a
printed ChArUco board (or a plain chessboard) in front of the camera at many
places and angles, find its corners in each frame, and let
``cv2.calibrateCamera`` fit the camera matrix and distortion coefficients.

A ChArUco board is the default because every corner is identified by the
markers around it, so a board partly out of the frame (where distortion is
strongest, and most useful to measure) still counts. Its markers come from a
different dictionary than the hats (DICT_5X5_100, not DICT_4X4_50), so a
board in view is never read as a robot.

The result goes into the camera's calibration file (intrinsics only, until
`protege calibrate` adds the pose on the field); ``[vision] intrinsics`` and
``protege calibrate --intrinsics`` read it back.
"""

from __future__ import annotations

import argparse
import math
import struct
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import cv2
import numpy as np

from .calibration import CalibrationError, Intrinsics
from .markers import to_gray

BOARD_KINDS = ("charuco", "chessboard")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


class IntrinsicsError(CalibrationError):
    """The frames do not give a usable lens calibration (too few views of the board, or a poor fit)."""


@dataclass(frozen=True)
class BoardParams:
    """The printed calibration board; what is printed must match what the calibrator is told."""

    kind: str = "charuco"  # charuco | chessboard
    squares_x: int = 7  # squares across (the long side)
    squares_y: int = 5  # squares down
    square_mm: float = 30.0  # side of one chessboard square as printed (measure it: printers scale)
    marker_mm: float = 22.0  # side of the ArUco marker inside a white square (charuco only)
    dictionary: str = "DICT_5X5_100"  # charuco markers: not the hats' dictionary, so a board is never a robot
    legacy_pattern: bool = False  # boards printed by OpenCV < 4.6 (or calib.io) with an even number of rows
    margin_mm: float = 10.0  # white margin printed around the board

    def __post_init__(self) -> None:
        if self.kind not in BOARD_KINDS:
            raise ValueError(f"board kind {self.kind!r}: use one of {', '.join(BOARD_KINDS)}")
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"a {self.squares_x}x{self.squares_y} board is too small: at least 3x3 squares")
        if not self.square_mm > 0 or self.margin_mm < 0:
            raise ValueError("square_mm must be > 0 and margin_mm >= 0")
        if self.kind == "charuco" and not 0 < self.marker_mm < self.square_mm:
            raise ValueError(f"marker_mm = {self.marker_mm} must be between 0 and square_mm = {self.square_mm}")

    @property
    def size_mm(self) -> tuple[float, float]:
        """The printed sheet's size (width, height) in mm, margins included."""
        return (self.squares_x * self.square_mm + 2 * self.margin_mm,
                self.squares_y * self.square_mm + 2 * self.margin_mm)

    def describe(self) -> str:
        extra = f", markers {self.marker_mm} mm {self.dictionary}" if self.kind == "charuco" else ""
        return f"{self.kind} {self.squares_x}x{self.squares_y} squares of {self.square_mm} mm{extra}"

    def charuco(self) -> "cv2.aruco.CharucoBoard":
        try:
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        except AttributeError:
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}") from None
        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm / 1000.0,
                                       self.marker_mm / 1000.0, dictionary)
        board.setLegacyPattern(self.legacy_pattern)
        return board

    def chessboard_points(self) -> np.ndarray:
        """Inner corners of a chessboard (row by row), metres on the board's plane (z = 0)."""
        nx, ny = self.squares_x - 1, self.squares_y - 1
        g = np.zeros((nx * ny, 3), np.float32)
        g[:, :2] = np.mgrid[0:nx, 0:ny].T.reshape(-1, 2) * (self.square_mm / 1000.0)
        g[:, :2] += self.square_mm / 1000.0  # the same origin as the ChArUco board: the outer corner
        return g

    def image(self, px_per_mm: float) -> np.ndarray:
        """The sheet to print (gray uint8), margins included, at `px_per_mm` resolution."""
        w_mm, h_mm = self.size_mm
        size = (int(round(w_mm * px_per_mm)), int(round(h_mm * px_per_mm)))
        margin = int(round(self.margin_mm * px_per_mm))
        if self.kind == "charuco":
            return self.charuco().generateImage(size, marginSize=margin, borderBits=1)
        img = np.full((size[1], size[0]), 255, np.uint8)
        sq = self.square_mm * px_per_mm
        for j in range(self.squares_y):
            for i in range(self.squares_x):
                if (i + j) % 2 == 0:
                    x0, y0 = int(round(margin + i * sq)), int(round(margin + j * sq))
                    x1, y1 = int(round(margin + (i + 1) * sq)), int(round(margin + (j + 1) * sq))
                    img[y0:y1, x0:x1] = 0
        return img


@dataclass(frozen=True)
class IntrinsicsParams:
    """How the lens is fitted from the board views."""

    min_corners: int = 8  # board corners a frame needs to count as a view
    min_views: int = 10  # views needed for a calibration
    max_views: int = 60  # more are thinned evenly (calibrateCamera's cost grows with them)
    min_view_shift_px: float = 20.0  # a view whose corners moved less than this from the last one kept is skipped
    fix_k3: bool = True  # fit k1, k2, p1, p2 only: k3 is poorly determined by webcam views and wanders
    zero_tangential: bool = False  # assume p1 = p2 = 0
    rational: bool = False  # OpenCV's 8-coefficient rational model (fisheye-like lenses)
    max_rms_px: float = 1.0  # a fit worse than this is refused
    outlier_factor: float = 3.0  # views whose error is this many times the median (and > 0.5 px) are dropped once
    frame_step: int = 1  # read every n-th frame of a video


def write_board_png(path: str | Path, board: BoardParams, dpi: float = 300.0) -> tuple[int, int]:
    """The printable board as a PNG that says its size (pHYs), so it prints at `board.size_mm` at 100 %.

    Returns the image size in pixels.
    """
    img = board.image(dpi / 25.4)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError("cv2 could not encode the board as PNG")
    data = _with_phys(buf.tobytes(), dpi)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return img.shape[1], img.shape[0]


def _with_phys(png: bytes, dpi: float) -> bytes:
    """Insert a pHYs chunk (pixels per metre) right after IHDR: printers and viewers then know the size."""
    ppm = int(round(dpi / 0.0254))
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    ihdr_end = 8 + 8 + 13 + 4  # signature, IHDR length+type, IHDR data, CRC
    return png[:ihdr_end] + chunk + png[ihdr_end:]


def write_marker_png(path: str | Path, marker_id: int, side_mm: float, dpi: float = 300.0,
                     dictionary: str = "DICT_4X4_50") -> tuple[int, int]:
    """One ArUco marker to print: a black square of `side_mm` (border included) with a one-cell white margin
    (what the detector and the renderer expect around hats and field markers), stating its size (pHYs)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    cells = d.markerSize + 2  # the bits and the one-cell black border
    cell_px = max(1, int(round(side_mm / cells * dpi / 25.4)))
    core = cv2.aruco.generateImageMarker(d, int(marker_id), cells * cell_px, borderBits=1)
    img = cv2.copyMakeBorder(core, cell_px, cell_px, cell_px, cell_px, cv2.BORDER_CONSTANT, value=255)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError("cv2 could not encode the marker as PNG")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the PNG states the resolution the squares really have (cells are whole pixels)
    path.write_bytes(_with_phys(buf.tobytes(), cell_px * cells / side_mm * 25.4))
    return img.shape[1], img.shape[0]


def write_team_markers(folder: str | Path, dpi: float = 300.0) -> list[Path]:
    """The field's six calibration markers and a hat of every id and body size, as PNGs to print at 100 %."""
    from ..hardware.profiles import PROFILES
    from ..runtime.geometry import FIELD_MARKER_SIZE, default_field_markers

    folder = Path(folder)
    out = []
    for m in default_field_markers():
        p = folder / f"field-{m.marker_id}-{FIELD_MARKER_SIZE * 1000:g}mm.png"
        write_marker_png(p, m.marker_id, FIELD_MARKER_SIZE * 1000, dpi)
        out.append(p)
    sizes = sorted({round(prof.hat_size * 1000, 1) for prof in PROFILES.values()})
    for hat_id in range(10):
        for size in sizes:
            p = folder / f"hat-{hat_id}-{size:g}mm.png"
            write_marker_png(p, hat_id, size, dpi)
            out.append(p)
    return out


def png_dpi(data: bytes) -> float | None:
    """The resolution a PNG's pHYs chunk states, in dots per inch (None when it states none)."""
    pos = 8
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        if kind == b"pHYs":
            x, _y, unit = struct.unpack(">IIB", data[pos + 8:pos + 17])
            return x * 0.0254 if unit == 1 else None
        if kind == b"IDAT":
            return None
        pos += 12 + length
    return None


class BoardFinder:
    """Finds the board's corners in one frame: (board points (N, 3), pixels (N, 2)) or None."""

    def __init__(self, board: BoardParams, params: IntrinsicsParams = IntrinsicsParams()) -> None:
        self.board = board
        self.params = params
        if board.kind == "charuco":
            self._charuco = board.charuco()
            self._detector = cv2.aruco.CharucoDetector(self._charuco)
        else:
            self._points = board.chessboard_points()

    def find(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        gray = to_gray(image)
        if self.board.kind == "charuco":
            corners, ids, _marker_corners, _marker_ids = self._detector.detectBoard(gray)
            if ids is None or len(ids) < self.params.min_corners:
                return None
            if self._charuco.checkCharucoCornersCollinear(ids):
                return None  # one row of corners says nothing about the plane
            obj, img = self._charuco.matchImagePoints(corners, ids)
            return obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32)
        pattern = (self.board.squares_x - 1, self.board.squares_y - 1)
        found, corners = cv2.findChessboardCornersSB(gray, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE
                                                     | cv2.CALIB_CB_ACCURACY)
        if not found or corners is None or len(self._points) < self.params.min_corners:
            return None
        return self._points, corners.reshape(-1, 2).astype(np.float32)


def calibrate_intrinsics(frames: Iterable[np.ndarray], board: BoardParams,
                         params: IntrinsicsParams = IntrinsicsParams(), source: str = "") -> Intrinsics:
    """Camera matrix and distortion from frames that show the board; raises IntrinsicsError when they cannot.

    Views that barely differ from the previous one (a still board in a video) are skipped, more than
    `max_views` are thinned evenly, and views far worse than the rest (a misread corner, motion blur)
    are dropped before the final fit.
    """
    finder = BoardFinder(board, params)
    views: list[tuple[np.ndarray, np.ndarray]] = []
    size: tuple[int, int] | None = None
    seen = 0
    last: np.ndarray | None = None
    for image in frames:
        s = (image.shape[1], image.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise IntrinsicsError(f"frames change size ({size[0]}x{size[1]} then {s[0]}x{s[1]})")
        seen += 1
        got = finder.find(image)
        if got is None:
            continue
        centre = got[1].mean(axis=0)
        spread = got[1].std(axis=0)
        sig = np.concatenate([centre, spread, [len(got[1])]])
        if last is not None and np.abs(sig - last).max() < params.min_view_shift_px:
            continue
        last = sig
        views.append(got)
    if size is None:
        raise IntrinsicsError("no frames to calibrate from")
    if len(views) < params.min_views:
        raise IntrinsicsError(f"the board ({board.describe()}) was found in {len(views)} distinct view(s) of "
                              f"{seen} frame(s); at least {params.min_views} are needed — move it around the "
                              f"whole image, tilted, and check the board settings match the print")
    if len(views) > params.max_views:
        keep = np.linspace(0, len(views) - 1, params.max_views).round().astype(int)
        views = [views[i] for i in keep]
    flags = 0
    if params.fix_k3 and not params.rational:
        flags |= cv2.CALIB_FIX_K3
    if params.zero_tangential:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if params.rational:
        flags |= cv2.CALIB_RATIONAL_MODEL
    rms, K, dist, errors = _fit(views, size, flags)
    median = float(np.median(errors))
    bad = [i for i, e in enumerate(errors) if e > params.outlier_factor * median and e > 0.5]
    if bad and len(views) - len(bad) >= params.min_views:
        views = [v for i, v in enumerate(views) if i not in set(bad)]
        rms, K, dist, errors = _fit(views, size, flags)
    if not math.isfinite(rms) or rms > params.max_rms_px:
        raise IntrinsicsError(f"the lens fit is poor: {rms:.2f} px RMS over {len(views)} views (limit "
                              f"{params.max_rms_px} px) — blurred frames, or board settings that do not match "
                              f"the print ({board.describe()})")
    return Intrinsics(size[0], size[1], tuple(tuple(float(v) for v in row) for row in K),
                      tuple(float(v) for v in dist.ravel()), float(rms), len(views), source or board.describe(),
                      time.time())


def _fit(views: list[tuple[np.ndarray, np.ndarray]], size: tuple[int, int],
         flags: int) -> tuple[float, np.ndarray, np.ndarray, list[float]]:
    obj = [v[0].reshape(-1, 1, 3) for v in views]
    img = [v[1].reshape(-1, 1, 2) for v in views]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    try:
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=flags,
                                                         criteria=criteria)
    except cv2.error as exc:
        raise IntrinsicsError(f"cv2.calibrateCamera failed: {exc}") from None
    errors = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        errors.append(float(np.sqrt(np.mean(np.sum((proj - i).reshape(-1, 2) ** 2, axis=1)))))
    return float(rms), K, dist, errors


def board_corners_facing(position: Sequence[float], R: np.ndarray, t: np.ndarray, K: np.ndarray,
                         pixel: Sequence[float], distance: float, size_m: tuple[float, float],
                         tilt_deg: tuple[float, float] = (0.0, 0.0), roll_deg: float = 0.0) -> np.ndarray:
    """World corners (TL, TR, BR, BL; (4, 3)) of a board of `size_m` held `distance` m from a camera,
    centred on the ray through ideal `pixel`, facing the camera and then tilted about its own axes.

    For synthetic board views (tests, benches): a person waving a board in front of the lens.
    `position` is the camera centre; R, t, K its pose and intrinsics (x_cam = R x_world + t).
    """
    ray = np.linalg.inv(np.asarray(K, dtype=float)) @ np.array([pixel[0], pixel[1], 1.0])
    centre_cam = ray / np.linalg.norm(ray) * distance
    ax, ay = (math.radians(v) for v in tilt_deg)
    rz = math.radians(roll_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rr = np.array([[math.cos(rz), -math.sin(rz), 0], [math.sin(rz), math.cos(rz), 0], [0, 0, 1]])
    rot = rx @ ry @ rr  # board axes in camera coordinates: x right, y down, facing the camera
    w, h = size_m
    local = np.array([[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0], [-w / 2, h / 2, 0]])
    cam = centre_cam + local @ rot.T
    R = np.asarray(R, dtype=float)
    return (cam - np.asarray(t, dtype=float).reshape(3)) @ R  # R.T @ (x_cam - t) for each row


# ------------------------------------------------------------------ frame sources


def iter_frames(source: str, frame_step: int = 1, limit: int = 0) -> Iterator[np.ndarray]:
    """Frames of a folder of images (sorted by name), an image glob, a video file, a device index or a URL."""
    path = Path(source)
    files: list[Path] | None = None
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise IntrinsicsError(f"{source}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    elif any(c in source for c in "*?["):
        files = sorted(Path().glob(source)) if not path.is_absolute() else sorted(
            Path(path.anchor).glob(str(path.relative_to(path.anchor))))
        if not files:
            raise IntrinsicsError(f"{source}: no file matches")
    elif path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
        files = [path]
    n = 0
    step = max(1, frame_step)
    if files is not None:
        for i, f in enumerate(files):
            if i % step:
                continue
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise IntrinsicsError(f"{f}: not an image cv2 can read")
            yield img
            n += 1
            if limit and n >= limit:
                return
        return
    target: int | str = int(source) if source.isdigit() else source
    cap = cv2.VideoCapture(target)
    if not cap.isOpened():
        raise IntrinsicsError(f"cv2.VideoCapture could not open {source!r}")
    try:
        i = 0
        while True:
            ok, img = cap.read()
            if not ok:
                return
            i += 1
            if (i - 1) % step:
                continue
            yield img
            n += 1
            if limit and n >= limit:
                return
    finally:
        cap.release()


# ------------------------------------------------------------------ CLI


def _until_interrupted(frames: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    """A live camera never ends: Ctrl-C stops reading, and the views so far are calibrated from."""
    try:
        yield from frames
    except KeyboardInterrupt:
        print("calibrate-intrinsics: stopped reading; fitting the views seen so far", flush=True)


def _board_from_args(a: argparse.Namespace) -> BoardParams:
    try:
        sx, sy = (int(v) for v in a.squares.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--squares {a.squares!r}: expected COLSxROWS, e.g. 7x5") from None
    return BoardParams(kind=a.board, squares_x=sx, squares_y=sy, square_mm=a.square_mm, marker_mm=a.marker_mm,
                       dictionary=a.dictionary, legacy_pattern=a.legacy, margin_mm=a.margin_mm)


def main(argv: Sequence[str] | None = None) -> int:
    d, b = IntrinsicsParams(), BoardParams()
    ap = argparse.ArgumentParser(
        prog="protege calibrate-intrinsics",
        description="Lens intrinsics (camera matrix, distortion) from views of a printed ChArUco or chessboard "
                    "board; or, with --write-board, the board to print.")
    ap.add_argument("--source", help="a video file, a device index (0), a URL, a folder of images or a glob")
    ap.add_argument("--out", help="calibration file to write (intrinsics only until `protege calibrate` adds "
                                  "the pose on the field)")
    ap.add_argument("--camera", default="main", help="camera name stored in the file")
    ap.add_argument("--board", choices=BOARD_KINDS, default=b.kind)
    ap.add_argument("--squares", default=f"{b.squares_x}x{b.squares_y}", help="squares across x down (7x5)")
    ap.add_argument("--square-mm", type=float, default=b.square_mm, help="square side as printed, mm")
    ap.add_argument("--marker-mm", type=float, default=b.marker_mm, help="ChArUco marker side as printed, mm")
    ap.add_argument("--dictionary", default=b.dictionary, help="ChArUco marker dictionary")
    ap.add_argument("--legacy", action="store_true", help="a board from OpenCV < 4.6 or calib.io (even rows)")
    ap.add_argument("--margin-mm", type=float, default=b.margin_mm, help="white margin of a written board, mm")
    ap.add_argument("--frames", type=int, default=0, help="read at most this many frames (0 = all)")
    ap.add_argument("--frame-step", type=int, default=d.frame_step, help="use every n-th frame of a video")
    ap.add_argument("--min-views", type=int, default=d.min_views)
    ap.add_argument("--max-rms", type=float, default=d.max_rms_px, help="refuse a fit worse than this, px")
    ap.add_argument("--fit-k3", action="store_true", help="also fit k3 (default: fixed at 0)")
    ap.add_argument("--rational", action="store_true", help="OpenCV's rational (8-coefficient) model")
    ap.add_argument("--write-board", metavar="PNG", help="write the printable board as a PNG and exit")
    ap.add_argument("--write-markers", metavar="DIR", help="write the six field markers and hats (ids 0-9, every "
                                                           "body's hat size) as PNGs to print, and exit")
    ap.add_argument("--dpi", type=float, default=300.0, help="resolution of the written board")
    a = ap.parse_args(argv)
    try:
        board = _board_from_args(a)
    except ValueError as exc:
        print(f"calibrate-intrinsics: {exc}")
        return 2
    if a.write_markers:
        paths = write_team_markers(a.write_markers, a.dpi)
        print(f"wrote {len(paths)} markers to {a.write_markers} (field-<id>-<size>.png, hat-<id>-<size>.png): print at "
              f"100 %; the size is the black square's side, the white margin around it belongs to the marker. Lay the "
              f"field markers flat, 0.16 m outside the boundary at the corners and halfway lines (docs/protocol.md)")
        return 0
    if a.write_board:
        w, h = write_board_png(a.write_board, board, a.dpi)
        wm, hm = board.size_mm
        print(f"wrote {a.write_board}: {board.describe()}, {w}x{h} px at {a.dpi:g} dpi = {wm:g} x {hm:g} mm. "
              f"Print at 100 % (no 'fit to page'), then measure a square and pass --square-mm if it differs.")
        return 0
    if not a.source or not a.out:
        ap.error("--source and --out are needed (or --write-board PNG)")
    params = IntrinsicsParams(min_views=a.min_views, max_rms_px=a.max_rms, fix_k3=not a.fit_k3,
                              rational=a.rational, frame_step=a.frame_step)
    try:
        intr = calibrate_intrinsics(_until_interrupted(iter_frames(a.source, params.frame_step, a.frames)), board,
                                    params, source=f"{board.describe()} from {a.source}")
    except (CalibrationError, OSError) as exc:
        print(f"calibrate-intrinsics failed: {exc}")
        return 1
    intr.save(a.out, camera=a.camera)
    K = np.array(intr.K)
    hfov = math.degrees(2 * math.atan(intr.width / (2 * K[0, 0])))
    print(f"wrote {a.out}: {intr.width}x{intr.height}, fx = {K[0, 0]:.1f} fy = {K[1, 1]:.1f} px "
          f"(hfov {hfov:.1f} deg), centre ({K[0, 2]:.1f}, {K[1, 2]:.1f}), dist = "
          f"[{', '.join(f'{v:.4f}' for v in intr.dist)}], {intr.rms_px:.3f} px RMS over {intr.views} views. "
          f"Next: protege calibrate --intrinsics {a.out} --out {a.out} (the pose on the field)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

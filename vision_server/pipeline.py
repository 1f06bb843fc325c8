"""The vision server's pure core: camera frames in, DetectionFrame and RobotPose messages out. No zenoh.

Why its own module: in-process users (the episode runner, self-observation,
the benches, tests) need the same detector and calibration logic the vision
node runs, without importing the node and its zenoh wiring. The node
(vision_server/node.py) feeds it frames from a source and publishes what it
returns. :class:`VisionConfig` is what both read: the hats (which robot wears
which ArUco id, how high) and the [vision], [detector] and [calibration] tables.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..runtime.config import ConfigError
from ..runtime.geometry import DEFAULT_FIELD, FieldMarker, FieldSpec, default_field_markers
from ..runtime.messages import BallDetection, DetectionFrame, RobotDetection, RobotPose
from .calibration import (Calibration, CalibrationError, CalibrationFileError, CalibrationMonitor, CalibrationParams,
                          Intrinsics, calibrate_from_frames, file_has_pose)
from .detect import Detector, DetectorParams
from .markers import FrameError
from .sources import Frame

log = logging.getLogger("protege.vision")


@dataclass(frozen=True)
class HatSpec:
    """Which robot wears which hat, and how high it is."""

    robot: str
    hat_id: int
    hat_height: float  # m
    hat_size: float = 0.0  # m, side of the black square; 0 = unknown (not used to grade confidence)


@dataclass(frozen=True)
class VisionParams:
    """How the vision node runs; a team file's [vision] table overrides fields by name."""

    camera: str = "main"  # camera name: keys camera/<camera>/frame and vision/<camera>/detections
    source: str = "zenoh"  # "zenoh", a device index, a URL or a video file
    calibration: str = ""  # calibration JSON to load; "" = calibrate from the first frames (a file holding only
    #                        intrinsics, from `protege calibrate-intrinsics`, is used as the lens and the pose solved)
    save_calibration: str = ""  # where to write a calibration made at start-up ("" = do not)
    intrinsics: str = ""  # lens for start-up calibration: a file from `protege calibrate-intrinsics` (or any
    #                       calibration file: its K and dist), scaled to the frames' size when it differs
    camera_matrix: tuple[float, ...] = ()  # lens as numbers instead: fx, fy, cx, cy (or the 9 of K), at frame size
    dist: tuple[float, ...] = ()  # OpenCV distortion coefficients (k1, k2, p1, p2[, k3]) for camera_matrix or hfov
    hfov_deg: float = 0.0  # known horizontal field of view for start-up calibration; 0 = estimate focal length
    realtime: bool = False  # a video file source is paced at its own timestamps (else read as fast as it goes)
    uncalibrated_log_period: float = 5.0  # s between log lines saying why the server cannot calibrate
    calibration_publish_period: float = 5.0  # s between republishing camera/<camera>/calibration (and on changes)
    calibration_frames: int = 5  # frames whose marker corners are combined for start-up calibration
    recalibrate: bool = True  # re-estimate the pose when the field markers drift
    publish_poses: bool = True  # fan out RobotPose per robot
    min_confidence: float = 0.0  # detections below this are not published
    lockstep: bool = False  # ack each clock tick after the frame of that tick is published
    lockstep_frame_wait: float = 0.5  # s of wall time to wait for a tick's frame before acking anyway
    read_timeout: float = 0.02  # s the loop waits for a frame before serving zenoh/timers
    cv_threads: int = 1  # OpenCV worker threads (0 = OpenCV's default); 1 keeps latency steady on shared cores


@dataclass
class VisionConfig:
    team: str = "default"
    name: str = ""  # node name; "" = vision-<camera>
    hats: tuple[HatSpec, ...] = ()
    vision: VisionParams = VisionParams()
    detector: DetectorParams = DetectorParams()
    calibration: CalibrationParams = CalibrationParams()
    field: FieldSpec = DEFAULT_FIELD  # the team's [field]: where the calibration markers lie

    @property
    def field_markers(self) -> tuple[FieldMarker, ...]:
        """The calibration markers of this field (the sim draws the same ones)."""
        return default_field_markers(self.field)

    @property
    def node_name(self) -> str:
        return self.name or f"vision-{self.vision.camera}"

    def hat_table(self) -> dict[int, tuple]:
        table: dict[int, tuple] = {}
        for h in self.hats:
            if h.hat_id in table:
                raise ConfigError("hats", f"hat id {h.hat_id} is worn by both {table[h.hat_id][0]} and {h.robot}")
            table[h.hat_id] = (h.robot, h.hat_height, h.hat_size) if h.hat_size > 0 else (h.robot, h.hat_height)
        return table


def lens_from_params(v: VisionParams, width: int, height: int) -> Intrinsics | None:
    """The lens the start-up calibration assumes, from [vision]: camera_matrix (+ dist), else an intrinsics
    file, else a calibration file holding only intrinsics, else hfov_deg (+ dist); None = estimate the focal
    length (a distortion-free lens). Raises CalibrationError / CalibrationFileError when they cannot be used."""
    if v.camera_matrix:
        try:
            return Intrinsics.from_matrix(v.camera_matrix, v.dist, width, height, "[vision] camera_matrix and dist")
        except ValueError as exc:
            raise CalibrationError(f"[vision] {exc}") from None
    path = v.intrinsics or (v.calibration if v.calibration and not file_has_pose(v.calibration) else "")
    if path:
        lens = Intrinsics.load(path).scaled_to(width, height)
        if v.dist:
            lens = Intrinsics.from_matrix(lens.matrix().ravel(), v.dist, width, height,
                                          f"{lens.source}, dist from [vision]")
        return lens
    if v.hfov_deg:
        lens = Intrinsics.from_fov(width, height, v.hfov_deg)
        if v.dist:
            lens = Intrinsics.from_matrix(lens.matrix().ravel(), v.dist, width, height,
                                          f"hfov {v.hfov_deg:g} deg and [vision] dist")
        return lens
    return None


class VisionPipeline:
    """Frames in, (DetectionFrame, [RobotPose]) out; calibrates itself when it has no calibration.

    `state` says where it stands, for the node's status: "calibrating" (collecting the first frames),
    "uncalibrated" (it tried and could not; `reason` says why, and it keeps trying on new frames) or
    "calibrated". While not calibrated it publishes nothing, and says why in its log every
    ``uncalibrated_log_period`` seconds.
    """

    def __init__(self, config: VisionConfig, calibration: Calibration | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.config = config
        self.hats = config.hat_table()
        self.clock = clock
        self.detector: Detector | None = None
        self.monitor: CalibrationMonitor | None = None
        self.counters: dict[str, int] = {"frames": 0, "bad_frames": 0, "published": 0, "recalibrations": 0,
                                         "calibration_waiting": 0}
        self.state = "calibrating"
        self.reason = f"collecting {config.vision.calibration_frames} frames to calibrate from the field markers"
        self.calibration_changes = 0  # bumped whenever the calibration in use changes (the node republishes it)
        self._pending: list[np.ndarray] = []
        self._last_log = float("-inf")
        if calibration is None and config.vision.calibration and file_has_pose(config.vision.calibration):
            calibration = Calibration.load(config.vision.calibration)
        elif calibration is None and config.vision.calibration:
            Intrinsics.load(config.vision.calibration)  # fail now, loudly, on a file that is neither
        if calibration is not None:
            self._use(calibration)

    @property
    def calibration(self) -> Calibration | None:
        return self.monitor.calibration if self.monitor else None

    def _use(self, calibration: Calibration) -> None:
        self.monitor = CalibrationMonitor(calibration, self.config.calibration, markers=self.config.field_markers)
        if self.detector is None:
            self.detector = Detector(calibration, self.hats, self.config.detector)
        else:
            self.detector.calibration = calibration
        self.state, self.reason = "calibrated", ""
        self.calibration_changes += 1

    def _complain(self, reason: str) -> None:
        """Say why there is no calibration: in `state`/`reason` always, in the log every few seconds."""
        self.state, self.reason = "uncalibrated", reason
        now = time.monotonic()
        if now - self._last_log >= self.config.vision.uncalibrated_log_period:
            self._last_log = now
            log.warning("uncalibrated, publishing nothing (%d frames so far): %s", self.counters["frames"], reason)

    def _bootstrap(self, frame: Frame) -> bool:
        """Collect frames until a calibration can be made from them; True once calibrated."""
        if self._pending and self._pending[-1].shape != frame.image.shape:
            # the camera changed size (or an odd frame came first): start collecting again
            self.counters["bad_frames"] += len(self._pending)
            self._pending = []
        self._pending.append(frame.image)
        v = self.config.vision
        if len(self._pending) < v.calibration_frames:
            if self.state == "calibrating":
                self.reason = f"collecting frames to calibrate from the field markers " \
                              f"({len(self._pending)}/{v.calibration_frames})"
            return False
        try:
            h, w = frame.image.shape[:2]
            lens = lens_from_params(v, w, h)
            cal = calibrate_from_frames(self._pending, v.camera, intrinsics=lens,
                                        markers=self.config.field_markers, params=self.config.calibration,
                                        marker_params=self.config.detector.markers)
        except (CalibrationError, CalibrationFileError, FrameError) as exc:
            self.counters["calibration_waiting"] += 1
            self._complain(str(exc))
            self._pending = self._pending[-v.calibration_frames + 1:] if v.calibration_frames > 1 else []
            return False
        self._pending = []
        log.info("calibrated from field markers %s: reprojection error %.3f px (lens: %s)", list(cal.markers),
                 cal.reprojection_error_px, cal.intrinsics_source)
        if v.save_calibration:
            cal.save(v.save_calibration)
        self._use(cal)
        return True

    def process(self, frame: Frame) -> tuple[DetectionFrame, list[RobotPose]] | None:
        """One frame to its messages; None while not yet calibrated or when the frame is unusable."""
        self.counters["frames"] += 1
        if self.detector is None and not self._bootstrap(frame):
            return None
        try:
            found = self.detector.detect_all(frame.image)
        except FrameError as exc:
            self.counters["bad_frames"] += 1
            if self.counters["bad_frames"] == 1:
                log.warning("dropping unusable frame %d (logged once): %s", frame.seq, exc)
            return None
        if self.config.vision.recalibrate and found.field_markers:
            new = self.monitor.update(found.field_markers)
            if new is not None:
                self.detector.calibration = new
                self.counters["recalibrations"] += 1
                self.calibration_changes += 1
                log.warning("camera moved: recalibrated (error now %.3f px)", new.reprojection_error_px)
        cam = self.config.vision.camera
        min_c = self.config.vision.min_confidence
        robots = [RobotDetection(id=r.robot, hat=r.hat_id, x=r.x, y=r.y, theta=r.theta, confidence=r.confidence,
                                 px=r.px, py=r.py) for r in found.robots if r.confidence >= min_c]
        balls = [BallDetection(x=b.x, y=b.y, confidence=b.confidence, px=b.px, py=b.py)
                 for b in found.balls if b.confidence >= min_c]
        det = DetectionFrame(seq=frame.seq, t_capture=frame.t_capture, t_sent=self.clock(), camera=cam,
                             robots=robots, balls=balls)
        poses = []
        if self.config.vision.publish_poses:
            poses = [RobotPose(robot=r.id, seq=frame.seq, t_capture=frame.t_capture, x=r.x, y=r.y, theta=r.theta,
                               confidence=r.confidence, camera=cam) for r in robots if r.id]
        self.counters["published"] += 1
        return det, poses

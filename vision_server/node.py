"""The vision node: camera source -> detector -> DetectionFrame (per frame) and RobotPose (per robot).

Thin by design: :class:`VisionPipeline` (no zenoh) turns frames into messages
and owns calibration (load a file, or calibrate from the first frames, then
watch for drift); :func:`run` wires it to zenoh. Camera frames are taken
newest-first: the source keeps one pending frame and counts the ones it had to
skip, so a slow frame never delays the next.

Run it::

    python -m protege.vision_server.node --team demo --camera main \\
        --hats tank:3:0.06,twin:1:0.12,sapien:4:0.34 [--source zenoh|0|file.mkv|rtsp://...] \\
        [--calibration cal.json | --hfov 70] [--lockstep] [--config vision.toml]

The router comes from PROTEGE_ROUTER / ZENOH_CONFIG (runtime.zconfig).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..runtime.config import ConfigError, build_params, read_config_file
from ..runtime.keys import Keys
from ..runtime.messages import BallDetection, DetectionFrame, RobotDetection, RobotPose
from ..runtime.zconfig import ZenohSettings
from .calibration import (Calibration, CalibrationError, CalibrationMonitor, CalibrationParams, calibrate_from_frames)
from .detect import Detector, DetectorParams
from .markers import FrameError
from .sources import Frame, open_source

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
    calibration: str = ""  # calibration JSON to load; "" = calibrate from the first frames
    save_calibration: str = ""  # where to write a calibration made at start-up ("" = do not)
    hfov_deg: float = 0.0  # known horizontal field of view for start-up calibration; 0 = estimate focal length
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


def parse_hats(text: str) -> tuple[HatSpec, ...]:
    """'tank:3:0.06,twin:1:0.12[:0.08]' -> HatSpecs (robot:hat_id:hat_height[:hat_size])."""
    out = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        parts = item.split(":")
        if len(parts) not in (3, 4):
            raise ConfigError("hats", f"{item!r}: expected robot:hat_id:hat_height[:hat_size]")
        try:
            spec = HatSpec(parts[0], int(parts[1]), float(parts[2]), float(parts[3]) if len(parts) == 4 else 0.0)
        except ValueError:
            raise ConfigError("hats", f"{item!r}: hat_id must be an integer, heights and sizes numbers") from None
        out.append(spec)
    return tuple(out)


def load_config(path: str | Path) -> VisionConfig:
    """A VisionConfig from a TOML or JSON file: team, name, hats = [{robot, hat_id, hat_height, hat_size}],
    and optional [vision], [detector] (with [detector.markers]) and [calibration] tables."""
    return config_from_dict(read_config_file(path), str(path))


def config_from_dict(data: dict[str, Any], where: str = "vision") -> VisionConfig:
    known = {"team", "name", "hats", "vision", "detector", "calibration"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}", "unknown key", ", ".join(sorted(known)))
    hats_raw = data.get("hats", ())
    if isinstance(hats_raw, str):
        hats = parse_hats(hats_raw)
    else:
        hats = tuple(build_params(HatSpec, h, f"{where}.hats[{i}]") for i, h in enumerate(hats_raw))
    return VisionConfig(
        team=str(data.get("team", "default")), name=str(data.get("name", "")), hats=hats,
        vision=build_params(VisionParams, data.get("vision"), f"{where}.vision"),
        detector=build_params(DetectorParams, data.get("detector"), f"{where}.detector"),
        calibration=build_params(CalibrationParams, data.get("calibration"), f"{where}.calibration"),
    )


# ------------------------------------------------------------------ the pure core


class VisionPipeline:
    """Frames in, (DetectionFrame, [RobotPose]) out; calibrates itself when it has no calibration."""

    def __init__(self, config: VisionConfig, calibration: Calibration | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.config = config
        self.hats = config.hat_table()
        self.clock = clock
        self.detector: Detector | None = None
        self.monitor: CalibrationMonitor | None = None
        self.counters: dict[str, int] = {"frames": 0, "bad_frames": 0, "published": 0, "recalibrations": 0,
                                         "calibration_waiting": 0}
        self._pending: list[np.ndarray] = []
        if calibration is None and config.vision.calibration:
            calibration = Calibration.load(config.vision.calibration)
        if calibration is not None:
            self._use(calibration)

    @property
    def calibration(self) -> Calibration | None:
        return self.monitor.calibration if self.monitor else None

    def _use(self, calibration: Calibration) -> None:
        self.monitor = CalibrationMonitor(calibration, self.config.calibration)
        if self.detector is None:
            self.detector = Detector(calibration, self.hats, self.config.detector)
        else:
            self.detector.calibration = calibration

    def _bootstrap(self, frame: Frame) -> bool:
        """Collect frames until a calibration can be made from them; True once calibrated."""
        if self._pending and self._pending[-1].shape != frame.image.shape:
            # the camera changed size (or an odd frame came first): start collecting again
            self.counters["bad_frames"] += len(self._pending)
            self._pending = []
        self._pending.append(frame.image)
        v = self.config.vision
        if len(self._pending) < v.calibration_frames:
            return False
        try:
            cal = calibrate_from_frames(self._pending, v.camera, hfov_deg=v.hfov_deg or None,
                                        params=self.config.calibration, marker_params=self.config.detector.markers)
        except (CalibrationError, FrameError) as exc:
            self.counters["calibration_waiting"] += 1
            if self.counters["calibration_waiting"] in (1, 10, 100):
                log.warning("cannot calibrate yet from %d frames: %s", len(self._pending), exc)
            self._pending = self._pending[-v.calibration_frames + 1:] if v.calibration_frames > 1 else []
            return False
        self._pending = []
        log.info("calibrated from field markers %s: reprojection error %.3f px", list(cal.markers),
                 cal.reprojection_error_px)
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


# ------------------------------------------------------------------ the node


class _TickGate:
    """Lockstep: hold each tick until the frame captured at that tick has been published."""

    def __init__(self, participant: Any, wait: float) -> None:
        self.participant = participant
        self.wait = wait
        self.last_frame_t = float("-inf")
        self.held: list[tuple[int, float, float]] = []  # (tick, t, wall time held)

    def on_tick(self, tick: int, t: float) -> None:
        if self.last_frame_t >= t - 1e-9:
            return  # the frame of this tick is already out: ack now
        self.participant.hold(tick)
        self.held.append((tick, t, time.monotonic()))

    def frame_done(self, t_capture: float) -> None:
        self.last_frame_t = max(self.last_frame_t, t_capture)
        self._release(lambda tick, t, since: t <= t_capture + 1e-9)

    def expire(self) -> None:
        now = time.monotonic()
        self._release(lambda tick, t, since: now - since > self.wait)

    def _release(self, due: Callable[[int, float, float], bool]) -> None:
        keep = []
        for item in self.held:
            if due(*item):
                self.participant.release(item[0])
            else:
                keep.append(item)
        self.held = keep


def run(config: VisionConfig, zenoh_settings: ZenohSettings | None = None, *, duration: float | None = None,
        stop: threading.Event | None = None, install_signals: bool = False) -> dict[str, int]:
    """Run the vision node until stopped (signal, `stop` event, or `duration` s); returns its counters."""
    from ..runtime.node import Node

    import cv2

    keys = Keys(config.team)
    pipeline = VisionPipeline(config)
    v = config.vision
    if v.cv_threads > 0:
        cv2.setNumThreads(v.cv_threads)
    with Node(config.node_name, keys=keys, zenoh_settings=zenoh_settings) as node:
        node.role = "vision"
        if install_signals:
            node.install_signal_handlers()
        det_pub = node.publisher(keys.detections(v.camera), DetectionFrame, express=True)
        pose_pubs = {h.robot: node.publisher(keys.pose(h.robot), RobotPose, express=True) for h in config.hats}
        gate = None
        if v.lockstep:
            from ..runtime.clock import LockstepParticipant

            participant = LockstepParticipant(node)
            gate = _TickGate(participant, v.lockstep_frame_wait)
            participant.on_tick(gate.on_tick)
        source = open_source(v.source, team=config.team, camera=v.camera, session=node.session)
        seen = {"dropped": 0, "skipped": 0}
        deadline = None if duration is None else time.monotonic() + duration
        try:
            while not node.stopping and not (stop is not None and stop.is_set()):
                if deadline is not None and time.monotonic() >= deadline:
                    break
                frame = source.read(timeout=v.read_timeout)
                for name in ("dropped", "skipped"):
                    now = getattr(source, name)
                    if now > seen[name]:
                        node.counters.add(f"frames_{name}", now - seen[name])
                        seen[name] = now
                if frame is not None:
                    node.counters.add("frames_in")
                    bad_before = pipeline.counters["bad_frames"]
                    out = pipeline.process(frame)
                    if pipeline.counters["bad_frames"] > bad_before:
                        node.counters.add("frames_bad", pipeline.counters["bad_frames"] - bad_before)
                    if out is not None:
                        det, poses = out
                        det_pub.put(det)
                        for pose in poses:
                            pub = pose_pubs.get(pose.robot)
                            if pub is not None:
                                pub.put(pose)
                        node.counters.add("detections_out")
                    else:
                        node.counters.add("frames_not_published")
                    if gate is not None:
                        gate.frame_done(frame.t_capture)
                elif source.exhausted:
                    log.info("source %s has no more frames", v.source)
                    break
                if gate is not None:
                    gate.expire()
                node.spin_once(timeout=0.0)
        finally:
            source.close()
        counters = node.counters.snapshot()
    counters.update({f"pipeline_{k}": n for k, n in pipeline.counters.items()})
    return counters


def main(argv: Sequence[str] | None = None) -> int:
    from ..runtime.node import configure_logging

    ap = argparse.ArgumentParser(prog="python -m protege.vision_server.node", description=__doc__.split("\n")[0])
    ap.add_argument("--config", help="TOML or JSON vision config (command-line flags override it)")
    ap.add_argument("--team")
    ap.add_argument("--name", help="node name (default vision-<camera>)")
    ap.add_argument("--camera")
    ap.add_argument("--hats", help="robot:hat_id:hat_height[:hat_size],... e.g. tank:3:0.06,twin:1:0.12")
    ap.add_argument("--source", help="zenoh | device index | URL | video file")
    ap.add_argument("--calibration", help="calibration JSON to load")
    ap.add_argument("--save-calibration", help="write the start-up calibration here")
    ap.add_argument("--hfov", type=float, help="known horizontal field of view (deg) for start-up calibration")
    ap.add_argument("--lockstep", action="store_true", default=None, help="ack clock ticks (sim lockstep)")
    ap.add_argument("--duration", type=float, help="stop after this many seconds")
    ap.add_argument("--zenoh-config", help="zenoh config file (else PROTEGE_ROUTER / ZENOH_CONFIG)")
    a = ap.parse_args(argv)
    try:
        config = load_config(a.config) if a.config else VisionConfig()
        vision = config.vision
        overrides = {"camera": a.camera, "source": a.source, "calibration": a.calibration,
                     "save_calibration": a.save_calibration, "hfov_deg": a.hfov, "lockstep": a.lockstep}
        vision = replace(vision, **{k: val for k, val in overrides.items() if val is not None})
        config = replace(config, vision=vision, team=a.team or config.team, name=a.name or config.name,
                         hats=parse_hats(a.hats) if a.hats else config.hats)
        Keys(config.team)  # validate names before opening anything
        if not config.hats:
            raise ConfigError("hats", "no hats given: pass --hats robot:hat_id:hat_height,... or a config file")
        config.hat_table()
    except (ConfigError, ValueError) as exc:
        print(f"vision: bad configuration: {exc}", file=sys.stderr)
        return 2
    configure_logging(config.node_name)
    settings = ZenohSettings.from_env()
    if a.zenoh_config:
        settings = ZenohSettings(config_file=a.zenoh_config)
    try:
        counters = run(config, settings, duration=a.duration, install_signals=True)
    except Exception as exc:  # a calibration file or source that cannot be opened: say so, exit non-zero
        log.error("vision node failed: %s", exc)
        return 1
    log.info("stopped: %s", counters)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

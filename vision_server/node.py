"""The vision node: camera source -> detector -> DetectionFrame (per frame) and RobotPose (per robot).

Thin by design: :class:`~protege.vision_server.pipeline.VisionPipeline`
(vision_server/pipeline.py, no zenoh) turns frames into messages and owns calibration (load a file, or calibrate from the first frames, then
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
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Sequence

from ..runtime.config import ConfigError, build_params, read_config_file
from ..runtime.geometry import FieldSpec
from ..runtime.keys import Keys
from ..runtime.messages import DetectionFrame, RobotPose
from ..runtime.zconfig import ZenohSettings
from .calibration import CalibrationParams
from .detect import DetectorParams
from .pipeline import HatSpec, VisionConfig, VisionParams, VisionPipeline
from .sources import open_source

log = logging.getLogger("protege.vision")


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
    and optional [vision], [detector] (with [detector.markers]), [calibration] and [field] tables."""
    return config_from_dict(read_config_file(path), str(path))


def config_from_dict(data: dict[str, Any], where: str = "vision") -> VisionConfig:
    known = {"team", "name", "hats", "vision", "detector", "calibration", "field"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}", "unknown key", ", ".join(sorted(known)))
    hats_raw = data.get("hats", ())
    if isinstance(hats_raw, str):
        hats = parse_hats(hats_raw)
    else:
        hats = tuple(build_params(HatSpec, h, f"{where}.hats[{i}]") for i, h in enumerate(hats_raw))
    field_spec = build_params(FieldSpec, data.get("field"), f"{where}.field")
    detector = data.get("detector") or {}
    if not isinstance(detector, dict):
        raise ConfigError(f"{where}.detector", f"expected a table, got {type(detector).__name__}")
    detector = {"ball_radius": field_spec.ball_radius, **detector}  # the field's ball unless the table says otherwise
    return VisionConfig(
        team=str(data.get("team", "default")), name=str(data.get("name", "")), hats=hats,
        vision=build_params(VisionParams, data.get("vision"), f"{where}.vision"),
        detector=build_params(DetectorParams, detector, f"{where}.detector"),
        calibration=build_params(CalibrationParams, data.get("calibration"), f"{where}.calibration"),
        field=field_spec,
    )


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

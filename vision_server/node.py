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

import zenoh
from pathlib import Path
from typing import Any, Callable, Sequence

from ..runtime.config import ConfigError, build_params, read_config_file
from ..runtime.geometry import FieldSpec
from ..runtime.keys import Keys
from ..runtime.messages import CameraCalibration, DetectionFrame, NodeStatus, RobotPose
from ..runtime.trace import tracer
from ..runtime.zconfig import ZenohSettings
from .calibration import Calibration, CalibrationParams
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


class VisionRunError(RuntimeError):
    """The vision node could not do its job (e.g. a file source ended with nothing published); says why."""


def calibration_message(cal: Calibration, changes: int, t_sent: float) -> CameraCalibration:
    """What camera/<camera>/calibration carries: everything an outside checker needs to reproject."""
    return CameraCalibration(
        camera=cal.camera, width=cal.width, height=cal.height,
        K=[float(v) for row in cal.K for v in row], dist=[float(v) for v in cal.dist],
        R=[float(v) for row in cal.R for v in row], t=[float(v) for v in cal.t],
        position=[float(v) for v in cal.model().centre], reprojection_error_px=float(cal.reprojection_error_px),
        markers=[int(m) for m in cal.markers], intrinsics_error_px=float(cal.intrinsics_error_px),
        intrinsics_source=cal.intrinsics_source, focal_estimated=cal.focal_estimated, t_calibrated=cal.created,
        t_sent=t_sent, changes=changes)


def run(config: VisionConfig, zenoh_settings: ZenohSettings | None = None, *, duration: float | None = None,
        stop: threading.Event | None = None, install_signals: bool = False) -> dict[str, int]:
    """Run the vision node until stopped (signal, `stop` event, or `duration` s); returns its counters.

    Raises VisionRunError when a finite source (a file) ends without a single frame published.
    """
    from ..runtime.node import Node

    import cv2

    class VisionNode(Node):
        role = "vision"
        detail = ""

        def status(self) -> NodeStatus:  # the heartbeat says why the server is not publishing
            st = super().status()
            st.detail = self.detail
            return st

    keys = Keys(config.team)
    pipeline = VisionPipeline(config)
    trace = tracer(config.node_name)  # bench_team's hop timestamps, keyed by capture time in ms; None: off
    v = config.vision
    if v.cv_threads > 0:
        cv2.setNumThreads(v.cv_threads)
    with VisionNode(config.node_name, keys=keys, zenoh_settings=zenoh_settings) as node:
        node.role = "vision"
        if install_signals:
            node.install_signal_handlers()
        # Detections, poses and the calibration are small and what every consumer acts on: they block rather
        # than vanish under congestion (zenoh's default drops silently). Their priority is above the camera
        # frames', so a 2.7 MB frame in the same link never delays them (docs/protocol.md, reliability).
        det_pub = node.publisher(keys.detections(v.camera), DetectionFrame, express=True, block=True,
                                 priority=zenoh.Priority.INTERACTIVE_HIGH)
        pose_pubs = {h.robot: node.publisher(keys.pose(h.robot), RobotPose, express=True, block=True,
                                             priority=zenoh.Priority.INTERACTIVE_HIGH) for h in config.hats}
        cal_pub = node.publisher(keys.camera_calibration(v.camera), CameraCalibration, block=True)
        published_changes = [0]

        def publish_calibration(force: bool = False) -> None:
            cal = pipeline.calibration
            if cal is None or (not force and published_changes[0] == pipeline.calibration_changes):
                return
            published_changes[0] = pipeline.calibration_changes
            cal_pub.put(calibration_message(cal, pipeline.calibration_changes, time.time()))

        def report() -> None:
            calibrated = pipeline.state == "calibrated"
            node.state = "running" if calibrated else pipeline.state
            node.detail = "" if calibrated else pipeline.reason
            if not calibrated and pipeline.counters["frames"] == 0:
                node.detail = f"no frames yet from {source_name}"
                reports[0] += 1  # the first report comes before any camera could send: no news yet
                log.log(logging.INFO if reports[0] == 1 else logging.WARNING,
                        "uncalibrated, publishing nothing: no frames yet from %s", source_name)

        reports = [0]

        source_name = v.source if v.source != "zenoh" else f"zenoh {keys.camera_frame(v.camera)}"
        node.every(max(v.calibration_publish_period, 0.1), lambda: publish_calibration(force=True))
        node.every(max(v.uncalibrated_log_period, 0.1), report)
        gate = None
        if v.lockstep:
            from ..runtime.clock import LockstepParticipant

            participant = LockstepParticipant(node)
            gate = _TickGate(participant, v.lockstep_frame_wait)
            participant.on_tick(gate.on_tick)
        source = open_source(v.source, team=config.team, camera=v.camera, session=node.session,
                             realtime=v.realtime)
        seen = {"dropped": 0, "skipped": 0}
        deadline = None if duration is None else time.monotonic() + duration
        finite_end = False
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
                    ms = round(1000 * frame.t_capture)
                    if trace is not None:
                        trace.mark("frame_in_ms", ms)
                    bad_before = pipeline.counters["bad_frames"]
                    out = pipeline.process(frame)
                    if trace is not None:
                        trace.mark("detected_ms", ms)
                    if pipeline.counters["bad_frames"] > bad_before:
                        node.counters.add("frames_bad", pipeline.counters["bad_frames"] - bad_before)
                    publish_calibration()
                    node.state = "running" if pipeline.state == "calibrated" else pipeline.state
                    node.detail = pipeline.reason if pipeline.state != "calibrated" else ""
                    if out is not None:
                        det, poses = out
                        det_pub.put(det)
                        for pose in poses:
                            pub = pose_pubs.get(pose.robot)
                            if pub is not None:
                                pub.put(pose)
                        node.counters.add("detections_out")
                        if trace is not None:
                            trace.mark("published_ms", ms)
                    else:
                        node.counters.add("frames_not_published")
                    if gate is not None:
                        gate.frame_done(frame.t_capture)
                elif source.exhausted:
                    log.info("source %s has no more frames", v.source)
                    finite_end = True
                    break
                if gate is not None:
                    gate.expire()
                node.spin_once(timeout=0.0)
        finally:
            source.close()
        nothing_published = finite_end and pipeline.counters["published"] == 0
        if nothing_published:
            node.exit_code = 1  # the VisionRunError below; what the process exits with should its teardown hang
        counters = node.counters.snapshot()
    counters.update({f"pipeline_{k}": n for k, n in pipeline.counters.items()})
    if nothing_published:
        why = pipeline.reason if pipeline.counters["frames"] else "it held no readable frame"
        raise VisionRunError(f"source {v.source} ended after {pipeline.counters['frames']} frame(s) with none "
                             f"published: {why}")
    return counters


def _parser(prog: str, description: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("--config", help="TOML or JSON vision config (command-line flags override it)")
    ap.add_argument("--team")
    ap.add_argument("--name", help="node name (default vision-<camera>)")
    ap.add_argument("--camera")
    ap.add_argument("--hats", help="robot:hat_id:hat_height[:hat_size],... e.g. tank:3:0.06,twin:1:0.12")
    ap.add_argument("--source", help="zenoh | device index | URL | video file | folder of images")
    ap.add_argument("--calibration", help="calibration JSON to load (one holding only intrinsics: the pose is "
                                          "solved from the first frames)")
    ap.add_argument("--intrinsics", help="lens file from `protege calibrate-intrinsics` for start-up calibration")
    ap.add_argument("--save-calibration", help="write the start-up calibration here")
    ap.add_argument("--hfov", type=float, help="known horizontal field of view (deg) for start-up calibration")
    ap.add_argument("--realtime", action="store_true", default=None,
                    help="pace a video file at its own timestamps (t_capture = wall time then)")
    ap.add_argument("--lockstep", action="store_true", default=None, help="ack clock ticks (sim lockstep)")
    ap.add_argument("--duration", type=float, help="stop after this many seconds")
    ap.add_argument("--zenoh-config", help="zenoh config file (else PROTEGE_ROUTER / ZENOH_CONFIG)")
    return ap


def _config(a: argparse.Namespace, base: VisionConfig) -> VisionConfig:
    vision = base.vision
    overrides = {"camera": a.camera, "source": a.source, "calibration": a.calibration,
                 "intrinsics": a.intrinsics, "save_calibration": a.save_calibration, "hfov_deg": a.hfov,
                 "lockstep": a.lockstep, "realtime": a.realtime}
    vision = replace(vision, **{k: val for k, val in overrides.items() if val is not None})
    config = replace(base, vision=vision, team=a.team or base.team, name=a.name or base.name,
                     hats=parse_hats(a.hats) if a.hats else base.hats)
    Keys(config.team)  # validate names before opening anything
    if not config.hats:
        raise ConfigError("hats", "no hats given: pass --hats robot:hat_id:hat_height,... or a config file")
    config.hat_table()
    return config


def _serve(config: VisionConfig, settings: ZenohSettings, duration: float | None) -> int:
    try:
        counters = run(config, settings, duration=duration, install_signals=True)
    except Exception as exc:  # a calibration file or source that cannot be opened, a file with nothing in it
        log.error("vision node failed: %s", exc)
        return 1
    log.debug("stopped: %s", counters)  # the node's own stop line names what was dropped or rejected
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from ..runtime.node import configure_logging

    ap = _parser("python -m protege.vision_server.node", __doc__.split("\n")[0])
    a = ap.parse_args(argv)
    try:
        config = _config(a, load_config(a.config) if a.config else VisionConfig())
    except (ConfigError, ValueError) as exc:
        print(f"vision: bad configuration: {exc}", file=sys.stderr)
        return 2
    configure_logging(config.node_name)
    settings = ZenohSettings.from_env()
    if a.zenoh_config:
        settings = ZenohSettings(config_file=a.zenoh_config)
    return _serve(config, settings, a.duration)


def vision_command(argv: Sequence[str] | None = None,
                   team_config: Callable[[str, str | None], VisionConfig] | None = None) -> int:
    """`protege vision`: a vision server on any camera, against a running team or with its own router.

    The hats, field and [vision] table come from a team file (``--team-file``, read by `team_config(path,
    camera)`: the operator's console hands in how `protege launch` would configure the team's own vision
    server), a vision config (``--config``) or ``--hats``; flags override them.
    """
    from ..runtime.node import configure_logging
    from ..runtime.zconfig import client_settings_for, router_settings

    ap = _parser("protege vision", "Run a vision server on a camera, a video file or a stream.")
    ap.add_argument("--team-file", help="take hats, field and [vision] from this team file")
    ap.add_argument("--router", help="router of a running team (default: how every protege tool finds it)")
    ap.add_argument("--own-router", nargs="?", const=0, type=int, metavar="PORT",
                    help="no team running: this server is its own zenoh router on tcp/127.0.0.1:PORT "
                         "(0 or omitted: a free port)")
    a = ap.parse_args(argv)
    try:
        if a.team_file and a.config:
            raise ConfigError("--config", "give --team-file or --config, not both")
        if a.team_file:
            if team_config is None:
                raise ConfigError("--team-file", "reading a team file is the console's: run `protege vision`")
            base = team_config(a.team_file, a.camera)
        else:
            base = load_config(a.config) if a.config else VisionConfig()
        if a.source is None and base.vision.source == "zenoh" and a.own_router is not None:
            raise ConfigError("--source", "with --own-router nobody publishes camera frames: give --source")
        config = _config(a, replace(base, vision=replace(base.vision, lockstep=False)))
    except (ConfigError, ValueError) as exc:
        print(f"protege vision: bad configuration: {exc}", file=sys.stderr)
        return 2
    configure_logging(config.node_name)
    if a.own_router is not None:
        settings = router_settings(a.own_router or None)
        print(f"protege vision: own router listening on {settings.listen[0]}", file=sys.stderr, flush=True)
    else:
        settings = client_settings_for(a.router, a.zenoh_config)
        print(f"protege vision: connecting to {settings.where()}", file=sys.stderr, flush=True)
    return _serve(config, settings, a.duration)


if __name__ == "__main__":
    raise SystemExit(main())

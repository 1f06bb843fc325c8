"""Self-observation in one process: the sim harness, its camera renderer and the vision pipeline, no zenoh.

The imitator's body is simulated here exactly as in a launched team (same
physics, renderer, detector and calibration from the rendered field markers),
so the model it trains is the one a sim-adapter team would train, in seconds.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Mapping

import numpy as np

from protege.agents.recognition.self_observation import SelfObservation, SelfObservationParams, SelfObserver


def observe_in_process(params: SelfObservationParams = SelfObservationParams(), *, body: str = "wheeled",
                       camera: Mapping[str, Any] | None = None, ir: Mapping[str, Any] | bool | None = None,
                       robot: str = "imitator", hat: int = 0, sim: Mapping[str, Any] | None = None,
                       progress: Callable[[str], None] | None = None) -> SelfObservation:
    """Self-observation in the in-process sim: rendered frames -> the vision pipeline -> SelfObserver.

    ``camera``: CameraSpec fields (default: the default oblique camera);
    ``ir``: IRLinkParams fields for a lossy IR link (True = its defaults;
    None/False = a perfect wire); ``sim``: extra [sim] table fields.
    """
    from protege.hardware.ir_link import IRLinkParams
    from protege.hardware.profiles import profile as body_profile
    from protege.runtime.config import build_params
    from protege.sim.config import SimConfig
    from protege.sim.harness import DirectLink, Harness, IRLossLink
    from protege.vision_server.pipeline import HatSpec, VisionConfig, VisionParams, VisionPipeline
    from protege.vision_server.sources import Frame

    prof = body_profile(body)
    cfg = SimConfig.from_dict({"robots": {robot: {"body": body, "hat": hat}},
                               "cameras": {"main": dict(camera or {})}, "sim": dict(sim or {})})
    if ir:
        link_params = build_params(IRLinkParams, {} if ir is True else dict(ir), "ir")
        link = IRLossLink({robot: prof}, link_params, seed=params.seed)
    else:
        link = DirectLink()
    rng = np.random.default_rng([params.seed, 0x5E1F])
    seeds = np.random.default_rng([params.seed, 0x57A7])
    harness = Harness(cfg, seed=int(seeds.integers(1 << 31)), link=link)
    pipeline = VisionPipeline(VisionConfig(team="self", hats=(HatSpec(robot, hat, prof.hat_height, prof.hat_size),),
                                           vision=VisionParams(calibration_frames=3, recalibrate=False)))
    observer = SelfObserver({n: p.duration for n, p in prof.primitives.items()}, params, robot_radius=prof.radius,
                            frame_period=cfg.clock.dt, field_spec=cfg.sim.field)
    ball_r = cfg.sim.field.ball_radius
    seq = [0]

    def look() -> None:
        harness.step()
        out = pipeline.process(Frame(seq[0], harness.t, harness.frame(), "main"))
        seq[0] += 1
        if out is None:
            return
        det, poses = out
        for pose in poses:
            if pose.robot == robot:
                observer.add_pose(pose.t_capture, pose.x, pose.y, pose.theta)
        for b in det.balls:
            observer.add_obstacle(det.t_capture, b.x, b.y, ball_r)

    while pipeline.detector is None and seq[0] < 50:  # calibrate the camera from the field markers first
        look()
    if pipeline.detector is None:
        raise RuntimeError("could not calibrate the in-process camera from the field markers")
    attempts = 0
    limit = int(math.ceil(params.executions * len(prof.primitives) * params.attempts_factor))
    t0 = time.monotonic()
    while not observer.done() and attempts < limit:
        harness.reset(int(seeds.integers(1 << 31)))
        observer.reset_stream()
        for _ in range(params.lead_frames + 1):
            look()
        start = observer.latest_pose()
        if start is None or start[0] < harness.t - 1e-6:
            observer.skip("unobserved")
            attempts += 1
            continue
        if not observer.start_ok(start[1], start[2]):
            observer.skip("near_wall")  # a new random start; this one costs nothing
            continue
        name = observer.next_primitive(rng)
        harness.execute(robot, name)
        observer.commanded(name, harness.t)
        end = harness.t + prof.primitive(name).duration + params.settle
        while harness.t < end + 0.5 * cfg.clock.dt:
            look()
        observer.collect(final=True)
        attempts += 1
        if progress is not None and params.progress_every and attempts % params.progress_every == 0:
            kept = sum(len(v) for v in observer.result.kept.values())
            progress(f"self-observation: {attempts} executions, {kept}/{params.executions * len(prof.primitives)} "
                     f"usable, {time.monotonic() - t0:.1f} s")
    return observer.result

"""Learning the self-model in one process: the imitator's brain in self-observe mode, driven by the runner.

The imitator's body is simulated here exactly as in a launched team (same
physics, renderer, detector, calibration from the rendered field markers,
episode schedule and referee, same brain), so the model it trains is the one
a sim-adapter team would train, in seconds. Each episode is about the
imitator and lasts just long enough for one execution: the brain acts on the
first frame that shows it after the start, and the timeout ends the episode.
`protege learn-self --in-process`, `protege launch` (for a simulated imitator
without a model) and the experiment all learn it here.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Callable, Mapping

from ...hardware.profiles import profile as body_profile
from ...sim.config import SimConfig
from ...sim.runner import EpisodeResult, RunnerParams, run_episodes
from ..recognition.recognizer import PrimitiveRecognizer, RecognizerParams
from ..recognition.self_observation import SelfObservation, SelfObservationParams
from ..recognition.training import format_report, train
from .brain import ImitatorBrain, ImitatorParams
from .self_observe import SelfObserveMode

#: [sim] fields that change what the camera shows of the imitator (they go into self-observation).
SIM_LOOK_FIELDS: tuple[str, ...] = ("render", "bodies", "world", "render_seed")


def self_observation_config(params: SelfObservationParams, *, body: str = "wheeled", robot: str = "imitator",
                            hat: int = 0, camera: Mapping[str, Any] | None = None,
                            ir: Mapping[str, Any] | bool | None = None,
                            sim: Mapping[str, Any] | None = None,
                            frame_delay: int = RunnerParams.frame_delay) -> SimConfig:
    """The SimConfig of in-process self-observation: the imitator alone, one short episode per attempt (each
    frame reaches the brain `frame_delay` frames after its capture, as the runner delivers it)."""
    prof = body_profile(body)
    base = SimConfig.from_dict({"robots": {robot: {"body": body, "hat": hat}}})
    dt = base.clock.dt
    longest = max(q.duration for q in prof.primitives.values())
    attempts = int(math.ceil(params.executions * len(prof.primitives) * params.attempts_factor))
    sim_table = dict(sim or {})
    if isinstance(ir, Mapping):
        sim_table["ir"] = {**dict(sim_table.get("ir", {})), **dict(ir)}
    return SimConfig.from_dict({
        "robots": {robot: {"body": body, "hat": hat, "adapter": "sim-ir" if ir else "sim-can"}},
        "cameras": {"main": dict(camera or {})},
        "sim": {"episode_robot": robot, **sim_table},
        # the lead frames and the command's own frame, the motion, the settle, the delay, one frame to spare
        "episodes": {"count": attempts,
                     "time_limit": (params.lead_frames + 2 + frame_delay) * dt + longest + params.settle,
                     "seed": params.seed * 7919 + 1},
    })


def observe_in_process(params: SelfObservationParams = SelfObservationParams(), *, body: str = "wheeled",
                       camera: Mapping[str, Any] | None = None, ir: Mapping[str, Any] | bool | None = None,
                       robot: str = "imitator", hat: int = 0, sim: Mapping[str, Any] | None = None,
                       progress: Callable[[str], None] | None = None) -> SelfObservation:
    """Self-observation in the in-process sim: rendered frames -> the vision pipeline -> the imitator's brain.

    ``camera``: CameraSpec fields (default: the default oblique camera);
    ``ir``: IRLinkParams fields for a lossy IR link (True = its defaults;
    None/False = a perfect wire); ``sim``: extra [sim] table fields.
    """
    runner = RunnerParams(seed=params.seed)
    cfg = self_observation_config(params, body=body, robot=robot, hat=hat, camera=camera, ir=ir, sim=sim,
                                  frame_delay=runner.frame_delay)
    prof = body_profile(body)
    quiet = dataclasses.replace(params, progress_every=0)  # the progress lines are this function's (per episode)
    brain = ImitatorBrain(robot, prof, ImitatorParams(mode="self-observe", self_observation=quiet),
                          frame_period=cfg.clock.dt, field_spec=cfg.sim.field)
    mode = brain.mode
    assert isinstance(mode, SelfObserveMode)
    wanted = params.executions * len(prof.primitives)
    t0 = time.monotonic()

    def after(result: EpisodeResult) -> bool:
        n = result.episode + 1
        if progress is not None and params.progress_every and n % params.progress_every == 0:
            kept = sum(len(v) for v in mode.result.kept.values())
            progress(f"self-observation: {n} episodes, {kept}/{wanted} usable, {time.monotonic() - t0:.1f} s")
        return not mode.observer.done()

    run_episodes(cfg, {robot: brain}, runner, on_episode=after)
    mode.finish()
    return mode.result


def learn_self(params: SelfObservationParams = SelfObservationParams(),
               recognizer: RecognizerParams = RecognizerParams(), *, body: str = "wheeled", robot: str = "imitator",
               hat: int = 0, camera: Mapping[str, Any] | None = None, sim: Mapping[str, Any] | None = None,
               progress: Callable[[str], None] | None = None) -> tuple[PrimitiveRecognizer, SelfObservation]:
    """Self-observation in-process (:func:`observe_in_process`), then the recogniser trained on it."""
    obs = observe_in_process(params, body=body, camera=camera, robot=robot, hat=hat, sim=sim, progress=progress)
    return train(obs, recognizer, params), obs


def save_self_model(recognizer: PrimitiveRecognizer, observation: SelfObservation, path: str | Path) -> str:
    """Write the model (its folder made) and return the held-out report a person reads."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recognizer.save(path)
    return format_report(recognizer, observation)

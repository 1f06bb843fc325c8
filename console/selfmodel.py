"""The self-model a launch needs before its team starts: the launcher's first step.

An imitator recognises demonstrators with a model of its own primitives' visual effects; it never learns that
model itself. Before starting a team the launcher (:func:`ensure_self_models`) learns, in its own process, the
model of every imitator that would start without one, when that imitator's body is simulated (the simulator
*is* its body); a real robot's model comes from `protege learn-self` on the robot.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Sequence

from ..agents.imitator.brain import ImitatorParams
from ..agents.imitator.learn_self import SIM_LOOK_FIELDS, learn_self, save_self_model
from ..runtime.config import build_params, params_to_dict
from ..sim.config import SIM_ADAPTERS
from .team import NodeSpec, Team


class SelfModelError(RuntimeError):
    """An imitator of the team has no self-model and cannot have one learned here (its body is real)."""


def missing_self_models(team: Team, specs: Sequence[NodeSpec]) -> list[tuple[NodeSpec, ImitatorParams]]:
    """The imitator nodes among `specs` that would start in observe or play mode without their model file."""
    out = []
    for spec in specs:
        if spec.kind != "imitator":
            continue
        params = build_params(ImitatorParams, spec.config.get("imitator") or {}, "imitator")
        if params.mode in ("observe", "play") and not Path(params.model_path).exists():
            out.append((spec, params))
    return out


def ensure_self_models(team: Team, specs: Sequence[NodeSpec], say: Callable[[str], None] = print) -> list[Path]:
    """Learn, in this process, the self-model of every imitator of `specs` that lacks one (its adapter simulated,
    or ``if_missing = "learn-in-process"``), on the team's camera, field and sim settings; the models written.

    A real imitator without a model (``if_missing = "auto"`` on a hardware adapter, or ``"fail"``) is a
    :class:`SelfModelError` naming the command that makes one: a simulated body must not stand in for it.
    """
    written = []
    for spec, params in missing_self_models(team, specs):
        adapter = str(spec.config.get("adapter", "sim-ir"))
        path = Path(params.model_path)
        learn = params.if_missing == "learn-in-process" or (params.if_missing == "auto" and adapter in SIM_ADAPTERS)
        if not learn:
            raise SelfModelError(f"imitator {spec.name} has no self-model at {path} and its adapter {adapter!r} is "
                                 f"real: train one first with `protege learn-self --out {path}` (or set "
                                 "imitator.if_missing = \"learn-in-process\" to use the simulated body's)")
        camera = next(iter(team.cameras.values()))
        entry = team.robots[spec.name]
        say(f"{spec.name}: no self-model at {path}: learning it in-process before the team starts "
            f"(body {entry.body}, camera {camera.name}; about a minute)")
        t0 = time.monotonic()
        try:
            rec, obs = learn_self(params.self_observation, params.recognizer, body=entry.body, robot=spec.name,
                                  hat=entry.hat,
                                  camera={k: v for k, v in params_to_dict(camera).items() if k != "name"},
                                  sim={"field": params_to_dict(team.field_spec),
                                       **{k: v for k, v in team.sections["sim"].items() if k in SIM_LOOK_FIELDS}})
        except ValueError as exc:
            raise SelfModelError(f"imitator {spec.name}: self-observation could not train a model: {exc}") from None
        save_self_model(rec, obs, path)
        say(f"{spec.name}: self-model saved to {path} ({obs.summary()}, {time.monotonic() - t0:.0f} s)")
        written.append(path)
    return written

"""The team file read for the experiment, the starts it plays, and the imitator's self-model.

Seeds: experiment seed ``s`` plays its demonstrations from placement seeds ``s * seed_stride + demo_offset + j``
and its evaluation from ``s * seed_stride + eval_offset + i``: the same seed gives the same starts, and
evaluation never replays a demonstration's start. In-process, every agent is placed exactly at the imitator's
start of that seed (a demonstrator's body is moved inside the field if it is wider); launched, the sim draws
each robot's start from the same seed (the ball's start is the same, the robot's is the same draw for its body).
"""

from __future__ import annotations

import copy
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from ..agents.imitator.brain import ImitatorParams
from ..agents.imitator.learn_self import SIM_LOOK_FIELDS, learn_self, save_self_model
from ..agents.recognition.recognizer import PrimitiveRecognizer
from ..console.team import Team
from ..runtime.config import build_params, params_to_dict
from ..runtime.geometry import FieldSpec
from ..sim.config import SimConfig
from ..sim.world import World
from .metrics import Start
from .params import ExperimentError, ExperimentParams

#: Version of the self-model cache key (bump when what the key covers, or the world self-observation sees, changes).
SELF_MODEL_KEY_VERSION = 2


@dataclass(frozen=True)
class Plan:
    """The team file read for the experiment: who imitates, who demonstrates, and the sim config they share."""

    team: Team
    imitator: str
    body: str
    demonstrators: tuple[str, ...]  # in the order they take turns
    skills: dict[str, str]  # demonstrator -> skill name
    bodies: dict[str, str]  # every robot -> body
    together: bool
    time_limit: float
    imitator_params: ImitatorParams
    sim: dict[str, Any]  # the sim node's config as the launcher would write it (a template: copy it)

    @property
    def field(self) -> FieldSpec:
        return self.team.field_spec

    def sim_config(self, *, rotation: Sequence[str] = (), robot: str = "", count: int, seed: int,
                   bench: Sequence[str] = ()) -> SimConfig:
        """The sim config of one phase: its rotation (or the robot every episode is about), count, seeds, and
        who sits out every episode (`bench`)."""
        cfg = copy.deepcopy(self.sim)
        cfg["sim"]["episode_robots"] = list(rotation)
        cfg["sim"]["bench"] = list(bench)
        cfg["sim"]["episode_robot"] = robot
        cfg["sim"]["publish_truth"] = True
        cfg["episodes"] = {"count": count, "time_limit": self.time_limit, "seed": seed}
        return SimConfig.from_dict(cfg)


def plan_team(team: Team, params: ExperimentParams) -> Plan:
    """Read the team for the experiment; ExperimentError when it has no imitator or no demonstrator."""
    imitators = [r for r, e in team.robots.items() if e.role == "imitator"]
    if len(imitators) != 1:
        raise ExperimentError(f"the experiment needs exactly one robot with role = \"imitator\", found "
                              f"{imitators or 'none'}")
    me = imitators[0]
    rotation = [r for r in team.sections["sim"].get("episode_robots", []) if r != me]
    others = [r for r in team.robots if r != me]
    demos = tuple(rotation or others)
    if not demos:
        raise ExperimentError("the experiment needs at least one demonstrator")
    together = params.together if params.together is not None else not rotation
    sim_spec = next(s for s in team.node_specs() if s.name == "sim")
    sim = json.loads(json.dumps(sim_spec.config))
    sim["sim"].pop("episode_robot", None)
    ip = build_params(ImitatorParams, team.sections["imitator"], "imitator")
    return Plan(team=team, imitator=me, body=team.robots[me].body, demonstrators=demos,
                skills={d: team.robots[d].skill for d in demos},
                bodies={r: e.body for r, e in team.robots.items()}, together=together,
                time_limit=params.time_limit or team.episodes.time_limit, imitator_params=ip, sim=sim)


def evaluation_starts(plan: Plan, params: ExperimentParams, seed: int) -> list[tuple[int, Start]]:
    """(placement seed, start) of every evaluation episode of experiment seed `seed`: where the imitator (and
    every agent on its body) starts, as the sim places it. Pure: the same seed gives the same starts."""
    cfg = plan.sim_config(robot=plan.imitator, count=params.eval_episodes, seed=params.eval_seed(seed))
    world = World(cfg.robot_specs(), cfg.sim.field, cfg.world_params)
    out = []
    for i in range(params.eval_episodes):
        s = params.eval_seed(seed) + i
        p = world.reset(s, cfg.scenario(plan.imitator))
        r = p.robots[plan.imitator]
        out.append((s, Start((r.x, r.y, r.theta), (float(p.ball[0]), float(p.ball[1])))))
    return out


def self_model_key(plan: Plan) -> tuple[dict[str, Any], str]:
    """What a self-model depends on (the imitator's body, hat and id, the camera, the field, how the sim draws
    and moves bodies, the self-observation and recogniser settings) and its digest: a saved model is reused
    only when all of it matches."""
    ip = plan.imitator_params
    team = plan.team
    camera = next(iter(team.cameras.values()))
    key = {"version": SELF_MODEL_KEY_VERSION, "body": plan.body, "hat": team.robots[plan.imitator].hat,
           "robot": plan.imitator, "camera": {k: v for k, v in params_to_dict(camera).items() if k != "name"},
           "field": params_to_dict(plan.field),
           "sim": {k: v for k, v in team.sections["sim"].items() if k in SIM_LOOK_FIELDS},
           "self_observation": params_to_dict(ip.self_observation), "recognizer": params_to_dict(ip.recognizer)}
    return key, hashlib.sha1(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:12]


def self_model(plan: Plan, params: ExperimentParams, say: Callable[[str], None]) -> tuple[PrimitiveRecognizer, Path,
                                                                                          str]:
    """The imitator's recogniser, its file and where it came from: a given file, a matching saved self-model,
    or in-process self-observation now (then saved for the next run)."""
    if params.self_model:
        path = Path(params.self_model)
        return PrimitiveRecognizer.load(path), path, f"given self-model {path}"
    ip = plan.imitator_params
    key, digest = self_model_key(plan)
    camera = next(iter(plan.team.cameras.values()))
    path = Path(params.cache_dir) / f"self-model-{plan.body}-{digest}.npz"
    what = f"body {plan.body}, camera {camera.name} at {list(camera.position)}"
    if path.exists():
        try:
            return PrimitiveRecognizer.load(path), path, f"saved self-model {path} (matches {what}; key {digest})"
        except Exception as exc:  # a broken cache file is made again, never trusted
            say(f"self-model {path} unusable ({exc}); observing again")
    say(f"self-observation in-process ({what}): no saved self-model matches")
    t0 = time.monotonic()
    rec, obs = learn_self(ip.self_observation, ip.recognizer, body=plan.body, camera=key["camera"],
                          robot=plan.imitator, hat=key["hat"], sim={"field": key["field"], **key["sim"]}, progress=say)
    save_self_model(rec, obs, path)
    path.with_suffix(".json").write_text(json.dumps(key, indent=2, default=str) + "\n")
    return rec, path, (f"self-observation in-process now ({obs.summary()}, {time.monotonic() - t0:.0f} s), "
                       f"saved as {path}")

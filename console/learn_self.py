"""``protege learn-self``, and the self-model a launch needs before its team starts.

The imitator learns the visual effect of its own primitives before it can recognise anyone's: in-process
(agents/imitator/learn_self.py: seconds, for a simulated body) or in a launched team (deploy/teams/
learn-self.toml: its imitator node in self-observe mode, as a real robot would).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

from ..agents.imitator.brain import ImitatorParams
from ..agents.imitator.learn_self import learn_self, save_self_model
from ..agents.recognition.recognizer import PrimitiveRecognizer
from ..agents.recognition.self_observation import SelfObservationParams
from ..runtime.config import ConfigError
from ..runtime.modelfile import ModelFileError

#: The team file `protege learn-self` launches (sim + vision + the imitator in self-observe mode).
LEARN_SELF_TEAM = Path(__file__).resolve().parents[1] / "deploy" / "teams" / "learn-self.toml"
#: Episodes the launched team schedules per wanted execution (room for dropped ones).
EPISODE_HEADROOM = 1.3


def _print(text: str) -> None:
    print(text, flush=True)


def learn_self_command(args: Any) -> int:
    """``protege learn-self``: train the imitator's primitive models and save them to ``args.out``.

    ``--in-process``: the in-process harness (seconds). Otherwise: launch
    deploy/teams/learn-self.toml, whose imitator runs self-observation over
    zenoh, trains, prints its report and writes the model.
    """
    out = Path(args.out or ImitatorParams.model_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    chosen = {k: int(v) for k, v in (("executions", args.executions), ("seed", args.seed)) if v is not None}
    try:
        params = SelfObservationParams(**chosen)
    except ValueError as exc:
        print(f"protege learn-self: {exc}", file=sys.stderr)
        return 2
    if args.in_process:
        t0 = time.monotonic()
        rec, obs = learn_self(params, robot=args.robot, progress=_print)
        _print(save_self_model(rec, obs, out))
        _print(f"model saved to {out} ({time.monotonic() - t0:.1f} s)")
        return 0
    return _learn_self_launched(args, params, out)


def _learn_self_launched(args: Any, params: SelfObservationParams, out: Path) -> int:
    import tomllib

    from ..hardware.profiles import profile as body_profile
    from .launcher import LaunchError, Launcher
    from .team import parse_team

    data = tomllib.loads(LEARN_SELF_TEAM.read_text())
    robots = data["robots"]
    if args.robot != "imitator":  # the imitator's id in the launched team
        robots[args.robot] = robots.pop("imitator")
        data["sim"]["episode_robot"] = args.robot
        nodes = data.get("nodes", {})
        if "imitator" in nodes:
            nodes[args.robot] = nodes.pop("imitator")
    body = robots[args.robot]["body"]
    n_prims = len(body_profile(body).primitives)
    data["episodes"]["count"] = int(math.ceil(params.executions * n_prims * EPISODE_HEADROOM))
    data["episodes"]["seed"] = params.seed + 1
    imitator = data.setdefault("imitator", {})
    imitator["model_path"] = str(out.resolve())
    so = imitator.setdefault("self_observation", {})
    so["executions"] = params.executions
    so["seed"] = params.seed
    zen = data.setdefault("zenoh", {})
    if args.router:
        zen["router"] = args.router
    else:
        zen["port"] = 0  # its own router on any free port: never collides with a running team
    if getattr(args, "zenoh_config", None):
        zen["config"] = args.zenoh_config
    try:
        team = parse_team(data, LEARN_SELF_TEAM)
    except ConfigError as exc:
        print(f"protege learn-self: {exc}", file=sys.stderr)
        return 2
    if out.exists():
        out.unlink()  # so a stale model can never pass for this run's
    launcher = Launcher(team)
    _print(f"protege learn-self: launching {LEARN_SELF_TEAM.name} ({data['episodes']['count']} episodes, "
           f"{params.executions} usable executions per primitive wanted)")
    try:
        result = launcher.run()
    except LaunchError as exc:
        print(f"protege learn-self: {exc}", file=sys.stderr)
        return 1
    if result.exit_code != 0:
        print(f"protege learn-self: the team failed ({result.reason}); logs in {result.run_dir}", file=sys.stderr)
        return result.exit_code
    try:
        PrimitiveRecognizer.load(out)
    except ModelFileError as exc:
        print(f"protege learn-self: the team ended but no usable model was written: {exc}", file=sys.stderr)
        return 1
    _print(f"model saved to {out}")
    return 0

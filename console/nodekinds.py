"""Node kinds: which module runs a node, and which function of it checks the config the launcher hands it.

A kind is registered as one lazy ``"package.module:loader"`` string (like python-can's interface
registry): ``package.module`` is what the launcher runs (``python -m package.module --config f.json``)
and ``loader`` (a function or ``Class.method``, dotted) is the node's own config reader, called with the
config mapping; it raises :class:`~protege.runtime.config.ConfigError` naming the bad field. Nothing is
imported until a kind is used, so runtime/ does not import the nodes' packages at import time.

Third-party kinds register under the ``protege.nodes`` entry-point group::

    [project.entry-points."protege.nodes"]
    goalie = "my_robots.goalie_node:GoalieConfig.from_dict"

and a team file runs one as ``[nodes.keeper] kind = "goalie"`` with its ``config`` table. A built-in
name wins over an entry point of the same name.

``protege check`` and ``protege launch`` (before starting anything) run every node's loader on exactly
the JSON the launcher would write (console/team.py ``check_node_specs``); an error is reported at the team-file path
that set the field (``robots.tank.skill_params.aim_depthh``), through each spec's ``origins``.
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping

from ..runtime.config import ConfigError
from ..runtime.registry import Registry, RegistryError

#: Entry-point group for third-party node kinds: name = kind, value = "package.module:loader".
ENTRY_POINT_GROUP = "protege.nodes"

#: The built-in kinds. Their modules are the stable paths the launcher runs.
NODE_KINDS: dict[str, str] = {
    "sim": "protege.sim.node:SimConfig.from_dict",
    "vision": "protege.vision_server.node:config_from_dict",
    "robot": "protege.agents.robot_node:RobotConfig.from_dict",
    "imitator": "protege.agents.imitator.node:ImitatorConfig.from_dict",
}


#: Node kinds by name: the built-ins, plus the entry-point group's (runtime/registry.py).
REGISTRY = Registry("node kind", ENTRY_POINT_GROUP, NODE_KINDS,
                    check=lambda obj: "" if callable(obj) else "its loader is not callable")


@dataclass(frozen=True)
class NodeKind:
    """One registered kind: its name and its ``"module:loader"`` target."""

    name: str
    target: str

    @property
    def module(self) -> str:
        """The module the launcher runs with ``python -m``."""
        return self.target.partition(":")[0]

    def loader(self) -> Callable[[Mapping[str, Any]], Any]:
        """Import the module and return its config loader (ConfigError if either is missing)."""
        try:
            return REGISTRY.load_target(self.target, self.name)
        except RegistryError as exc:
            raise ConfigError(f"node kind {self.name!r} ({self.target})", str(exc).split(": ", 1)[-1]) from None


def known_kinds() -> dict[str, NodeKind]:
    """Every kind by name: entry points, then the built-ins (a built-in name wins)."""
    return {name: NodeKind(name, target) for name, target in REGISTRY.targets().items()}


def node_kind(name: str, where: str = "kind") -> NodeKind:
    """The kind registered as `name`; an unknown name is a ConfigError at `where` listing the known ones."""
    kinds = known_kinds()
    if name not in kinds:
        raise ConfigError(where, f"{name!r} is not a node kind", ", ".join(kinds) +
                          f" (more register under the {ENTRY_POINT_GROUP!r} entry-point group)")
    return kinds[name]


def check_module(module: str, where: str) -> None:
    """A ConfigError at `where` unless `module` can be found (it is not imported: running it is the node's job)."""
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError) as exc:
        raise ConfigError(where, f"{module!r} cannot be found: {exc}", "an importable 'package.module'") from None
    if spec is None:
        raise ConfigError(where, f"{module!r} is not an importable module", "an importable 'package.module'")


def team_path(path: str, origins: Iterable[tuple[str, str]]) -> str:
    """Where in the team file the node-config field `path` came from.

    `origins` maps node-config prefixes to team-file prefixes, most specific first; ``""`` matches
    every path. ``("skill_params", "robots.tank.skill_params")`` turns ``skill_params.aim_depthh`` into
    ``robots.tank.skill_params.aim_depthh``.
    """
    for prefix, replacement in origins:
        if prefix == "":
            return f"{replacement}.{path}" if replacement else path
        if path == prefix or path.startswith((prefix + ".", prefix + "[")):
            return replacement + path[len(prefix):]
    return path


def check_node_config(kind: str, config: Mapping[str, Any], origins: Iterable[tuple[str, str]] = ()) -> Any:
    """Run kind's loader on `config` as the node will read it (after a JSON round trip); return its result.

    A ConfigError comes back at the team-file path (see :func:`team_path`).
    """
    loader = node_kind(kind).loader()
    as_written = json.loads(json.dumps(config))  # exactly what the node reads from its --config file
    try:
        return loader(as_written)
    except ConfigError as exc:
        raise exc.moved(team_path(exc.path, tuple(origins))) from None

"""What every robot process's config says about the robot itself, read by one set of rules.

A demonstrator (agents/robot_node.py) and the imitator (agents/imitator/node.py) are both a robot on a team:
a name, a body, a wire to its motors, the clock and the field. :func:`robot_fields` checks those fields of
the config the launcher writes, so both nodes accept and refuse the same values and name the same fix.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from ..hardware.adapter import known_backends
from ..hardware.profiles import PROFILES
from ..runtime.clock import ClockParams, clock_params
from ..runtime.config import ConfigError, build_params
from ..runtime.geometry import DEFAULT_FIELD, FieldSpec
from ..runtime.keys import check_chunk


@dataclass(frozen=True)
class RobotNodeConfig:
    """The robot's own part of a robot process's config (the launcher writes it as JSON)."""

    team: str
    robot: str
    body: str
    node: str = ""  # zenoh node name (liveliness, lockstep ack); "" = the robot id
    adapter: str = "sim-ir"
    adapter_options: dict[str, Any] = field(default_factory=dict)
    clock: ClockParams = ClockParams()
    # last: the name `field` shadows dataclasses.field in the class body
    field: FieldSpec = DEFAULT_FIELD  # the team's [field]: walls and goals

    @property
    def node_name(self) -> str:
        return self.node or self.robot

#: The fields :func:`robot_fields` reads (a node's loader reads the rest).
ROBOT_FIELDS = ("team", "robot", "node", "body", "adapter", "adapter_options", "clock", "field")


def table(data: Mapping[str, Any], name: str) -> dict[str, Any]:
    """A sub-table of a config (missing or null: empty); anything but a table is a ConfigError naming it."""
    value = data.get(name, {})
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(name, f"expected a table, got {type(value).__name__} {value!r}")
    return dict(value)


def robot_fields(data: Mapping[str, Any], default_adapter: str = "sim-ir") -> dict[str, Any]:
    """The robot's own fields of a node config, checked: team, robot, node, body, adapter, adapter_options,
    clock (a ClockParams) and field (a FieldSpec). ``team``, ``robot`` and ``body`` are required."""
    for required in ("team", "robot", "body"):
        if required not in data:
            raise ConfigError(required, "missing")
    for what in ("team", "robot"):
        value = data[what]
        if not isinstance(value, str):
            raise ConfigError(what, f"expected a string, got {type(value).__name__} {value!r}")
        try:
            check_chunk(what, value)
        except ValueError as exc:
            raise ConfigError(what, str(exc)) from None
    node = data.get("node", "")
    if not isinstance(node, str):
        raise ConfigError("node", f"{node!r} cannot be a node name: use lowercase letters, digits, '_' or '-'")
    if node:
        try:
            check_chunk("node", node)
        except ValueError:
            raise ConfigError("node", f"{node!r} cannot be a node name: use lowercase letters, digits, '_' or "
                                      "'-'") from None
    body = data["body"]
    if body not in PROFILES:
        raise ConfigError("body", f"unknown body {body!r}", ", ".join(sorted(PROFILES)))
    adapter = data.get("adapter", default_adapter)
    backends = known_backends()
    if not isinstance(adapter, str) or adapter not in backends:
        raise ConfigError("adapter", f"{adapter!r} is not a known adapter", ", ".join(sorted(backends)))
    return {"team": data["team"], "robot": data["robot"], "node": node, "body": body, "adapter": adapter,
            "adapter_options": table(data, "adapter_options"), "clock": clock_params(data.get("clock")),
            "field": build_params(FieldSpec, table(data, "field"), "field")}

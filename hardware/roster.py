"""The roster: each robot of a team as its hardware and the camera know it (body, hat, wire, start pose).

One place for the rules of a robots table, so the launcher (a whole team file) and a sim node started by
hand (its own config) reject the same mistakes. The role, skill and skill parameters are carried for the
nodes above, which check them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

from ..runtime.config import ConfigError, build_params, value_hint
from ..runtime.geometry import FIELD_MARKER_ID_BASE
from ..runtime.keys import check_chunk
from .adapter import AdapterUnavailableError, adapter_class, known_backends
from .profiles import PROFILES


@dataclass(frozen=True)
class RobotEntry:
    body: str  # a body kind from hardware/profiles.py
    hat: int  # ArUco id of the robot's hat (unique in the team, below the field-marker ids)
    role: Literal["demonstrator", "imitator"] = "demonstrator"
    adapter: str = "sim-ir"  # hardware backend name (see hardware.adapter.BACKENDS)
    skill: str = "expert"  # a named skill or "module:Class" (demonstrators)
    adapter_options: dict[str, Any] = field(default_factory=dict)
    skill_params: dict[str, Any] = field(default_factory=dict)
    start: tuple[float, float, float] | None = None  # fixed start pose (x, y, theta); None = seeded random


E = TypeVar("E", bound=RobotEntry)


#: Adapter options the robot node fills in itself; a team file does not set them.
_RUNTIME_OPTIONS = ("team", "router", "root", "clock", "session")


def _check_adapter_options(entry: RobotEntry, where: str) -> None:
    """Check a robot's adapter_options against its backend's params, so a typo is named at load time."""
    try:
        params_type = getattr(adapter_class(entry.adapter), "params_type", None)
    except AdapterUnavailableError:  # its library is missing here: the robot node says so when it starts
        return
    if params_type is None:
        return
    options = {k: v for k, v in entry.adapter_options.items() if k not in _RUNTIME_OPTIONS}
    build_params(params_type, options, f"{where}.adapter_options")


def parse_robots(table: Any, where: str = "robots", entry_type: type[E] = RobotEntry) -> dict[str, E]:
    """Check a robots table (team file, or a node's own config) and build its entries.

    One place for these rules, so the launcher and a node started by hand reject the same mistakes.
    """
    if not isinstance(table, dict) or not table:
        raise ConfigError(where, "at least one robot is needed: a [robots.<id>] table with body and hat")
    bodies, adapters = sorted(PROFILES), sorted(known_backends())
    robots: dict[str, E] = {}
    hats: dict[int, str] = {}
    for rid, entry_table in table.items():
        at = f"{where}.{rid}"
        try:
            check_chunk("robot", rid)
        except ValueError as exc:
            raise ConfigError(at, str(exc)) from None
        if not isinstance(entry_table, dict):
            raise ConfigError(at, "expected a table")
        for required in ("body", "hat"):
            if required not in entry_table:
                raise ConfigError(f"{at}.{required}", "missing")
        entry = build_params(entry_type, entry_table, at)
        if entry.body not in bodies:
            raise ConfigError(f"{at}.body", f"{entry.body!r} is not a known body", ", ".join(bodies),
                              value_hint(entry.body, bodies))  # parse_robots also reads the sim's own config
        if entry.adapter not in adapters:
            raise ConfigError(f"{at}.adapter", f"{entry.adapter!r} is not a known adapter", ", ".join(adapters),
                              value_hint(entry.adapter, adapters))
        # the skill and its skill_params are the robot node's to check (check_node_specs runs its loader)
        _check_adapter_options(entry, at)
        if not 0 <= entry.hat < FIELD_MARKER_ID_BASE:
            raise ConfigError(f"{at}.hat", f"{entry.hat} is outside the hat ids", f"0..{FIELD_MARKER_ID_BASE - 1}")
        if entry.hat in hats:
            raise ConfigError(f"{at}.hat", f"{entry.hat} is already the hat of {hats[entry.hat]}",
                              "a hat id no other robot uses")
        hats[entry.hat] = rid
        robots[rid] = entry
    return robots

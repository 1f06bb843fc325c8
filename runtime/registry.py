"""Names that stand for code: one lazy registry shape for adapters, node kinds and skills.

A registry maps a name a team file uses (``sim-can``, ``robot``, ``expert``) to a ``"package.module:attr"``
target, imported only when the name is used (like python-can's interface table), so a backend whose library
is missing does not break the others and a layer can name code above it without importing it. Three
sources, in order of precedence: the built-in table, the registry's entry-point group (third-party
packages), and, where the registry allows it, a ``"module:attr"`` written in place of a name (a user's own
class, no packaging needed).

Errors are one small tree: :class:`UnknownName` (not registered; it lists what is) and :class:`LoadError` (the
target cannot be imported, or fails the registry's check); each layer translates them into its own error type.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Callable, Mapping

log = logging.getLogger("protege.registry")


class RegistryError(LookupError):
    """A name that cannot be turned into code."""

    def __str__(self) -> str:  # LookupError would quote the message like a key
        return str(self.args[0])


class UnknownName(RegistryError):
    """The name is not registered (the message lists what is)."""


class LoadError(RegistryError):
    """The name is registered but its target cannot be imported, or is not what the registry holds."""


@dataclass(frozen=True)
class Registry:
    """Name -> ``"module:attr"``; see the module docstring.

    `what` names one entry in messages ("hardware adapter"); `check` returns why a loaded object is not
    acceptable ("" = it is); `allow_paths` lets a ``"module:attr"`` stand in for a registered name.
    """

    what: str
    group: str  # entry-point group of third-party entries
    builtins: Mapping[str, str] = field(default_factory=dict)
    check: Callable[[Any], str] | None = None
    allow_paths: bool = False

    def targets(self) -> dict[str, str]:
        """Every registered name -> its target: entry points, then the built-ins (a built-in name wins)."""
        return dict(sorted({**self._entry_points(), **self.builtins}.items()))

    def names(self) -> list[str]:
        return list(self.targets())

    def target(self, name: str) -> str:
        """The target registered as `name` (or `name` itself, a ``"module:attr"`` where paths are allowed)."""
        targets = self.targets()
        if name in targets:
            return targets[name]
        if self.allow_paths and ":" in name:
            return name
        known = ", ".join(targets) or "none"
        extra = ", or 'module:Class'" if self.allow_paths else ""
        raise UnknownName(f"unknown {self.what} {name!r}; known: {known}{extra} (more register under the "
                          f"{self.group!r} entry-point group)")

    def load(self, name: str) -> Any:
        """Import what `name` stands for (see :meth:`target`); UnknownName or LoadError."""
        return self.load_target(self.target(name), name)

    def load_target(self, target: str, name: str = "") -> Any:
        """Import a ``"module:attr"`` target (registered as `name`, if it is) and check it; LoadError."""
        module_name, _, attr = target.partition(":")
        where = f"{name!r} ({target})" if name and name != target else repr(target)
        try:
            obj: Any = importlib.import_module(module_name)
        except Exception as exc:
            raise LoadError(f"{self.what} {where}: its module cannot be imported: {exc}") from exc
        for part in attr.split("."):
            if not part or not hasattr(obj, part):
                raise LoadError(f"{self.what} {where}: {module_name} has no {attr!r}")
            obj = getattr(obj, part)
        why = self.check(obj) if self.check is not None else ""
        if why:
            raise LoadError(f"{self.what} {where}: {why}")
        return obj

    def _entry_points(self) -> dict[str, str]:
        found: dict[str, str] = {}
        try:
            for ep in entry_points(group=self.group):
                found[ep.name] = ep.value
        except Exception as exc:  # a broken third-party distribution must not break the built-ins
            log.warning("could not read the %s entry points: %s", self.group, exc)
        return found

"""Building typed parameter dataclasses from team-file tables, with errors that name the field.

Every component keeps its defaults in one frozen dataclass (``VQParams``,
``IRLinkParams``, ...). A team file overrides fields by name;
:func:`build_params` checks names and types and says which field is wrong,
what it got and what is allowed.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Iterable, Literal, Mapping, TypeVar, Union

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value that cannot be used. The message names the field and the fix."""

    def __init__(self, path: str, problem: str, allowed: str | None = None, hint: str | None = None) -> None:
        self.path = path
        self.problem = problem
        self.allowed = allowed
        self.hint = hint
        text = f"{path}: {problem}"
        if allowed:
            text += f" (allowed: {allowed})"
        if hint:
            text += f"; {hint}"
        super().__init__(text)

    def moved(self, path: str) -> "ConfigError":
        """The same error about the field at `path` (e.g. where the team file set what a node was given)."""
        return ConfigError(path, self.problem, self.allowed, self.hint)

    def with_value_hint(self, data: Mapping[str, Any]) -> "ConfigError":
        """This error with a did-you-mean for its value, looked up at its path in `data` (a team file), when it
        lists what is allowed and has no hint yet: one place for every loader's "not a known ..." errors."""
        if self.hint or not self.allowed:
            return self
        node: Any = data
        for part in self.path.split("."):
            if not isinstance(node, Mapping) or part not in node:
                return self
            node = node[part]
        hint = value_hint(node, self.allowed)
        return ConfigError(self.path, self.problem, self.allowed, hint) if hint else self


def allowed_values(allowed: str) -> list[str]:
    """The values an "allowed" text lists ("a, b, or 'module:Class'" -> a, b, module:Class), quotes stripped."""
    out = []
    for item in re.split(r",\s*(?:or\s+)?|\s+or\s+", allowed):
        item = item.strip().strip("'\"")
        if item and item != "or":
            out.append(item)
    return out


def value_hint(value: Any, allowed: str | Iterable[str]) -> str | None:
    """"did you mean 'expert'?" for a misspelt string value, when one allowed value is close enough."""
    if not isinstance(value, str) or not value:
        return None
    choices = allowed_values(allowed) if isinstance(allowed, str) else [str(a) for a in allowed]
    close = difflib.get_close_matches(value, [c for c in choices if c != value], n=1, cutoff=0.6)
    return f"did you mean {close[0]!r}?" if close else None


def typo_hint(name: str, value: Any, allowed: Iterable[str]) -> str | None:
    """"did you mean x = value?" for a misspelt field name, when one allowed name is close enough."""
    close = difflib.get_close_matches(name, list(allowed), n=1, cutoff=0.75)
    if not close:
        return None
    shown = json.dumps(value) if isinstance(value, (int, float, str, bool, list)) else "..."
    return f"did you mean {close[0]} = {shown}?"


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The top-level table of a node's config file: TOML when the name ends in ``.toml``, else JSON.

    One reader for every node, so a missing or broken file is the same clear
    ConfigError (naming the file) whichever node the launcher started.
    """
    path = Path(path)
    toml = path.suffix == ".toml"
    try:
        text = path.read_text()
        data = tomllib.loads(text) if toml else json.loads(text)
    except FileNotFoundError:
        raise ConfigError(str(path), "no such config file") from None
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read the config file: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), f"not UTF-8 text: {exc}") from None
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(str(path), f"not valid {'TOML' if toml else 'JSON'}: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(str(path), f"expected a JSON object at the top, got {type(data).__name__}")
    return data


def check_fields(data: Any, cls: type, *, ignored: Iterable[str] = (), required: Iterable[str] = (),
                 what: str = "") -> Mapping[str, Any]:
    """`data` as a node config mapping for dataclass `cls`: a typo'd or missing field fails here, by name,
    before any value is looked at. `ignored`: fields the launcher writes for other nodes."""
    if not isinstance(data, Mapping):
        raise ConfigError("config", f"expected a JSON object, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names - set(ignored))
    if unknown:
        of = f" of the {what} config" if what else ""
        raise ConfigError(unknown[0], f"unknown field{of}", ", ".join(sorted(names)),
                          typo_hint(unknown[0], data[unknown[0]], names))
    for name in required:
        if name not in data:
            raise ConfigError(name, "missing (required)")
    return data


def build_params(cls: type[T], table: Mapping[str, Any] | None, path: str) -> T:
    """An instance of dataclass `cls` with the fields in `table` overriding its defaults."""
    table = dict(table or {})
    if not isinstance(table, dict):
        raise ConfigError(path, f"expected a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(f"{path}.{unknown[0]}", "unknown field", ", ".join(sorted(fields)),
                          typo_hint(unknown[0], table[unknown[0]], fields))
    values = {}
    for name, value in table.items():
        values[name] = coerce(value, hints[name], f"{path}.{name}")
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(path, str(exc)) from None


def coerce(value: Any, hint: Any, path: str) -> Any:
    """Check (and gently convert: int -> float, list -> tuple) `value` against a type hint."""
    origin = typing.get_origin(hint)
    if hint is Any:
        return value
    if origin is Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise ConfigError(path, f"{value!r} is not allowed", ", ".join(repr(a) for a in allowed),
                              value_hint(value, [str(a) for a in allowed]))
        return value
    if origin in (Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        problems = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(value, arg, path)
            except ConfigError as exc:
                problems.append(exc.problem)
        raise ConfigError(path, "; ".join(problems))
    if origin in (tuple,):
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(path, f"expected a list, got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(path, f"expected {len(args)} items, got {len(value)}")
        return tuple(coerce(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin in (list,):
        (item,) = typing.get_args(hint) or (Any,)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(path, f"expected a list, got {type(value).__name__} {value!r}")
        return [coerce(v, item, f"{path}[{i}]") for i, v in enumerate(value)]
    if origin in (dict, Mapping) or hint in (dict,):
        if not isinstance(value, dict):
            raise ConfigError(path, f"expected a table, got {type(value).__name__}")
        return dict(value)
    if dataclasses.is_dataclass(hint):
        if dataclasses.is_dataclass(value):
            return value
        return build_params(hint, value, path)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(path, f"expected a number, got {type(value).__name__} {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, f"expected an integer, got {type(value).__name__} {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(path, f"expected a string, got {type(value).__name__} {value!r}")
        return value
    return value


def params_to_dict(params: Any) -> dict[str, Any]:
    """A dataclass as a plain dict (JSON/TOML friendly: tuples become lists)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(params)


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``--set a.b.c=value``: the value is read as TOML (number, bool, string, list), else a bare string."""
    import tomllib

    if "=" not in text:
        raise ConfigError(text, "an override must look like path.to.field=value")
    path, raw = text.split("=", 1)
    parts = [p for p in path.strip().split(".") if p]
    if not parts:
        raise ConfigError(text, "empty field path")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return parts, value


def apply_override(data: dict[str, Any], parts: list[str], value: Any) -> None:
    node = data
    for i, part in enumerate(parts[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(".".join(parts[: i + 1]), f"is a {type(child).__name__}, not a table; cannot set a field in it")
        node = child
    node[parts[-1]] = value

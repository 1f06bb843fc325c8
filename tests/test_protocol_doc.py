"""docs/protocol.md documents every key and every field of every message kind."""

import dataclasses
import inspect
import re
from pathlib import Path

import pytest

import protege.agents.robot_node  # noqa: F401  registers robot_status
import protege.hardware.backends.sim_ir  # noqa: F401  registers ir_packet
import protege.hardware.backends.zenoh_can  # noqa: F401  registers can_frame
from protege.runtime.keys import Keys
from protege.runtime.messages import BY_KIND

DOC = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()


def _records(cls):
    """The message class and every record type nested in its fields."""
    out, todo = [], [cls]
    while todo:
        c = todo.pop()
        out.append(c)
        for f in dataclasses.fields(c):
            for t in re.findall(r"[A-Z][A-Za-z]+", str(f.type)):
                nested = getattr(inspect.getmodule(c), t, None)
                if dataclasses.is_dataclass(nested) and nested not in out:
                    todo.append(nested)
    return out


def _sections_about(kind: str) -> str:
    """The text near every place the doc names the kind (its tables follow the name)."""
    spans = [DOC[m.start(): m.start() + 4000] for m in re.finditer(rf"`{re.escape(kind)}`", DOC)]
    return "\n".join(spans)


@pytest.mark.parametrize("kind", sorted(BY_KIND))
def test_every_message_kind_and_field_is_documented(kind):
    near = _sections_about(kind)
    assert near, f"docs/protocol.md does not document message kind {kind}"
    missing = [f.name for rec in _records(BY_KIND[kind]) for f in dataclasses.fields(rec)
               if not re.search(rf"`{re.escape(f.name)}`|\| *{re.escape(f.name)} *\||\b{re.escape(f.name)}\b(?=[^|]*\|)",
                                near)]
    assert not missing, f"{kind}: fields not documented next to it in docs/protocol.md: {missing}"


def _key_methods():
    keys = Keys("zzteam")
    for name, fn in inspect.getmembers(keys, inspect.ismethod):
        if name.startswith("_") or name in ("node_of",):
            continue
        n_args = len(inspect.signature(fn).parameters)
        if n_args > 1:
            continue
        key = fn(*(["zzname"] * n_args))
        yield name, key[len(keys.prefix) + 1:]


@pytest.mark.parametrize("method, suffix", sorted(_key_methods()))
def test_every_key_is_documented(method, suffix):
    if suffix == "**":
        return
    pattern = re.escape(suffix).replace("zzname", r"<[a-z]+>").replace(r"\*", r"(\*|<[a-z]+>)")
    assert re.search(pattern, DOC), f"Keys.{method}() -> {suffix!r} is not in docs/protocol.md"

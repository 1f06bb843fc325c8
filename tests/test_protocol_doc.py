"""docs/protocol.md documents every key, every registered message kind, and each field in its own message's table.

The kinds come from the message registry after importing every module of the package, so a message
registered anywhere (a node, a backend, the learning) cannot go unchecked. A field counts as documented
only as the first cell of a table row under a heading that names its kind (e.g. ``### `clock` `` or
``### DetectionFrame (`detection_frame`, v1)``); a nested record's fields may instead be listed, in
backticks, in the row of the field that holds them.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
import pkgutil
import re
import typing
from dataclasses import dataclass
from pathlib import Path

import pytest

import protege
from protege.runtime.keys import Keys
from protege.runtime.messages import BY_KIND, Message

pytestmark = pytest.mark.source_tree  # docs/ is not in the wheel

DOC_PATH = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
CODE_FOLDERS = ("runtime", "agents", "vision_server", "hardware", "sim")


def _import_every_module() -> None:
    for info in pkgutil.walk_packages(protege.__path__, "protege."):
        if info.name.split(".")[1] in CODE_FOLDERS:
            importlib.import_module(info.name)


_import_every_module()  # registers every message kind, wherever it is defined


@functools.cache
def _doc() -> str:
    return DOC_PATH.read_text()


@dataclass
class Row:
    names: tuple[str, ...]  # the first cell's names (`a`, `b` or bare a, b)
    text: str  # the whole row


@functools.cache
def _sections() -> list[tuple[str, list[Row]]]:
    """(heading, table rows) for every heading of the doc; a section ends at the next heading."""
    out: list[tuple[str, list[Row]]] = []
    for line in _doc().splitlines():
        if line.startswith("#"):
            out.append((line, []))
        elif line.startswith("|") and out:
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not cells or set(cells[0]) <= set("-: "):
                continue  # the separator row
            names = re.findall(r"`([^`]+)`", cells[0]) or re.findall(r"[A-Za-z_][A-Za-z0-9_]*", cells[0])
            out[-1][1].append(Row(tuple(names), line))
    return out


def _rows_of(kind: str) -> list[Row]:
    return [row for heading, rows in _sections() if f"`{kind}`" in heading for row in rows]


def _nested_records(hint: typing.Any) -> list[type]:
    """Record dataclasses inside a field's type (list[RobotDetection] -> [RobotDetection])."""
    found, todo = [], [hint]
    while todo:
        h = todo.pop()
        if dataclasses.is_dataclass(h) and not issubclass(h, Message):
            found.append(h)
        todo.extend(typing.get_args(h))
    return found


def _undocumented(cls: type, rows: list[Row]) -> list[str]:
    by_name = {name: row for row in rows for name in row.names}
    missing = []
    for f in dataclasses.fields(cls):
        row = by_name.get(f.name)
        if row is None:
            missing.append(f.name)
            continue
        for record in _nested_records(typing.get_type_hints(cls)[f.name]):
            inline = set(re.findall(r"`([^`]+)`", row.text))
            missing += [f"{f.name}.{g.name}" for g in dataclasses.fields(record)
                        if g.name not in inline and g.name not in by_name]
    return missing


def test_the_registry_holds_the_kinds_registered_outside_runtime():
    assert {"robot_status", "ir_packet", "can_frame"} <= set(BY_KIND)


@pytest.mark.parametrize("kind", sorted(BY_KIND))
def test_every_message_kind_and_field_is_documented_in_its_table(kind):
    rows = _rows_of(kind)
    assert rows, f"docs/protocol.md has no table under a heading naming `{kind}`"
    missing = _undocumented(BY_KIND[kind], rows)
    assert not missing, f"{kind}: fields not in its table in docs/protocol.md: {missing}"


@dataclass
class _Inner:
    a: int
    b: int


@dataclass
class _Probe(Message):
    KIND: typing.ClassVar[str] = "probe"  # never registered
    seq: int
    inner: list[_Inner]


def test_the_check_can_fail():
    rows = [Row(("seq",), "| `seq` | int | |"), Row(("inner",), "| `inner` | list | `a` only |")]
    assert _undocumented(_Probe, rows) == ["inner.b"]
    assert _undocumented(_Probe, rows[1:]) == ["seq", "inner.b"]
    # a field named only in another row's prose (not a table's first cell) is not documented
    assert _undocumented(_Probe, [Row(("inner",), "| `inner` | list | `a`, `b`; see also `seq` |")]) == ["seq"]
    assert "probe" not in BY_KIND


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
    assert re.search(pattern, _doc()), f"Keys.{method}() -> {suffix!r} is not in docs/protocol.md"


#: Where a `docs/<page>.md` named in prose or a docstring must exist: every folder of the package.
REFERENCING_FOLDERS = ("runtime", "hardware", "vision_server", "sim", "agents", "console", "experiment", "bench",
                       "deploy", "tests")


def _doc_pages() -> list[Path]:
    root = DOC_PATH.parents[1]
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def test_every_doc_that_is_referenced_exists():
    root = DOC_PATH.parents[1]
    texts = list(_doc_pages())
    for folder in REFERENCING_FOLDERS:
        texts += sorted(p for p in (root / folder).rglob("*") if p.suffix in (".py", ".json5", ".toml", ".service"))
    missing = {}
    for path in texts:
        for ref in re.findall(r"\bdocs/[A-Za-z0-9_.-]+\.md\b", path.read_text()):
            if not (root / ref).is_file():
                missing.setdefault(ref, []).append(str(path.relative_to(root)))
    assert not missing, f"referenced but not in docs/: {missing}"


def test_every_markdown_link_of_the_readme_and_docs_resolves():
    """`[text](target)` and `![alt](picture)` in README.md and docs/*.md: each local target exists, relative to the
    page (links to the web and to an anchor of the same page are not checked)."""
    root = DOC_PATH.parents[1]
    broken = []
    for page in _doc_pages():
        text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)  # code blocks hold no links
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target) or target.startswith(("#", "mailto:")):
                continue
            if not (page.parent / target.split("#", 1)[0]).exists():
                broken.append(f"{page.relative_to(root)}: {target}")
    assert not broken, "links to nothing: " + ", ".join(broken)


def test_the_docs_index_lists_every_page():
    """docs/index.md links every page of docs/ (and the README links the index), so no page is an orphan."""
    root = DOC_PATH.parents[1]
    index = (root / "docs" / "index.md").read_text()
    linked = set(re.findall(r"\]\(([A-Za-z0-9_.-]+\.md)\)", index))
    pages = {p.name for p in (root / "docs").glob("*.md")} - {"index.md"}
    assert pages - linked == set(), f"pages docs/index.md does not list: {sorted(pages - linked)}"
    assert "](docs/index.md)" in (root / "README.md").read_text()


@pytest.mark.integration
def test_the_imitator_subscribes_to_what_the_keys_section_says(router_endpoint):
    """The Keys section's sentence on what the imitator subscribes to names every key it declares a subscriber on, in
    each vision mode and clock (spied on its session), and nothing it never subscribes to."""
    import numpy as np

    from protege.agents.imitator.node import ImitatorNode
    from protege.agents.recognition import synthetic as syn
    from protege.agents.recognition.recognizer import PrimitiveRecognizer
    from protege.hardware.profiles import profile
    from protege.runtime.zconfig import client_settings, open_session
    from support.spy_session import SpySession
    from test_imitator import SOCCER, imitator_config

    sentence = re.search(r"The imitator subscribes to (.*?) only;", DOC_PATH.read_text(), re.S).group(1)
    documented = set(re.findall(r"`([a-z*<>/]+)`", sentence)) - {"poses"}
    recognizer = PrimitiveRecognizer.fit_poses(syn.self_observation(profile("wheeled"), 30, np.random.default_rng(4)))
    spied: set[str] = set()
    for overrides, imitator in (((), {}), (("clock.mode=real",), {"vision": "poses"}), ((), {"camera": "main"})):
        cfg = imitator_config(SOCCER, overrides, **imitator)
        inner = open_session(client_settings(router_endpoint))
        spy = SpySession(inner)
        try:
            with ImitatorNode(cfg, session=spy, recognizer=recognizer) as node:
                node.spin(0.2)
        finally:
            inner.close()
        prefix = f"protege/{cfg.team}/"
        spied |= {k.removeprefix(prefix).replace(f"/{cfg.robot}/", "/<me>/").replace("/main/", "/<cam>/")
                  for k in spy.subscribed}
    assert spied == documented, f"subscribed {sorted(spied)}, documented {sorted(documented)}"

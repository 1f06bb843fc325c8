"""The house's floors: every import of the package goes down, never up or sideways, and no files import each other
in a circle.

Every import counts: module level, inside functions, ``TYPE_CHECKING`` blocks, ``importlib.import_module`` and
``__import__`` calls, and ``"protege.x.y"`` / ``"protege.x.y:attr"`` strings (a registry table is an import that
happens later). The floors are the README's ("The house"): a folder may import its own floor and the floors below.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from conftest import PACKAGE

pytestmark = pytest.mark.installed

#: Folder -> floor (the sim sits on vision: its in-process runner looks through the vision pipeline).
FLOORS: dict[str, int] = {"runtime": 0, "hardware": 1, "vision_server": 2, "sim": 3, "agents": 4, "console": 5,
                          "experiment": 6}
#: Not part of the house's floors: data (deploy) and the package's own face (__init__ at the root).
NOT_FLOORS = ("deploy",)

_MODULE_STRING = re.compile(r"^protege(\.[A-Za-z_][\w]*)+(:[\w.]+)?$")


def _modules() -> list[Path]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if rel.parts[0] in ("tests", "bench", "build", "dist") or rel.parts[0].startswith("."):
            continue
        if rel.parts[0] in NOT_FLOORS:
            continue
        out.append(path)
    return out


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["protege", *parts])


def imports_of(path: Path, *, strings: bool = True) -> set[str]:
    """Every protege module `path` imports, however it does (see the module docstring)."""
    name = _module_name(path)
    return imports_in(path.read_text(), name if path.name == "__init__.py" else name.rpartition(".")[0],
                      strings=strings)


def imports_in(text: str, package: str, *, strings: bool = True) -> set[str]:
    """Every protege module a module of `package` with this source imports (`strings`: registry and
    import_module strings too)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target == "protege" or target.startswith("protege."):
                out.add(target)
                out.update(f"{target}.{a.name}" for a in node.names)  # `from .x import y` may import module x.y
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("protege."))
        elif strings and isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and _MODULE_STRING.match(node.value):
            out.add(node.value.partition(":")[0])
    return out


def _floor_of(module: str) -> tuple[str, int] | None:
    parts = module.split(".")
    if len(parts) < 2 or parts[1] not in FLOORS:
        return None
    return parts[1], FLOORS[parts[1]]


def _existing(module: str) -> str | None:
    """The module file a dotted name refers to (names imported from a module are not modules)."""
    rel = Path(*module.split(".")[1:])
    for candidate in (PACKAGE / rel.with_suffix(".py"), PACKAGE / rel / "__init__.py"):
        if candidate.exists():
            return module
    return None


def test_every_folder_of_the_package_has_a_floor():
    folders = {p.relative_to(PACKAGE).parts[0] for p in _modules() if len(p.relative_to(PACKAGE).parts) > 1}
    assert folders <= set(FLOORS), f"folders without a floor: {sorted(folders - set(FLOORS))}"


def test_no_import_goes_up_or_sideways():
    wrong = []
    for path in _modules():
        here = _floor_of(_module_name(path))
        if here is None:
            continue
        for target in sorted(imports_of(path)):
            there = _floor_of(target)
            if there is None or there[0] == here[0]:
                continue
            if there[1] >= here[1]:
                wrong.append(f"{path.relative_to(PACKAGE)} ({here[0]}, floor {here[1]}) -> {target} "
                             f"({there[0]}, floor {there[1]})")
    assert not wrong, "imports that do not go down:\n" + "\n".join(wrong)


def test_no_files_import_each_other_in_a_circle():
    graph: dict[str, set[str]] = {}
    for path in _modules():
        name = _module_name(path)
        # registry strings name plug-ins that import the registry: lazy by design, not a circle of loading
        graph[name] = {m for m in (_existing(t) for t in imports_of(path, strings=False))
                       if m is not None and m != name}
    # a package's __init__ re-exporting its modules is its face, not a circle with them
    for name in graph:
        graph[name] = {t for t in graph[name] if not (name.startswith(t + ".") and t in graph)}
    index, low, stack, on, circles = {}, {}, [], set(), []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not circles, f"files that import each other in a circle: {circles}"


def test_the_walk_sees_function_local_type_checking_and_string_imports():
    """The walk itself, on a module of runtime/ that would climb four ways."""
    text = ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..console.team import Team\n"
            "def f():\n    from ..agents import robot_node\n"
            "import importlib\nimportlib.import_module('protege.console.cli')\n"
            "TABLE = {'x': 'protege.sim.node:SimConfig.from_dict'}\n"
            "from .keys import Keys\n")
    found = imports_in(text, "protege.runtime")
    assert {"protege.console.team", "protege.agents.robot_node", "protege.console.cli", "protege.sim.node",
            "protege.runtime.keys"} <= found
    assert all(_floor_of(m)[1] > 0 for m in found - {"protege.runtime.keys", "protege.runtime.keys.Keys",
                                                     "protege.agents", "protege.console.team.Team"})

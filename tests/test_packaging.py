"""What ships: every module imports from the installed package, the data files are in it, the entry points
are registered, and (against the source tree) pyproject.toml lists every package directory."""

from __future__ import annotations

import importlib
import importlib.metadata
import pkgutil
import tomllib
from pathlib import Path

import pytest

import protege

from conftest import PACKAGE, ROOT, TEAMS, ZENOH_CONFIGS

pytestmark = pytest.mark.installed  # also run against the wheel (make test-wheel)

#: The design card's code folders (the repository root is the `protege` package).
CODE_FOLDERS = ("runtime", "agents", "vision_server", "hardware", "sim")


def test_every_module_of_the_package_imports():
    names = [m.name for m in pkgutil.walk_packages(protege.__path__, "protege.")
             if m.name.split(".")[1] in CODE_FOLDERS]
    assert len(names) > 40, names  # the walk found the tree, not an empty shell
    failed = {}
    for name in names:
        try:
            importlib.import_module(name)
        except Exception as exc:  # name every module that does not import, not only the first
            failed[name] = f"{type(exc).__name__}: {exc}"
    assert not failed, failed


def test_shipped_data_is_in_the_package():
    assert {"soccer.toml", "learn-self.toml"} <= {p.name for p in TEAMS.glob("*.toml")}
    assert sorted(p.name for p in ZENOH_CONFIGS.glob("*.json5")), "no zenoh configs shipped"
    assert (PACKAGE / "py.typed").is_file()


def test_entry_points_are_registered():
    dist = importlib.metadata.distribution("protege")
    points = {(ep.group, ep.name): ep.value for ep in dist.entry_points}
    assert points[("console_scripts", "protege")] == "protege.console.cli:main"
    target = points[("can.interface", "protege")]
    module, _, attr = target.partition(":")
    assert getattr(importlib.import_module(module), attr).__name__ == "ZenohCanBus"


@pytest.mark.source_tree
def test_pyproject_lists_every_package_directory():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    on_disk = {"protege"}
    for folder in CODE_FOLDERS:
        for init in (ROOT / folder).rglob("__init__.py"):
            on_disk.add(".".join(("protege",) + init.parent.relative_to(ROOT).parts))
    assert on_disk - listed == set(), f"packages missing from pyproject.toml: {sorted(on_disk - listed)}"
    data_dirs = {"protege." + ".".join(p.relative_to(ROOT).parts) for p in (ROOT / "deploy").iterdir()
                 if p.is_dir() and p.name in ("teams", "zenoh")}
    assert data_dirs <= listed
    assert Path(ROOT / "__init__.py").is_file()

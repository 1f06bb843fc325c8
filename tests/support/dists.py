"""A fake installed distribution on a temporary sys.path entry: how a test registers third-party entry points."""

from __future__ import annotations

import textwrap
from pathlib import Path


def fake_distribution(folder: Path, entry_points: str, module: str = "", module_name: str = "",
                      name: str = "fakeplugin") -> None:
    """Write ``<name>-1.0.dist-info`` (METADATA, entry_points.txt) and, if given, ``<module_name>.py`` into
    `folder`; prepend `folder` to sys.path (monkeypatch.syspath_prepend) for importlib.metadata to see it."""
    dist = folder / f"{name}-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(textwrap.dedent(entry_points))
    if module:
        (folder / f"{module_name}.py").write_text(textwrap.dedent(module))

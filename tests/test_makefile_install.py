"""The Makefile's installs are quiet unless they fail: run its install rule with a stand-in python whose
`-m venv` and `-m pip` are instant and noisy, so the test checks the Makefile's logic, not pip."""
from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MAKEFILE = REPO / "Makefile"

pytestmark = [pytest.mark.source_tree,
              pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")]

# `-m venv DIR` copies this script to DIR/bin/python; `-m pip ...` prints 40 lines (and fails when asked to)
FAKE_PYTHON = f"""#!{sys.executable}
import os, shutil, sys
from pathlib import Path
args = sys.argv[1:]
if args[:2] == ["-m", "venv"]:
    (Path(args[2]) / "bin").mkdir(parents=True, exist_ok=True)
    shutil.copy(__file__, Path(args[2]) / "bin" / "python")
    sys.exit(0)
if args[:2] == ["-m", "pip"]:
    for i in range(40):
        print(f"WARNING: pip noise line {{i}} for {{' '.join(args[2:])}}")
    sys.exit(1 if os.environ.get("FAKE_PIP_FAIL") and "[test]" in " ".join(args) else 0)
sys.exit(f"unexpected call: {{args}}")
"""


def _make(tmp_path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    fake = tmp_path / "fake-python"
    fake.write_text(FAKE_PYTHON)
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    (tmp_path / "pyproject.toml").write_text("")  # the stamp's prerequisite
    return subprocess.run(["make", "-s", "-f", str(MAKEFILE), "-C", str(tmp_path), f"PYTHON={fake}", "VENV=venv",
                           "venv/.installed"], capture_output=True, text=True, timeout=60,
                          env={**os.environ, **env})


def test_a_successful_install_prints_one_line_per_step(tmp_path: Path) -> None:
    done = _make(tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    out = done.stdout + done.stderr
    assert "noise" not in out
    lines = [line for line in out.splitlines() if line.strip()]
    assert lines == ["installing --upgrade pip (pip log: venv/install.log)",
                     'installing -e ".[test]" (pip log: venv/install.log)'], lines
    assert (tmp_path / "venv" / ".installed").exists()
    assert "noise line 39" in (tmp_path / "venv" / "install.log").read_text()  # kept for whoever wants it


def test_a_failed_install_shows_pip_output_and_leaves_no_stamp(tmp_path: Path) -> None:
    done = _make(tmp_path, FAKE_PIP_FAIL="1")
    assert done.returncode != 0
    assert "noise line 39 for install -e .[test]" in done.stdout
    assert "install failed: pip install -e \".[test]\"; log in venv/install.log" in done.stderr
    assert not (tmp_path / "venv" / ".installed").exists()  # the next `make` tries again

"""Network namespaces a test makes itself: can this machine make them, and a shell helper."""

from __future__ import annotations

import os
import shutil
import subprocess


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run a command; its output captured as text."""
    return subprocess.run(args, capture_output=True, text=True, check=check)


def netns_usable() -> str | None:
    """Why this machine cannot make network namespaces for a test (None: it can)."""
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    probe = f"protege-probe-{os.getpid()}"
    r = sh("ip", "netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"`ip netns add` is not permitted here: {r.stderr.strip()}"
    sh("ip", "netns", "del", probe, check=False)
    return None

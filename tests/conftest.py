"""Shared fixtures: a zenoh router (own process, or in-process) on loopback, and helpers to run nodes."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protege.runtime.launcher import wait_for_port
from protege.runtime.zconfig import LOOPBACK, client_settings, free_port, open_session, router_settings, tcp_endpoint

ROOT = Path(__file__).resolve().parents[1]


def start_router(port: int | None = None) -> tuple[subprocess.Popen, str]:
    port = port or free_port()
    endpoint = tcp_endpoint(port)
    proc = subprocess.Popen([sys.executable, "-m", "protege.runtime.router", "--listen", endpoint],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if not wait_for_port(LOOPBACK, port, 10.0):
        proc.kill()
        raise RuntimeError("router did not start")
    return proc, endpoint


@pytest.fixture(scope="session")
def router_endpoint():
    """A zenoh router in its own process, for the whole test session."""
    proc, endpoint = start_router()
    yield endpoint
    proc.terminate()
    proc.wait(timeout=5)


@pytest.fixture(scope="module")
def router():
    """A zenoh router inside the test process (one per test module): its endpoint."""
    settings = router_settings()
    session = open_session(settings)
    yield settings.listen[0]
    session.close()


@pytest.fixture
def zenoh_client(router_endpoint):
    return client_settings(router_endpoint)


def node_env(endpoint: str, **extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PROTEGE_ROUTER"] = endpoint
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests"), env.get("PYTHONPATH", "")])
    env.update(extra)
    return env


def wait_until(predicate, timeout: float = 10.0, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


def run_to_end(launcher, timeout: float):
    """Supervise a started launcher until its run ends (a LaunchResult), or None after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        result = launcher.poll()
        if result is not None:
            return result
        time.sleep(0.1)
    return None

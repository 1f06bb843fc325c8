"""Shared fixtures: a zenoh router (own process, or in-process) on loopback, and helpers to run nodes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import protege
from protege.runtime.zconfig import wait_for_port
from protege.runtime.zconfig import LOOPBACK, client_settings, free_port, open_session, router_settings, tcp_endpoint

#: The directory above tests/: the source tree, or the scratch directory `make test-wheel` copies tests/ to.
ROOT = Path(__file__).resolve().parents[1]
#: The protege package under test (the source tree when installed with -e, site-packages for the wheel):
#: shipped data (team files, zenoh configs) is read from here, so the wheel run checks what the wheel ships.
PACKAGE = Path(protege.__file__).resolve().parent
TEAMS = PACKAGE / "deploy" / "teams"
ZENOH_CONFIGS = PACKAGE / "deploy" / "zenoh"

# Many tests stop a tool as a user does, with Ctrl-C (SIGINT). A test run started in the background of a
# non-interactive shell (`nohup make test &`, some CI runners) inherits SIGINT ignored, and an exec'd child keeps
# an ignored signal: the tools would never see Ctrl-C. With a handler here, children start with the default.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def start_router(port: int | None = None) -> tuple[subprocess.Popen, str]:
    port = port or free_port()
    endpoint = tcp_endpoint(port)
    proc = subprocess.Popen([sys.executable, "-m", "protege.runtime.router", "--listen", endpoint],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if not wait_for_port(LOOPBACK, port, 60.0):  # a router starts in about a second; a saturated machine, later
        proc.kill()
        raise RuntimeError(f"router did not start on {endpoint} within 60 s (exit code {proc.poll()})")
    return proc, endpoint


def stop_process(proc: subprocess.Popen, timeout: float = 15.0) -> None:
    """SIGTERM, then SIGKILL if it has not gone within `timeout` s (a loaded machine can be slow to stop a router)."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout)


@pytest.fixture(scope="session")
def router_endpoint():
    """A zenoh router in its own process, for the whole test session."""
    proc, endpoint = start_router()
    yield endpoint
    stop_process(proc)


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


@pytest.fixture
def unreachable_router(monkeypatch, tmp_path):
    """Make every client find a router that is not there, whatever else runs on this machine.

    A loopback port held bound (never listening) refuses connections and cannot be taken by another
    process; a zenoh config file (ZENOH_CONFIG) points clients at it with a short connect timeout, so
    "no router" fails fast instead of finding a team on the default port or in runs/latest/endpoint.
    """
    import socket

    hold = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    hold.bind((LOOPBACK, 0))
    endpoint = tcp_endpoint(hold.getsockname()[1])
    config = tmp_path / "unreachable.json5"
    config.write_text('{ mode: "client", scouting: { multicast: { enabled: false } }, '
                      f'connect: {{ endpoints: ["{endpoint}"], timeout_ms: 500, exit_on_failure: true }} }}')
    monkeypatch.delenv("PROTEGE_ROUTER", raising=False)
    monkeypatch.setenv("ZENOH_CONFIG", str(config))
    monkeypatch.chdir(tmp_path)  # and no runs/latest/endpoint of a real run
    yield endpoint
    hold.close()


@pytest.fixture(scope="session")
def recognizer():
    """A recogniser trained on synthetic wheeled self-observation (fast; the real pipeline's is `self_model`)."""
    import numpy as np

    from protege.agents.recognition import synthetic as syn
    from protege.agents.recognition.recognizer import PrimitiveRecognizer
    from protege.hardware.profiles import profile

    return PrimitiveRecognizer.fit_poses(syn.self_observation(profile("wheeled"), 30, np.random.default_rng(4)))


@pytest.fixture(scope="session")
def self_model(tmp_path_factory):
    """The wheeled imitator's recogniser from in-process self-observation on the sim (once per session): its file."""
    from protege.agents.imitator.learn_self import learn_self, save_self_model
    from protege.agents.recognition.self_observation import SelfObservationParams

    path = tmp_path_factory.mktemp("model") / "self-model.npz"
    save_self_model(*learn_self(SelfObservationParams(executions=10, seed=2)), path)
    return path


@pytest.fixture
def ticker(router_endpoint, tmp_path, request):
    """A ticker node (tests/support/ticker_node.py, a heartbeat every 0.2 s) on the module's TICKER_TEAM."""
    config = tmp_path / "ticker.json"
    config.write_text(json.dumps({"node": "tick", "team": getattr(request.module, "TICKER_TEAM", "ticktest")}))
    proc = subprocess.Popen([sys.executable, "-m", "support.ticker_node", "--config", str(config)],
                            env=node_env(router_endpoint), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    yield proc
    stop_process(proc)


def pytest_collection_modifyitems(config, items):
    """Tests marked `slow` run when asked for (``-m slow``, or PROTEGE_SLOW=1: what .ci/run does), so the default
    suite stays quick; each says how to run it."""
    if os.environ.get("PROTEGE_SLOW") == "1" or "slow" in (config.getoption("markexpr") or ""):
        return
    skip = pytest.mark.skip(reason="slow: run with `pytest -m slow` or PROTEGE_SLOW=1 (CI's .ci/run does)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)

"""Helpers for launcher tests: ticker nodes as specs, a launcher with captured output, which pids still run."""

from __future__ import annotations

import io
import os

from protege.console.launcher import Launcher
from protege.console.team import NodeSpec, RestartPolicy, parse_team

from conftest import ROOT

TEAM = {"team": "launchtest", "zenoh": {"port": 0}, "robots": {"tank": {"body": "tank", "hat": 2}}}


def ticker_spec(name, **config):
    """A ticker node (tests/support/ticker_node.py) as the launcher runs it, restarted on failure twice."""
    policy = config.pop("policy", RestartPolicy("on-failure", 2, True))
    return NodeSpec(name, "support.ticker_node", {"node": name, "team": TEAM["team"], **config}, policy,
                    main=config.pop("main", False))


def make_launcher(tmp_path, specs):
    """A launcher for `specs` on the test team, its output captured (the nodes find tests/support)."""
    team = parse_team(TEAM)
    out = io.StringIO()
    env = {"PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")])}
    return Launcher(team, tmp_path / "run", echo=out, extra_env=env, specs=specs, grace_period=3.0), out


def pids_alive(pids):
    """The pids among `pids` that still run."""
    alive = []
    for pid in pids:
        try:
            os.kill(pid, 0)
            alive.append(pid)
        except ProcessLookupError:
            pass
    return alive

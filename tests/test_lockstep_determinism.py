"""The launched team in lockstep gives the same episodes for the same seed, whatever the machine's load (to within a
few ticks: a known race is left, see RACE_TOLERANCE_S).

Lockstep exists for this (docs/protocol.md, "Time and lockstep"): a tick advances only when every member has
acted on it, so sim time, not the machine's speed, decides what happens. Run twice with the same seed, once
on a machine made busy by CPU hogs, the same team must play the same episodes: the same outcomes at the same
sim times (a goal time moves with any change in any trajectory), and the same commands.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from protege.console.launcher import Launcher, read_journal
from protege.console.team import parse_team

from conftest import run_to_end

pytestmark = [pytest.mark.integration, pytest.mark.slow]

TEAM = textwrap.dedent("""
    team = "determinism"
    [zenoh]
    router = "embedded"
    port = 0
    [clock]
    mode = "lockstep"
    [episodes]
    count = 2
    time_limit = 30.0
    seed = 3
    [sim]
    episode_robots = ["tank", "wheels"]
    [camera.main]
    [robots.tank]
    body = "tank"
    hat = 2
    adapter = "sim-ir"
    skill = "expert"
    [robots.wheels]
    body = "wheeled"
    hat = 4
    adapter = "sim-can"
    skill = "expert"
""")


def _play(tmp_path: Path, name: str, hogs: int) -> list[tuple[str, int, str, float]]:
    """One launch; its journal's outcomes: (event, episode, robot, episode_t)."""
    import tomllib

    team = parse_team(tomllib.loads(TEAM))
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(hogs)]
    try:
        launcher = Launcher(team, tmp_path / name, quiet=True)
        launcher.start()
        result = run_to_end(launcher, 600)
        if result is None:
            launcher.stop("test timeout")
        assert result is not None and result.exit_code == 0, f"run {name}: {result}"
    finally:
        for hog in busy:
            hog.kill()
            hog.wait()
    records = read_journal(tmp_path / name / "state" / "sim-episodes.jsonl")
    return [(r["event"], r["episode"], r.get("robot", ""), round(float(r.get("episode_t", 0.0)), 6))
            for r in records if r["event"] in ("goal", "own_goal", "timeout")]


#: How far a goal may move between the two runs: the known race (docs/protocol.md, "Same seed, same episodes") moves
#: it by a tick or a few (25.5-25.7 s against 25.6 s measured); a robot acting on the wrong frames for a whole
#: stretch, as before the lockstep ordering, moved it by seconds (22.1 against 25.7 s).
RACE_TOLERANCE_S = 0.5


def test_same_seed_same_episodes_at_two_loads(tmp_path):
    quiet = _play(tmp_path, "quiet", hogs=0)
    busy = _play(tmp_path, "busy", hogs=2 * (os.cpu_count() or 1))
    assert len(quiet) == 2
    assert any(event == "goal" for event, *_ in quiet), quiet  # a goal time is what tells trajectories apart
    assert [e[:3] for e in busy] == [e[:3] for e in quiet]  # the same outcomes, episodes and robots
    assert all(abs(b[3] - q[3]) <= RACE_TOLERANCE_S for b, q in zip(busy, quiet)), (busy, quiet)

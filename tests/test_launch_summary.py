"""Issue #13, "runs a person can read": a launch ends (schedule done, Ctrl-C) with runs/<run>/summary.json and
a short printed summary; the sim prints one line per episode (`episode 2/10 clumsy: goal in 26.6 s`)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from protege.runtime.geometry import Pose2D
from protege.sim.world import Placement

from protege.console.launcher import read_journal, summarize_episodes, summary_lines, write_summary
from protege.runtime.messages import EpisodeEvent
from protege.runtime.node import problem_summary
from protege.sim.node import episode_line

from conftest import TEAMS, node_env, wait_until

#: The small team's sim and its two demonstrators in lockstep (no vision, no imitator: 2 shared CPU cores):
#: blind robots do not move, so every episode is a timeout of `time_limit` s.
PART = ["--only", "sim,tank,saboteur", "--set", "clock.join_timeout=2"]
EPISODE_LINE = re.compile(r"^\[sim\] .* INFO sim: episode (\d+)/(\d+) (\w+): (.*)$")


def _journal(path: Path, records: list[dict]) -> Path:
    lines = [json.dumps({"format": "protege-sim-journal", "version": 1})] + [json.dumps(r) for r in records]
    path.write_text("\n".join(lines) + '\n{"event": "sta')  # a sim killed mid-write leaves a torn last line
    return path


def test_the_summary_of_a_hand_written_journal(tmp_path):
    journal = _journal(tmp_path / "sim-episodes.jsonl", [
        {"event": "start", "episode": 0, "seed": 1, "robot": "tank", "t": 0.0},
        {"event": "goal", "episode": 0, "seed": 1, "robot": "tank", "t": 20.0, "episode_t": 20.0},
        {"event": "start", "episode": 1, "seed": 1, "robot": "saboteur", "t": 21.0},
        {"event": "own_goal", "episode": 1, "seed": 1, "robot": "saboteur", "t": 40.0, "episode_t": 19.0333333},
        {"event": "start", "episode": 2, "seed": 2, "robot": "tank", "t": 41.0},
        {"event": "interrupted", "episode": 2},  # the sim was restarted in episode 2 and played it again
        {"event": "start", "episode": 2, "seed": 2, "robot": "tank", "t": 0.0},
        {"event": "goal", "episode": 2, "seed": 2, "robot": "tank", "t": 30.0, "episode_t": 30.0},
        {"event": "start", "episode": 3, "seed": 2, "robot": "saboteur", "t": 31.0},
        {"event": "timeout", "episode": 3, "seed": 2, "robot": "saboteur", "t": 91.0, "episode_t": 60.0},
        {"event": "start", "episode": 4, "seed": 3, "robot": "tank", "t": 92.0},  # cut short by Ctrl-C
    ])
    records = read_journal(journal)
    assert len(records) == 11  # the header and the torn line left out
    s = summarize_episodes(records, planned=6)
    assert [(e["episode"], e["robot"], e["outcome"], e["time_s"]) for e in s["episodes"]] == [
        (0, "tank", "goal", 20.0), (1, "saboteur", "own_goal", 19.033), (2, "tank", "goal", 30.0),
        (3, "saboteur", "timeout", 60.0), (4, "tank", "unfinished", None)]
    assert [e["replays"] for e in s["episodes"]] == [0, 0, 1, 0, 0]
    assert s["schedule"] == {"planned": 6, "finished": 4, "complete": False}
    assert s["robots"]["tank"] == {"episodes": 3, "goals": 2, "own_goals": 0, "timeouts": 0, "unfinished": 1,
                                   "median_time_to_goal_s": 25.0}
    assert s["robots"]["saboteur"] == {"episodes": 2, "goals": 0, "own_goals": 1, "timeouts": 1, "unfinished": 0,
                                       "median_time_to_goal_s": None}
    ended = summarize_episodes(records + [{"event": "end", "episode": 4}])
    assert ended["schedule"]["complete"] and ended["schedule"]["planned"] == 0
    assert read_journal(tmp_path / "missing.jsonl") == []
    (tmp_path / "other.jsonl").write_text('{"format": "something-else"}\n{"event": "start", "episode": 0}\n')
    assert read_journal(tmp_path / "other.jsonl") == []

    summary = {"exit_code": 130, "reason": "interrupted", "signal": "SIGINT", "duration_s": 95.04,
               **s, "nodes": {"sim": {"state": "stopped", "exit_code": 0, "restarts": 0},
                              "tank": {"state": "failed", "exit_code": 3, "restarts": 2}}}
    summary["schedule"]["journal"] = "state/sim-episodes.jsonl"
    lines = summary_lines(summary)
    assert lines[0] == "done: interrupted, SIGINT (exit 130) after 95.0 s"
    assert "episodes: 4/6 finished, the schedule did not complete" in lines
    assert "  tank: 3 episodes, goals 2, own goals 0, timeouts 0, unfinished 1, median time to goal 25.0 s" in lines
    assert "  episode 5/6 tank: unfinished" in lines
    assert lines[-1] == "nodes: sim stopped; tank failed (exit code 3); restarts: tank 2"
    path = write_summary(tmp_path / "run" / "summary.json", summary)
    assert json.loads(path.read_text()) == summary and [p.name for p in path.parent.iterdir()] == ["summary.json"]


def test_the_sim_s_progress_lines_round_to_what_they_mean():
    start = EpisodeEvent(episode=2, event="start", t=50.0, seed=1, robot="clumsy", detail={"time_limit": 75.0})
    placed = Placement(1, {"clumsy": Pose2D(0.3671498864591549, -0.23913082582234962, -2.532996268944575),
                           "tank": Pose2D(0.5, 0.6, 0.0)}, (0.0, 0.05))
    assert episode_line(start, 10) == "episode 3/10 clumsy: start, 75 s limit"  # the event knows no place ...
    assert episode_line(start, 10, placed) == \
        "episode 3/10 clumsy: start, clumsy at (367, -239) mm heading -145 deg, ball at (0, 50) mm, 75 s limit"
    goal = EpisodeEvent(episode=2, event="goal", t=76.6, seed=1, robot="clumsy", detail={"episode_t": 26.6333333})
    assert episode_line(goal, 10) == "episode 3/10 clumsy: goal in 26.6 s"
    own = EpisodeEvent(episode=0, event="own_goal", t=1.0, robot="saboteur", detail={"episode_t": 23.9})
    assert episode_line(own, 0) == "episode 1 saboteur: own goal in 23.9 s"  # 0: no fixed count
    timeout = EpisodeEvent(episode=4, event="timeout", t=1.0, robot="", detail={"episode_t": 75.0})
    assert episode_line(timeout, 5) == "episode 5/5 everyone: timeout after 75.0 s"
    assert episode_line(EpisodeEvent(episode=4, event="end", t=1.0, detail={"episodes": 5}), 5) == \
        "schedule done: 5 episodes"


def test_a_node_s_stop_line_names_only_what_went_wrong():
    assert problem_summary({"sent/a": 300, "frames_in": 10, "dropped/x": 0}) == ""
    counters = {"sent/a": 3, "rejected/protege/t/k/too_fast": 2, "rejected/protege/t/j/stale": 1,
                "rejected/worldview/unusable": 5, "overflow/protege/t/clock": 7, "handler_errors/f": 1}
    assert problem_summary(counters) == ("rejected 8 (worldview/unusable 5, protege/t/k/too_fast 2, ...), "
                                         "overflow 7 (protege/t/clock 7), handler errors 1 (f 1)")
    # a node's stop line: only the team's samples (not its own filtering of poses), named without the prefix
    assert problem_summary(counters, "protege/t") == \
        "rejected 3 (k/too_fast 2, j/stale 1), overflow 7 (clock 7), handler errors 1 (f 1)"


class _Launch:
    """`protege launch` as a person runs it, in its own process; its output collected line by line."""

    def __init__(self, run_dir: Path, *args: str) -> None:
        argv = [sys.executable, "-m", "protege.console.cli", "launch", str(TEAMS / "small.toml"),
                "--run-dir", str(run_dir), *PART, *args]
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env=node_env("unused"))
        self.lines: list[str] = []
        self.reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)
        self.reader.start()
        self.guard = threading.Timer(240.0, self.proc.kill)  # never hang the suite on a stuck launch
        self.guard.start()

    def wait(self, timeout: float = 120.0) -> int:
        try:
            code = self.proc.wait(timeout)
        finally:
            self.guard.cancel()
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(10)
        self.reader.join(10)
        return code

    @property
    def text(self) -> str:
        return "".join(self.lines)


def _printed_path(text: str) -> Path:
    match = re.search(r"^\[launcher\] summary: (\S+summary\.json)$", text, flags=re.M)
    assert match, text[-3000:]
    return Path(match.group(1))


@pytest.mark.integration
def test_a_finished_launch_prints_each_episode_and_writes_its_summary(tmp_path):
    launch = _Launch(tmp_path / "run", "--set", "episodes.time_limit=3")
    code = launch.wait()
    text = launch.text
    assert code == 0, text[-3000:]
    episodes = [m.groups() for m in map(EPISODE_LINE.match, text.splitlines()) if m]
    outcomes = [(int(i), n, robot, what) for i, n, robot, what in episodes if not what.startswith("start")]
    assert outcomes == [(1, "2", "tank", "timeout after 3.0 s"), (2, "2", "saboteur", "timeout after 3.0 s")], text
    assert not re.search(r"\d\.\d{4}", "".join(l for l in launch.lines if l.startswith("[sim]") and " INFO " in l))
    assert "stats:" not in text and "received SIGTERM" not in text and "went away" not in text
    path = _printed_path(text)
    assert path == (tmp_path / "run" / "summary.json").resolve()
    summary = json.loads(path.read_text())
    assert (summary["result"], summary["exit_code"], summary["reason"]) == ("completed", 0, "sim finished the run")
    assert summary["team"] == "small" and summary["endpoint"].startswith("tcp/127.0.0.1:")
    assert [(e["episode"], e["robot"], e["outcome"]) for e in summary["episodes"]] == [
        (0, "tank", "timeout"), (1, "saboteur", "timeout")]
    assert [e["time_s"] for e in summary["episodes"]] == [pytest.approx(3.0, abs=0.04)] * 2  # the tick past the limit
    assert summary["schedule"] == {"planned": 2, "finished": 2, "complete": True,
                                   "journal": "state/sim-episodes.jsonl"}
    assert summary["robots"]["tank"]["timeouts"] == 1 and summary["robots"]["saboteur"]["timeouts"] == 1
    assert {n: v["state"] for n, v in summary["nodes"].items()} == {
        "sim": "finished", "tank": "stopped", "saboteur": "stopped"}
    assert all(v["restarts"] == 0 for v in summary["nodes"].values())
    assert summary["duration_s"] > 0 and summary["started_at"] <= summary["ended_at"]
    printed = text[text.index("[launcher] done: "):].splitlines()
    assert len(printed) <= 8, printed  # short: the episodes one by one were the sim's lines
    assert "[launcher]   tank: 1 episode, goals 0, own goals 0, timeouts 1" in printed


@pytest.mark.integration
def test_a_launch_stopped_by_ctrl_c_mid_episode_still_writes_its_summary(tmp_path):
    run = tmp_path / "run"
    launch = _Launch(run, "--set", "episodes.time_limit=600", "--set", "clock.real_time_factor=1")
    journal = run / "state" / "sim-episodes.jsonl"
    try:
        assert wait_until(lambda: any(r["event"] == "start" for r in read_journal(journal)), 90), launch.text
        assert wait_until(lambda: "episode 1/2 tank: start" in launch.text, 10), launch.text
        launch.proc.send_signal(signal.SIGINT)
    finally:
        code = launch.wait()
    text = launch.text
    assert code == 130, text[-3000:]
    stop = text[text.index("[launcher] stopping: interrupted"):]
    assert "WARNING" not in stop and "received SIGTERM" not in stop, stop  # a stop the person asked for is no news
    path = _printed_path(text)
    summary = json.loads(path.read_text())
    assert (summary["result"], summary["reason"], summary["signal"], summary["exit_code"]) == (
        "interrupted", "interrupted", "SIGINT", 130)
    assert summary["episodes"] == [{"episode": 0, "robot": "tank", "seed": 1, "outcome": "unfinished", "time_s": None,
                                    "replays": 0}]
    assert summary["schedule"]["finished"] == 0 and not summary["schedule"]["complete"]
    killed = {name: (run / v["log"]).read_text()[-4000:] for name, v in summary["nodes"].items() if v["state"] != "stopped"}
    assert not killed, (summary["nodes"], stop, killed)  # a killed node's log ends with where it was stuck
    assert "[launcher] done: interrupted, SIGINT (exit 130)" in stop and "episode 1/2 tank: unfinished" in stop


@pytest.mark.integration
def test_a_node_failing_for_good_ends_the_launch_with_a_summary_naming_it(tmp_path):
    from protege.console.team import RestartPolicy
    from support.launching import make_launcher, ticker_spec

    crash = ticker_spec("crashy", exit_after=0.2, exit_code=3, policy=RestartPolicy("on-failure", 1, True))
    launcher, out = make_launcher(tmp_path, [ticker_spec("alpha"), crash])
    result = launcher.run(duration=60, install_signals=False)
    assert result.exit_code == 1 and result.summary == tmp_path / "run" / "summary.json"
    summary = json.loads(result.summary.read_text())
    assert (summary["result"], summary["exit_code"]) == ("failed", 1)
    assert summary["nodes"]["crashy"] == {"state": "failed", "exit_code": 3, "restarts": 1, "stop_s": None,
                                         "log": "logs/crashy.log"}  # it ended before the stop: no stop time
    assert summary["nodes"]["alpha"]["state"] == "stopped"
    assert summary["episodes"] == [] and summary["schedule"]["journal"] is None  # no sim in this team
    text = out.getvalue()
    assert "[launcher] nodes: alpha stopped; crashy failed (exit code 3); restarts: crashy 1" in text, text
    assert text.rstrip().endswith(f"[launcher] summary: {result.summary}")

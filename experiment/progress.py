"""What a person reads while the experiment runs, and the summary it leaves when it ends or is stopped."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from ..console.launcher import count_outcomes
from ..runtime.modelfile import write_atomically


class Progress:
    """One line per finished episode: phase, episode i/N, goals so far, elapsed and remaining wall time."""

    def __init__(self, total: int, out: Callable[[str], None] | None = print) -> None:
        self.total = max(1, total)
        self.out = out
        self.done = 0
        self.t0 = time.monotonic()
        self.phase = ""
        self.phase_total = 0
        self.phase_done = 0
        self.phase_goals = 0
        self.played: list[dict[str, Any]] = []  # every finished episode: phase, agent, outcome, seconds

    def say(self, text: str) -> None:
        if self.out is not None:
            self.out(f"[experiment] {text}")

    def begin(self, phase: str, episodes: int) -> None:
        self.phase, self.phase_total, self.phase_done, self.phase_goals = phase, episodes, 0, 0
        self.say(f"{phase}: {episodes} episodes")

    def absorb(self, played: Iterable[Mapping[str, Any]]) -> None:
        """Episodes a part played elsewhere (another process, a cluster): counted, and one line for the part."""
        played = list(played)
        if not played:
            return
        self.played.extend(dict(e) for e in played)
        self.done += len(played)
        elapsed = time.monotonic() - self.t0
        left = elapsed / max(1, self.done) * max(0, self.total - self.done)
        goals = sum(e["outcome"] == "goal" for e in played)
        self.say(f"{played[-1]['phase']}: done, {goals}/{len(played)} goals | elapsed {_clock(elapsed)}, "
                 f"remaining ~{_clock(left)} ({self.done}/{self.total} episodes)")

    def skip(self, episodes: int, what: str, path: Path) -> None:
        """A finished part read back instead of played: it no longer counts toward what remains."""
        self.total = max(1, self.total - episodes)
        self.say(f"{what}: resumed from {path} (finished earlier by this run, same settings)")

    def episode(self, who: str, outcome: str, seconds: float) -> None:
        self.done += 1
        self.phase_done += 1
        self.phase_goals += outcome == "goal"
        self.played.append({"phase": self.phase, "agent": who, "outcome": outcome, "seconds": round(seconds, 3)})
        elapsed = time.monotonic() - self.t0
        left = elapsed / self.done * max(0, self.total - self.done)
        self.say(f"{self.phase} | episode {self.phase_done}/{self.phase_total} ({who}: {outcome.replace('_', ' ')}"
                 f" after {seconds:.1f} s) | goals so far {self.phase_goals}/{self.phase_done} | elapsed "
                 f"{_clock(elapsed)}, remaining ~{_clock(left)} ({self.done}/{self.total} episodes)")


def tally(played: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per agent: episodes, goals, own goals, timeouts and the median time to goal of `played` (Progress's
    records), counted as a launch's summary counts them."""
    return count_outcomes({"robot": e["agent"], "outcome": e["outcome"], "time_s": e["seconds"]} for e in played)


SUMMARY_NAME = "summary.json"


def write_summary(folder: Path, status: str, progress: Progress, *, command: str = "",
                  report: Mapping[str, str] | None = None) -> tuple[Path, list[str]]:
    """`folder`/summary.json (written then renamed) and the lines that say it: the evaluation so far per agent.

    Fields: format ("protege-experiment-summary"), version (1), status ("complete" or "interrupted"), folder,
    episodes_done, episodes_planned, evaluation and demonstrations (per agent, counted as a launch's
    summary.json counts robots: episodes, goals, own_goals, timeouts, unfinished, median_time_to_goal_s),
    episodes (each finished one: phase, agent, outcome, seconds), resume (the command that continues an
    interrupted run) and report (the report's files, once written).
    """
    evaluation = tally(e for e in progress.played if ": evaluation" in e["phase"])
    demonstrations = tally(e for e in progress.played if ": demonstrations" in e["phase"])
    data: dict[str, Any] = {"format": "protege-experiment-summary", "version": 1, "status": status,
                            "folder": str(folder), "episodes_done": progress.done,
                            "episodes_planned": progress.total, "evaluation": evaluation,
                            "demonstrations": demonstrations, "episodes": progress.played}
    if command:
        data["resume"] = command
    if report:
        data["report"] = dict(report)
    folder.mkdir(parents=True, exist_ok=True)
    path = write_atomically(folder / SUMMARY_NAME, json.dumps(data, indent=2) + "\n")
    lines = [f"{status}: {progress.done} of {progress.total} episodes played"]
    if demonstrations:
        lines.append("  demonstrations: " + ", ".join(f"{agent} {row['goals']}/{row['episodes']} goals"
                                                      for agent, row in demonstrations.items()))
    for agent, row in evaluation.items():
        median = "-" if row["median_time_to_goal_s"] is None else f"{row['median_time_to_goal_s']:.1f} s"
        lines.append(f"  {agent:<16} {row['goals']}/{row['episodes']} goals, median {median}, "
                     f"own goals {row['own_goals']}, timeouts {row['timeouts']}")
    if not evaluation:
        lines.append("  no evaluation episode finished yet")
    if command:
        lines.append(f"to resume: {command}")
    lines.append(f"summary: {path}")
    return path, lines


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"

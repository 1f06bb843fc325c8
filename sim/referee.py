"""The episode schedule and the referee's decisions, as one pure class both the sim node and the runner use.

Why apart from the node: which robot an episode is about, how it starts
(seeded placement, the others benched), when it ends (goal, own goal,
timeout: the world's referee sees those), the pause before the next one and
the ``end`` of the schedule must be the same whether the episodes run in a
launched team (sim/node.py publishes the events) or in one process
(sim/runner.py hands them to the brains directly).

:class:`Referee` takes the world's events of each step and answers with the
:class:`~protege.runtime.messages.EpisodeEvent` messages to send; placing
the bodies is the caller's (``place(seed, scenario)``), since the node
re-applies its receivers' held commands after a reset and the harness resets
its link.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from ..runtime.messages import EpisodeEvent
from .config import SimConfig
from .world import Placement, Scenario, WorldEvent

#: How an episode ended (WorldEvent kinds the referee reports).
OUTCOMES = ("goal", "own_goal", "timeout")
#: Journal format (one JSON object per line; see :class:`Journal`).
JOURNAL_FORMAT = "protege-sim-journal"
JOURNAL_VERSION = 1

log = logging.getLogger("protege.sim")


@dataclass(frozen=True)
class Outcome:
    """One finished episode."""

    episode: int
    robot: str  # who it was about ("" = everyone played)
    kind: str  # goal | own_goal | timeout
    episode_t: float  # s from the episode's start to its end


class Journal:
    """The schedule's progress on disk, so a restarted sim resumes it: append-only JSON lines, each fsync'd.

    Why append-only and line by line: a sim killed mid-write leaves at most one
    torn last line, which :meth:`read` skips; every complete line before it is
    an episode start, outcome or end that really happened. The first line names
    the format and version; a file of another format is refused, not guessed at.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def read(self) -> list[dict[str, Any]]:
        """Every complete record (the header excluded); [] for a missing file."""
        if not self.path.is_file():
            return []
        records: list[dict[str, Any]] = []
        with open(self.path, "rb") as f:
            lines = f.read().split(b"\n")
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except ValueError:
                if i >= len(lines) - 2:  # the torn last line of a sim killed mid-write
                    log.warning("journal %s: ignoring an incomplete last line", self.path)
                    continue
                raise ValueError(f"journal {self.path}: line {i + 1} is not JSON") from None
            if i == 0:
                if record.get("format") != JOURNAL_FORMAT or record.get("version") != JOURNAL_VERSION:
                    raise ValueError(f"journal {self.path} is not a {JOURNAL_FORMAT} v{JOURNAL_VERSION} file")
                continue
            if isinstance(record, dict) and isinstance(record.get("event"), str):
                records.append(record)
        return records

    def append(self, record: dict[str, Any]) -> None:
        """Write one record and make it durable before the sim goes on."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        with open(self.path, "ab") as f:
            if new:
                f.write(json.dumps({"format": JOURNAL_FORMAT, "version": JOURNAL_VERSION}).encode() + b"\n")
            f.write(json.dumps(record, separators=(",", ":")).encode() + b"\n")
            f.flush()
            os.fsync(f.fileno())


class Referee:
    """Episode schedule + referee: world events in, episode events out. No zenoh, no physics.

    ``place(seed, scenario) -> Placement`` resets the world for a new
    episode; ``stamp(t)`` turns sim time into message time (the node's real
    mode adds the wall clock's offset; default: sim time).
    """

    def __init__(self, config: SimConfig, place: Callable[[int, Scenario], Placement], *,
                 stamp: Callable[[float], float] = float, journal: Journal | None = None) -> None:
        self.config = config
        self.place = place
        self.stamp = stamp
        self.journal = journal  # None: nothing persisted (the in-process runner)
        self.run = ""  # the clock's run id, written with each record
        self.episode = -1
        self.seed = 0
        self.robot = ""
        self.scenario: Scenario = config.scenario()
        self.placement: Placement | None = None  # where the running episode started (the evaluator's)
        self.end_ball: tuple[float, ...] = ()  # where the ball was when the last episode ended
        self.started_t = 0.0  # sim time of the running episode's start
        self.done = False  # the schedule is complete (the `end` event was sent)
        self.outcomes: list[Outcome] = []
        self._reset_at: float | None = None  # sim time of the next reset (after sim.reset_pause)

    def resume(self, records: Iterable[dict[str, Any]]) -> str:
        """Continue a schedule from its journal: outcomes kept, the next episode the one after the last finished
        (an episode interrupted by the restart is played again, from its own seeded start). Returns a summary."""
        records = list(records)
        starts = [int(r["episode"]) for r in records if r.get("event") == "start" and isinstance(r.get("episode"), int)]
        self.outcomes = [Outcome(int(r["episode"]), str(r.get("robot", "")), r["event"], float(r.get("episode_t", 0.0)))
                         for r in records if r.get("event") in OUTCOMES and isinstance(r.get("episode"), int)]
        finished = {o.episode for o in self.outcomes}
        if any(r.get("event") == "end" for r in records):
            self.done = True
            return f"the schedule already ended ({len(self.outcomes)} outcomes)"
        if not starts:
            return "nothing to resume"
        last = max(starts)
        interrupted = last not in finished
        self.episode = (last if interrupted else last + 1) - 1  # start() adds one
        if interrupted and self.journal is not None:
            self.journal.append({"event": "interrupted", "episode": last, "run": self.run})
        return (f"{len(self.outcomes)} outcomes kept; " +
                (f"episode {last} was interrupted and is played again" if interrupted
                 else f"going on with episode {last + 1}"))

    def _record(self, event: EpisodeEvent, episode_t: float | None = None) -> None:
        if self.journal is None:
            return
        record: dict[str, Any] = {"event": event.event, "episode": event.episode, "seed": event.seed,
                                  "robot": event.robot, "t": event.t, "run": self.run}
        if episode_t is not None:
            record["episode_t"] = episode_t
        self.journal.append(record)

    @property
    def running(self) -> bool:
        """An episode is being played (started, not yet ended)."""
        return self.episode >= 0 and self._reset_at is None and not self.done

    def start(self, t: float) -> list[EpisodeEvent]:
        """Begin the next episode at sim time `t`: place everything; the `reset` and `start` events."""
        self.episode += 1
        self.seed, self.robot = self.config.episode_plan(self.episode)
        self.scenario = self.config.scenario(self.robot)
        self.placement = self.place(self.seed, self.scenario)
        self.started_t = t
        # what every node hears: the referee's announcement, never where things are (that is vision's to say;
        # the placement goes to the evaluator on truth/episode)
        events = [self._event("reset", t, {}),
                  self._event("start", t, {"time_limit": self.scenario.time_limit})]
        self._record(events[1])
        return events

    def step(self, t: float, events: list[WorldEvent]) -> list[EpisodeEvent]:
        """After one world step ending at sim time `t`: its outcome events, then (after the pause) the next
        episode's `reset`/`start`, or `end` when the schedule is complete."""
        out = []
        for ev in events:
            out.append(self._event(ev.kind, t, {"episode_t": ev.episode_t}))
            self.end_ball = tuple(ev.detail.get("ball", ()))  # the evaluator's, with the placement
            self.outcomes.append(Outcome(self.episode, self.robot, ev.kind, ev.episode_t))
            self._record(out[-1], ev.episode_t)
            self._reset_at = t + self.config.sim.reset_pause
        if self._reset_at is not None and t >= self._reset_at - 1e-9 and not self.done:
            self._reset_at = None
            count = self.config.episodes.count
            if count and self.episode + 1 >= count:
                out.append(self._event("end", t, {"episodes": self.episode + 1}))
                self._record(out[-1])
                self.done = True
            else:
                out += self.start(t)
        return out

    def _event(self, event: str, t: float, detail: dict) -> EpisodeEvent:
        return EpisodeEvent(episode=self.episode, event=event, t=self.stamp(t), seed=self.seed, robot=self.robot,
                            detail=detail)

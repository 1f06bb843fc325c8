"""The episode schedule and the referee's decisions, as one pure class both the sim node and the runner use.

Why apart from the node: which robot an episode is about, how it starts
(seeded placement, the others parked), when it ends (goal, own goal,
timeout: the world's referee sees those), the pause before the next one and
the ``end`` of the schedule must be the same whether the episodes run in a
launched team (sim/node.py publishes the events) or in one process
(agents/experiment/runner.py hands them to the brains directly).

:class:`Referee` takes the world's events of each step and answers with the
:class:`~protege.runtime.messages.EpisodeEvent` messages to send; placing
the bodies is the caller's (``place(seed, scenario)``), since the node
re-applies its receivers' held commands after a reset and the harness resets
its link.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ..runtime.messages import EpisodeEvent
from .config import SimConfig
from .world import Placement, Scenario, WorldEvent

#: How an episode ended (WorldEvent kinds the referee reports).
OUTCOMES = ("goal", "own_goal", "timeout")


@dataclass(frozen=True)
class Outcome:
    """One finished episode."""

    episode: int
    robot: str  # who it was about ("" = everyone played)
    kind: str  # goal | own_goal | timeout
    episode_t: float  # s from the episode's start to its end


class Referee:
    """Episode schedule + referee: world events in, episode events out. No zenoh, no physics.

    ``place(seed, scenario) -> Placement`` resets the world for a new
    episode; ``stamp(t)`` turns sim time into message time (the node's real
    mode adds the wall clock's offset; default: sim time).
    """

    def __init__(self, config: SimConfig, place: Callable[[int, Scenario], Placement], *,
                 stamp: Callable[[float], float] = float) -> None:
        self.config = config
        self.place = place
        self.stamp = stamp
        self.episode = -1
        self.seed = 0
        self.robot = ""
        self.scenario: Scenario = config.scenario()
        self.placement: Placement | None = None
        self.started_t = 0.0  # sim time of the running episode's start
        self.done = False  # the schedule is complete (the `end` event was sent)
        self.outcomes: list[Outcome] = []
        self._reset_at: float | None = None  # sim time of the next reset (after sim.reset_pause)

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
        poses = {rid: [p.x, p.y, p.theta] for rid, p in self.placement.robots.items()}
        ball = list(self.placement.ball)
        return [self._event("reset", t, {"robots": poses, "ball": ball}),
                self._event("start", t, {"robots": poses, "ball": ball, "time_limit": self.scenario.time_limit})]

    def step(self, t: float, events: list[WorldEvent]) -> list[EpisodeEvent]:
        """After one world step ending at sim time `t`: its outcome events, then (after the pause) the next
        episode's `reset`/`start`, or `end` when the schedule is complete."""
        out = []
        for ev in events:
            out.append(self._event(ev.kind, t, {**ev.detail, "episode_t": ev.episode_t}))
            self.outcomes.append(Outcome(self.episode, self.robot, ev.kind, ev.episode_t))
            self._reset_at = t + self.config.sim.reset_pause
        if self._reset_at is not None and t >= self._reset_at - 1e-9 and not self.done:
            self._reset_at = None
            count = self.config.episodes.count
            if count and self.episode + 1 >= count:
                out.append(self._event("end", t, {"episodes": self.episode + 1}))
                self.done = True
            else:
                out += self.start(t)
        return out

    def _event(self, event: str, t: float, detail: dict) -> EpisodeEvent:
        return EpisodeEvent(episode=self.episode, event=event, t=self.stamp(t), seed=self.seed, robot=self.robot,
                            detail=detail)

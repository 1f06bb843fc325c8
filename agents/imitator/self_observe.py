"""The imitator's self-observation mode: one balanced random primitive per episode about it, watched through vision.

What it records (its own vision poses cut into executions, through
:class:`~protege.agents.recognition.self_observation.SelfObserver`) is what the recogniser is trained on
(:func:`~protege.agents.recognition.training.train`); :attr:`SelfObserveMode.finished` says when there is enough.
"""

from __future__ import annotations

import logging

import numpy as np

from ...hardware.profiles import BodyProfile
from ...runtime.geometry import DEFAULT_FIELD, FieldSpec
from ...runtime.messages import EpisodeEvent
from ..recognition.self_observation import SelfObservation, SelfObservationParams, SelfObserver
from .host import Host

log = logging.getLogger("protege.imitator")

#: Episode events that end an episode.
END_EVENTS = ("goal", "own_goal", "timeout", "end")


class SelfObserveMode:
    """Self-observation: one balanced random primitive per episode about this robot, watched through vision."""

    name = "self-observe"

    def __init__(self, host: Host, profile: BodyProfile, params: SelfObservationParams, frame_period: float,
                 field_spec: FieldSpec = DEFAULT_FIELD) -> None:
        self.host = host
        self.params = params
        self.field = field_spec
        p = params
        self.observer = SelfObserver({n: q.duration for n, q in profile.primitives.items()}, p,
                                     robot_radius=profile.radius, frame_period=frame_period, field_spec=field_spec)
        self.rng = np.random.default_rng([p.seed, 0x1A1])
        self.start_t: float | None = None  # an episode about me started then; act once vision has seen me since
        self.finished: str = ""  # why self-observation is over ("" = not yet)

    @property
    def result(self) -> SelfObservation:
        return self.observer.result

    def on_robot(self, robot: str, t: float, x: float, y: float, theta: float) -> None:
        if robot == self.host.robot:
            self.observer.add_pose(t, x, y, theta)
        else:
            self.observer.add_obstacle(t, x, y, self.params.other_robot_radius)

    def on_ball(self, t: float, x: float, y: float) -> None:
        self.observer.add_obstacle(t, x, y, self.field.ball_radius)

    def on_episode(self, event: EpisodeEvent) -> None:
        mine = event.robot in ("", self.host.robot)
        if event.event in ("reset", "start") and mine:
            self.observer.reset_stream()
            if event.event == "start":
                self.start_t = event.t
        elif event.event in END_EVENTS:
            self.start_t = None
            self.observer.collect(final=True)
            if event.event == "end":
                self._finish("the sim's episodes ended")

    def control(self, now: float) -> list[str]:
        obs, counters = self.observer, self.host.counters
        for _cmd, outcome in obs.collect():
            counters.add(f"self/{outcome}")
            self._progress()
        if self.finished:
            return []
        if obs.done():
            self._finish("every primitive has its usable executions")
            return []
        if self.start_t is None:
            return []
        pose = obs.latest_pose()
        if pose is None or obs.poses_since(self.start_t) < self.params.lead_frames + 1:
            return []  # not seen long enough since the (re)placement: wait for vision (the lead frames)
        self.start_t = None
        if not obs.start_ok(pose[1], pose[2]):
            obs.skip("near_wall")
            counters.add("self/skipped_near_wall")
            return []
        return [obs.next_primitive(self.rng)]

    def executed(self, name: str, t_sent: float, t_end: float) -> None:
        self.observer.commanded(name, t_sent)
        self.host.counters.add(f"executed/{name}")

    def finish(self) -> None:
        self.observer.collect(final=True)

    def _finish(self, why: str) -> None:
        self.observer.collect(final=True)
        self.finished = why

    def _progress(self) -> None:
        p = self.params
        n = sum(self.result.executed.values())
        counters = self.host.counters
        if p.progress_every and n and n % p.progress_every == 0 and counters.get(f"progress/{n}") == 0:
            counters.add(f"progress/{n}")
            kept = sum(len(v) for v in self.result.kept.values())
            log.info("self-observation: %d executions, %d/%d usable", n, kept,
                     p.executions * len(self.observer.durations))

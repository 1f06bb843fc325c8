"""The imitator's acting part: plays the episodes about the imitator with what was learned.

At every decision :class:`ActingPart` builds nothing new: it asks the policy (agents/acting/) for an item of
the repertoire and runs it primitive by primitive, from the imitator's own vision pose and the ball only.
"""

from __future__ import annotations

import math
from typing import Mapping

from ...runtime.messages import EpisodeEvent
from ..acting.policy import ActingParams, Choice, Executor, ExperienceMemory, Policy
from ..acting.repertoire import Repertoire, build_policy
from ..learning.items import PrimitiveEffect
from ..learning.params import LearningParams
from ..learning.situation import Situation
from .learning import LearningPart


class ActingPart:
    """Plays the episodes about the imitator with a policy built from what was learned at their start."""

    def __init__(self, effects: Mapping[str, PrimitiveEffect], acting: ActingParams, repertoire: Repertoire,
                 learning: LearningPart | None, *, max_pose_age: float = 0.2, settle: float = 0.0) -> None:
        self.effects = dict(effects)
        self.acting = acting
        self.repertoire = repertoire
        self.learning = learning
        self.max_pose_age = max_pose_age
        self.settle = settle
        self.own: Situation | None = None  # my latest vision pose (no ball: that is the brain's tracker's)
        self.playing = False
        self.episode_start = -math.inf
        self.busy_until = -math.inf
        self.policy: Policy | None = None
        self.executor = Executor(acting)
        self.decisions = 0
        self.executed = 0
        self.departures = {"robot": 0, "ball": 0}
        self.last_choice: Choice | None = None
        self.waiting = ""  # why the last control pass executed nothing while playing ("busy", "no_fresh_pose")
        self._episodes = 0

    def on_own_pose(self, t: float, x: float, y: float, theta: float) -> None:
        if self.own is None or t > self.own.t:
            self.own = Situation(x, y, theta, None, t=t)

    def start(self, event: EpisodeEvent) -> None:
        """An episode about the imitator starts: build the policy from everything learned so far."""
        self.playing = True
        self.episode_start = event.t
        self.busy_until = -math.inf
        self.executor = Executor(self.acting)
        self._episodes += 1
        seed = (event.seed * 7919 + self._episodes) & 0xFFFFFFFF
        if self.learning is not None:
            self.policy = self.learning.policy(self.repertoire, self.acting, seed)
        else:
            self.policy = build_policy(None, ExperienceMemory(self.acting), self.effects, "primitives_only",
                                       self.acting, LearningParams(), seed=seed)

    def stop(self) -> None:
        self.playing = False
        self.executor.abandon()

    def control(self, now: float, ball) -> list[str]:
        """The primitive to execute now, if the imitator plays, the last one ended and vision saw it since."""
        self.waiting = ""
        if not self.playing or self.policy is None:
            return []
        if now < self.busy_until - 1e-9:
            self.waiting = "busy"
            return []
        own = self.own
        if own is None or own.t < self.episode_start - 1e-9 or now - own.t > self.max_pose_age:
            self.waiting = "no_fresh_pose"  # no fresh pose of myself since the placement: wait for vision
            return []
        view = Situation(own.x, own.y, own.theta, ball, t=now)
        name, why = self.executor.next_primitive(view)
        if why in self.departures:
            self.departures[why] += 1
            if why == "robot" and self.last_choice is not None:
                self.policy.failed(self.last_choice.option)
        if name is None:
            choice = self.policy.choose(view)
            self.last_choice = choice
            self.decisions += 1
            self.executor.begin(choice, view)
            name, _ = self.executor.next_primitive(view)
        return [name] if name is not None else []

    def executed_primitive(self, t_end: float) -> None:
        self.executed += 1
        self.busy_until = t_end + self.settle

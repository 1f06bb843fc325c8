"""The imitator's acting part: plays the episodes about the imitator with what was learned.

At every decision :class:`ActingPart` builds nothing new: it asks the policy (agents/acting/) for an item of
the repertoire and runs it primitive by primitive, from the imitator's own vision pose and the ball only. When
an item ends, the decision and what followed go out as a :class:`~protege.runtime.messages.Decision` (the
candidates and their scores, what decided, the predicted and the seen change), counted by path and kind.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

from typing import Callable

from ...runtime.geometry import wrap_angle
from ...runtime.messages import Decision, DecisionCandidate, EpisodeEvent, Message
from ..acting.policy import ActingParams, Choice, EpisodeItem, Executor, ExperienceMemory, situation_features
from ..acting.repertoire import Repertoire, build_policy
from ..learning.items import PrimitiveEffect
from ..learning.params import LearningParams
from ..learning.situation import Situation, outcome, usefulness
from .learning import LearningPart


class ActingPart:
    """Plays the episodes about the imitator with a policy built from what was learned at their start; with
    `learn`, what it did and what followed become its own experience (the practice: docs/acting.md)."""

    def __init__(self, effects: Mapping[str, PrimitiveEffect], acting: ActingParams, repertoire: Repertoire,
                 learning: LearningPart | None, *, max_pose_age: float = 0.2, settle: float = 0.0,
                 robot: str = "", emit: Callable[[Message], None] | None = None,
                 count: Callable[[str], None] | None = None, radius: float = 0.075, learn: bool = False) -> None:
        self.effects = dict(effects)
        self.acting = acting
        self.repertoire = repertoire
        self.learning = learning
        self.max_pose_age = max_pose_age
        self.settle = settle
        self.radius = radius
        self.learn = learn and learning is not None
        self.own: Situation | None = None  # my latest vision pose (no ball: that is the brain's tracker's)
        self.playing = False
        self.episode_start = -math.inf
        self.busy_until = -math.inf
        self.policy: Any = None
        self.executor = Executor(acting)
        self.decisions = 0
        self.executed = 0
        self.departures = {"robot": 0, "ball": 0}
        self.last_choice: Choice | None = None
        self.waiting = ""  # why the last control pass executed nothing while playing ("busy", "no_fresh_pose")
        self._episodes = 0
        self.robot = robot
        self.episode = -1
        self._emit = emit
        self._count = count
        self._open: tuple[Choice, Situation] | None = None  # the running item's decision and where it was taken
        self._step: tuple[str, Situation] | None = None  # the running primitive and where it started
        self._items: list[EpisodeItem] = []  # this episode's own items (practice), in order
        self._pieces: list[EpisodeItem] = []  # ... and its own primitive pieces
        self._last_item = ""

    def on_own_pose(self, t: float, x: float, y: float, theta: float) -> None:
        if self.own is None or t > self.own.t:
            self.own = Situation(x, y, theta, None, t=t)

    def start(self, event: EpisodeEvent) -> None:
        """An episode about the imitator starts: build the policy from everything learned so far."""
        self.playing = True
        self.episode = event.episode
        self.episode_start = event.t
        self.busy_until = -math.inf
        self.executor = Executor(self.acting)
        self._episodes += 1
        self._items, self._pieces, self._last_item, self._step = [], [], "", None
        seed = (event.seed * 7919 + self._episodes) & 0xFFFFFFFF
        if self.learning is not None:
            self.policy = self.learning.policy(self.repertoire, self.acting, seed, radius=self.radius)
        else:
            self.policy = build_policy(None, ExperienceMemory(self.acting), self.effects, "primitives_only",
                                       self.acting, LearningParams(), seed=seed, radius=self.radius)

    def stop(self, event: EpisodeEvent | None = None) -> None:
        """The episode ended (`event`: how, when the referee said): the running item closes and, learning,
        what was done becomes experience, a goal credited to the item that scored it."""
        if self.playing and self.own is not None:
            here = Situation(self.own.x, self.own.y, self.own.theta, None, t=self.own.t)
            self._end_step(here)
            self._close(here, "stopped")
        if self.playing and self.learn:
            self._commit(event)
        self.playing = False
        self.executor.abandon()

    def control(self, now: float, ball: tuple[float, ...] | None) -> list[str]:
        """The primitive to execute now, if the imitator plays, the last one ended and vision saw it since.
        `ball`: the tracked ball (x, y, seconds unseen), or None."""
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
        view = Situation(own.x, own.y, own.theta, (ball[0], ball[1]) if ball is not None else None, t=now,
                         ball_age=float(ball[2]) if ball is not None and len(ball) > 2 else 0.0)
        self._end_step(view)
        name, why = self.executor.next_primitive(view)
        if why in self.departures:
            self.departures[why] += 1
            if why == "robot" and self.last_choice is not None:
                self.policy.failed(self.last_choice.option)
        if name is None:
            self._close(view, why or "done")
            choice = self.policy.choose(view)
            self.last_choice = choice
            self.decisions += 1
            self._open = (choice, view)
            if self._count is not None:
                kind = "behaviour" if len(choice.option.primitives) > 1 else "primitive"
                self._count(f"acting/path/{choice.path}")
                self._count(f"acting/kind/{kind}")
            self.executor.begin(choice, view)
            name, _ = self.executor.next_primitive(view)
        if name is not None:
            self._step = (name, view)
        return [name] if name is not None else []

    def _end_step(self, now: Situation) -> None:
        """The primitive that ran since the last control pass ended here: one piece of own experience."""
        if self._step is None or not self.learn:
            self._step = None
            return
        name, start = self._step
        self._step = None
        self._pieces.append(self._own_item((name,), name, "", start, now))

    def _own_item(self, primitives: tuple[str, ...], item: str, previous: str, start: Situation,
                  end: Situation) -> EpisodeItem:
        c, s = math.cos(start.theta), math.sin(start.theta)
        dx, dy = end.x - start.x, end.y - start.y
        assert self.learning is not None
        params = self.learning.params
        # the ball at the end is the next decision's: a piece ending unseen keeps the start's estimate
        after = end if end.ball is not None else dataclasses.replace(end, ball=start.ball, ball_age=start.ball_age)
        u = usefulness(outcome(start, after, field=self.learning.field), params)
        shift = (0.0, 0.0)
        if start.ball is not None and after.ball is not None:
            bx, by = after.ball[0] - start.ball[0], after.ball[1] - start.ball[1]
            shift = (c * bx + s * by, -s * bx + c * by)
        feats = situation_features(start.x, start.y, start.theta, start.ball, self.learning.field)
        return EpisodeItem(primitives, feats, start.t, max(end.t - start.t, 1e-3), u, shift, item, previous,
                           start.state(), after.state(), (c * dx + s * dy, -s * dx + c * dy,
                                                          wrap_angle(end.theta - start.theta)))

    def _commit(self, event: EpisodeEvent | None) -> None:
        """This episode's own items and pieces into the memory and the main model (practice)."""
        assert self.learning is not None
        params = self.learning.params
        if event is not None and event.event in ("goal", "own_goal") and self._items:
            bonus = params.goal_value if event.event == "goal" else -params.own_goal_value
            self._items[-1] = dataclasses.replace(self._items[-1], usefulness=self._items[-1].usefulness + bonus)
        memory = self.learning.memory
        if self._pieces:
            memory.add_episode("self", self._pieces)
        if self._items:
            memory.add_episode("self", self._items, stream=True)
            for it in self._items:
                self.learning.learner.practised(it.previous, it.item, it.primitives, it.usefulness)
        self._items, self._pieces = [], []

    def _close(self, now: Situation, ended: str) -> None:
        """The running item ended: its decision, with what vision showed since, goes out (and, learning, it is
        an item of the imitator's own stream)."""
        if self._open is None:
            return
        choice, start = self._open
        self._open = None
        item = choice.item or choice.option.name
        if self.learn:
            self._items.append(self._own_item(choice.option.primitives, item, self._last_item, start, now))
        self._last_item = item
        executed = getattr(self.policy, "executed", None)
        if callable(executed):
            executed(item)
        if self._count is not None and ended in ("robot", "ball"):
            self._count(f"acting/departed/{ended}")
        if self._emit is None:
            return
        c, s = math.cos(start.theta), math.sin(start.theta)
        dx, dy = now.x - start.x, now.y - start.y
        option = choice.option
        self._emit(Decision(
            t=start.t, imitator=self.robot, episode=self.episode, item=option.name, primitives=list(option.primitives),
            behaviour=len(option.primitives) > 1, path=choice.path, score=choice.gain,
            candidates=[DecisionCandidate(n, v) for n, v in choice.scores], features=list(choice.features),
            pose=[start.x, start.y, start.theta], ball=list(start.ball) if start.ball is not None else [],
            predicted=list(option.change), actual=[c * dx + s * dy, -s * dx + c * dy, wrap_angle(now.theta - start.theta)],
            ended=ended, t_end=now.t, model=choice.model))

    def executed_primitive(self, t_end: float) -> None:
        self.executed += 1
        self.busy_until = t_end + self.settle

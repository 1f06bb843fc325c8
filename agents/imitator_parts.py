"""The imitator brain's learning and acting parts: the learner and the policy wired to the brain's inputs.

:class:`LearningPart` hears every recognised piece of every demonstrator
(with the situation vision showed at its start and end), feeds the learner
(agents/learning/), publishes what each demonstrator's model predicts it does
next and every learning preference, and, at each episode's end, turns the
items it parsed into experiences for acting.

:class:`ActingPart` plays an episode about the imitator with what was learned
(agents/acting/): at every decision it builds nothing new, it asks the policy
for an item of the repertoire and runs it primitive by primitive, from the
imitator's own vision pose and the ball only.

Both are pure: the brain calls them, they return values and queue messages
through the brain.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Mapping

from ..runtime.geometry import DEFAULT_FIELD, FieldSpec
from ..runtime.messages import EpisodeEvent, LearningPreference, Prediction
from .acting.policy import ActingParams, Choice, EpisodeItem, Executor, ExperienceMemory, Policy, View, mirror_map
from .acting.repertoire import Repertoire, build_policy, episode_items, piece_experience
from .learning.items import PrimitiveEffect
from .learning.learner import ItemSeen, Learner, Piece as LearnerPiece
from .learning.params import LearningParams
from .learning.situation import Situation as LearnerSituation
from .recognition.recognizer import PrimitiveRecognizer

if TYPE_CHECKING:
    from .imitator_brain import ImitatorBrain, Piece

log = logging.getLogger("protege.imitator")

#: Referee events the learner is told about (the others do not end or start a demonstrator's stream).
LEARNER_EVENTS = ("goal", "own_goal", "timeout", "reset", "start")


def effects_from(recognizer: PrimitiveRecognizer) -> dict[str, PrimitiveEffect]:
    """What each of the imitator's primitives does, as self-observation measured it."""
    return {name: PrimitiveEffect(name, tuple(s.mean_change), float(s.mean_seconds))
            for name, s in recognizer.summaries.items()}


def _learner_situation(pose, ball) -> LearnerSituation | None:
    if pose is None:
        return None
    return LearnerSituation(pose.x, pose.y, pose.theta, ball)


class LearningPart:
    """The learner and the experience memory, fed from the brain (a :class:`PieceListener`)."""

    def __init__(self, effects: Mapping[str, PrimitiveEffect], demonstrators, params: LearningParams,
                 acting: ActingParams, field_spec: FieldSpec = DEFAULT_FIELD, *, learner: Learner | None = None,
                 memory: ExperienceMemory | None = None) -> None:
        self.effects = dict(effects)
        self.params = params
        self.field = field_spec
        self.learner = learner if learner is not None else Learner(effects, sorted(demonstrators), params,
                                                                   field_spec)
        self.memory = memory if memory is not None else ExperienceMemory(
            acting, mirror_map({n: (e.change, e.duration) for n, e in effects.items()}) if acting.mirror else None)
        self.episode_items: dict[str, list[ItemSeen]] = {}  # demonstrator -> items of its running episode
        self.episode_pieces: dict[str, list[EpisodeItem]] = {}  # demonstrator -> its primitive pieces, likewise
        self.items = 0  # items the learner parsed
        self.refused = 0  # pieces the learner refused (non-finite, unknown label)
        self.lp_history: list[tuple[float, dict[str, float]]] = []

    # ------------------------------------------------------------ inputs
    def on_piece(self, piece: "Piece", brain: "ImitatorBrain") -> None:
        seg = piece.segment
        before = _learner_situation(piece.start.pose, piece.start.ball)
        after = _learner_situation(piece.end.pose, piece.end.ball)
        try:
            lp_piece = LearnerPiece(seg.label, seg.start_t, seg.end_t, (seg.dx, seg.dy, seg.dtheta), before, after)
            seen = self.learner.observe(piece.demonstrator, lp_piece)
            if seg.label in self.effects and before is not None:
                self.episode_pieces.setdefault(piece.demonstrator, []).append(
                    piece_experience(lp_piece, self.params, self.field))
        except ValueError as exc:
            self.refused += 1
            brain.counters.add("learning/refused")
            if self.refused == 1:
                log.warning("the learner refused a piece of %s: %s", piece.demonstrator, exc)
            return
        self._took(piece.demonstrator, seen, brain)

    def on_episode(self, event: EpisodeEvent, brain: "ImitatorBrain") -> None:
        """After the recognition flushed: tell the learner, and close the episode's experiences."""
        if event.event not in LEARNER_EVENTS:
            return
        demos = [event.robot] if event.robot in brain.demonstrators else sorted(brain.demonstrators)
        for d in demos:
            self._took(d, self.learner.referee(d, event.event), brain)
            if event.event in ("goal", "own_goal"):
                self._credit_last_piece(d, event.event == "goal")
            if event.event in ("goal", "own_goal", "timeout", "reset"):
                self.close_episode(d)

    def _credit_last_piece(self, demonstrator: str, goal: bool) -> None:
        """The referee's goal (or own goal) counts for the piece that ended the episode, as for its item."""
        pieces = self.episode_pieces.get(demonstrator)
        if pieces:
            bonus = self.params.goal_value if goal else -self.params.own_goal_value
            pieces[-1] = dataclasses.replace(pieces[-1], usefulness=pieces[-1].usefulness + bonus)

    def close_episode(self, demonstrator: str) -> int:
        """The demonstrator's episode ended: what it did becomes experiences (their returns are now known).

        Every primitive piece is an experience in the situation it started in (the demonstrator's choices at
        the finest grain); every item of more than one primitive (a behaviour) is one too, at its start.
        """
        pieces = self.episode_pieces.pop(demonstrator, [])
        items = [s for s in self.episode_items.pop(demonstrator, []) if len(s.primitives) > 1]
        n = self.memory.add_episode(demonstrator, pieces) if pieces else 0
        if items:
            n += self.memory.add_episode(demonstrator, episode_items(items, self.params, self.field))
        return n

    def finish(self, brain: "ImitatorBrain") -> None:
        for d in sorted(brain.demonstrators):
            self._took(d, self.learner.flush(d), brain)
            self.close_episode(d)

    # ------------------------------------------------------------ outputs
    def _took(self, demonstrator: str, seen: list[ItemSeen], brain: "ImitatorBrain") -> None:
        if not seen:
            return
        items = self.episode_items.setdefault(demonstrator, [])
        for s in seen:
            if s.amends and items and items[-1].start_t == s.start_t:
                items[-1] = s  # the referee's credit added to the item just seen
                continue
            items.append(s)
            self.items += 1
            brain.counters.add(f"learning/items/{demonstrator}")
            if s.right is not None:
                brain.counters.add(f"learning/{'right' if s.right else 'wrong'}/{demonstrator}")
        t = brain.now
        pred = self.learner.prediction(demonstrator)
        if pred is not None:
            brain.emit(Prediction(t=t, imitator=brain.robot, demonstrator=demonstrator, item=pred[0],
                                  confidence=float(pred[1])))
        lp = {d: round(float(v), 6) for d, v in sorted(self.learner.lp.items())}
        brain.emit(LearningPreference(t=t, imitator=brain.robot, lp=lp))
        self.lp_history.append((t, lp))

    def policy(self, repertoire: Repertoire, acting: ActingParams, seed: int = 0) -> Policy:
        return build_policy(self.learner, self.memory, self.effects, repertoire, acting, self.params,
                            field_spec=self.field, seed=seed)


@dataclass
class OwnView:
    """The imitator's own latest vision pose (sim time), for acting."""

    t: float = -math.inf
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0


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
        self.own = OwnView()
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
        if t > self.own.t:
            self.own = OwnView(t, x, y, theta)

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
        if own.t < self.episode_start - 1e-9 or now - own.t > self.max_pose_age:
            self.waiting = "no_fresh_pose"  # no fresh pose of myself since the placement: wait for vision
            return []
        view = View(own.x, own.y, own.theta, ball)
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

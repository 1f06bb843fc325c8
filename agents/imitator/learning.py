"""The imitator's learning part: the learner and the experience memory, fed every recognised piece.

:class:`LearningPart` hears every recognised piece of every demonstrator (with the situation vision showed
at its start and end), feeds the learner (agents/learning/), publishes what each demonstrator's model
predicts it does next and every learning preference, and, at each episode's end, turns the items it parsed
into experiences for acting. Pure: it returns values and queues messages through its :class:`~.host.Host`.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Mapping

from ...runtime.geometry import DEFAULT_FIELD, FieldSpec
from ...runtime.messages import EpisodeEvent, LearningPreference, Prediction
from ..acting.policy import ActingParams, EpisodeItem, ExperienceMemory, mirror_map
from ..acting.repertoire import Repertoire, build_policy, episode_items, piece_experience
from ..learning.items import PrimitiveEffect
from ..learning.learner import ItemSeen, Learner, Piece
from ..learning.params import LearningParams
from ..recognition.recognizer import PrimitiveRecognizer
from .host import Host

log = logging.getLogger("protege.imitator")

#: Referee events the learner is told about (the others do not end or start a demonstrator's stream).
LEARNER_EVENTS = ("goal", "own_goal", "timeout", "reset", "start")


def effects_from(recognizer: PrimitiveRecognizer) -> dict[str, PrimitiveEffect]:
    """What each of the imitator's primitives does, as self-observation measured it."""
    return {name: PrimitiveEffect(name, tuple(s.mean_change), float(s.mean_seconds))
            for name, s in recognizer.summaries.items()}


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
    def on_piece(self, demonstrator: str, piece: Piece, host: Host) -> None:
        try:
            seen = self.learner.observe(demonstrator, piece)
            if piece.label in self.effects and piece.before is not None:
                self.episode_pieces.setdefault(demonstrator, []).append(
                    piece_experience(piece, self.params, self.field))
        except ValueError as exc:
            self.refused += 1
            host.counters.add("learning/refused")
            if self.refused == 1:
                log.warning("the learner refused a piece of %s: %s", demonstrator, exc)
            return
        self._took(demonstrator, seen, host)

    def on_episode(self, event: EpisodeEvent, host: Host) -> None:
        """After the recognition flushed: tell the learner, and close the episode's experiences."""
        if event.event not in LEARNER_EVENTS:
            return
        demos = [event.robot] if event.robot in host.demonstrators else sorted(host.demonstrators)
        for d in demos:
            self._took(d, self.learner.referee(d, event.event), host)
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
        stream = episode_items(self.episode_items.pop(demonstrator, []), self.params, self.field)
        n = self.memory.add_episode(demonstrator, pieces) if pieces else 0
        behaviours = [s for s in stream if len(s.primitives) > 1]
        if behaviours:
            n += self.memory.add_episode(demonstrator, behaviours)
        if stream:
            self.memory.add_episode(demonstrator, stream, stream=True)
        return n

    def finish(self, host: Host) -> None:
        for d in sorted(host.demonstrators):
            self._took(d, self.learner.flush(d), host)
            self.close_episode(d)

    # ------------------------------------------------------------ outputs
    def _took(self, demonstrator: str, seen: list[ItemSeen], host: Host) -> None:
        if not seen:
            return
        items = self.episode_items.setdefault(demonstrator, [])
        for s in seen:
            if s.amends and items and items[-1].start_t == s.start_t:
                items[-1] = s  # the referee's credit added to the item just seen
                continue
            items.append(s)
            self.items += 1
            host.counters.add(f"learning/items/{demonstrator}")
            if s.right is not None:
                host.counters.add(f"learning/{'right' if s.right else 'wrong'}/{demonstrator}")
        t = host.now
        pred = self.learner.prediction(demonstrator)
        if pred is not None:
            host.emit(Prediction(t=t, imitator=host.robot, demonstrator=demonstrator, item=pred[0],
                                  confidence=float(pred[1])))
        lp = {d: round(float(v), 6) for d, v in sorted(self.learner.lp.items())}
        host.emit(LearningPreference(t=t, imitator=host.robot, lp=lp))
        self.lp_history.append((t, lp))

    def policy(self, repertoire: Repertoire, acting: ActingParams, seed: int = 0, radius: float = 0.075):
        return build_policy(self.learner, self.memory, self.effects, repertoire, acting, self.params,
                            field_spec=self.field, seed=seed, radius=radius)

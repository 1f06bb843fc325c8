"""From what the learner holds to what the policy can choose: options, experiences, weights.

The learner (agents/learning/) parses each demonstrator's stream into items
and ranks the demonstrators; the policy (agents/acting/policy.py) needs
executable options with predicted effects, experiences of those options in
situations, and a trust weight per demonstrator. This module is the one place
that translates, so the imitator node, the in-process runner and the
baselines build their policies the same way.

Repertoires:

* ``learned``: the primitives, plus the main model's behaviours (the
  imitator's own, and with ``use_candidates`` those in the candidate buffer);
  experiences weighted by each demonstrator's learning preference (the
  ``pooled`` baseline is this, from a learner that trusts everyone alike:
  experiment/learners.py);
* ``primitives_only``: the primitives and nothing learned (the ablation).
"""

from __future__ import annotations

import math
from typing import Literal, Mapping, Sequence

import numpy as np

from ...runtime.geometry import DEFAULT_FIELD, FieldSpec
from ..learning.items import PrimitiveEffect, behaviour_name
from ..learning.learner import ItemSeen, Learner, Piece
from ..learning.params import LearningParams
from ..learning.situation import Situation, outcome, usefulness
from .policy import (
    ActingParams, EpisodeItem, Experience, ExperienceMemory, Option, Policy, make_option, situation_features,
)
from .predictive import PredictivePolicy, Seen, candidates_for

Repertoire = Literal["learned", "primitives_only"]
REPERTOIRES: tuple[str, ...] = ("learned", "primitives_only")


def effects_table(effects: Mapping[str, PrimitiveEffect]) -> dict[str, tuple[tuple[float, float, float], float]]:
    return {n: (e.change, e.duration) for n, e in effects.items()}


def options_for(learner: Learner | None, effects: Mapping[str, PrimitiveEffect], repertoire: Repertoire,
                params: ActingParams = ActingParams(), *, use_candidates: bool = True) -> list[Option]:
    """The options of a repertoire: every primitive, then behaviours (parameterized ones at k = 2..max_repeat)."""
    table = effects_table(effects)
    opts = [make_option(n, (n,), table) for n in effects]
    if learner is None or repertoire == "primitives_only":
        return opts
    behaviours = [b for b in learner.main_repertoire() if use_candidates or not b.candidate]
    names = {o.primitives for o in opts}
    for b in behaviours:
        ks = range(2, params.max_repeat + 1) if b.repeat else (1,)
        for k in ks:
            prims = b.primitives(k)
            if prims in names or any(p not in table for p in prims):
                continue
            names.add(prims)
            opts.append(make_option(b.name if not b.repeat else b.name.replace(" x k", f" x{k}"), prims, table))
    return opts


def _experience(primitives: tuple[str, ...], before: Situation | None, after: Situation | None, start_t: float,
                end_t: float, useful: float, field_spec: FieldSpec, *, item: str = "", previous: str = "",
                change: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> EpisodeItem:
    feats = None if before is None else situation_features(before.x, before.y, before.theta, before.ball, field_spec)
    shift = (0.0, 0.0)
    if before is not None and after is not None and before.ball is not None and after.ball is not None:
        dx, dy = after.ball[0] - before.ball[0], after.ball[1] - before.ball[1]
        c, sn = math.cos(before.theta), math.sin(before.theta)
        shift = (c * dx + sn * dy, -sn * dx + c * dy)
    return EpisodeItem(primitives, feats, start_t, max(end_t - start_t, 1e-3), useful, shift, item or
                       behaviour_name(primitives, False), previous,
                       before.state() if before is not None else (), after.state() if after is not None else (),
                       tuple(float(v) for v in change))  # type: ignore[arg-type]


def episode_items(seen: Sequence[ItemSeen], learning: LearningParams,
                  field_spec: FieldSpec = DEFAULT_FIELD) -> list[EpisodeItem]:
    """One demonstrator's items of one episode as the experience memory takes them (each with the item before it)."""
    return [_experience(tuple(s.primitives), s.before, s.after, s.start_t, s.end_t, usefulness(s.outcome, learning),
                        field_spec, item=s.item, previous=seen[i - 1].item if i else "", change=s.change)
            for i, s in enumerate(seen)]


def piece_experience(piece: Piece, learning: LearningParams, field_spec: FieldSpec = DEFAULT_FIELD, *,
                     previous: str = "") -> EpisodeItem:
    """One recognised primitive piece of a demonstrator as an experience (no referee credit: goals come with
    the item the learner credits)."""
    o = outcome(piece.before, piece.after, field=field_spec)
    return _experience((piece.label,), piece.before, piece.after, piece.start_t, piece.end_t,
                       usefulness(o, learning), field_spec, item=piece.label, previous=previous, change=piece.change)


def usefulness_of_moves(learning: LearningParams):
    """The paper's criteria as the policy scores a predicted move (arrays of distance changes, no referee)."""
    def score(d_ball_goal: np.ndarray, d_robot_ball: np.ndarray) -> np.ndarray:
        return -learning.ball_weight * np.asarray(d_ball_goal) - learning.robot_weight * np.asarray(d_robot_ball)
    return score


def _seen(e: Experience) -> Seen:
    return Seen(e.demonstrator, e.item or behaviour_name(e.primitives, False), e.previous, tuple(e.primitives),
                tuple(e.situation), tuple(e.after), tuple(e.change), e.duration, e.ret)  # type: ignore[arg-type]


def build_predictive(learner: Learner | None, memory: ExperienceMemory, effects: Mapping[str, PrimitiveEffect],
                     repertoire: Repertoire, acting: ActingParams, learning: LearningParams, *,
                     field_spec: FieldSpec = DEFAULT_FIELD, seed: int = 0, use_candidates: bool = True,
                     radius: float = 0.075) -> PredictivePolicy:
    """The predictive policy (agents/acting/predictive.py): every item of the repertoire a candidate (a
    parameterized behaviour at k = 1 .. max_repeat: the policy takes the k its effect likes best), what was
    seen (the item streams, the primitive pieces) to learn from, trusted by LP (the imitator's own by
    ``self_weight``)."""
    table = effects_table(effects)
    items: list[tuple[str, list[tuple[str, tuple[str, ...]]]]] = [(n, [(n, (n,))]) for n in effects]
    if learner is not None and repertoire != "primitives_only" and acting.behaviours:
        for b in learner.main_repertoire():
            if b.candidate and not use_candidates:
                continue
            ks = range(1 if b.head else 2, acting.max_repeat + 1) if b.repeat else (1,)
            variants = [(b.name.replace(" x k", f" x{k}") if b.repeat else b.name, b.primitives(k)) for k in ks]
            variants = [(label, prims) for label, prims in variants if all(q in table for q in prims)]
            if variants:
                items.append((b.name, variants))
    lp = dict(learner.lp) if learner is not None else {}
    experience = repertoire != "primitives_only"
    stream = [_seen(e) for e in memory.stream if experience or e.demonstrator == "self"]
    pieces = [_seen(e) for e in memory.experiences if len(e.primitives) == 1 and (experience or
                                                                                   e.demonstrator == "self")]
    return PredictivePolicy(candidates_for(items, table), table, stream, lp, acting, radius=radius, pieces=pieces,
                            field_spec=field_spec, usefulness=(learning.ball_weight, learning.robot_weight,
                                                               learning.goal_value, learning.own_goal_value),
                            rng=np.random.default_rng(seed))


def build_policy(learner: Learner | None, memory: ExperienceMemory, effects: Mapping[str, PrimitiveEffect],
                 repertoire: Repertoire, acting: ActingParams, learning: LearningParams, *,
                 field_spec: FieldSpec = DEFAULT_FIELD, seed: int = 0, use_candidates: bool = True,
                 radius: float = 0.075) -> Policy | PredictivePolicy:
    """The policy for a repertoire, from the learner and the experiences gathered so far (acting.policy: the
    predictive rule, or the awknn baseline)."""
    if repertoire not in REPERTOIRES:
        raise ValueError(f"unknown repertoire {repertoire!r}; use one of {', '.join(REPERTOIRES)}")
    if acting.policy == "predictive":
        return build_predictive(learner, memory, effects, repertoire, acting, learning, field_spec=field_spec,
                                seed=seed, use_candidates=use_candidates, radius=radius)
    opts = options_for(learner, effects, repertoire, acting, use_candidates=use_candidates)
    if repertoire == "primitives_only":
        return Policy(opts, usefulness_of_moves(learning), params=acting, field_spec=field_spec,
                      rng=np.random.default_rng(seed))  # an empty memory: nothing learned
    weights = dict(learner.lp if learner is not None else {})
    return Policy(opts, usefulness_of_moves(learning), memory=memory, weights=weights, params=acting,
                  field_spec=field_spec, rng=np.random.default_rng(seed))

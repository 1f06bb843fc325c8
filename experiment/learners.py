"""Learners the baselines need, made from what the demonstrations showed: the recorded streams replayed.

The imitator learned online while it watched; a baseline that learns differently (``pooled``: every LP fixed
at 1, no comparison — combining without comparing, the paper's foil) must learn from *the same streams*, not
from other episodes. :func:`replay_learning` feeds a fresh :class:`~protege.agents.imitator.learning.LearningPart`
exactly what the watching brain fed its own: each demonstration's recognised pieces, in the order they were
published, with the situation vision showed at each piece's start and end, between the referee's start and
outcome. With the imitator's own settings it reproduces the imitator's learning (tests/test_learners.py).
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from typing import Iterable, Mapping, Sequence

import numpy as np

from ..agents.acting.policy import ActingParams
from ..agents.imitator.host import Counts
from ..agents.imitator.learning import LearningPart
from ..agents.learning.items import PrimitiveEffect
from ..agents.learning.learner import Piece
from ..agents.learning.params import LearningParams
from ..agents.learning.situation import Situation
from ..runtime.geometry import FieldSpec
from ..agents.worldview import WorldView
from ..runtime.messages import BallDetection, DetectionFrame, EpisodeEvent, Message, RobotDetection
from .checkpoints import Watched

#: What the pooled baseline changes in the imitator's learning: trust everyone alike, compare nothing.
POOLED = {"lp_fixed": 1.0, "compare": False}


class _Host:
    """The brain as the learning part sees it, for a replay: nothing is published."""

    def __init__(self, demonstrators: Iterable[str]) -> None:
        self.robot = "replay"
        self.now = 0.0
        self.demonstrators = frozenset(demonstrators)
        self.counters = Counts()

    def emit(self, message: Message) -> None:
        pass


def _lookup(rows: np.ndarray, t: float, tolerance: float) -> np.ndarray | None:
    """The row of a time-sorted (n, k) array [t, ...] nearest to `t` within `tolerance`."""
    if rows.shape[0] == 0:
        return None
    times = rows[:, 0]
    i = bisect.bisect_left(times.tolist(), t)
    best = None
    for j in (i - 1, i):
        if 0 <= j < len(times) and abs(times[j] - t) <= tolerance + 1e-9:
            if best is None or abs(times[j] - t) < abs(times[best] - t):
                best = j
    return None if best is None else rows[best]


def _situation(poses: np.ndarray, ball: np.ndarray, t: float, tolerance: float) -> Situation | None:
    p = _lookup(poses, t, tolerance)
    if p is None:
        return None
    b = _lookup(ball, t, tolerance)
    return Situation(float(p[1]), float(p[2]), float(p[3]), (float(b[1]), float(b[2])) if b is not None else None,
                     t=t, ball_age=float(b[3]) if b is not None else 0.0)


def tracked_ball(w: Watched, field_spec: FieldSpec) -> np.ndarray:
    """What the watching brain's one tracker made of the episode's frames: rows [t, x, y, unseen_s], the ball
    followed while a demonstrator hid it (agents/worldview.py), as its situations use it."""
    times = sorted({float(t) for rows in w.poses.values() for t in rows[:, 0]} | {float(t) for t in w.ball[:, 0]})
    poses = {d: {float(r[0]): r for r in rows} for d, rows in w.poses.items()}
    balls = {float(r[0]): r for r in w.ball}
    view = WorldView(field_spec)
    out = []
    for seq, t in enumerate(times):
        robots = [RobotDetection(d, 0, float(r[1]), float(r[2]), float(r[3]), 1.0, 0.0, 0.0)
                  for d, rows in poses.items() if (r := rows.get(t)) is not None]
        b = balls.get(t)
        frame = DetectionFrame(seq, t, t, "", robots, [] if b is None else [BallDetection(float(b[1]), float(b[2]), 1.0)])
        view.update_detections(frame)
        est = view.ball_estimate(t, hold=math.inf)
        if est is not None:
            out.append((t, *est))
    return np.asarray(out, dtype=float).reshape(-1, 4)


def replay_learning(watched: Sequence[Watched], effects: Mapping[str, PrimitiveEffect],
                    demonstrators: Sequence[str], learning: LearningParams, acting: ActingParams,
                    field_spec: FieldSpec, *, frame_period: float = 1.0 / 30.0) -> LearningPart:
    """A fresh learning part fed the recorded demonstrations (see the module docstring)."""
    part = LearningPart(effects, demonstrators, learning, acting, field_spec)
    host = _Host(demonstrators)
    tol = 0.51 * frame_period
    for episode, w in enumerate(watched):
        pieces = sorted(((p.t, d, p) for d, ps in w.pieces.items() for p in ps), key=lambda x: (x[0], x[2].end_t))
        t0 = min((p.start_t for _, _, p in pieces), default=0.0)
        part.on_episode(EpisodeEvent(episode, "start", t0, seed=w.seed, robot=w.robot), host)
        t_end = t0
        ball = tracked_ball(w, field_spec)
        for _, d, rec in pieces:
            poses = w.poses.get(d, np.zeros((0, 4)))
            try:
                piece = Piece(rec.label, rec.start_t, rec.end_t, (rec.dx, rec.dy, rec.dtheta),
                              _situation(poses, ball, rec.start_t, tol), _situation(poses, ball, rec.end_t, tol))
            except ValueError:
                continue  # the live brain refused it too
            part.on_piece(d, piece, host)
            t_end = max(t_end, rec.end_t)
        part.on_episode(EpisodeEvent(episode, w.outcome, t_end, seed=w.seed, robot=w.robot), host)
    part.finish(host)
    return part


def pooled_params(learning: LearningParams) -> LearningParams:
    """The imitator's learning settings, but combining without comparing."""
    return dataclasses.replace(learning, **POOLED)

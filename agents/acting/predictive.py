"""The imitator's decision rule: act on what its models predict (docs/acting.md, "Deciding by prediction").

At every decision, in the situation vision shows (its own pose, the tracked ball and how long it has been
unseen, what it did last):

1. **every item of the repertoire** (each primitive, each behaviour, a parameterized behaviour at every k) is
   rolled out on the imitator's own model: its self-observed primitives composed, the ball moved by the
   response to contact learned from every piece seen near it (:class:`ContactModel`), the walls and the goals'
   nets stopping both. Its predicted usefulness is the paper's (the ball toward the goal, the robot toward the
   ball, a goal, an own goal);
2. **where it ends** is worth what the approach map says (agents/acting/approach.py): value iteration on those
   same learned models over the robot's place relative to the ball and the goal, so a place is worth the best
   the models predict can be done from there, and a robot on the wrong side of the ball goes around it;
3. **every forward model predicts** what follows the last executed item *in this situation*: the main model
   and each demonstrator's, weighted by learning preference (:class:`Predictions`: per model, one row of
   next-item confidences per (last item, situation code), the situation coded by a codebook learned from every
   situation an item was seen to start in, as the primitives use a codebook of motions);
4. each item scores ``(usefulness + discounted end value - value here) / its duration`` (usefulness per unit
   of time) at the k that scores best, plus ``prediction_weight`` x its predicted share (an item predicted to
   lose value gets no share: a predicted habit does not take it); the best runs as a
   closed-loop option, primitive by primitive, until it ends or the robot or the ball leaves its rollout.

Nothing here knows soccer strategy: what is worth doing comes from the usefulness criteria and the models
learned by watching (the ball's response, the behaviours, the predictions) and by self-observation (the
primitives' effects). Pure: no zenoh, no clock, no files.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ...runtime.geometry import DEFAULT_FIELD, FieldSpec
from ..learning.situation import Situation
from ..recognition.vq import VQParams, train_codebook
from .approach import ApproachMap, ApproachParams
from .policy import ActingParams, Choice, Option, make_option

#: The feature columns of a situation (situation_features), and those that are angles.
FEATURES: tuple[str, ...] = ("edge_range", "bearing", "alignment", "ball_goal", "ball_side_wall", "ball_end_wall",
                             "robot_wall", "unseen")
ANGLES: tuple[int, ...] = (1, 2)
#: Scale of each feature in the codebook's space (one unit of each is about as different a situation).
SCALES = np.array([0.08, 0.5, 0.5, 0.6, 0.15, 0.25, 0.15, 1.0])

Effects = Mapping[str, tuple[tuple[float, float, float], float]]


def situation_features(states: np.ndarray, radius: np.ndarray | float, field: FieldSpec = DEFAULT_FIELD,
                       unseen_cap: float = 3.0) -> np.ndarray:
    """Rows [x, y, theta, ball_x, ball_y, unseen_s] as :data:`FEATURES` (NaN rows without a ball estimate).

    Ranges are from the body's edge (`radius`, per row or one for all) to the ball's, so bodies of any size
    share what contact means; wall distances are of the ball's centre and of the robot's edge.
    """
    s = np.asarray(states, dtype=float).reshape(-1, 6)
    r = np.broadcast_to(np.asarray(radius, dtype=float), (s.shape[0],))
    x, y, th, bx, by, age = (s[:, i] for i in range(6))
    rx, ry = bx - x, by - y
    to_ball = np.arctan2(ry, rx)
    gx, gy = field.half_length - bx, -by
    return np.stack([
        np.hypot(rx, ry) - r - field.ball_radius,
        _wrap(to_ball - th),
        _wrap(np.arctan2(gy, gx) - to_ball),
        np.hypot(gx, gy),
        field.half_width - np.abs(by),
        field.half_length - np.abs(bx),
        np.minimum(field.half_width - np.abs(y), field.half_length - np.abs(x)) - r,
        np.minimum(np.maximum(age, 0.0), unseen_cap),
    ], axis=1)


def embed(features: np.ndarray) -> np.ndarray:
    """Features in a Euclidean space for the codebook: scaled, each angle as its scaled (cos, sin)."""
    f = np.asarray(features, dtype=float).reshape(-1, len(FEATURES))
    cols = []
    for j in range(len(FEATURES)):
        if j in ANGLES:
            cols += [np.cos(f[:, j]) / SCALES[j], np.sin(f[:, j]) / SCALES[j]]
        else:
            cols.append(f[:, j] / SCALES[j])
    return np.stack(cols, axis=1)


def walls(x: np.ndarray, y: np.ndarray, margin: float, field: FieldSpec = DEFAULT_FIELD) -> tuple[np.ndarray, np.ndarray]:
    """Positions of a round thing of radius `margin` stopped by the walls; between the posts it may go into
    the goal, up to its net."""
    f = field
    inside = np.abs(y) + margin <= f.goal_width / 2
    reach = np.where(inside, f.half_length + f.goal_depth, f.half_length) - margin
    return np.clip(x, -reach, reach), np.clip(y, -f.half_width + margin, f.half_width - margin)


def goals(bx: np.ndarray, by: np.ndarray, field: FieldSpec = DEFAULT_FIELD) -> tuple[np.ndarray, np.ndarray]:
    """(goal, own goal) for ball positions: the referee's rule, the whole ball past the line between the posts."""
    f = field
    r = f.ball_radius
    inside = np.abs(by) + r <= f.goal_width / 2 + 1e-9
    return inside & (bx - r > f.half_length), inside & (bx + r < -f.half_length)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# ---------------------------------------------------------------- what was seen, as acting reads it


@dataclass(frozen=True)
class Seen:
    """One item someone (a demonstrator, or the imitator in practice) was seen to do, as acting needs it."""

    who: str  # a demonstrator, or "self"
    item: str  # its name in the repertoire
    previous: str  # the item before it in that stream ("" at an episode's start)
    primitives: tuple[str, ...]
    situation: tuple[float, ...]  # [x, y, theta, ball_x, ball_y, unseen_s] at its start (field frame)
    after: tuple[float, ...]  # the same at its end ([] when not seen)
    change: tuple[float, float, float]  # the robot's observed change (its frame at the start)
    duration: float  # s
    ret: float  # discounted usefulness of it and all that followed


# ---------------------------------------------------------------- the ball's response to contact


@dataclass
class ContactModel:
    """How the ball moves when a robot's primitive meets it, learned from every primitive piece seen near it.

    Per primitive, a grid over where the ball was in the robot's frame at the start (ahead of the body's front
    edge, to the side) holds the mean ball displacement (robot frame) per metre the robot travelled: a tank's
    short step and a wheeled robot's long one teach the same response. Cells never seen predict nothing.
    """

    cell: float = 0.02  # m, grid resolution
    ahead: tuple[float, float] = (-0.06, 0.26)  # m, ball ahead of the front edge covered by the grid
    side: float = 0.20  # m, |lateral| covered
    min_samples: int = 2  # a cell answers with at least this many samples

    def __post_init__(self) -> None:
        self.nx = int(round((self.ahead[1] - self.ahead[0]) / self.cell))
        self.ny = int(round(2 * self.side / self.cell))
        self.sums: dict[str, np.ndarray] = {}
        self.counts: dict[str, np.ndarray] = {}

    def _index(self, fwd: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = np.floor((fwd - self.ahead[0]) / self.cell).astype(int)
        j = np.floor((lat + self.side) / self.cell).astype(int)
        ok = (i >= 0) & (i < self.nx) & (j >= 0) & (j < self.ny)
        return np.clip(i, 0, self.nx - 1), np.clip(j, 0, self.ny - 1), ok

    def add(self, primitive: str, fwd: float, lat: float, travel: float, ball_shift: tuple[float, float]) -> None:
        """One piece: the ball `fwd` ahead of the front edge and `lat` aside (its frame), the robot travelled
        `travel` m, the ball moved `ball_shift` (robot frame at the start)."""
        if abs(travel) < 0.003:
            return  # a turn or a stand: no travel to scale by
        i, j, ok = self._index(np.array([fwd]), np.array([lat]))
        if not ok[0]:
            return
        s = self.sums.setdefault(primitive, np.zeros((self.nx, self.ny, 2)))
        c = self.counts.setdefault(primitive, np.zeros((self.nx, self.ny)))
        s[i[0], j[0]] += np.array(ball_shift) / abs(travel)
        c[i[0], j[0]] += 1

    def predict(self, primitive: str, fwd: np.ndarray, lat: np.ndarray, travel: float) -> np.ndarray:
        """Ball displacement (robot frame at the start), (n, 2), for balls at (fwd, lat) when `primitive`
        travels `travel` m."""
        out = np.zeros((len(fwd), 2))
        s, c = self.sums.get(primitive), self.counts.get(primitive)
        if s is None or c is None or abs(travel) < 0.003:
            return out
        i, j, ok = self._index(fwd, lat)
        n = c[i, j]
        use = ok & (n >= self.min_samples)
        out[use] = s[i[use], j[use]] / n[use, None] * abs(travel)
        return out

    @property
    def samples(self) -> int:
        return int(sum(c.sum() for c in self.counts.values()))

    def digest(self) -> bytes:
        """What the model holds, as bytes (the approach map is rebuilt only when these change)."""
        return b"".join(name.encode() + self.sums[name].tobytes() + self.counts[name].tobytes()
                        for name in sorted(self.sums))


def contact_radii(seen: Sequence[Seen], ball_radius: float, default: float, moved: float = 0.01,
                  quantile: float = 0.1) -> dict[str, float]:
    """Each body's radius as vision shows it: the closest a ball it moved came to its centre, less the ball's
    radius (the low `quantile` of those distances; `default` for whoever never moved it)."""
    near: dict[str, list[float]] = {}
    for s in seen:
        if len(s.primitives) != 1 or len(s.after) < 5 or len(s.situation) < 5 or s.situation[3] != s.situation[3]:
            continue
        shift = math.hypot(s.after[3] - s.situation[3], s.after[4] - s.situation[4])
        if shift >= moved:
            near.setdefault(s.who, []).append(math.hypot(s.situation[3] - s.situation[0],
                                                         s.situation[4] - s.situation[1]))
    out = {}
    for who, d in near.items():
        if len(d) >= 5:
            out[who] = max(0.01, float(np.quantile(d, quantile)) - ball_radius)
    return {**{s.who: default for s in seen if s.who not in out}, **out}


def learn_contact(pieces: Sequence[Seen], radii: Mapping[str, float], default_radius: float,
                  field: FieldSpec = DEFAULT_FIELD) -> ContactModel:
    """The contact model from every single-primitive piece seen with the ball at both ends."""
    model = ContactModel()
    for s in pieces:
        if len(s.primitives) != 1 or len(s.after) != 6 or len(s.situation) != 6 \
                or not all(map(math.isfinite, (*s.situation[:5], *s.after[3:5]))):
            continue
        x, y, th, bx, by, _ = s.situation
        c, sn = math.cos(th), math.sin(th)
        fwd = c * (bx - x) + sn * (by - y) - radii.get(s.who, default_radius) - field.ball_radius
        lat = -sn * (bx - x) + c * (by - y)
        dbx, dby = s.after[3] - bx, s.after[4] - by
        model.add(s.primitives[0], fwd, lat, s.change[0], (c * dbx + sn * dby, -sn * dbx + c * dby))
    return model


# ---------------------------------------------------------------- situations and predictions


@dataclass
class SituationCodes:
    """A codebook of situations (LBG, as the recogniser's codebook of motions): what the predictions are
    conditioned on."""

    codebook: object

    def codes(self, features: np.ndarray) -> np.ndarray:
        """Each row's code (-1 without a ball estimate)."""
        f = np.asarray(features, dtype=float).reshape(-1, len(FEATURES))
        out = np.full(f.shape[0], -1)
        ok = np.all(np.isfinite(f), axis=1)
        if ok.any():
            out[ok] = self.codebook.quantize(embed(f[ok]))  # type: ignore[attr-defined]
        return out

    @classmethod
    def fit(cls, features: np.ndarray, codes: int) -> "SituationCodes | None":
        """The codebook of `features` (rows with a ball; None with fewer than two)."""
        ok = np.all(np.isfinite(features), axis=1)
        if ok.sum() < 2:
            return None
        x = embed(features[ok])
        cb, _ = train_codebook(x, VQParams(size=int(min(codes, max(1, ok.sum() // 4)))))
        return cls(cb)


@dataclass
class Predictions:
    """What each forward model predicts follows an item in a situation code: per model, next-item weights per
    (last item, code), from the item streams it learned from (the main model: everyone's, by LP, and the
    imitator's own)."""

    tables: dict[str, dict[tuple[str, int], dict[str, float]]]
    weights: dict[str, float]  # model -> how much its prediction counts (demonstrators: LP; main: main_weight)

    def share(self, last: str, code: int, items: Sequence[str], smoothing: float = 0.5) -> tuple[np.ndarray, str]:
        """Each item's predicted share (models weighted, rows smoothed toward uniform) and the model that
        predicts the most likely item most strongly ("" when no model has a row for `last`)."""
        n = len(items)
        total = np.zeros(n)
        best_model, best = "", -1.0
        wsum = 0.0
        for model, table in self.tables.items():
            w = self.weights.get(model, 0.0)
            if w <= 0:
                continue
            row = table.get((last, code)) or table.get((last, -1))
            if not row:
                continue
            mass = sum(row.values())
            p = np.array([(row.get(i, 0.0) + smoothing / n) / (mass + smoothing) for i in items])
            total += w * p
            wsum += w
            if w * float(p.max()) > best:
                best, best_model = w * float(p.max()), model
        if wsum <= 0:
            return np.full(n, 1.0 / max(1, n)), ""
        return total / wsum, best_model


def build_predictions(seen: Sequence[Seen], codes: np.ndarray, lp: Mapping[str, float], main_weight: float,
                      self_weight: float) -> Predictions:
    """Count, per model, which item followed which in each situation code (and in any code: key -1). A
    demonstrator's own model counts its items alike; the main model counts everyone's by LP and the imitator's
    own by `self_weight`."""
    tables: dict[str, dict[tuple[str, int], dict[str, float]]] = {}
    for s, c in zip(seen, codes):
        who_weight = self_weight if s.who == "self" else lp.get(s.who, 0.5)
        for model, w in ((s.who, 1.0), ("main", who_weight)):
            t = tables.setdefault(model, {})
            for key in ((s.previous, int(c)), (s.previous, -1)):
                row = t.setdefault(key, {})
                row[s.item] = row.get(s.item, 0.0) + w
    weights = {m: float(lp.get(m, 0.0)) for m in tables if m not in ("main", "self")}
    weights["main"] = main_weight
    return Predictions(tables, weights)


# ---------------------------------------------------------------- the policy


@dataclass(frozen=True)
class Candidate:
    """An item of the repertoire at one k, as an option."""

    item: str
    option: Option


class PredictivePolicy:
    """Chooses, in each situation, the item its models predict does best (see the module docstring)."""

    def __init__(self, candidates: Sequence[Candidate], effects: Effects, seen: Sequence[Seen],
                 lp: Mapping[str, float], params: ActingParams, *, radius: float, pieces: Sequence[Seen] = (),
                 field_spec: FieldSpec = DEFAULT_FIELD,
                 usefulness: tuple[float, float, float, float] = (0.8, 0.2, 1.0, 1.0),
                 rng: np.random.Generator | None = None) -> None:
        if not candidates:
            raise ValueError("the policy needs at least one candidate")
        self.params = params
        self.candidates = list(candidates)
        self.effects = dict(effects)
        self.radius = radius
        self.field = field_spec
        self.ball_w, self.robot_w, self.goal_v, self.own_v = usefulness
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._lam = math.log(2.0) / params.value_half_life
        self.last = ""  # the item executed last (what the predictions follow)
        self._penalties: dict[str, int] = {}
        #: whether anything a demonstrator was seen doing went into it (False: primitives_only, own practice at most)
        self.learned = any(s.who != "self" for s in (*seen, *pieces))
        prims = [s for s in pieces if len(s.situation) == 6]
        self.radii = contact_radii(prims, field_spec.ball_radius, default=radius)
        self.radii["self"] = radius
        self.contact = learn_contact(prims, self.radii, radius, field_spec)
        self.approach = ApproachMap.cached(self.effects, self.contact, radius=radius,
                                           ball_radius=field_spec.ball_radius, ball_weight=self.ball_w,
                                           robot_weight=self.robot_w, params=approach_params(params))
        self.situations: SituationCodes | None = None
        self.predictions: Predictions | None = None
        usable = [s for s in seen if len(s.situation) == 6]
        if usable:
            feats = situation_features(np.array([s.situation for s in usable], dtype=float),
                                       np.array([self.radii.get(s.who, radius) for s in usable]), field_spec)
            self.situations = SituationCodes.fit(feats, params.situation_codes)
            if self.situations is not None:
                self.predictions = build_predictions(usable, self.situations.codes(feats), lp, params.main_weight,
                                                     params.self_weight)

    # ------------------------------------------------------------ rollouts
    def rollout(self, view: Situation, candidates: Sequence[Candidate]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each candidate's predicted end state [x, y, theta, bx, by], usefulness, and per-step field-frame
        robot poses and balls ((n, steps, 5), NaN-padded)."""
        n = len(candidates)
        steps = max(len(c.option.primitives) for c in candidates)
        ball = view.ball if view.ball is not None else (math.nan, math.nan)
        st = np.tile(np.array([view.x, view.y, view.theta, ball[0], ball[1]], dtype=float), (n, 1))
        path = np.full((n, steps, 5), np.nan)
        useful = np.zeros(n)
        done = np.zeros(n, dtype=bool)  # a goal ends the rollout
        f = self.field
        hl = f.half_length
        for k in range(steps):
            for name in {c.option.primitives[k] for c in candidates if k < len(c.option.primitives)}:
                rows = np.array([i for i, c in enumerate(candidates)
                                 if k < len(c.option.primitives) and c.option.primitives[k] == name and not done[i]],
                                dtype=int)
                if not len(rows):
                    continue
                (dx, dy, dth), _dur = self.effects[name]
                s = st[rows]
                cth, sth = np.cos(s[:, 2]), np.sin(s[:, 2])
                has_ball = np.isfinite(s[:, 3])
                rel_x = cth * (s[:, 3] - s[:, 0]) + sth * (s[:, 4] - s[:, 1])
                rel_y = -sth * (s[:, 3] - s[:, 0]) + cth * (s[:, 4] - s[:, 1])
                push = self.contact.predict(name, np.where(has_ball, rel_x - self.radius - f.ball_radius, 1e9),
                                            np.where(has_ball, rel_y, 0.0), dx)
                nx, ny = walls(s[:, 0] + cth * dx - sth * dy, s[:, 1] + sth * dx + cth * dy, self.radius, f)
                nbx, nby = walls(s[:, 3] + cth * push[:, 0] - sth * push[:, 1],
                                 s[:, 4] + sth * push[:, 0] + cth * push[:, 1], f.ball_radius, f)
                scored, own = goals(nbx, nby, f)
                was_in, was_own = goals(s[:, 3], s[:, 4], f)  # a goal is the ball crossing the line, not lying past
                scored, own = has_ball & scored & ~was_in, has_ball & own & ~was_own  # it (vision a cm off the post)
                u = np.where(has_ball,
                             -self.ball_w * (np.hypot(hl - nbx, nby) - np.hypot(hl - s[:, 3], s[:, 4]))
                             - self.robot_w * (np.hypot(nbx - nx, nby - ny) - np.hypot(s[:, 3] - s[:, 0],
                                                                                      s[:, 4] - s[:, 1])),
                             0.0) + self.goal_v * scored - self.own_v * own
                useful[rows] += u
                st[rows] = np.stack([nx, ny, _wrap(s[:, 2] + dth), nbx, nby], axis=1)
                path[rows, k] = st[rows]
                done[rows] |= scored | own
        return st, useful, path

    # ------------------------------------------------------------ the decision
    def choose(self, view: Situation) -> Choice:
        p = self.params
        cands = self.candidates
        end, useful, path = self.rollout(view, cands)
        durations = np.array([max(c.option.duration, 1e-3) for c in cands])
        ball = view.ball or (math.nan, math.nan)
        goal = (self.field.half_length, 0.0)
        v_here = float(self.approach.value(np.array([[view.x, view.y, view.theta, *ball]]), goal)[0])
        v_end = self.approach.value(end, goal)
        gain = (useful + np.exp(-self._lam * durations) * v_end - v_here) / durations
        best: dict[str, int] = {}  # one candidate per item: the k its predicted effect likes best
        for i, c in enumerate(cands):
            if c.item not in best or gain[i] > gain[best[c.item]]:
                best[c.item] = i
        items = list(best)
        idx = np.array([best[i] for i in items])
        here = situation_features(np.array([[view.x, view.y, view.theta, *ball, view.ball_age]]), self.radius,
                                  self.field)
        share = np.full(len(items), 1.0 / len(items))
        model = ""
        if self.predictions is not None and self.situations is not None:
            code = int(self.situations.codes(here)[0]) if p.conditioned else -1
            share, model = self.predictions.share(self.last, code, items)
        if p.prediction_gate:  # a model's expectation does not take an item predicted to lose value
            share = np.where(gain[idx] > 0, share, 0.0)
        score = gain[idx] + p.prediction_weight * share
        for j, item in enumerate(items):
            if item in self._penalties:
                score[j] -= p.failure_penalty
        self._tick()
        top = np.flatnonzero(score >= score.max() - 1e-12)
        j = int(top[int(self.rng.integers(len(top)))]) if len(top) > 1 else int(top[0])
        i = int(idx[j])
        option = cands[i].option
        ball_path = tuple((float(path[i, k, 3]), float(path[i, k, 4])) for k in range(len(option.primitives)))
        chosen = Option(option.name, option.primitives, option.change, option.duration, option.steps, ball_path)
        order = np.argsort(-score, kind="stable")[:8]
        return Choice(chosen, float(score[j]), v_here, len(items), "prediction",
                      tuple((cands[int(idx[o])].option.name, float(score[o])) for o in order),
                      tuple(float(v) for v in here[0]) if view.ball is not None else (), model=model,
                      item=cands[i].item)

    def executed(self, item: str) -> None:
        """The item just run: what the next predictions follow."""
        self.last = item

    def failed(self, option: Option) -> None:
        """The option departed from its rollout: hold its item back for a few decisions."""
        if self.params.failure_memory:
            for c in self.candidates:
                if c.option.name == option.name:
                    self._penalties[c.item] = self.params.failure_memory

    def _tick(self) -> None:
        for name in list(self._penalties):
            self._penalties[name] -= 1
            if self._penalties[name] <= 0:
                del self._penalties[name]


def approach_params(acting: ActingParams) -> ApproachParams:
    """The approach map's settings, from the team file's [imitator.acting] table."""
    return ApproachParams(acting.approach_extent, acting.approach_cell, acting.approach_headings,
                          acting.value_half_life, acting.approach_sweeps)


def candidates_for(items: Sequence[tuple[str, Sequence[tuple[str, tuple[str, ...]]]]],
                   effects: Effects) -> list[Candidate]:
    """Options for each item: (name, [(label, primitive sequence), ...]: one per k it may be run at)."""
    return [Candidate(name, make_option(label, prims, effects)) for name, variants in items for label, prims in variants]

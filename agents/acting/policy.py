"""The imitator's acting policy: choose the next item of the repertoire from what was learned.

The policy knows three things, all learned, none written by hand:

* **what an item does to the robot** — its predicted state change, composed
  from the self-observed mean effect of each of the imitator's primitives;
* **what followed when demonstrators used an item** — every item the learner
  parsed out of a demonstrator's stream is an :class:`Experience`: the
  situation it started in (ball relative to the robot and to the attacked
  goal, from vision) and the discounted usefulness of that item and of
  everything after it in the episode (the paper's criteria: a goal, the ball
  closer to the goal, the robot closer to the ball, their opposites);
* **how much to trust whom** — each experience is weighted by its
  demonstrator's learning preference.

From the experiences it estimates, by kernel regression over situations, the
value ``V(s)`` of being in a situation (what usually followed there) and
``Q(s, item)`` of starting an item there. Where an item was not seen near the
situation, ``Q`` falls back on the model: the item's predicted change moves the
robot, the criteria score that move, and ``V`` scores where it ends. The item
chosen maximises the gain over ``V(s)`` per second of its duration.

With nothing learned (no experiences, primitives only) the same code only
knows the immediate criteria of its own moves: that is the ``primitives_only``
ablation, the same policy given an empty memory, not another policy.

Pure: no zenoh, no clock, no files. :class:`Executor` runs a chosen item
primitive by primitive and says when to decide again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, ClassVar, Iterable, Literal, Sequence

import numpy as np

from ...runtime.geometry import DEFAULT_FIELD, FieldSpec, wrap_angle
from ..learning.situation import Situation

Change = tuple[float, float, float]  # (dx, dy, dtheta) in the robot frame at the start


@dataclass(frozen=True)
class ActingParams:
    """How the imitator chooses and executes items; the team file's [imitator.acting] table."""

    #: The fields that watching reads (the experience memory: returns, mirroring, size); every other field
    #: matters only once the imitator plays, so demonstrations watched under other values of those are reused
    #: (experiment/checkpoints.py demonstrations_key).
    WATCHING: ClassVar[tuple[str, ...]] = ("discount_half_life", "mirror", "max_experiences")

    policy: Literal["predictive", "awknn"] = "predictive"  # the decision rule (docs/acting.md): predictive = act on
    # the forward models' predictions and the items' predicted effects; awknn = the earlier advantage-weighted
    # nearest-neighbour cloning of the recognised items, with a model-based fallback (a baseline)
    situation_codes: int = 32  # predictive: codewords of the situation codebook the predictions are conditioned on
    prediction_weight: float = 0.2  # predictive: usefulness/s a model-predicted share of 1 is worth in the score
    main_weight: float = 1.0  # predictive: the main model's weight among the predicting models (a demonstrator's:
    # its LP)
    self_weight: float = 1.0  # predictive: how much the imitator's own practice counts, as a demonstrator's LP
    prediction_gate: bool = True  # predictive: a predicted share counts only for an item predicted to gain (off:
    # a habit the models predict, such as one more turn, can outweigh driving at the ball and spin the robot)
    behaviours: bool = True  # predictive: behaviours are candidates (False: the no-behaviours ablation)
    conditioned: bool = True  # predictive: predictions conditioned on the situation code (False: the bare n x n)
    value_half_life: float = 4.0  # predictive: s; the approach map's horizon (usefulness this far ahead counts half)
    approach_extent: float = 0.9  # predictive: m; the approach map covers places this far from the ball ...
    approach_cell: float = 0.03  # ... on a grid of this (m) ...
    approach_headings: int = 16  # ... and this many heading bins (one turn primitive is about one)
    approach_sweeps: int = 150  # predictive: value-iteration sweeps at most (it stops earlier once settled)
    discount_half_life: float = 20.0  # s; what followed an item counts half after this long (long enough that a
    # goal credits the pushes that set it up, not only the last one: 4 s scored 6 of 16, 20 s 13 of 16)
    range_scale: float = 0.075  # m; one scaled unit of the ball's distance from the robot
    bearing_scale: float = 0.135  # rad; one scaled unit of the ball's bearing in the robot frame
    alignment_scale: float = 0.15  # rad; one scaled unit of robot->ball vs ball->goal direction
    goal_distance_scale: float = 0.6  # m; one scaled unit of the ball's distance to the attacked goal
    prior_weight: float = 0.5  # kernel mass of "nothing known" (value 0) mixed into every estimate
    max_repeat: int = 8  # parameterized behaviours are considered for k = 1 .. this
    depart_distance: float = 0.06  # m; the robot this far from its predicted path -> decide again
    depart_angle: float = 0.35  # rad; likewise for heading
    depart_progress: float = 0.4  # a primitive that moved (or turned) the robot less than this fraction of its
    # predicted step failed (a wall, a pinned ball): decide again, the item held back (0: off)
    ball_moved: float = 0.05  # m; the ball moved this far since the decision -> decide again
    failure_penalty: float = 0.5  # gain per second subtracted from an item that departed from its prediction ...
    failure_memory: int = 3  # ... for this many following decisions
    max_experiences: int = 20000  # oldest experiences are forgotten beyond this
    lookahead: int = 2  # options looked ahead (1 or 2)
    min_evidence: float = 0.3  # kernel mass of experiences near a situation for the demonstrators' choices to count
    mirror: bool = True  # also learn every experience mirrored about the robot's heading (the field's symmetry)
    neighbours: int = 12  # the kernel's width is the distance to this many nearest experiences ...
    max_distance: float = 3.0  # ... and experiences farther than this (scaled units) do not count
    advantage_temperature: float = 1.0  # usefulness; a choice that went this much better than usual weighs e times more
    beam: int = 4  # first options expanded for the second step
    model_weight: float = 0.0  # s/usefulness; how much the model's predicted gain per second weighs against the
    # log share of the demonstrators' votes (0: the votes alone)
    stall_decisions: int = 5  # this many decisions in a row that moved neither the robot nor the ball ...
    stall_distance: float = 0.03  # m (robot and ball within this of where they were) ...
    stall_turn: float = 0.6  # rad (heading within this) ... mean the policy is stuck: it tries a random option

    def __post_init__(self) -> None:
        for name in ("discount_half_life", "range_scale", "bearing_scale", "alignment_scale", "goal_distance_scale",
                     "depart_distance", "depart_angle", "ball_moved"):
            if not getattr(self, name) > 0:
                raise ValueError(f"acting.{name} must be > 0")
        if self.prior_weight < 0 or self.failure_penalty < 0 or self.min_evidence < 0:
            raise ValueError("acting.prior_weight, failure_penalty and min_evidence must be >= 0")
        if self.stall_decisions < 0 or self.stall_distance < 0 or self.stall_turn < 0:
            raise ValueError("acting.stall_decisions, stall_distance and stall_turn must be >= 0 (0 decisions: off)")
        if self.lookahead not in (1, 2) or self.beam < 1 or self.advantage_temperature <= 0:
            raise ValueError("acting.lookahead must be 1 or 2, beam >= 1, advantage_temperature > 0")
        if self.max_repeat < 1 or self.failure_memory < 0 or self.max_experiences < 1 or self.neighbours < 1:
            raise ValueError("acting.max_repeat, max_experiences and neighbours must be >= 1, failure_memory >= 0")


# ---------------------------------------------------------------- situations


def features_of(states: np.ndarray, field_spec: FieldSpec = DEFAULT_FIELD) -> np.ndarray:
    """Situations [x, y, theta, ball_x, ball_y] (rows) as [range, bearing, alignment, ball-goal] (rows).

    Where the ball is relative to the robot (``range`` m, ``bearing`` rad in the robot frame) and to the
    attacked goal (``alignment``: the angle between the robot->ball and the ball->goal directions, 0 when the
    robot is right behind the ball; and the ball's distance to the goal, m). The same for every body,
    anywhere on the field; NaN rows without a ball.
    """
    rx, ry = states[:, 3] - states[:, 0], states[:, 4] - states[:, 1]
    gx, gy = field_spec.half_length - states[:, 3], -states[:, 4]
    to_ball = np.arctan2(ry, rx)
    return np.stack([np.hypot(rx, ry), _wrap(to_ball - states[:, 2]), _wrap(np.arctan2(gy, gx) - to_ball),
                     np.hypot(gx, gy)], axis=1)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


#: Feature columns that are angles (wrapped in distances) and how mirroring about the robot's heading flips each.
ANGLE_COLUMNS = [1, 2]
MIRROR_SIGNS = np.array([1.0, -1.0, -1.0, 1.0])


def situation_features(x: float, y: float, theta: float, ball: tuple[float, float] | None,
                       field_spec: FieldSpec = DEFAULT_FIELD) -> np.ndarray | None:
    """One situation's features (see :func:`features_of`); None without a ball."""
    if ball is None:
        return None
    return features_of(np.array([[x, y, theta, ball[0], ball[1]]]), field_spec)[0]


def compose(x: float, y: float, theta: float, change: Change) -> tuple[float, float, float]:
    """The pose after a robot-frame change."""
    c, s = math.cos(theta), math.sin(theta)
    return x + c * change[0] - s * change[1], y + s * change[0] + c * change[1], wrap_angle(theta + change[2])


def _relative(a: Change, b: Change) -> Change:
    """The change from pose `a` to pose `b` (both relative to one frame), in `a`'s frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[2] - a[2])


def compose_changes(changes: Iterable[Change]) -> Change:
    """Chain robot-frame changes (SE(2)), as executing them one after the other does."""
    x = y = th = 0.0
    for ch in changes:
        x, y, th = compose(x, y, th, ch)
    return x, y, th


# ---------------------------------------------------------------- options and experiences


@dataclass(frozen=True)
class Option:
    """One thing the imitator can do: an item of its repertoire at one repeat count."""

    name: str  # the item's name (with "x<k>" for a parameterized one)
    primitives: tuple[str, ...]  # what to execute, in order
    change: Change  # predicted net change (robot frame), from self-observation
    duration: float  # s, predicted
    steps: tuple[Change, ...] = ()  # predicted change after each primitive (cumulative), for departure checks
    ball_path: tuple[tuple[float, float], ...] = ()  # predicted ball (field frame) after each primitive ((): the
    # ball is expected to stay where it was)


def make_option(name: str, primitives: Sequence[str], effects: dict[str, tuple[Change, float]]) -> Option:
    """An option from primitive effects: name -> (mean change, duration)."""
    cum: list[Change] = []
    total: Change = (0.0, 0.0, 0.0)
    duration = 0.0
    for p in primitives:
        change, dur = effects[p]
        total = compose_changes((total, change))
        cum.append(total)
        duration += dur
    return Option(name, tuple(primitives), total, duration, tuple(cum))


@dataclass(frozen=True)
class Experience:
    """A demonstrator was seen starting an item in a situation; this much usefulness followed."""

    demonstrator: str
    primitives: tuple[str, ...]  # the item as the imitator would execute it
    features: np.ndarray  # situation_features at the item's start
    ret: float  # discounted usefulness of the item and of all that followed in the episode
    duration: float  # s, as observed
    ball_shift: tuple[float, float] = (0.0, 0.0)  # how the ball moved over the item, robot frame at its start
    item: str = ""  # its name in the repertoire ("" = its primitives' own)
    previous: str = ""  # the item before it in that stream ("" at an episode's start)
    situation: tuple[float, ...] = ()  # [x, y, theta, ball_x, ball_y, unseen_s] at its start (field frame)
    after: tuple[float, ...] = ()  # the same at its end
    change: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the robot's observed change, its frame at the start


@dataclass(frozen=True)
class EpisodeItem:
    """One item a demonstrator was seen doing, as the memory takes it."""

    primitives: tuple[str, ...]
    features: np.ndarray | None  # situation_features at its start (None: no ball seen)
    start_t: float
    duration: float
    usefulness: float  # of its own outcome
    ball_shift: tuple[float, float] = (0.0, 0.0)  # ball motion over it, robot frame at its start
    item: str = ""
    previous: str = ""
    situation: tuple[float, ...] = ()
    after: tuple[float, ...] = ()
    change: tuple[float, float, float] = (0.0, 0.0, 0.0)


def mirror_map(effects: dict[str, tuple[Change, float]], tolerance: float = 0.3) -> dict[str, str]:
    """Each primitive's mirror image about the robot's heading, found from the self-observed effects.

    The field is symmetric about its long axis: a situation seen mirrored (ball bearing and alignment
    negated) calls for the mirrored move. A primitive's mirror is the one whose mean change is closest to
    its own reflected (dx, -dy, -dtheta), when it is within `tolerance` of the change's size.
    """
    out = {}
    for p, (ch, _) in effects.items():
        target = (ch[0], -ch[1], -ch[2])
        size = math.sqrt(ch[0] ** 2 + ch[1] ** 2 + (0.1 * ch[2]) ** 2)
        best, best_d = None, math.inf
        for q, (cq, _) in effects.items():
            d = math.sqrt((cq[0] - target[0]) ** 2 + (cq[1] - target[1]) ** 2 + (0.1 * (cq[2] - target[2])) ** 2)
            if d < best_d:
                best, best_d = q, d
        if best is not None and best_d <= tolerance * size + 1e-6:
            out[p] = best
    return out


def _mirror_state(s: Sequence[float]) -> tuple[float, ...]:
    """[x, y, theta, ball_x, ball_y, unseen] mirrored about the field's long axis."""
    if len(s) != 6:
        return tuple(s)
    return (s[0], -s[1], -s[2], s[3], -s[4], s[5])


@dataclass
class ExperienceMemory:
    """Experiences of every demonstrator, with the kernel regressions the policy needs.

    With a ``mirror`` map (primitive -> its mirror image, see :func:`mirror_map`) every experience is also
    stored mirrored about the robot's heading: the field is symmetric about its long axis.
    """

    params: ActingParams = field(default_factory=ActingParams)
    mirror: dict[str, str] | None = None
    experiences: list[Experience] = field(default_factory=list)  # primitive pieces and behaviours (awknn's)
    stream: list[Experience] = field(default_factory=list)  # every item as the learner parsed each stream, with
    # the item before it (what the predictive policy's values and predictions learn from)
    _cache: tuple | None = field(default=None, repr=False)
    _adv: tuple | None = field(default=None, repr=False)

    def add(self, experience: Experience) -> None:
        if not (np.all(np.isfinite(experience.features)) and math.isfinite(experience.ret)):
            raise ValueError("an experience must be finite")
        self.experiences.append(experience)
        if len(self.experiences) > self.params.max_experiences:
            del self.experiences[: len(self.experiences) - self.params.max_experiences]
        self._cache = None
        self._adv = None

    def add_stream(self, experience: Experience) -> None:
        if not math.isfinite(experience.ret):
            raise ValueError("an experience must be finite")
        self.stream.append(experience)
        if len(self.stream) > self.params.max_experiences:
            del self.stream[: len(self.stream) - self.params.max_experiences]

    def add_episode(self, demonstrator: str, items: Sequence[EpisodeItem], *, stream: bool = False) -> int:
        """One episode of a demonstrator, its items in order (`stream`: every item of its parsed stream, kept
        apart from the pieces and behaviours).

        Each item's return is its own usefulness plus the discounted usefulness of every later item
        (discounted by the time from this item's start). Items without a situation (no ball seen) add none.
        """
        lam = math.log(2.0) / self.params.discount_half_life
        ret = 0.0
        t_next: float | None = None
        added = 0
        for item in reversed(items):
            ret = item.usefulness + (ret * math.exp(-lam * (t_next - item.start_t)) if t_next is not None else 0.0)
            t_next = item.start_t
            if not item.primitives:
                continue
            if stream and len(item.situation) != 6:
                continue
            if not stream and item.features is None:
                continue
            feats = np.asarray(item.features if item.features is not None else np.full(4, np.nan), dtype=float)
            keep = self.add_stream if stream else self.add
            keep(Experience(demonstrator, tuple(item.primitives), feats, ret, item.duration, item.ball_shift,
                            item.item, item.previous, item.situation, item.after, item.change))
            added += 1
            mirrored = self._mirrored(item.primitives)
            if mirrored is not None:  # the field's mirror image about its long axis (y -> -y)
                keep(Experience(demonstrator, mirrored, feats * MIRROR_SIGNS, ret, item.duration,
                                (item.ball_shift[0], -item.ball_shift[1]), self._mirror_name(item.item),
                                self._mirror_name(item.previous), _mirror_state(item.situation),
                                _mirror_state(item.after), (item.change[0], -item.change[1], -item.change[2])))
        return added

    def _mirror_name(self, name: str) -> str:
        """An item's name with every primitive mirrored (the names are built from the primitives' names)."""
        if not name or not self.mirror:
            return name
        import re

        return re.sub(r"[A-Za-z_][A-Za-z0-9_]*", lambda m: self.mirror.get(m.group(0), m.group(0)), name)  # type: ignore[union-attr]

    def _mirrored(self, primitives: Sequence[str]) -> tuple[str, ...] | None:
        if not self.mirror:
            return None
        try:
            return tuple(self.mirror[p] for p in primitives)
        except KeyError:
            return None

    def __len__(self) -> int:
        return len(self.experiences)

    def _arrays(self, weights: dict[str, float]):
        key = tuple(sorted(weights.items()))
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        if not self.experiences:
            arrays = (np.zeros((0, 4)), np.zeros(0), np.zeros(0), {}, np.zeros((0, 2)))
        else:
            order = self.experiences
            feats = np.stack([e.features for e in order])
            rets = np.array([e.ret for e in order])
            w = np.array([weights.get(e.demonstrator, 1.0) for e in order])
            lists: dict[tuple[str, ...], list[int]] = {}
            for j, e in enumerate(order):
                lists.setdefault(e.primitives, []).append(j)
            by_item = {k: np.asarray(v) for k, v in lists.items()}
            shifts = np.array([e.ball_shift for e in order], dtype=float)
            arrays = (feats, rets, w, by_item, shifts)
        self._cache = (key, arrays)
        return arrays

    def advantages(self, weights: dict[str, float], prior_weight: float) -> np.ndarray:
        """Each experience's return minus the value of its own situation: how much better than usual it went."""
        key = ("adv", tuple(sorted(weights.items())), prior_weight, len(self.experiences))
        if self._adv is not None and self._adv[0] == key:
            return self._adv[1]
        feats, rets, w, _, _ = self._arrays(weights)
        adv = np.zeros(len(rets))
        for a in range(0, len(rets), 256):  # blocks: bounded memory, narrow range windows
            k = self.kernel(feats, feats[a:a + 256]) * w[None, :]
            adv[a:a + 256] = rets[a:a + 256] - (k @ rets) / (k.sum(axis=1) + prior_weight)
        self._adv = (key, adv)
        return adv

    def distances(self, feats: np.ndarray, query: np.ndarray) -> np.ndarray:
        """Scaled distance between each query row and every stored situation: (n_query, n)."""
        p = self.params
        scale = np.array([p.range_scale, p.bearing_scale, p.alignment_scale, p.goal_distance_scale])
        d = query[:, None, :] - feats[None, :, :]
        d[..., ANGLE_COLUMNS] = (d[..., ANGLE_COLUMNS] + math.pi) % (2.0 * math.pi) - math.pi
        d /= scale
        d *= d
        return np.sqrt(d.sum(axis=-1))

    def kernel(self, feats: np.ndarray, query: np.ndarray) -> np.ndarray:
        """Neighbourhood weights of every stored situation for each query row: (n_query, n).

        The kernel's width adapts to how densely demonstrators covered the query's neighbourhood: it is the
        distance to the ``neighbours``-th nearest experience (at least 1 scaled unit), so a sparse region
        still gets an estimate from its nearest experiences and a dense one a sharp one. Beyond
        ``max_distance`` scaled units nothing counts.
        """
        p = self.params
        d = self.distances(feats, query)
        n = d.shape[1]
        if n == 0:
            return d
        k = min(p.neighbours, n) - 1
        h = np.maximum(np.partition(d, k, axis=1)[:, k:k + 1], 1.0)
        w = np.exp(-0.5 * (d / h) ** 2)
        w[d > p.max_distance] = 0.0
        return w


# ---------------------------------------------------------------- the policy


@dataclass(frozen=True)
class Choice:
    """What the policy chose and why."""

    option: Option
    gain: float  # estimated usefulness gained per second over staying in the situation
    value: float  # V of the situation at the decision
    candidates: int  # options compared
    path: str = "model"  # what decided: "vote" (the demonstrators' experiences), "model" (predicted gain), "stall"
    scores: tuple[tuple[str, float], ...] = ()  # the best-scored candidates (name, score), best first
    features: tuple[float, ...] = ()  # the situation's features at the decision (() without a ball)
    model: str = ""  # whose forward model's prediction weighed most ("" where no prediction decided)
    item: str = ""  # the repertoire item it ran (its name without k; "" = the option's own name)


Usefulness = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (d_ball_goal, d_robot_ball) arrays -> usefulness


class Policy:
    """Chooses, in each situation, the option of the repertoire with the best estimated gain per second.

    An option's value is its predicted usefulness (the robot moves by the option's self-observed change; the
    ball by what demonstrators were seen to do to it with that item in similar situations) plus the discounted
    value of the situation it leads to. The policy looks ``lookahead`` options ahead (a beam of the best first
    options) so that it does not dither between two moves that each look best from where the other ends.
    """

    def __init__(self, options: Sequence[Option], usefulness: Usefulness, *, memory: ExperienceMemory | None = None,
                 weights: dict[str, float] | None = None, params: ActingParams = ActingParams(),
                 field_spec: FieldSpec = DEFAULT_FIELD, rng: np.random.Generator | None = None) -> None:
        if not options:
            raise ValueError("the policy needs at least one option")
        self.params = params
        self.options = list(options)
        self.usefulness = usefulness
        self.memory = memory if memory is not None else ExperienceMemory(params)
        self.weights = dict(weights or {})
        self.field = field_spec
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._penalties: dict[str, int] = {}
        self._prefix: dict[tuple[str, ...], int | None] = {}
        self._lam = math.log(2.0) / params.discount_half_life
        self._recent: list[Situation] = []  # the views of the last decisions, to notice being stuck
        self.stalls = 0  # decisions that found the policy stuck and tried a random option

    @property
    def learned(self) -> bool:
        return len(self.memory) > 0

    def failed(self, option: Option) -> None:
        """The option departed from its prediction: hold it back for a few decisions."""
        if self.params.failure_memory:
            self._penalties[option.name] = self.params.failure_memory

    def value(self, view: Situation) -> float:
        """What usually followed in this situation (0 where nothing was learned)."""
        feats = situation_features(view.x, view.y, view.theta, view.ball, self.field)
        if feats is None or not self.learned:
            return 0.0
        return float(self._values(feats[None, :])[0])

    def _values(self, query: np.ndarray) -> np.ndarray:
        feats, rets, w, _, _ = self.memory._arrays(self.weights)
        out = np.zeros(query.shape[0])
        ok = np.all(np.isfinite(query), axis=1)
        if feats.shape[0] == 0 or not ok.any():
            return out
        k = self.memory.kernel(feats, query[ok]) * w[None, :]
        out[ok] = (k @ rets) / (k.sum(axis=1) + self.params.prior_weight)
        return out

    def _vote(self, here: np.ndarray, model_gain: np.ndarray) -> Choice | None:
        """What demonstrators did near here, each weighted by how much better than usual it went for them.

        The share of the votes an option got is weighed (``model_weight``) against the model's estimate of
        its gain per second, so a choice demonstrators made in other circumstances nearby is not followed
        where the imitator's own prediction says it harms. None where too little was seen near here (the
        model then decides alone).
        """
        p = self.params
        feats, rets, w, by_item, _ = self.memory._arrays(self.weights)
        k = self.memory.kernel(feats, here[None, :])[0] * w
        if k.sum() < p.min_evidence:
            return None
        adv = self.memory.advantages(self.weights, p.prior_weight)
        votes = k * np.exp(np.clip(adv / p.advantage_temperature, -20.0, 20.0))
        scores = np.full(len(self.options), -np.inf)
        for item, idx in by_item.items():
            i = self._option_for(item)
            if i is not None:
                scores[i] = max(scores[i], 0.0) + float(votes[idx].sum())
        for i, o in enumerate(self.options):
            if o.name in self._penalties:
                scores[i] *= 0.5
        self._tick_penalties()
        if not np.isfinite(scores).any() or scores.max() <= 0:
            return None
        share = np.where(np.isfinite(scores), scores, 0.0) / max(float(votes.sum()), 1e-12)
        combined = np.where(share > 0, np.log(np.maximum(share, 1e-12)) + p.model_weight * model_gain, -np.inf)
        i = int(np.argmax(combined))
        return Choice(self.options[i], float(share[i]), 0.0, len(self.options), "vote",
                      _top(self.options, np.where(np.isfinite(combined), combined, -np.inf)), tuple(map(float, here)))

    def _option_for(self, item: tuple[str, ...]) -> int | None:
        """The option an experience of `item` votes for: the item itself, else its longest prefix that is one
        (a demonstrator's item the repertoire does not hold still says how it began)."""
        cached = self._prefix.get(item, -2)
        if cached != -2:
            return cached
        index = {o.primitives: i for i, o in enumerate(self.options)}
        found = None
        for n in range(len(item), 0, -1):
            if item[:n] in index:
                found = index[item[:n]]
                break
        self._prefix[item] = found
        return found

    def _tick_penalties(self) -> None:
        for name in list(self._penalties):
            self._penalties[name] -= 1
            if self._penalties[name] <= 0:
                del self._penalties[name]

    def _ball_shifts(self, here: np.ndarray) -> dict[tuple[str, ...], np.ndarray]:
        """Per item: the ball's expected motion (robot frame) when started here, shrunk toward none."""
        feats, _, w, by_item, shifts = self.memory._arrays(self.weights)
        if feats.shape[0] == 0:
            return {}
        k = self.memory.kernel(feats, here[None, :])[0] * w
        out = {}
        for prims, idx in by_item.items():
            kk = k[idx]
            out[prims] = (kk @ shifts[idx]) / (kk.sum() + self.params.prior_weight)
        return out

    def _expand(self, states: np.ndarray, shifts: dict[tuple[str, ...], np.ndarray]):
        """Every option from every state (x, y, theta, bx, by; bx nan = no ball): usefulness, next states."""
        opts = self.options
        n, m = states.shape[0], len(opts)
        ch = np.array([o.change for o in opts])  # (m, 3)
        x, y, th = states[:, 0:1], states[:, 1:2], states[:, 2:3]
        c, s_ = np.cos(th), np.sin(th)
        x1 = x + c * ch[None, :, 0] - s_ * ch[None, :, 1]
        y1 = y + s_ * ch[None, :, 0] + c * ch[None, :, 1]
        th1 = (th + ch[None, :, 2] + math.pi) % (2.0 * math.pi) - math.pi
        sh = np.array([shifts.get(o.primitives, (0.0, 0.0)) for o in opts]) if shifts else np.zeros((m, 2))
        bx, by = states[:, 3:4], states[:, 4:5]
        bx1 = bx + c * sh[None, :, 0] - s_ * sh[None, :, 1]
        by1 = by + s_ * sh[None, :, 0] + c * sh[None, :, 1]
        hl = self.field.half_length
        d_rb = np.hypot(bx1 - x1, by1 - y1) - np.hypot(bx - x, by - y)
        d_bg = np.hypot(hl - bx1, by1) - np.hypot(hl - bx, by)
        useful = np.asarray(self.usefulness(np.nan_to_num(d_bg), np.nan_to_num(d_rb)), dtype=float)
        nxt = np.stack([x1, y1, th1, bx1, by1], axis=-1).reshape(n * m, 5)
        return useful.reshape(n, m), nxt

    def _features(self, states: np.ndarray) -> np.ndarray:
        return features_of(states, self.field)

    def stalled(self, view: Situation) -> bool:
        """Have the last decisions moved neither the robot nor the ball? (Then what was learned does not
        apply here, e.g. against a wall: the policy tries something else.)"""
        p = self.params
        if not p.stall_decisions:
            return False
        self._recent.append(view)
        if len(self._recent) <= p.stall_decisions:
            return False
        del self._recent[: len(self._recent) - p.stall_decisions - 1]
        first = self._recent[0]
        for v in self._recent[1:]:
            if math.hypot(v.x - first.x, v.y - first.y) > p.stall_distance \
                    or abs(wrap_angle(v.theta - first.theta)) > p.stall_turn or (v.ball is None) != (first.ball is None):
                return False
            if v.ball is not None and first.ball is not None and \
                    math.hypot(v.ball[0] - first.ball[0], v.ball[1] - first.ball[1]) > p.stall_distance:
                return False
        self._recent.clear()
        return True

    def choose(self, view: Situation) -> Choice:
        """The option to execute now (always one: with no ball in view, the one predicted to help most anyway)."""
        p = self.params
        if self.stalled(view):
            self.stalls += 1
            i = int(self.rng.integers(len(self.options)))
            return Choice(self.options[i], 0.0, 0.0, len(self.options), "stall")
        opts = self.options
        m = len(opts)
        ball = view.ball if view.ball is not None else (math.nan, math.nan)
        start = np.array([[view.x, view.y, view.theta, ball[0], ball[1]]])
        learned = self.learned and view.ball is not None
        here = self._features(start)
        shifts = self._ball_shifts(here[0]) if learned else {}
        durations = np.array([max(o.duration, 1e-3) for o in opts])
        u1, s1 = self._expand(start, shifts)
        u1 = u1[0]
        v_here = float(self._values(here)[0]) if learned else 0.0
        if learned:
            v1 = self._values(self._features(s1))
            q1 = u1 + np.exp(-self._lam * durations) * v1
        else:
            q1 = u1
        gain = (q1 - v_here) / durations
        if learned:
            voted = self._vote(here[0], gain)
            if voted is not None:
                return voted
        if view.ball is not None and p.lookahead > 1:  # with nothing learned too: the same machinery, empty memory
            beam = np.argsort(-gain)[: p.beam]
            u2, s2 = self._expand(s1[beam], shifts)
            v2 = self._values(self._features(s2)).reshape(len(beam), m)
            q2 = u1[beam, None] + np.exp(-self._lam * durations[beam, None]) * (
                u2 + np.exp(-self._lam * durations[None, :]) * v2)
            rate2 = (q2 - v_here) / (durations[beam, None] + durations[None, :])
            gain[beam] = np.maximum(gain[beam], rate2.max(axis=1))
        for i, o in enumerate(opts):
            if o.name in self._penalties:
                gain[i] -= p.failure_penalty
        self._tick_penalties()
        best = np.flatnonzero(gain >= gain.max() - 1e-12)
        # ties: the shorter option (re-decide sooner), then a seeded random pick
        shortest = best[durations[best] <= durations[best].min() + 1e-9]
        i = int(shortest[int(self.rng.integers(len(shortest)))])
        return Choice(opts[i], float(gain[i]), v_here, m, "model", _top(opts, gain),
                      tuple(map(float, here[0])) if view.ball is not None else ())


def _top(options: Sequence[Option], scores: np.ndarray, n: int = 8) -> tuple[tuple[str, float], ...]:
    """The `n` best-scored options as (name, score), best first (for the decision record)."""
    order = np.argsort(-scores, kind="stable")[:n]
    return tuple((options[int(i)].name, float(scores[int(i)])) for i in order if np.isfinite(scores[int(i)]))


# ---------------------------------------------------------------- execution


@dataclass
class Executor:
    """Runs a chosen option primitive by primitive; says when the policy must decide again."""

    params: ActingParams = field(default_factory=ActingParams)
    choice: Choice | None = None
    start: Situation | None = None
    index: int = 0  # primitives of the option already sent
    departed: int = 0  # options abandoned because the situation left the prediction
    completed: int = 0
    step_start: Situation | None = None  # where the last primitive sent started

    def begin(self, choice: Choice, view: Situation) -> None:
        self.choice, self.start, self.index, self.step_start = choice, view, 0, view

    @property
    def active(self) -> bool:
        return self.choice is not None and self.index < len(self.choice.option.primitives)

    def next_primitive(self, view: Situation) -> tuple[str | None, str]:
        """The next primitive of the running option (or None: decide again), and why it stopped.

        The reason is "" while it runs, "done" at its end, "robot" when the robot left its predicted path
        (the option failed: the policy holds it back), "ball" when the ball moved or appeared/vanished.
        """
        if self.choice is None or self.start is None:
            return None, "done"
        option = self.choice.option
        if self.index > 0:
            ball = option.ball_path[self.index - 1] if self.index - 1 < len(option.ball_path) else None
            why = self._departed(view, option.steps[self.index - 1], ball) or self._blocked(view, option)
            if why:
                self.departed += 1
                self.choice = None
                return None, why
        if self.index >= len(option.primitives):
            self.completed += 1
            self.choice = None
            return None, "done"
        name = option.primitives[self.index]
        self.index += 1
        self.step_start = view
        return name, ""

    def _blocked(self, view: Situation, option: Option) -> str:
        """"robot" when the last primitive moved the robot less than `depart_progress` of its predicted step
        (a wall, a pinned ball): the prediction failed even if the robot is still near its path."""
        s, k, frac = self.step_start, self.index - 1, self.params.depart_progress
        if s is None or frac <= 0 or k < 0:
            return ""
        before = option.steps[k - 1] if k > 0 else (0.0, 0.0, 0.0)
        ex, ey, turn = _relative(before, option.steps[k])
        c, sn = math.cos(s.theta), math.sin(s.theta)
        dx, dy = view.x - s.x, view.y - s.y
        ax, ay = c * dx + sn * dy, -sn * dx + c * dy
        step = math.hypot(ex, ey)
        if step >= 0.01 and (ax * ex + ay * ey) / step < frac * step:
            return "robot"
        if abs(turn) >= 0.1 and wrap_angle(view.theta - s.theta) * math.copysign(1.0, turn) < frac * abs(turn):
            return "robot"
        return ""

    def _departed(self, view: Situation, expected: Change, ball: tuple[float, float] | None = None) -> str:
        """Why the situation left the option's prediction ("" if it did not): the robot off its predicted
        path, the ball appearing or vanishing, or the ball away from where it was predicted (`ball`; else from
        where it was at the decision)."""
        s, p = self.start, self.params
        assert s is not None
        ex, ey, eth = compose(s.x, s.y, s.theta, expected)
        if math.hypot(view.x - ex, view.y - ey) > p.depart_distance or abs(wrap_angle(view.theta - eth)) > p.depart_angle:
            return "robot"
        if (s.ball is None) != (view.ball is None):
            return "ball"
        if view.ball is not None:
            at = ball if ball is not None and all(map(math.isfinite, ball)) else s.ball
            if at is not None and math.hypot(view.ball[0] - at[0], view.ball[1] - at[1]) > p.ball_moved:
                return "ball"
        return ""

    def abandon(self) -> None:
        self.choice = None

"""Baselines the imitator is compared with, written as skills so the runner drives them like a demonstrator.

Each class implements the Skill interface of
:mod:`protege.agents.demonstrators.skills` (``decide(view, me, profile, rng)
-> primitive | None`` and ``reset()``), and plays on the imitator's own body
from what *vision* shows (its :class:`~protege.agents.worldview.WorldView`):

``bc``          behavioural cloning, the standard imitation-learning baseline:
                every demonstrator's recognised primitives with the situation
                each was seen in, pooled (the saboteur's too: combining without
                comparing is what the paper argues against); in play, a
                k-nearest-neighbour vote of the recorded situations nearest to
                the current one;
``bc_best``     the same cloner on the best demonstrator's pieces only;
``mimic_best``  replays the recognised primitive sequence of the demonstration
                (of the best demonstrator) whose start is most like the current
                start, open loop;
``random``      uniform random primitives: the ``random`` skill as it is;
``oracle``      the ``expert`` skill on the imitator's body, run on ground-truth
                poses (the runner's ``vision=False``): the upper bound.

A *situation* is described exactly as the imitator's own policy describes it
(:func:`protege.agents.acting.policy.features_of`: the ball's range and bearing
from the robot, its alignment with the attacked goal, its distance to the goal),
distances scaled and angles wrapped as the policy's kernel does, so the cloners
and the imitator see the same world. See :func:`situation_vector`.

A launched team plays a cloner as the skill of the imitator's robot: its
training is a JSON file (``BaselineParams.data``, written by the experiment).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ..hardware.profiles import BodyProfile
from ..runtime.geometry import DEFAULT_FIELD, FieldSpec
from ..agents.acting.policy import ANGLE_COLUMNS, ActingParams, features_of
from ..agents.demonstrators.skills import Skill, make_skill
from ..agents.worldview import WorldView
from ..runtime.messages import Recognized

#: recognised labels that are not something the imitator can do (never cloned or replayed)
NOT_PRIMITIVES: tuple[str, ...] = ("gap", "idle")


@dataclass(frozen=True)
class BaselineParams:
    """Every default of the baselines in one place."""

    max_pose_age: float = 0.5  # s; an older pose of myself or of the ball means "I do not know" (idle)
    k: int = 5  # bc: neighbours that vote
    distance_weighted: bool = True  # bc: nearer neighbours' votes count more (1 / (d + vote_epsilon))
    vote_epsilon: float = 0.05  # bc: keeps a zero-distance neighbour's vote finite
    replay_idle_at_end: bool = True  # mimic_best: idle when the sequence is done (False: replay it again)
    data: str = ""  # a training file (write_training) to load: how a launched team's robot gets what it clones


Piece = Recognized  # a recognised piece of a demonstration, as the imitator published it


# ---------------------------------------------------------------- situations

#: The policy's scales: one scaled unit of each feature (agents/acting/policy.py ActingParams).
_ACTING = ActingParams()
SCALES = np.array([_ACTING.range_scale, _ACTING.bearing_scale, _ACTING.alignment_scale, _ACTING.goal_distance_scale])


def situation_vector(x: float, y: float, theta: float, ball_x: float, ball_y: float,
                     spec: FieldSpec = DEFAULT_FIELD, params: "BaselineParams | None" = None) -> np.ndarray:
    """The situation of a robot at (x, y, theta) with the ball at (ball_x, ball_y): the imitator's policy's
    features [range, bearing, alignment, ball-goal distance] (m and rad, unscaled)."""
    return features_of(np.array([[x, y, theta, ball_x, ball_y]]), spec)[0]


def situation_distances(stored: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Scaled distance of `query` to each stored situation, angles wrapped (the policy's kernel distance)."""
    d = np.asarray(stored, dtype=float).reshape(-1, 4) - np.asarray(query, dtype=float)[None, :]
    d[:, ANGLE_COLUMNS] = (d[:, ANGLE_COLUMNS] + math.pi) % (2.0 * math.pi) - math.pi
    return np.sqrt(((d / SCALES) ** 2).sum(axis=1))


def view_situation(view: WorldView, me: str, params: BaselineParams) -> np.ndarray | None:
    """The current situation from vision, or None when my pose or the ball is unknown or stale."""
    mine = view.robot(me, params.max_pose_age)
    ball = view.ball_seen(params.max_pose_age)
    if mine is None or ball is None:
        return None
    return situation_vector(mine.x, mine.y, mine.theta, ball.x, ball.y, view.field_spec, params)


def _at(stream: np.ndarray, t: float) -> np.ndarray | None:
    """The row of a time-sorted (n, k) stream [t, ...] nearest at or before `t` (the first row before it starts)."""
    if stream.shape[0] == 0:
        return None
    i = int(np.searchsorted(stream[:, 0], t + 1e-9, side="right")) - 1
    return stream[max(i, 0)]


@dataclass(frozen=True)
class Sample:
    """One recorded decision: the situation it was taken in and the primitive that followed."""

    situation: np.ndarray
    primitive: str
    source: str = ""  # the demonstrator it came from


def samples_from_pieces(pieces: Iterable[Piece], poses: np.ndarray, ball: np.ndarray, *, source: str = "",
                        spec: FieldSpec = DEFAULT_FIELD, params: BaselineParams = BaselineParams()) -> list[Sample]:
    """(situation, next primitive) pairs of one demonstration: each recognised primitive with the situation at its start.

    ``poses`` (n, 4) [t, x, y, theta] and ``ball`` (m, 3) [t, x, y] are what vision saw of the
    demonstrator and the ball; gaps and idles are left out (the imitator cannot do them).
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 4)
    ball = np.asarray(ball, dtype=float).reshape(-1, 3)
    out: list[Sample] = []
    for piece in pieces:
        if piece.label in NOT_PRIMITIVES:
            continue
        p, b = _at(poses, piece.start_t), _at(ball, piece.start_t)
        if p is None or b is None:
            continue
        out.append(Sample(situation_vector(p[1], p[2], p[3], b[1], b[2], spec, params), piece.label, source))
    return out


# ---------------------------------------------------------------- behavioural cloning


class BehaviouralCloning:
    """k-nearest-neighbour behavioural cloning over pooled (situation, next primitive) samples.

    No model of effects, no comparison of demonstrators: each recorded situation
    votes for the primitive that followed it, nearer ones louder. Primitives the
    body lacks are never chosen.
    """

    name = "bc"
    params_type = BaselineParams

    def __init__(self, params: BaselineParams | None = None, samples: Sequence[Sample] = ()) -> None:
        self.params = params if params is not None else BaselineParams()
        if self.params.k < 1:
            raise ValueError(f"bc: k must be >= 1, not {self.params.k}")
        self.phase = "idle"
        self._labels: list[str] = []
        self._x = np.zeros((0, 4))
        if not samples and self.params.data:
            samples = read_training(self.params.data).samples
        if samples:
            self.fit(samples)

    def fit(self, samples: Sequence[Sample]) -> "BehaviouralCloning":
        """Keep the samples (replacing earlier ones)."""
        self._labels = [s.primitive for s in samples]
        self._x = np.asarray([s.situation for s in samples], dtype=float).reshape(-1, 4)
        return self

    @property
    def size(self) -> int:
        return len(self._labels)

    def reset(self) -> None:
        self.phase = "idle"

    def predict(self, situation: np.ndarray, allowed: Iterable[str]) -> str | None:
        """The vote of the k nearest recorded situations, among `allowed` primitives (None without any)."""
        allowed = set(allowed)
        keep = [i for i, lab in enumerate(self._labels) if lab in allowed]
        if not keep:
            return None
        d = situation_distances(self._x[keep], situation)
        k = min(self.params.k, len(keep))
        nearest = np.argsort(d, kind="stable")[:k]
        votes: dict[str, float] = {}
        for j in nearest:
            w = 1.0 / (d[j] + self.params.vote_epsilon) if self.params.distance_weighted else 1.0
            lab = self._labels[keep[j]]
            votes[lab] = votes.get(lab, 0.0) + w
        # ties go to the label of the nearest neighbour among the tied, then by name: deterministic
        best = max(votes.values())
        for j in nearest:
            lab = self._labels[keep[j]]
            if votes[lab] == best:
                return lab
        return None  # pragma: no cover - nearest is non-empty

    def decide(self, view: WorldView, me: str, profile: BodyProfile, rng: Any) -> str | None:
        s = view_situation(view, me, self.params)
        if s is None:
            self.phase = "blind"
            return None
        choice = self.predict(s, profile.primitives)
        self.phase = "clone" if choice is not None else "empty"
        return choice


# ---------------------------------------------------------------- mimic the best demonstrator


@dataclass(frozen=True)
class Demonstration:
    """One recorded episode of a demonstrator: the situation it started in and its recognised primitives."""

    start: np.ndarray  # situation_vector at the episode's start
    primitives: tuple[str, ...]
    source: str = ""
    seed: int | None = None


def demonstration_from_pieces(pieces: Iterable[Piece], poses: np.ndarray, ball: np.ndarray, *, source: str = "",
                              seed: int | None = None, spec: FieldSpec = DEFAULT_FIELD,
                              params: BaselineParams = BaselineParams()) -> Demonstration | None:
    """A replayable demonstration: the start seen by vision, the recognised primitives in order (gaps dropped)."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 4)
    ball = np.asarray(ball, dtype=float).reshape(-1, 3)
    if poses.shape[0] == 0 or ball.shape[0] == 0:
        return None
    p0 = poses[0]
    b0 = _at(ball, p0[0])
    assert b0 is not None
    prims = tuple(p.label for p in sorted(pieces, key=lambda p: p.start_t) if p.label not in NOT_PRIMITIVES)
    return Demonstration(situation_vector(p0[1], p0[2], p0[3], b0[1], b0[2], spec, params), prims, source, seed)


class MimicBest:
    """Replay, open loop, the recognised primitives of the demonstration whose start is nearest to mine.

    The start is read from vision at the first decision after :meth:`reset`;
    primitives the body lacks are skipped. When the sequence is done it idles
    (or, with ``replay_idle_at_end=False``, starts it again).
    """

    name = "mimic_best"
    params_type = BaselineParams

    def __init__(self, params: BaselineParams | None = None, demonstrations: Sequence[Demonstration] = ()) -> None:
        self.params = params if params is not None else BaselineParams()
        if not demonstrations and self.params.data:
            demonstrations = [d for ds in read_training(self.params.data).demonstrations.values() for d in ds]
        self.demonstrations: list[Demonstration] = [d for d in demonstrations if d.primitives]
        self.chosen: Demonstration | None = None
        self.phase = "idle"
        self._i = 0

    def reset(self) -> None:
        self.chosen = None
        self._i = 0
        self.phase = "idle"

    def choose(self, start: np.ndarray) -> Demonstration | None:
        """The demonstration whose start situation is nearest to `start` (first on ties)."""
        if not self.demonstrations:
            return None
        d = situation_distances(np.stack([demo.start for demo in self.demonstrations]), start)
        return self.demonstrations[int(np.argmin(d))]

    def decide(self, view: WorldView, me: str, profile: BodyProfile, rng: Any) -> str | None:
        if self.chosen is None:
            s = view_situation(view, me, self.params)
            if s is None:
                self.phase = "blind"
                return None
            self.chosen = self.choose(s)
            if self.chosen is None:
                self.phase = "empty"
                return None
        seq = self.chosen.primitives
        while True:
            if self._i >= len(seq):
                if self.params.replay_idle_at_end or not any(p in profile.primitives for p in seq):
                    self.phase = "done"
                    return None
                self._i = 0
            name = seq[self._i]
            self._i += 1
            if name in profile.primitives:
                self.phase = "replay"
                return name


# ---------------------------------------------------------------- the others, and a registry


def oracle_skill() -> Skill:
    """The expert on the imitator's body; the upper bound only when the runner feeds it truth (vision=False)."""
    return make_skill("expert")


def random_skill() -> Skill:
    """Uniform random primitives (the demonstrators' own ``random`` skill)."""
    return make_skill("random")


@dataclass(frozen=True)
class BaselineSpec:
    """How the experiment runs one skill baseline."""

    name: str
    truth: bool = False  # play on ground-truth poses (the runner's vision=False)
    about: str = ""


BASELINES: dict[str, BaselineSpec] = {
    "bc": BaselineSpec("bc", about="behavioural cloning: k-NN over every demonstrator's recognised primitives"),
    "bc_best": BaselineSpec("bc_best", about="behavioural cloning on the best demonstrator's recognised primitives"),
    "mimic_best": BaselineSpec("mimic_best",
                               about="replays the best demonstrator's recognised primitives from its nearest start"),
    "random": BaselineSpec("random", about="uniform random primitives"),
    "oracle": BaselineSpec("oracle", truth=True, about="the expert skill on the imitator's body, on truth poses"),
}
#: How a launched team's robot plays each skill baseline: its skill ("module:Class"; the training file goes in
#: skill_params.data).
SKILL_TARGETS: dict[str, str] = {
    "bc": f"{__name__}:BehaviouralCloning", "bc_best": f"{__name__}:BehaviouralCloning",
    "mimic_best": f"{__name__}:MimicBest", "random": "random", "oracle": "expert",
}


@dataclass
class Training:
    """What the demonstrations phase hands the cloners: per demonstrator its samples and its demonstrations."""

    samples: list[Sample] = field(default_factory=list)
    demonstrations: dict[str, list[Demonstration]] = field(default_factory=dict)

    def add(self, source: str, pieces: Sequence[Piece], poses: np.ndarray, ball: np.ndarray, *,
            seed: int | None = None, spec: FieldSpec = DEFAULT_FIELD,
            params: BaselineParams = BaselineParams()) -> None:
        """Fold in one demonstration episode: its samples (for bc) and its replayable sequence (for mimic_best)."""
        self.samples.extend(samples_from_pieces(pieces, poses, ball, source=source, spec=spec, params=params))
        demo = demonstration_from_pieces(pieces, poses, ball, source=source, seed=seed, spec=spec, params=params)
        if demo is not None and demo.primitives:
            self.demonstrations.setdefault(source, []).append(demo)

    def of(self, sources: Iterable[str] | None) -> "Training":
        """Only these demonstrators' samples and demonstrations (None: all)."""
        if sources is None:
            return self
        keep = set(sources)
        return Training([s for s in self.samples if s.source in keep],
                        {k: v for k, v in self.demonstrations.items() if k in keep})

    def to_dict(self) -> dict[str, Any]:
        return {"samples": [[s.primitive, s.source, [float(v) for v in s.situation]] for s in self.samples],
                "demonstrations": {k: [{"start": [float(v) for v in d.start], "primitives": list(d.primitives),
                                        "seed": d.seed} for d in v] for k, v in self.demonstrations.items()}}

    @classmethod
    def from_dict(cls, data: Any) -> "Training":
        samples = [Sample(np.asarray(x, dtype=float), str(p), str(src)) for p, src, x in data["samples"]]
        demos = {k: [Demonstration(np.asarray(d["start"], dtype=float), tuple(d["primitives"]), k, d.get("seed"))
                     for d in v] for k, v in data["demonstrations"].items()}
        return cls(samples, demos)


def write_training(training: Training, path: str | Path) -> Path:
    """The cloners' training as a JSON file (what a launched robot's skill loads: BaselineParams.data)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(training.to_dict()))
    return path


def read_training(path: str | Path) -> Training:
    try:
        return Training.from_dict(json.loads(Path(path).read_text()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"baseline training file {path}: {exc}") from None


def make_baseline(name: str, training: Training = Training(), *, best: str = "",
                  params: BaselineParams | None = None) -> Skill:
    """A skill baseline by name (see :data:`BASELINES`) from what the demonstrations taught (`best`: the best
    demonstrator, for bc_best and mimic_best); run ``oracle`` with the runner's ``vision=False``."""
    if name == "bc":
        return BehaviouralCloning(params, training.samples)
    if name == "bc_best":
        return BehaviouralCloning(params, training.of([best]).samples)
    if name == "mimic_best":
        return MimicBest(params, training.demonstrations.get(best, []))
    if name == "random":
        return random_skill()
    if name == "oracle":
        return oracle_skill()
    raise ValueError(f"unknown skill baseline {name!r}; known: {', '.join(BASELINES)}")

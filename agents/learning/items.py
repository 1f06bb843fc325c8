"""Items: the imitator's primitives and the behaviours built from them.

A behaviour keeps its primitive sequence flattened (a sub-behaviour is expanded, never referenced), so it
stays executable after the sub-behaviour is gone. What it does is computed from self-observation: the mean
robot-frame change of each primitive, composed as planar rigid motions (not summed: a turn then a drive
ends somewhere else than a drive then a turn).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

from ...runtime.geometry import wrap_angle

Change = tuple[float, float, float]  # (dx, dy, dtheta), robot frame at the start
IDENTITY: Change = (0.0, 0.0, 0.0)
GAP = "gap"
IDLE = "idle"
_RESERVED = ("+", "*", "(", ")", " ")


@dataclass(frozen=True)
class PrimitiveEffect:
    """What one of the imitator's own primitives does, from self-observation."""

    name: str
    change: Change  # mean (dx, dy, dtheta) in the robot frame at its start
    duration: float  # s

    def __post_init__(self) -> None:
        if not self.name or any(c in self.name for c in _RESERVED) or self.name in (GAP, IDLE):
            raise ValueError(f"a primitive name must be non-empty, not gap/idle and free of {_RESERVED}: "
                             f"{self.name!r}")
        if len(self.change) != 3 or not all(math.isfinite(float(v)) for v in self.change):
            raise ValueError(f"primitive {self.name!r}: change must be three finite numbers, got {self.change!r}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"primitive {self.name!r}: duration must be > 0, got {self.duration!r}")
        object.__setattr__(self, "change", tuple(float(v) for v in self.change))


def compose(a: Change, b: Change) -> Change:
    """`b` (in the frame reached by `a`) after `a`: the planar rigid-motion composition."""
    x, y, th = a
    c, s = math.cos(th), math.sin(th)
    return (x + c * b[0] - s * b[1], y + s * b[0] + c * b[1], wrap_angle(th + b[2]))


def compose_all(changes: Iterable[Change]) -> Change:
    out = IDENTITY
    for ch in changes:
        out = compose(out, ch)
    return out


def change_distance(a: Change, b: Change, angle_length: float) -> float:
    """Weighted distance between two changes: metres, with a heading error of 1 rad worth `angle_length` m."""
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (angle_length * wrap_angle(a[2] - b[2])) ** 2)


def within(a: Change, b: Change, tol_xy: float, tol_theta: float) -> bool:
    """Both the position and the heading of `a` lie within the tolerances of `b`."""
    return math.hypot(a[0] - b[0], a[1] - b[1]) <= tol_xy and abs(wrap_angle(a[2] - b[2])) <= tol_theta


def _runs(sequence: Sequence[str]) -> str:
    parts: list[str] = []
    i = 0
    while i < len(sequence):
        j = i
        while j < len(sequence) and sequence[j] == sequence[i]:
            j += 1
        parts.append(sequence[i] if j - i == 1 else f"{sequence[i]}*{j - i}")
        i = j
    return "+".join(parts)


def behaviour_name(sequence: Sequence[str], repeat: bool, head: int = 0) -> str:
    """A stable, readable name: runs are written `forward*3`, parts joined by `+`; parameterized: `... x k`,
    after its fixed head if it has one: `turn_left+(forward x k)`."""
    if not repeat:
        return _runs(sequence)
    unit = sequence[head:]
    body = _runs(unit)
    tail = f"{body} x k" if len(unit) == 1 else f"({body}) x k"
    return tail if head == 0 else f"{_runs(sequence[:head])}+({tail})"


def expand(sequence: Sequence[str], repeat: bool, head: int, k: int) -> tuple[str, ...]:
    """The primitives of a behaviour's shape at k: the sequence, or its head then its unit k times."""
    if not repeat:
        return tuple(sequence)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    return tuple(sequence[:head]) + tuple(sequence[head:]) * k


def repeat_count(sequence: Sequence[str], head: Sequence[str], unit: Sequence[str]) -> int:
    """k if `sequence` is `head` followed by k >= 1 units, else 0 (how a fixed item fits a parameterized one)."""
    h, u = len(head), len(unit)
    rest = len(sequence) - h
    if u == 0 or rest < u or rest % u or tuple(sequence[:h]) != tuple(head):
        return 0
    k = rest // u
    return k if tuple(sequence[h:]) == tuple(unit) * k else 0


def repeated_unit(sequence: Sequence[str]) -> tuple[str, ...] | None:
    """The shortest unit whose repetition (at least twice) is `sequence`, or None."""
    n = len(sequence)
    for length in range(1, n // 2 + 1):
        if n % length == 0 and tuple(sequence[:length]) * (n // length) == tuple(sequence):
            return tuple(sequence[:length])
    return None


@dataclass(eq=False)
class Behaviour:
    """A learned item: a flattened primitive sequence, or (repeat) a unit standing for any number k of it,
    possibly after a fixed head (`turn_left+(forward x k)`: a turn, then a drive of any length)."""

    name: str  # stable and readable, from behaviour_name(sequence, repeat, head)
    sequence: tuple[str, ...]  # flattened primitive names; parameterized: the head's, then the repeated unit
    repeat: bool = False  # parameterized: `sequence[head:]` is the unit, matched for any k >= min_k
    permanency: float = 0.5  # in [0, max]: 0 removes it, above the upper threshold it is permanent
    permanent: bool = False  # permanent in its model (no longer decays)
    source: str = ""  # the demonstrator whose model created it
    ks: dict[int, int] = field(default_factory=dict)  # parameterized: how often each k was matched
    candidate: bool = False  # in the main model's candidate buffer (not yet the imitator's)
    absorbed: bool = False  # part of a newer behaviour of its model: removed once no longer used on its own
    head: int = 0  # parameterized: how many leading primitives of `sequence` come once, before the unit

    def __post_init__(self) -> None:
        self.sequence = tuple(self.sequence)
        if not self.sequence:
            raise ValueError("a behaviour needs at least one primitive")
        if not self.repeat and len(self.sequence) < 2:
            raise ValueError("a non-parameterized behaviour needs at least two primitives")
        if not 0 <= self.head < len(self.sequence) or (self.head and not self.repeat):
            raise ValueError(f"head must leave a unit and needs repeat: head={self.head} for {self.sequence!r}")
        if not self.name:
            self.name = behaviour_name(self.sequence, self.repeat, self.head)

    @classmethod
    def of(cls, sequence: Sequence[str], repeat: bool = False, head: int = 0, **kw: object) -> "Behaviour":
        """A behaviour named from its sequence (the one way names are made, so models agree on them)."""
        return cls(behaviour_name(sequence, repeat, head), tuple(sequence), repeat, head=head,  # type: ignore[arg-type]
                   **kw)

    @property
    def unit(self) -> tuple[str, ...]:
        """What repeats (parameterized), else the whole sequence."""
        return self.sequence[self.head:] if self.repeat else self.sequence

    @property
    def min_k(self) -> int:
        """The fewest repetitions it matches: 2 for a bare unit (one is the unit itself), 1 after a head."""
        return 1 if self.head else 2

    def primitives(self, k: int = 1) -> tuple[str, ...]:
        """What to execute: the sequence, or for a parameterized behaviour its head then its unit k times."""
        return expand(self.sequence, self.repeat, self.head, k)

    def change(self, effects: Mapping[str, PrimitiveEffect], k: int = 1) -> Change:
        """Predicted robot-frame change from the self-observed effects (composed, not summed)."""
        return compose_all(effects[p].change for p in self.primitives(k))

    def duration(self, effects: Mapping[str, PrimitiveEffect], k: int = 1) -> float:
        """Self-observed time to execute it (s): the faster of two same-outcome behaviours is preferred."""
        return sum(effects[p].duration for p in self.primitives(k))

    def mode_k(self) -> int:
        """The most often matched k (ties: the smaller); 2 before any match."""
        if not self.repeat or not self.ks:
            return 2 if self.repeat else 1
        return min(self.ks, key=lambda k: (-self.ks[k], k))

    def copy(self) -> "Behaviour":
        """An independent copy (models never share a behaviour object: each evaluates its own)."""
        return Behaviour(self.name, self.sequence, self.repeat, self.permanency, self.permanent, self.source,
                         dict(self.ks), self.candidate, self.absorbed, self.head)

    def to_dict(self) -> dict:
        return {"name": self.name, "sequence": list(self.sequence), "repeat": self.repeat,
                "permanency": self.permanency, "permanent": self.permanent, "source": self.source,
                "ks": [[k, c] for k, c in sorted(self.ks.items())], "candidate": self.candidate,
                "absorbed": self.absorbed, "head": self.head}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Behaviour":
        return cls(str(d["name"]), tuple(d["sequence"]), bool(d["repeat"]), float(d["permanency"]),
                   bool(d["permanent"]), str(d["source"]), {int(k): int(c) for k, c in d["ks"]},
                   bool(d["candidate"]), bool(d["absorbed"]), int(d.get("head", 0)))

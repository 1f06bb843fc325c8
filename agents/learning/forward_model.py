"""One forward model: the items it knows and its prediction matrix of confidences.

The matrix lives in a preallocated array that grows by doubling and shrinks by moving the last item into
the freed slot, so adding or removing a behaviour costs O(n), not a rebuild. Row i holds the confidences
that each item follows item i; a new row or column starts at 1/n (the paper's default).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from .items import Behaviour

MAIN = "main"
_TIE = 1e-12


@dataclass
class ItemStats:
    """What a model has seen of one item: how often, when last, and how useful its outcomes were."""

    uses: int = 0  # times it was an item of the stream(s) this model learns from
    last_used: int = 0  # that stream's item count at the last use (demonstrator models)
    usefulness: float = 0.0  # running mean of the usefulness of its outcomes
    n: int = 0  # samples in the mean (capped by usefulness_memory: older samples fade)
    last_weight: float = 0.0  # weight of the newest sample (so a referee's credit can amend it)
    w: float = 0.0  # total weight in the mean (capped by usefulness_memory; = n when every sample weighs 1)

    def add(self, u: float, memory: int, weight: float = 1.0) -> None:
        """One more outcome; `weight` in [0, 1] is how much it counts (the main model: its demonstrator's LP)."""
        self.n = min(self.n + 1, memory)
        self.w = min(self.w + weight, float(memory))
        self.last_weight = weight / self.w if self.w > 0 else 0.0
        self.usefulness += (u - self.usefulness) * self.last_weight

    def amend(self, du: float) -> None:
        """The newest sample's usefulness grew by `du` (a goal credited after the item was seen)."""
        self.usefulness += du * self.last_weight

    def to_list(self) -> list[float]:
        return [self.uses, self.last_used, self.usefulness, self.n, self.last_weight, self.w]

    @classmethod
    def from_list(cls, v: Sequence[float]) -> "ItemStats":
        return cls(int(v[0]), int(v[1]), float(v[2]), int(v[3]), float(v[4]), float(v[5]) if len(v) > 5 else float(v[3]))


class ForwardModel:
    """A demonstrator's model (or the imitator's main one): items, confidences, behaviours, item statistics."""

    def __init__(self, name: str, primitives: Sequence[str], capacity: int = 16) -> None:
        if not primitives:
            raise ValueError("a forward model needs at least one primitive")
        self.name = name
        self.primitives: tuple[str, ...] = tuple(primitives)
        self._prims = frozenset(self.primitives)
        self._names: list[str] = list(self.primitives)
        self._index: dict[str, int] = {n: i for i, n in enumerate(self._names)}
        n = len(self._names)
        cap = max(capacity, 2 * n)
        self._m = np.zeros((cap, cap))
        self._m[:n, :n] = 1.0 / n
        self.behaviours: dict[str, Behaviour] = {}
        self.stats: dict[str, ItemStats] = {p: ItemStats() for p in self.primitives}
        self.version = 0  # bumped on every add/remove (the stream matchers rebuild their index then)

    # ---------------------------------------------------------------- items

    @property
    def is_main(self) -> bool:
        return self.name == MAIN

    @property
    def n(self) -> int:
        return len(self._names)

    @property
    def items(self) -> tuple[str, ...]:
        """Item names in matrix order (primitives first)."""
        return tuple(self._names)

    @property
    def matrix(self) -> np.ndarray:
        """The n x n confidences (a read-only view)."""
        v = self._m[: self.n, : self.n]
        v.flags.writeable = False
        return v

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def index(self, name: str) -> int | None:
        return self._index.get(name)

    def is_primitive(self, name: str) -> bool:
        return name in self._prims

    def add(self, behaviour: Behaviour) -> int:
        """Add a behaviour: one new row and column at the default confidence 1/n (n counting it)."""
        if behaviour.name in self._index:
            raise ValueError(f"model {self.name!r} already has {behaviour.name!r}")
        unknown = set(behaviour.sequence) - self._prims
        if unknown:
            raise ValueError(f"behaviour {behaviour.name!r} uses unknown primitives {sorted(unknown)}")
        i = self.n
        if i == self._m.shape[0]:
            grown = np.zeros((2 * i, 2 * i))
            grown[:i, :i] = self._m
            self._m = grown
        default = 1.0 / (i + 1)
        self._m[i, : i + 1] = default
        self._m[: i + 1, i] = default
        self._names.append(behaviour.name)
        self._index[behaviour.name] = i
        self.behaviours[behaviour.name] = behaviour
        self.stats[behaviour.name] = ItemStats()
        self.version += 1
        return i

    def remove(self, name: str) -> Behaviour:
        """Remove a behaviour; the last item takes its row and column (primitives are never removed)."""
        if name in self._prims:
            raise ValueError(f"primitive {name!r} cannot be removed")
        i = self._index.pop(name)
        last = self.n - 1
        if i != last:
            n = self.n
            self._m[i, :n] = self._m[last, :n]
            self._m[:n, i] = self._m[:n, last]
            moved = self._names[last]
            self._names[i] = moved
            self._index[moved] = i
        self._names.pop()
        self._m[last, :] = 0.0
        self._m[:, last] = 0.0
        self.stats.pop(name, None)
        self.version += 1
        return self.behaviours.pop(name)

    # ---------------------------------------------------------------- confidences

    def confidence(self, a: str, b: str) -> float:
        """How confident the model is that `b` follows `a`."""
        return float(self._m[self._index[a], self._index[b]])

    def adjust(self, a: str, b: str, delta: float) -> float:
        """Move confidence(a -> b) by delta, kept in [0, 1]; returns the new value."""
        i, j = self._index[a], self._index[b]
        v = min(1.0, max(0.0, float(self._m[i, j]) + delta))
        self._m[i, j] = v
        return v

    def learn(self, a: str, b: str, rate: float) -> float:
        """`b` followed `a`: row `a` moves the fraction `rate` of the way toward certainty that `b` follows.

        confidence(a -> b) rises by rate * (1 - c), every other entry of the row falls by the fraction `rate`
        (a wrong prediction's entry among them). A row that starts at the default 1/n sums to 1 and keeps
        summing to 1 (any drift from a reset or a new column fades at the same rate), so each entry tends to
        how often that item follows `a` in the recent stream. Returns the new confidence(a -> b).
        """
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"rate must be in [0, 1], got {rate!r}")
        i, j = self._index[a], self._index[b]
        row = self._m[i, : self.n]
        row *= 1.0 - rate
        row[j] = min(1.0, row[j] + rate)
        return float(row[j])

    def reset(self, a: str, b: str) -> None:
        """Back to the default 1/n (after the confidence created a behaviour)."""
        self._m[self._index[a], self._index[b]] = 1.0 / self.n

    def predict(self, context: str, duration: Callable[[str], float]) -> tuple[str, float] | None:
        """The most confident successor of `context` (ties: the shorter item, then matrix order)."""
        i = self._index.get(context)
        if i is None:
            return None
        row = self._m[i, : self.n]
        j = int(row.argmax())
        best = row[j]
        ties = np.flatnonzero(row >= best - _TIE)
        if len(ties) > 1:  # durations equal to the nanosecond tie too (self-observed means differ in the ulp)
            j = min((int(t) for t in ties), key=lambda t: (round(duration(self._names[t]), 9), t))
        return self._names[j], float(row[j])

    # ---------------------------------------------------------------- state

    def state(self) -> dict:
        return {"name": self.name, "primitives": list(self.primitives), "items": list(self._names),
                "matrix": self._m[: self.n, : self.n].copy(),
                "behaviours": [b.to_dict() for b in self.behaviours.values()],  # in the order they came
                "stats": {n: s.to_list() for n, s in self.stats.items()}, "version": self.version}

    @classmethod
    def from_state(cls, d: Mapping, primitives: Sequence[str]) -> "ForwardModel":
        if list(d["primitives"]) != list(primitives):
            raise ValueError(f"model {d['name']!r} was saved with primitives {list(d['primitives'])}, "
                             f"not {list(primitives)}")
        m = cls(str(d["name"]), primitives)
        by_name = {b["name"]: Behaviour.from_dict(b) for b in d["behaviours"]}
        for name in d["items"][len(primitives):]:
            m.add(by_name[name])
        if list(m._names) != list(d["items"]) or set(m.behaviours) != set(by_name):
            raise ValueError(f"model {d['name']!r}: items do not match the saved order")
        m.behaviours = {name: m.behaviours[name] for name in by_name}  # their own order (summaries list it)
        mat = np.asarray(d["matrix"], dtype=float)
        if mat.shape != (m.n, m.n) or not np.all(np.isfinite(mat)):
            raise ValueError(f"model {d['name']!r}: a {mat.shape} matrix for {m.n} items")
        m._m[: m.n, : m.n] = mat
        m.stats = {str(n): ItemStats.from_list(v) for n, v in d["stats"].items()}
        m.version = int(d["version"])
        return m

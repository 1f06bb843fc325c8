"""Recognising known behaviours in a stream of primitives: greedy longest match with bounded lookahead.

The front of the pending primitives is parsed into the longest item that matches it; the parse waits while
a longer item could still match once more pieces arrive (a behaviour whose sequence continues the pending
ones, or a parameterized run that reaches the end), up to `lookahead` pending pieces. A parameterized
behaviour matches the maximal run of its unit, at least 2 and at most `max_k` repetitions.
"""

from __future__ import annotations

from typing import Iterable, Sequence

from .items import Behaviour


class StreamMatcher:
    """An index of a repertoire's behaviours by first primitive, and the front-of-stream match against it."""

    def __init__(self) -> None:
        self.key: object = None  # what the index was built from (model versions); rebuilt when it changes
        self._seqs: dict[str, list[tuple[tuple[str, ...], str]]] = {}
        self._units: dict[str, list[tuple[tuple[str, ...], str]]] = {}

    def rebuild(self, behaviours: Iterable[Behaviour], key: object) -> None:
        seqs: dict[str, list[tuple[tuple[str, ...], str]]] = {}
        units: dict[str, list[tuple[tuple[str, ...], str]]] = {}
        seen: set[str] = set()
        for b in behaviours:
            if b.name in seen:
                continue
            seen.add(b.name)
            (units if b.repeat else seqs).setdefault(b.sequence[0], []).append((b.sequence, b.name))
        for d in (seqs, units):
            for lst in d.values():
                lst.sort(key=lambda e: (-len(e[0]), e[1]))
        self._seqs, self._units, self.key = seqs, units, key

    def match(self, pending: Sequence[str], final: bool, max_k: int) -> tuple[str, int, int] | None:
        """(item, k, primitives consumed) for the front of `pending`, or None to wait for more pieces.

        `final`: no more pieces will come before a decision is forced (flush, or the lookahead is full).
        Ties in length prefer a plain behaviour over a parameterized one, then the name (deterministic).
        """
        m = len(pending)
        if m == 0:
            return None
        first = pending[0]
        best_name, best_k, best_len, best_rep = first, 1, 1, False  # the primitive itself
        could_extend = False
        for seq, name in self._seqs.get(first, ()):
            n = len(seq)
            if n <= m:
                if n > best_len and tuple(pending[:n]) == seq:
                    best_name, best_k, best_len, best_rep = name, 1, n, False
            elif not could_extend and tuple(pending) == seq[:m]:
                could_extend = True
        for unit, name in self._units.get(first, ()):
            u = len(unit)
            k, i = 0, 0
            while k < max_k and i + u <= m and tuple(pending[i:i + u]) == unit:
                k += 1
                i += u
            if k >= 2:
                length = k * u
                if length > best_len or (length == best_len and best_rep and name < best_name):
                    best_name, best_k, best_len, best_rep = name, k, length, True
            # the run reaches the end of what is pending and might go on
            if k < max_k and tuple(pending[i:]) == unit[: m - i] and (k + 1) * u > best_len:
                could_extend = True
        if could_extend and not final:
            return None
        return best_name, best_k, best_len

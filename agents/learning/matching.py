"""Recognising known behaviours in a stream of primitives: greedy longest match with bounded lookahead.

The front of the pending primitives is parsed into the longest item that matches it; the parse waits while
a longer item could still match once more pieces arrive (a behaviour whose sequence continues the pending
ones, or a parameterized run that reaches the end), up to `lookahead` pending pieces. A parameterized
behaviour matches its head (if any), then the maximal run of its unit: at least 2 repetitions without a
head, at least 1 after one, at most `max_k`.
"""

from __future__ import annotations

from typing import Iterable, Sequence

from .items import Behaviour


class StreamMatcher:
    """An index of a repertoire's behaviours by first primitive, and the front-of-stream match against it."""

    def __init__(self) -> None:
        self.key: object = None  # what the index was built from (model versions); rebuilt when it changes
        self._seqs: dict[str, list[tuple[tuple[str, ...], str]]] = {}
        self._units: dict[str, list[tuple[tuple[str, ...], tuple[str, ...], str]]] = {}  # head, unit, name

    def rebuild(self, behaviours: Iterable[Behaviour], key: object) -> None:
        seqs: dict[str, list[tuple[tuple[str, ...], str]]] = {}
        units: dict[str, list[tuple[tuple[str, ...], tuple[str, ...], str]]] = {}
        seen: set[str] = set()
        for b in behaviours:
            if b.name in seen:
                continue
            seen.add(b.name)
            if b.repeat:
                units.setdefault(b.sequence[0], []).append((b.sequence[:b.head], b.unit, b.name))
            else:
                seqs.setdefault(b.sequence[0], []).append((b.sequence, b.name))
        for lst in seqs.values():
            lst.sort(key=lambda e: (-len(e[0]), e[1]))
        for ulst in units.values():
            ulst.sort(key=lambda e: (-len(e[0]) - len(e[1]), e[2]))
        self._seqs, self._units, self.key = seqs, units, key

    def match(self, pending: Sequence[str], final: bool, max_k: int) -> tuple[str, int, int] | None:
        """(item, k, primitives consumed) for the front of `pending`, or None to wait for more pieces.

        `final`: no more pieces will come before a decision is forced (flush, or the lookahead is full).
        Ties in length prefer a parameterized behaviour over a plain one (the general form of the same
        primitives: the plain one then goes unused), then the name (deterministic).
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
        for head, unit, name in self._units.get(first, ()):
            h, u = len(head), len(unit)
            if m < h:
                if tuple(pending) == head[:m]:
                    could_extend = True
                continue
            if h and tuple(pending[:h]) != head:
                continue
            k, i = 0, h
            while k < max_k and i + u <= m and tuple(pending[i:i + u]) == unit:
                k += 1
                i += u
            if k >= (1 if h else 2):
                length = h + k * u
                if length > best_len or (length == best_len and (not best_rep or name < best_name)):
                    best_name, best_k, best_len, best_rep = name, k, length, True
            # the run reaches the end of what is pending and might go on
            if k < max_k and tuple(pending[i:]) == unit[: m - i] and h + (k + 1) * u > best_len:
                could_extend = True
        if could_extend and not final:
            return None
        return best_name, best_k, best_len

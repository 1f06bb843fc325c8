"""What the imitator's parts need of the brain that hosts them: a name, the time, somewhere to count and publish.

The learning and self-observation parts are handed a :class:`Host` (the brain is one) instead of the brain
class, so each can be built and tested alone and none imports the brain.
"""

from __future__ import annotations

import collections
from typing import Protocol

from ...runtime.messages import Message


class Tally(Protocol):
    """Where the brain counts what happened (the node passes its heartbeat counters)."""

    def add(self, name: str, n: int = 1) -> None: ...

    def get(self, name: str) -> int: ...


class Counts:
    """A plain :class:`Tally` for a brain without a node (tests, the in-process runner)."""

    def __init__(self) -> None:
        self._values: collections.Counter[str] = collections.Counter()

    def add(self, name: str, n: int = 1) -> None:
        self._values[name] += n

    def get(self, name: str) -> int:
        return self._values.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        return dict(self._values)


class Host(Protocol):
    """The brain as its parts see it."""

    robot: str  # the imitator's robot id
    now: float  # the newest time any input carried (stamps what is published)
    demonstrators: frozenset[str]
    counters: Tally

    def emit(self, message: Message) -> None:
        """Queue a message to publish."""

"""A zenoh session wrapper that records every key a node subscribes to or serves: the subscription proofs."""

from __future__ import annotations

from typing import Any


class _SpyLiveliness:
    def __init__(self, inner: Any, seen: list[str]) -> None:
        self._inner, self._seen = inner, seen

    def declare_subscriber(self, key, *args, **kwargs):
        self._seen.append(str(key))
        return self._inner.declare_subscriber(key, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._inner, name)


class SpySession:
    """Records the key expression of every subscriber (data and liveliness) and queryable declared on it."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.subscribed: list[str] = []
        self.queryables: list[str] = []

    def declare_subscriber(self, key, *args, **kwargs):
        self.subscribed.append(str(key))
        return self._inner.declare_subscriber(key, *args, **kwargs)

    def declare_queryable(self, key, *args, **kwargs):
        self.queryables.append(str(key))
        return self._inner.declare_queryable(key, *args, **kwargs)

    def liveliness(self):
        return _SpyLiveliness(self._inner.liveliness(), self.subscribed)

    def __getattr__(self, name):
        return getattr(self._inner, name)

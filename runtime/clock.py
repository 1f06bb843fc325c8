"""Time: real time and sim time behind one interface, and lockstep.

Nodes ask a :class:`TimeSource` for ``now()``; under a sim clock that is the
time of the last ``clock`` tick, under real time it is the wall clock. In
*lockstep* the clock master (the sim) publishes tick k+1 only after every
lockstep node has acked tick k, so a team runs as fast as its slowest node and
results do not depend on machine load (as CARLA's synchronous mode or Gazebo's
lockstep). A node that stops acking is reported and, after a timeout, dropped
from the set instead of being waited on forever; it rejoins with its next ack.

:class:`LockstepBarrier` is the pure bookkeeping (tested without zenoh);
:class:`LockstepParticipant` wires a node to it over the ``clock``/``ack`` keys.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

from .config import ConfigError, build_params
from .messages import Ack, Clock

log = logging.getLogger("protege.clock")


@dataclass(frozen=True)
class ClockParams:
    """Defaults of the team clock; a team file's [clock] table overrides them."""

    mode: str = "lockstep"  # "lockstep" | "sim" (free-running sim time) | "real"
    dt: float = 1.0 / 30.0  # s per tick: one camera frame per tick
    ack_timeout: float = 2.0  # s of wall time a lockstep node may be silent before it is dropped
    resend_interval: float = 0.25  # s of wall time before an un-acked tick is published again (lost/raced sample)
    join_timeout: float = 60.0  # s of wall time to wait for the expected nodes at start (an imitator may train first)
    real_time_factor: float = 0.0  # 0 = as fast as possible; 1 = pace sim time to wall time


CLOCK_MODES = ("lockstep", "sim", "real")


def clock_params(table: object, where: str = "clock") -> ClockParams:
    """A team file's or a node config's clock table (or just its mode, ``"lockstep"``), checked.

    Every node reads its clock through here, so they all accept and reject the same values.
    """
    if isinstance(table, str):  # shorthand: the mode alone
        table = {"mode": table}
    clock = build_params(ClockParams, table, where)  # type: ignore[arg-type]
    if clock.mode not in CLOCK_MODES:
        raise ConfigError(f"{where}.mode", f"{clock.mode!r} is not a clock mode", ", ".join(CLOCK_MODES))
    if clock.dt <= 0:
        raise ConfigError(f"{where}.dt", f"{clock.dt} must be positive")
    return clock


class TimeSource(Protocol):
    def now(self) -> float: ...


class WallClock:
    """Real time: seconds since the epoch (what a real camera's timestamps use)."""

    def now(self) -> float:
        return time.time()


class SimClock:
    """Sim time: the time of the latest ``clock`` tick seen."""

    def __init__(self) -> None:
        self.tick = -1
        self.t = 0.0

    def update(self, message: Clock) -> None:
        if message.tick > self.tick:
            self.tick, self.t = message.tick, message.t

    def now(self) -> float:
        return self.t


@dataclass
class LockstepBarrier:
    """Which lockstep nodes have acked which tick; who is late; who is dropped."""

    ack_timeout: float = ClockParams.ack_timeout
    members: set[str] = field(default_factory=set)
    dropped: set[str] = field(default_factory=set)
    _acked: dict[str, int] = field(default_factory=dict)
    _waiting_since: float = 0.0
    _tick: int = -1

    def join(self, node: str) -> None:
        if node not in self.members:
            self.members.add(node)
            self.dropped.discard(node)
            log.info("lockstep: %s joined", node)

    def leave(self, node: str) -> None:
        self.members.discard(node)
        self._acked.pop(node, None)

    def begin(self, tick: int, now_wall: float) -> None:
        """The master has published `tick`; start waiting for its acks."""
        self._tick = tick
        self._waiting_since = now_wall

    def ack(self, node: str, tick: int) -> None:
        self._acked[node] = max(tick, self._acked.get(node, -1))
        if node in self.dropped:
            # a dropped node rejoins only once it has caught up with the current tick; a late ack for an
            # old tick would make it pending again and stall the team for another ack_timeout
            if tick < self._tick:
                return
            self.dropped.discard(node)
            log.warning("lockstep: %s is back (acked tick %d) and rejoins", node, tick)
        self.members.add(node)

    def pending(self) -> set[str]:
        """Members that have not yet acked the current tick."""
        return {n for n in self.members if self._acked.get(n, -1) < self._tick}

    def ready(self, now_wall: float) -> bool:
        """True when the next tick may be published; drops members silent past the timeout."""
        late = self.pending()
        if not late:
            return True
        if now_wall - self._waiting_since >= self.ack_timeout:
            for node in sorted(late):
                log.warning("lockstep: %s did not ack tick %d within %.1f s; dropped from the lockstep set",
                            node, self._tick, self.ack_timeout)
                self.members.discard(node)
                self.dropped.add(node)
            return True
        return False


class LockstepParticipant:
    """Makes a node a lockstep member: runs tick handlers, then acks the tick.

    Handlers registered with :meth:`on_tick` run on the node's thread when a
    ``clock`` message arrives; the ack is published after the last handler
    returns. A node that needs more time for a tick (e.g. waiting for the frame
    of that tick) calls :meth:`hold` in the handler and :meth:`release` later.
    """

    def __init__(self, node, *, lockstep: bool = True) -> None:  # node: protege.runtime.node.Node
        self.node = node
        self.clock = SimClock()
        self.lockstep = lockstep
        self._handlers: list[Callable[[int, float], None]] = []
        self._held: set[int] = set()
        self._lock = threading.Lock()
        self._ack_pub = node.publisher(node.keys.ack(node.name), Ack, express=True)
        node.subscribe(node.keys.clock(), Clock, self._on_clock, depth=4096)
        if lockstep:
            node._declared.append(node.session.liveliness().declare_token(node.keys.lockstep(node.name)))

    def on_tick(self, handler: Callable[[int, float], None]) -> None:
        self._handlers.append(handler)

    def hold(self, tick: int) -> None:
        with self._lock:
            self._held.add(tick)

    def release(self, tick: int) -> None:
        with self._lock:
            self._held.discard(tick)
        self._ack(tick)

    def _on_clock(self, message: Clock, _key: str) -> None:
        if message.tick <= self.clock.tick:  # a re-sent tick: we did it already, just ack again
            with self._lock:
                held = message.tick in self._held
            if not held:
                self._ack(message.tick)
            return
        self.clock.update(message)
        for handler in self._handlers:
            self.node._call(handler, message.tick, message.t)
        with self._lock:
            held = message.tick in self._held
        if not held:
            self._ack(message.tick)

    def _ack(self, tick: int) -> None:
        if self.lockstep:
            self._ack_pub.put(Ack(node=self.node.name, tick=tick))


class ClockMaster:
    """The sim's side of the clock: publishes ticks, and in lockstep waits for the acks.

    Lockstep members announce themselves with a liveliness token on
    ``lockstep/<node>``; the master learns the set from those tokens (a token
    that disappears, i.e. a crashed node, leaves the set at once) and from the
    acks themselves.
    """

    def __init__(self, node, params: ClockParams = ClockParams()) -> None:
        import zenoh  # local: keep this module importable for pure tests

        self.node = node
        self.params = params
        self.lockstep = params.mode == "lockstep"
        self.barrier = LockstepBarrier(ack_timeout=params.ack_timeout)
        self.tick = -1
        self.t = 0.0
        self._pub = node.publisher(node.keys.clock(), Clock, express=True)
        node.subscribe(node.keys.acks(), Ack, self._on_ack, depth=4096)
        self._lock = threading.Lock()
        self._last: Clock | None = None
        self._last_sent = 0.0

        def on_token(sample: "zenoh.Sample") -> None:
            member = node.keys.node_of(str(sample.key_expr))
            with self._lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    self.barrier.join(member)
                else:
                    log.warning("lockstep: %s went away; no longer waited for", member)
                    self.barrier.leave(member)
            node._wake.set()

        node._declared.append(node.session.liveliness().declare_subscriber(
            node.keys.all_lockstep(), on_token, history=True))

    def _on_ack(self, message: Ack, _key: str) -> None:
        with self._lock:
            self.barrier.ack(message.node, message.tick)

    def members(self) -> set[str]:
        with self._lock:
            return set(self.barrier.members)

    def wait_for(self, expected: set[str], timeout: float | None = None) -> set[str]:
        """Spin until every expected lockstep node has joined; returns the ones still missing."""
        deadline = time.monotonic() + (self.params.join_timeout if timeout is None else timeout)
        while time.monotonic() < deadline and not self.node.stopping:
            missing = expected - self.members()
            if not missing:
                return set()
            self.node.spin_once(0.05)
        return expected - self.members()

    def ready(self) -> bool:
        """May the next tick be published? (Always, outside lockstep.)"""
        if not self.lockstep or self.tick < 0:
            return True
        now = time.monotonic()
        with self._lock:
            if self.barrier.ready(now):
                return True
        if now - self._last_sent >= self.params.resend_interval and self._last is not None:
            self._pub.put(self._last)  # a member may have joined after the tick went out
            self._last_sent = now
        return False

    def publish_tick(self) -> Clock:
        """Advance sim time by one dt and publish the tick."""
        self.tick += 1
        self.t = self.tick * self.params.dt
        with self._lock:
            self.barrier.begin(self.tick, time.monotonic())
        message = Clock(tick=self.tick, t=self.t, dt=self.params.dt, lockstep=self.lockstep)
        self._pub.put(message)
        self._last, self._last_sent = message, time.monotonic()
        return message

    def dropped(self) -> set[str]:
        with self._lock:
            return set(self.barrier.dropped)

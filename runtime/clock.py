"""Time: real time and sim time behind one interface, and lockstep.

Nodes ask a :class:`TimeSource` for ``now()``; under a sim clock that is the
time of the last ``clock`` tick, under real time it is the wall clock. In
*lockstep* the clock master (the sim) publishes tick k+1 only after every
lockstep node has acked tick k, so a team runs as fast as its slowest node and
results do not depend on machine load (as CARLA's synchronous mode or Gazebo's
lockstep). A node that stops acking is reported and, after a timeout, dropped
from the set instead of being waited on forever; it rejoins with its next ack.

Anything on the network can publish, so neither side believes a message just
because it decodes:

* the master takes an ack's sender from its key (``ack/<node>``; under the
  secure config the router's ACL lets only that identity publish there), refuses
  acks of another run or ahead of the current tick, and counts only the nodes
  the team file expects (``expected``); in lockstep it *waits* while the
  expected nodes are gone (a router outage, a crashed node being restarted)
  instead of free-running through episodes nobody sees, and says so;
* a follower (:class:`LockstepParticipant`) refuses a tick that jumps ahead or
  belongs to another run unless (1) a *different* message of the same stream
  confirms it, a later tick or the master's numbered re-send of the same tick
  (a forged message sent twice is one message twice: no confirmation), and
  (2) the run it follows has been silent for ``switch_quiet`` (a live clock is
  never switched, however many messages a forger sends). On a confirmed new
  run (a restarted sim) it resets and tells its node (:meth:`on_reset`).

:class:`LockstepBarrier` is the pure bookkeeping (tested without zenoh);
:class:`LockstepParticipant` and :class:`ClockMaster` wire nodes to it over the
``clock``/``ack`` keys.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Protocol

from .config import ConfigError, build_params
from .messages import Ack, Clock
from .trace import tracer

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
    max_tick_jump: int = 150  # ticks a follower takes in one step; a bigger jump (or a new run) waits for confirmation
    switch_quiet: float = 1.0  # s of wall time the followed run must be silent before a follower takes a jump or a
    # new run: longer than any gap of a live master (it re-sends every resend_interval), shorter than a sim restart
    rejoin_wait: float = 20.0  # s of wall time the master waits for an expected member whose token vanished (restart)
    wait_report: float = 5.0  # s of wall time between "waiting for the team" warnings while the clock waits
    gap_report: float = 2.0  # s of wall time without a tick after which a follower reports the gap when ticks resume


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
    if clock.max_tick_jump < 1:
        raise ConfigError(f"{where}.max_tick_jump", f"{clock.max_tick_jump} must be at least 1")
    if not clock.switch_quiet >= 0:
        raise ConfigError(f"{where}.switch_quiet", f"{clock.switch_quiet} must not be negative")
    return clock


def new_run_id() -> str:
    """A fresh run id (epoch) for a sim that starts: random, so a restarted sim never reuses one."""
    return os.urandom(6).hex()


def consistent(message: Clock) -> bool:
    """A clock message that could be real: finite, positive dt, tick >= 0 and t = tick * dt."""
    if message.tick < 0 or not (math.isfinite(message.t) and math.isfinite(message.dt)) or message.dt <= 0:
        return False
    expected = message.tick * message.dt
    return abs(message.t - expected) <= 1e-6 * max(1.0, abs(expected))


class TimeSource(Protocol):
    def now(self) -> float: ...


class WallClock:
    """Real time: seconds since the epoch (what a real camera's timestamps use)."""

    def now(self) -> float:
        return time.time()


def confirms(candidate: Clock, message: Clock, max_tick_jump: int) -> bool:
    """`message` is a consistent successor of `candidate` in one stream: same run and dt, and a later tick (at
    most `max_tick_jump` on) or the same tick re-sent with a higher ``resend``. Never the same message again."""
    if message.run != candidate.run or message.dt != candidate.dt:
        return False
    if message.tick == candidate.tick:
        return message.resend > candidate.resend
    return candidate.tick < message.tick <= candidate.tick + max_tick_jump


class SimClock:
    """Sim time: the time of the latest ``clock`` tick followed, and the rules for following one.

    :meth:`judge` says what a clock message is to a follower (pure but for the
    wall clock, so the node's input bounds can keep a second follower judging
    samples in arrival order): ``follow``, ``resend`` (a tick already followed), or why
    not: ``inconsistent`` (t is not tick * dt), ``jump`` (too far ahead) or
    ``run`` (another run). A jump or a new run is followed only when a different
    message confirms it (:func:`confirms`) *and* the followed run has been silent
    for ``switch_quiet`` s of `wall` time: while the real clock is live, nothing
    anyone publishes moves a follower off it.
    """

    def __init__(self, max_tick_jump: int = ClockParams.max_tick_jump, switch_quiet: float = ClockParams.switch_quiet,
                 wall: Callable[[], float] = time.monotonic) -> None:
        self.tick = -1
        self.t = 0.0
        self.run = ""
        self.max_tick_jump = max_tick_jump
        self.switch_quiet = switch_quiet
        self._wall = wall
        self._candidate: Clock | None = None
        self._heard = -math.inf  # wall time a message of the followed run last came (followed or re-sent)

    def judge(self, message: Clock) -> str:
        if not consistent(message):
            return "inconsistent"
        following = self.tick >= 0
        if following and message.run == self.run:
            if message.tick <= self.tick:
                self._heard = self._wall()
                return "resend"
            if message.tick - self.tick <= self.max_tick_jump:
                return "follow"
        elif not following and message.tick <= self.max_tick_jump:
            return "follow"  # a fresh start near tick 0
        c = self._candidate
        self._candidate = message
        if c is not None and confirms(c, message, self.max_tick_jump) and (
                not following or self._wall() - self._heard >= self.switch_quiet):
            return "follow"  # confirmed, and the run we follow has gone quiet (a restarted sim, a lost backlog)
        return "run" if following and message.run != self.run else "jump"

    def update(self, message: Clock) -> None:
        self._candidate = None
        self._heard = self._wall()
        if message.run != self.run:
            self.tick, self.t, self.run = message.tick, message.t, message.run
        elif message.tick > self.tick:
            self.tick, self.t = message.tick, message.t

    def reset(self) -> None:
        self.tick, self.t, self.run = -1, 0.0, ""

    def now(self) -> float:
        return self.t


#: Why the master refused an ack (counted as rejected/<ack key>/<reason>).
ACK_REFUSALS = ("sender", "unexpected", "run", "ahead")


@dataclass
class LockstepBarrier:
    """Which lockstep nodes have acked which tick; who is late, dropped, gone; whether to wait.

    ``expected`` (the team file's lockstep nodes; None = whoever announces itself)
    limits who counts. With it, the barrier also waits while none of the expected
    nodes is an acking member (they are all gone: a router outage) and, for up to
    ``rejoin_wait`` s, for an acking member whose token vanished (a crash being
    restarted); :attr:`waiting_for` says why it waits.
    """

    ack_timeout: float = ClockParams.ack_timeout
    expected: set[str] | None = None
    rejoin_wait: float = ClockParams.rejoin_wait
    members: set[str] = field(default_factory=set)
    dropped: set[str] = field(default_factory=set)
    absent: dict[str, float] = field(default_factory=dict)  # expected member whose token vanished -> since (wall)
    waiting_for: str = ""  # why the last ready() said no beyond pending acks ("" = it did not)
    _acked: dict[str, int] = field(default_factory=dict)
    _joined: dict[str, float] = field(default_factory=dict)  # when a member joined (wall), for its first timeout
    _waiting_since: float = 0.0
    _tick: int = -1

    def allowed(self, node: str) -> bool:
        return self.expected is None or node in self.expected

    def join(self, node: str, now_wall: float | None = None) -> bool:
        """A node announced itself; False (ignored) when the team does not expect it. A node joining while
        a tick waits gets its own ack_timeout from `now_wall` (it has only just heard of the tick)."""
        if not self.allowed(node):
            return False
        self.absent.pop(node, None)
        if node not in self.members:
            self.members.add(node)
            self.dropped.discard(node)
            if now_wall is not None:
                self._joined[node] = now_wall
            log.info("lockstep: %s joined", node)
        return True

    def leave(self, node: str, now_wall: float = 0.0) -> None:
        """A node's token vanished. An expected member that was acking is waited for (rejoin_wait)."""
        if node in self.members and self.expected is not None and node in self.expected:
            self.absent[node] = now_wall
        self.members.discard(node)
        self._acked.pop(node, None)

    def begin(self, tick: int, now_wall: float) -> None:
        """The master has published `tick`; start waiting for its acks."""
        self._tick = tick
        self._waiting_since = now_wall

    def ack(self, node: str, tick: int) -> str | None:
        """Count an ack; returns why it was refused (``unexpected``, ``ahead``), or None."""
        if not self.allowed(node):
            return "unexpected"
        if tick > self._tick:
            return "ahead"  # nobody can have finished a tick that was not published
        self._acked[node] = max(tick, self._acked.get(node, -1))
        if node in self.dropped:
            # a dropped node rejoins only once it has caught up with the current tick; a late ack for an
            # old tick would make it pending again and stall the team for another ack_timeout
            if tick < self._tick:
                return None
            self.dropped.discard(node)
            log.warning("lockstep: %s is back (acked tick %d) and rejoins", node, tick)
        self.absent.pop(node, None)
        self.members.add(node)
        return None

    def pending(self) -> set[str]:
        """Members that have not yet acked the current tick."""
        return {n for n in self.members if self._acked.get(n, -1) < self._tick}

    def ready(self, now_wall: float) -> bool:
        """True when the next tick may be published; drops members silent past the timeout."""
        self.waiting_for = ""
        late = self.pending()
        if late:
            overdue = {n for n in late if now_wall - max(self._waiting_since, self._joined.get(n, -math.inf))
                       >= self.ack_timeout}
            if overdue != late:
                return False
            for node in sorted(late):
                log.warning("lockstep: %s did not ack tick %d within %.1f s; dropped from the lockstep set",
                            node, self._tick, self.ack_timeout)
                self.members.discard(node)
                self.dropped.add(node)
        if self.expected is None:
            return True
        for node, since in list(self.absent.items()):
            if now_wall - since >= self.rejoin_wait:
                log.warning("lockstep: %s has been gone %.0f s; the clock goes on without it", node, now_wall - since)
                del self.absent[node]
        if self.absent:
            self.waiting_for = f"{', '.join(sorted(self.absent))} to come back (gone, not dropped)"
            return False
        if self.expected and not (self.members & self.expected):
            self.waiting_for = f"the team: none of {', '.join(sorted(self.expected))} is acking"
            return False
        return True


#: What a follower refuses, and what it logs.
_REFUSALS = {
    "inconsistent": "its t is not tick * dt",
    "jump": "a jump of more than {jump} ticks: taken once a later message confirms it and the followed run has "
            "been silent for {quiet} s",
    "run": "a new run: taken once a later message confirms it and the followed run has been silent for {quiet} s",
}


class LockstepParticipant:
    """Makes a node a lockstep member: runs tick handlers, then acks the tick.

    Handlers registered with :meth:`on_tick` run on the node's thread when a
    ``clock`` message arrives; the ack is published after the last handler
    returns. A node that needs more time for a tick (e.g. waiting for the frame
    of that tick) calls :meth:`hold` in the handler and :meth:`release` later.
    Handlers registered with :meth:`on_reset` run when the clock restarts (a
    new run: time goes back to 0), before the first tick of the new run.
    """

    def __init__(self, node, *, lockstep: bool = True, params: ClockParams = ClockParams(),
                 wall: Callable[[], float] = time.monotonic) -> None:
        self.node = node  # protege.runtime.node.Node
        self.clock = SimClock(params.max_tick_jump, params.switch_quiet, wall)
        self._wall = wall
        self.lockstep = lockstep
        self.params = params
        self._handlers: list[Callable[[int, float], None]] = []
        self._reset_handlers: list[Callable[[str], None]] = []
        self._held: set[int] = set()
        self._lock = threading.Lock()
        self._last_wall: float | None = None
        self._last_refusal_log = -math.inf
        self._clock_key = node.keys.clock()
        self.trace = tracer(node.name)  # bench_team's hop timestamps (runtime/trace.py); None: off
        bounds = getattr(node, "bounds", None)
        if bounds is not None:  # the node's input bounds judge received ticks by the same rules
            bounds.follow_clock(SimClock(params.max_tick_jump, params.switch_quiet, wall))
        # block, not drop: the members' acks of one tick reach the router together, and zenoh's default drops
        # an express sample whose queue toward the sim is full for 1 ms (a descheduled router on a busy host);
        # a lost ack stalls the whole team until the tick's re-send (resend_interval). An ack is ~40 bytes.
        self._ack_pub = node.publisher(node.keys.ack(node.name), Ack, express=True, block=True)
        node.subscribe(self._clock_key, Clock, self._on_clock, depth=4096)
        if lockstep:
            node._declared.append(node.session.liveliness().declare_token(node.keys.lockstep(node.name)))

    def on_tick(self, handler: Callable[[int, float], None]) -> None:
        self._handlers.append(handler)

    def on_reset(self, handler: Callable[[str], None]) -> None:
        """Call ``handler(new_run)`` when a new run is followed: everything stamped with the old time is stale."""
        self._reset_handlers.append(handler)

    def hold(self, tick: int) -> None:
        with self._lock:
            self._held.add(tick)
        if self.trace is not None:
            self.trace.mark("hold", tick)

    def release(self, tick: int) -> None:
        with self._lock:
            self._held.discard(tick)
        self._ack(tick)

    def _refuse(self, reason: str, message: Clock, detail: str) -> None:
        self.node.counters.add(f"rejected/{self._clock_key}/{reason}")
        now = self._wall()
        if now - self._last_refusal_log >= self.params.wait_report:
            self._last_refusal_log = now
            self.node.log.warning("clock: refused tick %d of run %r (%s); following tick %d of run %r",
                                  message.tick, message.run, detail, self.clock.tick, self.clock.run)

    def _on_clock(self, message: Clock, _key: str) -> None:
        verdict = self.clock.judge(message)
        if verdict in _REFUSALS:
            self._refuse(verdict, message, _REFUSALS[verdict].format(jump=self.params.max_tick_jump,
                                                                     quiet=self.params.switch_quiet))
            return
        if verdict == "resend":  # a re-sent tick: we did it already, just ack again
            with self._lock:
                held = message.tick in self._held
            if not held:
                self._ack(message.tick)
            return
        now_wall = self._wall()
        if self._last_wall is not None and now_wall - self._last_wall >= self.params.gap_report:
            self.node.counters.add("clock/gaps")
            self.node.log.warning("clock: ticks resumed after %.1f s without one (tick %d -> %d)",
                                  now_wall - self._last_wall, self.clock.tick, message.tick)
        self._last_wall = now_wall
        if self.trace is not None:
            self.trace.mark("tick_in", message.tick)
        if self.clock.tick >= 0 and message.run != self.clock.run:
            self.node.log.warning("clock: a new run %r (was %r at tick %d): time restarts at tick %d; resetting",
                                  message.run, self.clock.run, self.clock.tick, message.tick)
            self.node.counters.add("clock/resets")
            with self._lock:
                self._held.clear()
            self.clock.reset()
            self.clock.update(message)
            for reset in self._reset_handlers:
                self.node._call(reset, message.run)
        elif self.clock.tick >= 0 and message.tick > self.clock.tick + 1:
            self.node.counters.add("clock/skipped", message.tick - self.clock.tick - 1)
        self.clock.update(message)
        for handler in self._handlers:
            self.node._call(handler, message.tick, message.t)
        with self._lock:
            held = message.tick in self._held
        if not held:
            self._ack(message.tick)

    def _ack(self, tick: int) -> None:
        if self.lockstep:
            self._ack_pub.put(Ack(node=self.node.name, tick=tick, run=self.clock.run))
            if self.trace is not None:
                self.trace.mark("ack", tick)


class ClockMaster:
    """The sim's side of the clock: publishes ticks, and in lockstep waits for the acks.

    Lockstep members announce themselves with a liveliness token on
    ``lockstep/<node>``; the master learns the set from those tokens (a token
    that disappears, i.e. a crashed node, leaves the set at once) and from the
    acks themselves. ``expected`` (the team's lockstep nodes) limits who counts:
    anyone else's token or ack is logged, counted and ignored.
    """

    def __init__(self, node, params: ClockParams = ClockParams(), *, expected: Iterable[str] | None = None,
                 run: str | None = None) -> None:
        import zenoh  # local: keep this module importable for pure tests

        self.node = node
        self.params = params
        self.lockstep = params.mode == "lockstep"
        self.run = run or new_run_id()
        self.expected = set(expected) if expected is not None else None
        self.barrier = LockstepBarrier(ack_timeout=params.ack_timeout, expected=self.expected,
                                       rejoin_wait=params.rejoin_wait)
        self.tick = -1
        self.t = 0.0
        self.trace = tracer(node.name)  # bench_team's hop timestamps (runtime/trace.py); None: off
        self._pub = node.publisher(node.keys.clock(), Clock, express=True)
        node.subscribe(node.keys.acks(), Ack, self._on_ack, depth=4096)
        self._lock = threading.Lock()
        self._last: Clock | None = None
        self._last_sent = 0.0
        self._warned: set[tuple[str, str]] = set()
        self._waiting_since: float | None = None
        self._last_wait_report = -math.inf
        self._ended = False
        self._departed: list[str] = []  # members whose token vanished, not yet reported

        def on_token(sample: "zenoh.Sample") -> None:
            key = str(sample.key_expr)
            member = node.keys.node_of(key)
            with self._lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    joined = self.barrier.join(member, time.monotonic())
                else:
                    joined = True
                    if member in self.barrier.members:
                        self._departed.append(member)  # judged on the node's thread (_report_departures)
                    self.barrier.leave(member, time.monotonic())
            if not joined:
                self._reject(key, "unexpected", f"{member} is not a lockstep node of this team; its token is ignored")
            node._wake.set()

        node._declared.append(node.session.liveliness().declare_subscriber(
            node.keys.all_lockstep(), on_token, history=True))

    def end(self) -> None:
        """No more ticks: the members that leave from now on are expected to."""
        self._ended = True
        self._report_departures()

    def _report_departures(self) -> None:
        """Log the members that went away: a warning while the clock runs, DEBUG once the team is stopping.

        Why here and not in the token callback: when the team stops, members' tokens can vanish while this
        node's own SIGTERM is still pending; on the node's thread its handler runs first, so ``ending`` is
        already true (the launcher also signals the sim before the others)."""
        if not self._departed:  # the hot path (every ready()): no lock when nobody left
            return
        with self._lock:
            gone, self._departed = self._departed, []
        for member in gone:
            log.log(logging.DEBUG if self.ending else logging.WARNING, "lockstep: %s went away", member)

    @property
    def ending(self) -> bool:
        """The clock is over or its node is stopping (a member going away then is no warning)."""
        return self._ended or bool(getattr(self.node, "stopping", False))

    def _reject(self, key: str, reason: str, text: str) -> None:
        self.node.counters.add(f"rejected/{key}/{reason}")
        if (key, reason) not in self._warned:  # logged once per key and reason: a flood must not flood the log
            self._warned.add((key, reason))
            log.warning("lockstep: %s (%s)", text, key)

    def _on_ack(self, message: Ack, key: str) -> None:
        sender = self.node.keys.node_of(key)
        if message.node != sender:
            self._reject(key, "sender", f"an ack on {sender}'s key names {message.node!r}")
            return
        if message.run != self.run:
            self._reject(key, "run", f"{sender} acked tick {message.tick} of run {message.run!r}, not {self.run!r}")
            return
        with self._lock:
            refused = self.barrier.ack(sender, message.tick)
            current = self.tick
        if refused is None and self.trace is not None:
            self.trace.mark(f"ack_in/{sender}", message.tick)
        if refused == "ahead":
            self._reject(key, refused, f"{sender} acked tick {message.tick}, ahead of the current tick {current}")
        elif refused:
            self._reject(key, refused, f"{sender} is not a lockstep node of this team; its ack is ignored")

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

    @property
    def waiting(self) -> str:
        """Why the clock is waiting beyond a tick's acks ("" = it is not)."""
        with self._lock:
            return self.barrier.waiting_for

    def ready(self) -> bool:
        """May the next tick be published? (Always, outside lockstep.)"""
        self._report_departures()
        if not self.lockstep or self.tick < 0:
            return True
        now = time.monotonic()
        with self._lock:
            ok = self.barrier.ready(now)
            why = self.barrier.waiting_for
        if ok:
            if self._waiting_since is not None:
                log.warning("lockstep: the team is back after %.1f s; the clock goes on from tick %d",
                            now - self._waiting_since, self.tick)
                self._waiting_since = None
            return True
        if why:
            if self._waiting_since is None:
                self._waiting_since = now
                self.node.counters.add("clock/waits")
            if now - self._last_wait_report >= self.params.wait_report:
                self._last_wait_report = now
                log.warning("lockstep: the clock waits at tick %d for %s (%.0f s so far)", self.tick, why,
                            now - self._waiting_since)
        if now - self._last_sent >= self.params.resend_interval and self._last is not None:
            # a member may have joined after the tick went out; numbered, so a re-send is a different message
            # (what confirms a new run to its followers: a message repeated by anyone else confirms nothing)
            self._last = dataclasses.replace(self._last, resend=self._last.resend + 1)
            self._pub.put(self._last)
            self._last_sent = now
        return False

    def publish_tick(self) -> Clock:
        """Advance sim time by one dt and publish the tick."""
        self.tick += 1
        self.t = self.tick * self.params.dt
        with self._lock:
            self.barrier.begin(self.tick, time.monotonic())
        message = Clock(tick=self.tick, t=self.t, dt=self.params.dt, lockstep=self.lockstep, run=self.run)
        self._pub.put(message)
        self._last, self._last_sent = message, time.monotonic()
        if self.trace is not None:
            self.trace.mark("clock", self.tick)
        return message

    def dropped(self) -> set[str]:
        with self._lock:
            return set(self.barrier.dropped)

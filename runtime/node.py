"""Node lifecycle: the thin process shell around a pure core.

A :class:`Node` opens one zenoh session, declares its liveliness token, publishes
a heartbeat (:class:`~protege.runtime.messages.NodeStatus`) and dispatches
subscriptions on its own thread, never on zenoh's: the zenoh callback only
bounds the size, copies the payload out and enqueues it, so neither a slow
handler nor decoding stalls the network (zenoh's thread goes back to the
socket while the node thread decodes). The node thread decodes and checks
what arrived in arrival order across its subscriptions (the input bounds are
stateful: an episode reset or a new clock run changes what a pose may be),
then hands each subscription's messages to its handler. Malformed
payloads are dropped and counted per key (logged once per key). SIGINT/SIGTERM
stop :meth:`Node.spin`, and leaving the ``with`` block undeclares everything
and closes the session.

Usage::

    with Node("sim", keys=Keys("demo"), zenoh=ZenohSettings.from_env()) as node:
        pub = node.publisher(node.keys.clock(), Clock)
        node.subscribe(node.keys.acks(), Ack, on_ack)
        node.every(1 / 30, step)
        node.spin()
"""

from __future__ import annotations

import argparse
import collections
import faulthandler
import itertools
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Generic, Iterable, Sequence, TypeVar

import zenoh

from .bounds import BoundsParams, InputBounds, Rejected, decode_bounded, field_from_env, unpacker
from .config import ConfigError
from .keys import Keys
from .messages import CameraFrame, DetectionFrame, Message, NodeStatus
from .trace import flush_traces, tracer
from .zconfig import ZenohSettings, open_session

if TYPE_CHECKING:
    from .clock import LockstepParticipant

M = TypeVar("M", bound=Message)
C = TypeVar("C")
log = logging.getLogger("protege.node")

#: Default seconds between heartbeats (NodeStatus).
HEARTBEAT_PERIOD = 1.0
#: Environment variable with the launcher's pid: a node whose launcher died stops itself (no orphans).
PARENT_ENV = "PROTEGE_PARENT_PID"
#: Environment variable naming the directory where each node touches ``<node>`` at every heartbeat: the
#: launcher (which never opens zenoh) tells a hung node (process alive, heartbeat stopped) from a busy one.
HEARTBEAT_DIR_ENV = "PROTEGE_HEARTBEAT_DIR"
#: Environment variable naming the run's state folder (the launcher sets it): what a restarted node resumes
#: from (the sim's episode journal, the imitator's learned state).
STATE_DIR_ENV = "PROTEGE_STATE_DIR"
#: The sim's episode journal in that folder (sim/referee.py Journal): the launcher's summary reads it.
SIM_JOURNAL = "sim-episodes.jsonl"
#: Default depth of a subscription's queue; the oldest sample is dropped (and counted) past it.
QUEUE_DEPTH = 256
#: Samples decoded at a time before their handlers run: few decoded messages are alive at once (a backlog stays
#: undecoded bytes, which the garbage collector does not walk), and the handlers are not starved by a flood.
DECODE_BATCH = 64
#: Exit status by which a node says its config is wrong: the launcher does not restart it (it cannot help).
CONFIG_ERROR_EXIT = 2
#: Seconds a handler may keep the loop after SIGINT/SIGTERM before the signal interrupts it: a node stops within
#: about this long whatever a handler is stuck in (pure Python; a blocking C call ends first).
STOP_GRACE = 1.0
#: Exit status of a node whose handler had to be interrupted to stop it.
STUCK_EXIT = 3
#: Signal on which a launched node writes every thread's Python stack to stderr (its log), even when its main
#: thread is stuck in C: what the launcher sends a node that outlived its grace period or stopped its heartbeat,
#: just before it SIGKILLs it, so the log says where it was stuck.
STACK_DUMP_SIGNAL = signal.SIGUSR1
#: Seconds a process's node may spend undeclaring and closing its zenoh session once it stops: past it the
#: node writes its threads' stacks to its log and exits without it (with its exit code). zenoh's teardown can
#: deadlock (a callback in flight as the session closes); the node's own work is done by then, and a process
#: that ends drops its links and tokens. Shorter than the launcher's grace period, so a node whose only trouble
#: is a stuck teardown ends on its own.
TEARDOWN_TIMEOUT = 1.5


class Counters:
    """Thread-safe named counters a node reports in its heartbeat."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values: collections.Counter[str] = collections.Counter()

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._values[name] += n

    def get(self, name: str) -> int:
        with self._lock:
            return self._values.get(name, 0)

    def set(self, name: str, value: int) -> None:
        """A gauge rather than a count (e.g. a bus' own drop counter, copied in)."""
        with self._lock:
            self._values[name] = value

    def total(self, prefix: str) -> int:
        """Sum of every counter whose name starts with `prefix` (e.g. ``rejected/``)."""
        with self._lock:
            return sum(v for k, v in self._values.items() if k.startswith(prefix))

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


#: Counter prefixes that mean a sample or a call was lost, refused or failed (the stop line names them).
PROBLEM_COUNTERS = ("dropped/", "rejected/", "overflow/", "handler_errors/")


def problem_summary(counters: dict[str, int], prefix: str = "", top: int = 2) -> str:
    """One short line of what went wrong, by kind, with the biggest counters of each:
    ``rejected 3 (vision/main/detections/too_fast 3), overflow 12 (clock 12)``; "" when nothing did.

    With `prefix` (the team's key prefix) only samples on the team's keys count, shown without it, and
    handler errors: a node's own routine filtering (``filtered/worldview/low_confidence/tank``, low-confidence
    poses) is no news at the end of every run. Why not the whole dict: dozens of keys; it goes to DEBUG."""
    parts = []
    for kind in PROBLEM_COUNTERS:
        named = []
        for key, value in counters.items():
            if not key.startswith(kind) or not value:
                continue
            name = key[len(kind):]
            if prefix and kind != "handler_errors/":
                if not name.startswith(prefix + "/"):
                    continue
                name = name[len(prefix) + 1:]
            named.append((value, name))
        if not named:
            continue
        named.sort(key=lambda vn: (-vn[0], vn[1]))
        biggest = ", ".join(f"{name} {value}" for value, name in named[:top]) + (", ..." if len(named) > top else "")
        parts.append(f"{kind[:-1].replace('_', ' ')} {sum(v for v, _ in named)} ({biggest})")
    return ", ".join(parts)


class TypedPublisher(Generic[M]):
    """A zenoh publisher that only takes one message type and sets its encoding."""

    def __init__(self, publisher: zenoh.Publisher, message_type: type[M], counters: Counters, key: str) -> None:
        self._pub = publisher
        self._type = message_type
        self._counters = counters
        self._sent = f"sent/{key}"  # built once: put() is on every publishing hot path
        self.key = key

    def put(self, message: M) -> None:
        if type(message) is not self._type and not isinstance(message, self._type):
            raise TypeError(f"{self.key} carries {self._type.__name__}, not {type(message).__name__}")
        self._pub.put(message.encode())
        self._counters.add(self._sent)

    def put_raw(self, payload: bytes) -> None:
        """Publish pre-encoded bytes (the caller vouches they are a valid message)."""
        self._pub.put(payload)
        self._counters.add(self._sent)

    def matched(self) -> bool:
        """True when at least one subscriber matches this key (tests wait on it instead of sleeping)."""
        return bool(self._pub.matching_status.matching)


@dataclass
class _Subscription:
    key: str
    message_type: type[Message] | None  # None: raw bytes
    handler: Callable[[Any, str], None]
    arrived: collections.deque  # (arrival number, payload, key) as zenoh delivered them, not yet decoded
    queue: collections.deque  # (arrival number, message, key) decoded and within bounds, for the handler
    zsub: Any = None


class Node:
    """Base of every protege process. Use as a context manager."""

    role = "node"

    def __init__(
        self,
        name: str,
        *,
        keys: Keys,
        zenoh_settings: ZenohSettings | None = None,
        heartbeat_period: float = HEARTBEAT_PERIOD,
        session: zenoh.Session | None = None,
        bounds: BoundsParams = BoundsParams(),
    ) -> None:
        self.name = name
        self.keys = keys
        self.log = logging.getLogger(f"protege.{name}")
        self.counters = Counters()
        self.state = "starting"
        self._settings = zenoh_settings or ZenohSettings.from_env()
        self._session: zenoh.Session | None = session
        self._owns_session = session is None
        self._heartbeat_period = heartbeat_period
        self._subs: list[_Subscription] = []
        self._arrivals = itertools.count()  # numbers every sample as it arrives, across subscriptions
        self._declared: list[Any] = []
        self._timers: list[list[Any]] = []  # [next_due, period, fn]
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._round = 0  # dispatch rounds begun (spin_once): tells a handler stuck in one round from a busy loop
        self._in_round = False
        self._interrupting = False  # the stop watchdog re-delivered the signal: the handler raises SystemExit
        self._owns_process = False  # it installed the signal handlers: it may end the process (TEARDOWN_TIMEOUT)
        #: The process's exit status as the node's work ended (what a stuck teardown exits with).
        self.exit_code = 0
        self._warned_keys: set[str] = set()
        self._warned_lock = threading.Lock()
        self._started = time.monotonic()
        self._status_pub: TypedPublisher[NodeStatus] | None = None
        self.trace = tracer(name)  # bench_team's hop timestamps (runtime/trace.py); None: off
        #: Set by a subclass that follows the sim clock; then :meth:`now` is sim time.
        self.participant: LockstepParticipant | None = None
        self._closers: list[tuple[Callable[[], None], str]] = []
        #: What every subscription refuses before its handler sees it (runtime/bounds.py). The field comes
        #: from the launcher ($PROTEGE_FIELD); a node that knows it from its config sets ``bounds.field``.
        self.bounds = InputBounds(bounds, field=field_from_env(), now=self.now,
                                  sim_clock=lambda: self.participant is not None)
        self._unpack = {False: unpacker(bounds, bounds.max_payload), True: unpacker(bounds, bounds.max_camera_payload)}

    # ------------------------------------------------------------ lifecycle
    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("node is not open: use it as a context manager")
        return self._session

    def __enter__(self) -> "Node":
        if self._session is None:
            self._session = open_session(self._settings)
        self._status_pub = self.publisher(self.keys.status(self.name), NodeStatus)
        self.every(self._heartbeat_period, self.publish_status)
        parent = os.environ.get(PARENT_ENV)
        if parent and parent.isdigit():
            self.every(0.5, lambda: self._check_parent(int(parent)))
        try:
            self.open()
        except BaseException:
            self.__exit__(None, None, None)  # a half-open node must not leak its session and tokens
            raise
        # alive only once open() has declared the node's subscriptions: whoever waits for the token
        # (the sim before the first episode) can rely on the node hearing what comes next
        self._declared.append(self.session.liveliness().declare_token(self.keys.alive(self.name)))
        self.state = "running"
        return self

    def wait_for_nodes(self, names: set[str], timeout: float) -> set[str]:
        """Spin until every node in `names` holds its liveliness token; returns the ones still missing."""
        deadline = time.monotonic() + timeout
        missing = set(names)
        while missing and not self.stopping:
            replies = self.session.liveliness().get(self.keys.all_alive(), timeout=1.0)
            alive = {self.keys.node_of(str(r.ok.key_expr)) for r in replies if r.ok is not None}
            missing = set(names) - alive
            if not missing or time.monotonic() >= deadline:
                break
            self.spin_once(0.1)
        return missing

    def open(self) -> None:
        """Subclass hook, called once the session is up: declare the node's publishers and subscriptions."""

    def now(self) -> float:
        """The node's clock: sim time of the last tick under a sim clock, else wall time (epoch seconds)."""
        if self.participant is not None:
            return self.participant.clock.now()
        return time.time()

    def close_on_exit(self, close: Callable[[], None], what: str) -> None:
        """Call ``close()`` first when the node exits (e.g. its hardware adapter); a failure is logged and
        the shutdown goes on, because a failing wire must not keep the session open."""
        self._closers.append((close, what))

    def __exit__(self, *exc: object) -> None:
        while self._closers:
            close, what = self._closers.pop()
            try:
                close()
            except Exception as err:
                self.log.warning("closing %s failed: %s", what, err)
        self.state = "stopping"
        try:
            self.publish_status()
        except Exception:
            pass
        counters = self.counters.snapshot()
        self.log.debug("stopped: %s", counters)
        problems = problem_summary(counters, self.keys.prefix)
        if problems:  # what a person should know at the end: samples this node refused or lost
            self.log.info("stopped; %s", problems)
        done = self._guard_teardown(_exit_status(exc[1], self.exit_code)) if self._owns_process else None
        try:
            for sub in self._subs:
                if sub.zsub is not None:
                    _undeclare(sub.zsub)
            for obj in reversed(self._declared):
                _undeclare(obj)
            self._subs.clear()
            self._declared.clear()
            if self._owns_session and self._session is not None:
                self._session.close()
                self._session = None
        finally:
            if done is not None:
                done.set()

    def _guard_teardown(self, status: int) -> threading.Event:
        """Start the watch on the zenoh teardown (TEARDOWN_TIMEOUT); set the returned event when it is over."""
        done = threading.Event()

        def watch() -> None:
            if done.wait(TEARDOWN_TIMEOUT):
                return
            try:
                self.log.error("zenoh teardown (undeclaring, closing the session) still busy after %.1f s: exiting "
                               "without it (status %d); every thread's stack follows", TEARDOWN_TIMEOUT, status)
                flush_traces()  # os._exit runs no atexit hook
                sys.stdout.flush()
                sys.stderr.flush()
                faulthandler.dump_traceback(file=sys.__stderr__ or 2, all_threads=True)
            except Exception:  # nothing may keep the process from ending
                pass
            finally:
                os._exit(status)

        threading.Thread(target=watch, name="teardown-watchdog", daemon=True).start()
        return done

    def install_signal_handlers(self, grace: float = STOP_GRACE) -> None:
        """Make SIGINT and SIGTERM end :meth:`spin` (main thread only).

        The loop sees the stop between handlers; if a handler is still running `grace` s later (a loop over
        10^12 ticks, a bug), the signal is delivered again to the main thread and raises SystemExit there, so the
        node leaves its ``with`` block (undeclaring everything) instead of ignoring the signal until SIGKILL.
        The node then owns its process: a zenoh teardown stuck past TEARDOWN_TIMEOUT ends the process."""
        main = threading.main_thread().ident
        self._owns_process = True

        def _handler(signum: int, frame: Any) -> None:
            if self._interrupting:
                self._interrupting = False
                where = f"{frame.f_code.co_filename}:{frame.f_lineno} ({frame.f_code.co_name})" if frame else "?"
                self.log.error("still busy in a handler %.1f s after %s, at %s: interrupting it", grace,
                               signal.Signals(signum).name, where)
                raise SystemExit(STUCK_EXIT)
            # every node gets one when the team stops: news only when debugging
            self.log.debug("received %s, stopping", signal.Signals(signum).name)
            first = not self._stop.is_set()
            self.stop()
            if first and self._in_round:
                threading.Thread(target=self._interrupt_if_stuck, args=(self._round, signum, grace, main),
                                 name="stop-watchdog", daemon=True).start()

        signal.signal(signal.SIGINT, _handler)
        signal.signal(signal.SIGTERM, _handler)

    def _interrupt_if_stuck(self, round_: int, signum: int, grace: float, main: int | None) -> None:
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline:
            if not (self._in_round and self._round == round_):
                return  # the round ended: the loop has seen the stop
            time.sleep(min(0.05, grace))
        if self._in_round and self._round == round_ and main is not None:
            self._interrupting = True
            signal.pthread_kill(main, signum)

    def _check_parent(self, pid: int) -> None:
        if os.getppid() != pid:
            self.log.warning("launcher (pid %d) is gone; stopping", pid)
            self.stop()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # ------------------------------------------------------------ pub/sub
    def publisher(self, key: str, message_type: type[M], *, express: bool = False,
                  priority: zenoh.Priority | None = None, block: bool = False) -> TypedPublisher[M]:
        """A typed publisher on `key`. ``block=True`` waits instead of dropping under congestion
        (what lockstep wants for camera frames); the default drops, as zenoh does."""
        kwargs: dict[str, Any] = {"encoding": zenoh.Encoding(message_type.zenoh_encoding()), "express": express}
        if priority is not None:
            kwargs["priority"] = priority
        if block:
            kwargs["congestion_control"] = zenoh.CongestionControl.BLOCK
        pub = self.session.declare_publisher(key, **kwargs)
        self._declared.append(pub)
        return TypedPublisher(pub, message_type, self.counters, key)

    def subscribe(self, key: str, message_type: type[M], handler: Callable[[M, str], None], *,
                  depth: int = QUEUE_DEPTH) -> None:
        """Call ``handler(message, key)`` on the node's thread for each valid sample on `key` that is within
        the node's input bounds (runtime/bounds.py); the rest are counted (``dropped/<key>`` when malformed,
        ``rejected/<key>/<reason>`` when out of bounds) and never reach the handler."""
        self._subscribe(key, message_type, handler, depth)

    def subscribe_raw(self, key: str, handler: Callable[[bytes, str], None], *, depth: int = QUEUE_DEPTH) -> None:
        """Like :meth:`subscribe`, but hands over the payload bytes undecoded (only their size is bounded)."""
        self._subscribe(key, None, handler, depth)

    def _warn_once(self, key: str, text: str, *args: Any) -> None:
        with self._warned_lock:
            first = key not in self._warned_keys
            self._warned_keys.add(key)
        if first:
            self.log.warning(text, *args)

    def accept(self, message_type: type[M] | None, payload: bytes, key: str) -> Any:
        """Decode `payload` (raw: None as the type) within the node's bounds: the message, or None when it
        was dropped or rejected (and counted). What subscriptions and query replies go through."""
        if message_type is None:
            if len(payload) > self.bounds.params.max_camera_payload:
                self.counters.add(f"rejected/{key}/too_large")
                self._warn_once(f"{key}#too_large", "rejecting a %d-byte sample on %s (logged once)", len(payload), key)
                return None
            return payload
        try:
            message = decode_bounded(message_type, payload, self.bounds.params,
                                     self._unpack[message_type is CameraFrame])
        except Rejected as exc:
            self._reject(key, exc.reason, str(exc))
            return None
        except Exception as exc:  # DecodeError, or a decoder's own bug: either way, not zenoh's problem
            self.counters.add(f"dropped/{key}")
            self._warn_once(key, "dropping malformed sample on %s (logged once per key): %s", key, exc)
            return None
        return self.bounds.check(message, lambda reason: self._reject(key, reason))

    def _reject(self, key: str, reason: str, detail: str = "") -> None:
        self.counters.add(f"rejected/{key}/{reason}")
        self._warn_once(f"{key}#{reason}", "rejecting %s on %s (logged once per key and reason)%s", reason, key,
                        f": {detail}" if detail else "")

    def _subscribe(self, key: str, message_type: type[Message] | None, handler: Callable[[Any, str], None],
                   depth: int) -> None:
        sub = _Subscription(key, message_type, handler, collections.deque(maxlen=depth),
                            collections.deque(maxlen=depth))
        p = self.bounds.params
        limit = p.max_camera_payload if message_type in (None, CameraFrame) else p.max_payload
        arrived, number, wake = sub.arrived, self._arrivals.__next__, self._wake
        exact = key if "*" not in key and "$" not in key else None  # a key without wildcards is every sample's key

        def on_sample(sample: zenoh.Sample) -> None:
            # runs on a zenoh thread: bound the size, copy out, enqueue, wake; never block, never raise
            try:
                sample_key = exact or str(sample.key_expr)
                size = len(sample.payload)
                if size > limit:  # before even copying it out of zenoh
                    self._reject(sample_key, "too_large", f"{size} bytes, more than {limit}")
                    return
                if len(arrived) == depth:
                    self.counters.add(f"overflow/{sample_key}")  # the oldest goes
                arrived.append((number(), sample.payload.to_bytes(), sample_key))
            except Exception:  # nothing from a sample may reach zenoh's thread
                self.counters.add(f"dropped/{key}")
                return
            if not wake.is_set():  # setting an already-set Event still takes its lock
                wake.set()

        sub.zsub = self.session.declare_subscriber(key, on_sample)
        self._subs.append(sub)

    def _take_arrivals(self, batch: int = DECODE_BATCH) -> bool:
        """Decode and check up to `batch` samples that have arrived (False: none had), in arrival order across
        the subscriptions: the input bounds remember (last sightings, the newest tick, an episode reset), so
        they judge samples in the order they came, as if on arrival. Each good message joins its
        subscription's queue; the handlers run in :meth:`spin_once`'s order, as before."""
        waiting = [sub for sub in self._subs if sub.arrived]
        if not waiting:
            return False
        if len(waiting) == 1:  # the common case: nothing to merge
            sub = waiting[0]
            for _ in range(min(len(sub.arrived), batch)):
                n, payload, key = sub.arrived.popleft()
                self._accept_into(sub, n, payload, key)
            return True
        before = next(self._arrivals)  # what arrives while this runs is taken next time: the pass ends
        for _ in range(batch):
            first, first_n = None, before
            for sub in waiting:
                try:
                    n = sub.arrived[0][0]
                except IndexError:
                    continue
                if n < first_n:
                    first, first_n = sub, n
            if first is None:
                break
            n, payload, key = first.arrived.popleft()
            self._accept_into(first, n, payload, key)
        return True

    def _accept_into(self, sub: _Subscription, number: int, payload: bytes, key: str) -> None:
        try:
            message = self.accept(sub.message_type, payload, key)
        except Exception:  # a bug in the bounds must not stop the loop either
            self.counters.add(f"dropped/{key}")
            return
        if message is None:
            return
        if len(sub.queue) == sub.queue.maxlen:
            self.counters.add(f"overflow/{key}")
        sub.queue.append((number, message, key))

    def query(self, key: str, message_type: type[M], timeout: float = 2.0) -> list[M]:
        """Ask whoever serves `key` (a queryable) and return its replies that decode within the node's bounds.

        What a node that (re)starts mid-run uses to learn the present (the sim answers ``episode`` with the
        running episode's events). No queryable: [] at once."""
        out: list[M] = []
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is None:
                continue
            message = self.accept(message_type, reply.ok.payload.to_bytes(), str(reply.ok.key_expr))
            if message is not None:
                out.append(message)
        return out

    def every(self, period: float, fn: Callable[[], None]) -> None:
        """Run ``fn()`` on the node's thread every `period` seconds of wall time."""
        self._timers.append([time.monotonic() + period, period, fn])
        self._wake.set()

    # ------------------------------------------------------------ loop
    def spin_once(self, timeout: float = 0.05) -> int:
        """Dispatch what is queued and the timers that are due; wait up to `timeout` if idle."""
        self._round += 1
        self._in_round = True
        try:
            return self._dispatch(timeout)
        finally:
            self._in_round = False

    def _due(self, message: Any) -> bool:
        """May `message` be handled now? A capture (detections, a pose, a camera frame) waits until this node
        has handled the last tick before it: what a node following the sim clock (:attr:`participant`) knows
        when it acts on tick k is exactly what was captured before t_k (a lockstep frame of t_k is seen at
        k + 1: one frame late, as a real camera's is), whichever of the tick and the capture reached it first.
        A capture farther ahead of the tick than the input bounds' ``max_future`` (another run's time, a forgery
        they let through: they judge by the newest tick received, this by the one handled) is not held: its
        handler judges it."""
        p = self.participant
        if p is None:
            return True
        t = getattr(message, "t_capture", None)
        if t is None:
            return True
        horizon = self.bounds.params.max_future
        if p.clock.tick < 0:  # before the first tick: what the first ticks are about waits for them
            return t < -1e-9 or t > horizon
        now = p.clock.t
        return t < now + p.params.dt - 1e-9 or t > now + horizon

    def _dispatch(self, timeout: float) -> int:
        handled = 0
        # the handlers in arrival order across the subscriptions (a clock tick before the detections that came
        # after it), at most a queue's worth per subscription and round: a flood on one key (faster than its
        # handler) starves neither the other keys nor the timers, the heartbeat among them; what cannot wait
        # overflows, counted. A capture stamped after this node's tick waits for the tick (_due).
        slots = [[sub, sub.queue.maxlen or QUEUE_DEPTH, False] for sub in self._subs]  # [sub, budget, held]
        passes = sum(s[1] for s in slots) // DECODE_BATCH + 1  # decoding is bounded by the budgets too
        held = False
        while True:
            best = None
            best_n = 0
            for slot in slots:
                q = slot[0].queue
                if q and slot[1] > 0 and not slot[2] and (best is None or q[0][0] < best_n):
                    best, best_n = slot, q[0][0]
            if best is None:
                if passes <= 0 or not self._take_arrivals():
                    break
                passes -= 1
                continue
            sub = best[0]
            q = sub.queue
            # alone with samples (queues fill only in _take_arrivals, above): a run of them without looking again
            run = 1 if held or any(s is not best and s[0].queue for s in slots) else min(len(q), best[1])
            for _ in range(run):
                if not self._due(q[0][1]):
                    best[2] = held = True  # this key waits for a tick (later samples too, in order); others go on
                    break
                best[1] -= 1
                _, message, key = q.popleft()
                if self.trace is not None and sub.message_type is DetectionFrame:
                    ms = round(1000 * message.t_capture)
                    self.trace.mark("det_in_ms", ms)
                    self._call(sub.handler, message, key)
                    self.trace.mark("det_done_ms", ms)
                else:
                    self._call(sub.handler, message, key)
                handled += 1
                if held:  # that handler may have been the tick a held key waits for: look at it again
                    held = False
                    for slot in slots:
                        slot[2] = False
        now = time.monotonic()
        next_due = now + timeout
        for timer in self._timers:
            if timer[0] <= now:
                timer[0] = max(timer[0] + timer[1], now)  # no burst of catch-up calls after a stall
                self._call(timer[2])
                handled += 1
            next_due = min(next_due, timer[0])
        if handled == 0 and not self._stop.is_set():
            self._in_round = False  # waiting is not being stuck
            self._wake.wait(max(0.0, next_due - time.monotonic()))
            self._wake.clear()
        return handled

    def spin(self, duration: float | None = None) -> None:
        """Dispatch until :meth:`stop` (or a signal), or for `duration` seconds."""
        deadline = None if duration is None else time.monotonic() + duration
        while not self._stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            self.spin_once()

    def _call(self, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:
            name = getattr(fn, "__qualname__", repr(fn))
            self.counters.add(f"handler_errors/{name}")
            self.log.exception("handler %s failed; the node keeps running", name)

    # ------------------------------------------------------------ status
    def status(self) -> NodeStatus:
        return NodeStatus(
            node=self.name,
            role=self.role,
            state=self.state,
            pid=os.getpid(),
            t_wall=time.time(),
            uptime=time.monotonic() - self._started,
            counters=self.counters.snapshot(),
        )

    def publish_status(self) -> None:
        if self._status_pub is not None:
            self._status_pub.put(self.status())
        if self.state == "running":
            self._beat(time.time())

    def quiet_for(self, seconds: float) -> None:
        """Tell the launcher this node's loop will be busy (no heartbeat) for up to `seconds` (a long training),
        so it is not taken for hung until then."""
        self._beat(time.time() + seconds)

    def _beat(self, until: float) -> None:
        beat_dir = os.environ.get(HEARTBEAT_DIR_ENV)
        if not beat_dir:
            return
        try:
            path = os.path.join(beat_dir, self.name)
            with open(path, "a"):
                pass
            if os.stat(path).st_mtime < until:  # never pull back a quiet_for promise
                os.utime(path, (until, until))
        except OSError:
            pass  # the launcher's run directory went away: nothing to tell it


def _exit_status(exc: object, exit_code: int) -> int:
    """The exit status of a process whose node's ``with`` block ended with `exc` (None: it ended normally)."""
    if exc is None:
        return exit_code
    if isinstance(exc, SystemExit):
        code = exc.code
        return code if isinstance(code, int) else 0 if code is None else 1
    return 1


def _undeclare(obj: Any) -> None:
    try:
        obj.undeclare()
    except Exception:
        pass


def release_zenoh(declared: Iterable[Any], session: zenoh.Session | None = None) -> None:
    """Undeclare publishers/subscribers (None skipped), then close `session` if given, ignoring errors:
    a shutdown must finish even when the router is already gone."""
    for obj in declared:
        if obj is not None:
            _undeclare(obj)
    if session is not None:
        try:
            session.close()
        except Exception:
            pass


def run_node_cli(
    prog: str,
    description: str,
    load: Callable[[str], C],
    run: Callable[[C, argparse.Namespace], int],
    argv: Sequence[str] | None = None,
    *,
    what: str = "node",
    extra_args: Callable[[argparse.ArgumentParser], None] | None = None,
) -> int:
    """The ``python -m <module> --config <file>`` shell every launched node shares.

    A config that `load` rejects is reported on stderr and exits
    CONFIG_ERROR_EXIT, which the launcher does not restart (it would only fail
    again); otherwise the exit status is what ``run(config, args)`` returns.
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--config", required=True, help=f"the {what} config file the launcher wrote")
    if extra_args is not None:
        extra_args(parser)
    args = parser.parse_args(argv)
    try:
        config = load(args.config)
    except ConfigError as exc:
        where = "" if exc.path == args.config else f"{args.config}: "  # a file error already names the file
        print(f"{what} config {where}{exc}", file=sys.stderr)
        return CONFIG_ERROR_EXIT
    return run(config, args)


def configure_logging(name: str, level: str | int | None = None) -> None:
    """Plain one-line logs on stderr; the launcher adds the node prefix and files them."""
    level = level or os.environ.get("PROTEGE_LOG_LEVEL", "INFO")
    logging.basicConfig(level=level, format=f"%(asctime)s %(levelname)s {name}: %(message)s")
    enable_stack_dumps()


def enable_stack_dumps() -> None:
    """Write every thread's stack to stderr on STACK_DUMP_SIGNAL (what the launcher sends before a SIGKILL)."""
    try:
        faulthandler.register(STACK_DUMP_SIGNAL, all_threads=True)
    except (ValueError, OSError, RuntimeError):  # a stderr that is None or has no file descriptor
        pass

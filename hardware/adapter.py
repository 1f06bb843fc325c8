"""The one hardware interface every robot process talks to, and the registry of its backends.

A robot process turns a primitive into motor commands through a
:class:`HardwareAdapter`; which wire carries them (a simulated IR link, CAN
over zenoh, a real CAN bus, a serial IR tower) is a name in the team file,
resolved by :func:`make_adapter`.

Timing. :meth:`HardwareAdapter.execute` never blocks: it sends the command at
once and, for a differential body, *schedules* the stop at the end of the
primitive's duration. The stop (and any repeats or keep-alives the wire needs)
goes out from :meth:`HardwareAdapter.poll`, which the robot process calls from
its loop (``node.every(0.01, adapter.poll)``), so the process stays free to
handle poses while a primitive runs. If the process stops polling, the
receiver's timeout (IR) or the controller's watchdog (CAN) stops the motors:
the wire is safe on its own. Times come from the adapter's ``clock`` (default
``time.monotonic``); under a sim clock pass the sim time source instead.

Backends are found by name in :data:`BACKENDS` ("module:Class", imported only
when used, so a backend whose library is missing does not break the others)
and in the ``protege.adapters`` entry-point group, for third-party backends.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Mapping

from ..runtime.registry import Registry, RegistryError

from .profiles import STOP, ActionCommand, Actuation, BodyProfile, MotorCommand, Primitive

log = logging.getLogger("protege.hardware")

#: Entry-point group through which other packages add adapter backends.
ENTRY_POINT_GROUP = "protege.adapters"

#: Built-in backends: name -> "module:Class". Imported lazily by :func:`adapter_class`.
BACKENDS: dict[str, str] = {
    "sim-ir": "protege.hardware.backends.sim_ir:SimIRAdapter",
    "sim-can": "protege.hardware.backends.sim_can:SimCANAdapter",
    "socketcan": "protege.hardware.backends.socketcan:SocketCANAdapter",
    "serial-ir": "protege.hardware.backends.serial_ir:SerialIRAdapter",
}

Clock = Callable[[], float]


# ------------------------------------------------------------------ errors


class AdapterError(Exception):
    """Base of every hardware adapter error."""


class AdapterUnavailableError(AdapterError):
    """The backend cannot be used here: unknown name, missing library, unsupported platform."""


class AdapterInitError(AdapterError):
    """The backend exists but could not be opened (no device, no router, bad parameters)."""


class AdapterOperationError(AdapterError):
    """A send or read failed on an open adapter, or the adapter is closed."""


class AdapterTimeoutError(AdapterOperationError):
    """The wire did not accept or answer within its timeout."""


class UnknownPrimitiveError(AdapterError, LookupError):
    """The body has no primitive of that name."""

    def __init__(self, body: str, name: str, known: list[str]) -> None:
        self.body, self.name, self.known = body, name, known
        super().__init__(f"{body} body has no primitive {name!r}; its primitives are: {', '.join(known)}")

    def __str__(self) -> str:  # LookupError would quote the message like a key
        return self.args[0]


class InvalidCommandError(AdapterError, ValueError):
    """A raw command the body cannot carry out (wrong kind, speed beyond the body's limit, unknown action)."""


# ------------------------------------------------------------------ values


@dataclass(frozen=True)
class CommandReceipt:
    """What :meth:`HardwareAdapter.execute` sent, and when the primitive ends."""

    seq: int  # per-adapter command number, from 1
    robot: str
    primitive: str  # "" for a raw :meth:`HardwareAdapter.send`
    command: Actuation
    t_sent: float  # adapter clock, s
    t_end: float  # when the stop is due (differential) or the action should be done (legged), s
    stop_scheduled: bool  # a stop will be sent by poll() at t_end


@dataclass(frozen=True)
class AdapterStatus:
    """A snapshot of an adapter, for the robot's status message and for tests."""

    robot: str
    backend: str
    is_open: bool
    healthy: bool  # open and no wire error since the last successful send
    busy: bool  # a primitive is running (its stop or end is still ahead)
    command: Actuation | None  # last command sent (STOP after a stop)
    t: float  # adapter clock when the snapshot was taken
    commands: int = 0  # commands accepted (execute + send + scheduled stops)
    transmissions: int = 0  # packets/frames put on the wire (repeats and keep-alives included)
    errors: int = 0
    last_error: str = ""
    feedback: Mapping[str, Any] = field(default_factory=dict)  # backend-specific readings (encoders, heartbeats)


# ------------------------------------------------------------------ the interface


class HardwareAdapter(ABC):
    """One robot's link to its motors. Use as a context manager; every method is non-blocking.

    Not thread-safe: call it from one thread (the robot node's), poll() included.

    Subclasses implement :meth:`_transmit` (put one command on the wire),
    :meth:`_service` (repeats, keep-alives, reading feedback; called by poll)
    and :meth:`_shutdown`. This class owns primitive lookup, validation,
    stop scheduling and bookkeeping, so every backend behaves the same.
    """

    backend = "abstract"
    #: What a node hands this backend besides its options and clock (make_node_adapter): "session" (the
    #: node's open zenoh session, for a wire carried over zenoh) and "team" (whose key space it uses).
    node_options: ClassVar[frozenset[str]] = frozenset()
    #: Its options' dataclass, checked when a team file is loaded (None: it takes none).
    params_type: ClassVar[type | None] = None

    def __init__(self, robot_id: str, profile: BodyProfile, *, clock: Clock | None = None) -> None:
        self.robot_id = robot_id
        self.profile = profile
        self.clock: Clock = clock or time.monotonic
        self._open = True
        self._seq = 0
        self._command: Actuation | None = None
        self._stop_due: float | None = None
        self._busy_until: float | None = None
        self._commands = 0
        self._transmissions = 0
        self._errors = 0
        self._last_error = ""
        self._healthy = True

    # ---------------------------------------------------------- public API
    def execute(self, primitive: str) -> CommandReceipt:
        """Send the primitive's command now; for a differential body schedule its stop. Supersedes a running one."""
        prim = self._lookup(primitive)
        now = self._now_open()
        self._send_now(prim.command, now)
        stop = self.profile.drive == "differential"
        self._stop_due = now + prim.duration if stop else None
        self._busy_until = now + prim.duration
        return CommandReceipt(self._seq, self.robot_id, prim.name, prim.command, now, now + prim.duration, stop)

    def send(self, actuation: Actuation) -> CommandReceipt:
        """Send a raw command, held until replaced (a scheduled stop is cancelled)."""
        self._validate(actuation)
        now = self._now_open()
        self._send_now(actuation, now)
        self._stop_due = None
        self._busy_until = None
        return CommandReceipt(self._seq, self.robot_id, "", actuation, now, now, False)

    def stop(self) -> CommandReceipt:
        """Stop the motors now (differential) and cancel any scheduled stop."""
        if self.profile.drive != "differential":
            raise InvalidCommandError(f"{self.profile.kind} is a legged body: it stops on its own after each action")
        return self.send(STOP)

    def poll(self, now: float | None = None) -> None:
        """Send what is due (the scheduled stop, repeats, keep-alives) and read feedback. Call it often."""
        if not self._open:
            return
        now = self.clock() if now is None else now
        if self._stop_due is not None and now >= self._stop_due:
            self._stop_due = None
            self._send_now(STOP, now)
        if self._busy_until is not None and now >= self._busy_until:
            self._busy_until = None
        try:
            self._service(now)
        except AdapterError as exc:
            self._record_error(exc)
            raise

    def status(self) -> AdapterStatus:
        now = self.clock()
        busy = self._busy_until is not None and now < self._busy_until
        return AdapterStatus(self.robot_id, self.backend, self._open, self._open and self._healthy and self._wire_ok(),
                             busy,
                             self._command, now, self._commands, self._transmissions, self._errors,
                             self._last_error, self._feedback())

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def primitives(self) -> list[str]:
        return sorted(self.profile.primitives)

    def close(self) -> None:
        """Stop the motors if possible and release the wire. Safe to call more than once."""
        if not self._open:
            return
        try:
            if self.profile.drive == "differential" and self._command not in (None, STOP):
                self._send_now(STOP, self.clock())
        except AdapterError as exc:
            log.warning("%s: could not send the final stop: %s", self.robot_id, exc)
        finally:
            self._open = False
            self._stop_due = self._busy_until = None
            self._shutdown()

    def __enter__(self) -> "HardwareAdapter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_open", False):
            try:
                self.close()
            except Exception:
                pass

    # ---------------------------------------------------------- for subclasses
    @abstractmethod
    def _transmit(self, actuation: Actuation, now: float) -> None:
        """Put `actuation` on the wire now. Raise AdapterOperationError/AdapterTimeoutError on failure."""

    def _service(self, now: float) -> None:
        """Periodic work: repeats, keep-alives, feedback. Default: nothing."""

    @abstractmethod
    def _shutdown(self) -> None:
        """Release the wire (the final stop has already been sent)."""

    def _feedback(self) -> Mapping[str, Any]:
        return {}

    def _wire_ok(self) -> bool:
        """False when the far end reports a fault (e.g. a CAN axis in error). Default: no such report."""
        return True

    def _count_transmission(self, n: int = 1) -> None:
        self._transmissions += n

    def _record_error(self, exc: BaseException) -> None:
        self._errors += 1
        self._healthy = False
        self._last_error = f"{type(exc).__name__}: {exc}"

    # ---------------------------------------------------------- internals
    def _lookup(self, name: str) -> Primitive:
        prim = self.profile.primitives.get(name) if isinstance(name, str) else None
        if prim is None:
            raise UnknownPrimitiveError(self.profile.kind, str(name), self.primitives)
        return prim

    def _now_open(self) -> float:
        if not self._open:
            raise AdapterOperationError(f"the {self.backend} adapter of {self.robot_id} is closed")
        return self.clock()

    def _send_now(self, actuation: Actuation, now: float) -> None:
        try:
            self._transmit(actuation, now)
        except AdapterError as exc:
            self._record_error(exc)
            raise
        self._healthy = True
        self._seq += 1
        self._commands += 1
        self._command = actuation

    def _validate(self, actuation: Actuation) -> None:
        p = self.profile
        if p.drive == "differential":
            if not isinstance(actuation, MotorCommand):
                raise InvalidCommandError(f"{p.kind} is a differential body: send a MotorCommand, not {actuation!r}")
            limit = p.max_wheel_speed
            for side, v in (("left", actuation.left), ("right", actuation.right)):
                if not math.isfinite(v) or (limit > 0 and abs(v) > limit + 1e-9):
                    raise InvalidCommandError(f"{p.kind}: {side} wheel speed {v!r} m/s is beyond the limit "
                                              f"of {limit} m/s")
        else:
            if not isinstance(actuation, ActionCommand):
                raise InvalidCommandError(f"{p.kind} is a legged body: send an ActionCommand, not {actuation!r}")
            known = {prim.command.action for prim in p.primitives.values() if isinstance(prim.command, ActionCommand)}
            if actuation.action not in known:
                raise InvalidCommandError(f"{p.kind} has no action {actuation.action!r}; "
                                          f"it has: {', '.join(sorted(known))}")


# ------------------------------------------------------------------ registry


def _is_adapter(obj: object) -> str:
    return "" if isinstance(obj, type) and issubclass(obj, HardwareAdapter) else "is not a HardwareAdapter"


#: Backends by name: the built-ins, plus the entry-point group's (runtime/registry.py).
REGISTRY = Registry("hardware adapter", ENTRY_POINT_GROUP, BACKENDS, check=_is_adapter)


def known_backends() -> dict[str, str]:
    """Every backend name -> "module:Class": built-ins, then entry points (a built-in name wins)."""
    return REGISTRY.targets()


def adapter_class(name: str) -> type[HardwareAdapter]:
    """Import and return the adapter class registered under `name` (AdapterUnavailableError if it cannot be)."""
    try:
        return REGISTRY.load(name)
    except RegistryError as exc:
        raise AdapterUnavailableError(str(exc)) from exc


def make_adapter(name: str, robot_id: str, profile: BodyProfile, **options: Any) -> HardwareAdapter:
    """Open the adapter `name` for one robot. `options` are the backend's params fields (plus ``clock``)."""
    cls = adapter_class(name)
    return cls(robot_id, profile, **options)


def make_node_adapter(name: str, robot_id: str, profile: BodyProfile, options: Mapping[str, Any], *,
                      clock: Callable[[], float], session: Any = None, team: str = "") -> HardwareAdapter:
    """Open an adapter inside a node process: it keeps the node's clock (sim time under a sim clock), and gets
    what the backend declares it takes from a node (:attr:`HardwareAdapter.node_options`): the node's zenoh
    `session` (unless the options name a router) and the `team`. Explicit `options` always win."""
    cls = adapter_class(name)
    opts = dict(options)
    opts.setdefault("clock", clock)
    if session is not None and "router" not in opts and "session" in cls.node_options:
        opts.setdefault("session", session)
    if team and "team" in cls.node_options:
        opts.setdefault("team", team)
    return make_adapter(name, robot_id, profile, **opts)


def split_options(params_type: type, options: Mapping[str, Any], backend: str) -> Any:
    """Build a backend's frozen params from keyword options, with a clear error for unknown names."""
    names = {f.name for f in dataclasses.fields(params_type)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise AdapterInitError(f"{backend} adapter has no option(s) {', '.join(unknown)}; "
                               f"its options are: {', '.join(sorted(names))}, clock")
    try:
        return params_type(**options)
    except (TypeError, ValueError) as exc:
        raise AdapterInitError(f"{backend} adapter options are not valid: {exc}") from exc

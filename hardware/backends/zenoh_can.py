"""A python-can interface whose "wire" is a zenoh key: CAN frames of one robot on ``robot/<id>/can``.

Why a python-can bus rather than a private transport: python-can's own tools
then watch the simulated CAN traffic exactly as they would a real bus::

    python -m can.logger -i protege -c <robot>          # the team of runs/latest (or $PROTEGE_RUN)
    python -m can.logger -i protege -c <team>/<robot> --bus-kwargs router=tcp/127.0.0.1:7447

(without ``router=``, the router and the team are found like every protege client finds them, see
:mod:`protege.runtime.zconfig`: ``$ZENOH_CONFIG``'s file, else ``$PROTEGE_ROUTER``, else the run folder's
``endpoint`` and ``team`` (``$PROTEGE_RUN``, else the newest ``protege launch``'s ``runs/latest``); with none,
``CanInitializationError`` says so at once. The
interface name ``protege`` comes from the ``can.interface`` entry point in
pyproject.toml; in-process code can construct :class:`ZenohCanBus` directly,
or call :func:`register_python_can_interface` to make ``can.Bus(interface=
"protege")`` work without the installed entry point.

Channel: ``"<team>/<robot>"`` or ``"<robot>"`` (send and receive), or ``"<team>/*"`` or ``"*"`` (and no
channel at all) to listen to every robot of a team (receive only). Every bus instance stamps its frames
with a random sender id, so it does not hear its own frames (unless
``receive_own_messages``) while every other bus on the key does: the key acts
like one shared CAN segment.

A team-wide bus gives each robot its own integer channel (``msg.channel``), so python-can's ASC and
BLF writers log each robot on its own channel (they write ``msg.channel + 1``): numbered in the order of
the ``robots="a,b,c"`` bus kwarg when given, else in the order the robots are first heard (a robot the
kwarg does not name comes after the named ones). :attr:`ZenohCanBus.robot_channels` holds the mapping;
each robot's channel is logged once, at INFO, when its first frame arrives::

    python -m can.logger -i protege -c 'soccer/*' -f soccer.asc --bus-kwargs robots=tank,twin,imitator

A single-robot bus keeps the channel string ``"<team>/<robot>"`` (ASC writers put it on their default
channel, 1).
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
import uuid
from typing import Any, Optional, Sequence

import can
import zenoh

from ...runtime.keys import DEFAULT_ROOT, KeyNameError, Keys, check_chunk
from ...runtime.messages import CanFrame, DecodeError
from ...runtime.node import release_zenoh
from ...runtime.zconfig import (ANY_TEAM, NoTeamError, ZenohConfigError, client_settings_for, find_run, find_team,
                                nowhere, open_session)

log = logging.getLogger("protege.hardware.zenoh_can")

#: python-can interface name (the ``can.interface`` entry point).
INTERFACE_NAME = "protege"
#: Default receive queue depth; the oldest frame is dropped (and counted) beyond it.
RX_QUEUE_SIZE = 4096
#: Seconds shutdown() waits for zenoh to undeclare and close before it leaves that to the process's exit: a
#: teardown that deadlocks (a callback in flight as the session closes) must not keep a program that is
#: stopping, such as python-can's logger on Ctrl-C, from ending.
TEARDOWN_TIMEOUT = 3.0


def frame_from_can(msg: can.Message, sender: str, timestamp: float) -> CanFrame:
    """python-can's message as the wire's :class:`~protege.runtime.messages.CanFrame`."""
    return CanFrame(int(msg.arbitration_id), bool(msg.is_extended_id), int(msg.dlc), bytes(msg.data), timestamp,
                    bool(msg.is_remote_frame), bool(msg.is_error_frame), sender)


def frame_to_can(frame: CanFrame, channel: str) -> can.Message:
    """A received wire frame as python-can's message (``is_rx``)."""
    return can.Message(timestamp=frame.timestamp, arbitration_id=frame.arbitration_id,
                       is_extended_id=frame.is_extended_id, is_remote_frame=frame.is_remote_frame,
                       is_error_frame=frame.is_error_frame, dlc=frame.dlc, data=frame.data, is_rx=True,
                       channel=channel)


def parse_channel(channel: Any, root: str = DEFAULT_ROOT, team: str | None = None) -> tuple[Keys, str | None]:
    """``"<team>/<robot>"`` -> (Keys(team), robot); ``"<team>/*"`` -> (Keys(team), None); ``"<robot>"`` and
    ``"*"`` (or no channel: the whole team) take the team found like every protege client finds it
    (:func:`~protege.runtime.zconfig.find_team`: ``$PROTEGE_TEAM``, else the run folder's), or `team`."""
    if channel is None:
        channel = "*"
    if not isinstance(channel, str) or channel.count("/") > 1 or not channel:
        raise ValueError(f"protege CAN channel must be '<team>/<robot>', '<team>/*', '<robot>' or '*', got {channel!r}")
    if "/" in channel:
        team, robot = channel.split("/")
    else:
        robot = channel
        if team is None:
            found = find_team()
            if found.name == ANY_TEAM:
                why = nowhere() if find_run() is None else "$PROTEGE_TEAM is unset and the run folder names none"
                raise ValueError(f"protege CAN channel {channel!r} names no team ({why}): give '<team>/{channel}'")
            team = found.name
    try:
        keys = Keys(team, root)
        return keys, (None if robot == "*" else check_chunk("robot", robot))
    except KeyNameError as exc:
        raise ValueError(str(exc)) from None


def parse_robots(robots: str | int | Sequence[str | int] | None) -> list[str]:
    """The robots of a ``robots=`` bus kwarg, in order: ``"a,b,c"`` (python-can's ``--bus-kwargs
    robots=a,b,c``; a lone numeric name arrives as an int) or a sequence. ValueError names a bad one."""
    if robots is None:
        return []
    names = [str(r).strip() for r in (str(robots).split(",") if isinstance(robots, (str, int)) else robots)]
    names = [n for n in names if n]
    for name in names:
        try:
            check_chunk("robot", name)
        except KeyNameError as exc:
            raise ValueError(f"robots=: {exc}") from None
    if len(set(names)) != len(names):
        raise ValueError(f"robots= names a robot twice: {','.join(names)}")
    return names


def _show_info(logger: logging.Logger) -> None:
    """Make this module's INFO lines visible where nothing configured logging (python-can's can.logger
    configures none): the robot -> channel mapping is what makes a team-wide ASC log readable."""
    if not logger.hasHandlers():
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(name)s: %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)


class ZenohCanBus(can.BusABC):
    """CAN frames over zenoh. Thread-safe send; frames are received through a bounded queue."""

    def __init__(
        self,
        channel: Any = None,
        can_filters: Optional[can.typechecking.CanFilters] = None,
        *,
        router: str | None = None,
        session: zenoh.Session | None = None,
        root: str = DEFAULT_ROOT,
        receive_own_messages: bool = False,
        rx_queue_size: int = RX_QUEUE_SIZE,
        preserve_timestamps: bool = False,
        robots: str | int | Sequence[str | int] | None = None,
        **kwargs: Any,
    ) -> None:
        try:
            keys, robot = parse_channel(channel, root)
            listed = parse_robots(robots)
        except ValueError as exc:
            raise can.CanInitializationError(str(exc)) from None
        if robot is not None and listed:
            raise can.CanInitializationError(
                f"robots= numbers the robots of a team-wide channel ('{keys.team}/*'), not of {channel!r}")
        self.channel = f"{keys.team}/{robot or '*'}"
        self.key = keys.can(robot) if robot else f"{keys.prefix}/robot/*/can"
        self.listen_only = robot is None
        self._robot_key = (f"{keys.prefix}/robot/", "/can")  # a team-wide key's robot sits between these
        #: robot -> integer channel of its frames (team-wide bus only): the robots= order, then first heard
        self.robot_channels: dict[str, int] = {name: i for i, name in enumerate(listed)}
        self._announced: set[str] = set()
        self._channels_lock = threading.Lock()
        mapping = ", ".join(f"{name}={i + 1}" for name, i in self.robot_channels.items())
        self.channel_info = f"protege zenoh CAN {self.channel}" + (f" (ASC channels {mapping})" if mapping else "")
        if self.listen_only:
            _show_info(log)
        self.sender_id = uuid.uuid4().hex[:12]
        self.receive_own_messages = receive_own_messages
        self.preserve_timestamps = preserve_timestamps
        self.dropped = 0  # malformed samples
        self.overflows = 0  # frames dropped because nobody read them
        self.sent = 0
        self._queue: queue.Queue[can.Message] = queue.Queue(max(1, rx_queue_size))
        self._owns_session = session is None
        if session is None:
            try:  # like `protege spy` and every node: find_router's order, and no team is said at once
                settings = client_settings_for(router, fail_fast=True)
            except NoTeamError as exc:
                raise can.CanInitializationError(f"cannot reach the zenoh router for {self.channel}: {exc}") from None
            try:
                session = open_session(settings)
            except (ZenohConfigError, zenoh.ZError) as exc:
                raise can.CanInitializationError(
                    f"cannot reach the zenoh router for {self.channel} at {settings.where()}: {exc}") from None
        self._session = session
        try:
            self._sub = session.declare_subscriber(self.key, self._on_sample)
            # express and block, like a node's lockstep ack on the same session: the same queue, so a command
            # frame reaches the sim before the ack of its tick (not a tick late when the machine is busy), and a
            # frame is never lost to zenoh's congestion drop (a CAN bus does not lose frames)
            self._pub = None if self.listen_only else session.declare_publisher(
                self.key, encoding=zenoh.Encoding(CanFrame.zenoh_encoding()), express=True,
                congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError as exc:
            if self._owns_session:
                session.close()
            raise can.CanInitializationError(f"cannot declare {self.key}: {exc}") from None
        self._open = True
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # ---------------------------------------------------------- zenoh side
    def _on_sample(self, sample: zenoh.Sample) -> None:
        # zenoh thread: decode, filter, enqueue; never raise
        if not self._open:
            return  # shutting down: in-flight callbacks end at once
        try:
            frame = CanFrame.decode(sample.payload.to_bytes())
        except DecodeError as exc:
            self.dropped += 1
            if self.dropped == 1:
                log.warning("dropping malformed CAN sample on %s (logged once): %s", sample.key_expr, exc)
            return
        if frame.sender == self.sender_id and not self.receive_own_messages:
            return
        try:
            msg = frame_to_can(frame, self.channel if not self.listen_only else self.channel_of(str(sample.key_expr)))
        except (TypeError, ValueError):
            self.dropped += 1
            return
        if not self.preserve_timestamps:
            msg.timestamp = time.time()
        while True:
            try:
                self._queue.put_nowait(msg)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.overflows += 1
                except queue.Empty:
                    pass

    def channel_of(self, key: str) -> int:
        """The integer channel of the robot whose CAN key is `key` (team-wide bus), numbered on first sight."""
        head, tail = self._robot_key
        robot = key[len(head):-len(tail)] if key.startswith(head) and key.endswith(tail) else key
        with self._channels_lock:
            channel = self.robot_channels.get(robot)
            if channel is None:
                channel = self.robot_channels[robot] = max(self.robot_channels.values(), default=-1) + 1
            if robot in self._announced:
                return channel
            self._announced.add(robot)
        log.info("%s: robot %s is CAN channel %d (ASC/BLF channel %d)", self.channel, robot, channel, channel + 1)
        return channel

    # ---------------------------------------------------------- python-can API
    def _recv_internal(self, timeout: Optional[float]) -> tuple[Optional[can.Message], bool]:
        if not self._open:
            raise can.CanOperationError(f"{self.channel_info} is shut down")
        try:
            if timeout is None:
                return self._queue.get(block=True), False
            if timeout <= 0:
                return self._queue.get_nowait(), False
            return self._queue.get(block=True, timeout=timeout), False
        except queue.Empty:
            return None, False

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        if not self._open:
            raise can.CanOperationError(f"{self.channel_info} is shut down")
        if self._pub is None:
            raise can.CanOperationError(f"{self.channel_info} listens to a whole team and cannot send; "
                                        "open '<team>/<robot>' to send")
        if msg.is_fd or msg.dlc > 8:
            raise can.CanOperationError("the protege zenoh CAN bus carries classic CAN frames (8 data bytes at most)")
        stamp = msg.timestamp if (self.preserve_timestamps and msg.timestamp) else time.time()
        try:
            self._pub.put(frame_from_can(msg, self.sender_id, stamp).encode())
        except zenoh.ZError as exc:
            raise can.CanOperationError(f"zenoh put on {self.key} failed: {exc}") from None
        self.sent += 1

    def shutdown(self) -> None:
        if not getattr(self, "_open", False):
            super().shutdown()
            return
        self._open = False
        release = threading.Thread(target=release_zenoh, name="can-bus-teardown", daemon=True,
                                   args=([self._sub, self._pub], self._session if self._owns_session else None))
        release.start()
        release.join(TEARDOWN_TIMEOUT)
        if release.is_alive():
            log.warning("%s: zenoh teardown still busy after %.0f s; leaving it to the process's exit",
                        self.channel_info, TEARDOWN_TIMEOUT)
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return []  # channels are team/robot names, known only to the team file


def register_python_can_interface() -> None:
    """Make ``can.Bus(interface="protege")`` work in this process without the installed entry point."""
    import can.interfaces
    import can.util

    can.interfaces.BACKENDS[INTERFACE_NAME] = (__name__, ZenohCanBus.__name__)
    valid = frozenset(can.interfaces.BACKENDS)
    can.interfaces.VALID_INTERFACES = valid
    can.util.VALID_INTERFACES = valid  # load_config checks this copy
    can.VALID_INTERFACES = valid

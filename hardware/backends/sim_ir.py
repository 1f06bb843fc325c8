"""``sim-ir``: the robot's IR packets go over zenoh, as sent; the sim node decides which ones arrive.

Robot side: :class:`SimIRAdapter` publishes every transmission (first send,
repeats, keep-alives) as an :class:`IRPacket` on ``robot/<id>/ir``. Sim side:
:class:`SimIRReceiverHost` runs the room's :class:`IRChannel` (loss, bursts,
collisions between robots, bit errors) and each robot's :class:`IRReceiver`
(checksum, channel filter, repeat suppression, timeout stop), and hands the
sim the resulting actuations once per step. Loss lives on the sim side so
that what a zenoh tool sees on the key is what the remote sent, and so the
same seed gives the same losses whatever the robots' process timing.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import zenoh

from ...runtime.keys import DEFAULT_ROOT, Keys
from ...runtime.messages import IRPacket
from ...runtime.node import release_zenoh
from ...runtime.zconfig import ZenohConfigError, client_settings_for, open_session
from ..adapter import AdapterInitError, AdapterOperationError, Clock, HardwareAdapter, split_options
from ..ir_link import IRChannel, IRLinkParams, IRReceiver, IRTransmitter, stable_seed
from ..profiles import Actuation, BodyProfile


def link_params(value: IRLinkParams | Mapping[str, Any] | None) -> IRLinkParams:
    """IRLinkParams from params, a team-file table, or None (defaults)."""
    if value is None:
        return IRLinkParams()
    if isinstance(value, IRLinkParams):
        return value
    return IRLinkParams(**dict(value))


@dataclass(frozen=True)
class SimIRParams:
    """sim-ir adapter settings."""

    team: str = "default"  # team whose key space carries the packets
    router: str = ""  # zenoh router endpoint; "" = find it (ZENOH_CONFIG, PROTEGE_ROUTER, newest run, loopback:7447)
    root: str = DEFAULT_ROOT  # key root
    channel: int = 0  # IR channel 0..3; give robots in one room different channels
    seed: int = 0  # transmit-jitter seed (mixed with the robot id)
    link: IRLinkParams | Mapping[str, Any] | None = None  # link settings; must match the sim host's

    def __post_init__(self) -> None:
        object.__setattr__(self, "link", link_params(self.link))


class SimIRAdapter(HardwareAdapter):
    """Publishes IR packets on zenoh for the sim's IR receiver host."""

    backend = "sim-ir"
    node_options = frozenset({"session", "team"})  # its wire is carried over the node's zenoh session
    params_type = SimIRParams  # its options, checked when a team file is loaded

    def __init__(self, robot_id: str, profile: BodyProfile, *, clock: Clock | None = None,
                 session: zenoh.Session | None = None, params: SimIRParams | None = None, **options: Any) -> None:
        super().__init__(robot_id, profile, clock=clock)
        self._open = False  # until the wire is up
        self.params = params or split_options(SimIRParams, options, self.backend)
        link = self.params.link
        assert isinstance(link, IRLinkParams)
        try:
            self.tx = IRTransmitter(link, channel=self.params.channel, max_speed=profile.max_wheel_speed,
                                    seed=stable_seed(self.params.seed, robot_id))
            key = Keys(self.params.team, self.params.root).ir(robot_id)
        except ValueError as exc:
            raise AdapterInitError(f"sim-ir adapter of {robot_id}: {exc}") from exc
        self.sender = f"{robot_id}-{uuid.uuid4().hex[:6]}"
        self._owns_session = session is None
        where = "the node's session"
        try:
            if session is None:
                settings = client_settings_for(self.params.router or None)  # find_router's order
                where = settings.where()
                session = open_session(settings)
            self._session = session
            # express and block, like the node's lockstep ack that follows it on the same session: the same queue,
            # so the sim has the packet before the ack of its tick (a batched packet could trail the ack and land
            # a tick late, by how busy the machine is), and never a loss the IR model did not decide
            self._pub = session.declare_publisher(key, encoding=zenoh.Encoding(IRPacket.zenoh_encoding()),
                                                  express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        except (ZenohConfigError, zenoh.ZError) as exc:
            raise AdapterInitError(f"sim-ir adapter of {robot_id} cannot reach the zenoh router at {where}: "
                                   f"{exc}") from exc
        self.key = key
        self._open = True

    def _publish(self, packets: list) -> None:
        for pk in packets:
            msg = IRPacket(self.robot_id, pk.t, self.sender, pk.data, pk.repeat)
            try:
                self._pub.put(msg.encode())
            except zenoh.ZError as exc:
                raise AdapterOperationError(f"{self.robot_id}: IR publish failed: {exc}") from exc
            self._count_transmission()

    def _transmit(self, actuation: Actuation, now: float) -> None:
        self._publish(self.tx.command(actuation, now))

    def _service(self, now: float) -> None:
        self._publish(self.tx.due(now))

    def has_receiver(self) -> bool:
        """True when some subscriber (the sim's receiver host) matches this robot's IR key."""
        try:
            return bool(self._pub.matching_status.matching)
        except Exception:
            return False

    def _feedback(self) -> Mapping[str, Any]:
        return {"channel": self.params.channel, "key": self.key, "receiver_present": self.has_receiver()}

    def _shutdown(self) -> None:
        try:
            self._publish(self.tx.flush())  # the final stop's repeats
        except AdapterOperationError:
            pass
        release_zenoh([self._pub], self._session if self._owns_session else None)


@dataclass
class SimIRReceiverHost:
    """The sim node's side of sim-ir: the room's IR channel and every robot's receiver.

    Usage in the sim node::

        host = SimIRReceiverHost({"twin": profile("wheeled")}, channels={"twin": 1}, seed=episode_seed)
        host.attach(node)                          # subscribes robot/<id>/ir for each robot
        ...each physics step: for robot, act in host.step(t).items(): world.command(robot, act)
    """

    robots: Mapping[str, BodyProfile]
    params: IRLinkParams | Mapping[str, Any] | None = None
    channels: Mapping[str, int] = field(default_factory=dict)  # robot -> IR channel (default 0)
    seed: int = 0
    clock: Callable[[], float] | None = None  # arrival stamps; None = the t of the last step()

    def __post_init__(self) -> None:
        self.params = link_params(self.params)
        self.channel = IRChannel(self.params, seed=self.seed)
        self.receivers: dict[str, IRReceiver] = {
            robot: IRReceiver(robot, prof, self.channels.get(robot, 0), self.params)
            for robot, prof in self.robots.items()}
        self.unknown = 0  # packets for robots this host does not serve, or with a key/robot mismatch
        self._t = 0.0

    def attach(self, node: Any) -> None:
        """Subscribe each robot's IR key on a protege Node (handlers then run on the node thread)."""
        for robot in self.receivers:
            node.subscribe(node.keys.ir(robot), IRPacket, self.on_packet)

    def on_packet(self, packet: IRPacket, key: str = "") -> None:
        if packet.robot not in self.receivers or (key and key.rsplit("/", 2)[-2] != packet.robot):
            self.unknown += 1
            return
        now = self.clock() if self.clock else self._t
        self.channel.transmit(packet.robot, packet.data, packet.t_sent, packet.sender, repeat=packet.repeat,
                              t_arrive=now)

    def step(self, t: float) -> dict[str, Actuation]:
        """Resolve packets whose air time has passed; run receiver timeouts; return robots whose actuation changed."""
        self._t = t
        changes: dict[str, Actuation] = {}
        for delivery in self.channel.deliver(t):
            if delivery.fate != "delivered":
                continue
            change = self.receivers[delivery.target].feed(delivery.data, t, delivery.sender)
            if change is not None:
                changes[delivery.target] = change
        for robot, receiver in self.receivers.items():
            stop = receiver.poll(t)
            if stop is not None:
                changes[robot] = stop
        return changes

    @property
    def actuations(self) -> dict[str, Actuation | None]:
        return {robot: r.output for robot, r in self.receivers.items()}

    def stats(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for robot, receiver in self.receivers.items():
            link = self.channel.stats.get(robot)
            out[robot] = {**(link.as_dict() if link else {}), **receiver.stats.as_dict()}
        return out

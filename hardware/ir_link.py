"""A lossy infrared link, as a pure model: sender schedule, shared medium, per-robot receiver.

Why a model at all: on the real robots, IR commands get lost (sunlight,
angle, two remotes at once), and a lost command means the robot simply does
not move. The imitator's self-observation filter exists because of it, so
the simulation must lose commands the same way.

Three parts, all deterministic for a given seed:

* :class:`IRTransmitter` (robot side): a new command flips the toggle bit and
  is sent ``repeats`` times, spaced by ``(repeat_slots + channel)`` air times
  plus a little jitter (LEGO-style: the channel-dependent spacing keeps two
  remotes from colliding on every repeat); a held motor command is re-sent
  every ``keepalive_period`` so the receiver's timeout does not fire.
* :class:`IRChannel` (the room): every packet occupies the air for
  ``packet_air_time``; packets of different senders that overlap are both
  lost (collision); each receiver loses packets through its own
  Gilbert-Elliott two-state channel (independent loss in the good state,
  bursts in the bad one); a few survivors get one bit flipped, which the
  receiver's checksum rejects. A packet is resolved once its air time and a
  short settle time have passed, so a later-arriving overlapping packet can
  still collide with it.
* :class:`IRReceiver` (robot's eye): decodes, filters by channel, drops
  repeats of an action already run (toggle bit), and stops the motors when no
  valid packet has arrived for ``receiver_timeout``.
"""

from __future__ import annotations

import random
import zlib
from dataclasses import dataclass, field

from . import ir_protocol
from .profiles import STOP, ActionCommand, Actuation, BodyProfile, MotorCommand


@dataclass(frozen=True)
class IRLinkParams:
    """Every knob of the IR link, sender and receiver side. Team files override by field name."""

    packet_air_time: float = 0.016  # s a 16-bit packet occupies the air (LEGO PF: at most 16 ms)
    loss: float = 0.05  # per-packet loss probability in the good state (independent loss)
    burst_enter: float = 0.01  # per-packet probability good -> bad (Gilbert-Elliott); 0 disables bursts
    burst_exit: float = 0.25  # per-packet probability bad -> good (mean burst = 1 / burst_exit packets)
    loss_bad: float = 0.9  # per-packet loss probability in the bad state
    collisions: bool = True  # overlapping packets of different senders are both lost
    bit_error: float = 0.01  # probability a surviving packet arrives with one bit flipped (checksum rejects it)
    repeats: int = 3  # transmissions per new command (LEGO remotes send several)
    repeat_slots: int = 4  # gap between repeats in air times, plus the sender's channel number
    tx_jitter: float = 0.02  # s, uniform random delay added to each transmission (senders are not in sync)
    keepalive_period: float = 0.2  # s, a held non-zero motor command is re-sent this often
    receiver_timeout: float = 0.5  # s without a valid packet -> the receiver stops the motors
    settle: float = 0.005  # s the medium waits past a packet's air time before resolving it

    def __post_init__(self) -> None:
        for name in ("loss", "burst_enter", "burst_exit", "loss_bad", "bit_error"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"IRLinkParams.{name} is a probability, got {p!r}")
        if self.repeats < 1:
            raise ValueError("IRLinkParams.repeats must be at least 1")
        for name in ("packet_air_time", "keepalive_period", "receiver_timeout"):
            if getattr(self, name) <= 0:
                raise ValueError(f"IRLinkParams.{name} must be positive")
        if self.tx_jitter < 0 or self.settle < 0:
            raise ValueError("IRLinkParams.tx_jitter and settle must not be negative")

    def stationary_loss(self) -> float:
        """Long-run fraction of packets the Gilbert-Elliott channel loses (collisions and bit errors aside)."""
        total = self.burst_enter + self.burst_exit
        bad = self.burst_enter / total if total > 0 else 0.0
        return (1.0 - bad) * self.loss + bad * self.loss_bad

    def repeat_spacing(self, channel: int) -> float:
        return (self.repeat_slots + channel) * self.packet_air_time


def stable_seed(*parts: object) -> int:
    """A seed from names (stable across runs and processes, unlike hash())."""
    return zlib.crc32("/".join(str(p) for p in parts).encode())


# ------------------------------------------------------------------ sender


@dataclass(frozen=True)
class ScheduledPacket:
    t: float  # when it goes on the air (sender clock), s
    data: bytes
    repeat: int  # 0 = first transmission, 1.. = repeats, -1 = keep-alive


class IRTransmitter:
    """Turns commands into timed packets for one robot's channel."""

    def __init__(self, params: IRLinkParams, *, channel: int, max_speed: float, seed: int = 0) -> None:
        if not 0 <= channel < ir_protocol.CHANNELS:
            raise ValueError(f"IR channel {channel!r} is outside 0..{ir_protocol.CHANNELS - 1}")
        self.params = params
        self.channel = channel
        self.max_speed = max_speed
        self._rng = random.Random(seed)
        self._toggle = 1
        self._queue: list[ScheduledPacket] = []
        self._held: bytes | None = None  # packet re-sent as keep-alive
        self._next_keepalive: float | None = None

    def command(self, actuation: Actuation, now: float) -> list[ScheduledPacket]:
        """Start sending a new command (superseding pending repeats); returns what is due now."""
        self._toggle ^= 1
        data = ir_protocol.encode_actuation(actuation, channel=self.channel, toggle=self._toggle,
                                            max_speed=self.max_speed)
        spacing = self.params.repeat_spacing(self.channel)
        self._queue = [ScheduledPacket(now + k * spacing + self._jitter(k), data, k)
                       for k in range(self.params.repeats)]
        moving = isinstance(actuation, MotorCommand) and actuation != STOP
        self._held = data if moving else None
        self._next_keepalive = self._queue[-1].t + self.params.keepalive_period if moving else None
        return self.due(now)

    def due(self, now: float) -> list[ScheduledPacket]:
        """Packets whose time has come, oldest first (keep-alives are added as they fall due)."""
        period = self.params.keepalive_period
        if self._held is not None and self._next_keepalive is not None and \
                now - self._next_keepalive > self.params.receiver_timeout:
            # a stall or a jump of the clock: the receiver has timed out, and a burst of the keep-alives it missed
            # (10^11 of them after a jump to tick 10^12) helps nobody; only the latest goes out
            self._next_keepalive += (now - self._next_keepalive) // period * period
        while self._held is not None and self._next_keepalive is not None and self._next_keepalive <= now:
            self._queue.append(ScheduledPacket(self._next_keepalive, self._held, -1))
            self._next_keepalive += period
        ready = [p for p in self._queue if p.t <= now]
        self._queue = [p for p in self._queue if p.t > now]
        return sorted(ready, key=lambda p: p.t)

    def flush(self) -> list[ScheduledPacket]:
        """Every packet still scheduled (remaining repeats), and no more keep-alives: for a closing sender."""
        rest, self._queue = sorted(self._queue, key=lambda p: p.t), []
        self._held = self._next_keepalive = None
        return rest

    def _jitter(self, k: int) -> float:
        # the first packet goes out at once (jitter only delays it inside the current poll); repeats wander
        return self._rng.uniform(0.0, self.params.tx_jitter) if k > 0 else 0.0


# ------------------------------------------------------------------ medium


class GilbertElliott:
    """Two-state bursty loss: decide this packet's fate in the current state, then maybe switch state."""

    def __init__(self, params: IRLinkParams, rng: random.Random) -> None:
        self.params = params
        self.rng = rng
        self.bad = False

    def lost(self) -> bool:
        p = self.params
        is_lost = self.rng.random() < (p.loss_bad if self.bad else p.loss)
        if self.bad:
            self.bad = self.rng.random() >= p.burst_exit
        else:
            self.bad = self.rng.random() < p.burst_enter
        return is_lost


@dataclass
class IRDelivery:
    """One packet's fate on the air."""

    target: str
    data: bytes  # as received (a bit may have flipped)
    t_sent: float
    sender: str
    fate: str  # "delivered" | "lost" | "collided"
    repeat: int = 0
    _due: float = 0.0


@dataclass
class LinkStats:
    sent: int = 0
    delivered: int = 0
    lost: int = 0
    collided: int = 0
    bit_errors: int = 0
    late_collisions: int = 0  # overlaps noticed after the earlier packet was already delivered

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class IRChannel:
    """The shared air of one room: collisions between senders, per-receiver loss."""

    def __init__(self, params: IRLinkParams | None = None, *, seed: int = 0) -> None:
        self.params = params or IRLinkParams()
        self._seed = seed
        self._rng = random.Random(stable_seed(seed, "bits"))
        self._loss: dict[str, GilbertElliott] = {}
        self._pending: list[IRDelivery] = []
        self._recent: list[IRDelivery] = []  # resolved packets still inside a collision window
        self.stats: dict[str, LinkStats] = {}

    def transmit(self, target: str, data: bytes, t_sent: float, sender: str, *, repeat: int = 0,
                 t_arrive: float | None = None) -> None:
        """A packet for `target` goes on the air at `t_sent`; resolved by :meth:`deliver` after its air time."""
        p = self.params
        stats = self.stats.setdefault(target, LinkStats())
        stats.sent += 1
        channel = self._loss.get(target)
        if channel is None:
            channel = self._loss[target] = GilbertElliott(p, random.Random(stable_seed(self._seed, "loss", target)))
        fate = "lost" if channel.lost() else "delivered"
        packet = IRDelivery(target, bytes(data), t_sent, sender, fate, repeat,
                            (t_sent if t_arrive is None else t_arrive) + p.packet_air_time + p.settle)
        if p.collisions:
            for other in self._pending:
                if other.sender != sender and abs(other.t_sent - t_sent) < p.packet_air_time:
                    other.fate = packet.fate = "collided"
            for other in self._recent:
                if other.sender != sender and abs(other.t_sent - t_sent) < p.packet_air_time:
                    packet.fate = "collided"
                    if other.fate == "delivered":
                        self.stats[other.target].late_collisions += 1
        self._pending.append(packet)

    def deliver(self, now: float) -> list[IRDelivery]:
        """Resolve every packet whose air time (plus settle) has passed; all fates, in send order."""
        ready = [pk for pk in self._pending if pk._due <= now]
        if not ready:
            return []
        self._pending = [pk for pk in self._pending if pk._due > now]
        ready.sort(key=lambda pk: pk.t_sent)
        for pk in ready:
            stats = self.stats[pk.target]
            if pk.fate == "delivered" and self.params.bit_error > 0 and self._rng.random() < self.params.bit_error:
                bit = self._rng.randrange(len(pk.data) * 8)
                flipped = bytearray(pk.data)
                flipped[bit // 8] ^= 1 << (bit % 8)
                pk.data = bytes(flipped)
                stats.bit_errors += 1
            if pk.fate == "delivered":
                stats.delivered += 1
            elif pk.fate == "lost":
                stats.lost += 1
            else:
                stats.collided += 1
        # keep resolved packets one more air time (on the host's clock, like _due) for late overlapping arrivals
        horizon = now - self.params.packet_air_time
        self._recent = [pk for pk in self._recent if pk._due >= horizon] + ready
        return ready


# ------------------------------------------------------------------ receiver


@dataclass
class ReceiverStats:
    valid: int = 0
    corrupt: int = 0  # bad checksum, wrong length, reserved mode
    other_channel: int = 0
    wrong_mode: int = 0  # a motor packet for a legged body or an action for a wheeled one
    duplicates: int = 0  # repeats of an action already run
    timeouts: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class IRReceiver:
    """One robot's IR receiver: packets in, actuation changes out."""

    robot: str
    profile: BodyProfile
    channel: int = 0
    params: IRLinkParams = field(default_factory=IRLinkParams)

    def __post_init__(self) -> None:
        self.stats = ReceiverStats()
        self.output: Actuation | None = STOP if self.profile.drive == "differential" else None
        self._last_valid: float | None = None
        self._last_action: tuple[int, int, float] | None = None  # (toggle, code, t)
        spacing = self.params.repeat_spacing(ir_protocol.CHANNELS - 1)
        # a same-toggle action later than a whole repeat train is a new command, not a repeat
        self._repeat_window = (self.params.repeats - 1) * spacing + self.params.tx_jitter \
            + 2 * self.params.packet_air_time

    def feed(self, data: bytes, t: float, sender: str = "") -> Actuation | None:
        """One packet as received at `t`; returns the new actuation, or None (invalid, repeat, unchanged)."""
        try:
            frame = ir_protocol.decode(data)
        except ir_protocol.IRDecodeError:
            self.stats.corrupt += 1
            return None
        if frame.channel != self.channel:
            self.stats.other_channel += 1
            return None
        differential = self.profile.drive == "differential"
        if (frame.mode == "pwm") != differential:
            self.stats.wrong_mode += 1
            return None
        try:
            actuation = ir_protocol.frame_actuation(frame, self.profile.max_wheel_speed)
        except ir_protocol.IRDecodeError:
            self.stats.corrupt += 1
            return None
        self.stats.valid += 1
        self._last_valid = t
        if differential:
            if actuation == self.output:
                return None
            self.output = actuation
            return actuation
        last = self._last_action
        if last is not None and last[0] == frame.toggle and last[1] == frame.action and t - last[2] < self._repeat_window:
            self.stats.duplicates += 1
            return None
        self._last_action = (frame.toggle, frame.action, t)
        assert isinstance(actuation, ActionCommand)
        self.output = actuation
        return actuation

    def poll(self, t: float) -> Actuation | None:
        """STOP once when the motors run and no valid packet came for ``receiver_timeout``; else None."""
        if self.profile.drive != "differential" or self.output in (None, STOP) or self._last_valid is None:
            return None
        if t - self._last_valid > self.params.receiver_timeout:
            self.stats.timeouts += 1
            self.output = STOP
            return STOP
        return None

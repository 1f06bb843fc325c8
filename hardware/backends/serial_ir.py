"""``serial-ir``: IR packets to a serial IR tower (a USB/serial LED transmitter in the room).

The host schedules every transmission (first send, repeats, keep-alives)
with the same :class:`IRTransmitter` as sim-ir, so a real robot sees the same
packet train as a simulated one; the tower only puts each frame on the air.

Host -> tower frame, 4 bytes::

    0xA5  packet_hi  packet_lo  check      check = packet_hi ^ packet_lo ^ 0x5A

The tower answers 0x06 (ACK) once it has sent a frame, 0x15 (NAK) for a frame
it rejected. Frames not acknowledged within ``ack_timeout`` are counted as
errors and make status() unhealthy (``require_ack = False`` for a mute tower).

Why termios and not pyserial: all this needs is a raw, non-blocking tty at a
fixed baud rate, which the standard library gives on every POSIX system;
pyserial would add a runtime dependency for ~20 lines. Windows is not
supported (the backend then reports itself unavailable).
"""

from __future__ import annotations

import os
import select
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Mapping

from ..adapter import (AdapterInitError, AdapterOperationError, AdapterTimeoutError, AdapterUnavailableError, Clock,
                       HardwareAdapter, split_options)
from ..ir_link import IRLinkParams, IRTransmitter, stable_seed
from ..ir_protocol import PACKET_BYTES
from ..profiles import Actuation, BodyProfile
from .sim_ir import link_params

SYNC = 0xA5
ACK = 0x06
NAK = 0x15
FRAME_BYTES = 4


def tower_frame(packet: bytes) -> bytes:
    """The serial frame that asks the tower to transmit one IR packet."""
    if len(packet) != PACKET_BYTES:
        raise ValueError(f"an IR packet is {PACKET_BYTES} bytes, got {len(packet)}")
    hi, lo = packet[0], packet[1]
    return bytes((SYNC, hi, lo, hi ^ lo ^ 0x5A))


class TowerFrameDecoder:
    """Byte stream -> IR packets, resynchronising on SYNC after garbage (what a tower's firmware does)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.bad_frames = 0

    def feed(self, chunk: bytes) -> list[bytes]:
        self._buf += chunk
        packets: list[bytes] = []
        while len(self._buf) >= FRAME_BYTES:
            if self._buf[0] != SYNC:
                del self._buf[0]
                self.bad_frames += 1
                continue
            _, hi, lo, check = self._buf[:FRAME_BYTES]
            if check != hi ^ lo ^ 0x5A:
                del self._buf[0]
                self.bad_frames += 1
                continue
            packets.append(bytes((hi, lo)))
            del self._buf[:FRAME_BYTES]
        return packets


@dataclass(frozen=True)
class SerialIRParams:
    """serial-ir adapter settings."""

    device: str = "/dev/ttyUSB0"  # the tower's serial device
    baudrate: int = 2400  # bit/s (LEGO-style towers run at 2400)
    channel: int = 0  # IR channel 0..3 of this robot
    seed: int = 0  # transmit-jitter seed (mixed with the robot id)
    write_timeout: float = 0.2  # s a frame may wait for the serial port before AdapterTimeoutError
    require_ack: bool = True  # expect ACK/NAK bytes from the tower
    ack_timeout: float = 0.5  # s before an unacknowledged frame counts as an error
    link: IRLinkParams | Mapping[str, Any] | None = None  # repeats, spacing, keep-alive (same as sim-ir)

    def __post_init__(self) -> None:
        object.__setattr__(self, "link", link_params(self.link))


class SerialIRAdapter(HardwareAdapter):
    backend = "serial-ir"
    params_type = SerialIRParams  # its options, checked when a team file is loaded

    def __init__(self, robot_id: str, profile: BodyProfile, *, clock: Clock | None = None,
                 params: SerialIRParams | None = None, **options: Any) -> None:
        super().__init__(robot_id, profile, clock=clock)
        self._open = False
        self.params = params or split_options(SerialIRParams, options, self.backend)
        link = self.params.link
        assert isinstance(link, IRLinkParams)
        try:
            import termios
            import tty
        except ImportError as exc:
            raise AdapterUnavailableError(f"serial-ir needs a POSIX tty (termios): {exc}") from exc
        try:
            self.tx = IRTransmitter(link, channel=self.params.channel, max_speed=profile.max_wheel_speed,
                                    seed=stable_seed(self.params.seed, robot_id))
        except ValueError as exc:
            raise AdapterInitError(f"serial-ir adapter of {robot_id}: {exc}") from exc
        speed = getattr(termios, f"B{self.params.baudrate}", None)
        if speed is None:
            raise AdapterInitError(f"serial-ir: baud rate {self.params.baudrate} is not supported by this system")
        try:
            fd = os.open(self.params.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise AdapterInitError(f"serial-ir: cannot open {self.params.device}: {exc.strerror}") from exc
        try:
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except (termios.error, OSError) as exc:
            os.close(fd)
            raise AdapterInitError(f"serial-ir: {self.params.device} is not a serial port: {exc}") from exc
        self._fd = fd
        self._awaiting: deque[float] = deque()  # send times of frames not yet acknowledged
        self.acks = 0
        self.naks = 0
        self.missing_acks = 0
        self._open = True

    def _write(self, data: bytes) -> None:
        deadline = time.monotonic() + self.params.write_timeout
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._fd, view)
                view = view[n:]
                continue
            except BlockingIOError:
                pass
            except OSError as exc:
                raise AdapterOperationError(f"serial-ir: write to {self.params.device} failed: {exc}") from exc
            left = deadline - time.monotonic()
            if left <= 0:
                raise AdapterTimeoutError(f"serial-ir: {self.params.device} did not take a frame "
                                          f"within {self.params.write_timeout} s")
            select.select([], [self._fd], [], left)

    def _send_packets(self, packets: list, now: float) -> None:
        for pk in packets:
            self._write(tower_frame(pk.data))
            self._count_transmission()
            if self.params.require_ack:
                self._awaiting.append(now)

    def _read_acks(self, now: float) -> None:
        while True:
            try:
                chunk = os.read(self._fd, 256)
            except BlockingIOError:
                break
            except OSError as exc:
                raise AdapterOperationError(f"serial-ir: read from {self.params.device} failed: {exc}") from exc
            if not chunk:
                break
            for byte in chunk:
                if byte in (ACK, NAK) and self._awaiting:
                    self._awaiting.popleft()
                if byte == ACK:
                    self.acks += 1
                elif byte == NAK:
                    self.naks += 1
                    self._record_error(AdapterOperationError("tower rejected a frame (NAK)"))
        while self._awaiting and now - self._awaiting[0] > self.params.ack_timeout:
            self._awaiting.popleft()
            self.missing_acks += 1
            self._record_error(AdapterTimeoutError("tower did not acknowledge a frame"))

    def _transmit(self, actuation: Actuation, now: float) -> None:
        self._send_packets(self.tx.command(actuation, now), now)

    def _service(self, now: float) -> None:
        self._send_packets(self.tx.due(now), now)
        if self.params.require_ack:
            self._read_acks(now)

    def _feedback(self) -> Mapping[str, Any]:
        return {"device": self.params.device, "acks": self.acks, "naks": self.naks,
                "missing_acks": self.missing_acks, "awaiting_ack": len(self._awaiting)}

    def _shutdown(self) -> None:
        try:
            self._send_packets(self.tx.flush(), self.clock())  # the final stop's repeats
        except AdapterOperationError:
            pass
        try:
            os.close(self._fd)
        except OSError:
            pass

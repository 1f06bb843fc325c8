"""16-bit infrared packets, after LEGO Power Functions, with a Robosapien-style action mode.

Layout (sent most significant nibble first, as two big-endian bytes)::

    nibble 1        nibble 2        nibble 3        nibble 4
    T E C C         (depends on E)                  L L L L
    T toggle: flips for every new command, repeats keep it (a receiver runs
      an action once however many repeats arrive)
    E escape: 1 = combo PWM (two motor outputs), 0 = action mode
    C channel 0..3 (which robot listens)
    L longitudinal redundancy check = 0xF xor n1 xor n2 xor n3

    E = 1, combo PWM: nibble 2 = output B (right wheel), nibble 3 = output A (left wheel),
           each 0 float, 1..7 forward steps, 8 brake, 9..15 backward steps 7..1
    E = 0, action:    nibbles 2-3 = 8-bit action code (high bit set, see actions.py);
           a code with the high bit clear is a reserved mode and is rejected

A motor output is a step in -7..+7 (0 = brake) or ``None`` (float, coast).
Wheel speeds map to steps linearly: step 7 = the body's max wheel speed.
"""

from __future__ import annotations

from dataclasses import dataclass

from .actions import ACTIONS_BY_CODE, action_code
from .profiles import ActionCommand, Actuation, MotorCommand

PACKET_BYTES = 2
MAX_STEP = 7
CHANNELS = 4
_NIBBLE_BRAKE = 8
_NIBBLE_FLOAT = 0


class IRDecodeError(ValueError):
    """Bytes that are not a valid IR packet (length, checksum, reserved mode)."""


@dataclass(frozen=True)
class IRFrame:
    """A decoded IR packet. `left`/`right` for combo PWM, `action` (code) for action mode."""

    channel: int
    toggle: int
    mode: str  # "pwm" | "action"
    left: int | None = None  # step -7..7 (0 = brake) or None = float
    right: int | None = None
    action: int = 0  # 8-bit action code


def lrc(n1: int, n2: int, n3: int) -> int:
    return 0xF ^ n1 ^ n2 ^ n3


def _step_nibble(step: int | None) -> int:
    if step is None:
        return _NIBBLE_FLOAT
    if not isinstance(step, int) or not -MAX_STEP <= step <= MAX_STEP:
        raise ValueError(f"motor step {step!r} is outside -{MAX_STEP}..{MAX_STEP}")
    if step == 0:
        return _NIBBLE_BRAKE
    return step if step > 0 else 16 + step


def _nibble_step(nibble: int) -> int | None:
    if nibble == _NIBBLE_FLOAT:
        return None
    if nibble == _NIBBLE_BRAKE:
        return 0
    return nibble if nibble < 8 else nibble - 16


def _check_header(channel: int, toggle: int) -> None:
    if not 0 <= channel < CHANNELS:
        raise ValueError(f"IR channel {channel!r} is outside 0..{CHANNELS - 1}")
    if toggle not in (0, 1):
        raise ValueError(f"toggle bit must be 0 or 1, got {toggle!r}")


def _pack(n1: int, n2: int, n3: int) -> bytes:
    word = (n1 << 12) | (n2 << 8) | (n3 << 4) | lrc(n1, n2, n3)
    return word.to_bytes(PACKET_BYTES, "big")


def encode_pwm(channel: int, toggle: int, left: int | None, right: int | None) -> bytes:
    _check_header(channel, toggle)
    n1 = (toggle << 3) | (1 << 2) | channel
    return _pack(n1, _step_nibble(right), _step_nibble(left))


def encode_action_code(channel: int, toggle: int, code: int) -> bytes:
    _check_header(channel, toggle)
    if not 0x80 <= code <= 0xFF:
        raise ValueError(f"action code {code!r} must be 0x80..0xFF")
    n1 = (toggle << 3) | channel
    return _pack(n1, code >> 4, code & 0xF)


def decode(data: bytes | bytearray | memoryview) -> IRFrame:
    """Decode one packet; raise IRDecodeError for a wrong length, a bad checksum or a reserved mode."""
    raw = bytes(data)
    if len(raw) != PACKET_BYTES:
        raise IRDecodeError(f"an IR packet is {PACKET_BYTES} bytes, got {len(raw)}")
    word = int.from_bytes(raw, "big")
    n1, n2, n3, n4 = (word >> 12) & 0xF, (word >> 8) & 0xF, (word >> 4) & 0xF, word & 0xF
    if lrc(n1, n2, n3) != n4:
        raise IRDecodeError(f"IR packet {raw.hex()} fails its checksum")
    toggle, escape, channel = n1 >> 3, (n1 >> 2) & 1, n1 & 0x3
    if escape:
        return IRFrame(channel, toggle, "pwm", left=_nibble_step(n3), right=_nibble_step(n2))
    code = (n2 << 4) | n3
    if not code & 0x80:
        raise IRDecodeError(f"IR packet {raw.hex()} uses reserved mode 0x{code:02x}")
    return IRFrame(channel, toggle, "action", action=code)


# ------------------------------------------------------------------ actuation <-> packet


def speed_to_step(speed: float, max_speed: float) -> int:
    """Nearest PWM step for a wheel surface speed (clamped to +-7)."""
    if max_speed <= 0:
        raise ValueError("max wheel speed must be positive to encode a motor command")
    step = round(speed / max_speed * MAX_STEP)
    return max(-MAX_STEP, min(MAX_STEP, int(step)))


def step_to_speed(step: int | None, max_speed: float) -> float:
    return 0.0 if step is None else step / MAX_STEP * max_speed


def encode_actuation(actuation: Actuation, *, channel: int, toggle: int, max_speed: float) -> bytes:
    """The packet for a motor or action command."""
    if isinstance(actuation, MotorCommand):
        return encode_pwm(channel, toggle, speed_to_step(actuation.left, max_speed),
                          speed_to_step(actuation.right, max_speed))
    if isinstance(actuation, ActionCommand):
        return encode_action_code(channel, toggle, action_code(actuation.action))
    raise TypeError(f"cannot encode {actuation!r} as an IR packet")


def frame_actuation(frame: IRFrame, max_speed: float) -> Actuation:
    """What a receiver does with a decoded frame (float and brake both mean zero speed here)."""
    if frame.mode == "pwm":
        return MotorCommand(step_to_speed(frame.left, max_speed), step_to_speed(frame.right, max_speed))
    name = ACTIONS_BY_CODE.get(frame.action)
    if name is None:
        raise IRDecodeError(f"unknown action code 0x{frame.action:02x}")
    return ActionCommand(name)

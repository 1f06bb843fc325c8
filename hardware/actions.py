"""8-bit codes of the legged body's discrete actions, shared by the IR and the CAN encodings.

Modelled on a Robosapien-style remote: every action is one byte with the high
bit set (so an action packet can never be mistaken for a motor packet). The
table is the wire contract; extend it only by adding codes.
"""

from __future__ import annotations

ACTION_CODES: dict[str, int] = {
    "turn_right": 0x80,
    "turn_left": 0x88,
    "step_forward": 0x86,
    "step_backward": 0x87,
    "side_step_left": 0x8A,
    "side_step_right": 0x8B,
    "step_over": 0x8C,
    "stop": 0x8E,
}
ACTIONS_BY_CODE: dict[int, str] = {code: name for name, code in ACTION_CODES.items()}

assert all(code & 0x80 for code in ACTION_CODES.values()), "action codes must have the high bit set"
assert len(ACTIONS_BY_CODE) == len(ACTION_CODES), "action codes must be unique"


def action_code(name: str) -> int:
    try:
        return ACTION_CODES[name]
    except KeyError:
        raise ValueError(f"no wire code for action {name!r}; known actions: {', '.join(sorted(ACTION_CODES))}") \
            from None

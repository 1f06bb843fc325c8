"""Body profiles: what each kind of robot can do, as seen from its motor controller.

A profile is the contract between three parts: the robot process (which turns
a primitive into motor commands through its adapter), the wire backends
(which carry those commands) and the simulator (which turns them into motion).
Physical properties that only the simulator needs (mass, slip, noise) live in
``sim/bodies.py``; everything a real robot's driver also needs lives here.

Units: metres, radians, seconds; wheel speeds are wheel *surface* speeds in m/s.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Mapping, Union


@dataclass(frozen=True)
class MotorCommand:
    """Differential drive set-point: left and right wheel surface speeds, held until replaced or timed out."""

    left: float
    right: float


@dataclass(frozen=True)
class ActionCommand:
    """A discrete action of a legged body (one step, one turn); the body runs it to completion."""

    action: str


Actuation = Union[MotorCommand, ActionCommand]
STOP = MotorCommand(0.0, 0.0)


@dataclass(frozen=True)
class Primitive:
    """One primitive action: what to command and for how long."""

    name: str
    duration: float  # s, how long the command is held (differential) or how long the action takes (legged)
    command: Actuation
    #: nominal body-frame change (forward m, left m, turn rad) when executed cleanly; for docs and tests
    nominal: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class BodyProfile:
    kind: str
    drive: Literal["differential", "legged"]
    primitives: Mapping[str, Primitive]
    hat_height: float  # m, height of the hat marker above the floor
    hat_size: float  # m, side of the hat's black ArUco square
    radius: float  # m, footprint radius (for collisions and spacing)
    wheel_base: float = 0.0  # m, differential drive only
    max_wheel_speed: float = 0.0  # m/s, differential drive only
    extra: Mapping[str, float] = field(default_factory=dict)

    def primitive(self, name: str) -> Primitive:
        try:
            return self.primitives[name]
        except KeyError:
            known = ", ".join(sorted(self.primitives))
            raise KeyError(f"{self.kind} has no primitive {name!r}; it has: {known}") from None


def _diff(name: str, duration: float, left: float, right: float, wheel_base: float) -> Primitive:
    v = (left + right) / 2.0
    w = (right - left) / wheel_base
    return Primitive(name, duration, MotorCommand(left, right), (v * duration, 0.0, w * duration))


def _wheeled() -> BodyProfile:
    base, speed, turn, dur = 0.12, 0.15, 0.08, 0.30
    prims = {
        "forward": _diff("forward", dur, speed, speed, base),
        "backward": _diff("backward", dur, -speed, -speed, base),
        "turn_left": _diff("turn_left", dur, -turn, turn, base),
        "turn_right": _diff("turn_right", dur, turn, -turn, base),
    }
    return BodyProfile("wheeled", "differential", prims, hat_height=0.12, hat_size=0.08, radius=0.075,
                       wheel_base=base, max_wheel_speed=0.25)


def _tank() -> BodyProfile:
    # a 2-inch treaded robot: slower straight line, faster in-place turn, shorter steps
    base, speed, turn, dur = 0.05, 0.09, 0.08, 0.25
    prims = {
        "forward": _diff("forward", dur, speed, speed, base),
        "backward": _diff("backward", dur, -speed, -speed, base),
        "turn_left": _diff("turn_left", dur, -turn, turn, base),
        "turn_right": _diff("turn_right", dur, turn, -turn, base),
    }
    return BodyProfile("tank", "differential", prims, hat_height=0.06, hat_size=0.05, radius=0.035,
                       wheel_base=base, max_wheel_speed=0.15)


def _humanoid() -> BodyProfile:
    # Robosapien-like: discrete steps with sway, and moves a wheeled robot cannot make
    step = 0.6
    prims = {
        "step_forward": Primitive("step_forward", step, ActionCommand("step_forward"), (0.05, 0.0, 0.0)),
        "step_backward": Primitive("step_backward", step, ActionCommand("step_backward"), (-0.04, 0.0, 0.0)),
        "turn_left": Primitive("turn_left", step, ActionCommand("turn_left"), (0.0, 0.0, 0.35)),
        "turn_right": Primitive("turn_right", step, ActionCommand("turn_right"), (0.0, 0.0, -0.35)),
        "side_step_left": Primitive("side_step_left", step, ActionCommand("side_step_left"), (0.0, 0.05, 0.0)),
        "side_step_right": Primitive("side_step_right", step, ActionCommand("side_step_right"), (0.0, -0.05, 0.0)),
        "step_over": Primitive("step_over", 1.2, ActionCommand("step_over"), (0.14, 0.0, 0.0)),
    }
    return BodyProfile("humanoid", "legged", prims, hat_height=0.34, hat_size=0.08, radius=0.07,
                       extra={"sway_amplitude": 0.012})


PROFILES: dict[str, BodyProfile] = {p.kind: p for p in (_wheeled(), _tank(), _humanoid())}


def profile(kind: str) -> BodyProfile:
    try:
        return PROFILES[kind]
    except KeyError:
        raise KeyError(f"unknown body {kind!r}; known bodies: {', '.join(sorted(PROFILES))}") from None

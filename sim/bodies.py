"""Simulated robot bodies: how each kind of robot turns actuations into motion.

A body is driven ONLY by the actuations of its profile (hardware/profiles.py):
``MotorCommand(left, right)`` wheel surface speeds for differential drives,
``ActionCommand(action)`` for the legged humanoid. What a real motor controller
hides from its driver -- mass, traction, slip, noise, the humanoid's sway --
lives here, in one frozen params dataclass per body kind.

Top-down friction: pymunk has no floor, so each robot is tied to its own
kinematic "control" body by a PivotJoint and a GearJoint with ``max_bias = 0``
(pure velocity constraints) and a bounded ``max_force``/torque. Every substep
the control body is given the velocity the drive wants; the joints pull the
robot toward it with at most the floor's traction, so a robot does not drift,
stalls against a wall, and still pushes the ball and other robots by contact.
A differential drive only ever asks for velocity along its heading, which
cancels lateral velocity (its wheels do not slide sideways).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, fields, replace
from typing import Any, ClassVar, Mapping

import numpy as np
import pymunk

from ..hardware.profiles import ActionCommand, Actuation, BodyProfile, MotorCommand, profile
from ..runtime.geometry import Pose2D, wrap_angle

GRAVITY = 9.81  # m/s^2, turns a friction coefficient into a traction force

# pymunk shape-filter categories (bit masks)
CATEGORY_WALL = 0b0001
CATEGORY_ROBOT = 0b0010
CATEGORY_BALL = 0b0100
ALL_CATEGORIES = 0xFFFFFFFF

COLLISION_ROBOT = 1  # pymunk collision_type of robot shapes
COLLISION_BALL = 2
COLLISION_WALL = 3


# ------------------------------------------------------------------ params


@dataclass(frozen=True)
class WheeledParams:
    """Physical properties of the Lego-style differential-drive robot (sim only)."""

    mass: float = 0.9  # kg
    traction: float = 0.8  # floor friction coefficient: max drive/lateral force = traction * mass * g
    turn_traction: float = 0.05  # N m of floor torque per kg: bounds how hard the floor resists/turns the body
    shape_friction: float = 0.5  # pymunk friction of the body's outline against ball, walls, robots
    elasticity: float = 0.1  # bounciness of the body's outline
    wheel_speed_noise: float = 0.03  # std of the relative error of each wheel's speed, drawn per new command
    slip_mean: float = 0.02  # mean fraction of commanded wheel speed lost to slip, per command
    slip_std: float = 0.01  # std of that fraction, drawn per new command
    turn_slip_extra: float = 0.0  # extra slip fraction when the wheels turn in opposite directions
    yaw_drift_std: float = 0.02  # rad/s, std of a heading drift drawn per new (moving) command


@dataclass(frozen=True)
class TankParams(WheeledParams):
    """The small 2-inch treaded robot: light, and its treads slip a lot (skid steering)."""

    mass: float = 0.25  # kg
    traction: float = 0.6  # rubber treads on a mat
    turn_traction: float = 0.05
    wheel_speed_noise: float = 0.06
    slip_mean: float = 0.08  # treads lose more of their commanded speed
    slip_std: float = 0.06
    turn_slip_extra: float = 0.05  # skid steering slips more when turning in place
    yaw_drift_std: float = 0.10  # rad/s, treads pull to one side


@dataclass(frozen=True)
class HumanoidParams:
    """The Robosapien-like walker: discrete steps, each with a sideways sway."""

    mass: float = 1.5  # kg
    traction: float = 0.9  # feet planted on the floor
    turn_traction: float = 0.1  # N m per kg
    shape_friction: float = 0.6
    elasticity: float = 0.05
    step_length_noise: float = 0.10  # std of the relative error of a step's translation
    step_lateral_noise: float = 0.003  # m, std of an unintended sideways offset per step
    step_heading_noise: float = 0.03  # rad, std of the heading error per step
    turn_noise: float = 0.08  # std of the relative error of a turning step's angle
    sway_noise: float = 0.2  # std of the relative error of the sway amplitude per step
    sway_amplitude: float | None = None  # m; None = the profile's extra["sway_amplitude"]
    max_pending: int = 1  # actions queued while one runs (more replace the newest pending one)


BodyParams = WheeledParams | TankParams | HumanoidParams

#: The default params of every body kind (the one place their defaults live: the dataclasses above).
DEFAULT_BODY_PARAMS: dict[str, BodyParams] = {
    "wheeled": WheeledParams(),
    "tank": TankParams(),
    "humanoid": HumanoidParams(),
}


def body_params(kind: str, overrides: Mapping[str, Any] | None = None) -> BodyParams:
    """The params of body `kind` with `overrides` applied by field name (a team file's [bodies.<kind>])."""
    try:
        base = DEFAULT_BODY_PARAMS[kind]
    except KeyError:
        raise ValueError(f"unknown body {kind!r}; known bodies: {', '.join(sorted(DEFAULT_BODY_PARAMS))}") from None
    if not overrides:
        return base
    known = {f.name: f for f in fields(base)}
    for name, value in overrides.items():
        if name not in known:
            raise ValueError(f"bodies.{kind}.{name}: no such parameter; known: {', '.join(sorted(known))}")
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ValueError(f"bodies.{kind}.{name}: expected a number, got {value!r}")
    return replace(base, **dict(overrides))


# ------------------------------------------------------------------ bodies


class SimBody(ABC):
    """One robot in the pymunk space, tied to the floor through its control body."""

    kind: ClassVar[str] = ""

    def __init__(self, robot_id: str, params: BodyParams | None = None, *,
                 rng: np.random.Generator | None = None, body_profile: BodyProfile | None = None) -> None:
        self.robot_id = robot_id
        self.profile = body_profile or profile(self.kind)
        self.params = params if params is not None else DEFAULT_BODY_PARAMS[self.kind]
        expected = type(DEFAULT_BODY_PARAMS[self.kind])
        if type(self.params) is not expected:
            raise ValueError(f"{self.kind} body {robot_id!r} needs {expected.__name__}, "
                             f"got {type(self.params).__name__}")
        self.rng = rng if rng is not None else np.random.default_rng()
        p = self.params
        radius = self.profile.radius
        self.body = pymunk.Body(p.mass, pymunk.moment_for_circle(p.mass, 0.0, radius))
        self.shape = pymunk.Circle(self.body, radius)
        self.shape.friction = p.shape_friction
        self.shape.elasticity = p.elasticity
        self.shape.collision_type = COLLISION_ROBOT
        self.shape.filter = pymunk.ShapeFilter(categories=CATEGORY_ROBOT, mask=ALL_CATEGORIES)
        self.control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self._pivot = pymunk.PivotJoint(self.control, self.body, (0.0, 0.0), (0.0, 0.0))
        self._pivot.max_bias = 0.0  # velocity only: the floor never pulls the robot back to a place
        self._pivot.max_force = p.traction * p.mass * GRAVITY
        self._gear = pymunk.GearJoint(self.control, self.body, 0.0, 1.0)
        self._gear.max_bias = 0.0
        self._gear.max_force = p.turn_traction * p.mass * GRAVITY
        self.rejected = 0  # actuations refused with ValueError

    # -- lifecycle
    def add_to(self, space: pymunk.Space) -> None:
        space.add(self.body, self.shape, self.control, self._pivot, self._gear)

    def place(self, pose: Pose2D) -> None:
        """Teleport to `pose`, at rest, with no command running."""
        self.body.position = (pose.x, pose.y)
        self.body.angle = pose.theta
        self.body.velocity = (0.0, 0.0)
        self.body.angular_velocity = 0.0
        self.control.position = self.body.position
        self.control.angle = pose.theta
        self.control.velocity = (0.0, 0.0)
        self.control.angular_velocity = 0.0
        self.halt()

    @property
    def pose(self) -> Pose2D:
        x, y = self.body.position
        return Pose2D(float(x), float(y), wrap_angle(float(self.body.angle)))

    @property
    def radius(self) -> float:
        return self.profile.radius

    # -- driving
    def actuate(self, actuation: Actuation, hold: float | None = None) -> None:
        """Apply one actuation from the robot's controller. Raises ValueError for one this body cannot take.

        `hold` (differential drives): revert to stop after this many seconds, as a
        motor controller's command timeout does; None holds until replaced.
        """
        try:
            self.check(actuation)
            if hold is not None and not (isinstance(hold, (int, float)) and hold > 0.0 and math.isfinite(hold)):
                raise ValueError(f"hold must be a positive number of seconds, got {hold!r}")
        except ValueError:
            self.rejected += 1
            raise
        self._actuate(actuation, hold)

    @abstractmethod
    def check(self, actuation: Actuation) -> None:
        """Raise ValueError (saying why) if this body cannot take `actuation`; change nothing."""

    def _drive(self, forward: float, left: float, turn: float) -> None:
        """Ask the floor for a body-frame velocity (m/s, m/s, rad/s) over the next substep."""
        c, s = math.cos(self.body.angle), math.sin(self.body.angle)
        self.control.position = self.body.position  # keep the anchor close (max_bias = 0, so only hygiene)
        self.control.velocity = (c * forward - s * left, s * forward + c * left)
        self.control.angular_velocity = turn

    @abstractmethod
    def _actuate(self, actuation: Actuation, hold: float | None) -> None: ...

    @abstractmethod
    def halt(self) -> None:
        """Drop any running command: the body brakes to a stop."""

    @abstractmethod
    def update(self, dt: float) -> None:
        """Set the control velocity for the next substep of length `dt`, and advance timers."""

    @property
    def busy(self) -> bool:
        """True while a command moves (or will move) the body."""
        return False

    def collides_with_ball(self) -> bool:
        return bool(self.shape.filter.mask & CATEGORY_BALL)


class DifferentialBody(SimBody):
    """Two driven wheels (or treads) a wheel base apart; unicycle kinematics with slip and noise."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.command: MotorCommand = MotorCommand(0.0, 0.0)
        self._left = 0.0  # effective wheel surface speeds after this command's slip and noise
        self._right = 0.0
        self._yaw_drift = 0.0
        self._hold_left: float | None = None
        self.wheel_travel = [0.0, 0.0]  # m of left/right wheel surface travel, measured from the body's motion
        self.wheel_speed = [0.0, 0.0]  # m/s, measured (what encoders would read)

    def check(self, actuation: Actuation) -> None:
        if not isinstance(actuation, MotorCommand):
            raise ValueError(f"{self.kind} body {self.robot_id!r} takes MotorCommand(left, right), "
                             f"not {type(actuation).__name__} {actuation!r}")
        for name, value in (("left", actuation.left), ("right", actuation.right)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{self.kind} body {self.robot_id!r}: wheel speed {name}={value!r} is not a number")
        limit = self.profile.max_wheel_speed
        if abs(actuation.left) > limit + 1e-9 or abs(actuation.right) > limit + 1e-9:
            raise ValueError(f"{self.kind} body {self.robot_id!r}: wheel speeds ({actuation.left}, "
                             f"{actuation.right}) m/s exceed the motor limit {limit} m/s")

    def _actuate(self, actuation: Actuation, hold: float | None) -> None:
        assert isinstance(actuation, MotorCommand)
        left, right = actuation.left, actuation.right
        self._hold_left = hold
        if actuation == self.command:  # a repeat of the running command: same wheels, same slip
            return
        self.command = actuation
        if left == 0.0 and right == 0.0:
            self._left = self._right = self._yaw_drift = 0.0
            return
        p = self.params
        slip = p.slip_mean + (p.turn_slip_extra if left * right < 0.0 else 0.0)
        slip = float(np.clip(self.rng.normal(slip, p.slip_std), 0.0, 0.9))
        noise_l, noise_r = self.rng.normal(0.0, p.wheel_speed_noise, size=2)
        self._left = left * (1.0 - slip) * (1.0 + noise_l)
        self._right = right * (1.0 - slip) * (1.0 + noise_r)
        self._yaw_drift = float(self.rng.normal(0.0, p.yaw_drift_std))

    def halt(self) -> None:
        self.command = MotorCommand(0.0, 0.0)
        self._left = self._right = self._yaw_drift = 0.0
        self._hold_left = None

    def update(self, dt: float) -> None:
        self._odometry(dt)
        forward = (self._left + self._right) / 2.0
        turn = (self._right - self._left) / self.profile.wheel_base + self._yaw_drift
        self._drive(forward, 0.0, turn)
        if self._hold_left is not None:
            self._hold_left -= dt
            if self._hold_left <= 1e-9:
                self.halt()

    def _odometry(self, dt: float) -> None:
        # the velocity the last substep produced, as the wheels would see it (slip makes it differ from the set-point)
        c, s = math.cos(self.body.angle), math.sin(self.body.angle)
        vx, vy = self.body.velocity
        v = c * vx + s * vy
        half = self.body.angular_velocity * self.profile.wheel_base / 2.0
        self.wheel_speed = [v - half, v + half]
        self.wheel_travel[0] += self.wheel_speed[0] * dt
        self.wheel_travel[1] += self.wheel_speed[1] * dt

    @property
    def busy(self) -> bool:
        return self._left != 0.0 or self._right != 0.0


class WheeledBody(DifferentialBody):
    """The Lego-style differential-drive robot (the imitator and its twin)."""

    kind = "wheeled"


class TankBody(DifferentialBody):
    """The small treaded robot: slower straight, faster turning, more slip and heading noise."""

    kind = "tank"


@dataclass
class _Step:
    """One running legged action, as a planned body-frame displacement with sway."""

    name: str
    duration: float
    forward: float  # m over the step (noisy)
    left: float  # m over the step (noisy), excluding sway
    turn: float  # rad over the step (noisy)
    sway: float  # m, amplitude of the sideways sway
    over_ball: bool = False  # the ball is stepped over: no contact with it
    elapsed: float = 0.0


class HumanoidBody(SimBody):
    """Walks in discrete steps; each step sways sideways and returns; can step over the ball.

    A step's translation follows a smooth profile s(u) = u - sin(2 pi u) / (2 pi)
    (u = elapsed / duration: the foot lifts, swings, lands), and the body sways
    sideways by sway * sin(2 pi u), which is back to zero when the step ends.
    """

    kind = "humanoid"
    ACTIONS_EXTRA: ClassVar[tuple[str, ...]] = ("stop",)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.step: _Step | None = None
        self.pending: list[str] = []
        self._ball_filter_restore = False
        self.steps_done = 0
        # action name -> its primitive (the profile names primitives and actions alike, but key by the action)
        self._actions = {p.command.action: p for p in self.profile.primitives.values()
                         if isinstance(p.command, ActionCommand)}

    @property
    def sway_amplitude(self) -> float:
        if self.params.sway_amplitude is not None:
            return self.params.sway_amplitude
        return float(self.profile.extra.get("sway_amplitude", 0.0))

    def check(self, actuation: Actuation) -> None:
        if not isinstance(actuation, ActionCommand):
            raise ValueError(f"humanoid body {self.robot_id!r} takes ActionCommand(action), "
                             f"not {type(actuation).__name__} {actuation!r}")
        name = actuation.action
        if name not in self.ACTIONS_EXTRA and name not in self._actions:
            known = ", ".join(sorted(list(self._actions) + list(self.ACTIONS_EXTRA)))
            raise ValueError(f"humanoid body {self.robot_id!r} has no action {name!r}; it has: {known}")

    def _actuate(self, actuation: Actuation, hold: float | None) -> None:
        assert isinstance(actuation, ActionCommand)
        name = actuation.action
        if name == "stop":
            self.halt()
            return
        if self.step is None:
            self._start(name)
        elif len(self.pending) < self.params.max_pending:
            self.pending.append(name)
        elif self.pending:
            self.pending[-1] = name

    def _start(self, name: str) -> None:
        prim = self._actions[name]
        p = self.params
        fwd, left, turn = prim.nominal
        rng = self.rng
        step = _Step(
            name=name,
            duration=prim.duration,
            forward=fwd * (1.0 + rng.normal(0.0, p.step_length_noise)),
            left=left * (1.0 + rng.normal(0.0, p.step_length_noise)) + rng.normal(0.0, p.step_lateral_noise),
            turn=turn * (1.0 + rng.normal(0.0, p.turn_noise)) + rng.normal(0.0, p.step_heading_noise),
            sway=self.sway_amplitude * max(0.0, 1.0 + rng.normal(0.0, p.sway_noise)),
            over_ball=name == "step_over",
        )
        self.step = step
        if step.over_ball:
            self._set_ball_contact(False)

    def _set_ball_contact(self, on: bool) -> None:
        mask = ALL_CATEGORIES if on else ALL_CATEGORIES & ~CATEGORY_BALL
        self.shape.filter = pymunk.ShapeFilter(categories=CATEGORY_ROBOT, mask=mask)
        self._ball_filter_restore = not on

    def halt(self) -> None:
        self.step = None
        self.pending.clear()

    def place(self, pose: Pose2D) -> None:
        super().place(pose)
        self._set_ball_contact(True)

    @staticmethod
    def _progress(u: float) -> float:
        return u - math.sin(2.0 * math.pi * u) / (2.0 * math.pi)

    def update(self, dt: float) -> None:
        step = self.step
        if step is None:
            self._drive(0.0, 0.0, 0.0)
            return
        u0 = step.elapsed / step.duration
        u1 = min(1.0, (step.elapsed + dt) / step.duration)
        ds = self._progress(u1) - self._progress(u0)
        dsway = step.sway * (math.sin(2.0 * math.pi * u1) - math.sin(2.0 * math.pi * u0))
        self._drive(step.forward * ds / dt, (step.left * ds + dsway) / dt, step.turn * ds / dt)
        step.elapsed += dt
        if step.elapsed >= step.duration - 1e-9:
            self.steps_done += 1
            self.step = None
            if self.pending:
                self._start(self.pending.pop(0))

    def release_ball_contact(self, ball_position: tuple[float, float], ball_radius: float) -> None:
        """After stepping over the ball, touch it again only once the feet are clear of it."""
        if not self._ball_filter_restore or (self.step is not None and self.step.over_ball):
            return
        bx, by = ball_position
        x, y = self.body.position
        if math.hypot(bx - x, by - y) > self.radius + ball_radius + 0.002:
            self._set_ball_contact(True)

    @property
    def busy(self) -> bool:
        return self.step is not None


BODY_CLASSES: dict[str, type[SimBody]] = {cls.kind: cls for cls in (WheeledBody, TankBody, HumanoidBody)}


def make_body(kind: str, robot_id: str, params: BodyParams | None = None, *,
              rng: np.random.Generator | None = None) -> SimBody:
    """A body of `kind` ("wheeled", "tank", "humanoid") for robot `robot_id`."""
    try:
        cls = BODY_CLASSES[kind]
    except KeyError:
        raise ValueError(f"unknown body {kind!r}; known bodies: {', '.join(sorted(BODY_CLASSES))}") from None
    return cls(robot_id, params, rng=rng)

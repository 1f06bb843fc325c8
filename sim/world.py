"""The pure physics world: the field, its walls and goals, the ball, the robots, the referee.

Plain library, no zenoh: :class:`World` takes actuations and returns events,
so the sim node, the in-process harness, tests and benchmarks all run the same
code. Units are metres, radians and seconds; the field frame is the one of
runtime/geometry.py (origin at the centre, +x toward the goal the team attacks).

pymunk runs at a fixed step ``dt`` split into ``substeps``; bodies are
re-driven before every substep, the ball's rolling resistance is applied after
it, and the referee looks at the ball once per step. Contact tolerances are
set for metres: pymunk's defaults (``collision_slop`` 0.1) are for pixels and
would let a 2 cm ball sink a tenth of a metre into a wall.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np
import pymunk

from ..hardware.profiles import Actuation
from ..runtime.geometry import DEFAULT_FIELD, FieldSpec, Pose2D
from .bodies import (
    CATEGORY_BALL,
    CATEGORY_WALL,
    COLLISION_BALL,
    COLLISION_WALL,
    ALL_CATEGORIES,
    BodyParams,
    HumanoidBody,
    SimBody,
    make_body,
)
from .render import Scene, SceneRobot


@dataclass(frozen=True)
class WorldParams:
    """Physics settings of the world (team files override by field name under [world])."""

    dt: float = 1.0 / 30.0  # s per World.step (one camera frame by default)
    substeps: int = 4  # pymunk steps per World.step
    iterations: int = 10  # pymunk solver iterations per substep
    damping: float = 1.0  # pymunk space damping (1 = none: the floor joints and the ball's rolling model do it)
    collision_slop: float = 0.0005  # m of allowed overlap (pymunk's default 0.1 is for pixels)
    collision_bias: float = 0.9 ** 60  # fraction of overlap left after 1 s (pymunk's default; unit-free)
    wall_thickness: float = 0.02  # m, radius of the wall and net segments
    wall_friction: float = 0.4  # pymunk friction of walls and nets
    wall_elasticity: float = 0.6  # bounce of the ball off the walls
    net_elasticity: float = 0.05  # a net swallows the ball: almost no bounce off its sides and back
    ball_mass: float = 0.046  # kg (a golf ball)
    ball_friction: float = 0.3  # pymunk friction of the ball against robots and walls
    ball_elasticity: float = 0.6  # bounce of the ball
    ball_rolling_decel: float = 0.25  # m/s^2 of constant rolling resistance (mu_r * g)
    ball_linear_damping: float = 0.4  # 1/s of speed-proportional loss (carpet drag)
    ball_stop_speed: float = 0.005  # m/s below which the rolling ball is stopped


@dataclass(frozen=True)
class Scenario:
    """How an episode starts and ends. Unset starts are drawn at random from the reset seed."""

    robot_starts: Mapping[str, Pose2D] = field(default_factory=dict)  # fixed starts by robot id
    benched: Mapping[str, Pose2D] = field(default_factory=dict)  # robots sitting out, off the pitch (behind a wall)
    ball_start: tuple[float, float] | None = None  # fixed ball start; None = random
    time_limit: float = 30.0  # s of episode time before a timeout (0 = never)
    wall_clearance: float = 0.05  # m, random starts keep this far from the walls
    robot_clearance: float = 0.05  # m, gap kept between random starts (robots and ball)
    ball_goal_clearance: float = 0.30  # m, a random ball stays this far from either end line
    max_tries: int = 2000  # rejection-sampling budget per object


@dataclass(frozen=True)
class RobotSpec:
    """One robot of the team as the world needs it."""

    robot_id: str
    body: str  # "wheeled" | "tank" | "humanoid"
    hat: int  # ArUco id of its hat
    params: BodyParams | None = None  # None: the body kind's defaults


@dataclass(frozen=True)
class WorldEvent:
    """Something the referee saw during a step."""

    kind: str  # "goal" | "own_goal" | "timeout"
    t: float  # world time of the step that saw it
    episode_t: float  # time since the episode's reset
    detail: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Placement:
    """Where reset put everything."""

    seed: int
    robots: dict[str, Pose2D]
    ball: tuple[float, float]


class PlacementError(RuntimeError):
    """The scenario cannot be placed (fixed starts overlap or outside the field, or too crowded)."""


class World:
    """Field, walls, goals, ball and robots in one pymunk space, stepped at a fixed dt."""

    def __init__(self, robots: Sequence[RobotSpec], field_spec: FieldSpec = DEFAULT_FIELD,
                 params: WorldParams = WorldParams()) -> None:
        if params.dt <= 0 or params.substeps < 1:
            raise ValueError(f"world: dt must be > 0 and substeps >= 1 (got dt={params.dt}, substeps={params.substeps})")
        ids = [r.robot_id for r in robots]
        if len(set(ids)) != len(ids):
            raise ValueError(f"world: duplicate robot ids in {ids}")
        hats = [r.hat for r in robots]
        if len(set(hats)) != len(hats):
            raise ValueError(f"world: two robots share a hat id in {dict(zip(ids, hats))}")
        self.field = field_spec
        self.params = params
        self.specs: dict[str, RobotSpec] = {r.robot_id: r for r in robots}
        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.space.damping = params.damping
        self.space.iterations = params.iterations
        self.space.collision_slop = params.collision_slop
        self.space.collision_bias = params.collision_bias
        self._add_walls()
        self.ball_body, self.ball_shape = self._add_ball()
        self.bodies: dict[str, SimBody] = {}
        for spec in robots:
            body = make_body(spec.body, spec.robot_id, spec.params)
            body.add_to(self.space)
            self.bodies[spec.robot_id] = body
        self._humanoids = [b for b in self.bodies.values() if isinstance(b, HumanoidBody)]
        self.tick = 0
        self.t = 0.0
        self.episode_start_t = 0.0
        self.scenario = Scenario()
        self.over: str | None = None  # the event that ended the episode, if it has ended
        self.placement: Placement | None = None

    # ------------------------------------------------------------ construction
    def _wall_segments(self) -> list[tuple[tuple[float, float], tuple[float, float], bool]]:
        """Centre lines of the walls (a, b, is_net): the sides, the end walls beside each goal, each goal's net."""
        f = self.field
        hl, hw, gy, gd = f.half_length, f.half_width, f.goal_width / 2.0, f.goal_depth
        w = self.params.wall_thickness
        # walls stand just outside the lines, so the playing area is exactly length x width
        xo, yo = hl + w, hw + w
        segs = [((-xo, yo), (xo, yo), False), ((-xo, -yo), (xo, -yo), False)]
        for s in (1.0, -1.0):
            segs.append(((s * xo, yo), (s * xo, gy + w), False))
            segs.append(((s * xo, -yo), (s * xo, -gy - w), False))
            # the net: two sides and a back, its inside exactly goal_width x goal_depth
            back = s * (hl + gd + w)
            segs.append(((s * xo, gy + w), (back, gy + w), True))
            segs.append(((s * xo, -gy - w), (back, -gy - w), True))
            segs.append(((back, gy + w), (back, -gy - w), True))
        return segs

    def _add_walls(self) -> None:
        p = self.params
        static = self.space.static_body
        for a, b, is_net in self._wall_segments():
            seg = pymunk.Segment(static, a, b, p.wall_thickness)
            seg.friction = p.wall_friction
            seg.elasticity = p.net_elasticity if is_net else p.wall_elasticity
            seg.collision_type = COLLISION_WALL
            seg.filter = pymunk.ShapeFilter(categories=CATEGORY_WALL, mask=ALL_CATEGORIES)
            self.space.add(seg)

    def _add_ball(self) -> tuple[pymunk.Body, pymunk.Circle]:
        p = self.params
        # infinite moment: the ball's spin about the vertical axis plays no part top-down
        body = pymunk.Body(p.ball_mass, math.inf)
        shape = pymunk.Circle(body, self.field.ball_radius)
        shape.friction = p.ball_friction
        shape.elasticity = p.ball_elasticity
        shape.collision_type = COLLISION_BALL
        shape.filter = pymunk.ShapeFilter(categories=CATEGORY_BALL, mask=ALL_CATEGORIES)
        self.space.add(body, shape)
        return body, shape

    # ------------------------------------------------------------ episodes
    def reset(self, seed: int, scenario: Scenario | None = None) -> Placement:
        """Place robots and ball for a new episode, reproducibly from `seed`.

        Random starts are inside the field, clear of the walls and of each
        other; every body's noise generator is reseeded from the same seed, so
        an episode replays exactly given the same actuations.
        """
        scenario = scenario or Scenario()
        root = np.random.SeedSequence(int(seed))
        place_rng, *body_seeds = (np.random.default_rng(s) for s in root.spawn(1 + len(self.bodies)))
        placement = self._place(int(seed), scenario, place_rng)
        for (rid, body), rng in zip(self.bodies.items(), body_seeds):
            body.rng = rng
            body.place(placement.robots[rid])
        self.ball_body.position = placement.ball
        self.ball_body.velocity = (0.0, 0.0)
        for body in self.bodies.values():
            self.space.reindex_shapes_for_body(body.body)
        self.space.reindex_shapes_for_body(self.ball_body)
        self.scenario = scenario
        self.episode_start_t = self.t
        self.over = None
        self.placement = placement
        return placement

    def _place(self, seed: int, scenario: Scenario, rng: np.random.Generator) -> Placement:
        f = self.field
        taken: list[tuple[float, float, float]] = []  # x, y, radius
        br = f.ball_radius

        def clear(x: float, y: float, r: float) -> bool:
            return all(math.hypot(x - ox, y - oy) >= r + orad + scenario.robot_clearance for ox, oy, orad in taken)

        robots: dict[str, Pose2D] = {}
        unknown = set(scenario.robot_starts) - set(self.bodies)
        if unknown:
            raise PlacementError(f"scenario starts name robots that are not in the world: {sorted(unknown)}")
        unknown = set(scenario.benched) - set(self.bodies)
        if unknown:
            raise PlacementError(f"scenario benches robots that are not in the world: {sorted(unknown)}")
        both = set(scenario.benched) & set(scenario.robot_starts)
        if both:
            raise PlacementError(f"robots {sorted(both)} are both benched and given a start on the pitch")
        for rid, pose in scenario.robot_starts.items():
            r = self.bodies[rid].radius
            if not f.inside(pose.x, pose.y, margin=r):
                raise PlacementError(f"fixed start of {rid!r} at ({pose.x:.3f}, {pose.y:.3f}) is not inside the field")
            self._refuse_overlap(rid, pose, robots)
            robots[rid] = pose
            taken.append((pose.x, pose.y, r))
        for rid, pose in scenario.benched.items():  # off the pitch: nothing on it has to keep clear of them
            if not self.off_pitch(pose.x, pose.y, self.bodies[rid].radius):
                raise PlacementError(f"benched {rid!r} at ({pose.x:.3f}, {pose.y:.3f}) is not clear of the walls")
            self._refuse_overlap(rid, pose, robots)
            robots[rid] = pose
        if scenario.ball_start is not None:
            bx, by = scenario.ball_start
            if not f.inside(bx, by, margin=br):
                raise PlacementError(f"fixed ball start ({bx:.3f}, {by:.3f}) is not inside the field")
            ball = (float(bx), float(by))
        else:
            mx = f.half_length - max(scenario.ball_goal_clearance, br + scenario.wall_clearance)
            my = f.half_width - br - scenario.wall_clearance
            ball = self._sample(rng, mx, my, br, clear, scenario.max_tries, "the ball")
        taken.append((ball[0], ball[1], br))
        for rid, body in self.bodies.items():  # dict order: reproducible
            if rid in robots:
                continue
            r = body.radius
            mx = f.half_length - r - scenario.wall_clearance
            my = f.half_width - r - scenario.wall_clearance
            x, y = self._sample(rng, mx, my, r, clear, scenario.max_tries, f"robot {rid!r}")
            robots[rid] = Pose2D(x, y, float(rng.uniform(-math.pi, math.pi)))
            taken.append((x, y, r))
        return Placement(seed, robots, ball)

    def _refuse_overlap(self, rid: str, pose: Pose2D, placed: Mapping[str, Pose2D]) -> None:
        r = self.bodies[rid].radius
        for oid, other in placed.items():
            if math.hypot(pose.x - other.x, pose.y - other.y) < r + self.bodies[oid].radius:
                raise PlacementError(f"fixed places of {rid!r} and {oid!r} overlap")

    def off_pitch(self, x: float, y: float, radius: float) -> bool:
        """Whether a body of `radius` at (x, y) is wholly outside the walls and nets (where a benched robot sits)."""
        f, w = self.field, 2.0 * self.params.wall_thickness
        return abs(y) - radius >= f.half_width + w or abs(x) - radius >= f.half_length + f.goal_depth + w

    @staticmethod
    def _sample(rng: np.random.Generator, mx: float, my: float, r: float, clear, tries: int,
                what: str) -> tuple[float, float]:
        if mx <= 0 or my <= 0:
            raise PlacementError(f"{what} does not fit inside the field with the scenario's clearances")
        for _ in range(tries):
            x, y = float(rng.uniform(-mx, mx)), float(rng.uniform(-my, my))
            if clear(x, y, r):
                return x, y
        raise PlacementError(f"could not place {what} clear of the others in {tries} tries: the field is too crowded")

    @property
    def episode_t(self) -> float:
        return self.t - self.episode_start_t

    # ------------------------------------------------------------ driving
    def actuate(self, robot_id: str, actuation: Actuation, hold: float | None = None) -> None:
        """Hand an actuation to a robot's body (ValueError for an unknown robot or an actuation it cannot take)."""
        body = self.bodies.get(robot_id)
        if body is None:
            raise ValueError(f"no robot {robot_id!r} in the world; robots: {', '.join(self.bodies)}")
        body.actuate(actuation, hold)

    def step(self, on_substep: Callable[[float], None] | None = None) -> list[WorldEvent]:
        """Advance one dt (all substeps); returns the referee's events of this step.

        `on_substep(t)` runs before each substep with that substep's start time:
        the place to deliver actuations that arrive between frames (wire
        latency, command timeouts), so they take effect at substep resolution.
        """
        p = self.params
        h = p.dt / p.substeps
        bodies = tuple(self.bodies.values())
        t0 = self.tick * p.dt
        for k in range(p.substeps):
            if on_substep is not None:
                on_substep(t0 + k * h)
            for body in bodies:
                body.update(h)
            self.space.step(h)
            self._roll_ball(h)
        for hb in self._humanoids:
            hb.release_ball_contact(self.ball_body.position, self.field.ball_radius)
        self.tick += 1
        self.t = self.tick * p.dt
        return self._referee()

    def _roll_ball(self, h: float) -> None:
        p = self.params
        vx, vy = self.ball_body.velocity
        speed = math.hypot(vx, vy)
        if speed == 0.0:
            return
        new = speed * math.exp(-p.ball_linear_damping * h) - p.ball_rolling_decel * h
        if new <= p.ball_stop_speed:
            self.ball_body.velocity = (0.0, 0.0)
        else:
            k = new / speed
            self.ball_body.velocity = (vx * k, vy * k)

    def _referee(self) -> list[WorldEvent]:
        if self.over is not None:
            return []
        f = self.field
        bx, by = self.ball_body.position
        r = f.ball_radius
        kind = None
        inside_posts = abs(by) + r <= f.goal_width / 2.0 + 1e-9
        if inside_posts and bx - r > f.half_length:
            kind = "goal"
        elif inside_posts and bx + r < -f.half_length:
            kind = "own_goal"
        elif self.scenario.time_limit > 0 and self.episode_t >= self.scenario.time_limit - 1e-9:
            kind = "timeout"
        if kind is None:
            return []
        self.over = kind
        return [WorldEvent(kind, self.t, self.episode_t, {"ball": [float(bx), float(by)]})]

    # ------------------------------------------------------------ views
    def robot_pose(self, robot_id: str) -> Pose2D:
        return self.bodies[robot_id].pose

    def poses(self) -> dict[str, Pose2D]:
        return {rid: body.pose for rid, body in self.bodies.items()}

    @property
    def ball(self) -> tuple[float, float]:
        x, y = self.ball_body.position
        return float(x), float(y)

    def scene(self) -> Scene:
        """What the camera renderer needs for this instant."""
        robots = tuple(
            SceneRobot(hat_id=self.specs[rid].hat, x=p.x, y=p.y, theta=p.theta, hat_size=b.profile.hat_size,
                       hat_height=b.profile.hat_height, body_radius=b.radius, vx=float(b.body.velocity[0]),
                       vy=float(b.body.velocity[1]), omega=float(b.body.angular_velocity))  # for motion blur
            for rid, b in self.bodies.items() for p in (b.pose,)
        )
        v = self.ball_body.velocity
        return Scene(ball=self.ball, robots=robots, field=self.field, ball_velocity=(float(v[0]), float(v[1])))

    def hat_ids(self) -> dict[str, int]:
        return {rid: spec.hat for rid, spec in self.specs.items()}


def robot_specs(entries: Iterable[tuple[str, str, int]]) -> list[RobotSpec]:
    """Convenience: RobotSpecs from (id, body, hat) triples."""
    return [RobotSpec(rid, body, hat) for rid, body, hat in entries]

"""The sim node's configuration: what the launcher writes to the sim's ``--config`` JSON file.

The shape follows the launcher (console/team.py ``_node_specs``)::

    {"team": "demo", "node": "sim",
     "clock":    {ClockParams fields},
     "robots":   {"<id>": {"body": "tank", "hat": 3, "adapter": "sim-ir", "start": [x, y, theta] | null,
                           "adapter_options": {...}, ...other nodes' fields, ignored here}},
     "cameras":  {"<name>": {CameraSpec fields}},
     "episodes": {"count": 3, "time_limit": 60.0, "seed": 1},
     "sim":      {SimSection fields: world, bodies, render, field, frame_format, ir, ...},
     "expect_lockstep": ["vision-main", "tank", ...]}

Every block is optional except ``robots``; every error names the bad field
(``robots.tank.start: expected 3 items, got 2``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..hardware.can_protocol import MotorControllerParams
from ..hardware.ir_link import IRLinkParams
from ..hardware.profiles import PROFILES
from ..hardware.roster import parse_robots  # the same rules as the launcher's
from ..runtime.clock import ClockParams, clock_params
from ..runtime.config import ConfigError, build_params, check_fields, coerce, read_config_file
from ..runtime.geometry import DEFAULT_FIELD, CameraSpec, FieldSpec, Pose2D, parse_cameras
from ..runtime.keys import check_chunk
from .bodies import BodyParams, body_params
from .render import RenderParams
from .world import RobotSpec, Scenario, WorldParams

#: Adapters whose simulated receiving end (the robot's motor side) the sim hosts.
SIM_ADAPTERS = ("sim-ir", "sim-can")
#: Pixel formats the sim can publish camera frames in.
FRAME_FORMATS = ("bgr8", "gray8", "jpeg", "png")
BENCH_GAP = 0.02  # m between the far wall and the widest benched robot
BENCH_MARKER_CLEARANCE = 0.3  # m: benched robots stand at 0.3 <= |x| <= half_length - 0.3, clear of the far markers


@dataclass(frozen=True)
class EpisodeSchedule:
    """The episodes the sim runs (the launcher's [episodes] table)."""

    count: int = 3  # episodes before the sim ends the run (0 = run until stopped)
    time_limit: float = 60.0  # s of sim time before an episode times out (0 = never)
    seed: int = 1  # seed of the first episode's start poses; episode i uses seed + i


def bench_xs(field: FieldSpec, n: int) -> list[float]:
    """Where along x `n` benched robots stand: evenly over the two spans beside the far side's markers
    (BENCH_MARKER_CLEARANCE <= |x| <= half_length - BENCH_MARKER_CLEARANCE), taken end to end."""
    outer, inner = field.half_length - BENCH_MARKER_CLEARANCE, BENCH_MARKER_CLEARANCE
    run = outer - inner
    along = [2.0 * run * (i + 0.5) / n for i in range(n)]
    return [-outer + s if s < run else inner + (s - run) for s in along]


def bench_seats(field: FieldSpec, widest: float) -> int:
    """How many robots as wide as `widest` the bench seats with a centimetre between neighbours."""
    length = 2.0 * (field.half_length - 2.0 * BENCH_MARKER_CLEARANCE)  # both spans of bench_xs
    return int(length // (2.0 * widest + 0.01)) if widest > 0 else 0


@dataclass(frozen=True)
class SimSection:
    """The team file's [sim] table: everything only the simulator uses."""

    world: WorldParams = WorldParams()  # physics: dt is overridden by the clock's dt
    bodies: dict[str, dict[str, Any]] = field(default_factory=dict)  # per body kind: BodyParams overrides
    render: RenderParams = RenderParams()  # how the camera image looks
    frame_format: str = "bgr8"  # camera frame pixels: bgr8 | gray8 | jpeg | png
    jpeg_quality: int = 90  # when frame_format = "jpeg"
    ir: dict[str, Any] = field(default_factory=dict)  # IRLinkParams overrides for the room's IR channel
    ir_seed: int = 0  # seed of the IR channel's loss (with the episode seed)
    can: dict[str, Any] = field(default_factory=dict)  # motor-controller (sim-can) param overrides
    ball_start: tuple[float, float] | None = None  # fixed ball start for every episode; None = seeded random
    publish_truth: bool = True  # publish truth/world every tick (evaluation only)
    render_seed: int = 0  # seed of the camera's pixel noise
    reset_pause: float = 0.0  # s of sim time between an episode's end and the next start (robots see the end)
    episode_robot: str = ""  # the robot every episode is about (EpisodeEvent.robot); "" = everyone plays
    episode_robots: tuple[str, ...] = ()  # rotation: episode i is about robot [i % n], all on the same starts
    bench_others: bool = True  # in an episode about one robot, the rest sit out on the bench
    bench: tuple[str, ...] = ()  # robots that sit out every episode (the imitator watching everyone play)
    # last: the name `field` shadows dataclasses.field in the class body
    field: FieldSpec = DEFAULT_FIELD  # the field (the vision server must use the same)


@dataclass(frozen=True)
class SimRobot:
    """One robot as the sim sees it."""

    robot_id: str
    body: str
    hat: int
    adapter: str = "sim-ir"
    start: Pose2D | None = None
    adapter_options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SimConfig:
    """Everything the sim node needs; built from the launcher's JSON by :meth:`from_dict`."""

    robots: dict[str, SimRobot]
    team: str = "default"
    node: str = "sim"
    clock: ClockParams = ClockParams()
    cameras: dict[str, CameraSpec] = field(default_factory=lambda: {"main": CameraSpec()})
    episodes: EpisodeSchedule = EpisodeSchedule()
    sim: SimSection = SimSection()
    expect_lockstep: tuple[str, ...] = ()
    expect_nodes: tuple[str, ...] = ()  # every node of the team: outside lockstep, the first episode waits for them

    # -------------------------------------------------------------- parsing
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SimConfig":
        check_fields(data, cls, what="sim")
        team = coerce(data.get("team", "default"), str, "team")
        node = coerce(data.get("node", "sim"), str, "node")
        for kind, name, where in (("team", team, "team"), ("node", node, "node")):
            try:
                check_chunk(kind, name)
            except ValueError as exc:
                raise ConfigError(where, str(exc)) from None
        clock = clock_params(data.get("clock"))
        cameras = parse_cameras(data.get("cameras"), "cameras")
        episodes = build_params(EpisodeSchedule, data.get("episodes"), "episodes")
        if episodes.count < 0 or episodes.time_limit < 0:
            raise ConfigError("episodes", "count and time_limit must not be negative")
        sim = build_params(SimSection, data.get("sim"), "sim")
        if sim.frame_format not in FRAME_FORMATS:
            raise ConfigError("sim.frame_format", f"{sim.frame_format!r} is not a frame format",
                              ", ".join(FRAME_FORMATS))
        if sim.world.substeps < 1:
            raise ConfigError("sim.world.substeps", f"{sim.world.substeps} must be at least 1")
        for kind, overrides in sim.bodies.items():
            if kind not in PROFILES:
                raise ConfigError(f"sim.bodies.{kind}", "not a body kind", ", ".join(sorted(PROFILES)))
            if not isinstance(overrides, Mapping):
                raise ConfigError(f"sim.bodies.{kind}", "expected a table of body parameters")
            try:
                body_params(kind, overrides)
            except ValueError as exc:
                raise ConfigError(f"sim.bodies.{kind}", str(exc)) from None
        build_params(IRLinkParams, sim.ir, "sim.ir")  # checked here, built by the node
        build_params(MotorControllerParams, sim.can, "sim.can")
        robots = cls._robots(data.get("robots"), sim.field)
        if sim.episode_robot and sim.episode_robot not in robots:
            raise ConfigError("sim.episode_robot", f"{sim.episode_robot!r} is not a robot of the team",
                              ", ".join(robots))
        for i, rid in enumerate(sim.episode_robots):
            if rid not in robots:
                raise ConfigError(f"sim.episode_robots[{i}]", f"{rid!r} is not a robot of the team", ", ".join(robots))
        for i, rid in enumerate(sim.bench):
            if rid not in robots:
                raise ConfigError(f"sim.bench[{i}]", f"{rid!r} is not a robot of the team", ", ".join(robots))
            if rid in (sim.episode_robot, *sim.episode_robots):
                raise ConfigError(f"sim.bench[{i}]", f"{rid!r} plays episodes, so it cannot sit them all out",
                                  "take it out of sim.bench or out of sim.episode_robot(s)")
        if sim.episode_robot and sim.episode_robots:
            raise ConfigError("sim.episode_robots", "set episode_robot or episode_robots, not both")
        one_plays = sim.bench_others and bool(sim.episode_robot or sim.episode_robots)
        sitting = len(robots) - 1 if one_plays else len(sim.bench)
        seats = bench_seats(sim.field, max((PROFILES[r.body].radius for r in robots.values()), default=0.0))
        if sitting > seats:
            raise ConfigError("sim.bench_others" if one_plays else "sim.bench",
                              f"{sitting} robots would sit out, and the bench behind the far wall seats {seats}",
                              "fewer robots, or sim.bench_others = false (the others then stay where they are)")
        lockstep = data.get("expect_lockstep", [])
        lockstep = tuple(coerce(lockstep, list[str], "expect_lockstep"))
        nodes = tuple(coerce(data.get("expect_nodes", []), list[str], "expect_nodes"))
        return cls(robots=robots, team=team, node=node, clock=clock, cameras=cameras, episodes=episodes,
                   sim=sim, expect_lockstep=lockstep, expect_nodes=nodes)

    @staticmethod
    def _robots(table: Any, spec: FieldSpec) -> dict[str, SimRobot]:
        robots: dict[str, SimRobot] = {}
        for rid, entry in parse_robots(dict(table) if isinstance(table, Mapping) else table).items():
            pose = None
            if entry.start is not None:
                x, y, theta = entry.start
                r = PROFILES[entry.body].radius
                if not spec.inside(x, y, margin=r):
                    raise ConfigError(f"robots.{rid}.start", f"({x}, {y}) puts the robot outside the field",
                                      f"|x| <= {spec.half_length - r:.3f}, |y| <= {spec.half_width - r:.3f}")
                pose = Pose2D(x, y, theta)
            robots[rid] = SimRobot(rid, entry.body, entry.hat, entry.adapter, pose, dict(entry.adapter_options))
        return robots

    @classmethod
    def from_json_file(cls, path: str | Path) -> "SimConfig":
        return cls.from_dict(read_config_file(path))

    # -------------------------------------------------------------- derived
    @property
    def world_params(self) -> WorldParams:
        """The physics params with the clock's dt: one world step per clock tick."""
        return dataclasses.replace(self.sim.world, dt=self.clock.dt)

    def robot_specs(self) -> list[RobotSpec]:
        return [RobotSpec(r.robot_id, r.body, r.hat, body_params(r.body, self.sim.bodies.get(r.body)))
                for r in self.robots.values()]

    def scenario(self, robot: str = "") -> Scenario:
        """How episodes start; for an episode about `robot` with ``sim.bench_others``, the others sit out."""
        sitting = [rid for rid in self.robots
                   if rid in self.sim.bench or (robot and self.sim.bench_others and rid != robot)]
        starts = {rid: r.start for rid, r in self.robots.items() if r.start is not None and rid not in sitting}
        return Scenario(robot_starts=starts, benched=self.bench(sitting), ball_start=self.sim.ball_start,
                        time_limit=self.episodes.time_limit)

    def bench(self, sitting: Sequence[str]) -> dict[str, Pose2D]:
        """Where robots that sit out wait: off the pitch behind the far side wall, facing the field.

        Off the pitch they block neither ball nor robot (on the touchline they made corners the ball jammed
        in); behind the far wall, seen from the near-side camera, they stand behind everything that plays.
        They keep clear of the far side's calibration markers (its corners and middle) so as to hide none.
        """
        if not sitting:
            return {}
        f = self.sim.field
        w = 2.0 * self.sim.world.wall_thickness
        widest = max(PROFILES[self.robots[rid].body].radius for rid in sitting)
        y = f.half_width + w + widest + BENCH_GAP
        return {rid: Pose2D(x, y, -math.pi / 2) for rid, x in zip(sitting, bench_xs(f, len(sitting)))}

    def episode_plan(self, episode: int) -> tuple[int, str]:
        """(seed, robot) of episode `episode`: with a rotation of n robots, each round of n episodes
        replays one seeded start for every robot of the rotation (same starts, different players)."""
        rotation = self.sim.episode_robots
        if rotation:
            return self.episodes.seed + episode // len(rotation), rotation[episode % len(rotation)]
        return self.episodes.seed + episode, self.sim.episode_robot

    def body_params(self, robot_id: str) -> BodyParams:
        r = self.robots[robot_id]
        return body_params(r.body, self.sim.bodies.get(r.body))

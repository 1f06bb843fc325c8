"""In-process harness: world + bodies + camera + a pluggable observer, no zenoh.

The same physics and renderer as the sim node, driven directly, for fast tests,
the imitator's self-observation and the recognition benchmark::

    h = Harness(SimConfig.from_dict({"robots": {"me": {"body": "wheeled", "hat": 1}}}), seed=7)
    h.execute("me", "forward")
    h.run(0.5)
    image = h.frame()         # what the camera sees now (BGR)
    truth = h.truth()         # ground truth (a Truth message)

Commands reach the bodies through an :class:`ActuationLink`: :class:`DirectLink`
(every command arrives, at once) or :class:`IRLossLink` (the hardware
helper's IR link model: loss, bursts, collisions, repeats, receiver timeout),
or anything with the same two methods.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np

from ..hardware.ir_link import IRChannel, IRLinkParams, IRReceiver, IRTransmitter, stable_seed
from ..hardware.profiles import STOP, Actuation, MotorCommand, profile
from ..runtime.geometry import CameraSpec
from ..runtime.messages import Truth, TruthRobot
from ..runtime.config import build_params
from .config import SimConfig
from .render import Renderer
from .world import Placement, Scenario, World, WorldEvent

#: An observer sees each rendered frame: observer(image, t_capture, seq) -> anything (kept as last_observation).
Observer = Callable[[np.ndarray, float, int], Any]


class ActuationLink(Protocol):
    """How the harness's commands reach the bodies."""

    def send(self, robot: str, actuation: Actuation, t: float) -> None:
        """The robot's controller sends `actuation` at time `t`."""

    def poll(self, t: float) -> list[tuple[str, Actuation]]:
        """Actuation changes the robots' receivers produce by time `t`, in order."""

    # optional: reset(episode_seed) -> None, called by Harness.reset (a link with state starts the episode clean)


class DirectLink:
    """A perfect wire: every command arrives the instant it is sent."""

    def __init__(self) -> None:
        self._queue: list[tuple[str, Actuation]] = []

    def reset(self, episode_seed: int) -> None:
        self._queue.clear()

    def send(self, robot: str, actuation: Actuation, t: float) -> None:
        self._queue.append((robot, actuation))

    def poll(self, t: float) -> list[tuple[str, Actuation]]:
        out, self._queue = self._queue, []
        return out


class IRLossLink:
    """The lossy IR link in-process: a transmitter per robot, one shared room, a receiver per robot."""

    def __init__(self, robots: dict[str, Any], params: IRLinkParams | None = None, *, seed: int = 0,
                 channels: dict[str, int] | None = None) -> None:
        # robots: id -> BodyProfile
        self.params = params or IRLinkParams()
        self.seed = seed
        self._robots = dict(robots)
        self._channels = {rid: (channels or {}).get(rid, i % 4) for i, rid in enumerate(self._robots)}
        self.reset(0)

    def reset(self, episode_seed: int) -> None:
        """A fresh room, transmitters and receivers (motors stopped) for a new episode, seeded per episode."""
        seed = stable_seed(self.seed, episode_seed)
        self.room = IRChannel(self.params, seed=seed)
        self.tx: dict[str, IRTransmitter] = {}
        self.rx: dict[str, IRReceiver] = {}
        for rid, prof in self._robots.items():
            ch = self._channels[rid]
            self.tx[rid] = IRTransmitter(self.params, channel=ch, max_speed=prof.max_wheel_speed,
                                         seed=stable_seed(seed, "tx", rid))
            self.rx[rid] = IRReceiver(rid, prof, channel=ch, params=self.params)

    @classmethod
    def from_config(cls, config: SimConfig, seed: int = 0) -> "IRLossLink":
        """An IR link for every robot of `config`: params from ``sim.ir``, channels from ``adapter_options.channel``."""
        params = build_params(IRLinkParams, config.sim.ir, "sim.ir")
        channels = {rid: int(r.adapter_options.get("channel", i % 4)) for i, (rid, r) in enumerate(config.robots.items())}
        return cls({rid: profile(r.body) for rid, r in config.robots.items()}, params, seed=seed, channels=channels)

    def send(self, robot: str, actuation: Actuation, t: float) -> None:
        for pk in self.tx[robot].command(actuation, t):
            self.room.transmit(robot, pk.data, pk.t, robot, repeat=pk.repeat)

    def poll(self, t: float) -> list[tuple[str, Actuation]]:
        for rid, tx in self.tx.items():
            for pk in tx.due(t):
                self.room.transmit(rid, pk.data, pk.t, rid, repeat=pk.repeat)
        out: list[tuple[str, Actuation]] = []
        for delivery in self.room.deliver(t):
            if delivery.fate != "delivered":
                continue
            change = self.rx[delivery.target].feed(delivery.data, t, delivery.sender)
            if change is not None:
                out.append((delivery.target, change))
        for rid, rx in self.rx.items():
            change = rx.poll(t)
            if change is not None:
                out.append((rid, change))
        return out

    def stats(self) -> dict[str, dict[str, int]]:
        return {rid: {**self.room.stats[rid].as_dict(), **self.rx[rid].stats.as_dict()}
                for rid in self.rx if rid in self.room.stats}


@dataclass(frozen=True)
class Execution:
    """A primitive the harness started."""

    robot: str
    primitive: str
    command: Actuation
    t_start: float
    t_end: float  # when its stop is due (differential) or the action should be done (legged)


class Harness:
    """World, bodies, renderer and an observer in one process, stepped by the caller."""

    def __init__(self, config: SimConfig, seed: int = 0, *, observer: Observer | None = None,
                 link: ActuationLink | None = None, camera: str | None = None, scenario: Scenario | None = None,
                 keep_observations: int = 0) -> None:
        self.config = config
        self.world = World(config.robot_specs(), config.sim.field, config.world_params)
        self.link: ActuationLink = link if link is not None else DirectLink()
        self.observer = observer
        self.camera: CameraSpec = config.cameras[camera] if camera else next(iter(config.cameras.values()))
        self.renderer = Renderer()
        self.render_params = config.sim.render
        self.last_observation: Any = None
        self.observations: collections.deque = collections.deque(maxlen=max(1, keep_observations))
        self.rejected = 0  # actuations a body refused (counted, never fatal)
        self.events: list[WorldEvent] = []
        self._timers: list[tuple[float, str, Actuation]] = []  # (due, robot, actuation): scheduled stops
        self._busy_until: dict[str, float] = {}
        self._frame: tuple[int, np.ndarray] | None = None
        self._scenario = scenario or config.scenario()
        self.reset(seed)

    # ------------------------------------------------------------ episodes
    def reset(self, seed: int | None = None, scenario: Scenario | None = None) -> Placement:
        """Re-place everything (seeded), cancel running commands."""
        self.seed = self.seed if seed is None else int(seed)
        if scenario is not None:
            self._scenario = scenario
        placement = self.world.reset(self.seed, self._scenario)
        link_reset = getattr(self.link, "reset", None)
        if callable(link_reset):
            link_reset(self.seed)
        self._timers.clear()
        self._busy_until.clear()
        self._frame = None
        self._render_rng = np.random.default_rng([self.seed, self.config.sim.render_seed])
        return placement

    # ------------------------------------------------------------ commands
    def execute(self, robot: str, primitive: str) -> Execution:
        """Start one primitive of `robot` now, as its adapter would (the stop is scheduled at its end)."""
        body = self._body(robot)
        try:
            prim = body.profile.primitive(primitive)
        except KeyError as exc:
            raise ValueError(str(exc.args[0])) from None
        t = self.world.t
        self.link.send(robot, prim.command, t)
        self._timers = [tm for tm in self._timers if tm[1] != robot]  # supersedes a running primitive
        if isinstance(prim.command, MotorCommand):
            self._timers.append((t + prim.duration, robot, STOP))
        self._busy_until[robot] = t + prim.duration
        return Execution(robot, prim.name, prim.command, t, t + prim.duration)

    def send(self, robot: str, actuation: Actuation) -> None:
        """Send a raw actuation now, held until replaced. ValueError if the body cannot take it."""
        body = self._body(robot)
        try:
            body.check(actuation)
        except ValueError:
            self.rejected += 1
            raise
        self._timers = [tm for tm in self._timers if tm[1] != robot]
        self.link.send(robot, actuation, self.world.t)

    def busy(self, robot: str) -> bool:
        """True while a primitive started by :meth:`execute` runs (or its body still moves from it)."""
        body = self._body(robot)
        return self.world.t < self._busy_until.get(robot, -1.0) - 1e-9 or body.busy

    def _body(self, robot: str):
        body = self.world.bodies.get(robot)
        if body is None:
            raise ValueError(f"no robot {robot!r} in the harness; robots: {', '.join(self.world.bodies)}")
        return body

    def _on_substep(self, t: float) -> None:
        if self._timers:
            due = [tm for tm in self._timers if tm[0] <= t + 1e-9]
            if due:
                self._timers = [tm for tm in self._timers if tm[0] > t + 1e-9]
                for _, robot, actuation in due:
                    self.link.send(robot, actuation, t)
        for robot, actuation in self.link.poll(t):
            try:
                self.world.actuate(robot, actuation)
            except ValueError:
                self.rejected += 1

    # ------------------------------------------------------------ time
    def step(self) -> list[WorldEvent]:
        """One world step (one camera frame); the observer, if any, sees the new frame."""
        events = self.world.step(self._on_substep)
        self.events.extend(events)
        self._frame = None
        if self.observer is not None:
            obs = self.observer(self.frame(), self.world.t, self.world.tick)
            self.last_observation = obs
            self.observations.append(obs)
        return events

    def run(self, seconds: float) -> list[WorldEvent]:
        """Step for `seconds` of sim time (rounded to whole steps)."""
        events: list[WorldEvent] = []
        for _ in range(max(0, round(seconds / self.world.params.dt))):
            events += self.step()
        return events

    def run_primitive(self, robot: str, primitive: str, settle: float = 0.0) -> Execution:
        """Execute a primitive and step until it has ended (plus `settle` seconds)."""
        ex = self.execute(robot, primitive)
        while self.busy(robot) or self.world.t < ex.t_end - 1e-9:
            self.step()
        if settle > 0:
            self.run(settle)
        return ex

    @property
    def t(self) -> float:
        return self.world.t

    # ------------------------------------------------------------ views
    def frame(self) -> np.ndarray:
        """The camera image of the current instant (rendered once per step, then cached)."""
        if self._frame is None or self._frame[0] != self.world.tick:
            image = self.renderer.render(self.camera, self.world.scene(), self._render_rng, self.render_params)
            self._frame = (self.world.tick, image)
        return self._frame[1]

    def truth(self) -> Truth:
        bx, by = self.world.ball
        robots = [TruthRobot(rid, p.x, p.y, p.theta) for rid, p in self.world.poses().items()]
        return Truth(tick=self.world.tick, t=self.world.t, robots=robots, ball_x=bx, ball_y=by)

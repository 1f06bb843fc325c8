"""The sim node: the world, the clock, the robots' simulated motor side, the camera, the referee.

A thin process around :class:`~protege.sim.world.World`. Per clock tick it

1. waits (lockstep) until every lockstep node has acked the previous tick;
2. steps the physics one tick, delivering at every substep what the robots'
   simulated receivers produced (sim-ir: the room's lossy IR channel and each
   robot's receiver; sim-can: each robot's simulated motor controller, whose
   feedback frames it publishes back);
3. publishes, stamped with the new time: episode events, a camera frame per
   camera whose frame is due, ``truth/world``, and last the ``clock`` tick.

Run by the launcher as ``python -m protege.sim.node --config sim.json`` (see
sim/config.py and docs/protocol.md, "Simulator node", for the JSON).
"""

from __future__ import annotations

import logging
import math
import os
import statistics
import sys
import threading
import time
from pathlib import Path
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
import zenoh

from ..hardware.backends.sim_can import SimCANControllerHost
from ..hardware.backends.sim_ir import SimIRReceiverHost
from ..hardware.ir_link import IRLinkParams
from ..hardware.can_protocol import MotorControllerParams
from ..hardware.profiles import Actuation, profile
from ..runtime.clock import ClockMaster
from ..runtime.keys import Keys
from ..runtime.messages import CameraFrame, EpisodeEvent, EpisodeTruth, Truth, TruthRobot, TruthView
from ..runtime.trace import tracer
from ..runtime.node import PARENT_ENV, SIM_JOURNAL, STATE_DIR_ENV, Node, configure_logging, run_node_cli
from ..runtime.zconfig import ZenohSettings
from .bodies import DifferentialBody
from ..runtime.config import build_params
from .config import SimConfig
from .referee import Journal, Referee
from .render import Renderer
from .world import Placement, Scenario, World, WorldEvent

__all__ = ["SimConfig", "SimNode", "ActuationHost", "encode_frame", "main"]

log = logging.getLogger("protege.sim")

#: Seconds the node waits after its last publication before closing zenoh (so the `end` event gets out).
LINGER = 0.5
#: How the progress lines name an outcome and the word before its time.
_OUTCOME_WORDS = {"goal": ("goal", "in"), "own_goal": ("own goal", "in"), "timeout": ("timeout", "after")}


def episode_line(event: EpisodeEvent, count: int, placement: Placement | None = None) -> str:
    """The one INFO line a person reads for an episode event: ``episode 3/8 clumsy: goal in 26.6 s``.

    Numbered from 1 out of the schedule's `count` (0 = no fixed count: ``episode 3 clumsy: ...``); a start
    says where the sim placed the robot and the ball (`placement`: the sim's own knowledge, not the event's)
    in mm and degrees; times to 0.1 s. The full event goes to the DEBUG log."""
    robot = event.robot or "everyone"
    head = f"episode {event.episode + 1}/{count}" if count else f"episode {event.episode + 1}"
    detail = event.detail or {}
    if event.event in _OUTCOME_WORDS:
        word, prep = _OUTCOME_WORDS[event.event]
        return f"{head} {robot}: {word} {prep} {float(detail.get('episode_t', 0.0)):.1f} s"
    if event.event == "start":
        parts = []
        pose = placement.robots.get(event.robot) if placement is not None else None
        if pose is not None:
            parts.append(f"{event.robot} at {_mm(pose.x, pose.y)} heading {math.degrees(pose.theta):.0f} deg")
        if placement is not None:
            parts.append(f"ball at {_mm(placement.ball[0], placement.ball[1])}")
        if detail.get("time_limit"):
            parts.append(f"{float(detail['time_limit']):.0f} s limit")
        return f"{head} {robot}: start" + (f", {', '.join(parts)}" if parts else "")
    if event.event == "end":
        return f"schedule done: {detail.get('episodes', event.episode + 1)} episodes"
    return f"{head} {robot}: {event.event}"


def _mm(x: float, y: float) -> str:
    return f"({1000 * float(x):.0f}, {1000 * float(y):.0f}) mm"


class ActuationHost(Protocol):
    """The sim side of a wire: turns what arrived into actuation changes, by sim time (sim-ir, sim-can)."""

    def attach(self, node: Any) -> None: ...

    def step(self, t: float) -> dict[str, Actuation]: ...


def encode_frame(image: np.ndarray, fmt: str, jpeg_quality: int = 90) -> tuple[bytes | memoryview, str]:
    """Pixels of a BGR image in a CameraFrame format: (data, format). bgr8 is a view of `image` (msgpack packs
    it as it packs bytes): no copy of 2.7 MB per frame; the renderer's frames are new arrays nobody changes."""
    if fmt == "bgr8":
        return memoryview(np.ascontiguousarray(image)).cast("B"), fmt
    if fmt == "gray8":
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).tobytes(), fmt
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        raise ValueError(f"unknown frame format {fmt!r}")
    if not ok:
        raise RuntimeError(f"cv2 could not encode a {fmt} frame")
    return buf.tobytes(), fmt


@dataclass
class _CameraOut:
    spec: Any  # CameraSpec
    every: int  # render on ticks divisible by this
    publisher: Any
    seq: int = 0


class SimNode:
    """The sim's logic on an open :class:`Node` (the node owns the zenoh session)."""

    def __init__(self, config: SimConfig, node: Node, *, hosts: list[ActuationHost] | None = None) -> None:
        self.config = config
        self.node = node
        node.role = "sim"
        self.params = config.clock
        self.mode = config.clock.mode
        self.world = World(config.robot_specs(), config.sim.field, config.world_params)
        state_dir = os.environ.get(STATE_DIR_ENV)
        self.journal = Journal(Path(state_dir) / SIM_JOURNAL) if state_dir else None
        self.referee = Referee(config, self._place, stamp=self.stamp, journal=self.journal)
        # only the team's lockstep nodes count: anyone else's token or ack is logged, counted and ignored
        self.master = ClockMaster(node, config.clock, expected=config.expect_lockstep or None)
        self.referee.run = self.master.run
        self.resumed = ""
        if self.journal is not None:
            self.resumed = self.referee.resume(self.journal.read())
            log.info("schedule journal %s: %s", self.journal.path, self.resumed)
        # the running episode's events, for a node that (re)starts in the middle of it (a query on `episode`)
        self._current: list[EpisodeEvent] = []
        self._current_lock = threading.Lock()
        node._declared.append(node.session.declare_queryable(node.keys.episode(), self._on_episode_query))
        self.hosts: list[ActuationHost] = hosts if hosts is not None else self._default_hosts()
        for host in self.hosts:
            host.attach(node)
        node.every(1.0, self.sync_wire_counters)
        self._can_hosts = [h for h in self.hosts if isinstance(h, SimCANControllerHost)]
        keys = node.keys
        # express like the clock (no batching delay), so a tick's frame and truth do not trail its clock tick.
        # Episode events and truth (small) block rather than drop under congestion. Camera frames (2.7 MB): in
        # lockstep they block too, since the frame is part of its tick (a frame zenoh dropped left the vision
        # server to ack after lockstep_frame_wait, 0.5 s, and the robots a frame short: the episode then depended
        # on the machine's load); the team already waits for its slowest member, and a slow subscriber of frames
        # slows it the same way. Outside lockstep they drop, as a real camera's would: blocking on them would let
        # any slow subscriber (a `protege spy` on **) stall a free-running team.
        block_frames = self.master.lockstep
        self.cameras = [
            _CameraOut(spec, max(1, round(1.0 / (spec.fps * config.clock.dt))), node.publisher(
                keys.camera_frame(name), CameraFrame, express=True, block=block_frames))
            for name, spec in config.cameras.items()
        ]
        for cam in self.cameras:
            actual = 1.0 / (cam.every * config.clock.dt)
            if abs(actual - cam.spec.fps) > 0.01 * cam.spec.fps:
                log.warning("camera %s: %.2f fps asked, %.2f fps rendered (one frame every %d ticks of %.4f s)",
                            cam.spec.name, cam.spec.fps, actual, cam.every, config.clock.dt)
        self.truth_pub = node.publisher(keys.truth("world"), Truth, express=True, block=True) \
            if config.sim.publish_truth else None
        self.episode_pub = node.publisher(keys.episode(), EpisodeEvent, express=True, block=True)
        self.episode_truth_pub = node.publisher(keys.truth("episode"), EpisodeTruth, express=True, block=True) \
            if config.sim.publish_truth else None
        self.renderer = Renderer()
        self.render_rng = np.random.default_rng([config.episodes.seed, config.sim.render_seed])
        self._t_wall0 = time.time()
        self._mono0 = time.monotonic()
        self.render_seconds = 0.0
        self.publish_seconds = 0.0
        self.frames = 0
        self.frame_bytes = 0
        self.trace = tracer(node.name)  # bench_team's hop timestamps (runtime/trace.py); None: off

    # ------------------------------------------------------------ hosts
    def _default_hosts(self) -> list[ActuationHost]:
        cfg = self.config
        ir = {rid: r for rid, r in cfg.robots.items() if r.adapter == "sim-ir"}
        can = {rid: r for rid, r in cfg.robots.items() if r.adapter == "sim-can"}
        for rid, r in cfg.robots.items():
            if r.adapter not in ("sim-ir", "sim-can"):
                log.warning("robot %s uses adapter %r, which has no simulated receiver: its body will not move",
                            rid, r.adapter)
        hosts: list[ActuationHost] = []
        if ir:
            params = build_params(IRLinkParams, cfg.sim.ir, "sim.ir")
            channels = {rid: int(r.adapter_options.get("channel", 0)) for rid, r in ir.items()}
            hosts.append(SimIRReceiverHost({rid: profile(r.body) for rid, r in ir.items()}, params,
                                           channels=channels, seed=cfg.episodes.seed * 1000 + cfg.sim.ir_seed))
        if can:
            params = build_params(MotorControllerParams, cfg.sim.can, "sim.can")
            nodes = {rid: int(r.adapter_options.get("can_node", 0)) for rid, r in can.items()}
            hosts.append(SimCANControllerHost({rid: profile(r.body) for rid, r in can.items()}, params=params,
                                              can_nodes=nodes))
        return hosts

    def sync_wire_counters(self) -> None:
        """Copy each simulated wire's own counters (CAN frames dropped or overflowed, IR packets lost) into the
        node's, so the heartbeat shows them live rather than only in the last log line."""
        for host in self.hosts:
            stats = getattr(host, "stats", None)
            if stats is None:
                continue
            for robot, values in stats().items():
                for name, value in values.items():
                    if isinstance(value, int) and ("drop" in name or "overflow" in name or "lost" in name):
                        self.node.counters.set(f"wire/{robot}/{name}", value)

    def close(self) -> None:
        for host in self.hosts:
            close = getattr(host, "close", None)
            if close is not None:
                close()

    # ------------------------------------------------------------ time
    def stamp(self, t: float) -> float:
        """Message time for sim time `t`: sim time, or the wall clock in real mode."""
        return self._t_wall0 + t if self.mode == "real" else t

    def _on_substep(self, t: float) -> None:
        now = self.stamp(t)
        for host in self.hosts:
            for robot, actuation in host.step(now).items():
                self._actuate(robot, actuation)

    def _actuate(self, robot: str, actuation: Actuation) -> None:
        try:
            self.world.actuate(robot, actuation)
            self.node.counters.add(f"actuations/{robot}")
        except ValueError as exc:
            self.node.counters.add(f"rejected/{robot}")
            log.warning("rejected an actuation for %s: %s", robot, exc)

    def _report_wheels(self) -> None:
        for host in self._can_hosts:
            for robot in host.controllers:
                body = self.world.bodies.get(robot)
                if isinstance(body, DifferentialBody):
                    (lp, rp), (lv, rv) = body.wheel_travel, body.wheel_speed
                    host.report_wheels(robot, lp, lv, rp, rv)

    # ------------------------------------------------------------ episodes
    @property
    def done(self) -> bool:
        return self.referee.done

    def log_outcomes(self) -> None:
        """One line per robot the episodes were about: goals, own goals, timeouts, median time to goal.

        At DEBUG under a launcher, which prints the run's summary itself (console/launcher.py): the same
        numbers twice in a row would only bury it."""
        level = logging.DEBUG if os.environ.get(PARENT_ENV) else logging.INFO
        by_robot: dict[str, list[tuple[str, float]]] = {}
        for o in self.referee.outcomes:
            by_robot.setdefault(o.robot or "everyone", []).append((o.kind, o.episode_t))
        for robot, results in sorted(by_robot.items()):
            goals = [t for kind, t in results if kind == "goal"]
            own = sum(kind == "own_goal" for kind, _ in results)
            median = f"{statistics.median(goals):.1f} s" if goals else "-"
            log.log(level, "episodes about %s: %d, goals %d, own goals %d, timeouts %d, median time to goal %s",
                    robot, len(results), len(goals), own, sum(kind == "timeout" for kind, _ in results), median)

    def _place(self, seed: int, scenario: Scenario) -> Placement:
        placement = self.world.reset(seed, scenario)
        # the robots' receivers still hold their last command; the teleported bodies carry on with it
        for host in self.hosts:
            for robot, actuation in getattr(host, "actuations", {}).items():
                if actuation is not None and isinstance(self.world.bodies.get(robot), DifferentialBody):
                    self._actuate(robot, actuation)
        return placement

    def _send(self, events: list[EpisodeEvent]) -> None:
        for msg in events:
            with self._current_lock:
                if msg.event == "reset":
                    self._current = []
                self._current.append(msg)
            self.episode_pub.put(msg)
            self._publish_episode_truth(msg)
            log.debug("episode %d: %s %s", msg.episode, msg.event, msg.detail or "")
            if msg.event != "reset":  # the start line that follows says where everything is
                log.info("%s", episode_line(msg, self.config.episodes.count, self.referee.placement))

    def _publish_episode_truth(self, msg: EpisodeEvent) -> None:
        """The placement of a start (the end ball of an outcome) for the evaluator, on truth/episode."""
        if self.episode_truth_pub is None or msg.event not in ("start", "goal", "own_goal", "timeout"):
            return
        placement = self.referee.placement
        if msg.event == "start" and placement is not None:
            robots = {rid: [p.x, p.y, p.theta] for rid, p in placement.robots.items()}
            ball = [float(v) for v in placement.ball]
        else:
            robots, ball = {}, [float(v) for v in self.referee.end_ball]
        self.episode_truth_pub.put(EpisodeTruth(episode=msg.episode, event=msg.event, t=msg.t, seed=msg.seed,
                                                robot=msg.robot, robots=robots, ball=ball))

    def _on_episode_query(self, query: Any) -> None:
        """Zenoh thread: answer with the events of the running episode since its reset (nothing before the first)."""
        with self._current_lock:
            events = list(self._current)
        encoding = zenoh.Encoding(EpisodeEvent.zenoh_encoding())
        for msg in events:
            try:
                query.reply(self.node.keys.episode(), msg.encode(), encoding=encoding)
            except Exception as exc:  # the querier went away: not the sim's problem
                log.debug("episode query reply failed: %s", exc)
                return
        self.node.counters.add("episode_queries")

    def start_episode(self) -> None:
        self._send(self.referee.start(self.world.t))

    def _handle(self, events: list[WorldEvent]) -> None:
        self._send(self.referee.step(self.world.t, events))

    # ------------------------------------------------------------ output
    def publish_state(self) -> None:
        """Camera frames due at this tick, then truth (the clock tick goes last)."""
        tick, t = self.world.tick, self.stamp(self.world.t)
        scene = None
        views: list[TruthView] = []
        for cam in self.cameras:
            if tick % cam.every:
                continue
            scene = scene or self.world.scene()
            t0 = time.perf_counter()
            image = self.renderer.render(cam.spec, scene, self.render_rng, self.config.sim.render)
            data, fmt = encode_frame(image, self.config.sim.frame_format, self.config.sim.jpeg_quality)
            t1 = time.perf_counter()
            if self.trace is not None:
                self.trace.mark("render", tick)
            cam.publisher.put(CameraFrame(seq=cam.seq, t_capture=t, camera=cam.spec.name, width=cam.spec.width,
                                          height=cam.spec.height, format=fmt, data=data))
            t2 = time.perf_counter()
            if self.trace is not None:
                self.trace.mark("frame", tick)
            if self.truth_pub is not None:  # what this frame could show: detection rates from the outside
                params = self.config.sim.render
                shown = self.renderer.visible_hats(cam.spec, scene, params=params)
                views.append(TruthView(cam.spec.name, cam.seq, sorted(h for h, ok in shown.items() if ok),
                                       self.renderer.ball_visible(cam.spec, scene, params=params)))
            cam.seq += 1
            self.frames += 1
            self.frame_bytes += len(data)
            self.render_seconds += t1 - t0
            self.publish_seconds += t2 - t1
        if self.truth_pub is not None:
            bx, by = self.world.ball
            robots = [TruthRobot(rid, p.x, p.y, p.theta) for rid, p in self.world.poses().items()]
            self.truth_pub.put(Truth(tick=tick, t=t, robots=robots, ball_x=bx, ball_y=by, views=views))

    def advance(self) -> None:
        """One tick: physics, referee, outputs, clock."""
        if self.trace is not None:
            self.trace.mark("begin", self.world.tick + 1)
        events = self.world.step(self._on_substep)
        self._report_wheels()
        self._handle(events)
        if self.done:
            return
        if self.trace is not None:
            self.trace.mark("step", self.world.tick)
        self.publish_state()
        self._publish_tick()

    def _publish_tick(self) -> None:
        if self.mode == "real":
            self.master.tick += 1  # real mode: no sim clock on the wire, nodes use the wall clock
            return
        self.master.publish_tick()

    # ------------------------------------------------------------ loop
    def _pace(self) -> bool:
        """True when wall time allows the next tick (real mode: 1x; else clock.real_time_factor, 0 = free)."""
        rtf = 1.0 if self.mode == "real" else self.params.real_time_factor
        if rtf <= 0:
            return True
        due = self._mono0 + (self.world.t + self.params.dt) / rtf
        return time.monotonic() >= due

    def run(self, max_ticks: int | None = None) -> int:
        """Run the episodes; returns the process exit code (0 when the schedule completed or we were stopped)."""
        node = self.node
        if self.master.lockstep and self.config.expect_lockstep:
            expected = set(self.config.expect_lockstep)
            log.info("waiting for lockstep nodes: %s", ", ".join(sorted(expected)))
            missing = self.master.wait_for(expected)
            if missing:
                log.warning("lockstep nodes not there after %.0f s, starting without them: %s",
                            self.params.join_timeout, ", ".join(sorted(missing)))
        elif self.config.expect_nodes:
            # no lockstep barrier: still let every node come up, so none misses the first episode's start
            expected = set(self.config.expect_nodes)
            log.info("waiting for nodes: %s", ", ".join(sorted(expected)))
            missing = node.wait_for_nodes(expected, self.params.join_timeout)
            if missing:
                log.warning("nodes not there after %.0f s, starting without them: %s",
                            self.params.join_timeout, ", ".join(sorted(missing)))
        if node.stopping or self.done:  # done: a restarted sim whose journal says the schedule ended
            return 0
        self._t_wall0 = time.time()
        self._mono0 = time.monotonic()
        self.start_episode()
        self.publish_state()
        self._publish_tick()
        ticks = 0
        while not node.stopping and not self.done:
            if self.master.ready() and self._pace():
                self.advance()
                ticks += 1
                if max_ticks is not None and ticks >= max_ticks:
                    break
                node.spin_once(0.0)
            else:
                node.spin_once(0.002)
        self.master.end()
        self.log_outcomes()
        if self.frames:
            log.info("published %d frames: %.1f ms render+encode, %.1f ms publish, %.0f kB each",
                     self.frames, 1000 * self.render_seconds / self.frames, 1000 * self.publish_seconds / self.frames,
                     self.frame_bytes / self.frames / 1000)
        for host in self.hosts:
            stats = getattr(host, "stats", None)
            if stats is not None:
                log.debug("%s stats: %s", type(host).__name__, stats())
        return 0


def main(config: SimConfig, *, zenoh_settings: ZenohSettings | None = None) -> int:
    """Run the sim node for `config` until its episodes are done or it is stopped."""
    configure_logging(config.node)
    with Node(config.node, keys=Keys(config.team), zenoh_settings=zenoh_settings or ZenohSettings.from_env()) as node:
        node.install_signal_handlers()
        sim = SimNode(config, node)
        try:
            return sim.run()
        finally:
            node.publish_status()
            time.sleep(LINGER)  # let the last events and heartbeat leave before the session closes
            sim.close()


def _cli(argv: list[str] | None = None) -> int:
    return run_node_cli("python -m protege.sim.node", __doc__.splitlines()[0], SimConfig.from_json_file,
                        lambda config, _args: main(config), argv, what="sim")


if __name__ == "__main__":
    sys.exit(_cli())

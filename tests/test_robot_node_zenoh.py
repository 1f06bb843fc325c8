"""The robot node over real zenoh: in-process with a recording adapter, and as its own process with sim-ir."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from protege.agents.robot_node import RobotConfig, RobotNode, RobotStatus
from protege.hardware.profiles import profile
from protege.runtime.clock import ClockMaster, ClockParams
from protege.runtime.keys import Keys
from protege.runtime.messages import (
    Ack,
    Clock,
    CommandRecord,
    DetectionFrame,
    EpisodeEvent,
)
from protege.runtime.node import Node

from conftest import node_env, wait_until
from support.robots import RecordingAdapter, collect, detections, routed

pytestmark = pytest.mark.integration


def test_sim_clock_robot_decides_when_each_primitive_ends_and_logs_it(zenoh_client):
    keys = Keys("rn-sim")
    cfg = RobotConfig.from_dict({"team": keys.team, "robot": "twin", "body": "wheeled", "clock": "sim",
                                 "node_params": {"status_period": 0.2}})
    body = profile("wheeled")
    records: list[CommandRecord] = []
    statuses: list[RobotStatus] = []
    robot = RobotNode(cfg, zenoh_settings=zenoh_client)
    robot.adapter = RecordingAdapter("twin", body, clock=robot.now)
    with robot, Node("referee", keys=keys, zenoh_settings=zenoh_client) as ref:
        collect(ref, keys.commands("twin"), CommandRecord, records)
        collect(ref, keys.robot_status("twin"), RobotStatus, statuses)
        clock = ref.publisher(keys.clock(), Clock)
        vision = ref.publisher(keys.detections("main"), DetectionFrame)
        episode = ref.publisher(keys.episode(), EpisodeEvent)
        # both ways: the robot hears the referee, and the referee hears the robot's log and status
        assert routed(clock, vision, episode, robot._commands, robot._status), "subscriptions never propagated"
        episode.put(EpisodeEvent(episode=0, event="start", t=0.0, seed=3))
        assert wait_until(lambda: robot.spin_once(0.01) >= 0 and robot.brain.playing, 3)
        dt = 1 / 30
        for tick in range(40):  # 1.33 s of sim time
            t = tick * dt
            vision.put(detections(t - dt / 2))
            # a frame captured before the tick is in before the tick (one captured at the tick would be seen at
            # the next: a lockstep member knows at tick k what was captured before t_k, runtime/node.py _due)
            assert wait_until(lambda: robot.spin_once(0.01) >= 0 and robot.brain.view.frames > tick, 2)
            clock.put(Clock(tick=tick, t=t, dt=dt))
            deadline = time.monotonic() + 2
            while robot.participant.clock.tick < tick and time.monotonic() < deadline:
                robot.spin_once(0.01)
        episode.put(EpisodeEvent(episode=0, event="goal", t=40 * dt))
        assert wait_until(lambda: robot.spin_once(0.01) >= 0 and robot.brain.state == "paused", 3)
        assert wait_until(lambda: ref.spin_once(0.01) >= 0 and len(records) >= 5
                          and any(s.state == "paused" for s in statuses), 3)
    # lined up behind the ball: the expert pushes, one primitive every 0.3 s of sim time
    assert [r.primitive for r in records] == ["forward"] * len(records)
    starts = [r.t_start for r in records]
    assert starts[0] == pytest.approx(0.0)
    assert all(b - a == pytest.approx(0.3, abs=1e-6) for a, b in zip(starts, starts[1:]))
    assert all(r.robot == "twin" and r.skill == "expert" and r.delivered and r.duration == 0.3 for r in records)
    # the wire saw each forward and the stop at the end of each (the next forward supersedes it), then a stop
    wire = robot.adapter.wire
    assert wire[0] == (0.0, body.primitive("forward").command)
    assert wire[-1][1].left == 0.0 and wire[-1][1].right == 0.0  # the pause stopped the motors
    assert statuses[-1].executed == len(records)


def test_adapter_errors_are_counted_reported_and_never_stop_the_loop(zenoh_client):
    keys = Keys("rn-err")
    cfg = RobotConfig.from_dict({"team": keys.team, "robot": "twin", "body": "wheeled", "clock": "sim",
                                 "node_params": {"error_backoff": 0.0, "autostart": True}})
    records: list[CommandRecord] = []
    robot = RobotNode(cfg, zenoh_settings=zenoh_client)
    robot.adapter = RecordingAdapter("twin", profile("wheeled"), clock=robot.now, fail_every=2)
    with robot, Node("referee", keys=keys, zenoh_settings=zenoh_client) as ref:
        collect(ref, keys.commands("twin"), CommandRecord, records)
        clock = ref.publisher(keys.clock(), Clock)
        vision = ref.publisher(keys.detections("main"), DetectionFrame)
        assert routed(clock, vision, robot._commands), "subscriptions never propagated"
        for tick in range(60):
            t = tick * 0.1
            vision.put(detections(t))
            clock.put(Clock(tick=tick, t=t, dt=0.1))
            deadline = time.monotonic() + 2
            while robot.participant.clock.tick < tick and time.monotonic() < deadline:
                robot.spin_once(0.01)
        assert wait_until(lambda: ref.spin_once(0.01) >= 0 and len(records) >= 10, 3)
        status = robot.brain.status(robot.now(), "recording")
        assert robot.state == "running"
    assert status.adapter_errors > 0 and "transmitter unplugged" in status.last_error
    assert robot.counters.get("adapter_errors") == status.adapter_errors
    delivered = [r.delivered for r in records]
    assert True in delivered and False in delivered  # failed sends are logged as not delivered


def test_robot_process_in_lockstep_with_sim_ir(router_endpoint, zenoh_client, tmp_path):
    keys = Keys("rn-lock")
    config = {"team": keys.team, "node": "twin", "robot": "twin", "body": "wheeled", "hat": 1,
              "adapter": "sim-ir", "skill": "expert", "clock": {"mode": "lockstep", "dt": 1 / 30},
              "robots": {}, "imitator": {}}
    path = tmp_path / "twin.json"
    path.write_text(json.dumps(config))
    log_path = tmp_path / "twin.log"  # a file, not a pipe: nobody reads a pipe while the robot runs
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "protege.agents.robot_node", "--config", str(path)],
                                env=node_env(router_endpoint), stdout=log, stderr=subprocess.STDOUT)
    try:
        records: list[CommandRecord] = []
        acks: list[Ack] = []
        ir: list[bytes] = []
        with Node("sim", keys=keys, zenoh_settings=zenoh_client) as sim:
            master = ClockMaster(sim, ClockParams(mode="lockstep", dt=1 / 30, ack_timeout=5.0))
            collect(sim, keys.commands("twin"), CommandRecord, records)
            collect(sim, keys.ack("twin"), Ack, acks)
            sim.subscribe_raw(keys.ir("twin"), lambda payload, key: ir.append(payload))
            truth_pub = sim.session.declare_publisher(keys.truth("world"))
            vision = sim.publisher(keys.detections("main"), DetectionFrame)
            episode = sim.publisher(keys.episode(), EpisodeEvent)
            assert master.wait_for({"twin"}, timeout=20) == set(), "the robot never joined the lockstep"
            # its lockstep token came after its subscriptions; still, wait until ours match them
            assert routed(vision, episode), "the robot's subscriptions never matched"
            episode.put(EpisodeEvent(episode=0, event="start", t=0.0, seed=1, robot="twin"))
            for _ in range(30):  # 1 s of sim time, each tick waiting for the robot's ack
                vision.put(detections((master.tick + 1) * master.params.dt))  # the frame of the coming tick
                message = master.publish_tick()
                deadline = time.monotonic() + 5
                while not master.ready() and time.monotonic() < deadline:
                    sim.spin_once(0.01)
                assert master.ready(), f"tick {message.tick} was never acked"
            assert wait_until(lambda: sim.spin_once(0.01) >= 0 and len(records) >= 3 and len(ir) > 0
                              and any(a.tick == 29 for a in acks), 3)
            # the robot never subscribes to ground truth: nobody matches a truth/ publisher
            assert not truth_pub.matching_status.matching
            truth_pub.undeclare()
        assert master.dropped() == set()
        assert sorted({a.tick for a in acks}) == list(range(30))
        assert [r.primitive for r in records][:3] == ["forward"] * 3
        # sim time: the first decision comes with the first tick that has a frame (at most one idle retry
        # later), then one every 9 ticks (0.3 s), whatever the wall-clock timing of the processes
        ticks = [round(r.t_start * 30) for r in records]
        assert ticks[0] <= 3
        assert all(b - a == 9 for a, b in zip(ticks, ticks[1:]))
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert proc.returncode == 0, log_path.read_text(errors="replace")[-2000:]


def test_the_world_view_s_routine_filtering_is_counted_by_reason_not_as_rejections(zenoh_client):
    """A far small hat under the world view's confidence floor is filtering, named by robot; not bad input."""
    cfg = RobotConfig.from_dict({"team": "rn-filter", "robot": "twin", "body": "wheeled", "clock": "sim"})
    robot = RobotNode(cfg, zenoh_settings=zenoh_client)
    robot.adapter = RecordingAdapter("twin", profile("wheeled"), clock=robot.now)
    with robot:
        view = robot.brain.view
        floor = view.params.min_robot_confidence
        for t in (1.0, 2.0, 3.0):
            view.observe_robot("tank", 0.5, 0.6, 0.0, t, confidence=floor / 2)
        robot.status()
        view.observe_robot("tank", 0.5, 0.6, 0.0, 4.0, confidence=floor / 2)
        view.observe_robot("tank", 0.5, 0.6, 0.0, 5.0, confidence=floor * 2)
        view.observe_robot("tank", 0.5, 0.6, 0.0, 4.5, confidence=floor * 2)
        counters = robot.status().counters
    assert counters["filtered/worldview/low_confidence/tank"] == 4  # counted once each, across two statuses
    assert counters["filtered/worldview/out_of_order/tank"] == 1
    assert not any(k.startswith("rejected/worldview") for k in counters)

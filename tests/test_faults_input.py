"""Issue #11, the input rows: a future capture time, absurd poses, an oversized frame. Each is refused where
every subscriber gets it (the node's decode path, runtime/bounds.py), counted by reason, and good traffic flows."""

from __future__ import annotations

import io
import math
import threading
import time

import msgpack
import pytest
import zenoh

from protege.agents.robot_node import RobotConfig, RobotNode
from protege.hardware.profiles import profile
from protege.runtime.bounds import BoundsParams, InputBounds, Rejected, decode_bounded, field_env, field_from_env
from protege.runtime.geometry import FieldSpec
from protege.runtime.keys import Keys
from protege.runtime.messages import (
    BallDetection,
    Clock,
    DecodeError,
    DetectionFrame,
    EpisodeEvent,
    RobotDetection,
    RobotPose,
)
from protege.runtime.node import Node
from protege.console.tools import nodes

from conftest import wait_until
from support.robots import RecordingAdapter, detections, routed

DT = 1 / 30


def _frame(t, robots=(), balls=()):
    return DetectionFrame(seq=0, t_capture=t, t_sent=t, camera="main", robots=list(robots), balls=list(balls))


def _robot(x, y, rid="twin", theta=0.0, conf=0.9):
    return RobotDetection(rid, 1, x, y, theta, conf, 0.0, 0.0)


def _bounds(**kw):
    counted: list[str] = []
    b = InputBounds(BoundsParams(**kw), field=FieldSpec(), now=lambda: 100.0)
    return b, counted, counted.append


# ------------------------------------------------------------------ pure


def test_an_oversized_payload_is_refused_before_it_is_parsed():
    huge = _frame(1.0, [_robot(0.0, 0.0)] * 400_000).encode()  # the 39 MB-class frame
    assert len(huge) > BoundsParams().max_payload
    with pytest.raises(Rejected) as err:
        decode_bounded(DetectionFrame, huge)
    assert err.value.reason == "too_large"
    many = _frame(1.0, [_robot(0.0, 0.0)] * 300).encode()  # small enough, but too many records
    assert len(many) < BoundsParams().max_payload
    with pytest.raises(Rejected) as err:
        decode_bounded(DetectionFrame, many)
    assert err.value.reason == "too_many_records"
    with pytest.raises(DecodeError):
        decode_bounded(DetectionFrame, b"\xc1")
    assert decode_bounded(DetectionFrame, _frame(1.0, [_robot(0.1, 0.2)]).encode()).robots[0].x == 0.1


def test_a_future_capture_is_refused_against_the_nodes_own_clock():
    b, counted, count = _bounds()
    pose = RobotPose("twin", 0, 1e9, 0.0, 0.0, 0.0, 0.9)
    assert b.check(pose, count) is None and counted == ["future"]
    assert b.check(RobotPose("twin", 0, 100.5, 0.0, 0.0, 0.0, 0.9), count) is not None
    assert b.check(_frame(1e9, [_robot(0, 0)]), count) is None and counted[-1] == "future"
    assert b.check(EpisodeEvent(0, "start", 1e9), count) is None


def test_under_a_sim_clock_the_future_starts_at_the_newest_plausible_tick_received():
    b = InputBounds(field=FieldSpec(), now=lambda: 0.0, sim_clock=lambda: True)
    counted: list[str] = []
    assert b.horizon() is None  # no tick yet: nothing is judged by time
    for k in range(100):
        b.check(Clock(k, k * DT, DT, True, "r"), counted.append)
    b.check(Clock(10 ** 9, 10 ** 9 * DT, DT, True, "r"), counted.append)  # forged: does not open the future
    assert b.horizon() == pytest.approx(99 * DT + 1.0)
    assert b.check(RobotPose("twin", 0, 99 * DT, 0.0, 0.0, 0.0, 0.9), counted.append) is not None
    assert b.check(RobotPose("twin", 0, 1000.0, 0.0, 0.0, 0.0, 0.9), counted.append) is None
    assert counted == ["future"]


def test_absurd_poses_are_refused_by_the_field_and_by_speed():
    b, counted, count = _bounds()
    assert b.check(RobotPose("twin", 0, 1.0, 1e308, 0.0, 0.0, 0.9), count) is None
    assert b.check(RobotPose("twin", 0, 1.0, 50.0, 0.0, 0.0, 0.9), count) is None
    assert b.check(RobotPose("twin", 0, 1.0, math.nan, 0.0, 0.0, 0.9), count) is None
    assert b.check(RobotPose("twin", 0, 1.0, 0.0, 0.0, 0.0, 7.0), count) is None
    assert counted == ["out_of_field", "out_of_field", "not_finite", "out_of_range"]
    counted.clear()
    assert b.check(RobotPose("twin", 0, 1.0, 0.0, 0.0, 0.0, 0.9), count) is not None
    assert b.check(RobotPose("twin", 0, 1.1, 1.2, 0.0, 0.0, 0.9), count) is None  # 12 m/s
    assert counted == ["too_fast"]
    assert b.check(RobotPose("twin", 0, 1.2, 1.21, 0.0, 0.0, 0.9), count) is not None  # confirmed: it is there
    b.check(EpisodeEvent(1, "reset", 1.3), count)  # the referee teleports everything
    assert b.check(RobotPose("twin", 0, 1.3, -1.2, 0.0, 0.0, 0.9), count) is not None
    assert counted == ["too_fast"]


def test_a_detection_frame_keeps_its_good_records_and_counts_the_bad_ones():
    b, counted, count = _bounds()
    frame = _frame(1.0, [_robot(0.1, 0.0, "twin"), _robot(1e308, 0.0, "tank"), _robot(math.inf, 0.0, "x")],
                   [BallDetection(0.0, 0.0, 0.8), BallDetection(0.0, 60.0, 0.8)])
    out = b.check(frame, count)
    assert [r.id for r in out.robots] == ["twin"] and len(out.balls) == 1
    assert sorted(counted) == ["not_finite", "out_of_field", "out_of_field"]


def test_the_launcher_hands_the_field_through_the_environment():
    spec = FieldSpec(length=4.0, width=3.0, goal_width=0.8)
    assert field_from_env({"PROTEGE_FIELD": field_env(spec)}) == spec
    assert field_from_env({}) is None and field_from_env({"PROTEGE_FIELD": "{nonsense"}) is None


# ------------------------------------------------------------------ a robot node over zenoh


@pytest.mark.integration
def test_a_robot_survives_a_future_frame_absurd_poses_and_an_oversized_frame(zenoh_client):
    keys = Keys("fault-input")
    cfg = RobotConfig.from_dict({"team": keys.team, "robot": "twin", "body": "wheeled", "clock": "sim",
                                 "node_params": {"autostart": True, "status_period": 0.2}})
    robot = RobotNode(cfg, zenoh_settings=zenoh_client, )
    robot.adapter = RecordingAdapter("twin", profile("wheeled"), clock=robot.now)
    with robot, Node("sim", keys=keys, zenoh_settings=zenoh_client) as sim:
        clock = sim.publisher(keys.clock(), Clock)
        vision = sim.publisher(keys.detections("main"), DetectionFrame)
        raw = sim.session.declare_publisher(keys.detections("main"), congestion_control=zenoh.CongestionControl.BLOCK)
        assert routed(clock, vision)
        key = keys.detections("main")

        def run(ticks, start):
            for tick in range(start, start + ticks):
                t = tick * DT
                vision.put(detections(t))
                clock.put(Clock(tick=tick, t=t, dt=DT))
                deadline = time.monotonic() + 2
                while robot.participant.clock.tick < tick and time.monotonic() < deadline:
                    robot.spin_once(0.01)

        run(20, 0)
        # the poison pill: a frame from the far future; then absurd poses; then a 39 MB frame
        vision.put(detections(1e9))
        vision.put(detections(20 * DT, me=(1e308, 0.0, 0.0)))
        vision.put(detections(20 * DT, me=(50.0, 0.0, 0.0), ball=(0.0, -40.0)))
        raw.put(_frame(20 * DT, [_robot(0.0, 0.0)] * 400_000).encode())
        raw.put(msgpack.packb({"v": 1, "kind": "detection_frame", "seq": 0, "t_capture": 1.0, "t_sent": 1.0,
                               "camera": "main", "robots": [[0] * 8] * 300, "balls": []}))
        reasons = {r: f"rejected/{key}/{r}" for r in ("future", "out_of_field", "too_large", "too_many_records")}
        assert wait_until(lambda: robot.spin_once(0.01) >= 0 and robot.counters.get(reasons["future"]) == 1
                          and robot.counters.get(reasons["out_of_field"]) == 3
                          and robot.counters.get(reasons["too_large"]) == 1
                          and robot.counters.get(reasons["too_many_records"]) == 1, 30), robot.counters.snapshot()
        sends = robot.adapter.sends
        run(20, 20)
        # later poses are used: it sees itself now (waited for: on a busy host the express clock can overtake the
        # last frames' detections, which are batched; a robot stuck on the future frame would never get there)
        assert wait_until(lambda: robot.spin_once(0.01) >= 0
                          and 0.0 <= robot.brain.status(robot.now(), "recording").pose_age < 0.2, 10), \
            robot.brain.status(robot.now(), "recording")
        assert robot.adapter.sends > sends  # and goes on deciding
        mine = robot.brain.view.robots["twin"]
        assert abs(mine.x) < 1.0 and mine.t < 2.0
        # visible in `protege nodes`: rejections by reason
        out = io.StringIO()
        stop = threading.Event()
        spinner = threading.Thread(target=lambda: [robot.spin_once(0.01) for _ in iter(stop.is_set, True)])
        spinner.start()
        try:
            assert wait_until(lambda: nodes(zenoh_client, f"protege/{keys.team}", listen=0.5, out=out)
                              .get("twin", {}).get("rejected", 0) >= 6, 10)
        finally:
            stop.set()
            spinner.join(5)
        assert "future:1" in out.getvalue() and "out_of_field:3" in out.getvalue()
        raw.undeclare()

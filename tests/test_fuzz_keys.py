"""Issue #11, fuzz: random payloads, wrong types, huge arrays, NaN/inf, future and out-of-field values on every
key the team's nodes subscribe to, while a launched team runs in lockstep (sim, vision, two robots: sim-ir and
sim-can). No node crashes, every bad sample is counted by every node that subscribes to its key, the clock keeps
ticking, and no NaN reaches a robot's state."""

from __future__ import annotations

import io
import math

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protege.console.launcher import Launcher
from protege.runtime.messages import DecodeError, NodeStatus
from protege.console.team import parse_team
from protege.runtime.zconfig import client_settings, open_session

from conftest import wait_until

pytestmark = [pytest.mark.integration, pytest.mark.slow]

TEAM = {
    "team": "fuzz", "zenoh": {"port": 0},
    "clock": {"mode": "lockstep", "ack_timeout": 3.0},
    "episodes": {"count": 0, "time_limit": 20.0},
    "camera": {"main": {"width": 320, "height": 180}},
    "sim": {"episode_robots": ["tank", "twin"]},
    "robots": {"tank": {"body": "tank", "hat": 2, "adapter": "sim-ir"},
               "twin": {"body": "wheeled", "hat": 1, "adapter": "sim-can"}},
}
P = "protege/fuzz"
DT = 1 / 30
NAN, INF = float("nan"), float("inf")
BAD_FLOATS = st.sampled_from([NAN, INF, -INF])
INTS = st.integers(-2 ** 63, 2 ** 64 - 1)  # what msgpack can carry (a bigger int cannot even be sent)
WRONG = st.one_of(st.text(max_size=5), st.lists(INTS, max_size=3), st.none(), st.binary(max_size=4))

# a template per key, and the fields whose poisoning keeps it bad whatever else is drawn
_det = {"id": "tank", "hat": 2, "x": 0.0, "y": 0.0, "theta": 0.0, "confidence": 0.9, "px": 1.0, "py": 1.0}
TEMPLATES = {
    f"{P}/clock": {"v": 1, "kind": "clock", "tick": 5, "t": 123.0, "dt": DT, "lockstep": True, "run": ""},
    f"{P}/ack/tank": {"v": 1, "kind": "ack", "node": "tank", "tick": 2 ** 62, "run": "not-the-run"},
    f"{P}/episode": {"v": 1, "kind": "episode_event", "episode": 0, "event": "start", "t": 1e9, "seed": 1,
                     "robot": "", "detail": {"robots": {"tank": [50.0, 0.0, 0.0]}, "ball": [0.0, 1e308]}},
    f"{P}/vision/main/detections": {"v": 1, "kind": "detection_frame", "seq": 1, "t_capture": 1e9, "t_sent": 0.0,
                                    "camera": "main", "robots": [dict(_det, x=1e308)],
                                    "balls": [{"x": 0.0, "y": 60.0, "confidence": 0.9}]},
    f"{P}/robot/tank/ir": {"v": 1, "kind": "ir_packet", "robot": "tank", "t_sent": NAN, "sender": "x",
                           "data": 7, "repeat": 0},
    f"{P}/robot/twin/can": {"v": 1, "kind": "can_frame", "arbitration_id": "x", "is_extended_id": False, "dlc": 8,
                            "data": b"\0" * 8, "timestamp": 0.0},
    f"{P}/camera/main/frame": {"v": 1, "kind": "camera_frame", "seq": 0, "t_capture": 0.0, "camera": "main",
                               "width": 320, "height": 180, "format": "bgr8", "data": b"\0" * 10},
}
KEYS = sorted(TEMPLATES)


@st.composite
def bad_sample(draw):
    key = draw(st.sampled_from(KEYS))
    how = draw(st.sampled_from(["bytes", "junk", "poison", "huge", "wrong"]))
    if how == "bytes":
        return key, draw(st.binary(min_size=0, max_size=64).filter(lambda b: not b.startswith(b"\x87")))
    if how == "junk":  # msgpack that is no message: never a map with the key's kind
        junk = draw(st.recursive(st.one_of(INTS, st.floats(), st.text(max_size=8), st.none()),
                                 lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4),
                                                                                             inner, max_size=4),
                                 max_leaves=10))
        return key, msgpack.packb(junk)
    payload = dict(TEMPLATES[key])
    fields = [f for f in payload if f not in ("v", "kind")]
    field = draw(st.sampled_from(fields))
    if how == "poison":
        payload[field] = draw(st.one_of(BAD_FLOATS, st.just(1e308), st.just(-50.0)))
    elif how == "huge":
        payload["robots" if "robots" in payload else field] = [dict(_det)] * draw(st.integers(300, 2000))
    else:
        payload[field] = draw(WRONG)
    return key, msgpack.packb(payload, use_bin_type=True)


@pytest.fixture(scope="module")
def team(tmp_path_factory):
    run = tmp_path_factory.mktemp("fuzz")
    launcher = Launcher(parse_team(TEAM), run / "run", echo=io.StringIO())
    launcher.start()
    status: dict[str, dict[str, int]] = {}
    robots: dict[str, dict] = {}
    with open_session(client_settings(launcher.endpoint)) as session:
        def on_status(sample: zenoh.Sample) -> None:
            try:
                st_ = NodeStatus.decode(sample.payload.to_bytes())
            except DecodeError:
                return
            status[st_.node] = st_.counters

        def on_robot(sample: zenoh.Sample) -> None:
            robots[str(sample.key_expr).split("/")[-2]] = msgpack.unpackb(sample.payload.to_bytes())

        session.declare_subscriber(f"{P}/status/*", on_status)
        session.declare_subscriber(f"{P}/robot/*/status", on_robot)
        pubs = {k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in KEYS}
        clock = f"sent/{P}/clock"
        ok = wait_until(lambda: launcher.poll() is None and status.get("sim", {}).get(clock, 0) > 30
                        and {"tank", "twin", "vision-main"} <= set(status), 120)
        assert ok, f"the team did not start ticking: {sorted(status)}"
        yield launcher, pubs, status, robots
    launcher.stop()


def _bad_seen(counters: dict[str, int], key: str) -> int:
    return counters.get(f"dropped/{key}", 0) + sum(v for k, v in counters.items() if k.startswith(f"rejected/{key}/"))


def test_bad_samples_on_every_key_are_counted_and_the_team_goes_on(team):
    launcher, pubs, status, robots = team
    sent: dict[str, int] = {k: 0 for k in KEYS}
    before = {node: dict(c) for node, c in status.items()}
    ticks_before = status["sim"][f"sent/{P}/clock"]

    @settings(max_examples=120, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                     HealthCheck.data_too_large])
    @given(bad_sample())
    def publish(sample):
        key, payload = sample
        pubs[key].put(payload)
        sent[key] += 1

    publish()
    assert all(n > 0 for n in sent.values()), sent
    subscribers = {f"{P}/clock": ["tank", "twin", "vision-main"], f"{P}/episode": ["tank", "twin"],
                   f"{P}/vision/main/detections": ["tank", "twin"], f"{P}/ack/tank": ["sim"],
                   f"{P}/robot/tank/ir": ["sim"]}

    def counted() -> list[str]:
        missing = []
        for key, nodes in subscribers.items():
            for node in nodes:
                got = _bad_seen(status.get(node, {}), key) - _bad_seen(before.get(node, {}), key)
                if got < sent[key]:
                    missing.append(f"{node} counted {got} of {sent[key]} on {key}")
        can = f"{P}/robot/twin/can"
        for node, gauge in (("sim", "wire/twin/bus_dropped"), ("twin", "wire/dropped")):
            got = status.get(node, {}).get(gauge, 0) - before.get(node, {}).get(gauge, 0)
            if got < sent[can]:
                missing.append(f"{node} counted {got} of {sent[can]} on {can}")
        vision = status.get("vision-main", {})
        seen = sum(vision.get(k, 0) - before["vision-main"].get(k, 0) for k in ("frames_dropped", "frames_skipped"))
        if seen < sent[f"{P}/camera/main/frame"]:
            missing.append(f"vision-main dropped or skipped {seen} of {sent[f'{P}/camera/main/frame']} frames")
        return missing

    assert wait_until(lambda: not counted(), 30), counted()
    # good traffic keeps flowing: the lockstep clock goes on with every member
    assert wait_until(lambda: status["sim"][f"sent/{P}/clock"] >= ticks_before + 60, 60)
    assert launcher.poll() is None
    assert {name: c.total_restarts for name, c in launcher.children.items()} == {n: 0 for n in launcher.children}
    for node in ("sim", "vision-main", "tank", "twin"):
        errors = {k: v for k, v in status[node].items() if k.startswith("handler_errors/")}
        assert not errors, f"{node}: {errors}"
    # no NaN reached a robot's state: what it reports of its own view is finite
    assert wait_until(lambda: {"tank", "twin"} <= set(robots), 10)
    for robot, st_ in robots.items():
        for field in ("t", "pose_age", "ball_age"):
            assert math.isfinite(st_[field]), (robot, field, st_)

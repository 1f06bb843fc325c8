"""Issue #11, the clock rows: a lockstep clock that cannot be frozen or switched off.

Pure tests of the barrier and the follower's rules, then real zenoh: a forged tick against a robot node,
forged acks and liveliness tokens against the master, a router outage that pauses the clock.
"""

from __future__ import annotations

import signal
import threading
import time

import pytest

from protege.agents.robot_node import RobotConfig, RobotNode
from protege.hardware.profiles import profile
from protege.runtime.clock import ClockMaster, ClockParams, LockstepBarrier, LockstepParticipant, consistent
from protege.runtime.keys import Keys
from protege.runtime.messages import Ack, Clock, DetectionFrame
from protege.runtime.node import Counters, Node
from protege.runtime.zconfig import client_settings

from conftest import start_router, wait_until
from support.robots import RecordingAdapter, detections, routed

DT = 1 / 30


# ------------------------------------------------------------------ the barrier, pure


def test_acks_ahead_of_the_tick_and_of_unexpected_nodes_are_refused():
    b = LockstepBarrier(ack_timeout=1.0, expected={"a", "b"})
    assert b.join("a") and b.join("b") and not b.join("ghost")
    b.begin(0, 0.0)
    assert b.ack("a", 2 ** 62) == "ahead" and b.ack("b", 2 ** 62) == "ahead"
    assert not b.ready(0.1)  # six forged acks do not switch lockstep off
    assert b.ack("ghost", 0) == "unexpected" and "ghost" not in b.members
    assert b.ack("a", 0) is None and b.ack("b", 0) is None and b.ready(0.2)


def test_the_barrier_waits_for_a_crashed_member_then_goes_on_without_it():
    b = LockstepBarrier(ack_timeout=1.0, expected={"a", "b"}, rejoin_wait=5.0)
    b.join("a"), b.join("b")
    b.begin(0, 0.0)
    b.ack("a", 0)
    b.leave("b", 0.5)  # its token vanished: killed, being restarted
    assert not b.ready(1.0) and "b to come back" in b.waiting_for
    b.join("b", 1.0)  # restarted
    assert b.pending() == {"b"} and not b.ready(1.1)
    b.ack("b", 0)
    assert b.ready(1.2)
    b.begin(1, 2.0)
    b.ack("a", 1)
    b.leave("b", 2.0)
    assert not b.ready(6.9) and b.ready(7.1)  # gone for good: after rejoin_wait the team goes on


def test_the_barrier_waits_when_every_expected_node_is_gone_instead_of_free_running():
    b = LockstepBarrier(ack_timeout=1.0, expected={"a", "b"})
    b.join("a"), b.join("b")
    b.begin(0, 0.0)
    assert not b.ready(0.5)
    assert not b.ready(1.5)  # both silent: dropped, and then there is nobody to tick for
    assert b.dropped == {"a", "b"} and "none of a, b is acking" in b.waiting_for
    assert not b.ready(100.0)
    b.ack("a", 0)  # traffic is back
    assert b.ready(100.1)
    unbounded = LockstepBarrier(ack_timeout=1.0)  # no expectations (a tool, a test): the old rule
    unbounded.join("a")
    unbounded.begin(0, 0.0)
    assert unbounded.ready(1.5) and unbounded.dropped == {"a"}


def test_consistent_clock_messages():
    assert consistent(Clock(30, 1.0, DT))
    assert not consistent(Clock(10 ** 12, 1.0, DT))  # t is not tick * dt
    assert not consistent(Clock(3, float("nan"), DT)) and not consistent(Clock(3, 0.1, 0.0))
    assert not consistent(Clock(-1, -DT, DT))


# ------------------------------------------------------------------ the follower, on a stand-in node


class StubNode:
    """What a participant uses of a node, with the ack publisher and clock subscription kept in lists."""

    def __init__(self) -> None:
        self.name = "me"
        self.keys = Keys("stub")
        self.counters = Counters()
        self.log = __import__("logging").getLogger("stub")
        self.acks: list[Ack] = []
        self.on_clock = None
        self.session = None

    def publisher(self, key, kind, **_):
        acks = self.acks

        class Pub:
            def put(self, message):
                acks.append(message)

        return Pub()

    def subscribe(self, key, kind, handler, depth=0):
        self.on_clock = handler

    def _call(self, fn, *args):
        fn(*args)


class Wall:
    """A wall clock the test moves by hand: the follower's "has the followed run gone quiet" without sleeping."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _follower():
    node = StubNode()
    wall = Wall()
    p = LockstepParticipant(node, lockstep=False, params=ClockParams(max_tick_jump=10, switch_quiet=1.0), wall=wall)
    p.lockstep = True  # acks on, without a liveliness token (no session here)
    ticks, resets = [], []
    p.on_tick(lambda tick, t: ticks.append(tick))
    p.on_reset(resets.append)

    def send(tick, run="r1", resend=0):
        node.on_clock(Clock(tick, tick * DT, DT, True, run, resend), "")

    return node, p, ticks, resets, send, wall


def test_a_forged_tick_is_refused_and_the_real_clock_goes_on():
    node, p, ticks, _resets, send, _wall = _follower()
    for k in range(5):
        send(k)
    send(10 ** 12)  # forged: one message far ahead
    send(5)
    send(6)
    assert ticks == [0, 1, 2, 3, 4, 5, 6] and p.clock.tick == 6
    assert node.counters.get("rejected/protege/stub/clock/jump") == 1
    node.on_clock(Clock(10 ** 12, 1.0, DT, True, "r1"), "")  # forged with a made-up time
    assert node.counters.get("rejected/protege/stub/clock/inconsistent") == 1 and p.clock.tick == 6


def test_a_real_jump_is_followed_once_confirmed_and_the_followed_clock_is_quiet():
    node, p, ticks, _resets, send, wall = _follower()
    send(0)
    send(500)  # a follower whose queue overflowed: the clock really is there ...
    send(501)  # ... but the run it follows was heard just now: not yet
    assert ticks == [0] and node.counters.get("rejected/protege/stub/clock/jump") == 2
    wall.t = 1.0  # nothing of the followed run for switch_quiet
    send(502)
    assert ticks == [0, 502] and node.counters.get("clock/skipped") == 501


def test_a_new_run_resets_the_follower_once_a_re_send_confirms_it():
    node, p, ticks, resets, send, wall = _follower()
    for k in range(40):
        send(k)
    wall.t = 5.0  # the sim was killed and restarted
    send(0, "r2")  # refused once ...
    send(0, "r2")  # ... and the same message again is no confirmation
    assert p.clock.run == "r1" and resets == []
    send(0, "r2", resend=1)  # the master's numbered re-send of the un-acked tick is
    assert p.clock.run == "r2" and p.clock.tick == 0 and resets == ["r2"] and ticks[-1] == 0
    assert [a.run for a in node.acks[-1:]] == ["r2"] and node.counters.get("clock/resets") == 1
    send(1, "r2")
    assert ticks[-2:] == [0, 1]


def test_a_forged_message_sent_twice_never_switches_runs():
    node, p, ticks, resets, send, wall = _follower()
    for k in range(20):
        send(k)
    forged = Clock(10 ** 12, 10 ** 12 / 30, 1 / 30, True, "evil")  # the fault probe's message
    node.on_clock(forged, "")
    node.on_clock(forged, "")
    wall.t = 100.0  # even once the real clock has gone quiet, a repeat confirms nothing
    node.on_clock(forged, "")
    assert p.clock.run == "r1" and resets == [] and ticks == list(range(20))
    assert node.counters.get("rejected/protege/stub/clock/run") == 3


def test_a_forged_stream_never_takes_over_a_live_clock():
    node, p, ticks, resets, send, wall = _follower()
    for k in range(20):
        send(k)
    for k in range(5):  # a consistent forged stream, interleaved with the live clock
        send(10 ** 12 + k, "forged")
        send(20 + k)
        wall.t += 0.1
    send(0, "forged")
    for k in range(25, 30):
        send(k)
    assert p.clock.run == "r1" and p.clock.tick == 29 and resets == []
    for run in ("a", "b") * 5:  # alternating runs confirm nothing, even on a quiet clock
        wall.t += 2.0
        send(10 ** 9, run)
    assert p.clock.run == "r1" and resets == []


# ------------------------------------------------------------------ over zenoh


def _spin_in_thread(node: Node, stop: threading.Event) -> threading.Thread:
    def loop():
        while not stop.is_set():
            node.spin_once(0.01)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    return thread


def _tick(master: ClockMaster, sim: Node, timeout: float = 5.0) -> None:
    master.publish_tick()
    deadline = time.monotonic() + timeout
    while not master.ready():
        assert time.monotonic() < deadline, f"tick {master.tick} was never acked ({master.waiting})"
        sim.spin_once(0.005)


@pytest.mark.integration
def test_a_forged_clock_tick_does_not_stop_a_robot_deciding(zenoh_client):
    keys = Keys("fault-tick")
    cfg = RobotConfig.from_dict({"team": keys.team, "robot": "twin", "body": "wheeled", "clock": "lockstep",
                                 "node_params": {"autostart": True}})
    robot = RobotNode(cfg, zenoh_settings=zenoh_client)
    robot.adapter = RecordingAdapter("twin", profile("wheeled"), clock=robot.now)
    stop = threading.Event()
    with robot, Node("sim", keys=keys, zenoh_settings=zenoh_client) as sim, \
            Node("mallory", keys=keys, zenoh_settings=zenoh_client) as mallory:
        thread = _spin_in_thread(robot, stop)
        try:
            master = ClockMaster(sim, ClockParams(ack_timeout=5.0), expected={"twin"})
            vision = sim.publisher(keys.detections("main"), DetectionFrame)
            assert master.wait_for({"twin"}, timeout=10) == set() and routed(vision)
            forged = mallory.session.declare_publisher(keys.clock())
            for _ in range(30):
                vision.put(detections((master.tick + 1) * DT))
                _tick(master, sim)
            before = robot.adapter.sends
            assert before > 0
            forged.put(Clock(10 ** 12, 10 ** 12 * DT, DT, True, master.run).encode())
            key = f"rejected/{keys.clock()}/jump"
            assert wait_until(lambda: robot.counters.get(key) == 1, 5)
            for _ in range(30):
                vision.put(detections((master.tick + 1) * DT))
                _tick(master, sim)
            assert robot.participant.clock.tick == master.tick == 59
            assert robot.adapter.sends > before  # it went on deciding
            forged.undeclare()
        finally:
            stop.set()
            thread.join(5)



@pytest.mark.integration
def test_forged_acks_and_tokens_neither_switch_lockstep_off_nor_stall_it(zenoh_client):
    keys = Keys("fault-acks")
    stop = threading.Event()
    with Node("member", keys=keys, zenoh_settings=zenoh_client) as member, \
            Node("sim", keys=keys, zenoh_settings=zenoh_client) as sim, \
            Node("mallory", keys=keys, zenoh_settings=zenoh_client) as mallory:
        p = LockstepParticipant(member)
        holding = threading.Event()
        p.on_tick(lambda tick, t: p.hold(tick) if holding.is_set() else None)
        thread = _spin_in_thread(member, stop)
        try:
            master = ClockMaster(sim, ClockParams(ack_timeout=30.0), expected={"member"})
            assert master.wait_for({"member"}, timeout=10) == set()
            ghost = mallory.session.liveliness().declare_token(keys.lockstep("ghost"))
            token_key = f"rejected/{keys.lockstep('ghost')}/unexpected"
            assert wait_until(lambda: sim.spin_once(0.01) >= 0 and sim.counters.get(token_key) == 1, 5)
            for _ in range(5):
                _tick(master, sim, timeout=1.5)  # no stall on the ghost: it is not waited for
            assert master.members() == {"member"}
            holding.set()
            master.publish_tick()
            own = mallory.session.declare_publisher(keys.ack("member"))
            other = mallory.session.declare_publisher(keys.ack("mallory"))
            for _ in range(6):
                own.put(Ack("member", 2 ** 62, master.run).encode())  # ahead of the tick
            own.put(Ack("member", master.tick, "another-run").encode())
            other.put(Ack("member", master.tick, master.run).encode())  # the payload's node is not the sender
            counts = {reason: f"rejected/{keys.ack('member')}/{reason}" for reason in ("ahead", "run")}
            assert wait_until(lambda: sim.spin_once(0.01) >= 0 and sim.counters.get(counts["ahead"]) == 6
                              and sim.counters.get(counts["run"]) == 1
                              and sim.counters.get(f"rejected/{keys.ack('mallory')}/sender") == 1, 5)
            assert not master.ready()  # still waiting for the member's own ack
            holding.clear()
            p.release(master.tick)
            assert wait_until(lambda: sim.spin_once(0.005) >= 0 and master.ready(), 5)
            ghost.undeclare()
            own.undeclare()
            other.undeclare()
        finally:
            stop.set()
            thread.join(5)


@pytest.mark.integration
def test_a_router_outage_pauses_the_clock_and_the_gap_is_reported():
    router, endpoint = start_router()
    port = int(endpoint.rsplit(":", 1)[1])
    keys = Keys("fault-outage")
    settings = client_settings(endpoint)
    stop = threading.Event()
    try:
        with Node("member", keys=keys, zenoh_settings=settings) as member, \
                Node("sim", keys=keys, zenoh_settings=settings) as sim:
            LockstepParticipant(member, params=ClockParams(gap_report=1.0))
            thread = _spin_in_thread(member, stop)
            master = ClockMaster(sim, ClockParams(ack_timeout=1.0, wait_report=1.0), expected={"member"})
            assert master.wait_for({"member"}, timeout=10) == set()
            for _ in range(10):
                _tick(master, sim)
            router.send_signal(signal.SIGKILL)
            router.wait(5)
            ticks_at_outage = master.tick
            # the member is gone (token lost, or silent past ack_timeout): the clock waits, and says why
            deadline = time.monotonic() + 15
            while not master.waiting and time.monotonic() < deadline:
                if master.ready():
                    master.publish_tick()
                sim.spin_once(0.01)
            assert master.waiting, "the clock never started waiting"
            assert master.tick <= ticks_at_outage + 1  # no free-running through ticks nobody sees
            router, _ = start_router(port)  # the router is back on the same port
            deadline = time.monotonic() + 30
            while master.tick < ticks_at_outage + 10 and time.monotonic() < deadline:
                if master.ready():
                    master.publish_tick()
                sim.spin_once(0.01)
            assert master.tick >= ticks_at_outage + 10, f"the clock did not resume ({master.waiting})"
            assert sim.counters.get("clock/waits") >= 1
            assert wait_until(lambda: member.counters.get("clock/gaps") >= 1, 5)
            stop.set()
            thread.join(5)
    finally:
        stop.set()
        router.kill()
        router.wait(5)

import threading
import time

import pytest
import zenoh

from protege.runtime.clock import ClockMaster, ClockParams, LockstepBarrier, LockstepParticipant
from protege.runtime.keys import Keys
from protege.runtime.node import Node


def test_barrier_waits_for_every_member():
    b = LockstepBarrier(ack_timeout=1.0)
    b.join("a")
    b.join("b")
    b.begin(0, now_wall=0.0)
    assert not b.ready(0.1)
    b.ack("a", 0)
    assert b.pending() == {"b"} and not b.ready(0.2)
    b.ack("b", 0)
    assert b.ready(0.3)


def test_barrier_drops_a_silent_member_and_takes_it_back():
    b = LockstepBarrier(ack_timeout=1.0)
    b.join("a")
    b.join("slow")
    b.begin(0, 0.0)
    b.ack("a", 0)
    assert not b.ready(0.5)
    assert b.ready(1.1)  # timed out: dropped, not waited on forever
    assert b.dropped == {"slow"} and b.members == {"a"}
    b.begin(1, 2.0)
    b.ack("a", 1)
    assert b.ready(2.0)
    b.ack("slow", 0)  # a late ack for an old tick: still behind, still not waited for
    assert b.dropped == {"slow"} and b.ready(2.0)
    b.ack("slow", 1)  # caught up: it rejoins
    assert "slow" in b.members and not b.dropped


def test_leaving_member_is_not_waited_for():
    b = LockstepBarrier()
    b.join("a")
    b.begin(0, 0.0)
    b.leave("a")
    assert b.ready(0.0)


@pytest.mark.integration
def test_lockstep_over_zenoh(zenoh_client):
    keys = Keys("clocktest")
    seen: list[int] = []
    ready = threading.Event()
    done = threading.Event()

    def member():
        with Node("slowpoke", keys=keys, zenoh_settings=zenoh_client) as node:
            p = LockstepParticipant(node)

            def work(tick, t):
                time.sleep(0.01)  # slower than the master: the master must wait
                seen.append(tick)

            p.on_tick(work)
            ready.set()
            while not done.is_set():
                node.spin_once(0.01)

    thread = threading.Thread(target=member)
    thread.start()
    ready.wait(5)
    with Node("sim", keys=keys, zenoh_settings=zenoh_client) as sim:
        master = ClockMaster(sim, ClockParams(ack_timeout=5.0))
        qos: list[object] = []  # how each ack was sent: never dropped (a lost ack stalls the team a re-send long)
        raw = sim.session.declare_subscriber(keys.acks(), lambda smp: qos.append(smp.congestion_control))
        assert master.wait_for({"slowpoke"}, timeout=5) == set()
        published = 0
        while published < 30:
            if master.ready():
                master.publish_tick()
                published += 1
            else:
                sim.spin_once(0.002)
        while not master.ready():
            sim.spin_once(0.002)
        assert not master.dropped()
        raw.undeclare()
    done.set()
    thread.join(5)
    assert seen == list(range(30))
    assert qos and all(c == zenoh.CongestionControl.BLOCK for c in qos)  # every tick, in order, none skipped while the master waited


@pytest.mark.integration
def test_a_member_that_stops_acking_is_dropped_and_the_team_goes_on(zenoh_client):
    keys = Keys("clocktest2")
    mute = threading.Event()
    done = threading.Event()
    ready = threading.Event()

    def member():
        with Node("stuck", keys=keys, zenoh_settings=zenoh_client) as node:
            p = LockstepParticipant(node)
            p.on_tick(lambda tick, t: p.hold(tick) if mute.is_set() else None)  # alive, but never acks
            ready.set()
            while not done.is_set():
                node.spin_once(0.01)

    thread = threading.Thread(target=member)
    thread.start()
    ready.wait(5)
    try:
        with Node("sim", keys=keys, zenoh_settings=zenoh_client) as sim:
            master = ClockMaster(sim, ClockParams(ack_timeout=0.3))
            assert master.wait_for({"stuck"}, timeout=5) == set()

            def run(ticks):
                n, t0 = 0, time.monotonic()
                while n < ticks:
                    if master.ready():
                        master.publish_tick()
                        n += 1
                    else:
                        sim.spin_once(0.002)
                return time.monotonic() - t0

            run(5)
            mute.set()
            elapsed = run(40)
            assert master.dropped() == {"stuck"}
            assert elapsed < 0.3 + 2.0, "the team stalled on a member that stopped acking"
    finally:
        done.set()
        thread.join(5)

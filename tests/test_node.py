import signal
import subprocess
import sys
import time

import msgpack
import pytest
import zenoh

from protege.runtime.keys import Keys
from protege.runtime.messages import Clock, NodeStatus
from protege.runtime.node import Node
from protege.runtime.zconfig import open_session

from conftest import node_env, wait_until

pytestmark = pytest.mark.integration


def test_malformed_samples_are_dropped_and_counted(zenoh_client):
    keys = Keys("nodetest")
    got = []
    with Node("reader", keys=keys, zenoh_settings=zenoh_client) as reader, \
            Node("writer", keys=keys, zenoh_settings=zenoh_client) as writer:
        reader.subscribe(keys.clock(), Clock, lambda msg, key: got.append(msg))
        pub = writer.publisher(keys.clock(), Clock)
        assert wait_until(pub.matched, 20)
        pub.put(Clock(1, 0.1, 0.1))
        for junk in (b"", b"\xc1", msgpack.packb({"v": 9, "kind": "clock"}), msgpack.packb([1])):
            writer.session.put(keys.clock(), junk)
        pub.put(Clock(2, 0.2, 0.1))
        deadline = time.monotonic() + 20
        while len(got) < 2 and time.monotonic() < deadline:
            reader.spin_once(0.05)
        assert [m.tick for m in got] == [1, 2]  # the good ones around the junk all arrived
        assert reader.counters.get(f"dropped/{keys.clock()}") == 4
        assert reader.state == "running"


def test_handler_errors_do_not_stop_the_node(zenoh_client):
    keys = Keys("nodetest2")
    calls = []

    def flaky(msg, key):
        calls.append(msg.tick)
        if msg.tick == 1:
            raise RuntimeError("boom")

    with Node("reader", keys=keys, zenoh_settings=zenoh_client) as reader:
        reader.subscribe(keys.clock(), Clock, flaky)
        pub = reader.publisher(keys.clock(), Clock)
        assert wait_until(pub.matched, 20)
        for tick in (1, 2):
            pub.put(Clock(tick, 0.0, 0.1))
        deadline = time.monotonic() + 20
        while len(calls) < 2 and time.monotonic() < deadline:
            reader.spin_once(0.05)
    assert calls == [1, 2]
    assert any(k.startswith("handler_errors/") for k in reader.counters.snapshot())


def test_publisher_checks_type_and_sets_encoding(zenoh_client):
    keys = Keys("nodetest3")
    encodings = []
    with open_session(zenoh_client) as s:
        s.declare_subscriber(keys.clock(), lambda sample: encodings.append(str(sample.encoding)))
        with Node("w", keys=keys, zenoh_settings=zenoh_client) as w:
            pub = w.publisher(keys.clock(), Clock)
            with pytest.raises(TypeError):
                pub.put(NodeStatus("w", "x", "running", 1, 0.0, 0.0))
            assert wait_until(pub.matched, 20)  # the raw subscriber is known to the publisher
            pub.put(Clock(1, 0.0, 0.1))
            assert wait_until(lambda: encodings, 20)
    assert encodings[0] == "application/msgpack;protege.clock/1"


def test_node_process_shows_liveliness_and_stops_on_sigterm(router_endpoint, tmp_path, zenoh_client):
    config = tmp_path / "ticker.json"
    config.write_text('{"node": "ticker", "team": "nodetest4"}')
    proc = subprocess.Popen([sys.executable, "-m", "support.ticker_node", "--config", str(config)],
                            env=node_env(router_endpoint), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    events = []
    with open_session(zenoh_client) as s:
        s.liveliness().declare_subscriber("protege/nodetest4/alive/*",
                                          lambda sample: events.append(sample.kind), history=True)
        assert wait_until(lambda: zenoh.SampleKind.PUT in events, 30)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        assert wait_until(lambda: zenoh.SampleKind.DELETE in events, 20)  # token undeclared on the way out


def test_malformed_samples_are_logged_once_per_key(zenoh_client, caplog):
    keys = Keys("nodetest5")
    with Node("reader", keys=keys, zenoh_settings=zenoh_client) as reader, \
            Node("writer", keys=keys, zenoh_settings=zenoh_client) as writer:
        reader.subscribe(f"{keys.prefix}/junk/*", Clock, lambda msg, key: None)
        probe = writer.publisher(f"{keys.prefix}/junk/a", Clock)
        assert wait_until(probe.matched, 20)
        with caplog.at_level("WARNING"):
            for key in ("a", "b", "a", "b", "a"):
                writer.session.put(f"{keys.prefix}/junk/{key}", b"\xc1")
            # samples are decoded (and counted) on the node's thread, as it spins
            assert wait_until(lambda: reader.spin_once(0.01) >= 0
                              and reader.counters.get(f"dropped/{keys.prefix}/junk/a") == 3, 20)
            assert wait_until(lambda: reader.spin_once(0.01) >= 0
                              and reader.counters.get(f"dropped/{keys.prefix}/junk/b") == 2, 20)
    warnings = [r.getMessage() for r in caplog.records if "dropping malformed sample" in r.getMessage()]
    assert len(warnings) == 2 and any("/junk/a" in w for w in warnings) and any("/junk/b" in w for w in warnings)


class _FakeSession:
    """Just enough of a zenoh session for a node's subscriptions: the test calls the callback itself."""

    def declare_subscriber(self, key, callback):
        self.callback = callback
        return self

    def undeclare(self):
        pass


class _FakeSample:
    def __init__(self, key, payload):
        self.key_expr = key
        self.payload = type("Payload", (), {"__len__": lambda s: len(payload), "to_bytes": lambda s: payload})()


@pytest.mark.parametrize("payload", [Clock(1, 0.1, 0.1).encode(), b"\xc1 junk"], ids=["valid", "malformed"])
def test_a_flood_faster_than_its_handler_starves_neither_the_timers_nor_other_keys(payload):
    keys = Keys("nodeflood")
    session = _FakeSession()
    node = Node("flooded", keys=keys, session=session)
    flood_key, other_key = f"{keys.prefix}/flood", f"{keys.prefix}/other"
    handled = {"flood": 0, "other": 0}

    def on_flood(msg, key):  # every sample handled brings the next: a flood far longer than a round
        handled["flood"] += 1
        if handled["flood"] < 10_000:
            flood(_FakeSample(flood_key, payload))

    node.subscribe(flood_key, Clock, on_flood, depth=50)
    flood = session.callback
    node.subscribe(other_key, Clock, lambda msg, key: handled.__setitem__("other", handled["other"] + 1))
    other = session.callback
    beats = []
    node.every(0.0, lambda: beats.append(1))  # due at every round, as a heartbeat is once a second
    for _ in range(60):
        flood(_FakeSample(flood_key, payload))
    other(_FakeSample(other_key, Clock(2, 0.2, 0.1).encode()))
    for _ in range(3):
        node.spin_once(0.0)  # returns: each round is bounded
    assert beats == [1, 1, 1] and handled["other"] == 1
    if payload.startswith(b"\xc1"):
        assert handled["flood"] == 0 and node.counters.get(f"dropped/{flood_key}") >= 50
    else:
        assert 0 < handled["flood"] <= 3 * 50
    assert node.counters.get(f"overflow/{flood_key}") >= 10  # the oldest of the 60 went at once, counted


def test_handlers_run_in_arrival_order_and_a_capture_waits_for_its_tick():
    """A lockstep member acts on tick k knowing exactly what was captured before t_k, however the samples raced:
    handlers run in arrival order across keys, and detections captured at t_k, even when they came first, wait
    until the node has handled tick k (so a busy machine cannot make a robot see a frame a tick early)."""
    from types import SimpleNamespace

    from protege.runtime.clock import ClockParams, SimClock
    from protege.runtime.messages import DetectionFrame

    keys = Keys("nodeorder")
    session = _FakeSession()
    node = Node("robot", keys=keys, session=session)
    node.participant = SimpleNamespace(clock=SimClock(), params=ClockParams(dt=0.1))  # what a follower has
    seen: list[tuple] = []
    node.subscribe(keys.detections("main"), DetectionFrame,
                   lambda m, k: seen.append(("frame", round(m.t_capture, 3))))
    frames = session.callback

    def on_clock(m, k):
        node.participant.clock.update(m)
        seen.append(("tick", m.tick))

    node.subscribe(keys.clock(), Clock, on_clock)
    clocks = session.callback

    def frame(t):
        return _FakeSample(keys.detections("main"), DetectionFrame(0, t, t, "main", [], []).encode())

    def tick(k):
        return _FakeSample(keys.clock(), Clock(k, 0.1 * k, 0.1).encode())

    frames(frame(-0.05))  # before the first tick: seen before it
    frames(frame(0.0))  # the frame of tick 0, in before tick 0: waits for it
    clocks(tick(0))
    frames(frame(0.1))  # of tick 1 ...
    clocks(tick(1))  # ... arriving before tick 1
    frames(frame(0.15))  # captured between ticks 1 and 2: seen at tick 2
    clocks(tick(2))
    while node.spin_once(0.0):
        pass
    assert seen == [("frame", -0.05), ("tick", 0), ("frame", 0.0), ("tick", 1), ("frame", 0.1), ("frame", 0.15),
                    ("tick", 2)]
    # far ahead of the tick (another run's time): not held, its handler judges it (the input bounds refuse what
    # is more than 1 s ahead of the newest tick received)
    assert node._due(DetectionFrame(0, 50.0, 50.0, "main", [], [])) and not node._due(
        DetectionFrame(0, 0.35, 0.35, "main", [], []))

"""The imitator node's learning side: predictions and LPs published, the repertoire served and printed by
`protege model`, the learned state saved and resumed, and (integration) a launched team in which the
imitator learns from its demonstrators, then plays its own episode through its own adapter only."""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
import textwrap
import threading
import time
from io import StringIO

import numpy as np
import pytest
import zenoh

from protege.agents.imitator.node import ImitatorConfig, ImitatorNode
from protege.console.model import format_model
from protege.agents.imitator.store import FORMAT, VERSION
from protege.agents.recognition import synthetic as syn
from protege.agents.recognition.recognizer import PrimitiveRecognizer
from protege.hardware.profiles import profile
from protege.console import cli
from protege.runtime.keys import Keys
from protege.runtime.messages import (BallDetection, DetectionFrame, EpisodeEvent, ImitatorModel, LearningPreference,
                                      Prediction, RobotDetection)
from protege.runtime.modelfile import load as load_modelfile
from protege.console.team import parse_team
from protege.runtime.zconfig import client_settings, open_session
from support.spy_session import SpySession

from conftest import run_to_end, start_router, stop_process, wait_until

WHEELED = profile("wheeled")
#: What a demonstrator's process publishes (robot/<id>/<what>, and its presence and lockstep keys).
DEMO_ROBOT_KEYS = ("ir", "can", "status")
DEMO_NODE_KEYS = ("status", "alive", "ack", "lockstep")
SET_INPUT_VEL = 0x0D  # CAN command id of a velocity set-point (host -> controller), docs/protocol.md


def forbidden_keys(team: str, demonstrators) -> list[str]:
    """Every key the imitator must never subscribe to: ground truth and whatever a demonstrator publishes."""
    k = Keys(team)
    out = [k.all_truth()]
    for d in demonstrators:
        out += [f"{k.prefix}/robot/{d}/{what}" for what in DEMO_ROBOT_KEYS]
        out += [f"{k.prefix}/{what}/{d}" for what in DEMO_NODE_KEYS]
    return out


@pytest.fixture(scope="module")
def synthetic_recognizer() -> PrimitiveRecognizer:
    return PrimitiveRecognizer.fit_poses(syn.self_observation(WHEELED, 30, np.random.default_rng(4)))


def _config(tmp_path, recognizer, team="nodelearn", **imitator) -> ImitatorConfig:
    model = tmp_path / "self-model.npz"
    recognizer.save(model)
    return ImitatorConfig.from_dict({
        "team": team, "robot": "imitator", "body": "wheeled", "adapter": "sim-can", "clock": {"mode": "real"},
        "robots": {"imitator": {"hat": 0}, "ace": {"hat": 1}},
        "imitator": {"model_path": str(model), "state_path": str(tmp_path / "state.npz"), **imitator}})


class Feeder:
    """Publishes what a camera would: the demonstrator `ace` doing a repeated pattern, then the imitator alone."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.det = session.declare_publisher(keys.detections("main"))
        self.ep = session.declare_publisher(keys.episode())
        self.seq = 0

    def frame(self, t: float, robots, ball=(0.3, 0.1)) -> None:
        dets = [RobotDetection(rid, k, x, y, th, 1.0, 0.0, 0.0) for k, (rid, x, y, th) in enumerate(robots)]
        self.det.put(DetectionFrame(self.seq, t, t, "main", dets, [BallDetection(ball[0], ball[1], 0.9)]).encode())
        self.seq += 1


def _spin_until(node: ImitatorNode, predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        node.spin_once(0.02)
    return predicate()


def test_a_node_that_learns_and_plays_publishes_serves_and_never_subscribes_to_truth_or_a_demonstrator(
        router_endpoint, synthetic_recognizer, tmp_path):
    cfg = _config(tmp_path, synthetic_recognizer)
    keys = Keys(cfg.team)
    settings = client_settings(router_endpoint)
    inner = open_session(settings)
    spy = SpySession(inner)
    got: dict[str, list] = {"prediction": [], "lp": []}
    test = open_session(settings)
    try:
        subs = [test.declare_subscriber(keys.prediction("imitator"),
                                        lambda s: got["prediction"].append(Prediction.decode(s.payload.to_bytes()))),
                test.declare_subscriber(keys.lp("imitator"),
                                        lambda s: got["lp"].append(LearningPreference.decode(s.payload.to_bytes())))]
        with ImitatorNode(cfg, session=spy, recognizer=synthetic_recognizer) as node:
            feed = Feeder(test, keys)
            assert _spin_until(node, lambda: feed.det.matching_status.matching and feed.ep.matching_status.matching
                               and node._publishers[Prediction].matched(), 10), "subscriptions never propagated"
            # 1. watching: ace drives forward, forward, turn_left, twelve times. Real clock: camera stamps are wall
            # time, so the recorded stream is stamped as if it had just been seen
            stream = syn.demo_stream(WHEELED, ["forward", "forward", "turn_left"] * 12, np.random.default_rng(3),
                                     start=(-0.8, 0.0, 0.0), t0=0.0)
            stream.poses[:, 0] += time.time() - stream.poses[-1, 0] - 0.5
            feed.ep.put(EpisodeEvent(0, "start", float(stream.poses[0, 0]) - 0.1, robot="ace").encode())
            for t, x, y, th in stream.poses:
                feed.frame(float(t), [("ace", x, y, th), ("imitator", 1.0, 0.5, 0.0)])
                node.spin_once(0.0)
            assert _spin_until(node, lambda: node.counters.get("frames/ace") == len(stream.poses), 10)
            feed.ep.put(EpisodeEvent(0, "timeout", float(stream.poses[-1, 0]) + 0.05, robot="ace").encode())
            assert _spin_until(node, lambda: node.counters.get("state/saves") >= 1 and got["prediction"], 10)
            learned = node.model()
            # 2. playing: an episode about the imitator, seen live (real clock: stamps are wall time)
            feed.ep.put(EpisodeEvent(1, "start", time.time(), robot="imitator").encode())

            def played() -> bool:
                feed.frame(time.time(), [("imitator", 0.0, 0.0, 0.0)], ball=(0.4, 0.0))
                return node.counters.get("adapter/executed") >= 3

            assert _spin_until(node, played, 15), node.counters.snapshot()
            counters = node.counters.snapshot()
        for s in subs:
            s.undeclare()
    finally:
        test.close()
        inner.close()
    # published: a prediction of ace and LPs, at least one LP per parsed item
    assert {p.demonstrator for p in got["prediction"]} == {"ace"} and got["lp"]
    assert len(got["lp"]) >= counters["learning/items/ace"] // 2 > 0
    # served: the repertoire, the learning counts, the state file
    assert learned.learning and [m.name for m in learned.models] == ["main", "ace"]
    assert learned.counts["created"] >= 1 and any(m.items for m in learned.models)
    assert learned.state_path == cfg.imitator.state_path and learned.saves >= 1 and learned.experiences > 0
    # played through the adapter, every primitive
    assert counters["episodes_played"] == 1
    assert sum(v for k, v in counters.items() if k.startswith("played/")) == counters["adapter/executed"] >= 3
    # what it declared, from start-up through playing
    assert any(k.endswith("/episode") for k in spy.subscribed) and any("/vision/" in k for k in spy.subscribed)
    assert spy.queryables == [keys.model("imitator")]
    for key in spy.subscribed:
        for bad in forbidden_keys(cfg.team, ["ace"]):
            assert not zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(bad)), f"subscribes {key}, which reaches {bad}"
    assert keys.can("imitator") in spy.subscribed  # its own adapter's feedback: the only robot key it hears


def test_the_forbidden_keys_check_can_fail():
    bad = forbidden_keys("t", ["ace"])
    assert zenoh.KeyExpr("protege/t/truth/world").intersects(zenoh.KeyExpr(bad[0]))
    assert any(zenoh.KeyExpr("protege/t/robot/*/status").intersects(zenoh.KeyExpr(b)) for b in bad)
    assert any(zenoh.KeyExpr("protege/t/status/*").intersects(zenoh.KeyExpr(b)) for b in bad)
    assert not any(zenoh.KeyExpr("protege/t/robot/*/pose").intersects(zenoh.KeyExpr(b)) for b in bad)


def test_protege_model_prints_the_repertoire_and_says_so_when_nobody_answers(router_endpoint, synthetic_recognizer,
                                                                             tmp_path, capsys):
    cfg = _config(tmp_path, synthetic_recognizer, team="modelcli")
    keys = Keys(cfg.team)
    settings = client_settings(router_endpoint)
    with ImitatorNode(cfg, recognizer=synthetic_recognizer, zenoh_settings=settings) as node:
        test = open_session(settings)
        try:
            feed = Feeder(test, keys)
            assert _spin_until(node, lambda: feed.det.matching_status.matching, 10)
            stream = syn.demo_stream(WHEELED, ["forward", "forward", "turn_left"] * 12, np.random.default_rng(5),
                                     start=(-0.8, 0.0, 0.0), t0=0.0)
            stream.poses[:, 0] += time.time() - stream.poses[-1, 0] - 0.5  # real clock: stamps are wall time
            for t, x, y, th in stream.poses:
                feed.frame(float(t), [("ace", x, y, th)])
            assert _spin_until(node, lambda: node.counters.get("frames/ace") == len(stream.poses), 10)
            feed.ep.put(EpisodeEvent(0, "timeout", float(stream.poses[-1, 0]) + 0.05, robot="ace").encode())
            assert _spin_until(node, lambda: node.counters.get("state/saves") >= 1, 10)
        finally:
            test.close()
        stop = threading.Event()

        def serve() -> None:
            while not stop.is_set():
                node.spin_once(0.02)

        server = threading.Thread(target=serve)
        server.start()
        try:
            assert cli.main(["model", "--router", router_endpoint, "--team", "modelcli"]) == 0
            table = capsys.readouterr().out
            assert cli.main(["model", "--router", router_endpoint, "--team", "modelcli", "--imitator", "imitator",
                             "--json"]) == 0
            lines = capsys.readouterr().out.splitlines()
        finally:
            stop.set()
            server.join()
        queries = node.counters.get("model/queries")
    assert queries == 2
    assert "protege/modelcli/imitator/imitator/model:" in table and "model main:" in table and "lp: ace" in table
    assert "model ace:" in table and "accuracy" in table
    (line,) = lines
    reply = json.loads(line)
    assert reply["key"] == keys.model("imitator") and reply["kind"] == "imitator_model"
    assert [m["name"] for m in reply["models"]] == ["main", "ace"] and reply["experiences"] > 0
    behaviours = [i["name"] for m in reply["models"] for i in m["items"]]
    assert behaviours and all(f"    {name} " in table for name in behaviours)  # one row each
    printed = format_model(ImitatorModel.from_dict({k: v for k, v in reply.items() if k != "key"}), reply["key"])
    timeless = [line for line in printed.splitlines() if not line.startswith("  mode ")]  # t moves on between asks
    assert timeless == [line for line in table.splitlines() if not line.startswith("  mode ")]  # --json = the table
    # nobody there: one clear line, exit 1, no traceback
    assert cli.main(["model", "--router", router_endpoint, "--team", "nobody", "--timeout", "0.5"]) == 1
    err = capsys.readouterr().err
    assert "no imitator answered on protege/nobody/imitator/*/model" in err and "Traceback" not in err


def test_protege_model_without_a_router_is_one_line(unreachable_router, capsys):
    assert cli.main(["model", "--timeout", "0.5"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert "Traceback" not in "\n".join(err) and err[-1].startswith("protege model: ")


# ------------------------------------------------------------------ a launched team

WATCHER = textwrap.dedent("""
    # plain zenoh-python + msgpack: no protege import. One JSON line per sample, to a file; at every episode
    # start about the imitator it also asks the imitator's model queryable once and writes the reply.
    import json, sys, threading, time
    import msgpack, zenoh
    endpoint, out_path, seconds, episode_key, model_key, keys = (sys.argv[1], sys.argv[2], float(sys.argv[3]),
                                                                  sys.argv[4], sys.argv[5], sys.argv[6:])
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    lock = threading.Lock()
    plain = lambda o: o.hex() if isinstance(o, (bytes, bytearray)) else str(o)
    with open(out_path, "w") as out, zenoh.open(conf) as session:
        def write(record):
            with lock:
                print(json.dumps(record, default=plain), file=out, flush=True)
        def ask():
            for reply in session.get(model_key, timeout=10.0):
                if reply.ok is not None:
                    write({"key": "query:" + str(reply.ok.key_expr),
                           "msg": msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)})
        def on_sample(sample):
            msg = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            write({"key": str(sample.key_expr), "msg": msg})
            if str(sample.key_expr) == episode_key and msg.get("event") == "start" and msg.get("robot") == "imitator":
                threading.Thread(target=ask, daemon=True).start()
        subs = [session.declare_subscriber(key, on_sample) for key in [episode_key, *keys]]
        time.sleep(seconds)
""")


def read_samples(path) -> list[dict]:
    """The complete lines the watcher wrote so far (the last one may still be half written)."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return []
    return [json.loads(line) for line in text.split("\n")[:-1] if line.startswith("{")]


def _team(endpoint: str, model, state, rotation: list[str], time_limit: float):
    return parse_team({
        "team": "imilearn", "zenoh": {"router": endpoint},
        "clock": {"mode": "lockstep"},
        "episodes": {"count": len(rotation), "time_limit": time_limit, "seed": 4},
        "robots": {"imitator": {"role": "imitator", "body": "wheeled", "hat": 0, "adapter": "sim-can"},
                   "ace": {"body": "wheeled", "hat": 1, "adapter": "sim-ir", "skill": "expert"},
                   "rover": {"body": "wheeled", "hat": 2, "adapter": "sim-ir", "skill": "random"}},
        "sim": {"episode_robots": rotation},
        "imitator": {"model_path": str(model), "state_path": str(state)},
    })


def _launch(team, run_dir, timeout: float):
    from protege.console.launcher import Launcher

    out = StringIO()
    launcher = Launcher(team, run_dir, echo=out, specs=team.node_specs())
    try:
        launcher.start()
        result = run_to_end(launcher, timeout)
    finally:
        if launcher.children:
            launcher.stop()
    assert result is not None and result.exit_code == 0, out.getvalue()[-4000:]
    assert "Traceback" not in out.getvalue(), out.getvalue()[-4000:]
    return out.getvalue()


def _episodes(samples, episode_key) -> list[tuple[dict, dict | None]]:
    """(start, end) events of every episode, in order."""
    events = [s["msg"] for s in samples if s["key"] == episode_key]
    out = []
    for start in (e for e in events if e["event"] == "start"):
        end = next((e for e in events if e["episode"] == start["episode"]
                    and e["event"] in ("goal", "own_goal", "timeout")), None)
        out.append((start, end))
    return out


def _imitator_path(samples, truth_key, t0: float, t1: float) -> list[tuple[float, float, float, float]]:
    path = []
    for s in samples:
        if s["key"] == truth_key and t0 < s["msg"]["t"] < t1 - 1e-6:  # at t1 the next placement may be in
            r = next(r for r in s["msg"]["robots"] if r["id"] == "imitator")
            path.append((s["msg"]["t"], r["x"], r["y"], r["theta"]))
    return path


def _stream_steps(state_path) -> dict[str, int]:
    header, _ = load_modelfile(state_path, FORMAT, VERSION)
    return {d: s["step"] for d, s in header["learner"]["streams"].items()}


@pytest.mark.integration
def test_a_launched_imitator_learns_then_plays_through_its_adapter_and_resumes(tmp_path, self_model):
    router, endpoint = start_router()
    keys = Keys("imilearn")
    state = tmp_path / "imitator-state.npz"
    watched = [keys.prediction("imitator"), keys.lp("imitator"), keys.status("imitator"), keys.truth("world"),
               keys.can("imitator")]
    samples_path, watcher_log = tmp_path / "watched.jsonl", tmp_path / "watcher.log"
    with open(watcher_log, "w") as log:
        watcher = subprocess.Popen([sys.executable, "-c", WATCHER, endpoint, str(samples_path), "150",
                                    keys.episode(), keys.model("imitator"), *watched],
                                   stdout=subprocess.DEVNULL, stderr=log)
    try:
        # the watcher's subscriptions are in the router before any node exists (a probe on each key matches)
        probe = open_session(client_settings(endpoint))
        try:
            pubs = [probe.declare_publisher(k) for k in [keys.episode(), *watched]]
            assert wait_until(lambda: all(p.matching_status.matching for p in pubs) or watcher.poll() is not None, 20)
            assert watcher.poll() is None, watcher_log.read_text()[-2000:]
            for p in pubs:
                p.undeclare()
        finally:
            probe.close()

        # ---- run 1: it watches ace and rover, then plays the last episode itself
        _launch(_team(endpoint, self_model, state, ["ace", "rover", "imitator"], 4.0), tmp_path / "run1", 90)

        def stopping(n: int):
            finals = [s["msg"] for s in read_samples(samples_path)
                      if s["key"] == keys.status("imitator") and s["msg"]["state"] == "stopping"]
            return finals[n] if len(finals) > n else None

        assert wait_until(lambda: stopping(0) is not None, 10), watcher_log.read_text()[-2000:]
        run1 = read_samples(samples_path)
        counters1 = stopping(0)["counters"]
        assert state.is_file(), "no state file after the run"
        steps1 = _stream_steps(state)

        # ---- run 2: a second launch resumes from the state file and plays again
        log2 = _launch(_team(endpoint, self_model, state, ["imitator"], 3.0), tmp_path / "run2", 60)
        assert wait_until(lambda: stopping(1) is not None, 10)
        counters2 = stopping(1)["counters"]
        everything = read_samples(samples_path)
    finally:
        watcher.terminate()
        watcher.wait(timeout=10)
        stop_process(router)

    # it learned from its demonstrators: predictions of both and LPs, published while they played
    predictions = [s["msg"] for s in run1 if s["key"] == keys.prediction("imitator")]
    lps = [s["msg"] for s in run1 if s["key"] == keys.lp("imitator")]
    assert {p["demonstrator"] for p in predictions} == {"ace", "rover"}, counters1
    assert lps and set(lps[-1]["lp"]) == {"ace", "rover"}
    assert all(0.0 <= v <= 1.0 for m in lps for v in m["lp"].values())
    items1 = {d: counters1.get(f"learning/items/{d}", 0) for d in ("ace", "rover")}
    assert all(n > 0 for n in items1.values()) and len(lps) >= max(items1.values())

    # the model queryable answered during its episode, with what it had learned
    (reply1,) = [s["msg"] for s in run1 if s["key"] == "query:" + keys.model("imitator")]
    assert reply1["kind"] == "imitator_model" and reply1["learning"] and reply1["resumed_from"] == ""
    assert [m["name"] for m in reply1["models"]] == ["main", "ace", "rover"]
    assert {a["demonstrator"] for a in reply1["accuracy"]} == {"ace", "rover"} and reply1["experiences"] > 0

    # it played its episode: its body moved then, and only then (it stood still while watching)
    episodes = _episodes(run1, keys.episode())
    assert [e[0]["robot"] for e in episodes] == ["ace", "rover", "imitator"] and all(e[1] for e in episodes)
    truth = keys.truth("world")
    for start, end in episodes[:2]:
        watching = _imitator_path(run1, truth, start["t"], end["t"])
        assert len(watching) > 10
        assert max(math.dist(p[1:3], watching[0][1:3]) for p in watching) < 1e-3, start
    start, end = episodes[2]
    playing = _imitator_path(run1, truth, start["t"], end["t"])
    moved = max(math.dist(p[1:3], playing[0][1:3]) for p in playing)
    turned = max(abs(math.remainder(p[3] - playing[0][3], math.tau)) for p in playing)
    assert moved > 0.03 or turned > 0.3, (moved, turned)

    # ... and every primitive it played went through its own adapter: counted there, and seen on its CAN wire
    played = sum(v for k, v in counters1.items() if k.startswith("played/"))
    assert counters1["episodes_played"] == 1 and played == counters1.get("adapter/executed", 0) > 0, counters1
    assert counters1.get("adapter_errors", 0) == 0
    setpoints = [s["msg"] for s in run1 if s["key"] == keys.can("imitator")
                 and s["msg"]["arbitration_id"] & 0x1F == SET_INPUT_VEL
                 and struct.unpack("<f", bytes.fromhex(s["msg"]["data"])[:4])[0] != 0.0]
    assert setpoints, "no velocity set-point on the imitator's CAN wire"

    # saved at every episode end and on shutdown; the second launch resumed from that file
    assert counters1["state/saves"] >= len(episodes)
    assert f"resumed the learning from {state}" in log2
    (reply2,) = [s["msg"] for s in everything[len(run1):] if s["key"] == "query:" + keys.model("imitator")]
    assert reply2["resumed_from"] == str(state)
    assert [m["name"] for m in reply2["models"]] == ["main", "ace", "rover"]
    assert reply2["counts"]["created"] >= reply1["counts"]["created"]
    steps2 = _stream_steps(state)
    for d in ("ace", "rover"):  # what run 2 parsed comes on top of what run 1 had: nothing started over
        assert steps1[d] == items1[d] and steps2[d] == steps1[d] + counters2.get(f"learning/items/{d}", 0)
    brief2 = json.dumps({k: v for k, v in counters2.items() if not k.startswith(("sent/", "frames/", "segments/"))})
    assert counters2["episodes_played"] == 1 and counters2.get("adapter/executed", 0) > 0, brief2

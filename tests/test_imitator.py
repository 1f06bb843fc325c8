"""The imitator node: config errors, what it subscribes to (never truth, never a demonstrator's own keys),
online recognition from vision messages, and a launched team watched with plain zenoh tooling."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time
from io import StringIO

import numpy as np
import pytest
import zenoh

from protege.agents.imitator.node import ImitatorConfig, ImitatorNode, load_model
from protege.console.selfmodel import SelfModelError, ensure_self_models
from protege.agents.recognition import synthetic as syn
from protege.agents.recognition.evaluation import matches_command
from protege.hardware.profiles import profile
from protege.runtime.config import ConfigError
from protege.runtime.keys import Keys
from protege.runtime.messages import DetectionFrame, EpisodeEvent, Recognized, RobotDetection
from protege.runtime.modelfile import ModelFileError
from protege.console.team import load_team, parse_team
from protege.runtime.zconfig import client_settings, open_session
from support.spy_session import SpySession

from conftest import TEAMS, run_to_end, start_router, stop_process, wait_until

SOCCER = TEAMS / "soccer.toml"
LEARN_SELF = TEAMS / "learn-self.toml"
DEMO_KEYS = ("ir", "can", "status")


def imitator_config(team_file, overrides=(), **imitator) -> ImitatorConfig:
    team = load_team(team_file, list(overrides))
    spec = next(s for s in team.node_specs() if s.module == "protege.agents.imitator.node")
    data = dict(spec.config)
    data["imitator"] = {**data["imitator"], **imitator}
    return ImitatorConfig.from_dict(data)


# ------------------------------------------------------------------ config


@pytest.mark.parametrize("patch, field", [
    ({"imitator": {"mode": "dance"}}, "imitator.mode"),
    ({"imitator": {"segmenter": {"lookahead": 3}}}, "imitator.segmenter.lookahead"),
    ({"imitator": {"self_observation": {"executions": 1}}}, "imitator"),
    ({"imitator": {"demonstrators": ["nobody"]}}, "imitator.demonstrators"),
    ({"body": "car"}, "body"),
    ({"colour": "red"}, "colour"),
])
def test_config_errors_name_the_field(patch, field):
    team = load_team(SOCCER)
    data = {**next(s for s in team.node_specs() if s.name == "imitator").config, **patch}
    with pytest.raises(ConfigError) as info:
        ImitatorConfig.from_dict(data)
    assert info.value.path.startswith(field), str(info.value)


def test_observe_without_a_model_fails_with_the_command_to_run(tmp_path):
    """The node never learns its self-model: a missing or corrupt file is an error naming the fix."""
    cfg = imitator_config(SOCCER, model_path=str(tmp_path / "none.npz"))
    with pytest.raises(ModelFileError, match="protege learn-self"):
        load_model(cfg)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a model")
    cfg = imitator_config(SOCCER, model_path=str(bad))  # a corrupt file is never replaced
    with pytest.raises(ModelFileError, match="corrupt|not a"):
        load_model(cfg)


def test_a_launch_refuses_to_stand_a_simulated_self_model_in_for_a_real_imitator(tmp_path):
    team = load_team(SOCCER, ["robots.imitator.adapter=socketcan", f"imitator.model_path={tmp_path / 'none.npz'}"])
    said: list[str] = []
    with pytest.raises(SelfModelError, match="protege learn-self --out"):
        ensure_self_models(team, team.node_specs(), said.append)
    assert said == [] and not (tmp_path / "none.npz").exists()
    present = tmp_path / "there.npz"
    present.write_bytes(b"whatever it holds: the node judges it")
    team = load_team(SOCCER, [f"imitator.model_path={present}"])
    assert ensure_self_models(team, team.node_specs(), said.append) == [] and said == []


# ------------------------------------------------------------------ what it subscribes to


def forbidden_keys(team: str, demonstrators) -> list[str]:
    k = Keys(team)
    out = [k.all_truth()]
    for demo in demonstrators:
        out += [f"{k.prefix}/robot/{demo}/{what}" for what in DEMO_KEYS]
    return out


@pytest.mark.parametrize("team_file, overrides, imitator", [
    (SOCCER, (), {}),  # observe, detections, lockstep, sim-can adapter
    (SOCCER, ("clock.mode=real",), {"vision": "poses"}),  # robot/*/pose
    (LEARN_SELF, ("robots.twin.body=wheeled", "robots.twin.hat=1", "robots.twin.skill=expert"), {}),
    (LEARN_SELF, ("robots.imitator.adapter=sim-can",), {"vision": "poses"}),  # its own CAN feedback only
])
def test_the_imitator_never_subscribes_to_truth_or_to_a_demonstrators_keys(router_endpoint, recognizer,
                                                                           team_file, overrides, imitator):
    from protege.runtime.zconfig import client_settings

    cfg = imitator_config(team_file, overrides, **imitator)
    demos = [r for r in cfg.robots if r != cfg.robot] or ["twin", "tank"]
    inner = open_session(client_settings(router_endpoint))
    spy = SpySession(inner)
    try:
        with ImitatorNode(cfg, session=spy, recognizer=recognizer) as node:
            node.spin(0.5)  # whatever it declares while running counts too, not only at start-up
    finally:
        inner.close()
    assert any(k.endswith("/episode") for k in spy.subscribed), spy.subscribed  # the spy sees subscriptions
    assert any("/vision/" in k or k.endswith("/pose") for k in spy.subscribed)
    for key in spy.subscribed:
        for bad in forbidden_keys(cfg.team, demos):
            assert not zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(bad)), f"subscribes {key}, which reaches {bad}"
    if "robots.imitator.adapter=sim-can" in overrides:  # the adapter's own feedback key is the only robot key
        assert f"protege/{cfg.team}/robot/{cfg.robot}/can" in spy.subscribed


# ------------------------------------------------------------------ recognition from vision messages


def test_observe_mode_recognises_a_demonstrator_from_detection_frames(router_endpoint, recognizer):
    from protege.runtime.zconfig import client_settings

    cfg = imitator_config(SOCCER, ["clock.mode=real"])
    rng = np.random.default_rng(8)
    stream = syn.demo_stream(profile("wheeled"), ["forward"] * 4 + ["turn_left"] * 3 + ["backward"] * 3, rng,
                             start=(0.0, 0.0, 0.3), t0=5.0)
    keys = Keys(cfg.team)
    got: list[Recognized] = []
    settings = client_settings(router_endpoint)
    with ImitatorNode(cfg, recognizer=recognizer, zenoh_settings=settings) as node:
        test = open_session(settings)
        try:
            sub = test.declare_subscriber(keys.recognized(cfg.robot),
                                          lambda s: got.append(Recognized.decode(s.payload.to_bytes())))
            det = test.declare_publisher(keys.detections("main"))
            ep = test.declare_publisher(keys.episode())
            # both ways routed: the node hears our frames and episode, we hear what it recognises
            assert wait_until(lambda: det.matching_status.matching and ep.matching_status.matching
                              and node._recognized.matched(), 10), "subscriptions never propagated"
            for i, (t, x, y, th) in enumerate(stream.poses):
                robots = [RobotDetection("twin", 1, x, y, th, 1.0, 0.0, 0.0),
                          RobotDetection("imitator", 0, 0.5, 0.5, 0.0, 1.0, 0.0, 0.0)]  # itself: ignored
                det.put(DetectionFrame(i, t, t, "main", robots).encode())
                node.spin_once(0.0)
            deadline = time.monotonic() + 5  # every frame handled before the episode ends, as lockstep ensures
            while time.monotonic() < deadline and node.counters.get("frames/twin") < len(stream.poses):
                node.spin_once(0.05)
            ep.put(EpisodeEvent(0, "timeout", float(stream.poses[-1, 0]) + 0.01, robot="twin").encode())
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and sum(r.frames for r in got) < len(stream.labels):
                node.spin_once(0.05)
            sub.undeclare()
        finally:
            test.close()
        frames = node.counters.get("frames/twin")
    assert frames == len(stream.poses)
    assert {r.demonstrator for r in got} == {"twin"} and {r.imitator for r in got} == {"imitator"}
    assert sum(r.frames for r in got) == len(stream.labels)  # the flush on the episode end explains the rest
    labels = [r.label for r in got if r.label not in ("idle", "gap")]
    assert labels[:4] == ["forward"] * 4 and labels.count("turn_left") >= 2 and labels.count("backward") >= 2


# ------------------------------------------------------------------ a launched team, watched with plain zenoh

SUBSCRIBER = textwrap.dedent("""
    # plain zenoh-python + msgpack: no protege import. One JSON line per sample, to a file (never a pipe:
    # nobody reads a pipe while the team runs, and a full pipe would stall this process)
    import json, sys, threading, time
    import msgpack, zenoh
    endpoint, out_path, seconds, keys = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4:]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    lock = threading.Lock()
    with open(out_path, "w") as out, zenoh.open(conf) as session:
        def on_sample(sample):
            msg = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            line = json.dumps({"key": str(sample.key_expr), "encoding": str(sample.encoding), "msg": msg})
            with lock:
                print(line, file=out, flush=True)
        subs = [session.declare_subscriber(key, on_sample) for key in keys]
        time.sleep(seconds)
""")


def read_samples(path) -> list[dict]:
    """The complete lines the watcher wrote so far (the last one may still be half written)."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        return []
    return [json.loads(line) for line in text.split("\n")[:-1] if line.startswith("{")]


#: Share of primitive-labelled segments that must agree with the twin's own command log. The seeded
#: lockstep episode below gave 16/16 on every run; relabelling the same segments with any other mapping of
#: the four primitives agrees at most 10/16 (swapped turns: 9/16), and any one constant label at most 6/16.
MIN_RECOGNITION_AGREEMENT = 0.75


@pytest.mark.integration
def test_a_launched_team_publishes_recognized_segments_seen_by_plain_zenoh(tmp_path, self_model):
    from protege.console.launcher import Launcher

    router, endpoint = start_router()
    team = parse_team({
        "team": "imitest", "zenoh": {"router": endpoint},
        "clock": {"mode": "lockstep"}, "episodes": {"count": 1, "time_limit": 5.0, "seed": 3},
        "robots": {"imitator": {"role": "imitator", "body": "wheeled", "hat": 0, "adapter": "sim-can",
                                "start": [-1.0, -0.5, 0.0]},
                   "twin": {"body": "wheeled", "hat": 1, "adapter": "sim-ir", "skill": "random"}},
        "sim": {"episode_robot": "twin"},
        "imitator": {"model_path": str(self_model)},
    })
    keys = Keys("imitest")
    key = keys.recognized("imitator")
    watched = [key, keys.all_commands(), keys.status("imitator")]
    samples_path, watcher_log = tmp_path / "watched.jsonl", tmp_path / "watcher.log"
    with open(watcher_log, "w") as log:
        sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, str(samples_path), "90", *watched],
                               stdout=subprocess.DEVNULL, stderr=log)
    out = StringIO()
    launcher = Launcher(team, tmp_path / "run", echo=out, specs=team.node_specs())
    try:
        # the watcher's subscriptions are in the router before any node exists: a probe publisher on each
        # watched key matches (nobody else subscribes to them yet)
        probe = open_session(client_settings(endpoint))
        try:
            pubs = [probe.declare_publisher(k) for k in watched]
            assert wait_until(lambda: all(p.matching_status.matching for p in pubs) or sub.poll() is not None, 20)
            assert sub.poll() is None, watcher_log.read_text()[-2000:]
            assert all(p.matching_status.matching for p in pubs), "the watcher's subscriptions never reached the router"
            for p in pubs:
                p.undeclare()
        finally:
            probe.close()
        launcher.start()
        result = run_to_end(launcher, 50)
        assert result is not None and result.exit_code == 0, out.getvalue()[-3000:]

        def final_status() -> dict | None:
            return next((s["msg"] for s in read_samples(samples_path)
                         if s["key"] == watched[2] and s["msg"]["state"] == "stopping"), None)

        def all_segments_arrived() -> bool:
            final = final_status()  # published on the node's way out, after its last segment
            if final is None:
                return False
            published = sum(n for name, n in final["counters"].items() if name.startswith("segments/twin/"))
            return sum(s["key"] == key for s in read_samples(samples_path)) >= published

        assert wait_until(all_segments_arrived, 10), (final_status(), watcher_log.read_text()[-2000:])
    finally:
        if launcher.children:
            launcher.stop()
        sub.terminate()
        sub.wait(timeout=10)
        stop_process(router)
    everything = read_samples(samples_path)
    samples = [s for s in everything if s["key"] == key]
    final = final_status()
    assert len(samples) == sum(n for name, n in final["counters"].items() if name.startswith("segments/twin/"))
    assert len(samples) >= 5, out.getvalue()[-3000:]
    prims = set(profile("wheeled").primitives)
    for s in samples:
        m = s["msg"]
        assert s["key"] == key and s["encoding"].startswith("application/msgpack")
        assert m["kind"] == "recognized" and m["v"] == 1
        assert m["demonstrator"] == "twin" and m["imitator"] == "imitator"
        assert m["label"] in prims | {"idle", "gap"} and m["end_t"] >= m["start_t"] and m["frames"] >= 1
    assert "Traceback" not in out.getvalue()

    # recognition, checked against what the twin really did: its own command log (the random skill runs
    # the same four wheeled primitives the imitator knows)
    commands = [s["msg"] for s in everything if s["key"] == keys.commands("twin") and s["msg"]["robot"] == "twin"]
    assert len(commands) >= 5 and {c["primitive"] for c in commands} <= prims, commands
    assert len({c["primitive"] for c in commands}) >= 3  # "random" really varies what it does
    labelled = [s["msg"] for s in samples if s["msg"]["label"] in prims]
    assert len(labelled) >= 5, [s["msg"]["label"] for s in samples]
    frame = team.clock.dt
    log = [(c["primitive"], c["t_start"], c["duration"]) for c in commands]
    agreeing = [m for m in labelled if matches_command(m["label"], m["start_t"], m["end_t"], log, latency=frame)]
    agreement = len(agreeing) / len(labelled)
    print(f"recognition agreement with the twin's command log: {len(agreeing)}/{len(labelled)} = {agreement:.2f}")
    assert agreement >= MIN_RECOGNITION_AGREEMENT, [
        (m["label"], round(m["start_t"], 3), round(m["end_t"], 3)) for m in labelled if m not in agreeing]

"""The sim node over zenoh, in lockstep with a fake lockstep member that drives two robots (sim-ir, sim-can)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from protege.hardware.backends.sim_can import SimCANAdapter, SimCANParams
from protege.hardware.backends.sim_ir import SimIRAdapter, SimIRParams
from protege.hardware.ir_link import IRLinkParams
from protege.hardware.profiles import profile
from protege.runtime.clock import LockstepParticipant
from protege.runtime.keys import Keys
from protege.runtime.messages import CameraFrame, Clock, EpisodeEvent, NodeStatus, Truth
from protege.runtime.node import Node
from protege.runtime.zconfig import ROUTER_ENV, client_settings, open_session, router_settings

from conftest import wait_until

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
TEAM = "simtest"
W, H = 320, 180
CLEAN_IR = {"loss": 0.0, "burst_enter": 0.0, "bit_error": 0.0}


def _sim_config() -> dict:
    return {
        "team": TEAM, "node": "sim",
        "clock": {"mode": "lockstep", "dt": 1.0 / 30.0, "ack_timeout": 5.0, "join_timeout": 20.0},
        "robots": {
            "me": {"body": "wheeled", "hat": 1, "adapter": "sim-ir", "adapter_options": {"channel": 1},
                   "start": [-0.5, 0.0, 0.0]},
            "sapien": {"body": "humanoid", "hat": 2, "adapter": "sim-can", "adapter_options": {"can_node": 0},
                       "start": [0.5, 0.3, 0.0]},
            "twin": {"body": "wheeled", "hat": 3, "adapter": "sim-can", "adapter_options": {"can_node": 1},
                     "start": [0.0, -0.4, 0.0]},
        },
        "cameras": {"main": {"width": W, "height": H}},
        "episodes": {"count": 2, "time_limit": 1.0, "seed": 5},
        "sim": {"ir": CLEAN_IR, "ball_start": [0.9, -0.5]},
        "expect_lockstep": ["fake"],
    }


def _router_routes(router_session, keys: list[str], timeout: float = 10.0) -> bool:
    """The in-process router has a subscriber on every key: a publisher it declares on each one matches.
    (A sim that starts later then gets them with its first declarations: no fixed delay needed.)"""
    probes = [router_session.declare_publisher(key) for key in keys]
    try:
        return wait_until(lambda: all(p.matching_status.matching for p in probes), timeout)
    finally:
        for probe in probes:
            probe.undeclare()


def test_sim_node_runs_episodes_in_lockstep_and_publishes_everything(tmp_path):
    router_conf = router_settings()
    endpoint = router_conf.listen[0]
    config_path = tmp_path / "sim.json"
    config_path.write_text(json.dumps(_sim_config()))
    keys = Keys(TEAM)
    clocks: list[Clock] = []
    frames: list[CameraFrame] = []
    truths: list[Truth] = []
    events: list[EpisodeEvent] = []
    statuses: list[NodeStatus] = []
    held = {"released": False, "max_tick_while_held": -1}
    log_path = tmp_path / "sim.log"  # a file, not a pipe: nobody reads a pipe while the sim runs
    with open_session(router_conf) as router_session:
        env = dict(os.environ, **{ROUTER_ENV: endpoint})
        with Node("fake", keys=keys, zenoh_settings=client_settings(endpoint)) as node:
            node.subscribe(keys.camera_frame("main"), CameraFrame, lambda m, k: frames.append(m))
            node.subscribe(keys.truth("world"), Truth, lambda m, k: truths.append(m))
            node.subscribe(keys.episode(), EpisodeEvent, lambda m, k: events.append(m))
            node.subscribe(keys.clock(), Clock, lambda m, k: clocks.append(m))
            node.subscribe(keys.status("sim"), NodeStatus, lambda m, k: statuses.append(m))
            garbage = node.session.declare_publisher(keys.ir("me"))
            member = LockstepParticipant(node)
            now = member.clock.now
            ir = SimIRAdapter("me", profile("wheeled"), session=node.session, clock=now,
                              params=SimIRParams(team=TEAM, channel=1, link=IRLinkParams(**CLEAN_IR)))
            can = SimCANAdapter("sapien", profile("humanoid"), session=node.session, clock=now,
                                params=SimCANParams(team=TEAM, can_node=0))
            twin = SimCANAdapter("twin", profile("wheeled"), session=node.session, clock=now,
                                 params=SimCANParams(team=TEAM, can_node=1))
            feedback = {}

            def on_tick(tick: int, t: float) -> None:
                if held["released"] is False and tick > 10 and held.get("holding"):
                    held["max_tick_while_held"] = max(held["max_tick_while_held"], tick)
                if tick == 2:
                    garbage.put(b"\x93not an ir packet")  # dropped and counted by the sim, never fatal
                if tick == 3:
                    ir.execute("forward")
                    can.execute("step_forward")
                    twin.execute("forward")
                if tick == 25:
                    feedback.update(twin.status().feedback)
                if tick == 10:  # make the sim wait for us: it must not run ahead
                    member.hold(10)
                    held["holding"] = True

                    def release():
                        time.sleep(0.6)
                        held["released"] = True
                        member.release(10)

                    threading.Thread(target=release, daemon=True).start()
                ir.poll()
                can.poll()
                twin.poll()

            member.on_tick(on_tick)
            assert _router_routes(router_session, [keys.camera_frame("main"), keys.truth("world"), keys.episode(),
                                                   keys.clock(), keys.status("sim")])
            with open(log_path, "wb") as log:
                proc = subprocess.Popen([sys.executable, "-m", "protege.sim.node", "--config", str(config_path)],
                                        cwd=str(ROOT.parent), env=env, stdout=log, stderr=subprocess.STDOUT)
            try:
                deadline = time.monotonic() + 60.0
                while proc.poll() is None and time.monotonic() < deadline:
                    node.spin_once(0.02)
                node.spin(0.3)  # the last samples
            finally:
                if proc.poll() is None:
                    proc.kill()
                proc.wait(timeout=10)
                output = log_path.read_text(errors="replace")
                ir.close()
                can.close()
                twin.close()
    assert proc.returncode == 0, output

    # episodes: seeded starts, a timeout each, then the end
    kinds = [(e.episode, e.event) for e in events]
    assert kinds == [(0, "reset"), (0, "start"), (0, "timeout"), (1, "reset"), (1, "start"), (1, "timeout"),
                     (1, "end")], kinds
    assert [e.seed for e in events if e.event == "start"] == [5, 6]
    timeout = next(e for e in events if e.event == "timeout")
    assert timeout.t == pytest.approx(1.0, abs=0.04) and timeout.detail["episode_t"] == pytest.approx(1.0, abs=0.04)

    # the clock: every tick once in order (resends aside), lockstep, and it waited while we held tick 10
    ticks = sorted({c.tick for c in clocks})
    assert ticks == list(range(len(ticks))) and len(ticks) >= 55
    assert all(c.lockstep for c in clocks)
    assert held["released"] and held["max_tick_while_held"] == -1

    # camera frames: raw bgr8 at the configured size, one per tick, stamped with sim time
    assert len(frames) >= 55
    f = frames[5]
    assert (f.width, f.height, f.format, len(f.data)) == (W, H, "bgr8", W * H * 3)
    assert f.t_capture == pytest.approx(f.seq / 30.0)
    assert [fr.seq for fr in frames] == sorted(fr.seq for fr in frames)

    # truth: both robots moved by their commands in episode 0 (IR to the wheeled, CAN to the humanoid)
    by_tick = {tr.tick: {r.id: r for r in tr.robots} for tr in truths}
    first = by_tick[0]
    later = by_tick[max(k for k in by_tick if 20 <= k < 30)]  # late in episode 0, both commands done
    assert later["me"].x - first["me"].x == pytest.approx(0.045, rel=0.25)
    assert later["sapien"].x - first["sapien"].x == pytest.approx(0.05, rel=0.5)
    assert later["twin"].x - first["twin"].x == pytest.approx(0.045, rel=0.25)
    # the twin's motor controller fed back encoder estimates measured from the simulated body
    axes = feedback["axes"] if "axes" in feedback else feedback
    travel = [axis["pos"] for axis in axes.values()]
    assert len(travel) == 2 and all(p > 0.03 for p in travel), feedback
    assert all(p == pytest.approx(later["twin"].x - first["twin"].x, rel=0.2) for p in travel), feedback
    assert abs(first["me"].x + 0.5) < 1e-9 and abs(first["sapien"].y - 0.3) < 1e-9

    # the malformed IR sample was dropped and counted; the sim reported it in its last heartbeat
    # (the last heartbeats race the session's close, so take the latest that arrived)
    final = max(statuses, key=lambda st: st.uptime)
    assert final.counters.get(f"dropped/{keys.ir('me')}") == 1
    assert final.counters.get("actuations/me", 0) >= 2  # forward, then its stop


def test_free_running_sim_mode_publishes_gray_frames_without_waiting(tmp_path):
    router_conf = router_settings()
    endpoint = router_conf.listen[0]
    cfg = _sim_config()
    cfg.update(clock={"mode": "sim", "dt": 0.05}, expect_lockstep=[], episodes={"count": 1, "time_limit": 0.5, "seed": 1})
    cfg["cameras"]["main"]["fps"] = 10.0  # a frame every other tick at dt 0.05
    cfg["sim"]["frame_format"] = "gray8"
    path = tmp_path / "sim.json"
    path.write_text(json.dumps(cfg))
    keys = Keys(TEAM)
    frames, clocks, events = [], [], []
    log_path = tmp_path / "sim.log"  # a file, not a pipe: nobody reads a pipe while the sim runs
    with open_session(router_conf) as router_session:
        with Node("watcher", keys=keys, zenoh_settings=client_settings(endpoint)) as node:
            node.subscribe(keys.camera_frame("main"), CameraFrame, lambda m, k: frames.append(m))
            node.subscribe(keys.clock(), Clock, lambda m, k: clocks.append(m))
            node.subscribe(keys.episode(), EpisodeEvent, lambda m, k: events.append(m))
            # a free-running sim waits for nobody: our subscriptions must be in the router before it starts
            assert _router_routes(router_session, [keys.camera_frame("main"), keys.clock(), keys.episode()])
            with open(log_path, "wb") as log:
                proc = subprocess.Popen([sys.executable, "-m", "protege.sim.node", "--config", str(path)],
                                        env=dict(os.environ, **{ROUTER_ENV: endpoint}), stdout=log,
                                        stderr=subprocess.STDOUT)
            deadline = time.monotonic() + 30.0
            while proc.poll() is None and time.monotonic() < deadline:
                node.spin_once(0.02)
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)
            node.spin(0.3)
            output = log_path.read_text(errors="replace")
    assert proc.returncode == 0, output
    assert [e.event for e in events] == ["reset", "start", "timeout", "end"]
    assert clocks and not any(c.lockstep for c in clocks) and clocks[-1].dt == 0.05
    assert frames and all(f.format == "gray8" and len(f.data) == W * H for f in frames)
    # 10 fps on a 20 Hz clock (a free-running sim may outrun a reader: zenoh then drops, so check stamps)
    assert all(f.t_capture == pytest.approx(0.1 * f.seq) for f in frames)
    assert len(frames) >= 3 and max(f.seq for f in frames) <= 4  # t = 0 .. 0.4; the timeout tick ends the run


def test_a_bad_config_file_exits_2_naming_the_field(tmp_path):
    cfg = _sim_config()
    cfg["robots"]["me"]["start"] = [0.0, 0.0]
    path = tmp_path / "sim.json"
    path.write_text(json.dumps(cfg))
    proc = subprocess.run([sys.executable, "-m", "protege.sim.node", "--config", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "robots.me.start: expected 3 items" in proc.stderr


class _ScriptedHost:
    """An ActuationHost that hands the sim a bad actuation, then a good one."""

    def __init__(self) -> None:
        from protege.hardware.profiles import ActionCommand, MotorCommand

        self.script = [("me", ActionCommand("step_forward")), ("me", MotorCommand(0.15, 0.15))]
        self.attached = False

    def attach(self, node) -> None:
        self.attached = True

    def step(self, t: float) -> dict:
        return dict([self.script.pop(0)]) if self.script else {}


def test_the_node_counts_and_rejects_a_bad_actuation_and_keeps_running():
    from protege.sim.config import SimConfig
    from protege.sim.node import SimNode

    router_conf = router_settings()
    cfg = _sim_config()
    cfg.update(clock={"mode": "sim"}, expect_lockstep=[], episodes={"count": 0, "time_limit": 0.0, "seed": 1})
    config = SimConfig.from_dict(cfg)
    host = _ScriptedHost()
    with open_session(router_conf):
        with Node("sim", keys=Keys(TEAM), zenoh_settings=client_settings(router_conf.listen[0])) as node:
            sim = SimNode(config, node, hosts=[host])
            assert sim.run(max_ticks=15) == 0
            assert host.attached
            assert node.counters.get("rejected/me") == 1
            assert node.counters.get("actuations/me") == 1
            assert sim.world.robot_pose("me").x > -0.5 + 0.05  # the good command drove it
            assert sim.world.tick == 15

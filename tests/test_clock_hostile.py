"""Issue #20: no clock input stops a follower's heartbeat, and every follower stops within 2 s of SIGTERM.

The fault probe of #20 published one forged clock message twice (``tick 10**12, run 'evil'``): every follower
took the fake run, and in 2 of 4 tries robot nodes then spun (state R) with no heartbeat and no acks, ignoring
SIGTERM, until the launcher's 60 s hang timeout. Two causes: a duplicate counted as its own confirmation
(runtime/clock.py), and the world view then integrated its ball prediction over the jump, one step per 1/30 s
(10^12 steps; agents/worldview.py). Here every follower kind runs as its own process (a robot node, an imitator,
a bare lockstep member) under a real clock master, and gets every kind of hostile clock input: duplicates of a
forged message, NaN and inf, negative ticks, huge ticks of the live run, ticks going backwards, alternating runs,
and, once the real clock has gone quiet, a consistent forged stream they do follow (what a jump looks like).
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from protege.agents.recognition import synthetic as syn
from protege.agents.recognition.recognizer import PrimitiveRecognizer
from protege.hardware.profiles import profile
from protege.runtime.clock import ClockMaster, ClockParams
from protege.runtime.keys import Keys
from protege.runtime.messages import (
    Ack,
    BallDetection,
    Clock,
    DetectionFrame,
    EpisodeEvent,
    NodeStatus,
    RobotDetection,
)
from protege.runtime.node import STUCK_EXIT, Node
from protege.console.team import load_team
from protege.runtime.zconfig import client_settings

from conftest import ROOT, TEAMS, node_env, start_router, stop_process, wait_until

pytestmark = pytest.mark.integration

DT = 1 / 30
#: What the issue asks: a node is gone this long after SIGTERM, whatever its clock went through.
STOP_WITHIN = 2.0
FOLLOWERS = ("twin", "imitator", "member")


def _frame(t: float) -> DetectionFrame:
    """What vision would publish at capture time `t`: both robots and the ball."""
    return DetectionFrame(seq=round(t * 30), t_capture=t, t_sent=t, camera="main",
                          robots=[RobotDetection("twin", 1, -0.3, 0.1, 0.0, 0.9, 0.0, 0.0),
                                  RobotDetection("imitator", 0, 0.4, -0.2, 1.0, 0.9, 0.0, 0.0)],
                          balls=[BallDetection(0.1, 0.05, 0.9)])


def _start(tmp_path, endpoint: str, keys: Keys) -> dict[str, subprocess.Popen]:
    """The three followers, each its own process (spawned fresh: nothing of this process' zenoh in them)."""
    team = load_team(TEAMS / "soccer.toml", [f"team={keys.team}"])
    specs = {s.name: s for s in team.node_specs()}
    robot = dict(specs["twin"].config, clock="lockstep", node_params={"status_period": 0.2})
    model = tmp_path / "self-model.npz"
    PrimitiveRecognizer.fit_poses(syn.self_observation(profile("wheeled"), 30, np.random.default_rng(4))).save(model)
    imitator = dict(specs["imitator"].config, clock="lockstep")
    imitator["imitator"] = {**imitator["imitator"], "model_path": str(model), "state_path": ""}
    commands = {
        "twin": ["-m", "protege.agents.robot_node", "--config", str(_write(tmp_path / "twin.json", robot))],
        "imitator": ["-m", "protege.agents.imitator.node", "--config",
                     str(_write(tmp_path / "imitator.json", imitator))],
        "member": ["-m", "support.lockstep_peer", "member", "--team", keys.team, "--seconds", "600"],
    }
    procs = {}
    for name, args in commands.items():
        with open(tmp_path / f"{name}.log", "wb") as log:
            procs[name] = subprocess.Popen([sys.executable, *args], env=node_env(endpoint), cwd=str(ROOT.parent),
                                           stdout=log, stderr=subprocess.STDOUT)
    return procs


def _write(path, data) -> object:
    path.write_text(json.dumps(data))
    return path


def _logs(tmp_path) -> str:
    return "\n".join(f"--- {n}\n" + (tmp_path / f"{n}.log").read_text(errors="replace")[-1500:] for n in FOLLOWERS)


def test_every_follower_keeps_its_heartbeat_under_hostile_clock_input_and_stops_on_sigterm(tmp_path):
    router, endpoint = start_router()
    keys = Keys("hostile-clock")
    procs = _start(tmp_path, endpoint, keys)
    beats: dict[str, list[float]] = {n: [] for n in FOLLOWERS}  # wall time of each heartbeat heard
    acked_runs: dict[str, set[str]] = {n: set() for n in FOLLOWERS}
    try:
        with Node("sim", keys=keys, zenoh_settings=client_settings(endpoint)) as sim:
            sim.subscribe(keys.all_status(), NodeStatus,
                          lambda m, k: beats[m.node].append(time.monotonic()) if m.node in beats else None)
            sim.subscribe(keys.acks(), Ack, lambda m, k: acked_runs[m.node].add(m.run) if m.node in beats else None)
            master = ClockMaster(sim, ClockParams(ack_timeout=60.0), expected=set(FOLLOWERS))
            vision = sim.publisher(keys.detections("main"), DetectionFrame)
            episode = sim.publisher(keys.episode(), EpisodeEvent)
            forger = sim.session.declare_publisher(keys.clock())
            assert master.wait_for(set(FOLLOWERS), timeout=120) == set(), _logs(tmp_path)
            assert wait_until(lambda: vision.matched() and episode.matched(), 10)
            episode.put(EpisodeEvent(episode=0, event="start", t=0.0, seed=1, robot="twin"))

            def spin_until(condition, timeout: float, what: str) -> None:
                deadline = time.monotonic() + timeout
                heard = -1
                while not condition():
                    assert time.monotonic() < deadline, f"{what}\n{_logs(tmp_path)}"
                    total = sum(len(b) for b in beats.values())
                    if total != heard:  # vision goes on, a frame per heartbeat heard (not a flood: 30 Hz is real)
                        heard = total
                        vision.put(_frame(max(master.tick, 0) * DT))
                    sim.spin_once(0.01)

            def tick() -> None:
                vision.put(_frame((master.tick + 1) * DT))
                master.publish_tick()
                spin_until(master.ready, 20, f"tick {master.tick} was not acked by {master.barrier.pending()}")

            def beating(since: float, n: int = 2) -> bool:
                return all(sum(1 for b in beats[name] if b > since) >= n for name in FOLLOWERS)

            for _ in range(20):
                tick()
            run = master.run
            # 1. hostile input between the real ticks: none of it is followed, every tick is acked
            probe = Clock(10 ** 12, 10 ** 12 * DT, DT, True, "evil")
            hostile = [probe, probe,  # the fault probe of #20: one message, twice
                       Clock(5, float("nan"), DT, True, run), Clock(5, 5 * DT, float("inf"), True, run),
                       Clock(-3, -3 * DT, DT, True, run), Clock(10 ** 12, 1.0, DT, True, run),  # inconsistent
                       Clock(10 ** 12, 10 ** 12 * DT, DT, True, run), Clock(10 ** 12 + 1, (10 ** 12 + 1) * DT, DT,
                                                                               True, run),  # a jump of the live run
                       Clock(0, 0.0, DT, True, run), Clock(1, DT, DT, True, run),  # backwards
                       *[Clock(10 ** 9, 10 ** 9 * DT, DT, True, r) for r in ("a", "b") * 3]]  # alternating runs
            for message in hostile:
                forger.put(message.encode())
                forger.put(b"\xc1 not msgpack")
                tick()
            assert all(runs == {run} for runs in acked_runs.values()), acked_runs
            # 2. the real clock goes quiet; a consistent forged stream far ahead is taken (a jump: what a follower
            # cannot tell from a sim restarted elsewhere), with vision still publishing the real time
            quiet_from = time.monotonic()
            k = 0

            def forged_stream() -> bool:
                nonlocal k
                k += 1
                forger.put(Clock(10 ** 12 + k, (10 ** 12 + k) * DT, DT, True, "evil").encode())
                return all("evil" in acked_runs[n] for n in FOLLOWERS)

            spin_until(forged_stream, 30, f"not every follower took the forged stream: {acked_runs}")
            assert time.monotonic() - quiet_from >= master.params.switch_quiet  # not while the real clock lived
            switched = time.monotonic()
            spin_until(lambda: beating(switched), 15, f"a heartbeat stopped on the forged clock: {beats}")
            # 3. the forged stream ends, the real clock resumes: every follower comes back to it
            for _ in range(10):
                tick()
            resumed = time.monotonic()
            spin_until(lambda: beating(resumed), 15, f"a heartbeat stopped after the clock came back: {beats}")
        # 4. SIGTERM: each one gone within STOP_WITHIN s
        for name, proc in procs.items():
            sent = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            try:
                code = proc.wait(timeout=STOP_WITHIN)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{name} still runs {STOP_WITHIN} s after SIGTERM\n{_logs(tmp_path)}")
            assert code == 0, f"{name} exited {code} ({time.monotonic() - sent:.2f} s)\n{_logs(tmp_path)}"
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
        stop_process(router)


def test_a_clock_jump_costs_no_loop_over_its_length(monkeypatch):
    """The two loops over elapsed time a follower runs: the ball's prediction and the IR keep-alives."""
    from protege.agents import worldview
    from protege.hardware.ir_link import IRLinkParams, IRTransmitter
    from protege.hardware.profiles import MotorCommand

    steps = [0]

    class CountingMath:  # each step of the prediction takes the ball's speed: count those
        def __getattr__(self, name):
            return getattr(math, name)

        def hypot(self, *args):
            steps[0] += 1
            return math.hypot(*args)

    monkeypatch.setattr(worldview, "math", CountingMath())
    view = worldview.WorldView()
    view.observe_ball(0.0, 0.0, 5.0)
    view.observe_ball(0.02, 0.0, 5.0 + DT)  # rolling at 0.6 m/s: every step of the prediction moves it
    most = worldview.MAX_ROLL_SPAN / view.params.prediction_step + 50  # and a few outside the loop
    for now in (10 ** 4, 10 ** 12 * DT):  # three hours on (300 000 steps, as it was), then the forged tick 10^12
        steps[0] = 0
        view.advance(now)
        assert view.ball is not None  # the last sighting: the prediction is not trusted that far on
        assert steps[0] <= most
    params = IRLinkParams()
    tx = IRTransmitter(params, channel=0, max_speed=1.0)
    tx.command(MotorCommand(0.5, 0.5), 0.0)  # held: re-sent every keepalive_period while it runs
    packets = tx.due(10 ** 12 * DT)
    assert 1 <= len(packets) <= params.repeats  # the repeats still due and one keep-alive, not 10^11 of them
    assert len(tx.due(10 ** 12 * DT + 0.1)) <= 1


STUCK = textwrap.dedent("""
    import sys
    from protege.runtime.keys import Keys
    from protege.runtime.node import Node
    with Node("stuck", keys=Keys("stuck-node")) as node:
        node.install_signal_handlers()
        def forever():
            print("stuck", flush=True)
            while True:  # what integrating over a clock jump of 10^12 ticks looks like
                pass
        node.every(0.01, forever)
        node.spin()
""")


def test_a_node_stuck_in_a_handler_still_stops_within_two_seconds_of_sigterm(tmp_path, router_endpoint):
    proc = subprocess.Popen([sys.executable, "-c", STUCK], env=node_env(router_endpoint), stdout=subprocess.PIPE,
                            stderr=open(tmp_path / "stuck.log", "wb"), text=True)
    try:
        assert proc.stdout.readline().strip() == "stuck", (tmp_path / "stuck.log").read_text()
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(timeout=STOP_WITHIN)
        except subprocess.TimeoutExpired:
            pytest.fail("a node stuck in a handler ignored SIGTERM")
        assert code == STUCK_EXIT
        assert "interrupting it" in (tmp_path / "stuck.log").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)

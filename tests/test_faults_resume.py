"""Issue #11, the restart rows: a killed sim resumes its schedule (and restarts the team's clock with a new run),
a killed robot joins the episode it was playing."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from protege.runtime.clock import LockstepParticipant
from protege.runtime.keys import Keys
from protege.runtime.messages import EpisodeEvent
from protege.runtime.node import Node
from protege.runtime.zconfig import ROUTER_ENV, client_settings
from protege.sim.config import SimConfig
from protege.sim.referee import Journal, Outcome, Referee

from conftest import ROOT, wait_until

DT = 1 / 30


# ------------------------------------------------------------------ the journal, pure


def test_the_journal_keeps_complete_records_and_skips_a_torn_last_line(tmp_path):
    journal = Journal(tmp_path / "state" / "sim.jsonl")
    assert journal.read() == []
    journal.append({"event": "start", "episode": 0})
    journal.append({"event": "goal", "episode": 0, "episode_t": 4.5})
    with open(journal.path, "ab") as f:
        f.write(b'{"event": "sta')  # killed mid-write
    assert [r["event"] for r in journal.read()] == ["start", "goal"]
    foreign = tmp_path / "other.jsonl"
    foreign.write_text('{"format": "something-else", "version": 1}\n{"event": "start"}\n')
    with pytest.raises(ValueError, match="not a protege-sim-journal"):
        Journal(foreign).read()


def _referee(count: int = 3) -> Referee:
    config = SimConfig.from_dict({"robots": {"me": {"body": "wheeled", "hat": 1}}, "episodes": {"count": count}})
    return Referee(config, lambda seed, scenario: None)  # type: ignore[arg-type, return-value]


def test_the_referee_resumes_after_the_last_finished_episode_and_replays_an_interrupted_one():
    records = [{"event": "start", "episode": 0, "robot": "me"}, {"event": "timeout", "episode": 0, "robot": "me",
                                                                  "episode_t": 60.0},
               {"event": "start", "episode": 1, "robot": "me"}]
    ref = _referee()
    assert "episode 1 was interrupted" in ref.resume(records)
    assert ref.outcomes == [Outcome(0, "me", "timeout", 60.0)] and ref.episode == 0  # start() makes it 1
    ref = _referee()
    assert "going on with episode 2" in ref.resume(records + [{"event": "goal", "episode": 1, "episode_t": 9.0}])
    assert ref.episode == 1 and len(ref.outcomes) == 2
    ref = _referee()
    ref.resume(records + [{"event": "end", "episode": 2}])
    assert ref.done


# ------------------------------------------------------------------ a sim killed mid-run


def _sim_config(team: str) -> dict:
    return {
        "team": team, "node": "sim",
        "clock": {"mode": "lockstep", "dt": DT, "ack_timeout": 5.0, "join_timeout": 20.0},
        "robots": {"me": {"body": "wheeled", "hat": 1, "adapter": "sim-ir", "start": [-0.5, 0.0, 0.0]}},
        "cameras": {"main": {"width": 160, "height": 90}},
        "episodes": {"count": 3, "time_limit": 3.0, "seed": 5},
        "sim": {"publish_truth": False},
        "expect_lockstep": ["member"],
    }


@pytest.mark.integration
@pytest.mark.slow
def test_a_killed_sim_resumes_its_schedule_and_restarts_the_clock_of_the_team(router_endpoint, tmp_path):
    keys = Keys("fault-simrestart")
    config = tmp_path / "sim.json"
    config.write_text(json.dumps(_sim_config(keys.team)))
    state = tmp_path / "state"
    env = dict(os.environ, **{ROUTER_ENV: router_endpoint, "PROTEGE_STATE_DIR": str(state)})
    events: list[EpisodeEvent] = []
    ticks: list[tuple[str, int]] = []
    stop = threading.Event()

    def start_sim(log_name: str) -> subprocess.Popen:
        with open(tmp_path / log_name, "wb") as log:
            return subprocess.Popen([sys.executable, "-m", "protege.sim.node", "--config", str(config)],
                                    cwd=str(ROOT.parent), env=env, stdout=log, stderr=subprocess.STDOUT)

    with Node("member", keys=keys, zenoh_settings=client_settings(router_endpoint)) as member:
        member.subscribe(keys.episode(), EpisodeEvent, lambda m, k: events.append(m))
        p = LockstepParticipant(member)
        p.on_tick(lambda tick, t: ticks.append((p.clock.run, tick)))
        spinner = threading.Thread(target=lambda: [member.spin_once(0.01) for _ in iter(stop.is_set, True)])
        spinner.start()
        first = second = None
        try:
            first = start_sim("sim1.log")
            # kill -9 once episode 0 is over and episode 1 has run a few ticks
            assert wait_until(lambda: any(e.event == "start" and e.episode == 1 for e in events), 60), \
                (tmp_path / "sim1.log").read_text()
            old_run = p.clock.run
            assert wait_until(lambda: ticks and ticks[-1][1] >= 95, 30)  # episode 1 runs from tick 90 to 180
            first.send_signal(signal.SIGKILL)
            first.wait(10)
            killed_at = len(events)
            assert not any(e.episode == 1 and e.event == "timeout" for e in events), "killed too late"
            second = start_sim("sim2.log")
            assert second.wait(90) == 0, (tmp_path / "sim2.log").read_text()[-3000:]
            assert wait_until(lambda: any(e.event == "end" for e in events[killed_at:]), 5)
        finally:
            stop.set()
            spinner.join(5)
            for proc in (first, second):
                if proc is not None and proc.poll() is None:
                    proc.kill()
                    proc.wait(10)
    after = events[killed_at:]
    # the new sim plays the interrupted episode 1 again, then 2, then ends a schedule of 3
    assert [e.episode for e in after if e.event == "start"] == [1, 2]
    assert after[-1].event == "end" and after[-1].detail["episodes"] == 3
    # the member followed the new run from its tick 0, not as re-sends of the old ticks
    new_ticks = [tick for run, tick in ticks if run != old_run]
    assert new_ticks[:3] == [0, 1, 2] and member.counters.get("clock/resets") == 1
    # the first run's outcome is kept: the journal has one outcome per episode, and the interruption
    records = Journal(state / "sim-episodes.jsonl").read()
    outcomes = [(r["episode"], r["event"]) for r in records if r["event"] in ("goal", "own_goal", "timeout")]
    assert [ep for ep, _ in outcomes] == [0, 1, 2]
    assert {"event": "interrupted", "episode": 1} .items() <= next(
        r for r in records if r["event"] == "interrupted").items()
    assert "episodes about everyone: 3, goals 0, own goals 0, timeouts 3" in (tmp_path / "sim2.log").read_text()


# ------------------------------------------------------------------ a robot killed while it plays


@pytest.mark.integration
@pytest.mark.slow
def test_a_robot_killed_while_it_plays_is_restarted_and_plays_its_episode(tmp_path):
    import io

    import msgpack

    from protege.console.launcher import Launcher
    from protege.console.team import parse_team
    from protege.runtime.zconfig import open_session

    team = parse_team({
        "team": "fault-robotrestart", "zenoh": {"port": 0},
        # paced at 4x: unpaced, this one-robot team plays its 40 s episode in about a second of wall time, so the
        # kill below could land after the goal (or just before it); paced, the episode spans ~10 s of wall time
        # and a slower machine only widens that window
        "clock": {"mode": "lockstep", "ack_timeout": 5.0, "real_time_factor": 4.0},
        "episodes": {"count": 1, "time_limit": 120.0},
        "camera": {"main": {"width": 160, "height": 90, "fps": 2}},
        "sim": {"episode_robot": "striker", "ball_start": [0.3, 0.2]},
        # the wheeled expert: the test is about the restart, and the tank's skill a frame late (as every launched
        # robot plays) leaves the ball at the end wall in about a third of its starts on truth (docs/experiment.md)
        "robots": {"striker": {"body": "wheeled", "hat": 2, "adapter": "sim-ir", "start": [-0.9, -0.4, 0.0]}},
    })
    specs = team.node_specs()
    for spec in specs:
        if spec.name == "vision-main":  # the truth relay stands in for the vision server (same name, lockstep)
            spec.module, spec.kind, spec.config = "support.truth_relay", "", {"node": spec.name, "team": team.name}
    env = {"PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")])}
    out = io.StringIO()
    logs = tmp_path / "run" / "logs"

    truth: dict = {}  # the last truth/world message

    def said() -> str:  # what a failure shows: the launcher's output, the two logs and where things ended
        tails = [f"--- {name}\n" + (logs / name).read_text()[-2500:] for name in ("sim.log", "striker.log")
                 if (logs / name).exists()]
        where = f"--- last truth: robots {truth.get('robots')}, ball ({truth.get('ball_x')}, {truth.get('ball_y')})"
        return "\n".join([out.getvalue()[-2000:], *tails, where])

    launcher = Launcher(team, tmp_path / "run", echo=out, extra_env=env, specs=specs)
    launcher.start()
    statuses: list[dict] = []
    sim_status: dict[str, int] = {}
    events: list[EpisodeEvent] = []
    commands: list[bytes] = []
    try:
        with open_session(client_settings(launcher.endpoint)) as session:
            session.declare_subscriber(f"protege/{team.name}/truth/world",
                                       lambda s: truth.update(msgpack.unpackb(s.payload.to_bytes())))
            session.declare_subscriber(f"protege/{team.name}/robot/striker/status",
                                       lambda s: statuses.append(msgpack.unpackb(s.payload.to_bytes())))
            session.declare_subscriber(f"protege/{team.name}/status/sim", lambda s: sim_status.update(
                msgpack.unpackb(s.payload.to_bytes())["counters"]))
            session.declare_subscriber(f"protege/{team.name}/episode",
                                       lambda s: events.append(EpisodeEvent.decode(s.payload.to_bytes())))
            session.declare_subscriber(f"protege/{team.name}/truth/commands/*",
                                       lambda s: commands.append(s.payload.to_bytes()))
            playing = lambda: [s for s in statuses if s["state"] == "playing" and s["episode"] == 0]  # noqa: E731
            assert wait_until(lambda: launcher.poll() is None and any(s["executed"] >= 5 for s in playing()), 90), \
                said()
            victim = launcher.children["striker"].process
            victim.send_signal(signal.SIGKILL)
            commands_at_kill = len(commands)
            # restarted by the launcher, it asks the sim for the running episode and plays it to its end
            deadline = time.monotonic() + 120
            while (result := launcher.poll()) is None and time.monotonic() < deadline:
                time.sleep(0.1)
            assert result is not None and result.exit_code == 0, said()
            assert launcher.children["striker"].total_restarts == 1
            assert len(commands) > commands_at_kill, said()  # the new process drove
            outcome = [e for e in events if e.event in ("goal", "own_goal", "timeout")]
            assert [(e.episode, e.event) for e in outcome] == [(0, "goal")], said()  # not a timeout nobody played
            assert sim_status.get("clock/waits", 0) >= 1  # the clock waited for the restart
    finally:
        launcher.stop()
    log = (tmp_path / "run" / "logs" / "striker.log").read_text()
    assert "joined the running episode 1 (last event start): playing" in log and "episode 1 goal" in log
    assert "lockstep: the clock waits at tick" in (tmp_path / "run" / "logs" / "sim.log").read_text()

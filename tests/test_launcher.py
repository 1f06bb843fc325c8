"""The launcher with real processes over zenoh: liveliness, kill -9 and restart, Ctrl-C, failure exit."""

import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading

import pytest

from protege.console.team import RestartPolicy
from protege.console.tools import nodes
from protege.runtime.zconfig import client_settings

from conftest import ROOT, node_env, wait_until
from support.launching import make_launcher, pids_alive, ticker_spec

pytestmark = pytest.mark.integration

def test_team_is_live_and_a_killed_node_is_restarted(tmp_path):
    launcher, out = make_launcher(tmp_path, [ticker_spec("alpha"), ticker_spec("beta")])
    launcher.start()
    try:
        settings = client_settings(launcher.endpoint)
        assert wait_until(lambda: set(nodes(settings, "protege/launchtest", listen=0.3, out=io.StringIO()))
                          >= {"alpha", "beta"}, 15)
        victim = launcher.children["beta"].process
        os.kill(victim.pid, signal.SIGKILL)
        assert wait_until(lambda: launcher.poll() is None and launcher.children["beta"].process.pid != victim.pid
                          and launcher.children["beta"].process.poll() is None, 10)
        assert launcher.children["beta"].restarts == 1
        assert wait_until(lambda: "beta" in nodes(settings, "protege/launchtest", listen=0.3, out=io.StringIO()), 10)
        text = out.getvalue()
        assert "beta failed: killed by SIGKILL" in text and "restarted beta" in text
        assert (tmp_path / "run" / "logs" / "beta.log").read_text().count("ticking") >= 2
    finally:
        launcher.stop()
    all_pids = [c.process.pid for c in launcher.children.values()]
    assert pids_alive(all_pids) == []


def test_required_node_failing_past_its_policy_fails_the_run(tmp_path):
    crash = ticker_spec("crashy", exit_after=0.2, exit_code=3, policy=RestartPolicy("on-failure", 1, True))
    launcher, out = make_launcher(tmp_path, [ticker_spec("alpha"), crash])
    result = launcher.run(duration=30, install_signals=False)
    assert result.exit_code == 1
    assert "required node crashy failed (exit code 3)" in result.reason
    assert result.restarts["crashy"] == 1


def test_optional_node_may_fail_and_main_node_ends_the_run(tmp_path):
    optional = ticker_spec("optional", exit_after=0.1, exit_code=2, policy=RestartPolicy("never", 0, False))
    main = ticker_spec("main", exit_after=2.0, exit_code=0)
    main.main = True
    launcher, out = make_launcher(tmp_path, [optional, main])
    result = launcher.run(duration=30, install_signals=False)
    assert result.exit_code == 0, out.getvalue()
    assert "main finished the run" in result.reason
    assert "optional is not required" in out.getvalue()


def test_ctrl_c_stops_every_process(tmp_path):
    script = tmp_path / "launch.py"
    script.write_text(textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {str(ROOT / 'tests')!r})
        from support.launching import make_launcher, ticker_spec
        from pathlib import Path
        launcher, out = make_launcher(Path({str(tmp_path)!r}), [ticker_spec("alpha"), ticker_spec("beta")])
        launcher.echo = sys.stdout
        launcher.run()
        pids = [c.process.pid for c in launcher.children.values()] + [launcher._router.process.pid]
        print("PIDS", json.dumps(pids), flush=True)
    """))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env=node_env("unused"), text=True)
    guard = threading.Timer(120.0, proc.kill)  # never hang the suite on a stuck launcher
    guard.start()
    lines = []
    ticking = set()
    for line in proc.stdout:  # wait until both nodes are up (each logs "ticking" once its session is open)
        lines.append(line)
        ticking |= {name for name in ("alpha", "beta") if line.startswith(f"[{name}]") and "ticking" in line}
        if ticking == {"alpha", "beta"}:
            break
    assert ticking == {"alpha", "beta"}, "".join(lines)
    proc.send_signal(signal.SIGINT)
    rest, _ = proc.communicate(timeout=60)
    guard.cancel()
    pids = json.loads(next(l for l in rest.splitlines() if l.startswith("PIDS"))[5:])
    assert len(pids) == 3
    assert pids_alive(pids) == [], "orphan processes left behind"
    assert "stopping: interrupted" in rest
    assert "ignored SIGTERM" not in rest, rest  # every node stopped on SIGTERM, none had to be killed


def test_the_router_is_stopped_only_after_the_nodes_have_closed(tmp_path):
    # a node that takes a while to close (a lockstep ack in flight, a session with a lot to undeclare) must still
    # find its router there: stopped together, the node could wait on a dying link past the grace period
    report = tmp_path / "slow.json"
    launcher, out = make_launcher(tmp_path, [ticker_spec("slow", stop_report=str(report), stop_delay=0.6)])
    result = launcher.run(install_signals=False,
                          on_poll=lambda l: l.request_stop("test over") if "ticking" in out.getvalue() else None)
    assert result.reason == "test over", out.getvalue()
    assert json.loads(report.read_text())["routers"], out.getvalue()  # the router was still up as it closed
    assert launcher.children["slow"].end_state == "stopped" and "ignored SIGTERM" not in out.getvalue()


def test_a_node_that_outlives_its_grace_period_is_killed_with_its_stacks_in_its_log(tmp_path):
    stuck = ticker_spec("stuck", stop_report=str(tmp_path / "never.json"), stop_delay=60)
    launcher, out = make_launcher(tmp_path, [ticker_spec("alpha"), stuck])
    result = launcher.run(install_signals=False,
                          on_poll=lambda l: l.request_stop("test over") if out.getvalue().count("ticking") >= 2 else None,
                          duration=120)
    text = out.getvalue()
    assert result.reason == "test over", text
    assert "stuck (pid" in text and "ignored SIGTERM for 3 s; killing it (its threads' stacks:" in text, text
    log = (tmp_path / "run" / "logs" / "stuck.log").read_text()
    assert "most recent call first" in log and "ticker_node.py" in log, log  # where it was: the sleep after stop
    nodes = json.loads(result.summary.read_text())["nodes"]
    assert nodes["stuck"]["state"] == "killed" and nodes["stuck"]["stop_s"] is None, nodes
    assert nodes["alpha"]["state"] == "stopped" and 0 < nodes["alpha"]["stop_s"] < 3, nodes


def test_a_node_whose_zenoh_teardown_is_stuck_exits_by_itself_within_the_grace_period(tmp_path):
    launcher, out = make_launcher(tmp_path, [ticker_spec("stuck", stuck_teardown=True)])
    result = launcher.run(install_signals=False, duration=120,
                          on_poll=lambda l: l.request_stop("test over") if "ticking" in out.getvalue() else None)
    text = out.getvalue()
    assert result.reason == "test over" and "ignored SIGTERM" not in text, text
    node = json.loads(result.summary.read_text())["nodes"]["stuck"]
    assert (node["state"], node["exit_code"]) == ("stopped", 0) and node["stop_s"] < launcher.grace_period, node
    log = (tmp_path / "run" / "logs" / "stuck.log").read_text()
    assert "zenoh teardown (undeclaring, closing the session) still busy after 1.5 s" in log, log
    assert "in undeclare" in log and "ticker_node.py" in log, log  # the stack says where it was stuck


def test_a_node_rejecting_its_configuration_is_not_restarted(tmp_path):
    bad = ticker_spec("badconf", exit_after=0.1, exit_code=2, policy=RestartPolicy("on-failure", 3, True))
    launcher, out = make_launcher(tmp_path, [bad])
    result = launcher.run(duration=30, install_signals=False)
    assert result.exit_code == 1 and result.restarts["badconf"] == 0
    assert "cannot run as configured" in out.getvalue() and "not restarting it" in out.getvalue()

"""Issue #11, the launcher rows: a hung node (SIGSTOP) is seen and restarted, restart counts decay, the embedded
router dies with a kill -9'd launcher, and --only/--except start part of a team."""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import textwrap

import pytest

from protege.console.launcher import LaunchError, select_specs
from protege.console.team import RestartPolicy
from protege.console.tools import nodes
from protege.runtime.zconfig import LOOPBACK, client_settings

from conftest import ROOT, wait_until
from support.launching import make_launcher, pids_alive, ticker_spec

pytestmark = pytest.mark.integration


def test_only_and_except_pick_the_nodes_and_name_the_team_on_a_typo():
    specs = [ticker_spec("sim"), ticker_spec("vision-main"), ticker_spec("tank")]
    assert [s.name for s in select_specs(specs, only=["sim", "vision-main"])] == ["sim", "vision-main"]
    assert [s.name for s in select_specs(specs, exclude=["tank"])] == ["sim", "vision-main"]
    with pytest.raises(LaunchError, match="'tnak' is not a node of this team .*tank"):
        select_specs(specs, only=["tnak"])
    with pytest.raises(LaunchError, match="no node"):
        select_specs(specs, exclude=["sim", "vision-main", "tank"])


def test_a_hung_node_is_reported_killed_and_restarted(tmp_path):
    hangy = RestartPolicy("on-failure", 2, True, hang_timeout=1.5)
    launcher, out = make_launcher(tmp_path, [ticker_spec("alpha"), ticker_spec("beta", policy=hangy)])
    launcher.start()
    try:
        beats = tmp_path / "run" / "heartbeat" / "beta"
        assert wait_until(beats.exists, 20), "no heartbeat file"
        victim = launcher.children["beta"].process
        os.kill(victim.pid, signal.SIGSTOP)  # alive, but its loop (and heartbeat) stopped
        assert wait_until(lambda: launcher.poll() is None and launcher.children["beta"].process.pid != victim.pid
                          and launcher.children["beta"].process.poll() is None, 20), out.getvalue()
        text = out.getvalue()
        assert "beta is hung: no heartbeat for" in text and "state T: stopped" in text
        assert launcher.children["beta"].restarts == 1 and victim.poll() is not None
        settings = client_settings(launcher.endpoint)
        assert wait_until(lambda: "beta" in nodes(settings, "protege/launchtest", listen=0.3, out=io.StringIO()), 10)
        assert launcher.children["alpha"].restarts == 0  # the other node was left alone
    finally:
        launcher.stop()


def test_restart_counts_decay_after_a_stable_period(tmp_path):
    once = RestartPolicy("on-failure", 1, True, stable_period=1.0)
    launcher, out = make_launcher(tmp_path, [ticker_spec("alpha"), ticker_spec("beta", policy=once)])
    launcher.start()
    try:
        for round_ in (1, 2, 3):  # one restart allowed, three crashes: each after a stable period
            victim = launcher.children["beta"].process
            os.kill(victim.pid, signal.SIGKILL)
            assert wait_until(lambda: launcher.poll() is None and launcher.children["beta"].process.pid != victim.pid
                              and launcher.children["beta"].process.poll() is None, 15), out.getvalue()
            assert wait_until(lambda: launcher.poll() is None and launcher.children["beta"].restarts == 0, 10)
        assert out.getvalue().count("stable for 1 s; its restart count (1) is back to 0") == 3
        assert launcher.children["beta"].total_restarts == 3
    finally:
        launcher.stop()


def _port_free(port: int) -> bool:
    """Nobody listens there any more (a new router could take it: zenoh binds with SO_REUSEADDR, so the
    closed connections' TIME_WAIT does not count)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((LOOPBACK, port))
            s.listen()
            return True
        except OSError:
            return False


def test_the_embedded_router_dies_with_a_kill_9_launcher(tmp_path):
    script = tmp_path / "launch.py"
    script.write_text(textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(ROOT / 'tests')!r})
        from support.launching import make_launcher, ticker_spec
        from pathlib import Path
        launcher, _ = make_launcher(Path({str(tmp_path)!r}), [ticker_spec("alpha")])
        launcher.run(install_signals=False)
    """))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint_file = tmp_path / "run" / "endpoint"
    try:
        assert wait_until(endpoint_file.exists, 30)
        port = int(endpoint_file.read_text().strip().rsplit(":", 1)[1])
        children = lambda: [int(p) for p in  # noqa: E731
                            open(f"/proc/{proc.pid}/task/{proc.pid}/children").read().split()]
        assert wait_until(lambda: len(children()) >= 2, 20)  # the router and alpha
        kids = children()
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
        assert wait_until(lambda: pids_alive(kids) == [], 15), "a child of the launcher outlived it"
        assert wait_until(lambda: _port_free(port), 10), "the router's port is still taken"
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_node_about_to_be_busy_says_so_and_a_heartbeat_does_not_take_it_back(tmp_path, monkeypatch):
    import time

    from protege.runtime.keys import Keys
    from protege.runtime.node import HEARTBEAT_DIR_ENV, Node

    monkeypatch.setenv(HEARTBEAT_DIR_ENV, str(tmp_path))
    node = Node("trainer", keys=Keys("beats"))  # not opened: the heartbeat file needs no zenoh
    node.state = "running"
    node.quiet_for(300)
    node._beat(time.time())  # an ordinary beat in between
    assert (tmp_path / "trainer").stat().st_mtime > time.time() + 250

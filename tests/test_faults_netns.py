"""Issue #11, the network row: a member on another 'host' (a network namespace) loses its link and gets it back.
While the link is down the lockstep clock waits (it does not free-run through ticks nobody sees); when it is back
the clock goes on and the member reports the gap. Namespaces and veth links exist only inside this test."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from conftest import ROOT, ZENOH_CONFIGS
from support.netns import netns_usable, sh

pytestmark = [pytest.mark.integration, pytest.mark.slow]


class Lines:
    """The last line a process printed, read on a thread (a wait on a condition, not on a pipe)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.last = ""
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self.last = line.strip()

    def wait(self, predicate, timeout: float) -> bool:
        import time

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.last and predicate(self.last):
                return True
            time.sleep(0.05)
        return False


@pytest.fixture
def two_hosts():
    reason = netns_usable()
    if reason:
        pytest.skip(reason)
    tag = f"{os.getpid() % 10000}"
    ns = {"router": f"pc-r{tag}", "robot": f"pc-a{tag}"}
    link = (f"pc{tag}r", f"pc{tag}a")
    try:
        for name in ns.values():
            sh("ip", "netns", "add", name)
            sh("ip", "-n", name, "link", "set", "lo", "up")
        sh("ip", "link", "add", link[0], "type", "veth", "peer", "name", link[1])
        sh("ip", "link", "set", link[0], "netns", ns["router"])
        sh("ip", "link", "set", link[1], "netns", ns["robot"])
        sh("ip", "-n", ns["router"], "addr", "add", "10.214.1.1/24", "dev", link[0])
        sh("ip", "-n", ns["robot"], "addr", "add", "10.214.1.2/24", "dev", link[1])
        sh("ip", "-n", ns["router"], "link", "set", link[0], "up")
        sh("ip", "-n", ns["robot"], "link", "set", link[1], "up")
        yield ns, link
    finally:
        for name in ns.values():
            sh("ip", "netns", "del", name, check=False)


def test_a_link_cut_pauses_the_clock_and_the_gap_is_reported_when_it_is_back(two_hosts, tmp_path):
    ns, link = two_hosts
    node_conf = tmp_path / "node.json5"
    node_conf.write_text((ZENOH_CONFIGS / "node-multihost.json5").read_text().replace("ROUTER_HOST", "10.214.1.1"))
    local_conf = tmp_path / "local.json5"
    local_conf.write_text((ZENOH_CONFIGS / "node-multihost.json5").read_text().replace("ROUTER_HOST", "127.0.0.1"))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")]))
    env.pop("PROTEGE_ROUTER", None)
    procs = []

    def run(where, *argv, conf=None):
        e = dict(env, ZENOH_CONFIG=str(conf)) if conf else env
        p = subprocess.Popen(["ip", "netns", "exec", ns[where], sys.executable, *argv], env=e, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        procs.append(p)
        return p

    try:
        router = Lines(run("router", "-m", "protege.runtime.router", "--zenoh-config",
                           str(ZENOH_CONFIGS / "router-multihost.json5")))
        assert router.wait(lambda l: l.startswith("ready"), 20)
        member = Lines(run("robot", "-m", "support.lockstep_peer", "member", conf=node_conf))
        master = Lines(run("router", "-m", "support.lockstep_peer", "master", conf=local_conf))
        tick = lambda: int(master.last.split()[1])  # noqa: E731
        assert master.wait(lambda l: int(l.split()[1]) >= 60, 60), master.last
        sh("ip", "-n", ns["robot"], "link", "set", link[1], "down")  # the robot's Wi-Fi is gone
        assert master.wait(lambda l: "none of member is acking" in l or "member to come back" in l, 30), master.last
        paused_at = tick()
        # still waiting a moment later (the condition is the link, not a duration): not free-running
        assert member.wait(lambda l: True, 5) and tick() <= paused_at + 1
        sh("ip", "-n", ns["robot"], "link", "set", link[1], "up")
        assert master.wait(lambda l: int(l.split()[1]) >= paused_at + 60, 60), master.last
        assert member.wait(lambda l: int(l.split()[1]) >= 1, 20), member.last
    finally:
        for p in procs:
            p.terminate()
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()

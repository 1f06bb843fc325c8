"""Two nodes on two 'hosts' (network namespaces made by this test) talk through a router on a third.

The namespaces, veth pairs and addresses exist only inside this test's sandbox and are removed at the end.
The router and nodes use the shipped deploy/zenoh/*-multihost.json5 configs (multicast off).
"""

import os
import subprocess
import sys
import threading

import pytest

from conftest import ROOT, ZENOH_CONFIGS
from support.netns import netns_usable, sh

pytestmark = pytest.mark.integration


@pytest.fixture
def three_hosts():
    reason = netns_usable()
    if reason:
        pytest.skip(reason)
    tag = f"{os.getpid() % 10000}"
    ns = {"router": f"pr-r{tag}", "a": f"pr-a{tag}", "b": f"pr-b{tag}"}
    links = []
    try:
        for name in ns.values():
            sh("ip", "netns", "add", name)
            sh("ip", "-n", name, "link", "set", "lo", "up")
        for i, host in enumerate(("a", "b"), start=1):
            left, right = f"pv{tag}r{i}", f"pv{tag}h{i}"
            sh("ip", "link", "add", left, "type", "veth", "peer", "name", right)
            links.append(left)
            sh("ip", "link", "set", left, "netns", ns["router"])
            sh("ip", "link", "set", right, "netns", ns[host])
            sh("ip", "-n", ns["router"], "addr", "add", f"10.213.{i}.1/24", "dev", left)
            sh("ip", "-n", ns[host], "addr", "add", f"10.213.{i}.2/24", "dev", right)
            sh("ip", "-n", ns["router"], "link", "set", left, "up")
            sh("ip", "-n", ns[host], "link", "set", right, "up")
        yield ns
    finally:
        for name in ns.values():
            sh("ip", "netns", "del", name, check=False)


def test_nodes_on_two_hosts_talk_through_the_router(three_hosts, tmp_path):
    ns = three_hosts
    node_template = (ZENOH_CONFIGS / "node-multihost.json5").read_text()
    configs = {}
    for i, host in enumerate(("a", "b"), start=1):
        path = tmp_path / f"node-{host}.json5"
        path.write_text(node_template.replace("ROUTER_HOST", f"10.213.{i}.1"))
        configs[host] = path
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")]))
    env.pop("PROTEGE_ROUTER", None)
    procs = []
    try:
        router = subprocess.Popen(
            ["ip", "netns", "exec", ns["router"], sys.executable, "-m", "protege.runtime.router",
             "--zenoh-config", str(ZENOH_CONFIGS / "router-multihost.json5")],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        procs.append(router)
        guard = threading.Timer(20.0, router.kill)  # a router that never says "ready" must not hang the suite
        guard.start()
        ready = router.stdout.readline()
        guard.cancel()
        assert ready.startswith("ready"), "router did not start"
        ticker_cfg = tmp_path / "ticker.json"
        ticker_cfg.write_text('{"node": "robot-a", "team": "nettest"}')
        publisher = subprocess.Popen(
            ["ip", "netns", "exec", ns["a"], sys.executable, "-m", "support.ticker_node", "--config", str(ticker_cfg)],
            env=dict(env, ZENOH_CONFIG=str(configs["a"])), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs.append(publisher)
        spy = subprocess.run(
            ["ip", "netns", "exec", ns["b"], sys.executable, "-m", "protege.console.cli", "spy",
             "protege/nettest/status/*", "--count", "2", "--duration", "20", "--zenoh-config", str(configs["b"])],
            env=env, capture_output=True, text=True, timeout=40)
        lines = [l for l in spy.stdout.splitlines() if "node_status" in l]
        assert len(lines) == 2, spy.stdout + spy.stderr
        assert "'node': 'robot-a'" in lines[0] and "protege/nettest/status/robot-a" in lines[0]
    finally:
        for p in procs:
            p.terminate()
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()

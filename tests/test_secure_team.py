"""Issue #11, the ACL row: a secure team (TLS, one identity per node, a per-identity ACL) really limits each robot.

No or wrong credentials cannot connect; robot "tank" can drive itself but not robot "clumsy" (clumsy's truth pose
does not change), cannot read truth/** and cannot publish the clock; it writes its own command record
(truth/commands/tank) and not clumsy's; the evaluator reads truth.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time

import pytest
import zenoh

from protege.hardware.backends.sim_can import SimCANAdapter, SimCANParams
from protege.hardware.profiles import profile
from protege.runtime.config import ConfigError
from protege.runtime.keys import Keys
from protege.runtime.messages import Clock, CommandRecord, Truth
from protege.console.secure import CREDENTIALS, client_config, credentials, init_secure, run_configs, write_json5
from protege.console.team import parse_team
from protege.runtime.zconfig import DEFAULT_PORT, LOOPBACK, ZenohSettings, free_port, open_session

from conftest import ROOT, wait_until

TEAM = {
    "team": "secteam", "zenoh": {"port": 0, "secure": "unused"},
    "clock": {"mode": "sim", "real_time_factor": 1.0, "join_timeout": 0.5},
    "episodes": {"count": 1, "time_limit": 120.0},
    "camera": {"main": {"width": 160, "height": 90, "fps": 5}},
    "robots": {"tank": {"body": "tank", "hat": 2, "adapter": "sim-can", "start": [-0.6, -0.3, 0.0]},
               "clumsy": {"body": "wheeled", "hat": 4, "adapter": "sim-can", "start": [0.6, 0.3, 0.0]}},
}


@pytest.fixture(scope="module")
def secure_dir(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command (which `protege secure init` uses to make certificates) is not installed")
    out = tmp_path_factory.mktemp("secure")
    init_secure(parse_team(TEAM), out)
    return out


def test_init_makes_one_identity_per_node_and_keeps_private_keys_private(secure_dir):
    who = credentials(secure_dir)
    assert set(who) == {"sim", "vision-main", "tank", "clumsy", "evaluator"}
    assert len(set(who.values())) == len(who)  # one password each
    for private in ("private/ca-key.pem", "private/router-key.pem", CREDENTIALS, "nodes/tank.json5"):
        assert (secure_dir / private).stat().st_mode & 0o077 == 0, private
    assert (secure_dir / ".gitignore").read_text().splitlines()[-1] == "*"
    with pytest.raises(ConfigError, match="already holds credentials"):
        init_secure(parse_team(TEAM), secure_dir)
    acl = json.loads((secure_dir / "router.json5").read_text().split("\n", 1)[1])["access_control"]
    assert acl["default_permission"] == "deny" and {s["id"] for s in acl["subjects"]} == set(who)


def _session(path) -> zenoh.Session:
    return open_session(ZenohSettings(mode="client", config_file=str(path)))


@pytest.mark.integration
@pytest.mark.slow
def test_a_robot_cannot_drive_another_read_truth_or_publish_the_clock(secure_dir, tmp_path):
    team = parse_team(TEAM)
    keys = Keys(team.name)
    port = free_port()
    endpoint = f"tls/{LOOPBACK}:{port}"
    specs = team.node_specs()
    configs = run_configs(secure_dir, tmp_path / "zenoh", team, specs, endpoint)
    sim_spec = next(s for s in specs if s.name == "sim")
    (tmp_path / "sim.json").write_text(json.dumps(sim_spec.config))
    env = {k: v for k, v in os.environ.items() if k not in ("PROTEGE_ROUTER", "ZENOH_CONFIG")}
    router = subprocess.Popen([sys.executable, "-m", "protege.runtime.router", "--zenoh-config",
                               str(configs["router"])], env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                              text=True)
    sim = None
    sessions: list[zenoh.Session] = []
    try:
        assert router.stdout.readline().startswith("ready")
        # no credentials, a wrong password: refused
        anonymous = client_config(secure_dir, "tank", [endpoint])
        del anonymous["transport"]["auth"]
        wrong = client_config(secure_dir, "tank", [endpoint], password="not-the-password")
        for name, conf in (("anonymous", anonymous), ("wrong", wrong)):
            conf["connect"]["timeout_ms"] = 1500
            with pytest.raises(zenoh.ZError):
                _session(write_json5(tmp_path / f"{name}.json5", conf)).close()
        evaluator, tank = _session(configs["evaluator"]), _session(configs["tank"])
        sessions += [evaluator, tank]
        truths: list[Truth] = []
        tank_truth: list[bytes] = []
        clocks: list[Clock] = []
        evaluator.declare_subscriber(keys.truth("world"), lambda s: truths.append(Truth.decode(s.payload.to_bytes())))
        evaluator.declare_subscriber(keys.clock(), lambda s: clocks.append(Clock.decode(s.payload.to_bytes())))
        tank.declare_subscriber(keys.all_truth(), lambda s: tank_truth.append(s.payload.to_bytes()))
        sim = subprocess.Popen([sys.executable, "-m", "protege.sim.node", "--config", str(tmp_path / "sim.json")],
                               env=dict(env, ZENOH_CONFIG=str(configs["sim"])), cwd=str(ROOT.parent),
                               stdout=open(tmp_path / "sim.log", "wb"), stderr=subprocess.STDOUT)
        assert wait_until(lambda: len(truths) >= 5, 30), (tmp_path / "sim.log").read_text()[-2000:]

        def pose(robot: str) -> tuple[float, float]:
            r = next(r for r in truths[-1].robots if r.id == robot)
            return r.x, r.y

        tank0, clumsy0 = pose("tank"), pose("clumsy")
        own = SimCANAdapter("tank", profile("tank"), session=tank, clock=time.monotonic,
                            params=SimCANParams(team=team.name))
        other = SimCANAdapter("clumsy", profile("wheeled"), session=tank, clock=time.monotonic,
                              params=SimCANParams(team=team.name))
        forged = tank.declare_publisher(keys.clock())
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:  # drive both for 3 s of wall (= sim) time
            for adapter in (own, other):
                if not adapter.status().busy:
                    adapter.execute("forward")
                adapter.poll()
            forged.put(Clock(10 ** 12, 10 ** 12 / 30, 1 / 30).encode())
            time.sleep(0.02)  # the control loop's period, not a wait for a result
        n = len(truths)
        assert wait_until(lambda: len(truths) >= n + 3, 10)
        moved = lambda a, b: math.hypot(a[0] - b[0], a[1] - b[1])  # noqa: E731
        assert moved(pose("tank"), tank0) > 0.05, "tank could not drive itself: the ACL is too tight"
        assert moved(pose("clumsy"), clumsy0) < 0.005, "tank drove clumsy"
        assert tank_truth == [], "tank read truth/**"
        assert clocks and all(c.tick < 10 ** 6 for c in clocks), "tank published the clock"
        own.close()
        other.close()
    finally:
        for s in sessions:
            s.close()
        for proc in (sim, router):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()


@pytest.mark.integration
@pytest.mark.slow
def test_a_robot_can_write_its_own_command_record_and_not_another_robots(secure_dir, tmp_path):
    team = parse_team(TEAM)
    keys = Keys(team.name)
    endpoint = f"tls/{LOOPBACK}:{free_port()}"
    configs = run_configs(secure_dir, tmp_path / "zenoh", team, team.node_specs(), endpoint)
    env = {k: v for k, v in os.environ.items() if k not in ("PROTEGE_ROUTER", "ZENOH_CONFIG")}
    router = subprocess.Popen([sys.executable, "-m", "protege.runtime.router", "--zenoh-config",
                               str(configs["router"])], env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                              text=True)
    sessions: list[zenoh.Session] = []
    try:
        assert router.stdout.readline().startswith("ready")
        evaluator, tank = _session(configs["evaluator"]), _session(configs["tank"])
        sessions += [evaluator, tank]
        heard: list[tuple[str, CommandRecord]] = []
        evaluator.declare_subscriber(keys.all_commands(), lambda s: heard.append(
            (str(s.key_expr), CommandRecord.decode(s.payload.to_bytes()))))
        own = tank.declare_publisher(keys.commands("tank"))
        forged = [tank.declare_publisher(key) for key in (keys.commands("clumsy"), keys.truth("commands"))]
        assert wait_until(lambda: own.matching_status.matching, 10)
        for n in range(3):
            for pub in forged:  # first, so that the own record after it shows it would have arrived by then
                pub.put(CommandRecord("clumsy", "forward", float(n), 0.3).encode())
            own.put(CommandRecord("tank", "forward", float(n), 0.3).encode())
        assert wait_until(lambda: len(heard) >= 3, 10), heard
        assert [(key, r.robot, r.t_start) for key, r in heard] == [(keys.commands("tank"), "tank", float(n))
                                                                   for n in range(3)]
    finally:
        for s in sessions:
            s.close()
        router.terminate()
        try:
            router.wait(10)
        except subprocess.TimeoutExpired:
            router.kill()


@pytest.mark.integration
def test_the_launcher_gives_each_node_its_own_identity(secure_dir, tmp_path):
    import io

    from protege.console.launcher import Launcher
    from protege.console.team import NodeSpec
    from protege.console.tools import nodes

    team = parse_team({**TEAM, "zenoh": {"port": 0, "secure": str(secure_dir)}})
    # a stand-in node under the tank's name: it holds the tank's identity and publishes its heartbeat
    spec = NodeSpec("tank", "support.ticker_node", {"node": "tank", "team": team.name})
    env = {"PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")])}
    launcher = Launcher(team, tmp_path / "run", echo=io.StringIO(), extra_env=env, specs=[spec])
    launcher.start()
    try:
        assert launcher.endpoint.startswith("tls/")
        tank_conf = json.loads((tmp_path / "run" / "zenoh" / "tank.json5").read_text().split("\n", 1)[1])
        assert tank_conf["transport"]["auth"]["usrpwd"]["user"] == "tank"
        evaluator = ZenohSettings(mode="client", config_file=str(tmp_path / "run" / "zenoh" / "evaluator.json5"))
        assert wait_until(lambda: "tank" in nodes(evaluator, f"protege/{team.name}", listen=0.5, out=io.StringIO()),
                          20)
    finally:
        launcher.stop()


def test_the_shipped_secure_router_config_is_the_per_identity_acl_of_the_soccer_team():
    from conftest import TEAMS, ZENOH_CONFIGS

    from protege.console.secure import acl
    from protege.console.team import load_team

    shipped = json.loads("\n".join(l for l in (ZENOH_CONFIGS / "router-secure.json5").read_text().splitlines()
                                   if not l.startswith("//")))
    assert shipped["access_control"] == acl(load_team(TEAMS / "soccer.toml"))
    node = zenoh.Config.from_file(str(ZENOH_CONFIGS / "node-secure.json5"))
    assert json.loads(node.get_json("transport/auth/usrpwd/user")) == "NODE"


def test_protege_secure_init_and_acl_on_the_command_line(secure_dir, tmp_path, capsys):
    from conftest import TEAMS

    from protege.console.cli import main

    assert main(["secure", "init", str(TEAMS / "small.toml"), "--out", str(tmp_path / "s"), "--host", "10.0.0.5"]) == 0
    assert "6 identities" in capsys.readouterr().out
    router_cert = subprocess.run(["openssl", "x509", "-in", str(tmp_path / "s" / "router.pem"), "-noout", "-text"],
                                 capture_output=True, text=True).stdout
    assert "IP Address:10.0.0.5" in router_cert
    node = json.loads((tmp_path / "s" / "nodes" / "tank.json5").read_text().split("\n", 1)[1])
    assert node["connect"]["endpoints"] == [f"tls/10.0.0.5:{DEFAULT_PORT}"]  # a config string: nothing connects
    assert main(["secure", "init", str(TEAMS / "small.toml"), "--out", str(tmp_path / "s")]) == 2  # no overwrite
    assert main(["secure", "acl", str(TEAMS / "small.toml")]) == 0
    assert json.loads(capsys.readouterr().out)["default_permission"] == "deny"

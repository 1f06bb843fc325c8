"""protege spy / hz / nodes against a live node, and the CLI's exit codes."""

import io

import pytest

from protege.console.cli import main as cli_main
from protege.console.tools import describe, hz, nodes, spy

from conftest import TEAMS, wait_until

TICKER_TEAM = "toolstest"  # the conftest ticker fixture's team

pytestmark = pytest.mark.installed  # also run against the wheel (make test-wheel)


@pytest.mark.integration
def test_spy_hz_and_nodes_see_a_live_node(ticker, zenoh_client):
    out = io.StringIO()
    assert wait_until(lambda: "tick" in nodes(zenoh_client, "protege/toolstest", listen=0.5, out=out), 10)
    assert "role=node" in out.getvalue() and "state=running" in out.getvalue()

    out = io.StringIO()
    assert spy(zenoh_client, "protege/toolstest/status/*", count=3, duration=10, out=out) == 3
    lines = out.getvalue().splitlines()
    assert len(lines) == 3 and all(" protege/toolstest/status/tick node_status " in l for l in lines)
    assert "'node': 'tick'" in lines[0]

    out = io.StringIO()
    rates = hz(zenoh_client, "protege/toolstest/status/*", window=1.0, duration=2.5, out=out)
    assert 2.5 < rates["protege/toolstest/status/tick"] < 8.0  # 5 Hz heartbeat
    assert "Hz" in out.getvalue()


def test_describe_never_raises_on_junk():
    assert describe(b"\xc1")[0] == "undecodable"
    assert describe(b"\x93\x01\x02\x03")[0] == "?msgpack"
    kind, fields = describe(b"\x82\xa4kind\xa3new\xa1x\x01")
    assert kind == "?new" and fields == {"x": 1}


def test_check_lists_nodes_and_bad_fields_exit_2(capsys):
    soccer = str(TEAMS / "soccer.toml")
    assert cli_main(["check", soccer]) == 0
    out = capsys.readouterr().out
    assert "vision-main" in out and "imitator" in out and "OK" in out
    assert cli_main(["check", soccer, "--set", "robots.tank.adapter=sim-irr"]) == 2
    err = capsys.readouterr().err
    assert "robots.tank.adapter" in err and "sim-can" in err
    assert cli_main(["check", str(TEAMS / "missing.toml")]) == 2


def test_check_refuses_a_skill_that_cannot_drive_its_body(capsys):
    soccer = str(TEAMS / "soccer.toml")
    assert cli_main(["check", soccer, "--set", "robots.twin.skill=humanoid"]) == 2
    err = capsys.readouterr().err
    assert "robots.twin.skill: 'humanoid' cannot drive a wheeled body" in err and "nothing started" in err
    assert cli_main(["check", soccer, "--set", "robots.humanoid.skill=expert"]) == 0  # the expert drives any body


def test_a_missing_can_device_names_the_fix_and_is_not_restarted():
    import errno

    from protege.hardware.adapter import AdapterUnavailableError, make_adapter
    from protege.hardware.backends.socketcan import SocketCANParams, missing_device_fix
    from protege.hardware.profiles import profile

    for code in (errno.ENODEV, errno.EAFNOSUPPORT):
        fix = missing_device_fix(SocketCANParams(channel="can7"), OSError(code, "x"))
        assert "ip link" in fix and "can7" in fix and 'interface = "virtual"' in fix
    assert missing_device_fix(SocketCANParams(interface="virtual"), OSError(errno.ENODEV, "x")) == ""
    assert missing_device_fix(SocketCANParams(), OSError(errno.EACCES, "x")) == ""
    try:  # on this machine: no can7 (or no SocketCAN at all); either way the fix is named
        adapter = make_adapter("socketcan", "r1", profile("wheeled"), channel="can7")
    except AdapterUnavailableError as exc:
        assert "ip link" in str(exc) and "can7" in str(exc)
    else:  # someone made a can7 here
        adapter.close()


@pytest.mark.integration
def test_a_robot_without_its_can_device_exits_2(router):
    from protege.agents.robot_node import main as robot_main
    from protege.runtime.zconfig import client_settings

    config = {"team": "nocan", "robot": "r1", "body": "wheeled", "adapter": "socketcan",
              "adapter_options": {"channel": "can7"}}
    assert robot_main(config, zenoh_settings=client_settings(router)) == 2  # CONFIG_ERROR_EXIT: not restarted


@pytest.mark.parametrize("argv", [["spy", "--count", "1"], ["hz", "x/**", "--duration", "1"], ["nodes"], ["keys"],
                                  ["show", "sim"], ["record", "--count", "1"], ["model", "--timeout", "0.5"],
                                  ["pub", "protege/x/episode", "episode_event", '{"episode": 1, "event": "start", "t": 0}']])
def test_every_tool_without_a_team_says_so_in_one_line(argv, capsys, unreachable_router):
    assert cli_main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith(": is it running?") and "no team at" in err[-1], err


def test_check_prints_each_robot_after_the_overrides(capsys):
    assert cli_main(["check", str(TEAMS / "soccer.toml"), "--set", "robots.tank.adapter=sim-can",
                     "--set", "robots.clumsy.skill=expert"]) == 0
    lines = {line.split()[1]: line for line in capsys.readouterr().out.splitlines() if line.startswith("robot ")}
    assert "body=tank" in lines["tank"] and "adapter=sim-can" in lines["tank"] and "hat=2" in lines["tank"]
    assert "skill=expert" in lines["clumsy"] and "learns by watching" in lines["imitator"]


def test_a_failed_launch_leaves_runs_latest_alone(tmp_path):
    """runs/latest moves only once a launch's router is up, so the tools keep finding the team that runs."""
    import socket

    from protege.console.launcher import LaunchError, Launcher
    from protege.console.team import load_team

    runs = tmp_path / "runs"
    (runs / "running").mkdir(parents=True)
    (runs / "running" / "endpoint").write_text("tcp/127.0.0.1:1234\n")
    (runs / "latest").symlink_to("running")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        team = load_team(TEAMS / "soccer.toml", [f"zenoh.port={busy.getsockname()[1]}"])
        with pytest.raises(LaunchError, match="in use"):
            Launcher(team, runs / "failed", echo=io.StringIO()).start()
    assert (runs / "latest" / "endpoint").read_text() == "tcp/127.0.0.1:1234\n"


def test_model_without_a_team_says_where_it_looked(tmp_path, monkeypatch, capsys):
    """protege model's no-team line is the other tools': the endpoint and the rule that chose it."""
    import zenoh

    import protege.console.model as imitator_node

    def no_router(args) -> int:
        raise zenoh.ZError("Unable to connect")  # what open_session raises when nothing listens there

    monkeypatch.setattr(imitator_node, "model_command", no_router)
    monkeypatch.delenv("PROTEGE_ROUTER", raising=False)
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "latest").mkdir(parents=True)
    (tmp_path / "runs" / "latest" / "endpoint").write_text("tcp/127.0.0.1:1234\n")
    assert cli_main(["model"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "protege model: no team at tcp/127.0.0.1:1234, found in runs/latest/endpoint: is it running?"


def test_model_printout_counts_right_and_says_what_the_main_model_holds():
    from protege.console.model import format_model
    from protege.runtime.messages import ImitatorModel, ModelItem, ModelTable

    item = ModelItem(name="b1", primitives=["forward", "turn_left"], repeat=False, permanency=0.4, permanent=False,
                     candidate=False, source="tank", uses=0, usefulness=0.0)
    m = ImitatorModel(t=3.0, imitator="imitator", mode="observe", repertoire="learned", learning=True,
                      primitives=["forward", "turn_left"], episodes_played=1,
                      models=[ModelTable("main", 2), ModelTable("tank", 3, [item])])
    text = format_model(m)
    assert "repertoire mode learned, 0 behaviours yet" in text and "1 episode played" in text
    assert "model main: 2x2 matrix, 0 behaviours\n" in text + "\n" and "model tank: 3x3 matrix, 1 behaviour\n" in text
    assert "1 behaviours" not in text and "1 episodes" not in text
    m.models[0].items.append(item)
    m.episodes_played = 2
    assert "repertoire mode learned, 1 behaviour, " in format_model(m) and "2 episodes played" in format_model(m)


def test_every_flag_of_every_subcommand_says_what_it_does():
    from protege.console.cli import build_parser

    parser = build_parser()
    (sub,) = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    bare = {f"{name} {a.option_strings[0] if a.option_strings else a.dest}"
            for name, p in sub.choices.items() for a in p._actions if not a.help and a.dest != "help"}
    assert not bare, f"flags without help text: {sorted(bare)}"


def test_hz_defaults_to_the_teams_keys_as_spy_does(monkeypatch, capsys):
    import protege.console.tools as tools

    asked = []
    monkeypatch.setattr(tools, "hz", lambda settings, keyexpr, **kw: asked.append(keyexpr) or {})
    assert cli_main(["hz", "--team", "zz", "--router", "tcp/127.0.0.1:9"]) == 0
    assert cli_main(["hz", "--team", "zz", "--camera", "--router", "tcp/127.0.0.1:9"]) == 0
    assert cli_main(["hz", "protege/zz/clock", "--router", "tcp/127.0.0.1:9"]) == 0
    assert asked == [tools.team_keyexprs("protege/zz"), ["protege/zz/**"], "protege/zz/clock"]

"""protege keys / show / pub against a live node: who publishes and subscribes (the router's admin space,
named by the nodes' pids), a node's counters and keys, and a published message checked against its kind."""

import io
import json
import subprocess
import sys
import threading

import pytest

from protege.runtime.cli import main as cli_main
from protege.runtime.messages import EpisodeEvent
from protege.runtime.tools import PubError, build_message, keys, pub, show
from protege.runtime.zconfig import open_session

from conftest import node_env, stop_process, wait_until


@pytest.fixture
def ticker(router_endpoint, tmp_path):
    config = tmp_path / "ticker.json"
    config.write_text('{"node": "tick", "team": "keystest"}')
    proc = subprocess.Popen([sys.executable, "-m", "support.ticker_node", "--config", str(config)],
                            env=node_env(router_endpoint), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    yield proc
    stop_process(proc)


@pytest.mark.integration
def test_keys_and_show_name_the_node_behind_each_key(ticker, zenoh_client, tmp_path):
    def listed() -> bool:
        table = keys(zenoh_client, "protege/keystest", listen=0.6, out=io.StringIO())
        row = table.get("protege/keystest/status/tick")
        return row is not None and row["kind"] == "node_status" and row["publishers"] == ["tick"]
    assert wait_until(listed, 20)

    out = io.StringIO()
    (tmp_path / "tick.json").write_text('{"node": "tick", "answer": 42}')
    info = show(zenoh_client, "protege/keystest", "tick", listen=0.6, config_dir=str(tmp_path), out=out)
    assert info is not None and info["pid"] == ticker.pid and info["state"] == "running"
    assert "protege/keystest/status/tick" in info["publishes"]
    assert any(k.startswith("sent/") for k in info["counters"])
    assert info["config"]["answer"] == 42 and "config (" in out.getvalue()
    out = io.StringIO()
    assert show(zenoh_client, "protege/keystest", "nobody", listen=0.3, out=out) is None
    assert "no node 'nobody'" in out.getvalue() and "tick" in out.getvalue()


def test_pub_checks_the_message_against_its_kind():
    with pytest.raises(PubError, match=r"episode_event\.\w+: missing"):
        build_message("episode_event", "{}")
    with pytest.raises(PubError, match=r"robot_pose\.x: expected a number"):
        build_message("robot_pose", '{"robot": "a", "seq": 1, "t_capture": 0, "x": "left", "y": 0, "theta": 0, '
                                    '"confidence": 1}')
    with pytest.raises(PubError, match=r"robot_pose\.colour: no such field"):
        build_message("robot_pose", '{"colour": 1}')
    with pytest.raises(PubError, match="unknown kind 'posee'"):
        build_message("posee", "{}")
    packet = build_message("ir_packet", '{"robot": "tank", "t_sent": 1.0, "sender": "me", "data": "c1f0"}')
    assert packet.data == b"\xc1\xf0"


def test_pub_on_the_command_line_exits_2_naming_the_field(capsys):
    assert cli_main(["pub", "protege/x/episode", "robot_pose", '{"x": 1}', "--router", "tcp/127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert "robot_pose." in err and "missing" in err and "Traceback" not in err


@pytest.mark.integration
def test_pub_delivers_a_typed_sample(zenoh_client):
    message = build_message("episode_event", _episode_json())
    heard: list[tuple[str, bytes]] = []
    got = threading.Event()

    def on_sample(sample) -> None:
        heard.append((str(sample.encoding), sample.payload.to_bytes()))
        got.set()

    with open_session(zenoh_client) as session:
        sub = session.declare_subscriber("protege/pubtest/episode", on_sample)
        stop = threading.Event()
        sender = threading.Thread(target=lambda: pub(zenoh_client, "protege/pubtest/episode", message, count=1000,
                                                     rate=20, stop=stop))
        sender.start()
        try:
            assert got.wait(20)
        finally:
            stop.set()
            sender.join(timeout=10)
        sub.undeclare()
    encoding, payload = heard[0]
    assert encoding == EpisodeEvent.zenoh_encoding() and EpisodeEvent.decode(payload) == message


def _episode_json() -> str:
    import dataclasses
    import typing

    values = {int: 3, float: 1.5, str: "goal", bool: False}
    hints = typing.get_type_hints(EpisodeEvent)
    required = {f.name: values.get(hints[f.name], []) for f in dataclasses.fields(EpisodeEvent)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    return json.dumps(required)


@pytest.mark.source_tree
def test_the_readme_pub_example_answers_what_it_says(capsys):
    import re
    import shlex

    from conftest import PACKAGE

    text = " ".join((PACKAGE / "README.md").read_text().split())
    m = re.search(r"`protege pub ([^`]+)` answers `([^`]+)` and exits 2", text)
    assert m, "the README's pub example"
    assert cli_main(["pub", *shlex.split(m.group(1)), "--router", "tcp/127.0.0.1:9"]) == 2
    assert m.group(2) in capsys.readouterr().err

"""protege keys / show / pub against a live node: who publishes and subscribes (the router's admin space,
named by the nodes' pids), a node's counters and keys, and a published message checked against its kind."""

import io
import json
import threading

import pytest

from protege.console.cli import main as cli_main
from protege.runtime.messages import EpisodeEvent
from protege.console.tools import PubError, build_message, check_key, keys, pub, show
from protege.runtime.zconfig import open_session

from conftest import wait_until

TICKER_TEAM = "keystest"  # the conftest ticker fixture's team


@pytest.mark.integration
def test_keys_and_show_name_the_node_behind_each_key(ticker, zenoh_client, tmp_path):
    def listed() -> bool:
        table = keys(zenoh_client, "protege/keystest", listen=0.6, out=io.StringIO())
        row = table.get("protege/keystest/status/tick")
        return row is not None and row["kind"] == "node_status" and row["publishers"] == ["tick"]
    assert wait_until(listed, 20)
    out = io.StringIO()
    keys(zenoh_client, "protege/keystest", listen=0.6, out=out)
    assert "Hz (wall)" in out.getvalue().splitlines()[0]  # no sim clock there: wall-time rates, and it says so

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


@pytest.mark.integration
def test_keys_gives_sim_time_rates_and_says_a_camera_key_is_not_sampled(router):
    """Under a sim clock running 25x the wall clock, a pose a tick is 10 Hz of sim time; the column says so,
    and the camera frame key (declared, not pulled) says why it has no rate."""
    from protege.runtime.messages import CameraFrame, Clock, RobotPose
    from protege.runtime.zconfig import client_settings

    settings = client_settings(router)
    stop = threading.Event()

    def publish() -> None:
        with open_session(settings) as session:
            frames = session.declare_publisher("protege/keyhz/camera/main/frame")
            tick = 0
            while not stop.is_set():
                tick += 1
                session.put("protege/keyhz/clock", Clock(tick=tick, t=tick * 0.1, dt=0.1).encode())
                session.put("protege/keyhz/robot/a/pose", RobotPose(robot="a", seq=tick, t_capture=tick * 0.1, x=0.0,
                                                                    y=0.0, theta=0.0, confidence=1.0).encode())
                frames.put(CameraFrame(seq=tick, t_capture=tick * 0.1, camera="main", width=1, height=1,
                                       format="gray8", data=b"\x00").encode())
                stop.wait(0.004)
            frames.undeclare()

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    try:
        seen: list[str] = []

        def listed() -> bool:
            out = io.StringIO()
            table = keys(settings, "protege/keyhz", listen=0.6, out=out)
            seen.append(out.getvalue())
            pose, frame = table.get("protege/keyhz/robot/a/pose"), table.get("protege/keyhz/camera/main/frame")
            return (pose is not None and pose["base"] == "sim" and pose["hz"] is not None and 8 < pose["hz"] < 12
                    and frame is not None and not frame["sampled"])
        assert wait_until(listed, 30), seen[-1:]
        text = seen[-1]
        assert "Hz (sim)" in text.splitlines()[0] and "(rates over" in text
        frame_row = next(line for line in text.splitlines() if line.startswith("protege/keyhz/camera/main/frame"))
        assert "(camera, not sampled: --camera)" in frame_row and "camera_frame" in frame_row
    finally:
        stop.set()
        publisher.join(timeout=10)


def test_pub_checks_the_message_against_its_kind():
    with pytest.raises(PubError, match=r"episode_event\.\w+: missing"):
        build_message("episode_event", "{}")
    with pytest.raises(PubError, match=r"robot_pose\.x: expected a number"):
        build_message("robot_pose", '{"robot": "a", "seq": 1, "t_capture": 0, "x": "left", "y": 0, "theta": 0, '
                                    '"confidence": 1}')
    with pytest.raises(PubError, match=r"robot_pose\.colour: no such field"):
        build_message("robot_pose", '{"colour": 1}')
    with pytest.raises(PubError, match="unknown kind 'posee'; did you mean 'robot_pose'"):
        build_message("posee", "{}")
    packet = build_message("ir_packet", '{"robot": "tank", "t_sent": 1.0, "sender": "me", "data": "c1f0"}')
    assert packet.data == b"\xc1\xf0"


def test_pub_on_the_command_line_exits_2_naming_the_field(capsys):
    assert cli_main(["pub", "protege/x/robot/a/pose", "robot_pose", '{"x": 1}', "--router", "tcp/127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert "robot_pose." in err and "missing" in err and "Traceback" not in err


def test_pub_refuses_a_key_that_carries_another_kind_before_connecting(capsys):
    ack = '{"node": "tank", "tick": 1}'  # a valid ack: only the key is wrong
    assert cli_main(["pub", "protege/soccer/robot/tank/pose", "ack", ack, "--router", "tcp/127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert "protege/soccer/robot/tank/pose carries robot_pose" in err and "ack goes on ack/*" in err
    assert "connecting" not in err and "Traceback" not in err  # refused before any zenoh session
    # the kind's key check comes before its fields: fields of another kind are not the news
    assert cli_main(["pub", "protege/soccer/episode", "robot_pose", '{"x": 1}', "--router", "tcp/127.0.0.1:9"]) == 2
    assert "carries episode_event" in capsys.readouterr().err
    assert cli_main(["pub", "protege/soccer/alive/sim", "ack", ack, "--router", "tcp/127.0.0.1:9"]) == 2
    assert "liveliness token" in capsys.readouterr().err


def test_pub_key_checks_follow_the_protocols_keys():
    assert check_key("protege/soccer/robot/tank/pose", "robot_pose") == ""
    assert check_key("protege/other/imitator/im-1/lp", "learning_preference") == ""
    assert check_key("protege/soccer/truth/commands/tank", "command_record") == ""
    with pytest.raises(PubError, match=r"carries truth \(truth/world"):
        check_key("protege/soccer/truth/world", "command_record")
    with pytest.raises(PubError, match="no wildcards"):
        check_key("protege/soccer/robot/*/pose", "robot_pose")
    # a key the protocol does not know may be published, with a note; so may a robot name no key can hold
    assert "not a key of the protocol" in check_key("protege/soccer/mine/thing", "ack")
    assert "not a key of the protocol" in check_key("protege/soccer/robot/Tank/pose", "ack")
    assert "not a key of the protocol" in check_key("elsewhere", "ack")


def test_a_mistyped_kind_gets_a_did_you_mean(capsys):
    with pytest.raises(PubError, match=r"unknown kind 'akc'; did you mean 'ack'\?"):
        build_message("akc", "{}")
    with pytest.raises(PubError, match=r"unknown kind 'zzzz' \(known: ack, "):
        build_message("zzzz", "{}")
    assert cli_main(["pub", "protege/soccer/ack/tank", "akc", "{}", "--router", "tcp/127.0.0.1:9"]) == 2
    assert "did you mean 'ack'?" in capsys.readouterr().err


def test_an_unknown_key_is_published_with_a_note(capsys, unreachable_router):
    assert cli_main(["pub", "protege/soccer/mine/thing", "ack", '{"node": "a", "tick": 1}']) == 1  # no router
    err = capsys.readouterr().err.splitlines()
    assert err[0] == ("protege pub: protege/soccer/mine/thing is not a key of the protocol (docs/protocol.md, "
                      "Keys): published as given")
    assert err[-1].endswith("is it running?")  # it went on to publish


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
def test_the_docs_pub_example_answers_what_it_says(capsys):
    import re
    import shlex

    from conftest import PACKAGE

    text = " ".join((PACKAGE / "docs" / "watching.md").read_text().split())
    m = re.search(r"`protege pub ([^`]+)` answers `([^`]+)` and exits 2", text)
    assert m, "docs/watching.md's pub example"
    assert cli_main(["pub", *shlex.split(m.group(1)), "--router", "tcp/127.0.0.1:9"]) == 2
    assert m.group(2) in capsys.readouterr().err

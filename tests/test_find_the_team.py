"""Every tool finds the whole team (its router and its name) from the run folder, also when `--run-dir` put it
elsewhere: docs/foxglove.md's watch commands work as written on deploy/teams/small.toml; with no team a tool says so
in one line and exits 1 at once, never trying a port of its own; an invalid key expression is said as such."""

from __future__ import annotations

import json
import re
import socket
import time

import pytest

from protege.console.cli import main as cli_main
from protege.console.tools import KeyExprError, PubError, check_bounds, resolve_keyexpr
from protege.runtime.geometry import DEFAULT_FIELD
from protege.runtime.messages import RobotPose
from protege.runtime.zconfig import ANY_TEAM, DEFAULT_PORT, TeamChoice

from conftest import PACKAGE, wait_until
from test_readme_commands import _Shell, blocks, checkout, commands  # noqa: F401 - checkout is a fixture

FOXGLOVE_DOC = PACKAGE / "docs" / "foxglove.md"
LAUNCH = "protege launch deploy/teams/small.toml"
#: Appended to the launch in the test, and why: 2 shared cores (the sim, the vision server and the tank carry every
#: kind of traffic these commands show; the sim clock lets them run without the rest), episodes that never end, and
#: the run folder away from runs/, as --run-dir puts it.
LAUNCH_EXTRAS = ("--run-dir elsewhere/run --only sim,vision-main,tank --set clock.mode=sim --set clock.join_timeout=1 "
                 "--set episodes.count=0 --set 'sim.episode_robots=[\"tank\"]'")
#: Watchers (stopped with Ctrl-C once their output shows this), then commands that end by themselves.
WATCHERS = {
    "protege spy": r"protege/small/clock clock ",
    "protege spy 'robot/*/pose'": r"protege/small/robot/tank/pose robot_pose .*'x': ",
    "protege hz": r"^protege/small/clock +[0-9.]+ +0\.0[0-9]+ ",
    "python -m can.logger -i protege -c imitator": r"ID: *0*[0-9a-f]+",
}
FINITE = {
    "protege nodes": r"^sim .*state=running",
    "protege keys": r"^protege/small/clock +clock +[0-9.]+  sim -> ",
    "protege show sim": r"^  resolved config \(runs/latest/config/sim\.json",
    "protege foxglove --snapshot runs/team.mcap -o runs/scene.png": r"scene in runs/scene\.png",
}
RECORDERS = {"protege record -o runs/team.mcap --camera jpeg": (r"record: [1-9]\d* messages on \d+ keys so far",
                                                                r"^protege record: [1-9]\d* messages on \d+ keys in")}
FOUND = "(the newest run's, from runs/latest/endpoint); team small (from runs/latest/team)"


def watch_commands() -> list[str]:
    """The commands of docs/foxglove.md's "Finding the team" block."""
    text = FOXGLOVE_DOC.read_text()
    section = text[text.index("## Finding the team"):]
    return commands(blocks(section, "sh")[0])


@pytest.mark.source_tree
def test_every_watch_command_is_known_to_this_test():
    found = watch_commands()
    assert found[0] == LAUNCH and set(found[1:]) == set(WATCHERS) | set(FINITE) | set(RECORDERS)


@pytest.mark.integration
@pytest.mark.source_tree
def test_the_watch_commands_work_as_written_on_small_toml_with_run_dir(checkout, tmp_path):
    launch = _Shell(checkout, f"{LAUNCH} {LAUNCH_EXTRAS}")
    try:
        assert wait_until(lambda: (checkout / "runs" / "latest" / "endpoint").is_file(), 60), launch.text()
        assert (checkout / "runs" / "latest").resolve() == (checkout / "elsewhere" / "run").resolve()
        for command in watch_commands()[1:]:
            shell = _Shell(checkout, command)
            try:
                if command in RECORDERS:
                    progress, summary = RECORDERS[command]
                    assert wait_until(lambda: shell.shows(progress, err=True) or shell.proc.poll() is not None, 90)
                    code, pattern = shell.interrupt(), summary
                elif command in FINITE:
                    shell.proc.wait(timeout=90)
                    code, pattern = shell.interrupt(), FINITE[command]
                else:
                    pattern = WATCHERS[command]
                    assert wait_until(lambda: shell.shows(pattern) or shell.shows(pattern, err=True)
                                      or shell.proc.poll() is not None, 90)
                    code = shell.interrupt()
            finally:
                shell.interrupt()
            assert shell.shows(pattern) or shell.shows(pattern, err=True), f"{command}:\n{shell.text()[-3000:]}"
            if command.startswith("protege ") and "--snapshot" not in command:
                assert code in (0, 130) and any(FOUND in line for line in shell.err), shell.text()[-2000:]
            assert "Traceback" not in "".join(shell.err) or command.startswith("python "), shell.text()[-3000:]
        # from any other directory, the one line the launcher printed finds the team
        export = re.search(r"export (PROTEGE_RUN=\S+)", launch.text())
        assert export, launch.text()[-2000:]
        (tmp_path / ".venv").symlink_to(checkout / ".venv")  # the same install, in a directory with no runs/
        other = _Shell(tmp_path, f"env {export.group(1)} protege nodes")
        assert other.finish(60) == 0 and other.shows(r"^tank .*state=running"), other.text()
        other.interrupt()
        assert any("PROTEGE_RUN" in line and "team small" in line for line in other.err), other.text()
    finally:
        assert launch.interrupt(60) in (0, 130), launch.text()[-3000:]


@pytest.fixture
def nowhere(monkeypatch, tmp_path):
    """A directory with no run folder and an environment that names no router, team or run."""
    monkeypatch.chdir(tmp_path)
    for name in ("PROTEGE_ROUTER", "PROTEGE_TEAM", "PROTEGE_RUN", "ZENOH_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    return tmp_path


TOOLS = [["spy"], ["hz"], ["nodes"], ["keys"], ["show", "sim"], ["record", "--count", "1"], ["model"], ["view"],
         ["foxglove", "--port", "0"], ["replay", "REC"],
         ["pub", "protege/x/episode", "episode_event", '{"episode": 1, "event": "start", "t": 0}']]


def _recording(path) -> str:
    from protege.console.record import _McapSink, RecordParams

    from protege.runtime.messages import Clock

    with open(path, "wb") as f:
        sink = _McapSink(f, RecordParams(), {"team": "x"})
        sink.add("protege/x/clock", Clock.zenoh_encoding(), Clock(tick=1, t=0.1, dt=0.1).encode())
        sink.finish()
    return str(path)


@pytest.mark.parametrize("argv", TOOLS, ids=lambda argv: argv[0])
def test_no_team_anywhere_is_one_line_and_exit_1_at_once(argv, nowhere, capsys):
    argv = [_recording(nowhere / "r.mcap") if a == "REC" else a for a in argv]
    t0 = time.monotonic()
    assert cli_main(argv) == 1
    assert time.monotonic() - t0 < 2.0
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"protege {argv[0]}: no team found: no --router, $PROTEGE_ROUTER unset, "
                              "no runs/latest/endpoint"), err
    assert str(DEFAULT_PORT) not in "\n".join(err) and "Traceback" not in "\n".join(err)


@pytest.mark.parametrize("argv", TOOLS[:7] + TOOLS[8:9], ids=lambda argv: argv[0])
def test_a_run_that_ended_is_said_in_one_line_at_once(argv, nowhere, capsys):
    """runs/latest of a launch that ended: its port refuses at once, and the line says how the run ended."""
    hold = socket.socket()  # bound, never listening: refuses connections, and no one else can take it
    hold.bind(("127.0.0.1", 0))
    port = hold.getsockname()[1]
    try:
        run = nowhere / "runs" / "small-1"
        run.mkdir(parents=True)
        (run / "endpoint").write_text(f"tcp/127.0.0.1:{port}\n")
        (run / "team").write_text("small\n")
        (run / "summary.json").write_text(json.dumps({"reason": "sim finished the run", "ended_at": "12:00"}))
        (nowhere / "runs" / "latest").symlink_to("small-1")
        t0 = time.monotonic()
        assert cli_main(argv) == 1
        assert time.monotonic() - t0 < 2.0
    finally:
        hold.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"protege {argv[0]}: no team at tcp/127.0.0.1:{port}, found in "
                       "runs/latest/endpoint (that run ended: sim finished the run at 12:00): is it running?"), err
    assert any("team small (from runs/latest/team)" in line for line in err), err


@pytest.mark.parametrize("argv", [["spy", "protege//x"], ["hz", "robot//pose"], ["record", "protege/x/"],
                                  ["pub", "protege/**/**", "clock", "{}"]])
def test_an_invalid_key_expression_is_said_as_such_not_as_no_team(argv, nowhere, capsys):
    assert cli_main([*argv, "--router", "tcp/127.0.0.1:9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "invalid key expression" in err[-1] and "no team" not in err[-1], err


def test_key_expressions_are_under_the_team_unless_absolute():
    small = TeamChoice("small", "run")
    assert resolve_keyexpr("robot/*/pose", small) == "protege/small/robot/*/pose"
    assert resolve_keyexpr("protege/soccer/clock", small) == "protege/soccer/clock"
    assert resolve_keyexpr("/probe/ready", small) == "probe/ready"
    assert resolve_keyexpr("**", TeamChoice(ANY_TEAM, "any")) == "protege/*/**"
    with pytest.raises(KeyExprError, match="empty chunks"):
        resolve_keyexpr("robot//pose", small)


def test_pub_refuses_what_every_node_refuses(nowhere, capsys):
    pose = '{"robot": "a", "seq": 1, "t_capture": 0.0, "x": 0.1, "y": 0.2, "theta": 0.0, "confidence": %s}'
    assert cli_main(["pub", "protege/x/robot/a/pose", "robot_pose", pose % "9"]) == 2  # before any connection
    err = capsys.readouterr().err
    assert "every node would refuse it (out_of_range: a confidence outside 0..1" in err, err
    assert cli_main(["pub", "protege/x/robot/a/pose", "robot_pose", pose % "NaN"]) == 2
    assert "not_finite" in capsys.readouterr().err
    far = RobotPose(robot="a", seq=1, t_capture=0.0, x=40.0, y=0.0, theta=0.0, confidence=0.5)
    with pytest.raises(PubError, match="out_of_field"):
        check_bounds(far, DEFAULT_FIELD)  # outside the team's field
    check_bounds(RobotPose(robot="a", seq=1, t_capture=0.0, x=0.4, y=0.0, theta=0.0, confidence=0.5), DEFAULT_FIELD)

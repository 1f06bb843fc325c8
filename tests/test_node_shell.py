"""The shell every launched node shares: config files, the --config CLI, the open()/now() lifecycle."""

import json
import time

import pytest

from protege.runtime.config import ConfigError, check_fields, read_config_file
from protege.runtime.keys import Keys
from protege.console.launcher import CONFIG_ERROR_EXIT
from protege.runtime.node import Node, run_node_cli
from protege.agents.robot_node import RobotConfig


def test_config_files_are_read_by_suffix_and_errors_name_the_file(tmp_path):
    (tmp_path / "a.json").write_text('{"team": "demo", "n": 3}')
    (tmp_path / "a.toml").write_text('team = "demo"\n[vision]\ncamera = "side"\n')
    assert read_config_file(tmp_path / "a.json") == {"team": "demo", "n": 3}
    assert read_config_file(tmp_path / "a.toml") == {"team": "demo", "vision": {"camera": "side"}}
    cases = [("missing.json", None, "no such config file"), ("bad.json", "{nope", "not valid JSON"),
             ("bad.toml", "team = [", "not valid TOML"), ("list.json", "[1, 2]", "expected a JSON object")]
    for name, text, message in cases:
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        with pytest.raises(ConfigError, match=message) as info:
            read_config_file(path)
        assert info.value.path == str(path)
    with pytest.raises(ConfigError, match="cannot read"):
        read_config_file(tmp_path)  # a directory


def test_check_fields_names_the_unknown_or_missing_field():
    with pytest.raises(ConfigError, match=r"colour: unknown field of the robot config \(allowed: .*skill"):
        check_fields({"team": "t", "colour": 1}, RobotConfig, what="robot")
    with pytest.raises(ConfigError, match="body: missing"):
        check_fields({"team": "t", "robot": "r", "hat": 2}, RobotConfig, ignored=("hat",),
                     required=("team", "robot", "body"))
    with pytest.raises(ConfigError, match="expected a JSON object, got list"):
        check_fields([], RobotConfig)


def test_node_cli_runs_a_good_config_and_exits_config_error_on_a_bad_one(tmp_path, capsys):
    good, bad = tmp_path / "good.json", tmp_path / "bad.json"
    good.write_text(json.dumps({"n": 4}))
    bad.write_text("{")
    seen = []

    def run(config, args):
        seen.append((config, args.verbose))
        return 7

    def extra(parser):
        parser.add_argument("--verbose", action="store_true")

    assert run_node_cli("x", "test", read_config_file, run, ["--config", str(good), "--verbose"],
                        what="thing", extra_args=extra) == 7
    assert seen == [({"n": 4}, True)]
    assert run_node_cli("x", "test", read_config_file, run, ["--config", str(bad)], what="thing") == CONFIG_ERROR_EXIT
    err = capsys.readouterr().err
    assert f"thing config {bad}: not valid JSON" in err
    assert len(seen) == 1  # a bad config never reaches run()
    with pytest.raises(SystemExit):
        run_node_cli("x", "test", read_config_file, run, [])  # --config is required


class _Clock:
    def now(self) -> float:
        return 12.5


class _Participant:
    clock = _Clock()


class _FailingOpen(Node):
    def open(self) -> None:
        self.opened = True
        self.close_on_exit(self._closed, "the test wire")
        raise RuntimeError("no wire")

    def _closed(self) -> None:
        self.closed = True
        raise OSError("already gone")  # a failing close must not stop the shutdown


@pytest.mark.integration
def test_a_failing_open_closes_the_node_and_now_follows_the_participant(zenoh_client):
    node = _FailingOpen("failing", keys=Keys("shell"), zenoh_settings=zenoh_client)
    with pytest.raises(RuntimeError, match="no wire"):
        with node:
            pass
    assert node.opened and node.closed
    assert node._session is None and node.state == "stopping"
    assert abs(node.now() - time.time()) < 5.0  # wall time without a participant
    node.participant = _Participant()
    assert node.now() == 12.5


def test_a_stuck_teardown_exits_with_the_status_the_nodes_work_ended_with():
    from protege.runtime.node import _exit_status

    assert _exit_status(None, 0) == 0 and _exit_status(None, 2) == 2  # the node's own exit_code
    assert _exit_status(SystemExit(3), 0) == 3 and _exit_status(SystemExit(None), 1) == 0
    assert _exit_status(SystemExit("bye"), 0) == 1 and _exit_status(ValueError("x"), 0) == 1

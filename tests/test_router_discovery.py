"""One way to find the router: explicit argument > PROTEGE_ROUTER > newest run's endpoint file > loopback on
runtime/zconfig.DEFAULT_PORT. No test here connects to anything."""

from __future__ import annotations

import pytest

from protege.console.cli import main as cli_main
from protege.runtime.zconfig import (
    ANY_TEAM, DEFAULT_PORT, NoTeamError, ZenohSettings, client_settings_for, find_router, find_team,
)

pytestmark = pytest.mark.installed  # also run against the wheel (make test-wheel)


def test_the_order_and_what_each_rule_says(tmp_path):
    run = tmp_path / "runs" / "small-1"
    run.mkdir(parents=True)
    (run / "endpoint").write_text("tcp/127.0.0.1:2002\n")
    (run / "team").write_text("small\n")
    latest = tmp_path / "runs" / "latest"
    latest.symlink_to("small-1")
    env = {"PROTEGE_ROUTER": "tcp/127.0.0.1:2001"}

    choice = find_router("tcp/127.0.0.1:2000", env=env, latest=latest)
    assert (choice.endpoint, choice.source) == ("tcp/127.0.0.1:2000", "argument")
    choice = find_router(None, env=env, latest=latest)
    assert (choice.endpoint, choice.source) == ("tcp/127.0.0.1:2001", "environment")
    assert "PROTEGE_ROUTER" in choice.describe()
    choice = find_router(None, env={}, latest=latest)
    assert (choice.endpoint, choice.source) == ("tcp/127.0.0.1:2002", "run")
    assert f"{latest}/endpoint" in choice.describe() and choice.run.team == "small"
    # the team comes from the same folder, unless given
    assert find_team(None, env={}, latest=latest).describe() == f"team small (from {latest}/team)"
    assert find_team("big", env={"PROTEGE_TEAM": "mid"}, latest=latest).name == "big"
    assert find_team(None, env={"PROTEGE_TEAM": "mid"}, latest=latest).name == "mid"
    # $PROTEGE_RUN names a run folder anywhere: it wins over runs/latest
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "endpoint").write_text("tcp/127.0.0.1:2003\n")
    (other / "team").write_text("far\n")
    choice = find_router(None, env={"PROTEGE_RUN": str(other)}, latest=latest)
    assert choice.endpoint == "tcp/127.0.0.1:2003" and "$PROTEGE_RUN" in choice.describe()
    assert find_team(None, env={"PROTEGE_RUN": str(other)}, latest=latest).name == "far"
    # nothing anywhere: no team, said in one line; never a guessed port
    (run / "endpoint").write_text("  \n")  # an empty file is no endpoint
    with pytest.raises(NoTeamError) as no_team:
        find_router(None, env={"PROTEGE_ROUTER": ""}, latest=latest)
    assert "no team found" in str(no_team.value) and str(DEFAULT_PORT) not in str(no_team.value)
    assert "\n" not in str(no_team.value)
    assert find_team(None, env={}, latest=latest).name == ANY_TEAM  # every team on the router given


def test_every_client_uses_it(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    monkeypatch.setenv("PROTEGE_ROUTER", "tcp/127.0.0.1:2101")
    for settings in (ZenohSettings.from_env(), client_settings_for()):
        assert settings.connect == ["tcp/127.0.0.1:2101"] and "PROTEGE_ROUTER" in settings.where()
    monkeypatch.delenv("PROTEGE_ROUTER")
    (tmp_path / "runs" / "latest").mkdir(parents=True)
    (tmp_path / "runs" / "latest" / "endpoint").write_text("tcp/127.0.0.1:2102\n")
    assert ZenohSettings.from_env().connect == ["tcp/127.0.0.1:2102"]
    # an explicit router beats the rest; a config file replaces the defaults when nothing explicit is given
    assert client_settings_for("tcp/127.0.0.1:2103").connect == ["tcp/127.0.0.1:2103"]
    monkeypatch.setenv("ZENOH_CONFIG", str(tmp_path / "z.json5"))
    assert client_settings_for().config_file == str(tmp_path / "z.json5")
    assert client_settings_for("tcp/127.0.0.1:2103").config_file is None


def test_a_tool_says_where_it_connects(unreachable_router, monkeypatch, capsys):
    monkeypatch.delenv("ZENOH_CONFIG")
    monkeypatch.setenv("PROTEGE_ROUTER", unreachable_router)
    assert cli_main(["nodes", "--team", "nobody"]) == 1
    err = capsys.readouterr().err
    assert f"connecting to {unreachable_router} (from $PROTEGE_ROUTER)" in err
    assert f"no team at {unreachable_router}, found in $PROTEGE_ROUTER: is it running?" in err  # one line
    assert "Traceback" not in err

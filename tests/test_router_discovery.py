"""One way to find the router: explicit argument > PROTEGE_ROUTER > newest run's endpoint file > loopback:7447."""

from __future__ import annotations

import pytest

from protege.console.cli import main as cli_main
from protege.runtime.zconfig import ZenohSettings, client_settings_for, find_router

pytestmark = pytest.mark.installed  # also run against the wheel (make test-wheel)


def test_the_order_and_what_each_rule_says(tmp_path):
    latest = tmp_path / "runs" / "latest" / "endpoint"
    env = {"PROTEGE_ROUTER": "tcp/127.0.0.1:2001"}
    latest.parent.mkdir(parents=True)
    latest.write_text("tcp/127.0.0.1:2002\n")

    choice = find_router("tcp/127.0.0.1:2000", env=env, latest_file=latest)
    assert (choice.endpoint, choice.source) == ("tcp/127.0.0.1:2000", "argument")
    choice = find_router(None, env=env, latest_file=latest)
    assert (choice.endpoint, choice.source) == ("tcp/127.0.0.1:2001", "environment")
    assert "PROTEGE_ROUTER" in choice.describe()
    choice = find_router(None, env={}, latest_file=latest)
    assert (choice.endpoint, choice.source) == ("tcp/127.0.0.1:2002", "latest-run")
    assert str(latest) in choice.describe()
    latest.write_text("  \n")  # an empty file is no endpoint
    choice = find_router(None, env={"PROTEGE_ROUTER": ""}, latest_file=latest)
    assert (choice.endpoint, choice.source) == ("tcp/127.0.0.1:7447", "default")
    assert "the default" in choice.describe()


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

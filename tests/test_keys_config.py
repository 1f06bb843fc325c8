import json

import pytest

from protege.runtime.keys import KeyNameError, Keys
from protege.runtime.zconfig import ZenohConfigError, ZenohSettings, build_config, client_settings, router_settings


def test_key_schema():
    k = Keys("soccer")
    assert k.clock() == "protege/soccer/clock"
    assert k.pose("tank") == "protege/soccer/robot/tank/pose"
    assert k.detections("main") == "protege/soccer/vision/main/detections"
    assert k.alive("sim") == "protege/soccer/alive/sim"
    assert k.truth() == "protege/soccer/truth/world"
    assert k.all_truth() == "protege/soccer/truth/**"
    assert k.node_of(k.ack("vision-main")) == "vision-main"


@pytest.mark.parametrize("bad", ["", "Tank", "a/b", "a*", "**", "-x", "a b"])
def test_bad_names_are_refused(bad):
    with pytest.raises(KeyNameError):
        Keys("soccer").pose(bad)


def _json(conf, key):
    return json.loads(conf.get_json(key))


def test_client_config_is_loopback_and_multicast_off():
    conf = build_config(client_settings("tcp/127.0.0.1:7447"))
    assert _json(conf, "mode") == "client"
    assert _json(conf, "scouting/multicast/enabled") is False
    assert _json(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]


def test_router_config_listens_on_loopback():
    settings = router_settings()
    conf = build_config(settings)
    assert _json(conf, "mode") == "router"
    assert _json(conf, "scouting/multicast/enabled") is False
    (endpoint,) = _json(conf, "listen/endpoints")
    assert endpoint.startswith("tcp/127.0.0.1:")


def test_client_without_router_is_a_clear_error():
    with pytest.raises(ZenohConfigError, match="PROTEGE_ROUTER"):
        build_config(ZenohSettings(mode="client"))


def test_user_config_file_replaces_default(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "peer", scouting: { multicast: { enabled: false } }, listen: { endpoints: ["tcp/127.0.0.1:0"] } }')
    conf = build_config(ZenohSettings(config_file=str(path)))
    assert _json(conf, "mode") == "peer"
    with pytest.raises(ZenohConfigError, match="does not exist"):
        build_config(ZenohSettings(config_file=str(tmp_path / "missing.json5")))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match="not valid"):
        build_config(ZenohSettings(config_file=str(bad)))


def test_settings_from_env(monkeypatch):
    monkeypatch.setenv("PROTEGE_ROUTER", "tcp/127.0.0.1:9999")
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    s = ZenohSettings.from_env()
    assert s.connect == ["tcp/127.0.0.1:9999"] and s.config_file is None


@pytest.mark.installed  # the configs the wheel ships
def test_shipped_zenoh_configs_keep_multicast_off():
    from conftest import ZENOH_CONFIGS

    files = sorted(ZENOH_CONFIGS.glob("*.json5"))
    assert files, "deploy/zenoh/ should ship configs"
    for path in files:
        conf = build_config(ZenohSettings(config_file=str(path)))
        assert _json(conf, "scouting/multicast/enabled") is False, path.name

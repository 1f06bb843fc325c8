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
    conf = build_config(client_settings("tcp/127.0.0.1:7501"))  # a config string only: nothing connects
    assert _json(conf, "mode") == "client"
    assert _json(conf, "scouting/multicast/enabled") is False
    assert _json(conf, "connect/endpoints") == ["tcp/127.0.0.1:7501"]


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


def test_key_kind_knows_what_each_key_carries():
    from protege.runtime.keys import LIVELINESS, key_kind

    k = Keys("soccer")
    expected = {k.clock(): "clock", k.ack("vision-main"): "ack", k.lockstep("sim"): LIVELINESS,
                k.camera_frame("main"): "camera_frame", k.camera_calibration("main"): "camera_calibration",
                k.detections("main"): "detection_frame", k.pose("tank"): "robot_pose", k.ir("tank"): "ir_packet",
                k.can("tank"): "can_frame", k.robot_status("tank"): "robot_status",
                k.recognized("imitator"): "recognized", k.prediction("imitator"): "prediction",
                k.lp("imitator"): "learning_preference", k.model("imitator"): "imitator_model",
                k.episode(): "episode_event", k.truth("world"): "truth", k.commands("tank"): "command_record",
                k.alive("sim"): LIVELINESS, k.status("sim"): "node_status"}
    assert {key: (key_kind(key) or ("", None))[1] for key in expected} == expected
    for unknown in ("protege/soccer/truth/other", "protege/soccer/robot/Tank/pose", "protege/soccer",
                    "protege/soccer/robot/tank/pose/extra", "protege/soccer/mine"):
        assert key_kind(unknown) is None, unknown


@pytest.mark.source_tree  # docs/ is not in the wheel
def test_the_key_kinds_are_the_protocol_docs_key_table():
    """runtime/keys.py KEY_KINDS and docs/protocol.md's key table say the same: each key, its kind."""
    import re
    from pathlib import Path

    from protege.runtime.keys import KEY_KINDS, LIVELINESS

    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    table = text.split("\n## Keys\n", 1)[1].split("\n## ", 1)[0]
    documented = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3 or not cells[0].startswith("`"):
            continue
        key = re.sub(r"<[a-z]+>", "*", cells[0].strip("`"))
        kinds = re.findall(r"`([a-z_]+)`", cells[2])
        if "liveliness token" in cells[2]:
            documented[key] = LIVELINESS
        elif kinds:
            documented[key] = kinds[-1]  # "queryable → `imitator_model`": its replies' kind
    assert documented and documented == dict(KEY_KINDS)

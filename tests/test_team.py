import pytest

from protege.runtime.config import ConfigError, parse_override
from protege.console.team import load_team, parse_team

from conftest import TEAMS

pytestmark = pytest.mark.installed  # also run against the wheel (make test-wheel)

SOCCER = TEAMS / "soccer.toml"


def minimal(**robot):
    return {"team": "t", "robots": {"tank": {"body": "tank", "hat": 2, **robot}}}


def test_default_team_loads_and_lists_nodes():
    team = load_team(SOCCER)
    names = [s.name for s in team.node_specs()]
    assert names[0] == "sim" and "vision-main" in names and "imitator" in names
    sim = team.node_specs()[0]
    assert sim.main and set(sim.config["expect_lockstep"]) == set(names[1:])


def test_every_shipped_team_file_is_valid():
    files = sorted(TEAMS.glob("*.toml"))
    assert files
    for path in files:
        assert load_team(path).robots, path.name


def test_adapter_swap_is_one_override():
    team = load_team(SOCCER, ["robots.tank.adapter=sim-can"])
    assert team.robots["tank"].adapter == "sim-can"
    spec = next(s for s in team.node_specs() if s.name == "tank")
    assert spec.config["adapter"] == "sim-can"


@pytest.mark.parametrize(
    "data, field, words",
    [
        (minimal(adapter="sim-irr"), "robots.tank.adapter", "not a known adapter"),
        (minimal(body="car"), "robots.tank.body", "not a known body"),
        (minimal(hat=45), "robots.tank.hat", "outside the hat ids"),
        (minimal(hat="two"), "robots.tank.hat", "expected an integer"),
        (minimal(role="coach"), "robots.tank.role", "not allowed"),
        (minimal(colour="red"), "robots.tank.colour", "unknown field"),
        ({"team": "t", "robots": {"tank": {"hat": 1}}}, "robots.tank.body", "missing"),
        ({"team": "t"}, "robots", "at least one"),
        ({"team": "Bad Name", "robots": {}}, "team", "cannot be used"),
        ({**minimal(), "clock": {"mode": "fast"}}, "clock.mode", "not a clock mode"),
        ({**minimal(), "clock": {"dt": -1}}, "clock.dt", "positive"),
        ({**minimal(), "zenoh": {"router": "somewhere"}}, "zenoh.router", "neither"),
        ({**minimal(), "episodes": {"count": "3"}}, "episodes.count", "expected an integer"),
        ({**minimal(), "camera": {"main": {"width": 0.5}}}, "camera.main.width", "expected an integer"),
        ({**minimal(), "extras": {}}, "extras", "unknown table"),
    ],
)
def test_bad_team_files_name_the_field(data, field, words):
    with pytest.raises(ConfigError) as info:
        parse_team(data)
    assert info.value.path == field
    assert words in str(info.value)


def test_duplicate_hats_are_refused():
    data = {"team": "t", "robots": {"a": {"body": "tank", "hat": 2}, "b": {"body": "wheeled", "hat": 2}}}
    with pytest.raises(ConfigError, match="already the hat of a"):
        parse_team(data)


def test_extra_nodes_and_policies():
    data = {**minimal(), "nodes": {"tank": {"restart": "never"}, "recorder": {"module": "x.y", "config": {"a": 1}}}}
    specs = {s.name: s for s in parse_team(data).node_specs()}
    assert specs["tank"].policy.restart == "never"
    assert specs["recorder"].module == "x.y" and specs["recorder"].config["a"] == 1
    with pytest.raises(ConfigError, match="an extra node needs a module"):
        parse_team({**minimal(), "nodes": {"ghost": {}}}).node_specs()


def test_overrides_parse_toml_values():
    assert parse_override("a.b=3") == (["a", "b"], 3)
    assert parse_override("a=true") == (["a"], True)
    assert parse_override("a=sim-can") == (["a"], "sim-can")
    assert parse_override("a=[1, 2]") == (["a"], [1, 2])
    with pytest.raises(ConfigError):
        parse_override("novalue")


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_team(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("team = [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_team(bad)


def test_sim_ir_robots_get_distinct_channels_and_shared_link_settings():
    data = {"team": "t", "sim": {"ir": {"loss": 0.2}}, "robots": {
        "a": {"body": "tank", "hat": 1, "adapter": "sim-ir"},
        "b": {"body": "tank", "hat": 2, "adapter": "sim-can"},
        "c": {"body": "tank", "hat": 3, "adapter": "sim-ir"},
        "d": {"body": "tank", "hat": 4, "adapter": "sim-ir", "adapter_options": {"channel": 3}}}}
    specs = {s.name: s for s in parse_team(data).node_specs()}
    assert [specs[r].config["adapter_options"].get("channel") for r in "abcd"] == [0, None, 1, 3]
    assert specs["a"].config["adapter_options"]["link"] == {"loss": 0.2}
    assert specs["sim"].config["robots"]["c"]["adapter_options"]["channel"] == 1


def test_adapter_options_are_checked_against_the_backend():
    with pytest.raises(ConfigError) as info:
        parse_team(minimal(adapter="socketcan", adapter_options={"chanel": "can0"}))
    assert info.value.path == "robots.tank.adapter_options.chanel" and "channel" in str(info.value)
    with pytest.raises(ConfigError, match="expected an integer"):
        parse_team(minimal(adapter="sim-ir", adapter_options={"channel": "two"}))
    team = parse_team(minimal(adapter="serial-ir", adapter_options={"device": "/dev/ttyUSB1", "channel": 2}))
    assert team.robots["tank"].adapter_options["device"] == "/dev/ttyUSB1"


def test_robots_know_teammates_only_by_name_and_hat():
    team = load_team(SOCCER)
    imitator = next(s for s in team.node_specs() if s.name == "imitator")
    assert imitator.config["robots"] == {rid: {"hat": e.hat} for rid, e in team.robots.items()}
    assert imitator.config["adapter"] == team.robots["imitator"].adapter  # its own wire, and only its own


@pytest.mark.parametrize("override, path, meant", [
    ("robots.tank.adapter=sim-cam", "robots.tank.adapter", "sim-can"),  # the team file's own check
    ("robots.tank.body=tnak", "robots.tank.body", "tank"),
    ("robots.tank.role=imitatr", "robots.tank.role", "imitator"),  # a Literal field
    ("clock.mode=lockstpe", "clock.mode", "lockstep"),  # clock.py's check, hinted by load_team
    ("robots.tank.restart.restart=onfailure", "robots.tank.restart.restart", "on-failure"),
])
def test_a_misspelt_value_gets_a_did_you_mean_at_load(override, path, meant):
    with pytest.raises(ConfigError) as info:
        load_team(SOCCER, [override])
    assert info.value.path == path and info.value.allowed
    assert str(info.value).endswith(f"; did you mean {meant!r}?"), str(info.value)


def test_a_misspelt_value_a_node_refuses_gets_a_did_you_mean_from_the_team_file():
    (problem,) = load_team(SOCCER, ["robots.tank.skill=expret"]).check()  # the robot node's own loader's error
    assert problem.path == "robots.tank.skill" and "not a known skill" in str(problem)
    assert problem.hint == "did you mean 'expert'?"
    (problem,) = load_team(SOCCER, ["robots.tank.skill=zzz"]).check()  # nothing close: only what is allowed
    assert problem.hint is None and "expert" in problem.allowed


def test_value_hints_read_the_allowed_text():
    from protege.runtime.config import allowed_values, value_hint

    assert allowed_values("clumsy, expert, or 'module:Class'") == ["clumsy", "expert", "module:Class"]
    assert allowed_values("'embedded' or 'tcp/<host>:<port>'") == ["embedded", "tcp/<host>:<port>"]
    assert value_hint("embeded", "'embedded' or 'tcp/<host>:<port>'") == "did you mean 'embedded'?"
    assert value_hint("sim-cam", ["serial-ir", "sim-can", "sim-ir"]) == "did you mean 'sim-can'?"
    assert value_hint(3, "0..63") is None and value_hint("far off", "a, b") is None

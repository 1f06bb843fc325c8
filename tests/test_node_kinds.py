"""`protege check` runs every node's own config loader (found through the node-kind registry) on what the
launcher hands it: a typo anywhere is named at its team-file path, with the allowed fields and the fix."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from protege.console.cli import main as cli_main
from protege.runtime.config import ConfigError
from protege.console.nodekinds import NODE_KINDS, check_node_config, known_kinds, node_kind, team_path
from protege.console.team import check_node_specs, load_team, parse_team

from conftest import TEAMS

pytestmark = pytest.mark.installed  # also run against the wheel (make test-wheel)

SOCCER = str(TEAMS / "soccer.toml")


@pytest.mark.parametrize("override, path, allowed, fix", [
    ("imitator.segmenter.max_change_anglee=10", "imitator.segmenter.max_change_anglee", "max_change_angle",
     "did you mean max_change_angle = 10?"),
    ("sim.reset_pausee=1", "sim.reset_pausee", "reset_pause", "did you mean reset_pause = 1?"),
    ("robots.tank.skill_params.aim_depthh=1", "robots.tank.skill_params.aim_depthh", "aim_depth",
     "did you mean aim_depth = 1?"),
    ("vision.detector.max_ballz=2", "vision.detector.max_ballz", "max_balls", "did you mean max_balls = 2?"),
    ("vision.recalibratee=false", "vision.recalibratee", "recalibrate", "did you mean recalibrate = false?"),
])
def test_a_typo_fails_check_with_exit_2_and_names_the_field(capsys, override, path, allowed, fix):
    assert cli_main(["check", SOCCER, "--set", override]) == 2
    err = capsys.readouterr().err
    assert f"{path}: unknown field (allowed: " in err, err
    assert allowed in err and fix in err
    assert "OK" not in err


def test_launch_refuses_a_typo_before_starting_anything(capsys, tmp_path):
    run_dir = tmp_path / "run"
    assert cli_main(["launch", SOCCER, "--set", "sim.reset_pausee=1", "--run-dir", str(run_dir)]) == 2
    assert "sim.reset_pausee" in capsys.readouterr().err
    assert not run_dir.exists()  # no config written, no router, no node


def test_the_default_team_passes_and_every_node_has_a_kind(capsys):
    assert cli_main(["check", SOCCER]) == 0
    assert "OK" in capsys.readouterr().out
    team = load_team(SOCCER)
    assert team.check() == []
    kinds = {spec.name: spec.kind for spec in team.node_specs()}
    assert kinds["sim"] == "sim" and kinds["vision-main"] == "vision"
    assert kinds["imitator"] == "imitator" and kinds["tank"] == "robot"
    assert {spec.module for spec in team.node_specs()} == {node_kind(k).module for k in set(kinds.values())}


def test_a_bad_extra_node_module_or_kind_is_named(capsys):
    assert cli_main(["check", SOCCER, "--set", "nodes.watcher.module=no_such_pkg.watcher"]) == 2
    err = capsys.readouterr().err
    assert "nodes.watcher.module: 'no_such_pkg.watcher' cannot be found" in err
    with pytest.raises(ConfigError, match=r"nodes.watcher.kind: 'goalie' is not a node kind \(allowed: imitator, "
                                          r"robot, sim, vision"):
        load_team(SOCCER, ["nodes.watcher.kind=goalie"])
    with pytest.raises(ConfigError, match="set kind or module, not both"):
        load_team(SOCCER, ["nodes.watcher.kind=robot", "nodes.watcher.module=json"])


def test_several_problems_are_all_named_once(capsys):
    assert cli_main(["check", SOCCER, "--set", "sim.reset_pausee=1",
                     "--set", "imitator.segmenter.max_change_anglee=10"]) == 2
    err = capsys.readouterr().err
    assert "sim.reset_pausee" in err and "imitator.segmenter.max_change_anglee" in err
    assert "2 problem(s)" in err
    # the same problem seen by two nodes (two cameras: two vision nodes read [vision]) is reported once
    team = load_team(SOCCER, ["vision.cv_threadz=1", "camera.side.position=[0.0, 1.4, 2.8]"])
    assert [s.name for s in team.node_specs() if s.kind == "vision"] == ["vision-main", "vision-side"]
    assert [p.path for p in check_node_specs(team.node_specs())] == ["vision.cv_threadz"]


def test_team_paths_of_node_config_errors():
    origins = (("clock", "clock"), ("", "robots.tank"))
    assert team_path("skill_params.aim_depthh", origins) == "robots.tank.skill_params.aim_depthh"
    assert team_path("clock.dtt", origins) == "clock.dtt"
    assert team_path("clockwork", origins) == "robots.tank.clockwork"  # a prefix matches whole chunks only
    vision = (("vision.vision", "vision"), ("vision.hats", "robots"), ("vision", "vision"))
    assert team_path("vision.vision.cv_threadz", vision) == "vision.cv_threadz"
    assert team_path("vision.hats[1]", vision) == "robots[1]"
    assert team_path("cameras.main.fps", (("cameras", "camera"),)) == "camera.main.fps"
    assert team_path("sim.x", ()) == "sim.x"


def test_an_entry_point_node_kind_is_found_and_its_loader_checks_the_extra_node(tmp_path, monkeypatch):
    dist = tmp_path / "goalie_nodes-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: goalie-nodes\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[protege.nodes]\ngoalie = fake_goalie_node:GoalieConfig.from_dict\n"
                                           "sim = fake_goalie_node:GoalieConfig.from_dict\n")
    (tmp_path / "fake_goalie_node.py").write_text(textwrap.dedent("""
        from dataclasses import dataclass
        from protege.runtime.config import check_fields

        @dataclass
        class GoalieConfig:
            team: str = ""
            node: str = ""
            clock: dict = None
            field: dict = None  # the team's [field], handed to every node
            dive_speed: float = 1.0

            @classmethod
            def from_dict(cls, data):
                check_fields(data, cls)
                return cls(**data)
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    kinds = known_kinds()
    assert kinds["goalie"].module == "fake_goalie_node"
    assert kinds["sim"].target == NODE_KINDS["sim"]  # a built-in name wins over an entry point
    good = load_team(SOCCER, ["nodes.keeper.kind=goalie", "nodes.keeper.config.dive_speed=2.0"])
    spec = next(s for s in good.node_specs() if s.name == "keeper")
    assert spec.module == "fake_goalie_node" and spec.kind == "goalie"
    assert good.check() == []
    assert check_node_config("goalie", spec.config).dive_speed == 2.0
    bad = load_team(SOCCER, ["nodes.keeper.kind=goalie", "nodes.keeper.config.dive_sped=2.0"])
    (problem,) = bad.check()
    assert problem.path == "nodes.keeper.config.dive_sped" and "dive_speed" in str(problem)


def test_a_kind_whose_module_is_missing_is_named():
    with pytest.raises(ConfigError, match=r"node kind 'ghost' \(nowhere_at_all:load\): its module cannot be imported"):
        from protege.console.nodekinds import NodeKind

        NodeKind("ghost", "nowhere_at_all:load").loader()


def test_the_consoles_tools_load_no_node_code_at_import_time():
    """A watcher (spy, hz, nodes) or the launcher starts without loading the learning, the sim or vision."""
    code = ("import sys, protege.console.cli, protege.console.team, protege.console.launcher, "
            "protege.console.nodekinds, protege.console.tools; "
            "print(sorted(m for m in sys.modules if m.startswith(('protege.agents', 'protege.vision_server', "
            "'protege.sim'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_a_node_config_that_only_the_node_rejects_is_caught():
    # structure is the team file's business, content the node's: a vision field of the wrong type
    team = parse_team({"team": "t", "robots": {"tank": {"body": "tank", "hat": 2}}, "vision": {"cv_threads": "two"}})
    (problem,) = team.check()
    assert problem.path == "vision.cv_threads" and "expected an integer" in str(problem)

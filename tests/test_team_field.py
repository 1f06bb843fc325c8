"""One field for everyone: the team file's [field] reaches the sim, the vision server, every robot and the imitator
through the configs the launcher writes; the sim's old place for it is refused with a pointer to the new one."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from protege.runtime.config import ConfigError
from protege.runtime.geometry import DEFAULT_FIELD, CameraSpec, FieldSpec, default_field_markers
from protege.console.nodekinds import check_node_config
from protege.console.team import load_team, parse_team
from protege.sim.render import Scene, SceneRobot, render
from protege.vision_server.pipeline import VisionPipeline
from protege.vision_server.sources import Frame

from conftest import TEAMS

#: A bigger field with a bigger ball than the E-League default.
BIG = {"length": 3.2, "width": 1.9, "goal_width": 0.6, "ball_radius": 0.03}


def _team(field_table: dict | None = None):
    data = {"team": "fieldtest", "camera": {"main": {"position": [0.0, -2.0, 3.6]}},
            "robots": {"imitator": {"role": "imitator", "body": "wheeled", "hat": 0},
                       "tank": {"body": "tank", "hat": 2, "skill": "expert"}}}
    if field_table is not None:
        data["field"] = field_table
    return parse_team(data)


def _loaded(team) -> dict:
    """Each node's config as its own loader reads it from what the launcher writes."""
    return {spec.name: check_node_config(spec.kind, spec.config, spec.origins) for spec in team.node_specs()}


def test_a_non_default_field_reaches_every_node():
    big = FieldSpec(**BIG)
    assert big != DEFAULT_FIELD
    loaded = _loaded(_team(BIG))
    assert loaded["sim"].sim.field == big
    assert loaded["vision-main"].field == big
    assert loaded["vision-main"].detector.ball_radius == big.ball_radius  # the detector looks for the field's ball
    assert loaded["vision-main"].field_markers == default_field_markers(big)
    assert loaded["tank"].field == big
    assert loaded["imitator"].field == big


def test_without_a_field_table_every_node_has_the_default():
    loaded = _loaded(_team())
    assert {loaded[n].field for n in ("vision-main", "tank", "imitator")} == {DEFAULT_FIELD}
    assert loaded["sim"].sim.field == DEFAULT_FIELD
    assert loaded["vision-main"].detector.ball_radius == DEFAULT_FIELD.ball_radius


def test_the_sims_old_place_is_refused_with_the_new_one():
    with pytest.raises(ConfigError) as info:
        load_team(TEAMS / "soccer.toml", ["sim.field.length=3.0"])
    assert info.value.path == "sim.field" and "[field] table at the top of the team file" in str(info.value)


@pytest.mark.parametrize("table, words", [
    ({"length": -1.0}, "length = -1.0 must be > 0"),
    ({"goal_width": 2.0}, "wider than the field"),
    ({"lenght": 3.0}, "did you mean length = 3.0?"),
])
def test_a_bad_field_is_named(table, words):
    with pytest.raises(ConfigError, match="^field") as info:
        _team(table)
    assert words in str(info.value)


def test_the_vision_server_calibrates_on_the_teams_field():
    # the sim draws the calibration markers where this field puts them; a vision server that assumed the
    # default field would place every robot wrongly (or not calibrate at all)
    big = FieldSpec(**BIG)
    team = _team(BIG)
    spec = next(s for s in team.node_specs() if s.kind == "vision")
    config = check_node_config(spec.kind, spec.config, spec.origins)
    config = dataclasses.replace(config, vision=dataclasses.replace(config.vision, calibration_frames=2))
    cam = team.cameras["main"]
    assert isinstance(cam, CameraSpec)
    scene = Scene(robots=(SceneRobot(2, 1.35, 0.2, 0.5, 0.05, 0.06, 0.035),), field=big)  # beyond a default end line
    rng = np.random.default_rng(3)
    pipeline = VisionPipeline(config)
    outs = [pipeline.process(Frame(i, i / 30, render(cam, scene, rng))) for i in range(3)]
    assert outs[-1] is not None, "did not calibrate on the team's field"
    (robot,) = outs[-1][0].robots
    assert robot.id == "tank" and math.hypot(robot.x - 1.35, robot.y - 0.2) < 0.01
    wrong = VisionPipeline(dataclasses.replace(config, field=DEFAULT_FIELD))
    outs = [wrong.process(Frame(i, i / 30, render(cam, scene, rng))) for i in range(3)]
    assert outs[-1] is None or math.hypot(outs[-1][0].robots[0].x - 1.35, outs[-1][0].robots[0].y - 0.2) > 0.05


@pytest.mark.integration
def test_the_robot_and_imitator_nodes_play_on_the_teams_field(router):
    from protege.agents.imitator.node import ImitatorNode
    from protege.agents.robot_node import RobotNode
    from protege.runtime.zconfig import client_settings

    big = FieldSpec(**BIG)
    loaded = _loaded(_team(BIG))
    settings = client_settings(router)
    with RobotNode(loaded["tank"], zenoh_settings=settings) as robot:
        assert robot.brain.view.field_spec == big  # its skill's walls and goals
    imitator = dataclasses.replace(loaded["imitator"],
                                   imitator=dataclasses.replace(loaded["imitator"].imitator, mode="self-observe"))
    with ImitatorNode(imitator, zenoh_settings=settings) as node:
        assert node.brain.field == big

"""The two weak demonstrators of the crowd team (agents/demonstrators/weak.py): what makes them weak, and that
they are still demonstrators the robot node can run (the conformance checker, the team file)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from protege.agents.demonstrators import skills as sk
from protege.agents.demonstrators.conformance import check_skill, errors
from protege.agents.demonstrators.weak import HesitantSkill, NudgerSkill
from protege.hardware.profiles import profile
from protege.console.team import load_team

from support.skills import play, view_of

HESITANT = "protege.agents.demonstrators.weak:HesitantSkill"
NUDGER = "protege.agents.demonstrators.weak:NudgerSkill"
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("spec", [HESITANT, NUDGER])
def test_the_weak_skills_conform_to_the_skill_interface(spec):
    assert errors(check_skill(spec)) == []


def test_hesitant_stands_still_at_its_pause_probability_and_otherwise_decides_as_the_expert():
    v = view_of((-0.2, 0.0, 0.0), (0.0, 0.0))  # the expert says "forward" here
    s = sk.make_skill(HESITANT, {"stuck_window": 0})
    r = np.random.default_rng(4)
    picks = [s.decide(v, "me", profile("wheeled"), r) for _ in range(1000)]
    assert set(picks) == {None, "forward"}
    assert 430 < picks.count(None) < 570 and s.pauses >= picks.count(None)
    s.reset()
    assert s.pauses == 0
    with pytest.raises(sk.SkillError):
        HesitantSkill(sk.params_from_mapping(HesitantSkill.params_type, {"pause_probability": 1.0}, "skill_params"))


def test_nudger_backs_off_after_its_push_steps_and_then_lines_up_again():
    body = profile("tank")
    s = sk.make_skill(NUDGER, {"push_steps": 3, "backoff_steps": 2, "stuck_window": 0})
    gap = body.radius + 0.0215 + s.params.approach_gap
    v = view_of((-gap, 0.0, 0.0), (0.0, 0.0))  # lined up behind the ball: the expert pushes
    r = np.random.default_rng(0)
    picks = [s.decide(v, "me", body, r) for _ in range(7)]
    assert picks[:3] == ["forward"] * 3
    assert picks[3:5] == ["backward", "backward"] and s.backoffs == 1
    assert picks[5] == "forward"  # pushing again after the back-off
    with pytest.raises(sk.SkillError):
        NudgerSkill(sk.params_from_mapping(NudgerSkill.params_type, {"push_steps": 0}, "skill_params"))


def test_the_weak_skills_score_but_slower_than_the_expert_on_the_same_body():
    # measured (75 s limit, seeds 0-7): nudger on the tank 7/8, median 42.7 s; the tank's expert 8/8, 30.9 s
    seeds = range(3)
    for spec, body in ((HESITANT, "wheeled"), (NUDGER, "tank")):
        weak = [play(body, spec, seed, 75.0)[:2] for seed in seeds]
        expert = [play(body, "expert", seed, 75.0)[:2] for seed in seeds]
        assert [k for k, _ in weak].count("goal") >= 2, (spec, weak)
        assert sum(t for _, t in weak) > sum(t for _, t in expert), (spec, weak, expert)


def test_the_crowd_team_adds_the_two_weak_demonstrators_to_the_default_team():
    crowd = load_team(ROOT / "deploy/teams/soccer-crowd.toml")
    default = load_team(ROOT / "deploy/teams/soccer.toml")
    assert crowd.check() == []
    assert set(crowd.robots) - set(default.robots) == {"hesitant", "nudger"}
    assert crowd.robots["nudger"].skill == NUDGER

"""`protege check-skill`: a user's skill class is run against seeded situations and told what it gets wrong."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from protege.agents.demonstrators.conformance import ConformanceParams, check_skill, errors, main
from protege.console.cli import main as cli_main

USER_SKILLS = '''
import random as _random
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class ChaserParams:
    turn_when: float = 0.3  # rad


class Chaser:
    """A small, correct skill: drive at the ball, turning toward it."""

    name = "chaser"
    params_type = ChaserParams

    def __init__(self, params=None):
        self.params = params or ChaserParams()

    def reset(self):
        pass

    def decide(self, view, me, profile, rng):
        mine, ball = view.robot(me, 0.5), view.ball_seen(0.5)
        if mine is None or ball is None:
            return None
        import math
        b = math.atan2(ball.y - mine.y, ball.x - mine.x) - mine.theta
        b = math.atan2(math.sin(b), math.cos(b))
        names = sorted(profile.primitives)
        fwd = "forward" if "forward" in names else "step_forward"
        if abs(b) < self.params.turn_when:
            return fwd
        return "turn_left" if b > 0 else "turn_right"


class Flyer(Chaser):
    def decide(self, view, me, profile, rng):
        return "fly"


class Counter(Chaser):
    def decide(self, view, me, profile, rng):
        return 3


class Crasher(Chaser):
    def decide(self, view, me, profile, rng):
        return view.ball_seen(0.5).x and "forward"  # AttributeError when the ball is unknown


class Dice(Chaser):
    def decide(self, view, me, profile, rng):
        return _random.choice(sorted(profile.primitives))  # not the rng it was given


class NoReset:
    name = "noreset"

    def decide(self, view, me, profile, rng):
        return None


class Sticky(Chaser):
    """Keeps a counter across episodes: reset forgets nothing."""

    def __init__(self, params=None):
        super().__init__(params)
        self.calls = 0

    def decide(self, view, me, profile, rng):
        self.calls += 1
        return sorted(profile.primitives)[self.calls % len(profile.primitives)]


class Meddler(Chaser):
    def decide(self, view, me, profile, rng):
        view.robots.clear()
        return None


class Sleepy(Chaser):
    def decide(self, view, me, profile, rng):
        time.sleep(0.01)
        return None


class Stuck(Chaser):
    first = True

    def decide(self, view, me, profile, rng):
        if Stuck.first:
            Stuck.first = False
            time.sleep(30)
        return None


class NeedsSpeed:
    name = "needs"

    def __init__(self, speed):
        self.speed = speed

    def reset(self):
        pass

    def decide(self, view, me, profile, rng):
        return None


@dataclass(frozen=True)
class HalfParams:
    gain: float


class HalfDefaults(Chaser):
    params_type = HalfParams


class OneArg(Chaser):
    def decide(self, view):
        return None
'''

FAST = ConformanceParams(situations=2, repeats=2, bodies=("wheeled", "humanoid"))


@pytest.fixture()
def user_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    (tmp_path / "user_skills_c.py").write_text(USER_SKILLS)
    monkeypatch.syspath_prepend(str(tmp_path))
    return "user_skills_c"


def checks(spec: str, params: ConformanceParams = FAST) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for p in errors(check_skill(spec, params)):
        out.setdefault(p.check, []).append(p.message)
    return out


def test_a_correct_class_and_every_named_skill_conform(user_module):
    assert checks(f"{user_module}:Chaser") == {}
    for name in ("expert", "looping", "humanoid", "clumsy", "saboteur", "random"):
        assert checks(name) == {}, name


@pytest.mark.parametrize("cls, check, words", [
    ("Flyer", "primitive", ["'fly'", "does not have", "forward"]),
    ("Counter", "returns", ["3", "int", "str"]),
    ("Crasher", "raises", ["AttributeError"]),
    ("Dice", "deterministic", ["same seed", "rng"]),
    ("NoReset", "reset", ["no reset()", "episode start"]),
    ("Sticky", "reset-state", ["after reset()"]),
    ("Meddler", "mutates-view", ["read-only"]),
    ("NeedsSpeed", "construct", ["no parameters", "speed"]),
    ("HalfDefaults", "params", ["without a default", "gain"]),
    ("OneArg", "signature", ["decide(view, me, profile, rng)"]),
    ("Missing", "import", ["has no 'Missing'"]),
])
def test_a_broken_class_is_told_exactly_what_is_wrong(user_module, cls, check, words):
    found = checks(f"{user_module}:{cls}")
    assert check in found, found
    text = " ".join(found[check])
    for w in words:
        assert w in text, (w, text)


def test_slow_and_hanging_decisions_are_reported(user_module):
    slow = checks(f"{user_module}:Sleepy", ConformanceParams(situations=0, repeats=1, bodies=("wheeled",),
                                                           slow_seconds=0.002))
    assert "slow" in slow and "ms" in slow["slow"][0]
    hung = checks(f"{user_module}:Stuck", ConformanceParams(situations=0, repeats=1, bodies=("wheeled",),
                                                          hang_seconds=0.2))
    assert any("did not return within 0.2 s" in m for m in hung["slow"])


def test_a_body_refused_with_skill_error_is_a_note_but_refusing_all_is_an_error():
    notes = [p for p in check_skill("humanoid", FAST) if p.check == "refuses-body"]
    assert [p.severity for p in notes] == ["note"] and notes[0].body == "wheeled"
    only_wheeled = checks("humanoid", ConformanceParams(situations=1, repeats=1, bodies=("wheeled",)))
    assert "refuses-body" in only_wheeled and "every body" in only_wheeled["refuses-body"][0]


def test_main_prints_the_problems_and_exits_non_zero(user_module, capsys):
    assert main([f"{user_module}:Flyer", "--body", "wheeled", "--situations", "1"]) == 1
    out = capsys.readouterr().out
    assert "ERROR [primitive]" in out and "'fly'" in out and "docs/experiment.md" in out
    assert main([f"{user_module}:Chaser", "--body", "tank", "--situations", "1"]) == 0
    assert "OK on tank" in capsys.readouterr().out


def test_a_team_file_loads_the_users_class(user_module, tmp_path, capsys):
    team = tmp_path / "custom.toml"
    team.write_text(textwrap.dedent(f'''
        team = "custom"
        [zenoh]
        port = 0
        [robots.imitator]
        role = "imitator"
        body = "wheeled"
        hat = 0
        [robots.chaser]
        body = "tank"
        hat = 2
        skill = "{user_module}:Chaser"
        skill_params = {{ turn_when = 0.4 }}
    '''))
    assert cli_main(["check", str(team)]) == 0
    assert "OK" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text(team.read_text().replace(":Chaser", ":Missing"))
    assert cli_main(["check", str(bad)]) != 0
    said = capsys.readouterr()
    assert "robots.chaser.skill" in said.err and "has no 'Missing'" in said.err


def test_the_cli_runs_the_check(capsys):
    from protege.console.cli import main

    assert main(["check-skill", "expert"]) == 0
    assert "OK on wheeled, tank, humanoid" in capsys.readouterr().out
    assert main(["check-skill", "nosuch_module_xyz:Thing"]) != 0
    assert "its module cannot be imported" in capsys.readouterr().out

"""Two demonstrators of lower quality, written as a user would write one: through the skill interface only.

They exist to test the mission's promise that watching more, and worse, teammates does not hurt the imitator
once LP has ranked them (docs/experiment.md, "Who is watched"). A team file names them as any third-party
skill, by "module:Class" (deploy/teams/soccer-crowd.toml):

* :class:`HesitantSkill` knows where to push but keeps stopping to think: each decision is, with
  ``pause_probability``, a stand-still instead. It scores, slowly: useful, but little per second.
* :class:`NudgerSkill` never commits to a push: after ``push_steps`` pushing decisions it backs off
  ``backoff_steps`` and lines up again. Each push moves the ball a little, so it is slow, and its
  re-approaches near a wall often leave the ball there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ...hardware.profiles import BodyProfile
from ..worldview import WorldView
from .skills import ExpertParams, ExpertSkill, Moves, SkillError


@dataclass(frozen=True)
class HesitantParams(ExpertParams):
    """The expert that pauses."""

    pause_probability: float = 0.5  # chance that a decision is a stand-still


@dataclass(frozen=True)
class NudgerParams(ExpertParams):
    """The expert that gives up every push early."""

    push_steps: int = 6  # pushing decisions in a row before it backs off ...
    backoff_steps: int = 2  # ... this many backward moves, then approaches again


class HesitantSkill(ExpertSkill):
    """The expert, but a fraction of its decisions are spent standing still."""

    name = "hesitant"
    params_type = HesitantParams
    params: HesitantParams

    def __init__(self, params: HesitantParams | None = None) -> None:
        super().__init__(params)
        if not 0.0 <= self.params.pause_probability < 1.0:
            raise SkillError(f"pause_probability must be in [0, 1), not {self.params.pause_probability}")
        self.pauses = 0

    def reset(self) -> None:
        super().reset()
        self.pauses = 0

    def decide(self, view: WorldView, me: str, profile: BodyProfile, rng: Any) -> str | None:
        if self.params.pause_probability > 0 and float(rng.random()) < self.params.pause_probability:
            self.pauses += 1
            self.phase = "pause"
            return None
        return super().decide(view, me, profile, rng)


class NudgerSkill(ExpertSkill):
    """The expert that backs off after a few pushing moves and lines up again."""

    name = "nudger"
    params_type = NudgerParams
    params: NudgerParams

    def __init__(self, params: NudgerParams | None = None) -> None:
        super().__init__(params)
        if self.params.push_steps < 1 or self.params.backoff_steps < 0:
            raise SkillError(f"push_steps must be >= 1 and backoff_steps >= 0, not {self.params.push_steps} "
                             f"and {self.params.backoff_steps}")
        self._pushed = 0
        self.backoffs = 0

    def reset(self) -> None:
        super().reset()
        self._pushed = 0
        self.backoffs = 0

    def decide(self, view: WorldView, me: str, profile: BodyProfile, rng: Any) -> str | None:
        choice = super().decide(view, me, profile, rng)
        if self.phase != "push":
            self._pushed = 0
            return choice
        self._pushed += 1
        if self._pushed <= self.params.push_steps:
            return choice
        moves = Moves.of(profile)
        self._pushed = 0
        self.pushing = False
        self.backoffs += 1
        self.phase = "back_off"
        steps = [moves.backward] * self.params.backoff_steps
        if not steps:
            return choice
        self._escape = steps[1:]  # the expert plays a pending escape before anything else
        return steps[0]

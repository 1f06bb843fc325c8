"""``protege check-skill module:Class``: does a custom demonstrator skill do what the robot node needs?

In the spirit of Gymnasium's environment checker: instead of letting a user's
controller fail in the middle of a team run (a robot that stands still, a
primitive its body does not have, an exception in a process log), run the
class against a few seeded situations on every body and say exactly what is
wrong. The robot node's contract (docs/experiment.md, "Custom demonstrators"):

* the class is importable as ``module:Class`` and builds with no parameters
  and with its declared ``params_type`` (a dataclass whose every field has a
  default) filled with those defaults;
* ``decide(view, me, profile, rng)`` returns the name of one of ``profile``'s
  primitives, or ``None`` to idle; it never raises for a body it accepts (a
  :class:`~protege.agents.demonstrators.skills.SkillError` refusing a whole
  body is allowed and reported as a note), never changes the view, and is
  quick;
* the same rng seed gives the same decisions, and ``reset()`` (called at every
  episode start) makes a used instance decide like a fresh one.

:func:`check_skill` returns the :class:`Problem` list (empty: conforming);
:func:`main` prints it and exits non-zero when anything is an error.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from ...hardware.profiles import PROFILES, BodyProfile
from ...runtime.geometry import DEFAULT_FIELD, FieldSpec
from ..worldview import WorldView
from .skills import SkillError, make_skill, skill_class

ERROR = "error"
NOTE = "note"


@dataclass(frozen=True)
class ConformanceParams:
    """How hard the check looks."""

    seed: int = 0  # seed of the situations and of the rng handed to decide
    situations: int = 8  # seeded random situations per body (plus the fixed edge cases)
    repeats: int = 3  # decisions asked in a row in each situation (a skill may keep state)
    slow_seconds: float = 0.05  # one decision slower than this is reported (the node decides every frame)
    hang_seconds: float = 2.0  # one decision is abandoned after this (main thread only: it uses SIGALRM)
    bodies: tuple[str, ...] = ()  # bodies to check on; () = every body in hardware/profiles.py
    max_problems_per_check: int = 3  # the same kind of problem is reported this many times at most


@dataclass(frozen=True)
class Problem:
    """One thing the class gets wrong (``severity`` "error") or worth knowing ("note")."""

    check: str  # import | construct | params | name | reset | signature | raises | returns | primitive |
    #              deterministic | reset-state | mutates-view | slow | refuses-body
    message: str
    severity: str = ERROR
    body: str = ""
    situation: str = ""

    def __str__(self) -> str:
        where = ", ".join(x for x in (f"body {self.body}" if self.body else "", self.situation) if x)
        return f"{self.severity.upper()} [{self.check}] {self.message}" + (f" ({where})" if where else "")


# ---------------------------------------------------------------- situations


@dataclass(frozen=True)
class Case:
    """A hand-built world view a decision is asked in, and how to describe it to the user."""

    label: str
    me: tuple[float, float, float] | None  # my pose (None: I am not seen)
    ball: tuple[float, float] | None  # the ball (None: never seen)
    others: tuple[tuple[str, float, float, float], ...] = ()
    ball_age: float = 0.0  # s since the ball was seen
    now: float = 10.0

    def view(self, me_id: str, spec: FieldSpec) -> WorldView:
        v = WorldView(field_spec=spec)
        if self.me is not None:
            v.observe_robot(me_id, *self.me, t=self.now)
        for rid, x, y, th in self.others:
            v.observe_robot(rid, x, y, th, t=self.now)
        if self.ball is not None:
            v.observe_ball(*self.ball, t=self.now - self.ball_age)
        v.advance(self.now)
        return v


def seeded_cases(params: ConformanceParams, spec: FieldSpec = DEFAULT_FIELD) -> list[Case]:
    """The fixed edge cases, then seeded random poses and balls on the field."""
    hl, hw = spec.half_length - 0.1, spec.half_width - 0.1
    out = [
        Case("ball straight ahead", (-0.4, 0.0, 0.0), (-0.2, 0.0)),
        Case("ball behind me", (0.2, 0.1, 0.0), (-0.1, 0.1)),
        Case("ball by the side wall", (0.0, 0.4, 1.0), (0.3, spec.half_width - spec.ball_radius)),
        Case("ball in front of the attacked goal", (1.0, 0.0, 0.0), (spec.half_length - 0.05, 0.0)),
        Case("ball never seen", (0.0, 0.0, 0.0), None),
        Case("I am not seen", None, (0.3, 0.2)),
        Case("ball last seen long ago", (0.0, 0.0, 0.0), (0.5, 0.0), ball_age=30.0),
        Case("a teammate beside the ball", (-0.5, 0.0, 0.0), (0.0, 0.0), others=(("mate", 0.0, 0.12, 3.0),)),
    ]
    rng = np.random.default_rng(params.seed)
    for i in range(params.situations):
        me = (float(rng.uniform(-hl, hl)), float(rng.uniform(-hw, hw)), float(rng.uniform(-math.pi, math.pi)))
        ball = (float(rng.uniform(-hl, hl)), float(rng.uniform(-hw, hw)))
        out.append(Case(f"random situation {i} (me at {me[0]:.2f}, {me[1]:.2f}, {me[2]:.2f} rad; "
                             f"ball at {ball[0]:.2f}, {ball[1]:.2f})", me, ball))
    return out


def _fingerprint(view: WorldView) -> tuple:
    """What a skill may read of a view; equal before and after a decision unless the skill changed it."""
    ball = view.ball
    return (tuple(sorted((k, v) for k, v in view.robots.items())), view.now, view.frames, view.rejected,
            ball, tuple(sorted(view.radii.items())), view.field_spec, view.params)


# ---------------------------------------------------------------- running one decision


class _Hang(Exception):
    pass


def _call(fn: Callable[[], Any], hang_seconds: float) -> tuple[Any, BaseException | None, float]:
    """fn() with a wall-clock guard where one is possible; (result, exception, seconds)."""
    guard = (hang_seconds > 0 and threading.current_thread() is threading.main_thread()
             and hasattr(signal, "setitimer"))
    old = None
    if guard:
        def on_alarm(signum: int, frame: Any) -> None:
            raise _Hang()

        old = signal.signal(signal.SIGALRM, on_alarm)
        signal.setitimer(signal.ITIMER_REAL, hang_seconds)
    t0 = time.perf_counter()
    try:
        return fn(), None, time.perf_counter() - t0
    except BaseException as exc:  # noqa: BLE001 - a user's class may raise anything; it is reported
        if isinstance(exc, KeyboardInterrupt):
            raise
        return None, exc, time.perf_counter() - t0
    finally:
        if guard:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)


class _Report:
    """Problems, at most a few of each kind."""

    def __init__(self, limit: int) -> None:
        self.problems: list[Problem] = []
        self.limit = limit
        self.counts: dict[tuple[str, str], int] = {}

    def add(self, problem: Problem) -> None:
        key = (problem.check, problem.body)
        n = self.counts.get(key, 0)
        self.counts[key] = n + 1
        if n < self.limit:
            self.problems.append(problem)
        elif n == self.limit:
            self.problems.append(Problem(problem.check, "... and more of the same", problem.severity, problem.body))


def _run_sequence(skill: Any, body: BodyProfile, cases: Sequence[Case], params: ConformanceParams,
                  report: _Report | None, spec: FieldSpec) -> list[Any] | None:
    """Ask for `repeats` decisions in every situation in order; the choices (None if the body is refused)."""
    rng = np.random.default_rng(params.seed)
    choices: list[Any] = []
    me = "me"
    for case in cases:
        view = case.view(me, spec)
        for _ in range(params.repeats):
            before = _fingerprint(view)
            result, exc, took = _call(lambda: skill.decide(view, me, body, rng), params.hang_seconds)
            if isinstance(exc, SkillError):
                if report is not None:
                    report.add(Problem("refuses-body", f"refuses this body with SkillError: {exc}", NOTE, body.kind))
                return None
            if report is not None:
                _judge(result, exc, took, before, view, body, case, params, report)
            choices.append(repr(exc) if exc is not None else result)
            if exc is not None:
                break  # the rest of this situation would tell nothing new
    return choices


def _judge(result: Any, exc: BaseException | None, took: float, before: tuple, view: WorldView, body: BodyProfile,
           case: Case, params: ConformanceParams, report: _Report) -> None:
    if isinstance(exc, _Hang):
        report.add(Problem("slow", f"decide did not return within {params.hang_seconds:g} s (abandoned)", ERROR,
                           body.kind, case.label))
        return
    if exc is not None:
        report.add(Problem("raises", f"decide raised {type(exc).__name__}: {exc}", ERROR, body.kind, case.label))
        return
    if result is not None and not isinstance(result, str):
        report.add(Problem("returns", f"decide returned {result!r} ({type(result).__name__}); it must return a "
                           "primitive name (str) or None", ERROR, body.kind, case.label))
    elif isinstance(result, str) and result not in body.primitives:
        report.add(Problem("primitive", f"decide returned {result!r}, which the {body.kind} body does not have; "
                           f"its primitives: {', '.join(sorted(body.primitives))}", ERROR, body.kind, case.label))
    if _fingerprint(view) != before:
        report.add(Problem("mutates-view", "decide changed the world view it was given (robots, ball, time or "
                           "counters); treat the view as read-only", ERROR, body.kind, case.label))
    if took > params.slow_seconds:
        report.add(Problem("slow", f"one decision took {took * 1000:.0f} ms (limit {params.slow_seconds * 1000:.0f} "
                           "ms): the robot node decides every camera frame", ERROR, body.kind, case.label))


# ---------------------------------------------------------------- the check


def _construct(spec: str, report: _Report) -> tuple[type | None, Callable[[], Any] | None]:
    """The class and a factory for fresh instances, reporting why either is impossible."""
    try:
        cls = skill_class(spec)
    except SkillError as exc:
        report.add(Problem("import", str(exc)))
        return None, None
    except Exception as exc:  # noqa: BLE001
        report.add(Problem("import", f"loading {spec!r} raised {type(exc).__name__}: {exc}"))
        return None, None
    sig_problem = _signature_problem(cls)
    if sig_problem:
        report.add(Problem("signature", sig_problem))
    params_type = getattr(cls, "params_type", None)
    if params_type is not None and not dataclasses.is_dataclass(params_type):
        report.add(Problem("params", f"params_type is {params_type!r}, not a dataclass; a team file's "
                           "skill_params table cannot be checked against it"))
    elif params_type is not None:
        missing = [f.name for f in dataclasses.fields(params_type)
                   if f.init and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
        if missing:
            report.add(Problem("params", f"params_type {params_type.__name__} has fields without a default: "
                               f"{', '.join(missing)}; every parameter needs one (a team file may set none)"))
    else:
        report.add(Problem("params", "no params_type dataclass: the skill is built with keyword arguments, which a "
                           "team file cannot have checked by name", NOTE))

    try:
        make_skill(spec)
    except BaseException as exc:  # noqa: BLE001
        if isinstance(exc, KeyboardInterrupt):
            raise
        report.add(Problem("construct", f"cannot be built with no parameters: {type(exc).__name__}: {exc}"))
        return cls, None
    if params_type is not None and dataclasses.is_dataclass(params_type):
        try:
            defaults = {f.name: getattr(params_type(), f.name) for f in dataclasses.fields(params_type) if f.init}
            make_skill(spec, defaults)
        except BaseException as exc:  # noqa: BLE001
            if isinstance(exc, KeyboardInterrupt):
                raise
            report.add(Problem("construct", f"cannot be built with its own default parameters given explicitly "
                               f"(as a team file's skill_params): {type(exc).__name__}: {exc}"))
    return cls, lambda: make_skill(spec)


def _signature_problem(cls: type) -> str:
    decide = getattr(cls, "decide", None)
    if decide is None:
        return "no decide method"
    try:
        sig = inspect.signature(decide)
    except (TypeError, ValueError):
        return ""
    try:
        sig.bind(object(), object(), object(), object(), object())  # self, view, me, profile, rng
    except TypeError as exc:
        return f"decide{sig} cannot be called as decide(view, me, profile, rng): {exc}"
    return ""


def check_skill(spec: str, params: ConformanceParams = ConformanceParams(),
                field_spec: FieldSpec = DEFAULT_FIELD) -> list[Problem]:
    """Everything `spec` ("module:Class" or a named skill) gets wrong; [] when it conforms (notes aside)."""
    report = _Report(params.max_problems_per_check)
    cls, fresh = _construct(spec, report)
    if cls is None or fresh is None:
        return report.problems
    skill = fresh()
    name = getattr(skill, "name", None)
    if not isinstance(name, str) or not name:
        report.add(Problem("name", f"the instance's name is {name!r}; give the class a name string (it is "
                           "shown in the robot's status)"))
    has_reset = callable(getattr(skill, "reset", None))
    if not has_reset:
        report.add(Problem("reset", "no reset() method: the robot node calls it at every episode start so a "
                           "skill forgets the last episode (a push in progress, a loop being driven)"))
    bodies = params.bodies or tuple(PROFILES)
    unknown = [b for b in bodies if b not in PROFILES]
    if unknown:
        report.add(Problem("construct", f"unknown bodies to check on: {', '.join(unknown)}; "
                           f"known: {', '.join(PROFILES)}"))
        bodies = tuple(b for b in bodies if b in PROFILES)
    cases = seeded_cases(params, field_spec)
    accepted = 0
    for kind in bodies:
        body = PROFILES[kind]
        first = _run_sequence(fresh(), body, cases, params, report, field_spec)
        if first is None:
            continue
        accepted += 1
        second = _run_sequence(fresh(), body, cases, params, None, field_spec)
        if second != first:
            i = next(i for i, (a, b) in enumerate(zip(first, second)) if a != b) if second else 0
            report.add(Problem("deterministic", "two fresh instances given the same situations and an rng with the "
                               f"same seed decided differently (decision {i}: {first[i]!r} vs "
                               f"{(second or [None])[i] if second and i < len(second) else None!r}); draw randomness "
                               "only from the rng argument", ERROR, kind))
            continue
        if has_reset:
            used = fresh()
            _run_sequence(used, body, cases, params, None, field_spec)
            _, exc, _ = _call(used.reset, params.hang_seconds)
            if exc is not None:
                report.add(Problem("reset", f"reset() raised {type(exc).__name__}: {exc}", ERROR, kind))
            elif _run_sequence(used, body, cases, params, None, field_spec) != first:
                report.add(Problem("reset-state", "after reset() a used instance decides differently from a fresh "
                                   "one: reset must forget everything an episode taught it", ERROR, kind))
    if bodies and accepted == 0:
        report.add(Problem("refuses-body", f"refuses every body checked ({', '.join(bodies)}): it can drive none"))
    return report.problems


def errors(problems: Sequence[Problem]) -> list[Problem]:
    return [p for p in problems if p.severity == ERROR]


def main(argv: Sequence[str] | None = None) -> int:
    """``protege check-skill module:Class``: print what is wrong; exit 0 if nothing is, 1 otherwise."""
    ap = argparse.ArgumentParser(prog="protege check-skill", description=__doc__.splitlines()[0])
    ap.add_argument("skill", help='a custom skill as "module:Class" (or a named skill, e.g. expert)')
    ap.add_argument("--body", action="append", default=[], help="check on this body only (repeatable)")
    ap.add_argument("--seed", type=int, default=ConformanceParams.seed)
    ap.add_argument("--situations", type=int, default=ConformanceParams.situations,
                    help="random situations per body, besides the fixed edge cases")
    ap.add_argument("--slow-ms", type=float, default=ConformanceParams.slow_seconds * 1000)
    args = ap.parse_args(argv)
    params = ConformanceParams(seed=args.seed, situations=args.situations, slow_seconds=args.slow_ms / 1000,
                               bodies=tuple(args.body))
    problems = check_skill(args.skill, params)
    for p in problems:
        print(p)
    bad = errors(problems)
    if bad:
        print(f"{args.skill}: {len(bad)} problem(s); see docs/experiment.md, 'Custom demonstrators'")
        return 1
    refused = {p.body for p in problems if p.check == "refuses-body"}
    played = [b for b in (params.bodies or PROFILES) if b not in refused]
    print(f"{args.skill}: OK on {', '.join(played)}" + (f" (refuses {', '.join(sorted(refused))})" if refused else "")
          + f"; {len(seeded_cases(params))} situations x {params.repeats} decisions on each body")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

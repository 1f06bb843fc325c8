"""The one shape of a robot's core: values in, values out.

Every robot's decisions live in a *brain* that knows nothing of zenoh, adapters, files or clocks: a
demonstrator's (:class:`~protege.agents.robot_node.RobotBrain`, a skill deciding from what vision shows), the
imitator's (:class:`~protege.agents.imitator.brain.ImitatorBrain`), a baseline's, or a user's own. The same
brain runs in a launched team (a node feeds it from zenoh and sends what it asks through the robot's
adapter) and in the in-process runner (sim/runner.py feeds it from the simulator), with no wrapper.

What goes in: what vision saw (:meth:`Brain.on_detections`, or the per-robot :meth:`Brain.on_pose` fan-out), the
referee's episode events (:meth:`Brain.on_episode`), time (``now`` on every :meth:`Brain.control` pass, sim time
under a sim clock) and word of what was executed (:meth:`Brain.executed`). What comes out: the primitives to
execute now (:meth:`Brain.control`) and messages to publish (:meth:`Brain.take_outputs`).

:func:`check_brain` is a conformance check in the spirit of Gymnasium's environment checker: it drives a brain
through a short scripted episode and says exactly what breaks the contract, before a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence, runtime_checkable

from .messages import BallDetection, DetectionFrame, EpisodeEvent, Message, RobotDetection, RobotPose


@runtime_checkable
class Brain(Protocol):
    """One robot's core (see the module docstring). Every method is called on one thread, in time order."""

    robot: str  # the robot it drives

    def on_detections(self, frame: DetectionFrame) -> None:
        """One camera frame's detections (every robot seen, the ball)."""

    def on_pose(self, pose: RobotPose) -> None:
        """One robot's vision pose (the ``robot/<id>/pose`` fan-out; no ball)."""

    def on_episode(self, event: EpisodeEvent) -> None:
        """A referee event: reset, start, goal, own goal, timeout, end."""

    def control(self, now: float) -> list[str]:
        """The primitives to execute now (usually none or one); called on every tick or control pass."""

    def executed(self, name: str, t_sent: float, t_end: float) -> None:
        """`name` (asked for by :meth:`control`) was sent at `t_sent` and runs until `t_end` (the robot's clock)."""

    def take_outputs(self) -> list[Message]:
        """Messages to publish, oldest first; the brain forgets them."""

    def clock_reset(self) -> None:
        """Time restarted (a new sim run): forget everything stamped with the old clock, keep what was learned."""

    def finish(self) -> None:
        """The run is over: flush what is still held (its last outputs come out of :meth:`take_outputs`)."""


# ---------------------------------------------------------------- the conformance check


@dataclass(frozen=True)
class BrainProblem:
    """One way a brain breaks the contract (``error``) or looks suspicious (``warning``)."""

    severity: str  # "error" | "warning"
    step: str  # what the check was doing
    message: str

    def __str__(self) -> str:
        return f"{self.severity}: {self.step}: {self.message}"


METHODS = ("on_detections", "on_pose", "on_episode", "control", "executed", "take_outputs", "clock_reset", "finish")


def _frame(seq: int, t: float, robot: str, x: float, y: float, theta: float, ball: tuple[float, float] | None,
           camera: str = "main") -> DetectionFrame:
    robots = [RobotDetection(robot, 0, x, y, theta, 0.9, 0.0, 0.0)]
    balls = [] if ball is None else [BallDetection(ball[0], ball[1], 0.9)]
    return DetectionFrame(seq, t, t, camera, robots, balls)


def check_brain(make: Callable[[], object], primitives: Sequence[str], *, robot: str = "me", dt: float = 1 / 30,
                seconds: float = 6.0) -> list[BrainProblem]:
    """Drive a fresh brain from ``make()`` through a scripted episode about `robot` and report what breaks.

    The script: frames before any episode (it must not act), a reset and a start, ``seconds`` of frames in which
    the robot moves as asked (a crude kinematic stand-in: each primitive nudges the pose) and the ball is seen
    then hidden, another robot's pose, a goal (it must stop), a clock reset, and the end. Every answer of
    ``control`` must be a list of names from `primitives`; outputs must be messages; nothing may raise.
    """
    problems: list[BrainProblem] = []

    def call(step: str, fn: Callable[[], object]) -> object:
        try:
            return fn()
        except Exception as exc:  # the point of the check: say which call raised, and what
            problems.append(BrainProblem("error", step, f"raised {type(exc).__name__}: {exc}"))
            return None

    brain = call("construct", make)
    if brain is None:
        return problems
    missing = [m for m in METHODS if not callable(getattr(brain, m, None))]
    if missing or not isinstance(getattr(brain, "robot", None), str):
        problems.append(BrainProblem("error", "interface", "missing " + ", ".join(missing or ["robot (a str)"]) +
                                     " (see protege.runtime.brain.Brain)"))
        return problems
    known = set(primitives)
    asked = 0

    def control(step: str, now: float, *, playing: bool) -> list[str]:
        nonlocal asked
        out = call(step, lambda: brain.control(now))  # type: ignore[attr-defined]
        if out is None:
            return []
        if not isinstance(out, list) or not all(isinstance(n, str) for n in out):
            problems.append(BrainProblem("error", step, f"control() must return a list of names, got {out!r}"))
            return []
        unknown = sorted(set(out) - known)
        if unknown:
            problems.append(BrainProblem("error", step, f"asked for {unknown}, not primitives of the body "
                                                        f"({', '.join(sorted(known))})"))
        if out and not playing:
            problems.append(BrainProblem("error", step, f"asked for {out} while no episode of its robot runs"))
        asked += len(out)
        return [n for n in out if n in known]

    def outputs(step: str) -> None:
        out = call(step, brain.take_outputs)  # type: ignore[attr-defined]
        if out is not None and (not isinstance(out, list) or not all(isinstance(m, Message) for m in out)):
            problems.append(BrainProblem("error", step, f"take_outputs() must return a list of messages, got {out!r}"))

    x, y, th, t, seq = -0.5, 0.0, 0.0, 0.0, 0
    for _ in range(3):
        call("detections before any episode", lambda: brain.on_detections(_frame(seq, t, robot, x, y, th, (0.2, 0.0))))
        control("control before any episode", t, playing=False)
        seq, t = seq + 1, t + dt
    for event in ("reset", "start"):
        call(f"{event} event", lambda event=event: brain.on_episode(EpisodeEvent(0, event, t, seed=1, robot=robot)))
    busy_until = -math.inf
    steps = int(seconds / dt)
    for i in range(steps):
        ball = (0.2, 0.0) if i < steps // 2 else None  # seen, then hidden
        call("detections while playing", lambda: brain.on_detections(_frame(seq, t, robot, x, y, th, ball)))
        call("another robot's pose", lambda: brain.on_pose(RobotPose("mate", seq, t, 0.5, 0.5, 1.0, 0.9, "main")))
        if t >= busy_until:
            for name in control("control while playing", t, playing=True):
                call("executed", lambda name=name: brain.executed(name, t, t + 0.2))
                busy_until = t + 0.2
                x += 0.01 * math.cos(th) if "forward" in name else 0.0
                th += 0.1 if "left" in name else (-0.1 if "right" in name else 0.0)
        outputs("outputs while playing")
        seq, t = seq + 1, t + dt
    call("goal event", lambda: brain.on_episode(EpisodeEvent(0, "goal", t, seed=1, robot=robot)))
    t += dt
    control("control after the goal", t, playing=False)
    call("clock_reset", brain.clock_reset)  # type: ignore[attr-defined]
    control("control after a clock reset", 0.0, playing=False)
    call("end event", lambda: brain.on_episode(EpisodeEvent(0, "end", dt)))
    call("finish", brain.finish)  # type: ignore[attr-defined]
    outputs("outputs at the end")
    if asked == 0:
        problems.append(BrainProblem("warning", "control while playing",
                                     f"asked for no primitive in {seconds:g} s of its own episode"))
    return problems

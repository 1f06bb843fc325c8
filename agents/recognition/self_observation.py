"""Self-observation's pure core: the imitator's own vision poses cut into one pose array per executed primitive.

The paper's first phase. The imitator executes random primitives (balanced,
so every primitive gets the same number of usable executions) from random
start poses and records what *vision* saw of itself. :class:`SelfObserver`
takes the imitator's own vision poses, what vision saw around it (ball, other
robots) and the times it sent commands, and cuts one pose array per
execution, ``[t_cmd - lead_frames frames, t_cmd + duration + settle]`` (the
pose captured at the command's own frame is the last one before motion).
An execution is dropped and counted when

* it started within ``wall_margin`` of a wall (a wall would stop the motion),
* the robot came within ``contact_margin`` of something vision saw (it hit it),
* vision missed frames in it or did not see its start,
* or the robot did not move: the command was lost (IR) -- the paper's filter.

Lost executions are counted but still handed to ``fit_poses`` (which drops
them again with the same thresholds), because they are what vision reports of
a robot standing still: the recogniser calibrates its idle test on them.

Who drives it: the imitator's brain in self-observe mode
(agents/imitator/brain.py, in a launched team or the in-process runner) and
:func:`protege.agents.imitator.learn_self.observe_in_process`. Training on
the result: agents/recognition/training.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from protege.agents.recognition.features import MIN_ROTATION, MIN_TRANSLATION, moved
from protege.runtime.geometry import DEFAULT_FIELD, FieldSpec

#: Why an execution was not used for training (keys of SelfObservation.dropped).
DROP_REASONS = ("near_wall", "contact", "unobserved", "incomplete", "no_move")


@dataclass(frozen=True)
class SelfObservationParams:
    """How self-observation runs; a team file's [imitator.self_observation] table overrides by field name."""

    executions: int = 40  # usable (moved, clean) executions wanted per primitive
    settle: float = 0.0  # s after the primitive's nominal end still recorded (the body coasting to a stop)
    lead_frames: int = 0  # extra camera frames recorded before the command's own frame (whose pose is the
    # start: the last one before motion). 0: measured best (bench_pipeline): a still lead frame taught the HMMs a
    # still start that back-to-back demonstrations never show, and twin segment accuracy fell from 100 to 91 %
    wall_margin: float = 0.15  # m; an execution starting closer than this to a wall is not used
    contact_margin: float = 0.02  # m; passing closer than this to the ball or a robot (edge to edge) = a hit
    other_robot_radius: float = 0.08  # m; footprint assumed for another robot: the camera shows hats, not bodies
    min_translation: float = MIN_TRANSLATION  # m; moved less than this (and turned less) = lost command
    min_rotation: float = MIN_ROTATION  # rad; see min_translation
    max_missing_frames: int = 0  # camera frames vision may miss inside an execution
    attempts_factor: float = 3.0  # give up after executions x primitives x this attempts
    seed: int = 0  # seed of the primitive choice and of the random starts
    progress_every: int = 20  # print one progress line every this many executions (0 = never)

    def __post_init__(self) -> None:
        if self.executions < 2:
            raise ValueError("self_observation.executions must be >= 2 (some are held out for testing)")
        if self.settle < 0 or self.wall_margin < 0 or self.contact_margin < 0:
            raise ValueError("self_observation.settle, wall_margin and contact_margin must be >= 0")
        if self.lead_frames < 0 or self.max_missing_frames < 0:
            raise ValueError("self_observation.lead_frames and max_missing_frames must be >= 0")
        if self.attempts_factor < 1.0:
            raise ValueError("self_observation.attempts_factor must be >= 1")


@dataclass(frozen=True)
class Command:
    """One primitive the imitator sent."""

    primitive: str
    t_cmd: float  # s, when it was sent (the imitator's clock: sim time under a sim clock)
    duration: float  # s, nominal


@dataclass
class SelfObservation:
    """What self-observation collected, and what it threw away."""

    kept: dict[str, list[np.ndarray]]  # primitive -> pose arrays (n, 4) of executions that moved
    lost: dict[str, list[np.ndarray]]  # primitive -> pose arrays of executions that did not move
    dropped: dict[str, dict[str, int]]  # primitive -> reason -> count
    executed: dict[str, int]  # primitive -> commands sent
    frame_period: float  # s between camera frames, as measured
    skipped: dict[str, int] = field(default_factory=dict)  # starts not used before a command was sent, by reason

    def training_data(self) -> dict[str, list[np.ndarray]]:
        """Input of PrimitiveRecognizer.fit_poses: kept and lost runs (it drops the lost ones itself, with the
        same thresholds, and uses them as vision's view of a robot standing still)."""
        return {p: list(self.kept.get(p, [])) + list(self.lost.get(p, [])) for p in self.executed}

    def counts(self) -> dict[str, Any]:
        total = {r: sum(d.get(r, 0) for d in self.dropped.values()) for r in DROP_REASONS}
        return {"executed": sum(self.executed.values()), "kept": {p: len(v) for p, v in self.kept.items()},
                "dropped": total, "skipped_starts": dict(self.skipped)}

    def summary(self) -> str:
        c = self.counts()
        kept = ", ".join(f"{p} {n}" for p, n in c["kept"].items())
        drops = ", ".join(f"{r} {n}" for r, n in c["dropped"].items() if n)
        skipped = ", ".join(f"{r} {n}" for r, n in self.skipped.items() if n)
        return (f"{c['executed']} executions; kept {kept}; dropped: {drops or 'none'}"
                + (f"; starts skipped: {skipped}" if skipped else ""))


def near_wall(x: float, y: float, margin: float, spec: FieldSpec = DEFAULT_FIELD) -> bool:
    """Is (x, y) closer than `margin` to a side wall or an end line? (Goal mouths count as walls: safer.)"""
    return abs(x) > spec.half_length - margin or abs(y) > spec.half_width - margin


class SelfObserver:
    """Cuts the imitator's own pose stream into one pose array per executed primitive.

    Feed it :meth:`add_pose` (own vision poses), :meth:`add_obstacle` (what
    else vision saw: ball, robots), :meth:`commanded` (each primitive sent);
    :meth:`collect` finalises the executions whose window has been fully
    observed. :meth:`next_primitive` keeps the primitives balanced.
    """

    def __init__(self, primitives: Mapping[str, float], params: SelfObservationParams = SelfObservationParams(),
                 *, robot_radius: float = 0.075, frame_period: float = 1.0 / 30.0,
                 field_spec: FieldSpec = DEFAULT_FIELD) -> None:
        if not primitives:
            raise ValueError("self-observation needs at least one primitive")
        self.durations = dict(primitives)  # primitive -> nominal duration (s)
        self.params = params
        self.robot_radius = robot_radius
        self.field = field_spec
        self._default_period = frame_period
        self._poses: list[tuple[float, float, float, float]] = []
        self._obstacles: list[tuple[float, float, float, float]] = []  # t, x, y, radius
        self._pending: list[Command] = []
        self.result = SelfObservation({p: [] for p in primitives}, {p: [] for p in primitives},
                                      {p: {r: 0 for r in DROP_REASONS} for p in primitives},
                                      {p: 0 for p in primitives}, frame_period)

    # ------------------------------------------------------------ input
    def add_pose(self, t: float, x: float, y: float, theta: float) -> None:
        if self._poses and t <= self._poses[-1][0]:
            return  # out of order or repeated: vision's stream is per frame, in order
        self._poses.append((float(t), float(x), float(y), float(theta)))

    def add_obstacle(self, t: float, x: float, y: float, radius: float) -> None:
        self._obstacles.append((float(t), float(x), float(y), float(radius)))

    def commanded(self, primitive: str, t_cmd: float) -> Command:
        if primitive not in self.durations:
            raise ValueError(f"{primitive!r} is not one of the primitives {sorted(self.durations)}")
        cmd = Command(primitive, float(t_cmd), self.durations[primitive])
        self._pending.append(cmd)
        self.result.executed[primitive] += 1
        return cmd

    def skip(self, reason: str) -> None:
        """Count a start that was not used before anything was sent (e.g. too close to a wall)."""
        self.result.skipped[reason] = self.result.skipped.get(reason, 0) + 1

    # ------------------------------------------------------------ decisions
    @property
    def frame_period(self) -> float:
        """Median interval of recent own poses (the camera's period), else the default."""
        if len(self._poses) >= 3:
            t = np.array([p[0] for p in self._poses[-60:]])
            d = np.diff(t)
            if d.size:
                return float(np.median(d))
        return self._default_period

    def poses_since(self, t: float) -> int:
        """How many own poses were seen at or after time `t`."""
        n = 0
        for q in reversed(self._poses):
            if q[0] < t - 1e-9:
                break
            n += 1
        return n

    def latest_pose(self) -> tuple[float, float, float, float] | None:
        return self._poses[-1] if self._poses else None

    def start_ok(self, x: float, y: float) -> bool:
        return not near_wall(x, y, self.params.wall_margin, self.field)

    def done(self) -> bool:
        """Every primitive has the wanted number of usable executions."""
        return all(len(v) >= self.params.executions for v in self.result.kept.values())

    def next_primitive(self, rng: np.random.Generator) -> str:
        """The primitive with the fewest usable + running executions (ties at random)."""
        running = {p: 0 for p in self.durations}
        for c in self._pending:
            running[c.primitive] += 1
        load = {p: len(self.result.kept[p]) + running[p] for p in self.durations}
        low = min(load.values())
        names = sorted(p for p, n in load.items() if n == low)
        return names[int(rng.integers(len(names)))]

    def window(self, cmd: Command) -> tuple[float, float]:
        period = self.frame_period
        return (cmd.t_cmd - self.params.lead_frames * period - 0.25 * period,
                cmd.t_cmd + cmd.duration + self.params.settle + 0.25 * period)

    # ------------------------------------------------------------ output
    def collect(self, now: float | None = None, *, final: bool = False) -> list[tuple[Command, str]]:
        """Finalise executions whose window ended by `now` (default: the newest pose); (command, outcome) each."""
        if now is None:
            now = self._poses[-1][0] if self._poses else -math.inf
        out = []
        keep = []
        for cmd in self._pending:
            a, b = self.window(cmd)
            if b <= now or final:
                out.append((cmd, self._finalise(cmd, a, b)))
            else:
                keep.append(cmd)
        self._pending = keep
        self._trim()
        return out

    def reset_stream(self) -> None:
        """A new placement (episode reset): finalise what is running, forget poses and obstacles."""
        self.collect(final=True)
        self._poses.clear()
        self._obstacles.clear()

    def _finalise(self, cmd: Command, a: float, b: float) -> str:
        p = self.params
        runs = [q for q in self._poses if a <= q[0] <= b]
        period = self.frame_period
        reason = ""
        if not runs or runs[0][0] > cmd.t_cmd + 0.25 * period:
            reason = "unobserved"
        else:
            arr = np.asarray(runs, dtype=float)
            expected = int(round((arr[-1, 0] - arr[0, 0]) / period)) + 1
            gaps = np.diff(arr[:, 0])
            missing = int(np.sum(np.maximum(np.round(gaps / period) - 1, 0)))
            if arr.shape[0] < 3 or missing > p.max_missing_frames or expected - arr.shape[0] > p.max_missing_frames \
                    or arr[-1, 0] < cmd.t_cmd + cmd.duration - 0.5 * period:
                reason = "incomplete"
            elif not self.start_ok(arr[0, 1], arr[0, 2]):
                reason = "near_wall"
            elif self._touched(arr):
                reason = "contact"
            elif not moved(arr, p.min_translation, p.min_rotation):
                reason = "no_move"
                self.result.lost[cmd.primitive].append(arr)
            else:
                self.result.kept[cmd.primitive].append(arr)
                self.result.frame_period = period
                return "kept"
        self.result.dropped[cmd.primitive][reason] += 1
        return reason

    def _touched(self, arr: np.ndarray) -> bool:
        if not self._obstacles:
            return False
        obs = np.asarray([o for o in self._obstacles if arr[0, 0] - 1e-6 <= o[0] <= arr[-1, 0] + 1e-6])
        if obs.size == 0:
            return False
        d = np.hypot(arr[:, 1][:, None] - obs[:, 1][None, :], arr[:, 2][:, None] - obs[:, 2][None, :])
        return bool(np.any(d < self.robot_radius + obs[:, 3][None, :] + self.params.contact_margin))

    def _trim(self) -> None:
        """Forget poses older than every running window (bounded memory on long runs)."""
        if self._pending:
            oldest = min(self.window(c)[0] for c in self._pending)
        elif self._poses:
            oldest = self._poses[-1][0] - 1.0
        else:
            return
        if len(self._poses) > 600:
            self._poses = [q for q in self._poses if q[0] >= oldest - 1.0]
        if len(self._obstacles) > 2000:
            self._obstacles = [o for o in self._obstacles if o[0] >= oldest - 1.0]

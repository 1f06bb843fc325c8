"""Self-observation: the imitator watches itself execute its own primitives, then trains its HMMs.

The paper's first phase. The imitator executes random primitives (balanced,
so every primitive gets the same number of usable executions) from random
start poses and records what *vision* saw of itself. :class:`SelfObserver` is
the pure core: it takes the imitator's own vision poses, what vision saw
around it (ball, other robots) and the times it sent commands, and cuts one
pose array per execution, ``[t_cmd - lead_frames frames, t_cmd + duration + settle]`` (the pose
captured at the command's own frame is the last one before motion).
An execution is dropped and counted when

* it started within ``wall_margin`` of a wall (a wall would stop the motion),
* the robot came within ``contact_margin`` of something vision saw (it hit it),
* vision missed frames in it or did not see its start,
* or the robot did not move: the command was lost (IR) -- the paper's filter.

Lost executions are counted but still handed to ``fit_poses`` (which drops
them again with the same thresholds), because they are what vision reports of
a robot standing still: the recogniser calibrates its idle test on them.

Drivers:

* :func:`observe_in_process`: the in-process sim harness, its camera renderer
  and the vision server's own pipeline (calibration from the rendered field
  markers, then the detector): real pixels, real detections, a seeded random
  start per execution, optionally through the lossy IR link.
* the imitator node's "self-observe" mode (agents/imitator_node.py), in a
  launched team (deploy/teams/learn-self.toml).

:func:`learn_self_command` is ``protege learn-self``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from protege.agents.features import MIN_ROTATION, MIN_TRANSLATION, moved
from protege.agents.recognizer import PrimitiveRecognizer, RecognizerParams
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


# ------------------------------------------------------------------ training and report


def train(observation: SelfObservation, recognizer_params: RecognizerParams = RecognizerParams(),
          params: SelfObservationParams = SelfObservationParams()) -> PrimitiveRecognizer:
    """fit_poses on what was observed, with the observer's no-move thresholds (so both filters agree)."""
    rp = dataclasses.replace(recognizer_params, min_translation=params.min_translation,
                             min_rotation=params.min_rotation)
    return PrimitiveRecognizer.fit_poses(observation.training_data(), rp)


def format_report(rec: PrimitiveRecognizer, observation: SelfObservation | None = None) -> str:
    """Held-out confusion matrix, accuracy and per-primitive summary, as text."""
    lines = []
    if observation is not None:
        lines.append("self-observation: " + observation.summary())
    rep = rec.report
    width = max(10, *(len(n) for n in rec.primitives))
    lines.append(f"held-out confusion ({rec.frame} frame; rows = executed, columns = recognised):")
    lines.append(" " * width + " " + " ".join(f"{n[:width]:>{width}}" for n in rec.primitives))
    for i, name in enumerate(rec.primitives):
        lines.append(f"{name:<{width}} " + " ".join(f"{int(v):>{width}}" for v in rep.confusion[i]))
    n = int(rep.confusion.sum())
    lines.append(f"held-out accuracy: {100 * rep.accuracy:.1f} % ({int(np.trace(rep.confusion))}/{n})")
    trained = rec.trained()
    for name in rec.primitives:
        s = rec.summaries[name]
        dx, dy, dth = s.mean_change
        lines.append(f"  {name:<{width}} trained={trained[name]!s:5} train {s.n_train} held-out {s.n_heldout} "
                     f"dropped {s.n_dropped}; mean change ({dx * 1000:+.1f} mm, {dy * 1000:+.1f} mm, "
                     f"{math.degrees(dth):+.1f} deg) over {s.mean_frames:.1f} frames ({s.mean_seconds:.3f} s)")
    return "\n".join(lines)


# ------------------------------------------------------------------ driver (a): in-process


def observe_in_process(params: SelfObservationParams = SelfObservationParams(), *, body: str = "wheeled",
                       camera: Mapping[str, Any] | None = None, ir: Mapping[str, Any] | bool | None = None,
                       robot: str = "imitator", hat: int = 0, sim: Mapping[str, Any] | None = None,
                       progress: Callable[[str], None] | None = None) -> SelfObservation:
    """Self-observation in the in-process sim: rendered frames -> the vision pipeline -> SelfObserver.

    ``camera``: CameraSpec fields (default: the default oblique camera);
    ``ir``: IRLinkParams fields for a lossy IR link (True = its defaults;
    None/False = a perfect wire); ``sim``: extra [sim] table fields.
    """
    from protege.hardware.ir_link import IRLinkParams
    from protege.hardware.profiles import profile as body_profile
    from protege.runtime.config import build_params
    from protege.sim.config import SimConfig
    from protege.sim.harness import DirectLink, Harness, IRLossLink
    from protege.vision_server.node import HatSpec, VisionConfig, VisionParams, VisionPipeline
    from protege.vision_server.sources import Frame

    prof = body_profile(body)
    cfg = SimConfig.from_dict({"robots": {robot: {"body": body, "hat": hat}},
                               "cameras": {"main": dict(camera or {})}, "sim": dict(sim or {})})
    if ir:
        link_params = build_params(IRLinkParams, {} if ir is True else dict(ir), "ir")
        link = IRLossLink({robot: prof}, link_params, seed=params.seed)
    else:
        link = DirectLink()
    rng = np.random.default_rng([params.seed, 0x5E1F])
    seeds = np.random.default_rng([params.seed, 0x57A7])
    harness = Harness(cfg, seed=int(seeds.integers(1 << 31)), link=link)
    pipeline = VisionPipeline(VisionConfig(team="self", hats=(HatSpec(robot, hat, prof.hat_height, prof.hat_size),),
                                           vision=VisionParams(calibration_frames=3, recalibrate=False)))
    observer = SelfObserver({n: p.duration for n, p in prof.primitives.items()}, params, robot_radius=prof.radius,
                            frame_period=cfg.clock.dt, field_spec=cfg.sim.field)
    ball_r = cfg.sim.field.ball_radius
    seq = [0]

    def look() -> None:
        harness.step()
        out = pipeline.process(Frame(seq[0], harness.t, harness.frame(), "main"))
        seq[0] += 1
        if out is None:
            return
        det, poses = out
        for pose in poses:
            if pose.robot == robot:
                observer.add_pose(pose.t_capture, pose.x, pose.y, pose.theta)
        for b in det.balls:
            observer.add_obstacle(det.t_capture, b.x, b.y, ball_r)

    while pipeline.detector is None and seq[0] < 50:  # calibrate the camera from the field markers first
        look()
    if pipeline.detector is None:
        raise RuntimeError("could not calibrate the in-process camera from the field markers")
    attempts = 0
    limit = int(math.ceil(params.executions * len(prof.primitives) * params.attempts_factor))
    t0 = time.monotonic()
    while not observer.done() and attempts < limit:
        harness.reset(int(seeds.integers(1 << 31)))
        observer.reset_stream()
        for _ in range(params.lead_frames + 1):
            look()
        start = observer.latest_pose()
        if start is None or start[0] < harness.t - 1e-6:
            observer.skip("unobserved")
            attempts += 1
            continue
        if not observer.start_ok(start[1], start[2]):
            observer.skip("near_wall")  # a new random start; this one costs nothing
            continue
        name = observer.next_primitive(rng)
        harness.execute(robot, name)
        observer.commanded(name, harness.t)
        end = harness.t + prof.primitive(name).duration + params.settle
        while harness.t < end + 0.5 * cfg.clock.dt:
            look()
        observer.collect(final=True)
        attempts += 1
        if progress is not None and params.progress_every and attempts % params.progress_every == 0:
            kept = sum(len(v) for v in observer.result.kept.values())
            progress(f"self-observation: {attempts} executions, {kept}/{params.executions * len(prof.primitives)} "
                     f"usable, {time.monotonic() - t0:.1f} s")
    return observer.result


# ------------------------------------------------------------------ the CLI: protege learn-self

#: The team file `protege learn-self` launches (sim + vision + the imitator in self-observe mode).
LEARN_SELF_TEAM = Path(__file__).resolve().parents[1] / "deploy" / "teams" / "learn-self.toml"
#: Episodes the launched team schedules per wanted execution (room for dropped ones).
EPISODE_HEADROOM = 1.3


def _print(text: str) -> None:
    print(text, flush=True)


def learn_self_command(args: Any) -> int:
    """``protege learn-self``: train the imitator's primitive models and save them to ``args.out``.

    ``--in-process``: the in-process harness (seconds). Otherwise: launch
    deploy/teams/learn-self.toml, whose imitator runs self-observation over
    zenoh, trains, prints its report and writes the model.
    """
    from protege.agents.recognizer import ModelFileError

    from protege.agents.imitator_node import ImitatorParams

    out = Path(args.out or ImitatorParams.model_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    chosen = {k: int(v) for k, v in (("executions", args.executions), ("seed", args.seed)) if v is not None}
    try:
        params = SelfObservationParams(**chosen)
    except ValueError as exc:
        print(f"protege learn-self: {exc}", file=sys.stderr)
        return 2
    if args.in_process:
        t0 = time.monotonic()
        obs = observe_in_process(params, robot=args.robot, progress=_print)
        rec = train(obs, params=params)
        rec.save(out)
        _print(format_report(rec, obs))
        _print(f"model saved to {out} ({time.monotonic() - t0:.1f} s)")
        return 0
    return _learn_self_launched(args, params, out, ModelFileError)


def _learn_self_launched(args: Any, params: SelfObservationParams, out: Path, model_error: type) -> int:
    import tomllib

    from protege.hardware.profiles import profile as body_profile
    from protege.runtime.config import ConfigError
    from protege.runtime.launcher import LaunchError, Launcher
    from protege.runtime.team import parse_team

    data = tomllib.loads(LEARN_SELF_TEAM.read_text())
    robots = data["robots"]
    if args.robot != "imitator":  # the imitator's id in the launched team
        robots[args.robot] = robots.pop("imitator")
        data["sim"]["episode_robot"] = args.robot
        nodes = data.get("nodes", {})
        if "imitator" in nodes:
            nodes[args.robot] = nodes.pop("imitator")
    body = robots[args.robot]["body"]
    n_prims = len(body_profile(body).primitives)
    data["episodes"]["count"] = int(math.ceil(params.executions * n_prims * EPISODE_HEADROOM))
    data["episodes"]["seed"] = params.seed + 1
    imitator = data.setdefault("imitator", {})
    imitator["model_path"] = str(out.resolve())
    so = imitator.setdefault("self_observation", {})
    so["executions"] = params.executions
    so["seed"] = params.seed
    zen = data.setdefault("zenoh", {})
    if args.router:
        zen["router"] = args.router
    else:
        zen["port"] = 0  # its own router on any free port: never collides with a running team
    if getattr(args, "zenoh_config", None):
        zen["config"] = args.zenoh_config
    try:
        team = parse_team(data, LEARN_SELF_TEAM)
    except ConfigError as exc:
        print(f"protege learn-self: {exc}", file=sys.stderr)
        return 2
    if out.exists():
        out.unlink()  # so a stale model can never pass for this run's
    launcher = Launcher(team)
    _print(f"protege learn-self: launching {LEARN_SELF_TEAM.name} ({data['episodes']['count']} episodes, "
           f"{params.executions} usable executions per primitive wanted)")
    try:
        result = launcher.run()
    except LaunchError as exc:
        print(f"protege learn-self: {exc}", file=sys.stderr)
        return 1
    if result.exit_code != 0:
        print(f"protege learn-self: the team failed ({result.reason}); logs in {result.run_dir}", file=sys.stderr)
        return result.exit_code
    try:
        PrimitiveRecognizer.load(out)
    except model_error as exc:
        print(f"protege learn-self: the team ended but no usable model was written: {exc}", file=sys.stderr)
        return 1
    _print(f"model saved to {out}")
    return 0

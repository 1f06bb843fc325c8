"""Demonstrator controllers ("skills"): pick the next primitive from what vision saw.

A skill is a pure decision rule: given the robot's :class:`WorldView` (vision
only), its own id, its :class:`BodyProfile` and a random generator, it names
one primitive of that body to run next, or ``None`` to stand still. The robot
node asks again each time the previous primitive has finished. Skills may keep
a little state between calls (a push in progress, a loop being driven); they
forget it on :meth:`reset` at each episode start.

The demonstrators of the experiment differ in skill as much as in body:

``expert``    positions behind the ball relative to the +x goal and pushes it in;
``looping``   the same, but drives pointless loops on the way (the paper's example);
``humanoid``  the expert for the legged body: side-steps to line up, steps over
              the ball when it lies between the robot and its approach point;
``clumsy``    the expert with a probability of a random wrong move;
``saboteur``  the expert aiming at its own goal (-x);
``random``    uniform random primitives (also the imitator's self-observation).

A team file names one of these, or a custom class as ``"module:Class"``
(see :func:`make_skill`).
"""

from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, Protocol, runtime_checkable

from ...hardware.profiles import BodyProfile
from ...runtime.registry import Registry, RegistryError
from ...runtime.config import build_params
from ...runtime.geometry import FieldSpec, Pose2D, wrap_angle
from ..worldview import (
    Observation,
    WorldView,
    attacked_goal,
    ball_frame,
    bearing_to,
    distance,
    goal_direction,
    own_goal,
)


class SkillError(ValueError):
    """A skill that cannot be built or cannot drive this body."""


@runtime_checkable
class Skill(Protocol):
    """What the robot node needs of a controller."""

    name: str

    def decide(self, view: WorldView, me: str, profile: BodyProfile, rng: Any) -> str | None:
        """The next primitive of `profile` to execute, or None to idle."""
        ...


# ---------------------------------------------------------------- params


@dataclass(frozen=True)
class ExpertParams:
    """Tuning of the expert positioning-and-pushing controller (all lengths in m, angles in rad)."""

    target_goal: str = "attacked"  # "attacked" (+x) or "own" (-x): which net the ball is pushed into
    aim_depth: float = 0.75  # aim at this fraction of the net's depth behind the goal line
    aim_post_margin: float = 0.10  # aim at least this far inside either post ...
    aim_margin_fade: float = 0.30  # ... shrinking to a ball radius as the ball comes this close to the goal line
    approach_gap: float = 0.06  # free space between robot and ball at the approach point behind the ball
    side_clearance: float = 0.08  # extra clearance when driving around the ball
    position_tolerance: float = 0.04  # how close to the approach point counts as there (raised to 0.75 step)
    heading_tolerance: float = 0.25  # heading error accepted before driving on (raised to 0.55 turn step)
    push_enter_angle: float = 0.30  # max angle between me->ball and ball->goal to start a push
    push_exit_angle: float = 0.60  # a push is abandoned when that angle grows beyond this
    push_exit_distance: float = 0.25  # ... or when the ball is this much farther than the approach point
    push_lead: float = 0.5  # while pushing, aim this many contact distances behind the ball on its goal line
    backward_range: float = 0.12  # a target this close and dead behind is reached by reversing
    max_pose_age: float = 0.5  # s; an older pose of myself or of the ball means "I do not know"
    stuck_window: int = 8  # driving moves in a row that must get me (or the ball) somewhere ... (0 = never)
    stuck_distance: float = 0.03  # ... at least this far, else I am stuck: back off and turn
    stuck_backoff: int = 3  # backward moves of that escape
    search_backward_steps: int = 3  # ball lost from sight (often hidden by me): back off this many steps ...
    search_cycle: int = 5  # ... then turn for the rest of this many decisions, and repeat (0 = just idle)
    wall_margin: float = 0.01  # targets are kept this far (plus my radius) inside the walls
    lateral_tolerance: float = 0.025  # legged: lateral offset from the push line fixed by side-stepping
    side_step_range: float = 0.20  # legged: a target this close and mostly sideways is reached by side-steps
    step_over_range: float = 0.06  # legged: step over when the ball's near edge is this close ahead


@dataclass(frozen=True)
class LoopingParams(ExpertParams):
    """The expert plus pointless loops on the way to the ball."""

    loop_interval: int = 10  # primitives of approach between two loops
    max_loops: int = 2  # loops per episode
    loop_min_ball_distance: float = 0.40  # only loop when the ball is at least this far away


@dataclass(frozen=True)
class HumanoidParams(ExpertParams):
    """The expert for a legged body (same fields; separate so a team file can tune it alone)."""


@dataclass(frozen=True)
class ClumsyParams(ExpertParams):
    """The expert that sometimes does something else."""

    wrong_move_probability: float = 0.25  # chance that a decision is replaced by another random primitive


@dataclass(frozen=True)
class SaboteurParams(ExpertParams):
    """The expert pushing toward its own goal."""

    target_goal: str = "own"


@dataclass(frozen=True)
class RandomParams:
    """Uniform random primitives."""

    idle_probability: float = 0.0  # chance of standing still for one decision instead


# ---------------------------------------------------------------- helpers


def _random_unit(rng: Any) -> float:
    return float(rng.random())


def _random_index(rng: Any, n: int) -> int:
    if hasattr(rng, "integers"):  # numpy Generator
        return int(rng.integers(n))
    return int(rng.randrange(n))  # random.Random


@dataclass(frozen=True)
class Moves:
    """The primitive names a controller steers with, found in a body profile by name."""

    forward: str
    backward: str
    turn_left: str
    turn_right: str
    side_left: str | None
    side_right: str | None
    step_over: str | None
    forward_step: float  # m, nominal advance of `forward`
    turn_step: float  # rad, nominal turn of `turn_left`
    side_step: float  # m, nominal sideways step (0 without side-steps)
    step_over_advance: float  # m, nominal advance of `step_over`

    @classmethod
    def of(cls, profile: BodyProfile) -> "Moves":
        prims = profile.primitives

        def pick(*names: str, required: bool = True) -> str | None:
            for n in names:
                if n in prims:
                    return n
            if required:
                raise SkillError(f"{profile.kind} body has none of the primitives {', '.join(names)}; "
                                 f"it has: {', '.join(sorted(prims))}")
            return None

        fwd = pick("forward", "step_forward")
        back = pick("backward", "step_backward")
        left = pick("turn_left")
        right = pick("turn_right")
        sl = pick("side_step_left", required=False)
        sr = pick("side_step_right", required=False)
        over = pick("step_over", required=False)
        assert fwd and back and left and right
        return cls(
            forward=fwd, backward=back, turn_left=left, turn_right=right,
            side_left=sl, side_right=sr, step_over=over,
            forward_step=abs(prims[fwd].nominal[0]) or 0.03,
            turn_step=abs(prims[left].nominal[2]) or 0.3,
            side_step=abs(prims[sl].nominal[1]) if sl else 0.0,
            step_over_advance=abs(prims[over].nominal[0]) if over else 0.0,
        )


def _clamp_to_field(x: float, y: float, spec: FieldSpec, margin: float) -> tuple[float, float]:
    return (max(-spec.half_length + margin, min(spec.half_length - margin, x)),
            max(-spec.half_width + margin, min(spec.half_width - margin, y)))


def _in_field(x: float, y: float, spec: FieldSpec, margin: float) -> bool:
    return abs(x) <= spec.half_length - margin and abs(y) <= spec.half_width - margin


@dataclass(frozen=True)
class PushGeometry:
    """The geometry of one decision, computed once (vision-derived only)."""

    pose: Pose2D
    ball: Observation
    goal: tuple[float, float]
    ux: float  # unit vector ball -> goal
    uy: float
    along: float  # my position along the ball->goal line, relative to the ball (<0: behind it)
    lateral: float  # my offset left of that line
    contact: float  # centre distance at which I touch the ball
    offset: float  # centre distance of the approach point behind the ball
    approach: tuple[float, float]  # the approach point
    ball_dist: float
    misalign: float  # angle between me->ball and ball->goal

    def point(self, along: float, lateral: float) -> tuple[float, float]:
        """A point in the ball's goal-aligned frame, in field coordinates."""
        return (self.ball.x + along * self.ux - lateral * self.uy, self.ball.y + along * self.uy + lateral * self.ux)


def push_geometry(view: WorldView, me: str, profile: BodyProfile, params: ExpertParams) -> PushGeometry | None:
    """Everything the expert needs, or None when my pose or the ball is unknown or stale."""
    mine = view.robot(me, params.max_pose_age)
    ball = view.ball_seen(params.max_pose_age)
    if mine is None or ball is None:
        return None
    spec = view.field_spec
    mouth = attacked_goal(spec) if params.target_goal == "attacked" else own_goal(spec)
    # aim inside the net, not at the mouth: a ball on the goal line still has a line to push along
    depth = params.aim_depth * spec.goal_depth
    # ... at the part of the mouth nearest the ball's line (kept off the posts): the shortest push that scores
    # near the goal line a ball already between the posts is pushed straight in: the margin fades out
    to_line = abs(mouth[0] - ball.x)
    least = spec.ball_radius + 0.005
    fade = min(1.0, to_line / params.aim_margin_fade) if params.aim_margin_fade > 0 else 1.0
    margin = least + max(0.0, params.aim_post_margin - least) * fade
    half_open = max(0.0, spec.goal_width / 2.0 - margin)
    goal = (mouth[0] + math.copysign(depth, mouth[0]), max(-half_open, min(half_open, ball.y)))
    pose = mine.pose
    ux, uy = goal_direction(ball, goal)
    along, lateral = ball_frame(pose, ball, goal)
    contact = profile.radius + spec.ball_radius
    offset = contact + params.approach_gap
    margin = profile.radius + params.wall_margin
    approach = _clamp_to_field(ball.x - ux * offset, ball.y - uy * offset, spec, margin)
    bd = distance(pose.x, pose.y, ball.x, ball.y)
    to_ball = math.atan2(ball.y - pose.y, ball.x - pose.x)
    misalign = abs(wrap_angle(to_ball - math.atan2(uy, ux))) if bd > 1e-9 else math.pi
    return PushGeometry(pose, ball, goal, ux, uy, along, lateral, contact, offset, approach, bd, misalign)


# ---------------------------------------------------------------- the expert


def _ball_in_way(s: PushGeometry) -> bool:
    """True when the straight walk from me to the approach point would run into the ball."""
    ax, ay = s.pose.x, s.pose.y
    bx, by = s.approach
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    if length2 < 1e-12:
        return False
    k = ((s.ball.x - ax) * dx + (s.ball.y - ay) * dy) / length2
    if not 0.0 < k < 1.0:
        return False
    return distance(ax + k * dx, ay + k * dy, s.ball.x, s.ball.y) < s.contact


class ExpertSkill:
    """Get behind the ball on the goal-ball line, face it, and push it into the goal.

    Differential bodies drive around the ball (never through it) to the
    approach point, turn to the ball and push, steering as the ball drifts.
    Legged bodies do the same with their own moves: they line up by
    side-stepping and step over the ball when it is in their way.
    """

    name = "expert"
    params_type: type = ExpertParams

    def __init__(self, params: ExpertParams | None = None) -> None:
        self.params = params if params is not None else self.params_type()
        if self.params.target_goal not in ("attacked", "own"):
            raise SkillError(f"target_goal must be 'attacked' or 'own', not {self.params.target_goal!r}")
        self.pushing = False  # hysteresis: once pushing, keep pushing until clearly misaligned
        self.phase = "idle"  # last decision's phase, for status and tests
        self._blind = 0  # consecutive decisions without a fresh ball
        self._track: collections.deque = collections.deque(maxlen=max(1, self.params.stuck_window))
        self._escape: list[str] = []  # the rest of a back-off after getting stuck

    def reset(self) -> None:
        self.pushing = False
        self.phase = "idle"
        self._blind = 0
        self._track.clear()
        self._escape = []

    def _search(self, view: WorldView, me: str, profile: BodyProfile) -> str | None:
        """The ball is not in sight but I am: back off (I am probably hiding it from the camera), then turn."""
        p = self.params
        if view.robot(me, p.max_pose_age) is None or view.ball is None or p.search_cycle <= 0:
            self.phase = "blind"  # I am not seen myself, or the ball never was: nothing sensible to do
            return None
        moves = Moves.of(profile)
        step = self._blind % p.search_cycle
        self._blind += 1
        self.phase = "search"
        return moves.backward if step < p.search_backward_steps else moves.turn_left

    def decide(self, view: WorldView, me: str, profile: BodyProfile, rng: Any) -> str | None:
        s = push_geometry(view, me, profile, self.params)
        if s is None:
            self.pushing = False
            return self._search(view, me, profile)
        self._blind = 0
        moves = Moves.of(profile)
        if self._escape:
            self.phase = "unstick"
            return self._escape.pop(0)
        if profile.drive == "legged":
            choice = self._decide_legged(s, moves, view.field_spec, profile)
        else:
            choice = self._decide_differential(s, moves, view.field_spec, profile)
        return self._unstick(s, choice, moves, rng)

    def _unstick(self, s: PushGeometry, choice: str, moves: Moves, rng: Any) -> str:
        """Driving but going nowhere (against a post, a wall, another robot): back off, turn, try again."""
        p = self.params
        if p.stuck_window <= 0 or choice not in (moves.forward, moves.side_left, moves.side_right):
            return choice
        self._track.append((s.pose.x, s.pose.y, s.ball.x, s.ball.y))
        if len(self._track) < p.stuck_window:
            return choice
        (x0, y0, bx0, by0), (x1, y1, bx1, by1) = self._track[0], self._track[-1]
        moved = math.hypot(x1 - x0, y1 - y0)  # net progress: shuffling to and fro does not count
        ball_moved = math.hypot(bx1 - bx0, by1 - by0)
        if moved >= p.stuck_distance or ball_moved >= p.stuck_distance:
            return choice
        self._track.clear()
        self.pushing = False
        turn = moves.turn_left if _random_unit(rng) < 0.5 else moves.turn_right
        self._escape = [moves.backward] * p.stuck_backoff + [turn]
        self.phase = "unstick"
        return self._escape.pop(0)

    # -------------------------------------------------- shared planning
    def _update_pushing(self, s: PushGeometry, moves: Moves) -> bool:
        p = self.params
        pos_tol = max(p.position_tolerance, 0.75 * moves.forward_step)
        if self.pushing:
            if (s.along > -0.5 * s.contact or s.misalign > p.push_exit_angle
                    or s.ball_dist > s.offset + p.push_exit_distance):
                self.pushing = False
        else:
            near = s.ball_dist <= s.offset + 2.0 * pos_tol
            at_point = distance(s.pose.x, s.pose.y, *s.approach) <= pos_tol
            if s.along < -0.5 * s.contact and s.misalign <= p.push_enter_angle and (near or at_point):
                self.pushing = True
        return self.pushing

    def _waypoint(self, s: PushGeometry, spec: FieldSpec, profile: BodyProfile) -> tuple[tuple[float, float], str]:
        """Where to drive next on the way to the approach point, without driving through the ball."""
        p = self.params
        margin = profile.radius + p.wall_margin
        # "behind the ball" relative to the approach point actually reachable (a wall may have pulled it in),
        # with hysteresis so the robot does not flip between approaching and going round
        approach_along = (s.approach[0] - s.ball.x) * s.ux + (s.approach[1] - s.ball.y) * s.uy
        behind = min(0.8 * approach_along, -0.5 * s.contact)
        if self.phase in ("approach", "face"):
            behind = min(0.6 * approach_along, -0.5 * s.contact)
        if s.along <= behind:
            return s.approach, "approach"
        side_off = s.contact + p.side_clearance
        side = 1.0 if s.lateral >= 0 else -1.0
        # go round on the side that fits inside the field
        if not _in_field(*s.point(0.0, side * side_off), spec, margin) and _in_field(
                *s.point(0.0, -side * side_off), spec, margin):
            side = -side
        if abs(s.lateral) >= s.contact + 0.5 * p.side_clearance:
            target = s.point(-s.offset, side * side_off)  # beside and behind the ball
            phase = "round"
        else:
            target = s.point(min(max(s.along, 0.0), s.offset), side * side_off)  # step aside first
            phase = "aside"
        return _clamp_to_field(*target, spec, margin), phase

    def _steer(self, pose: Pose2D, target: tuple[float, float], moves: Moves, heading_tol: float,
               allow_backward: bool = True) -> str:
        b = bearing_to(pose, *target)
        d = distance(pose.x, pose.y, *target)
        if abs(b) <= heading_tol:
            return moves.forward
        if allow_backward and abs(b) >= math.pi - heading_tol and d <= self.params.backward_range:
            return moves.backward
        return moves.turn_left if b > 0 else moves.turn_right

    def _heading_tol(self, moves: Moves) -> float:
        return max(self.params.heading_tolerance, 0.55 * moves.turn_step)

    # -------------------------------------------------- differential drive
    def _decide_differential(self, s: PushGeometry, moves: Moves, spec: FieldSpec, profile: BodyProfile) -> str:
        tol = self._heading_tol(moves)
        if self._update_pushing(s, moves):
            self.phase = "push"
            # aim a little behind the ball on its line to the goal: the contact then pushes the ball back onto it
            lead = self.params.push_lead * s.contact
            return self._steer(s.pose, (s.ball.x - s.ux * lead, s.ball.y - s.uy * lead), moves, tol,
                               allow_backward=False)
        target, self.phase = self._waypoint(s, spec, profile)
        pos_tol = max(self.params.position_tolerance, 0.75 * moves.forward_step)
        if self.phase == "approach" and distance(s.pose.x, s.pose.y, *target) <= pos_tol:
            # at the approach point (perhaps clamped by a wall, so not aligned): face the ball and go
            self.phase = "face"
            return self._steer(s.pose, (s.ball.x, s.ball.y), moves, tol, allow_backward=False)
        return self._steer(s.pose, target, moves, tol)

    # -------------------------------------------------- legged body
    def _decide_legged(self, s: PushGeometry, moves: Moves, spec: FieldSpec, profile: BodyProfile) -> str:
        p = self.params
        tol = self._heading_tol(moves)
        can_side_step = bool(moves.side_left and moves.side_right)
        goal_heading = math.atan2(s.uy, s.ux)
        heading_err = wrap_angle(goal_heading - s.pose.theta)
        local_ball = s.pose.to_local(Pose2D(s.ball.x, s.ball.y, 0.0))
        approach_along = (s.approach[0] - s.ball.x) * s.ux + (s.approach[1] - s.ball.y) * s.uy
        behind = s.along < -0.5 * s.contact
        well_behind = s.along <= min(0.8 * approach_along, -0.5 * s.contact)
        near = s.ball_dist <= s.offset + p.side_step_range
        keep_pushing = self.pushing and behind and s.misalign <= p.push_exit_angle
        if near and can_side_step and (well_behind or keep_pushing):
            # line up: face the goal direction, side-step onto the ball's line, walk it in
            self.pushing = True
            if abs(heading_err) > tol:
                self.phase = "face"
                return moves.turn_left if heading_err > 0 else moves.turn_right
            lead = p.push_lead * s.contact
            local_lead = s.pose.to_local(Pose2D(s.ball.x - s.ux * lead, s.ball.y - s.uy * lead, 0.0))
            if abs(local_lead.y) > p.lateral_tolerance:
                self.phase = "line_up"
                return moves.side_left if local_lead.y > 0 else moves.side_right
            self.phase = "push"
            return moves.forward
        self.pushing = False
        in_way = _ball_in_way(s)
        if in_way and moves.step_over:
            # the ball lies between me and my approach point: walk straight at the point, stepping over the ball
            b = bearing_to(s.pose, *s.approach)
            if abs(b) > tol:
                self.phase = "turn_to_point"
                return moves.turn_left if b > 0 else moves.turn_right
            ahead = local_ball.x > 0.0 and abs(local_ball.y) < s.contact
            if ahead and local_ball.x - s.contact <= p.step_over_range:
                self.phase = "step_over"
                return moves.step_over
            self.phase = "to_point"
            return moves.forward
        if in_way:
            target, self.phase = self._waypoint(s, spec, profile)  # no step-over: walk round the ball
        else:
            target, self.phase = s.approach, "approach"
        local = s.pose.to_local(Pose2D(*target, 0.0))
        d = math.hypot(local.x, local.y)
        if can_side_step and d <= p.side_step_range and abs(local.y) > abs(local.x) \
                and abs(local.y) > p.lateral_tolerance:
            self.phase = "side_step"
            return moves.side_left if local.y > 0 else moves.side_right
        return self._steer(s.pose, target, moves, tol)


class HumanoidSkill(ExpertSkill):
    """The expert on a legged body; refuses a body without side-steps and step-over."""

    name = "humanoid"
    params_type = HumanoidParams

    def decide(self, view: WorldView, me: str, profile: BodyProfile, rng: Any) -> str | None:
        moves = Moves.of(profile)
        if profile.drive != "legged" or not (moves.side_left and moves.side_right and moves.step_over):
            raise SkillError(f"the humanoid skill needs a legged body with side_step_left/right and step_over; "
                             f"{profile.kind} has: {', '.join(sorted(profile.primitives))}")
        return super().decide(view, me, profile, rng)


class SaboteurSkill(ExpertSkill):
    """The expert's skill put to the wrong use: it scores in its own goal (-x)."""

    name = "saboteur"
    params_type = SaboteurParams


class LoopingSkill(ExpertSkill):
    """The expert that drives a full pointless loop every so often on the way to the ball."""

    name = "looping"
    params_type = LoopingParams
    params: LoopingParams

    def __init__(self, params: LoopingParams | None = None) -> None:
        super().__init__(params)
        self._loop: list[str] = []
        self._since_loop = 0
        self.loops = 0

    def reset(self) -> None:
        super().reset()
        self._loop = []
        self._since_loop = 0
        self.loops = 0

    def decide(self, view: WorldView, me: str, profile: BodyProfile, rng: Any) -> str | None:
        if self._loop:
            self.phase = "loop"
            return self._loop.pop(0)
        choice = super().decide(view, me, profile, rng)
        if choice is None:
            return None
        p = self.params
        approaching = not self.pushing and self.phase in ("approach", "round", "aside")
        far = self._ball_distance(view, me) >= p.loop_min_ball_distance
        if approaching:
            self._since_loop += 1
        if approaching and far and self._since_loop >= p.loop_interval and self.loops < p.max_loops:
            moves = Moves.of(profile)
            turn = moves.turn_left if _random_unit(rng) < 0.5 else moves.turn_right
            n = math.ceil(2 * math.pi / moves.turn_step)
            self._loop = [m for _ in range(n) for m in (moves.forward, turn)]
            self._since_loop = 0
            self.loops += 1
            self.phase = "loop"
            return self._loop.pop(0)
        return choice

    def _ball_distance(self, view: WorldView, me: str) -> float:
        mine, ball = view.robot(me), view.ball_seen()
        if mine is None or ball is None:
            return 0.0
        return distance(mine.x, mine.y, ball.x, ball.y)


class ClumsySkill(ExpertSkill):
    """The expert, but a fraction of its decisions are replaced by a random other primitive."""

    name = "clumsy"
    params_type = ClumsyParams
    params: ClumsyParams

    def __init__(self, params: ClumsyParams | None = None) -> None:
        super().__init__(params)
        if not 0.0 <= self.params.wrong_move_probability <= 1.0:
            raise SkillError(f"wrong_move_probability must be in [0, 1], not {self.params.wrong_move_probability}")
        self.wrong_moves = 0

    def decide(self, view: WorldView, me: str, profile: BodyProfile, rng: Any) -> str | None:
        choice = super().decide(view, me, profile, rng)
        if choice is None or _random_unit(rng) >= self.params.wrong_move_probability:
            return choice
        others = [n for n in sorted(profile.primitives) if n != choice]
        if not others:
            return choice
        self.wrong_moves += 1
        self.phase = "wrong"
        return others[_random_index(rng, len(others))]


class RandomSkill:
    """Uniform random primitives of the body, blind to the world."""

    name = "random"
    params_type: type = RandomParams

    def __init__(self, params: RandomParams | None = None) -> None:
        self.params = params if params is not None else RandomParams()
        if not 0.0 <= self.params.idle_probability <= 1.0:
            raise SkillError(f"idle_probability must be in [0, 1], not {self.params.idle_probability}")
        self.phase = "random"

    def reset(self) -> None:
        pass

    def decide(self, view: WorldView, me: str, profile: BodyProfile, rng: Any) -> str | None:
        if self.params.idle_probability > 0 and _random_unit(rng) < self.params.idle_probability:
            return None
        names = sorted(profile.primitives)
        return names[_random_index(rng, len(names))]


# ---------------------------------------------------------------- registry

#: Entry-point group through which other packages add named skills (name = "module:Class").
ENTRY_POINT_GROUP = "protege.skills"
#: The named skills; a team file may also name any class as "module:Class" (runtime/registry.py).
SKILLS: dict[str, str] = {name: f"{__name__}:{cls}" for name, cls in (
    ("expert", "ExpertSkill"), ("looping", "LoopingSkill"), ("humanoid", "HumanoidSkill"), ("clumsy", "ClumsySkill"),
    ("saboteur", "SaboteurSkill"), ("random", "RandomSkill"))}


def _is_skill_class(obj: object) -> str:
    if not isinstance(obj, type):
        return "is not a class"
    if not callable(getattr(obj, "decide", None)):
        return f"{obj.__name__} has no decide(view, me, profile, rng) method"
    return ""


REGISTRY = Registry("skill", ENTRY_POINT_GROUP, SKILLS, check=_is_skill_class, allow_paths=True)


def known_skills() -> list[str]:
    """The names a team file may use for a skill (besides "module:Class")."""
    return REGISTRY.names()


def params_from_mapping(params_type: type, values: Mapping[str, Any] | None, where: str) -> Any:
    """Build a frozen params dataclass from a team file's table, naming any bad field and the allowed ones."""
    return build_params(params_type, values, where)


def skill_class(name: str) -> type:
    """The class of a named skill (built-in or from the entry-point group), or of one given as "module:Class"."""
    try:
        return REGISTRY.load(name)
    except RegistryError as exc:
        raise SkillError(str(exc)) from None


def make_skill(name: str, params: Mapping[str, Any] | None = None) -> Skill:
    """Build a skill by name with parameter overrides (a team file's table, by field name).

    A custom class either declares ``params_type`` (a dataclass; it is then
    built with ``cls(params_type(**params))``) or takes the params as keyword
    arguments.
    """
    cls = skill_class(name)
    params_type = getattr(cls, "params_type", None)
    if params_type is not None and dataclasses.is_dataclass(params_type):
        skill = cls(params_from_mapping(params_type, params, "skill_params"))
    else:
        try:
            skill = cls(**dict(params or {}))
        except TypeError as exc:
            raise SkillError(f"skill {name!r} cannot be built with parameters {dict(params or {})}: {exc}") from exc
    if not getattr(skill, "name", None):
        try:
            skill.name = name
        except AttributeError:
            pass
    return skill

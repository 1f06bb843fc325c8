"""What a robot knows of the world: only what the vision server published.

A :class:`WorldView` folds :class:`~protege.runtime.messages.DetectionFrame`
and :class:`~protege.runtime.messages.RobotPose` messages into the latest
observation of every robot (by id) and of the ball, each with the capture time
it was seen at, so a controller can tell a fresh pose from a stale one. It never
sees ground truth: the robot node feeds it vision messages only, and tests can
build one by hand.

The helpers below express the soccer geometry every controller needs: where the
ball is relative to me, the point behind the ball on the line from the goal I
attack through the ball, and how far the ball is from that goal. The team
attacks the goal at +x; the own goal is at -x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..runtime.geometry import DEFAULT_FIELD, FieldSpec, Pose2D, wrap_angle
from ..runtime.messages import DetectionFrame, RobotPose


@dataclass(frozen=True)
class Observation:
    """One thing seen by the camera: where, facing where, when, how sure."""

    x: float
    y: float
    theta: float  # rad; 0.0 for the ball (a ball has no heading)
    t: float  # capture time, s (sim time under a sim clock)
    confidence: float = 1.0
    camera: str = ""

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y, self.theta)

    def age(self, now: float) -> float:
        """Seconds since this was captured (never negative)."""
        return max(0.0, now - self.t)


@dataclass(frozen=True)
class WorldViewParams:
    """How vision messages are folded into the view."""

    min_ball_confidence: float = 0.2  # ball detections below this are ignored
    min_robot_confidence: float = 0.2  # robot detections below this are ignored
    ball_jump_limit: float = 0.6  # m; with several balls in one frame, the one nearest the last ball wins within this


@dataclass
class WorldView:
    """Latest vision-derived pose of every robot and of the ball.

    ``now`` is the time the view is evaluated at: the newest capture time seen,
    or a later time set by :meth:`advance` (the robot node advances it with its
    clock, so an old pose ages even when no new frame arrives).
    """

    field_spec: FieldSpec = DEFAULT_FIELD
    params: WorldViewParams = WorldViewParams()
    robots: dict[str, Observation] = field(default_factory=dict)
    ball: Observation | None = None
    now: float = 0.0
    frames: int = 0  # detection frames folded in
    rejected: int = 0  # observations ignored (low confidence, out of order, unnamed)

    # ------------------------------------------------------------ updates
    def advance(self, now: float) -> None:
        """Move the evaluation time forward (never back)."""
        self.now = max(self.now, now)

    def observe_robot(self, robot_id: str, x: float, y: float, theta: float, t: float,
                      confidence: float = 1.0, camera: str = "") -> bool:
        """Fold in one robot observation; an older or unsure one than what we have is ignored."""
        if not robot_id or confidence < self.params.min_robot_confidence or not _finite(x, y, theta, t):
            self.rejected += 1
            return False
        old = self.robots.get(robot_id)
        if old is not None and t < old.t:
            self.rejected += 1
            return False
        self.robots[robot_id] = Observation(x, y, wrap_angle(theta), t, confidence, camera)
        self.advance(t)
        return True

    def observe_ball(self, x: float, y: float, t: float, confidence: float = 1.0, camera: str = "") -> bool:
        if confidence < self.params.min_ball_confidence or not _finite(x, y, t):
            self.rejected += 1
            return False
        if self.ball is not None and t < self.ball.t:
            self.rejected += 1
            return False
        self.ball = Observation(x, y, 0.0, t, confidence, camera)
        self.advance(t)
        return True

    def update_detections(self, frame: DetectionFrame) -> None:
        """Fold in one camera frame: every named robot, and the most plausible ball."""
        self.frames += 1
        for det in frame.robots:
            self.observe_robot(det.id, det.x, det.y, det.theta, frame.t_capture, det.confidence, frame.camera)
        balls = [b for b in frame.balls if b.confidence >= self.params.min_ball_confidence]
        if not balls:
            return
        if self.ball is not None and len(balls) > 1:
            # several orange blobs: prefer the one continuing the track, else the surest
            near = [b for b in balls if math.hypot(b.x - self.ball.x, b.y - self.ball.y) <= self.params.ball_jump_limit]
            if near:
                best = min(near, key=lambda b: math.hypot(b.x - self.ball.x, b.y - self.ball.y))
            else:
                best = max(balls, key=lambda b: b.confidence)
        else:
            best = max(balls, key=lambda b: b.confidence)
        self.observe_ball(best.x, best.y, frame.t_capture, best.confidence, frame.camera)

    def update_pose(self, message: RobotPose) -> None:
        """Fold in one per-robot pose (the vision server's fan-out)."""
        self.observe_robot(message.robot, message.x, message.y, message.theta, message.t_capture,
                           message.confidence, message.camera)

    def forget(self, before: float | None = None) -> None:
        """Drop every observation (an episode reset moved everything), or only those captured before `before`."""
        if before is None:
            self.robots.clear()
            self.ball = None
            return
        self.robots = {rid: obs for rid, obs in self.robots.items() if obs.t >= before}
        if self.ball is not None and self.ball.t < before:
            self.ball = None

    # ------------------------------------------------------------ queries
    def robot(self, robot_id: str, max_age: float | None = None) -> Observation | None:
        """The latest observation of `robot_id`, or None if never seen or older than `max_age`."""
        obs = self.robots.get(robot_id)
        if obs is None or (max_age is not None and obs.age(self.now) > max_age):
            return None
        return obs

    def ball_seen(self, max_age: float | None = None) -> Observation | None:
        """The latest ball observation, or None if never seen or older than `max_age`."""
        if self.ball is None or (max_age is not None and self.ball.age(self.now) > max_age):
            return None
        return self.ball

    def staleness(self) -> dict[str, float]:
        """Age in seconds of every robot's and the ball's latest observation (key "ball" for the ball)."""
        out = {rid: obs.age(self.now) for rid, obs in self.robots.items()}
        if self.ball is not None:
            out["ball"] = self.ball.age(self.now)
        return out

    def attacked_goal(self) -> tuple[float, float]:
        return attacked_goal(self.field_spec)

    def own_goal(self) -> tuple[float, float]:
        return own_goal(self.field_spec)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


# ---------------------------------------------------------------- geometry helpers


def attacked_goal(spec: FieldSpec = DEFAULT_FIELD) -> tuple[float, float]:
    """Centre of the goal mouth the team attacks (+x)."""
    return (spec.half_length, 0.0)


def own_goal(spec: FieldSpec = DEFAULT_FIELD) -> tuple[float, float]:
    """Centre of the team's own goal mouth (-x)."""
    return (-spec.half_length, 0.0)


def distance(ax: float, ay: float, bx: float, by: float) -> float:
    return math.hypot(bx - ax, by - ay)


def bearing_to(pose: Pose2D, x: float, y: float) -> float:
    """Angle (rad, CCW positive) from the pose's heading to the point: 0 = dead ahead, +pi/2 = to the left."""
    return wrap_angle(math.atan2(y - pose.y, x - pose.x) - pose.theta)


def ball_distance(pose: Pose2D, ball: Observation) -> float:
    return distance(pose.x, pose.y, ball.x, ball.y)


def ball_bearing(pose: Pose2D, ball: Observation) -> float:
    return bearing_to(pose, ball.x, ball.y)


def ball_to_goal_distance(ball: Observation, goal: tuple[float, float] = attacked_goal()) -> float:
    """Distance from the ball to the centre of the goal mouth (the usefulness measure 'ball closer to goal')."""
    return distance(ball.x, ball.y, goal[0], goal[1])


def goal_direction(ball: Observation, goal: tuple[float, float]) -> tuple[float, float]:
    """Unit vector from the ball toward the goal (+x when the ball sits on the goal mouth)."""
    dx, dy = goal[0] - ball.x, goal[1] - ball.y
    n = math.hypot(dx, dy)
    if n < 1e-9:
        return (1.0 if goal[0] >= 0 else -1.0, 0.0)
    return (dx / n, dy / n)


def behind_ball_point(ball: Observation, goal: tuple[float, float], offset: float,
                      spec: FieldSpec | None = None, margin: float = 0.0) -> tuple[float, float]:
    """The point `offset` metres behind the ball on the goal-ball line: stand here, face the ball, push.

    With `spec`, the point is clamped into the field `margin` metres from the walls
    (a ball by a wall has its ideal point outside the field).
    """
    ux, uy = goal_direction(ball, goal)
    px, py = ball.x - ux * offset, ball.y - uy * offset
    if spec is not None:
        px = max(-spec.half_length + margin, min(spec.half_length - margin, px))
        py = max(-spec.half_width + margin, min(spec.half_width - margin, py))
    return (px, py)


def ball_frame(pose: Pose2D, ball: Observation, goal: tuple[float, float]) -> tuple[float, float]:
    """Where I stand relative to the ball along the ball-goal line: (along, lateral).

    `along` < 0 means I am behind the ball (on the side away from the goal);
    `lateral` > 0 means I am to the left of the line when looking toward the goal.
    """
    ux, uy = goal_direction(ball, goal)
    rx, ry = pose.x - ball.x, pose.y - ball.y
    return (rx * ux + ry * uy, -rx * uy + ry * ux)

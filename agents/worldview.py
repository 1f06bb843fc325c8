"""What a robot knows of the world: only what the vision server published.

A :class:`WorldView` folds :class:`~protege.runtime.messages.DetectionFrame`
and :class:`~protege.runtime.messages.RobotPose` messages into the latest
observation of every robot (by id) and of the ball, each with the capture time
it was seen at, so a controller can tell a fresh pose from a stale one. It never
sees ground truth: the robot node feeds it vision messages only, and tests can
build one by hand.

The ball is *tracked*, not just remembered: a tall robot often hides it from
the oblique camera exactly while it plays it. :class:`BallTrack` estimates the
ball's velocity from successive sightings and, while the ball is unseen,
predicts it (constant velocity with the carpet's friction decay, bounced off the
field walls, pushed ahead by any robot that walks into it), saying how old the
last sighting is and how sure the estimate is (``seen_t``, ``sigma``). Skills
keep reading ``view.ball`` / :meth:`WorldView.ball_seen`: while the prediction
is trusted they get the predicted ball, stamped with the time it describes;
once it is not (too long unseen, too uncertain), they get the last sighting
with its own, old, capture time, i.e. "I do not know".

The helpers below express the soccer geometry every controller needs: where the
ball is relative to me, the point behind the ball on the line from the goal I
attack through the ball, and how far the ball is from that goal. The team
attacks the goal at +x; the own goal is at -x.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

from ..runtime.geometry import DEFAULT_FIELD, FieldSpec, Pose2D, wrap_angle
from ..runtime.messages import DetectionFrame, RobotPose


@dataclass(frozen=True)
class Observation:
    """One thing seen by the camera: where, facing where, when, how sure."""

    x: float
    y: float
    theta: float  # rad; 0.0 for the ball (a ball has no heading)
    t: float  # time the estimate describes, s (sim time under a sim clock); the capture time when seen
    confidence: float = 1.0
    camera: str = ""
    seen_t: float | None = None  # capture time of the sighting it rests on (None: this is that sighting, = t)
    sigma: float = 0.0  # m, 1-sigma position uncertainty of the estimate (0: as measured)
    vx: float = 0.0  # m/s, estimated velocity (the ball only)
    vy: float = 0.0

    @property
    def predicted(self) -> bool:
        """True when this is a motion-model prediction, not a sighting."""
        return self.seen_t is not None and self.seen_t < self.t

    @property
    def last_seen(self) -> float:
        """Capture time of the sighting behind this estimate."""
        return self.t if self.seen_t is None else self.seen_t

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y, self.theta)

    def age(self, now: float) -> float:
        """Seconds between the time this estimate describes and `now` (never negative)."""
        return max(0.0, now - self.t)

    def seen_age(self, now: float) -> float:
        """Seconds since the ball (or robot) was last actually seen (never negative)."""
        return max(0.0, now - self.last_seen)


#: s of an unseen ball's motion integrated at most in one go: far beyond its stop (from 2 m/s it rolls under 4 s)
#: and the prediction's hold time, so only a gap that is no real gap (a forged clock jump) is shortened.
MAX_ROLL_SPAN = 60.0


@dataclass(frozen=True)
class WorldViewParams:
    """How vision messages are folded into the view."""

    min_ball_confidence: float = 0.2  # ball detections below this are ignored
    min_robot_confidence: float = 0.2  # robot detections below this are ignored
    ball_jump_limit: float = 0.6  # m; with several balls in one frame, the one nearest the last ball wins within this
    track_ball: bool = True  # predict an unseen ball (False: the ball is only ever the last sighting)
    ball_hold_time: float = 8.0  # s an unseen ball is predicted for at most ...
    ball_max_sigma: float = 0.12  # m ... and while its uncertainty stays below this
    ball_sigma_seen: float = 0.003  # m, uncertainty of a clear sighting ...
    ball_sigma_occluded: float = 0.015  # m ... plus this much times (1 - confidence): a half-hidden ball's centroid
    ball_sigma_floor: float = 0.006  # m, the prediction is never taken as surer than this against a sighting
    ball_gate: float = 0.015  # m; a sighting this far (and ball_gate_sigmas sigmas) from the prediction replaces it
    ball_gate_sigmas: float = 2.5
    ball_sigma_rate: float = 0.003  # m/s, growth of the uncertainty of an unseen ball at rest and untouched
    ball_sigma_roll: float = 0.1  # uncertainty added per metre the model rolls the ball on its own ...
    ball_sigma_push: float = 0.3  # ... and per metre a robot pushes it
    ball_velocity_gain: float = 0.5  # smoothing of the velocity from successive sightings (1 = last difference)
    ball_velocity_gap: float = 0.2  # s; sightings farther apart than this do not make a velocity (it restarts at 0)
    ball_max_speed: float = 2.0  # m/s; faster differences are vision glitches, clipped
    ball_min_roll_speed: float = 0.15  # m/s; a slower ball is taken to be at rest (a pushed ball stops with its
    # pusher, and a half-hidden ball's shifting blob fakes a few cm/s)
    ball_linear_damping: float = 0.4  # 1/s, speed-proportional loss of a rolling ball (the carpet's drag)
    ball_rolling_decel: float = 0.25  # m/s^2, constant rolling resistance
    ball_stop_speed: float = 0.005  # m/s below which the predicted ball stops
    ball_wall_restitution: float = 0.6  # a predicted ball bounces off a wall keeping this share of its speed
    prediction_step: float = 1.0 / 30.0  # s, integration step of the prediction
    robot_radius: float = 0.075  # m, footprint radius of a robot whose radius the view was not told
    pusher_max_age: float = 0.3  # s; only robots seen this recently push the predicted ball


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
    now: float = 0.0
    frames: int = 0  # detection frames folded in
    rejected: int = 0  # observations ignored, in all (``ignored`` says why)
    ignored: dict[str, int] = field(default_factory=dict)  # why -> count: low_confidence/<robot>, stale/<robot>, ...
    radii: dict[str, float] = field(default_factory=dict)  # robot id -> footprint radius (m), when known
    track: "BallTrack | None" = None  # the ball's track (None until the ball is first seen)

    # ------------------------------------------------------------ updates
    def advance(self, now: float) -> None:
        """Move the evaluation time forward (never back)."""
        self.now = max(self.now, now)

    def observe_robot(self, robot_id: str, x: float, y: float, theta: float, t: float,
                      confidence: float = 1.0, camera: str = "") -> bool:
        """Fold in one robot observation; an older or unsure one than what we have is ignored."""
        if not robot_id:
            return self._ignore("unnamed")
        if not _finite(x, y, theta, t):
            return self._ignore(f"not_finite/{robot_id}")
        if confidence < self.params.min_robot_confidence:
            return self._ignore(f"low_confidence/{robot_id}")
        old = self.robots.get(robot_id)
        if old is not None and t < old.t:
            return self._ignore(f"out_of_order/{robot_id}")
        self.robots[robot_id] = Observation(x, y, wrap_angle(theta), t, confidence, camera)
        self.advance(t)
        return True

    def observe_ball(self, x: float, y: float, t: float, confidence: float = 1.0, camera: str = "") -> bool:
        """Fold in one ball sighting; an older one than the last sighting, or an unsure one, is ignored."""
        if not _finite(x, y, t):
            return self._ignore("not_finite/ball")
        if confidence < self.params.min_ball_confidence:
            return self._ignore("low_confidence/ball")
        if self.track is None:
            self.track = BallTrack(self.params)
        if not self.track.see(x, y, t, confidence, camera, self._pushers(t), self.field_spec):
            return self._ignore("implausible/ball")  # older than the track, or a jump it cannot have made
        self.advance(t)
        return True

    def _ignore(self, why: str) -> bool:
        self.rejected += 1
        self.ignored[why] = self.ignored.get(why, 0) + 1
        return False

    @property
    def ball(self) -> Observation | None:
        """The ball now: a fresh sighting, a trusted prediction (``predicted``), or the last sighting."""
        if self.track is None:
            return None
        if not self.params.track_ball:
            return self.track.last
        return self.track.estimate(self.now, self._pushers(self.now), self.field_spec)

    def _pushers(self, now: float) -> list["Pusher"]:
        """Every robot seen recently enough (before `now`) to have moved the ball."""
        return [Pusher(obs.x, obs.y, obs.theta, self.radii.get(rid, self.params.robot_radius))
                for rid, obs in self.robots.items() if obs.age(now) <= self.params.pusher_max_age]

    def update_detections(self, frame: DetectionFrame) -> None:
        """Fold in one camera frame: every named robot, and the most plausible ball."""
        self.frames += 1
        for det in frame.robots:
            self.observe_robot(det.id, det.x, det.y, det.theta, frame.t_capture, det.confidence, frame.camera)
        balls = [b for b in frame.balls if b.confidence >= self.params.min_ball_confidence]
        if not balls:
            # unseen this frame: carry the prediction forward with the robots just seen, so a push follows their path
            if self.track is not None and self.params.track_ball:
                self.track.advance(frame.t_capture, self._pushers(frame.t_capture), self.field_spec)
            return
        current = self.ball
        if current is not None and len(balls) > 1:
            # several orange blobs: prefer the one continuing the track, else the surest
            near = [b for b in balls if math.hypot(b.x - current.x, b.y - current.y) <= self.params.ball_jump_limit]
            if near:
                best = min(near, key=lambda b: math.hypot(b.x - current.x, b.y - current.y))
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
            self.track = None
            return
        self.robots = {rid: obs for rid, obs in self.robots.items() if obs.t >= before}
        if self.track is not None and self.track.last.t < before:
            self.track = None

    # ------------------------------------------------------------ queries
    def robot(self, robot_id: str, max_age: float | None = None) -> Observation | None:
        """The latest observation of `robot_id`, or None if never seen or older than `max_age`."""
        obs = self.robots.get(robot_id)
        if obs is None or (max_age is not None and obs.age(self.now) > max_age):
            return None
        return obs

    def ball_seen(self, max_age: float | None = None, max_sigma: float | None = None) -> Observation | None:
        """The ball estimate, or None if never seen, older than `max_age` or less sure than `max_sigma` (m).

        A trusted prediction describes `now`, so its age is 0: a skill asking for
        a fresh ball gets it while the ball is hidden; ``seen_age`` and ``sigma``
        say how old and how sure it is.
        """
        ball = self.ball
        if ball is None or (max_age is not None and ball.age(self.now) > max_age):
            return None
        if max_sigma is not None and ball.sigma > max_sigma:
            return None
        return ball

    def ball_estimate(self, now: float | None = None, hold: float | None = None) -> tuple[float, float, float] | None:
        """The ball to learn and act on, as (x, y, seconds unseen): a sighting, the tracker's trusted
        prediction while a robot hides it, else the last sighting (its age says how old); None when never seen
        or unseen for longer than `hold` (default ``ball_hold_time``). The one estimate the imitator's
        situations use, for what demonstrators met and for what it plays on."""
        t = self.now if now is None else now
        hold = self.params.ball_hold_time if hold is None else hold
        if self.track is None or t - self.track.last.t > hold:
            return None
        b = self.ball
        return None if b is None else (b.x, b.y, b.seen_age(t))

    def staleness(self) -> dict[str, float]:
        """Seconds since every robot and the ball (key "ball") were last actually seen."""
        out = {rid: obs.age(self.now) for rid, obs in self.robots.items()}
        if self.track is not None:
            out["ball"] = self.track.last.seen_age(self.now)
        return out

    def attacked_goal(self) -> tuple[float, float]:
        return attacked_goal(self.field_spec)

    def own_goal(self) -> tuple[float, float]:
        return own_goal(self.field_spec)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


# ---------------------------------------------------------------- the ball's track


class BallTrack:
    """The ball's last sighting, its velocity, and a prediction for when it is hidden.

    The motion model is the sim's own picture of a ball on carpet: it keeps
    rolling at its estimated velocity, slowed by a speed-proportional drag and a
    constant rolling resistance until it stops; it bounces off the walls (not
    across a goal mouth); and a robot seen to overlap it pushes it out to contact
    (a hidden ball is most often hidden by the robot walking it forward). The
    prediction is advanced incrementally, frame by frame as robot poses arrive,
    so a push follows the pusher's path rather than jumping to wherever its
    centre ends up. The uncertainty grows with the time unseen and with every
    metre the model moves the ball; beyond the hold time or the maximum
    uncertainty the prediction is not trusted and the track answers with the
    last sighting.
    """

    def __init__(self, params: WorldViewParams) -> None:
        self.params = params
        self.last: Observation = Observation(0.0, 0.0, 0.0, -math.inf)
        self.vx = 0.0
        self.vy = 0.0
        self.sightings = 0
        # the running prediction: position, velocity, uncertainty, the time it describes
        self._x = self._y = self._vx = self._vy = 0.0
        self._sigma = 0.0
        self._t = -math.inf

    def see(self, x: float, y: float, t: float, confidence: float, camera: str,
            pushers: Sequence["Pusher"] = (), spec: FieldSpec = DEFAULT_FIELD) -> bool:
        """Fold in a sighting at capture time `t`; False if it is older than the last one.

        A sighting is weighed against the prediction by how sure each is: a
        half-hidden ball (low confidence: less of its area is visible) has its
        centroid pulled off the centre by centimetres, so it only nudges a good
        prediction, while a clear sighting, or one far from the prediction
        (kicked, or re-placed), is taken as it is.
        """
        p = self.params
        if t < self.last.t:
            return False
        noise = p.ball_sigma_seen + p.ball_sigma_occluded * (1.0 - max(0.0, min(1.0, confidence)))
        if self.sightings:
            self.advance(t, pushers, spec)
            prior = max(self._sigma, p.ball_sigma_floor)
            innovation = math.hypot(x - self._x, y - self._y)
            gate = max(p.ball_gate, p.ball_gate_sigmas * math.hypot(prior, noise))
            gain = 1.0 if innovation > gate else prior * prior / (prior * prior + noise * noise)
            fx, fy = self._x + gain * (x - self._x), self._y + gain * (y - self._y)
            sigma = math.sqrt(1.0 - gain) * prior if gain < 1.0 else noise
        else:
            fx, fy, sigma = x, y, noise
        dt = t - self.last.t
        if self.sightings and 1e-6 < dt <= p.ball_velocity_gap:
            vx, vy = (fx - self.last.x) / dt, (fy - self.last.y) / dt
            speed = math.hypot(vx, vy)
            if speed > p.ball_max_speed:
                vx, vy = vx * p.ball_max_speed / speed, vy * p.ball_max_speed / speed
            g = p.ball_velocity_gain
            self.vx += g * (vx - self.vx)
            self.vy += g * (vy - self.vy)
        elif dt > p.ball_velocity_gap or not self.sightings:
            self.vx = self.vy = 0.0  # after a gap the velocity is unknown: start again from rest
        self.last = Observation(fx, fy, 0.0, t, confidence, camera, sigma=sigma, vx=self.vx, vy=self.vy)
        self.sightings += 1
        rolling = math.hypot(self.vx, self.vy) >= p.ball_min_roll_speed
        self._x, self._y = fx, fy
        self._vx, self._vy = (self.vx, self.vy) if rolling else (0.0, 0.0)
        self._sigma = sigma
        self._t = t
        return True

    def trusted(self, now: float) -> bool:
        """Whether the prediction may still stand in for a sighting at `now`."""
        p = self.params
        return now - self.last.t <= p.ball_hold_time and self._sigma <= p.ball_max_sigma

    def advance(self, now: float, pushers: Sequence[Pusher], spec: FieldSpec) -> None:
        """Move the prediction forward to `now`: roll, bounce, and let `pushers` push it."""
        p = self.params
        if now <= self._t + 1e-9 or self.sightings == 0:
            return
        dt = now - self._t
        # rolled for at most MAX_ROLL_SPAN: a ball stops within seconds, and a longer gap (a jump of the clock to
        # tick 10^12: 10^12 steps) costs no more steps than that; below it, the same steps as ever
        span = min(dt, MAX_ROLL_SPAN)
        n = max(1, math.ceil(span / p.prediction_step))
        h = span / n
        x, y, vx, vy = self._x, self._y, self._vx, self._vy
        rolled = pushed = 0.0
        for _ in range(n):
            speed = math.hypot(vx, vy)
            if speed > 0.0:
                new_speed = max(0.0, speed - (p.ball_linear_damping * speed + p.ball_rolling_decel) * h)
                if new_speed < p.ball_stop_speed:
                    new_speed = 0.0
                k = new_speed / speed
                nx, ny = x + 0.5 * (vx + vx * k) * h, y + 0.5 * (vy + vy * k) * h
                vx, vy = vx * k, vy * k
                rolled += math.hypot(nx - x, ny - y)
                x, y = nx, ny
                x, y, vx, vy = _bounce(x, y, vx, vy, spec, p.ball_wall_restitution)
        # a robot standing where the model puts the ball has pushed it: out to contact, away from its centre
        for pu in pushers:
            reach = pu.radius + spec.ball_radius
            d = math.hypot(x - pu.x, y - pu.y)
            if d < reach:
                # on the centre (a jump in the pose stream) the push goes the way the robot faces
                ux, uy = ((x - pu.x) / d, (y - pu.y) / d) if d > 1e-6 else (math.cos(pu.theta), math.sin(pu.theta))
                nx, ny = pu.x + ux * reach, pu.y + uy * reach
                pushed += math.hypot(nx - x, ny - y)
                x, y = nx, ny
                vx = vy = 0.0  # a pushed ball moves with its pusher, it is not rolling on its own
        x, y, _, _ = _bounce(x, y, 0.0, 0.0, spec, 0.0)
        self._x, self._y, self._vx, self._vy = x, y, vx, vy
        self._sigma += p.ball_sigma_rate * dt + p.ball_sigma_roll * rolled + p.ball_sigma_push * pushed
        self._t = now

    def estimate(self, now: float, pushers: Sequence[Pusher], spec: FieldSpec) -> Observation:
        """The ball at `now`: the sighting itself, a trusted prediction, or (untrusted) the last sighting."""
        last = self.last
        if now <= last.t + 1e-9:
            return last
        self.advance(now, pushers, spec)
        if not self.trusted(now):
            return last
        p = self.params
        confidence = last.confidence * max(0.0, 1.0 - self._sigma / p.ball_max_sigma) if p.ball_max_sigma > 0 else 0.0
        return Observation(self._x, self._y, 0.0, self._t, confidence, last.camera, seen_t=last.t, sigma=self._sigma,
                           vx=self._vx, vy=self._vy)


@dataclass(frozen=True)
class Pusher:
    """A robot that may move a hidden ball: where it stands, which way it faces, how big it is."""

    x: float
    y: float
    theta: float
    radius: float


def _bounce(x: float, y: float, vx: float, vy: float, spec: FieldSpec, restitution: float
            ) -> tuple[float, float, float, float]:
    """Keep a predicted ball inside the walls (into a goal mouth it may go on), reflecting its velocity."""
    r = spec.ball_radius
    ymax = spec.half_width - r
    if y > ymax:
        y, vy = 2 * ymax - y, -abs(vy) * restitution
    elif y < -ymax:
        y, vy = -2 * ymax - y, abs(vy) * restitution
    in_mouth = abs(y) <= spec.goal_width / 2.0 - r
    xmax = spec.half_length + (spec.goal_depth if in_mouth else 0.0) - r
    if x > xmax:
        x, vx = 2 * xmax - x, -abs(vx) * restitution
    elif x < -xmax:
        x, vx = -2 * xmax - x, abs(vx) * restitution
    return (max(-xmax, min(xmax, x)), max(-ymax, min(ymax, y)), vx, vy)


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

"""The value of being somewhere near the ball, found by planning on the imitator's own models.

The situation that matters most for pushing a ball to a goal is where the robot stands relative to the ball and
to the line from the ball to the goal. :class:`ApproachMap` grids that relative place (along the ball->goal
line, across it, and the robot's heading against it) and runs value iteration over it with what the imitator
learned: its own primitives' effects (self-observation) and the ball's response to contact (learned from every
piece seen near the ball, its own practice included), scored by the paper's usefulness criteria (the ball
toward the goal, the robot toward the ball). Nobody wrote down where to stand: a place is worth what the
learned models say the best sequence of primitives from there earns, so a robot on the wrong side of the ball
goes around it because pushing from there was seen to move the ball the wrong way. Walls, goals and the ball's
place on the field are left to the decision's rollouts (agents/acting/predictive.py). Pure numpy.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Mapping, Protocol

import numpy as np


class BallResponse(Protocol):
    """How the ball moves when a primitive meets it (agents/acting/predictive.py ContactModel)."""

    def predict(self, primitive: str, fwd: np.ndarray, lat: np.ndarray, travel: float) -> np.ndarray: ...


class Contact(BallResponse, Protocol):
    def digest(self) -> bytes: ...


_CACHE: dict[str, "ApproachMap"] = {}
_CACHE_SIZE = 4


@dataclass(frozen=True)
class ApproachParams:
    """The grid and the horizon of the approach map (defaults: ActingParams' approach_* and value_half_life)."""

    extent: float  # m; places up to this far from the ball along and across the ball->goal line
    cell: float  # m
    headings: int  # heading bins
    half_life: float  # s; usefulness this far ahead counts half
    sweeps: int  # value-iteration sweeps at most
    tolerance: float = 1e-5  # ... it stops when no value changed more than this in a sweep

    def __post_init__(self) -> None:
        if not (self.extent > self.cell > 0 and self.headings >= 4 and self.half_life > 0 and self.sweeps >= 1):
            raise ValueError("acting: need approach_extent > approach_cell > 0, approach_headings >= 4, "
                             "value_half_life > 0 and approach_sweeps >= 1")


@dataclass
class ApproachMap:
    """Value of each (along, across, heading) place of the robot in the ball->goal frame (see the module)."""

    params: ApproachParams
    values: np.ndarray  # (n, n, headings)
    primitives: tuple[str, ...]
    axis: np.ndarray = field(repr=False)  # grid coordinates along each of the two position axes

    sweeps: int = 0  # value-iteration sweeps it took
    speed: float = 0.1  # m/s, the imitator's fastest primitive: beyond the grid, a place is worth its projection
    # onto the grid's edge, discounted by the time to drive there

    @classmethod
    def cached(cls, effects: Mapping[str, tuple[tuple[float, float, float], float]], contact: "Contact", *,
               radius: float, ball_radius: float, ball_weight: float, robot_weight: float,
               params: ApproachParams) -> "ApproachMap":
        """:meth:`build`, or the map last built from the same models (a policy is rebuilt every episode; the
        models change only while learning)."""
        key = hashlib.sha1(repr((sorted(effects.items()), radius, ball_radius, ball_weight, robot_weight,
                                 params)).encode() + contact.digest()).hexdigest()
        hit = _CACHE.get(key)
        if hit is None:
            hit = cls.build(effects, contact, radius=radius, ball_radius=ball_radius, ball_weight=ball_weight,
                            robot_weight=robot_weight, params=params)
            _CACHE[key] = hit
            while len(_CACHE) > _CACHE_SIZE:
                _CACHE.pop(next(iter(_CACHE)))
        return hit

    @classmethod
    def build(cls, effects: Mapping[str, tuple[tuple[float, float, float], float]], contact: BallResponse, *,
              radius: float, ball_radius: float, ball_weight: float, robot_weight: float,
              params: ApproachParams) -> "ApproachMap":
        """Value iteration on the grid: each primitive moves the robot by its mean effect; where the learned
        response says the ball moves, the ball moves and the robot's place relative to it with it; a move into
        the ball with no learned response is blocked (the robot stays, its heading turns)."""
        p = params
        axis = np.arange(-p.extent, p.extent + 1e-9, p.cell)
        n, h = len(axis), p.headings
        u, v, k = np.meshgrid(axis, axis, np.arange(h), indexing="ij")
        phi = k * (2 * math.pi / h) - math.pi
        u, v, phi = u.ravel(), v.ravel(), phi.ravel()
        names = tuple(effects)
        contact_at = radius + ball_radius
        lam = math.log(2.0) / p.half_life
        speed = max((abs(e[0][0]) / max(e[1], 1e-3) for e in effects.values()), default=0.0) or 0.1
        nxt = np.zeros((len(u), len(names), 8), dtype=np.int64)
        wts = np.zeros((len(u), len(names), 8))
        reward = np.zeros((len(u), len(names)))
        disc = np.zeros(len(names))
        c, s = np.cos(phi), np.sin(phi)
        # the ball in the robot's frame: ahead of its front edge and to its side
        fwd = c * (-u) + s * (-v) - radius - ball_radius
        lat = -s * (-u) + c * (-v)
        dist = np.hypot(u, v)
        for a, name in enumerate(names):
            (dx, dy, dth), dur = effects[name]
            disc[a] = math.exp(-lam * max(dur, 1e-3))
            nu, nv = u + c * dx - s * dy, v + s * dx + c * dy
            push = contact.predict(name, fwd, lat, dx)  # ball shift, robot frame
            bu, bv = c * push[:, 0] - s * push[:, 1], s * push[:, 0] + c * push[:, 1]
            moved = np.hypot(bu, bv) > 1e-6
            nu, nv = nu - bu, nv - bv  # the place is relative to where the ball went
            blocked = ~moved & (np.hypot(nu, nv) < contact_at - 0.005) & (np.hypot(nu, nv) < dist)
            nu, nv = np.where(blocked, u, nu), np.where(blocked, v, nv)
            nphi = (phi + dth + math.pi) % (2 * math.pi) - math.pi
            reward[:, a] = ball_weight * bu - robot_weight * (np.hypot(nu, nv) - dist)
            pu, pv, far = _project(nu, nv, p, lam, speed)
            nxt[:, a], wts[:, a] = _corners(pu, pv, nphi, axis, p)
            wts[:, a] *= far[:, None]
        values = np.zeros(len(u))
        sweeps = 0
        for sweeps in range(1, p.sweeps + 1):
            new = (reward + disc[None, :] * (values[nxt] * wts).sum(axis=2)).max(axis=1)
            settled = float(np.abs(new - values).max()) <= p.tolerance
            values = new
            if settled:
                break
        return cls(p, values.reshape(n, n, h), names, axis, sweeps, speed)

    def value(self, states: np.ndarray, goal: tuple[float, float]) -> np.ndarray:
        """The value of rows [x, y, theta, ball_x, ball_y] (0 where there is no ball)."""
        s = np.asarray(states, dtype=float).reshape(-1, 5)
        out = np.zeros(len(s))
        ok = np.all(np.isfinite(s), axis=1)
        if not ok.any():
            return out
        x, y, th, bx, by = (s[ok, i] for i in range(5))
        g = np.arctan2(goal[1] - by, goal[0] - bx)
        cg, sg = np.cos(g), np.sin(g)
        rx, ry = x - bx, y - by
        u, v = cg * rx + sg * ry, -sg * rx + cg * ry
        phi = (th - g + math.pi) % (2 * math.pi) - math.pi
        u, v, far = _project(u, v, self.params, math.log(2.0) / self.params.half_life, self.speed)
        out[ok] = far * _interpolate(self.values, u, v, phi, self.axis, self.params)
        return out


def _project(u: np.ndarray, v: np.ndarray, p: ApproachParams, lam: float,
             speed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Places beyond the grid's inscribed circle moved onto it toward the ball, with the discount of the time
    it takes to drive that far (so farther is always worth less, and the way in is toward the ball)."""
    edge = p.extent - p.cell
    d = np.hypot(u, v)
    k = np.where(d > edge, edge / np.maximum(d, 1e-12), 1.0)
    return u * k, v * k, np.exp(-lam * np.maximum(d - edge, 0.0) / speed)


def _corners(u: np.ndarray, v: np.ndarray, phi: np.ndarray, axis: np.ndarray,
             p: ApproachParams) -> tuple[np.ndarray, np.ndarray]:
    """The 8 grid points around each place (flat indices) and their trilinear weights."""
    n, h = len(axis), p.headings
    fu = np.clip((u - axis[0]) / p.cell, 0, n - 1 - 1e-9)
    fv = np.clip((v - axis[0]) / p.cell, 0, n - 1 - 1e-9)
    fk = ((phi + math.pi) / (2 * math.pi / h)) % h
    i0, j0, k0 = fu.astype(np.int64), fv.astype(np.int64), fk.astype(np.int64)
    du, dv, dk = fu - i0, fv - j0, fk - k0
    idx, w = [], []
    for i, wi in ((i0, 1 - du), (np.minimum(i0 + 1, n - 1), du)):
        for j, wj in ((j0, 1 - dv), (np.minimum(j0 + 1, n - 1), dv)):
            for k, wk in ((k0, 1 - dk), ((k0 + 1) % h, dk)):
                idx.append((i * n + j) * h + k)
                w.append(wi * wj * wk)
    return np.stack(idx, axis=1), np.stack(w, axis=1)


def _interpolate(values: np.ndarray, u: np.ndarray, v: np.ndarray, phi: np.ndarray, axis: np.ndarray,
                 p: ApproachParams) -> np.ndarray:
    """Trilinear interpolation of the grid (positions clipped to it, heading wrapped)."""
    idx, w = _corners(u, v, phi, axis, p)
    return (values.reshape(-1)[idx] * w).sum(axis=1)

"""Frame-to-frame changes of a pose stream: the observations the recogniser models.

The imitator recognises a primitive by what it does to the pose between
consecutive camera frames, not by where it happens. By default the change is
expressed in the robot's own frame at each frame's start (forward, left,
turn), so a "forward" looks the same anywhere on the field and at any heading.
``frame="world"`` keeps the paper's field-frame changes for the ablation.

A pose stream is an array of shape (n, 4): one row per frame, columns
``t, x, y, theta`` (seconds, metres, radians).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from protege.runtime.geometry import body_frame_delta, wrap_angle

Frame = Literal["robot", "world"]
FRAMES: tuple[str, ...] = ("robot", "world")

#: An execution whose net translation stays below this (m) ...
MIN_TRANSLATION = 0.01
#: ... and whose net rotation stays below this (rad) did not move (a lost IR command).
MIN_ROTATION = 0.08


def as_pose_array(poses: np.ndarray | list) -> np.ndarray:
    """Validate a pose stream and return it as a float (n, 4) array [t, x, y, theta]."""
    arr = np.asarray(poses, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"a pose stream must have shape (n, 4) [t, x, y, theta], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("a pose stream must contain only finite numbers")
    if arr.shape[0] > 1 and np.any(np.diff(arr[:, 0]) <= 0.0):
        raise ValueError("pose timestamps must be strictly increasing")
    return arr


def check_frame(frame: str) -> Frame:
    if frame not in FRAMES:
        raise ValueError(f"unknown change frame {frame!r}; use one of {FRAMES}")
    return frame  # type: ignore[return-value]


def frame_change(prev: tuple[float, float, float], cur: tuple[float, float, float],
                 frame: Frame = "robot") -> tuple[float, float, float]:
    """Change from pose ``prev`` (x, y, theta) to ``cur``: the online, one-frame path."""
    if frame == "robot":
        return body_frame_delta(prev[0], prev[1], prev[2], cur[0], cur[1], cur[2])
    check_frame(frame)
    return cur[0] - prev[0], cur[1] - prev[1], wrap_angle(cur[2] - prev[2])


def pose_changes(poses: np.ndarray, frame: Frame = "robot") -> np.ndarray:
    """Per-frame changes (n-1, 3) of a pose stream (n, 4); dtheta wrapped to [-pi, pi).

    Vectorised equivalent of :func:`frame_change` applied to consecutive rows
    (the tests check the two agree), for training and evaluation batches.
    """
    check_frame(frame)
    arr = as_pose_array(poses)
    if arr.shape[0] < 2:
        return np.zeros((0, 3))
    dxw = np.diff(arr[:, 1])
    dyw = np.diff(arr[:, 2])
    dth = np.diff(arr[:, 3])
    dth = (dth + math.pi) % (2.0 * math.pi) - math.pi
    if frame == "world":
        return np.column_stack([dxw, dyw, dth])
    th0 = arr[:-1, 3]
    c, s = np.cos(th0), np.sin(th0)
    return np.column_stack([c * dxw + s * dyw, -s * dxw + c * dyw, dth])


def net_change(poses: np.ndarray) -> tuple[float, float, float]:
    """Change from the first pose to the last, in the robot frame at the first."""
    arr = as_pose_array(poses)
    a, b = arr[0], arr[-1]
    return body_frame_delta(a[1], a[2], a[3], b[1], b[2], b[3])


def compose_changes(changes: np.ndarray) -> tuple[float, float, float]:
    """Net change of a run of robot-frame per-frame changes, in the frame at its start.

    Composing (not summing) keeps a long turning run exact: each step's
    (forward, left) is rotated by the heading accumulated before it.
    """
    ch = np.asarray(changes, dtype=float).reshape(-1, 3)
    if ch.shape[0] == 0:
        return 0.0, 0.0, 0.0
    heading = np.concatenate([[0.0], np.cumsum(ch[:-1, 2])])
    c, s = np.cos(heading), np.sin(heading)
    x = float(np.sum(c * ch[:, 0] - s * ch[:, 1]))
    y = float(np.sum(s * ch[:, 0] + c * ch[:, 1]))
    return x, y, wrap_angle(float(np.sum(ch[:, 2])))


def moved(poses: np.ndarray, min_translation: float = MIN_TRANSLATION,
          min_rotation: float = MIN_ROTATION) -> bool:
    """Did the robot move during this execution? False means the command was lost.

    Uses the net change first-to-last pose (vision noise does not accumulate
    in it the way it does in a path length).
    """
    arr = as_pose_array(poses)
    if arr.shape[0] < 2:
        return False
    dx, dy, dth = net_change(arr)
    return math.hypot(dx, dy) >= min_translation or abs(dth) >= min_rotation

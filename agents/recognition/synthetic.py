"""Synthetic pose streams from a body profile, for tests and the recognition bench.

Per-frame change = the primitive's nominal change / its frame count + gaussian
noise (in the robot frame), integrated into field poses from a random start,
optionally with per-pose measurement noise. A *gap* is a run of frames of a
sideways motion the wheeled robot cannot make; *idle* is standing still.
They isolate the recogniser from vision: ``bench/bench_recognition.py``
scores on them through ``evaluation.evaluate``, and the tests train and
segment on them in milliseconds; the rendered-frames pipeline
(bench_pipeline.py, the episode runner) measures the same code on vision's output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from protege.hardware.profiles import BodyProfile
from protege.runtime.geometry import DEFAULT_FIELD, wrap_angle

IDLE = "idle"
GAP = "gap"


@dataclass(frozen=True)
class SyntheticParams:
    fps: float = 30.0  # camera frame rate
    trans_noise: float = 0.001  # m, std of per-frame change noise on forward and left
    rot_noise: float = 0.008  # rad, std of per-frame change noise on heading
    pose_noise: float = 0.0  # m (and rad/10), std of per-pose measurement noise on top
    gap_speed: float = 0.12  # m/s sideways during a gap
    lost_fraction: float = 0.1  # self-observation executions whose command was lost (no motion)


def primitive_frames(profile: BodyProfile, name: str, fps: float) -> int:
    return max(1, int(round(profile.primitive(name).duration * fps)))


def _noise(rng: np.random.Generator, n: int, p: SyntheticParams) -> np.ndarray:
    return np.column_stack([rng.normal(0.0, p.trans_noise, n), rng.normal(0.0, p.trans_noise, n),
                            rng.normal(0.0, p.rot_noise, n)])


def piece_changes(profile: BodyProfile, label: str, rng: np.random.Generator, p: SyntheticParams,
                  frames: int | None = None) -> np.ndarray:
    """Robot-frame per-frame changes (n, 3) for one piece: a primitive, "idle" or "gap"."""
    if label == IDLE:
        n = frames or int(round(0.3 * p.fps))
        return _noise(rng, n, p)
    if label == GAP:
        n = frames or int(round(0.4 * p.fps))
        side = np.zeros((n, 3))
        side[:, 1] = p.gap_speed / p.fps * (1.0 if rng.random() < 0.5 else -1.0)
        return side + _noise(rng, n, p)
    n = frames or primitive_frames(profile, label, p.fps)
    nominal = np.asarray(profile.primitive(label).nominal, dtype=float)
    return np.tile(nominal / n, (n, 1)) + _noise(rng, n, p)


def integrate(start: tuple[float, float, float], changes: np.ndarray, t0: float, p: SyntheticParams,
              rng: np.random.Generator) -> np.ndarray:
    """Poses (n+1, 4) [t, x, y, theta] from a start pose and robot-frame changes."""
    n = changes.shape[0]
    out = np.empty((n + 1, 4))
    x, y, th = start
    out[0] = (t0, x, y, th)
    for i, (f, l, d) in enumerate(changes):
        c, s = math.cos(th), math.sin(th)
        x, y, th = x + c * f - s * l, y + s * f + c * l, wrap_angle(th + d)
        out[i + 1] = (t0 + (i + 1) / p.fps, x, y, th)
    if p.pose_noise > 0.0:
        out[:, 1:3] += rng.normal(0.0, p.pose_noise, (n + 1, 2))
        out[:, 3] = [wrap_angle(v) for v in out[:, 3] + rng.normal(0.0, p.pose_noise * 10.0, n + 1)]
    return out


def random_start(rng: np.random.Generator, margin: float = 0.2) -> tuple[float, float, float]:
    hx, hy = DEFAULT_FIELD.half_length - margin, DEFAULT_FIELD.half_width - margin
    return float(rng.uniform(-hx, hx)), float(rng.uniform(-hy, hy)), float(rng.uniform(-math.pi, math.pi))


def self_observation(profile: BodyProfile, executions: int, rng: np.random.Generator,
                     p: SyntheticParams = SyntheticParams()) -> dict[str, list[np.ndarray]]:
    """{primitive: [pose arrays]}: each execution from a random start pose.

    A fraction ``p.lost_fraction`` of executions are lost commands (the robot
    stands still), as the sim IR link produces, so the ``moved`` filter has
    something to drop.
    """
    out: dict[str, list[np.ndarray]] = {}
    for name in profile.primitives:
        runs = []
        for _ in range(executions):
            n = primitive_frames(profile, name, p.fps)
            lost = rng.random() < p.lost_fraction
            ch = piece_changes(profile, IDLE if lost else name, rng, p, frames=n)
            runs.append(integrate(random_start(rng), ch, float(rng.uniform(0, 100)), p, rng))
        out[name] = runs
    return out


@dataclass(frozen=True)
class LabelledStream:
    """A demonstrator's pose stream with the truth the evaluator alone sees."""

    poses: np.ndarray  # (n+1, 4)
    labels: tuple[str, ...]  # per change-frame (n): primitive name, "idle" or "gap"
    boundaries: tuple[int, ...]  # change-frame index where each piece starts (first is 0)


def demo_stream(profile: BodyProfile, pieces: Sequence[str | tuple[str, int]], rng: np.random.Generator,
                p: SyntheticParams = SyntheticParams(), start: tuple[float, float, float] | None = None,
                t0: float = 0.0) -> LabelledStream:
    """Concatenate pieces (label, or (label, frames)) into one labelled pose stream."""
    chunks, labels, bounds = [], [], []
    k = 0
    for piece in pieces:
        label, frames = (piece, None) if isinstance(piece, str) else piece
        ch = piece_changes(profile, label, rng, p, frames)
        chunks.append(ch)
        bounds.append(k)
        labels.extend([label] * ch.shape[0])
        k += ch.shape[0]
    changes = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    poses = integrate(start or random_start(rng), changes, t0, p, rng)
    return LabelledStream(poses, tuple(labels), tuple(bounds))


def random_pieces(profile: BodyProfile, n: int, rng: np.random.Generator, gap_prob: float = 0.1,
                  idle_prob: float = 0.08) -> list[str]:
    """A random mix of primitives with occasional gaps and idle runs (never two gaps in a row)."""
    names = list(profile.primitives)
    out: list[str] = []
    for _ in range(n):
        r = rng.random()
        if r < gap_prob and (not out or out[-1] != GAP):
            out.append(GAP)
        elif r < gap_prob + idle_prob and (not out or out[-1] != IDLE):
            out.append(IDLE)
        else:
            out.append(names[int(rng.integers(len(names)))])
    return out

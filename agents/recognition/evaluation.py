"""Scoring recognition against ground truth, and the end-to-end evaluation entry point.

``evaluate(self_data, demo_streams)`` is the one call the bench makes, and the
one the lead points at real vision output: self-observation pose streams in,
demonstrator pose streams with their true per-frame labels in, a dict of
figures out. Truth is only ever used here, never by the recogniser.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from protege.agents.features import as_pose_array
from protege.agents.recognizer import PrimitiveRecognizer, RecognizerParams
from protege.agents.segmenter import GAP, IDLE, MultiSegmenter, Segment, SegmenterParams


@dataclass(frozen=True)
class TruthStream:
    """A demonstrator's poses (n+1, 4) and the true label of each of its n change-frames."""

    poses: np.ndarray
    labels: Sequence[str]


def frame_labels(segments: Sequence[Segment], poses: np.ndarray) -> list[str]:
    """Label of each change-frame of ``poses`` according to ``segments`` (by time; "" if uncovered)."""
    t = np.asarray(poses)[:-1, 0]
    out = [""] * t.shape[0]
    for s in segments:
        i0 = int(np.searchsorted(t, s.start_t - 1e-9, side="left"))
        i1 = int(np.searchsorted(t, s.end_t - 1e-9, side="left"))
        for i in range(i0, i1):
            out[i] = s.label
    return out


def _runs(labels: Sequence[str]) -> list[tuple[str, int, int]]:
    runs: list[tuple[str, int, int]] = []
    start = 0
    for i in range(1, len(labels) + 1):
        if i == len(labels) or labels[i] != labels[start]:
            runs.append((labels[start], start, i))
            start = i
    return runs


def segment_metrics(true: Sequence[str], pred: Sequence[str], true_bounds: Sequence[int],
                    pred_bounds: Sequence[int]) -> dict[str, float]:
    """Frame and segment accuracy, boundary error, gap and idle detection for one stream."""
    true = list(true)
    pred = list(pred)
    if len(true) != len(pred):
        raise ValueError("true and predicted label sequences differ in length")
    n = len(true)
    prim = [i for i in range(n) if true[i] not in (GAP, IDLE)]
    frame_acc = float(np.mean([pred[i] == true[i] for i in prim])) if prim else float("nan")
    seg_ok, seg_n = 0, 0
    tb = list(true_bounds) + [n]
    for a, b in zip(tb[:-1], tb[1:]):
        lab = true[a]
        if lab in (GAP, IDLE) or b <= a:
            continue
        seg_n += 1
        vals, counts = np.unique(pred[a:b], return_counts=True)
        seg_ok += int(vals[int(np.argmax(counts))] == lab)
    pb = np.asarray(sorted(set(pred_bounds) | {0, n}))
    errs = [float(np.min(np.abs(pb - b))) for b in true_bounds if 0 < b < n]
    gap_true = [i for i in range(n) if true[i] == GAP]
    gap_pred = [i for i in range(n) if pred[i] == GAP]
    idle_true = [i for i in range(n) if true[i] == IDLE]
    return {
        "frames": float(n),
        "frame_accuracy": frame_acc,
        "segment_accuracy": seg_ok / seg_n if seg_n else float("nan"),
        "segments_true": float(seg_n),
        "boundary_error_frames": float(np.mean(errs)) if errs else float("nan"),
        "gap_fraction": len(gap_pred) / n if n else float("nan"),
        "gap_fraction_true": len(gap_true) / n if n else float("nan"),
        "gap_recall": float(np.mean([pred[i] == GAP for i in gap_true])) if gap_true else float("nan"),
        "gap_precision": float(np.mean([true[i] == GAP for i in gap_pred])) if gap_pred else float("nan"),
        "idle_recall": float(np.mean([pred[i] == IDLE for i in idle_true])) if idle_true else float("nan"),
    }


def _bounds_of(labels: Sequence[str]) -> list[int]:
    return [a for _, a, _ in _runs(labels)]


def segment_streams(recognizer: PrimitiveRecognizer, streams: Mapping[str, np.ndarray],
                    params: SegmenterParams = SegmenterParams()) -> tuple[dict[str, list[Segment]], float]:
    """Run every stream through one MultiSegmenter, interleaved frame by frame as a camera would deliver.

    Returns the segments per demonstrator and the wall time spent (s).
    """
    multi = MultiSegmenter(recognizer, params)
    out: dict[str, list[Segment]] = {k: [] for k in streams}
    arrays = {k: as_pose_array(v) for k, v in streams.items()}
    longest = max((a.shape[0] for a in arrays.values()), default=0)
    t0 = time.perf_counter()
    for i in range(longest):
        for k, a in arrays.items():
            if i < a.shape[0]:
                r = a[i]
                out[k].extend(multi.push(k, r[0], r[1], r[2], r[3]))
    for k, segs in multi.flush().items():
        out[k].extend(segs)
    return out, time.perf_counter() - t0


def evaluate(self_data: Mapping[str, Sequence[np.ndarray]], demo_streams: Mapping[str, TruthStream],
             recognizer_params: RecognizerParams = RecognizerParams(),
             segmenter_params: SegmenterParams = SegmenterParams(),
             recognizer: PrimitiveRecognizer | None = None) -> dict:
    """Train on self-observation poses, segment every demonstrator stream online, score against truth.

    ``self_data``: {primitive: [(n, 4) pose arrays, one per execution]} as self-observation recorded it.
    ``demo_streams``: {demonstrator id: TruthStream}. Pass ``recognizer`` to skip training.
    """
    t0 = time.perf_counter()
    rec = recognizer or PrimitiveRecognizer.fit_poses(self_data, recognizer_params)
    train_s = time.perf_counter() - t0
    segs, seg_s = segment_streams(rec, {k: v.poses for k, v in demo_streams.items()}, segmenter_params)
    per_demo = {}
    total_frames = 0
    for k, truth in demo_streams.items():
        labels = list(truth.labels)
        if len(labels) != as_pose_array(truth.poses).shape[0] - 1:
            raise ValueError(f"{k}: need one true label per change-frame (poses - 1)")
        pred = frame_labels(segs[k], truth.poses)
        per_demo[k] = segment_metrics(labels, pred, _bounds_of(labels), _bounds_of_segments(segs[k], truth.poses))
        total_frames += len(labels) + 1
    keys = ("frame_accuracy", "segment_accuracy", "boundary_error_frames", "gap_fraction", "gap_recall",
            "gap_precision", "idle_recall")
    weights = {k: m["frames"] for k, m in per_demo.items()}
    overall = {}
    for key in keys:
        vals = [(m[key], weights[k]) for k, m in per_demo.items() if np.isfinite(m[key])]
        overall[key] = (sum(v * w for v, w in vals) / sum(w for _, w in vals)) if vals else float("nan")
    return {
        "frame": rec.frame,
        "heldout_accuracy": rec.report.accuracy,
        "heldout_confusion": rec.report.confusion.tolist(),
        "primitives": list(rec.primitives),
        "trained": rec.trained(),
        "train_seconds": train_s,
        "segment_seconds": seg_s,
        "demonstrators": len(demo_streams),
        "frames_total": total_frames,
        "us_per_frame_per_demo": seg_s / max(total_frames, 1) * 1e6,
        "overall": overall,
        "per_demonstrator": per_demo,
        "segments": {k: len(v) for k, v in segs.items()},
    }


def _bounds_of_segments(segments: Sequence[Segment], poses: np.ndarray) -> list[int]:
    t = np.asarray(poses)[:-1, 0]
    return sorted({int(np.searchsorted(t, s.start_t - 1e-9, side="left")) for s in segments})

"""Scoring recognition against ground truth: per-frame labels, and demonstrators' own command logs.

Two kinds of truth, one module:

* ``evaluate(self_data, demo_streams)``: self-observation pose streams in,
  demonstrator pose streams with their true per-frame labels in (synthetic
  data, bench_recognition), a dict of figures out;
* command logs: what a demonstrator really executed (``truth/commands``, or
  the in-process runner's log). :data:`PRIMITIVE_MAP` says which imitator
  primitive explains each demonstrator primitive (absent: a gap, a motion the
  imitator's body cannot make); :func:`truth_labels` turns a log into per-frame
  labels, :func:`score_against_logs` scores segmentations of many episodes
  (bench_pipeline), :func:`matches_command` checks one published segment
  (the launched-team test).

Truth is only ever used here, never by the recogniser.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from protege.agents.recognition.features import as_pose_array
from protege.agents.recognition.recognizer import PrimitiveRecognizer, RecognizerParams
from protege.agents.recognition.segmenter import GAP, IDLE, MultiSegmenter, Segment, SegmenterParams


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
        per_demo[k] = segment_metrics(labels, pred, _bounds_of(labels), segment_bounds(segs[k], truth.poses))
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


def segment_bounds(segments: Sequence[Segment], poses: np.ndarray) -> list[int]:
    """Change-frame index at which each segment starts (sorted, unique): predicted boundaries."""
    t = np.asarray(poses)[:-1, 0]
    return sorted({int(np.searchsorted(t, s.start_t - 1e-9, side="left")) for s in segments})


# ------------------------------------------------------------------ command logs

#: A demonstrator primitive -> the imitator primitive that explains it (absent: a gap). The humanoid's
#: steps look like the wheeled imitator's drives and turns; its side steps and step-over have no equivalent.
PRIMITIVE_MAP: dict[str, str] = {"forward": "forward", "backward": "backward", "turn_left": "turn_left",
                                 "turn_right": "turn_right", "step_forward": "forward",
                                 "step_backward": "backward"}


def imitator_label(primitive: str, mapping: Mapping[str, str] = PRIMITIVE_MAP) -> str:
    """What the imitator should call a demonstrator's primitive: its equivalent, or gap."""
    return mapping.get(primitive, GAP)


def truth_labels(poses: np.ndarray, log: Sequence[tuple[str, float, float]],
                 mapping: Mapping[str, str] = PRIMITIVE_MAP) -> tuple[list[str], list[str]]:
    """(imitator-vocabulary label, demonstrator's own primitive or "idle") of every change-frame of `poses`.

    A change-frame is labelled with the command running at its start; "idle" when none runs.
    """
    mapped, raw = [], []
    starts = np.array([c[1] for c in log]) if log else np.zeros(0)
    for t in np.asarray(poses)[:-1, 0]:
        k = int(np.searchsorted(starts, t + 1e-9, side="right")) - 1
        if k >= 0 and t < log[k][1] + log[k][2] - 1e-9:
            name = log[k][0]
            raw.append(name)
            mapped.append(imitator_label(name, mapping))
        else:
            raw.append(IDLE)
            mapped.append(IDLE)
    return mapped, raw


def bounds_from_log(poses: np.ndarray, log: Iterable[tuple[str, float, float]]) -> list[int]:
    """True boundaries: every command's start and end (back-to-back repeats of one primitive are separate)."""
    t = np.asarray(poses)[:-1, 0]
    b = {0}
    for _, t0, dur in log:
        for edge in (t0, t0 + dur):
            i = int(np.searchsorted(t, edge - 1e-9, side="left"))
            if 0 < i < len(t):
                b.add(i)
    return sorted(b)


def matches_command(label: str, start_t: float, end_t: float, commands: Iterable[tuple[str, float, float]],
                    latency: float, mapping: Mapping[str, str] | None = None) -> bool:
    """Did the demonstrator run `label` when the segment happened? Its midpoint must fall inside a command
    whose (mapped, if `mapping`) name is `label`: [t_start, t_start + duration + latency]."""
    mid = 0.5 * (start_t + end_t)
    for name, t0, dur in commands:
        name = imitator_label(name, mapping) if mapping is not None else name
        if name == label and t0 <= mid <= t0 + dur + latency:
            return True
    return False


def score_against_logs(recognizer: PrimitiveRecognizer, demos: Mapping[str, Sequence[Mapping[str, Any]]],
                       params: SegmenterParams = SegmenterParams(),
                       mapping: Mapping[str, str] = PRIMITIVE_MAP) -> dict:
    """Segment every demonstrator's episodes (all demonstrators interleaved, episode by episode), score each
    against its command log.

    ``demos``: demonstrator -> episodes, each ``{"poses": (n, 4) vision poses, "log": [(primitive, t_start,
    duration)]}``. Returns per-demonstrator figures (weighted over episodes; by the demonstrator's own
    primitive too) and the online cost.
    """
    per: dict[str, dict] = {}
    seconds = 0.0
    frames = 0
    preds: dict[str, list[str]] = defaultdict(list)
    truths: dict[str, list[str]] = defaultdict(list)
    raws: dict[str, list[str]] = defaultdict(list)
    metrics: dict[str, list[dict]] = defaultdict(list)
    n_eps = max(len(v) for v in demos.values())
    for e in range(n_eps):
        streams = {d: eps[e]["poses"] for d, eps in demos.items() if e < len(eps) and len(eps[e]["poses"]) > 2}
        segs, s = segment_streams(recognizer, streams, params)
        seconds += s
        frames += sum(len(p) for p in streams.values())
        for d, poses in streams.items():
            log = demos[d][e]["log"]
            true, raw = truth_labels(poses, log, mapping)
            pred = frame_labels(segs[d], poses)
            pb = sorted({i for i, lab in enumerate(pred) if i == 0 or lab != pred[i - 1]} |
                        {int(np.searchsorted(poses[:-1, 0], sg.start_t - 1e-9)) for sg in segs[d]})
            m = segment_metrics(true, pred, bounds_from_log(poses, log), pb)
            metrics[d].append(m)
            preds[d] += pred
            truths[d] += true
            raws[d] += raw
    for d in demos:
        ms = metrics[d]
        w = np.array([m["frames"] for m in ms])
        seg_n = np.array([m["segments_true"] for m in ms])

        def avg(key: str, weights: np.ndarray) -> float:
            vals = np.array([m[key] for m in ms])
            ok = np.isfinite(vals) & (weights > 0)
            return float(np.sum(vals[ok] * weights[ok]) / np.sum(weights[ok])) if ok.any() else float("nan")

        gap_by_raw, recognised_by_raw = {}, {}
        for name in sorted(set(raws[d])):
            idx = [i for i, r in enumerate(raws[d]) if r == name]
            gap_by_raw[name] = float(np.mean([preds[d][i] == GAP for i in idx]))
            # share of its frames labelled as what the imitator's vocabulary calls it (gap for side steps ...)
            recognised_by_raw[name] = {"frames": len(idx),
                                       "as_true": float(np.mean([preds[d][i] == truths[d][i] for i in idx])),
                                       "gap": gap_by_raw[name],
                                       "idle": float(np.mean([preds[d][i] == IDLE for i in idx]))}
        labels_true = dict(zip(*np.unique(truths[d], return_counts=True))) if truths[d] else {}
        per[d] = {"frames": int(w.sum()), "segments_true": int(seg_n.sum()),
                  "segment_accuracy": avg("segment_accuracy", seg_n), "frame_accuracy": avg("frame_accuracy", w),
                  "boundary_error_frames": avg("boundary_error_frames", w), "gap_fraction": avg("gap_fraction", w),
                  "idle_recall": avg("idle_recall", w), "gap_fraction_by_true_primitive": gap_by_raw,
                  "recognition_by_true_primitive": recognised_by_raw,
                  "labels_true": {str(k): int(v) for k, v in labels_true.items()}}
    return {"per_demonstrator": per, "segment_seconds": seconds, "frames_total": frames,
            "us_per_frame_per_demo": seconds / max(frames, 1) * 1e6, "frames_per_s_all": frames / max(seconds, 1e-9)}

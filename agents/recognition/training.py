"""Training the recogniser on what self-observation collected, and the held-out report it prints.

Kept apart from the observer (pure bookkeeping) and from the drivers (sim,
zenoh): training is the one step every driver shares, and the report is what
``protege learn-self``, the imitator node and the benches all print.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from protege.agents.recognition.recognizer import PrimitiveRecognizer, RecognizerParams
from protege.agents.recognition.self_observation import SelfObservation, SelfObservationParams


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

"""The imitator's learned state on disk: the learner and the experience memory, saved and resumed.

Why a file of its own: what the imitator learned from its demonstrators (behaviours, prediction matrices,
learning preferences, the situations acting draws on) must survive a restart, so a team can be stopped
and relaunched without watching everything again. It goes through the project's one model-file format
(runtime/modelfile.py: a versioned ``.npz`` of plain arrays and a JSON header, written to a temporary
file and renamed, read without pickle), so a half-written, corrupt or foreign file is refused with its
name instead of being silently replaced by a fresh start.

Layout (format ``protege-imitator-state``, version 1):

* header ``learner``: :meth:`Learner.state` with every numpy array replaced by ``{"$array": name}``;
* arrays ``learner_<i>``: those arrays (the prediction matrices);
* header ``memory``: the demonstrators and distinct primitive sequences the experiences refer to;
* arrays ``exp_features`` (n x 4), ``exp_returns``, ``exp_durations`` (n), ``exp_ball_shifts`` (n x 2),
  ``exp_demonstrator``, ``exp_sequence`` (n, indices into the header's lists);
* header ``robot``, ``body``, ``primitives``, ``t`` (who learned it, when it was written).

    save_learning(path, brain.learning, robot="imitator", body="wheeled", t=now)
    learner, memory, info = load_learning(path, effects, params.learning, params.acting, field, body="wheeled")
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ...runtime.geometry import DEFAULT_FIELD, FieldSpec
from ...runtime.modelfile import ModelFileError, load, save
from ..acting.policy import ActingParams, Experience, ExperienceMemory, mirror_map
from .learning import LearningPart
from ..learning.items import PrimitiveEffect
from ..learning.learner import Learner
from ..learning.params import LearningParams

FORMAT = "protege-imitator-state"
VERSION = 1
ARRAY_REF = "$array"  # the header's stand-in for an array stored beside it
EXPERIENCE_ARRAYS = ("exp_features", "exp_returns", "exp_durations", "exp_ball_shifts", "exp_demonstrator",
                     "exp_sequence")


@dataclass(frozen=True)
class StateInfo:
    """What a state file says about itself (for the log line and the model query)."""

    path: Path
    robot: str
    body: str
    t: float  # the writer's clock when it was saved
    experiences: int
    behaviours: int  # in every model, the main one included
    lp: dict[str, float]


# ------------------------------------------------------------------ nested state <-> header + arrays


def _split(value: Any, arrays: dict[str, np.ndarray]) -> Any:
    """A copy of `value` with each numpy array moved into `arrays` (replaced by a reference)."""
    if isinstance(value, np.ndarray):
        name = f"learner_{len(arrays)}"
        arrays[name] = np.ascontiguousarray(value)
        return {ARRAY_REF: name}
    if isinstance(value, Mapping):
        if ARRAY_REF in value:
            raise ValueError(f"a learner state may not use the key {ARRAY_REF!r}")
        return {str(k): _split(v, arrays) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_split(v, arrays) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _join(value: Any, arrays: Mapping[str, np.ndarray]) -> Any:
    if isinstance(value, dict):
        if set(value) == {ARRAY_REF}:
            return arrays[value[ARRAY_REF]]
        return {k: _join(v, arrays) for k, v in value.items()}
    if isinstance(value, list):
        return [_join(v, arrays) for v in value]
    return value


# ------------------------------------------------------------------ memory <-> arrays

#: The arrays of one list of experiences, by suffix, and each row's shape (n = the list's length).
_EXP_SHAPES: dict[str, tuple[int, ...]] = {"features": (4,), "returns": (), "durations": (), "ball_shifts": (2,),
                                           "demonstrator": (), "sequence": (), "situations": (6,), "after": (6,),
                                           "changes": (3,), "item": (), "previous": ()}


def _pad(values: Any, width: int) -> list[float]:
    v = [float(x) for x in values]
    return v if len(v) == width else [math.nan] * width


def _exp_arrays(exps: list[Experience], prefix: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    demos: dict[str, int] = {}
    seqs: dict[tuple[str, ...], int] = {}
    names: dict[str, int] = {"": 0}
    for e in exps:
        demos.setdefault(e.demonstrator, len(demos))
        seqs.setdefault(tuple(e.primitives), len(seqs))
        names.setdefault(e.item, len(names))
        names.setdefault(e.previous, len(names))
    n = len(exps)
    arrays = {
        f"{prefix}_features": np.array([e.features for e in exps], dtype=float).reshape(n, 4),
        f"{prefix}_returns": np.array([e.ret for e in exps], dtype=float),
        f"{prefix}_durations": np.array([e.duration for e in exps], dtype=float),
        f"{prefix}_ball_shifts": np.array([e.ball_shift for e in exps], dtype=float).reshape(n, 2),
        f"{prefix}_demonstrator": np.array([demos[e.demonstrator] for e in exps], dtype=np.int32),
        f"{prefix}_sequence": np.array([seqs[tuple(e.primitives)] for e in exps], dtype=np.int32),
        f"{prefix}_situations": np.array([_pad(e.situation, 6) for e in exps], dtype=float).reshape(n, 6),
        f"{prefix}_after": np.array([_pad(e.after, 6) for e in exps], dtype=float).reshape(n, 6),
        f"{prefix}_changes": np.array([_pad(e.change, 3) for e in exps], dtype=float).reshape(n, 3),
        f"{prefix}_item": np.array([names[e.item] for e in exps], dtype=np.int32),
        f"{prefix}_previous": np.array([names[e.previous] for e in exps], dtype=np.int32),
    }
    header = {"demonstrators": list(demos), "sequences": [list(s) for s in seqs], "names": list(names), "count": n}
    return header, arrays


def _memory_arrays(memory: ExperienceMemory) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    header, arrays = _exp_arrays(memory.experiences, "exp")
    stream_header, stream_arrays = _exp_arrays(memory.stream, "stream")
    return {**header, "stream": stream_header}, {**arrays, **stream_arrays}


def _experiences(path: Path, header: Mapping[str, Any], arrays: Mapping[str, np.ndarray],
                 prefix: str = "exp") -> list[Experience]:
    try:
        demos = [str(d) for d in header["demonstrators"]]
        seqs = [tuple(str(p) for p in s) for s in header["sequences"]]
        names = [str(x) for x in header.get("names", [""])]
        n = int(header["count"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(path, f"malformed experience memory in the header ({exc!r})") from None
    got: dict[str, np.ndarray] = {}
    for suffix, row in _EXP_SHAPES.items():
        name = f"{prefix}_{suffix}"
        if name not in arrays:
            if suffix in ("situations", "after", "changes", "item", "previous") and prefix == "exp":
                continue  # written before acting kept them (version 1): they stay empty
            raise ModelFileError(path, f"array {name!r} is missing")
        if arrays[name].shape != (n, *row):
            raise ModelFileError(path, f"array {name!r} has shape {arrays[name].shape}, expected {(n, *row)}")
        got[suffix] = arrays[name]
    di, si = got["demonstrator"], got["sequence"]
    if n and (di.min() < 0 or di.max() >= len(demos) or si.min() < 0 or si.max() >= len(seqs)):
        raise ModelFileError(path, "an experience refers to a demonstrator or sequence the header does not list")
    for key in ("item", "previous"):
        if key in got and n and (got[key].min() < 0 or got[key].max() >= len(names)):
            raise ModelFileError(path, f"an experience's {key} is not among the header's names")
    feats, rets = got["features"].astype(float), got["returns"].astype(float)
    durs, shifts = got["durations"].astype(float), got["ball_shifts"].astype(float)

    def row(key: str, j: int) -> tuple[float, ...]:
        if key not in got or not np.all(np.isfinite(got[key][j])):
            return ()
        return tuple(float(v) for v in got[key][j])

    return [Experience(demos[int(di[j])], seqs[int(si[j])], feats[j].copy(), float(rets[j]), float(durs[j]),
                       (float(shifts[j, 0]), float(shifts[j, 1])),
                       names[int(got["item"][j])] if "item" in got else "",
                       names[int(got["previous"][j])] if "previous" in got else "",
                       row("situations", j), row("after", j), row("changes", j) or (0.0, 0.0, 0.0))  # type: ignore[arg-type]
            for j in range(n)]


# ------------------------------------------------------------------ public API


def save_learning(path: str | os.PathLike, learning: LearningPart, *, robot: str, body: str, t: float) -> None:
    """Write the learner and its experiences to `path` atomically (a reader never sees half a file)."""
    arrays: dict[str, np.ndarray] = {}
    learner_state = _split(learning.learner.state(), arrays)
    mem_header, mem_arrays = _memory_arrays(learning.memory)
    arrays.update(mem_arrays)
    header = {"robot": robot, "body": body, "primitives": list(learning.effects), "t": float(t),
              "learner": learner_state, "memory": mem_header}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save(path, FORMAT, VERSION, header, arrays)


def new_memory(effects: Mapping[str, PrimitiveEffect], acting: ActingParams) -> ExperienceMemory:
    """An empty memory set up as :class:`LearningPart` sets up its own (mirrored experiences when asked)."""
    return ExperienceMemory(acting, mirror_map({n: (e.change, e.duration) for n, e in effects.items()})
                            if acting.mirror else None)


def load_learning(path: str | os.PathLike, effects: Mapping[str, PrimitiveEffect], params: LearningParams,
                  acting: ActingParams, field_spec: FieldSpec = DEFAULT_FIELD, *,
                  body: str | None = None) -> tuple[Learner, ExperienceMemory, StateInfo]:
    """Read a state file written by :func:`save_learning`.

    Raises :class:`ModelFileError` naming `path` when it is missing, corrupt, of another format or version,
    learned by another body (`body`) or with other primitives than `effects`.
    """
    path = Path(path)
    header, arrays = load(path, FORMAT, VERSION, required=EXPERIENCE_ARRAYS)
    saved_body = str(header.get("body", ""))
    if body is not None and saved_body != body:
        raise ModelFileError(path, f"learned by a {saved_body or 'unknown'} imitator; this imitator is a {body} "
                                   "(move the file away or set imitator.state_path to another file)")
    if list(header.get("primitives", [])) != list(effects):
        raise ModelFileError(path, f"learned with primitives {header.get('primitives')}, the self-model has "
                                   f"{list(effects)} (a state belongs to the self-model it was learned with)")
    try:
        state = _join(header["learner"], arrays)
        learner = Learner.from_state(state, effects, params, field_spec)
    except KeyError as exc:
        raise ModelFileError(path, f"not a usable imitator state (missing {exc})") from None
    except (ValueError, TypeError) as exc:
        raise ModelFileError(path, f"not a usable imitator state ({exc})") from None
    memory = new_memory(effects, acting)
    try:
        mem = header.get("memory", {})
        for e in _experiences(path, mem, arrays):
            memory.add(e)
        if "stream" in mem:
            for e in _experiences(path, mem["stream"], arrays, "stream"):
                memory.add_stream(e)
    except ValueError as exc:
        raise ModelFileError(path, f"bad experience ({exc})") from None
    behaviours = sum(len(m.behaviours) for m in learner.models().values())
    info = StateInfo(path, str(header.get("robot", "")), saved_body, float(header.get("t", 0.0)),
                     len(memory), behaviours, dict(learner.lp))
    return learner, memory, info


def learning_part(path: str | os.PathLike, effects: Mapping[str, PrimitiveEffect], demonstrators,
                  params: LearningParams, acting: ActingParams, field_spec: FieldSpec = DEFAULT_FIELD, *,
                  body: str | None = None) -> tuple[LearningPart, StateInfo]:
    """A :class:`LearningPart` resumed from `path` (see :func:`load_learning` for the errors)."""
    learner, memory, info = load_learning(path, effects, params, acting, field_spec, body=body)
    part = LearningPart(effects, demonstrators, params, acting, field_spec, learner=learner, memory=memory)
    return part, info

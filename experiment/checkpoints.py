"""What each part of the protocol leaves behind, so a long run resumes where it stopped and parts run apart.

A seed's parts are its demonstrations (what was watched, the LPs over time, the imitator's learned state as its
own state file) and one evaluation per agent. Each part is a plain payload: JSON-able, plus the state file's
bytes, so a part can run in another process or on another machine and hand back what it made. The driver
writes each finished part under ``seed-<s>/`` stamped with the run's key (every setting the figures depend
on); a stopped run resumes at the first part whose file is missing or from another run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..agents.acting.policy import ActingParams
from ..runtime.config import params_to_dict
from ..runtime.messages import Recognized
from ..runtime.modelfile import write_atomically
from ..sim.runner import LoggedCommand
from .params import ExperimentError

#: Version of the part files a run resumes from.
PART_VERSION = 3


@dataclass
class Watched:
    """One demonstration episode as the evaluator (truth) and the imitator (vision, its pieces) saw it."""

    robot: str  # who it was about ("" = everyone played)
    seed: int
    outcome: str
    time: float
    pieces: dict[str, list[Recognized]]  # demonstrator -> the imitator's recognised pieces of it
    poses: dict[str, np.ndarray]  # demonstrator -> (n, 4) vision poses [t, x, y, theta]
    ball: np.ndarray  # (m, 3) the ball vision saw [t, x, y]
    commands: dict[str, list[LoggedCommand]]  # demonstrator -> its own command log (evaluator only)

    def to_dict(self) -> dict[str, Any]:
        return {"robot": self.robot, "seed": int(self.seed), "outcome": self.outcome, "time": float(self.time),
                "pieces": {d: [dataclasses.asdict(m) for m in ps] for d, ps in self.pieces.items()},
                "poses": {d: np.asarray(v, dtype=float).tolist() for d, v in self.poses.items()},
                "ball": np.asarray(self.ball, dtype=float).tolist(),
                "commands": {d: [list(c) for c in cs] for d, cs in self.commands.items()}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Watched":
        return cls(str(d["robot"]), int(d["seed"]), str(d["outcome"]), float(d["time"]),
                   {k: [Recognized(**m) for m in v] for k, v in d["pieces"].items()},
                   {k: np.asarray(v, dtype=float).reshape(-1, 4) for k, v in d["poses"].items()},
                   np.asarray(d["ball"], dtype=float).reshape(-1, 3),
                   {k: [LoggedCommand(str(c[0]), float(c[1]), float(c[2])) for c in v]
                    for k, v in d["commands"].items()})


@dataclass
class Demonstrations:
    """The demonstrations part of one seed: what was watched and what the imitator learned from it."""

    watched: list[Watched]
    lp_history: list[tuple[float, dict[str, float]]]
    state: bytes  # the imitator's learned-state file (agents/imitator/store.py format)
    seconds: float = 0.0
    copied_from: str = ""  # the run folder they were watched in, when another run's (--demonstrations-from)

    def to_dict(self) -> dict[str, Any]:
        return {"watched": [w.to_dict() for w in self.watched],
                "lp_history": [[float(t), dict(v)] for t, v in self.lp_history], "seconds": self.seconds}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], state: bytes) -> "Demonstrations":
        return cls([Watched.from_dict(w) for w in d["watched"]],
                   [(float(t), {k: float(v) for k, v in lp.items()}) for t, lp in d["lp_history"]], state,
                   float(d.get("seconds", 0.0)))


class Checkpoints:
    """The finished parts of one seed under ``seed-<s>/``, each stamped with the run's key; the demonstrations
    with the demonstrations' key (:func:`demonstrations_key`) and the settings it was made of."""

    def __init__(self, folder: Path, seed: int, key: str, watching: WatchingKey | None = None) -> None:
        self.dir = Path(folder) / f"seed-{seed}"
        self.key = key
        self.watching = watching
        self.state = self.dir / "imitator-state.npz"

    def path(self, part: str) -> Path:
        return self.dir / f"{part}.json"

    def _read(self, part: str) -> dict[str, Any] | None:
        try:
            data = json.loads(self.path(part).read_text())
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) and data.get("version") == PART_VERSION else None

    def _ours(self, data: Mapping[str, Any], part: str) -> bool:
        keys = {self.key} | ({self.watching.key} if part == "demonstrations" and self.watching else set())
        return data.get("key") in keys

    def load(self, part: str) -> dict[str, Any] | None:
        """A finished part of this run (None: missing, another run's, or unreadable). Demonstrations count as
        this run's when they were watched with the same settings, whatever the evaluations' settings."""
        data = self._read(part)
        return data.get("part") if data is not None and self._ours(data, part) else None

    def save(self, part: str, payload: Mapping[str, Any], **stamp: Any) -> None:
        """Write a finished part (atomically: a stopped run never leaves half a file)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        stamp = {"version": PART_VERSION, "key": self.key, **stamp}
        if part == "demonstrations" and self.watching is not None:
            stamp.update(key=self.watching.key, settings=self.watching.settings)
        write_atomically(self.path(part), json.dumps({**stamp, "part": payload}))

    def save_demonstrations(self, demo: Demonstrations) -> None:
        """The state file first, then the part: a part on disk always has its state beside it."""
        self.dir.mkdir(parents=True, exist_ok=True)
        write_atomically(self.state, demo.state)
        self.save("demonstrations", demo.to_dict(), **({"copied_from": demo.copied_from} if demo.copied_from else {}))

    def demonstrations(self) -> Demonstrations | None:
        """What the finished demonstrations left (None: not finished, or its state file is gone)."""
        data = self._read("demonstrations")
        if data is None or not self._ours(data, "demonstrations") or not self.state.exists():
            return None
        return replace(Demonstrations.from_dict(data["part"], self.state.read_bytes()),
                       copied_from=str(data.get("copied_from") or ""))

    def borrow(self, other: Checkpoints) -> Demonstrations:
        """Another folder's demonstrations of this seed, checked for this run (``--demonstrations-from``).

        Raises :class:`~.params.ExperimentError` naming what differs when they were watched with other
        settings, or when there are none."""
        data = other._read("demonstrations")
        where = other.path("demonstrations")
        if data is None or not other.state.exists():
            raise ExperimentError(f"--demonstrations-from: no finished demonstrations at {where} (and its state "
                                  f"file {other.state.name}); run them there first, or leave the seed out")
        if not self._ours(data, "demonstrations"):
            theirs = data.get("settings")
            if not isinstance(theirs, dict):
                raise ExperimentError(f"--demonstrations-from: {where} has no record of the settings it was watched "
                                      f"with (written before demonstrations were keyed apart) and its run's key is "
                                      f"not this run's; watch them again")
            ours = self.watching.settings if self.watching else {}
            diff = [f"{k}: {_short(a)} here, {_short(b)} there" for k, a, b in _differences(ours, theirs)]
            raise ExperimentError(f"--demonstrations-from: {where} was watched with other settings "
                                  f"({'; '.join(diff[:4]) or 'another self-model or format'}); use the same settings "
                                  f"for watching, or leave out --demonstrations-from")
        demo = Demonstrations.from_dict(data["part"], other.state.read_bytes())
        return replace(demo, copied_from=str(other.dir.parent))


#: Settings that change neither what any part plays nor what it reports.
SCHEDULING = ("seeds", "baselines", "out", "lp_history_seed", "jobs", "cluster", "extra", "demonstrations_from")
#: Settings only the evaluations read: demonstrations watched under other values of these are this run's too.
EVALUATION_ONLY = ("eval_episodes", "eval_offset", "practice_episodes", "practice_offset", "baseline", "causes",
                   "report")


@dataclass(frozen=True)
class WatchingKey:
    """What a seed's demonstrations depend on: the key, and the settings it hashes (to say what differs)."""

    key: str
    settings: dict[str, Any]


def _blob(team_raw: Mapping[str, Any], params: Any, model: str, together: bool, skip: Sequence[str]) -> dict[str, Any]:
    fields = {k: v for k, v in params_to_dict(params).items() if k not in skip}
    return {"version": PART_VERSION, "team": team_raw, "model": model, "params": fields, "together": together}


def _hash(blob: Mapping[str, Any]) -> str:
    return hashlib.sha1(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()[:16]


def run_key(team_raw: Mapping[str, Any], params: Any, model: str, together: bool) -> str:
    """What a finished part's figures depend on (the team file, the self-model, every setting but the seed list,
    the baselines chosen, the folder and how the parts are scheduled): a part is resumed only when its key
    matches, so a run given more baselines or seeds later reuses every part it already played."""
    return _hash(_blob(team_raw, params, model, together, SCHEDULING))


def demonstrations_key(team_raw: Mapping[str, Any], params: Any, model: str, together: bool) -> WatchingKey:
    """What a seed's demonstrations depend on: the run key's settings less those only the evaluations read
    (:data:`EVALUATION_ONLY`, and every ``[imitator.acting]`` field but ``ActingParams.WATCHING``). So a run that
    changes only how the imitator plays or is evaluated watches nothing again."""
    team = json.loads(json.dumps(team_raw, default=str))
    acting = team.get("imitator", {}).get("acting") if isinstance(team.get("imitator"), dict) else None
    if isinstance(acting, dict):
        kept = {k: v for k, v in acting.items() if k in ActingParams.WATCHING}
        if kept:
            team["imitator"]["acting"] = kept
        else:  # as if the table were not there
            del team["imitator"]["acting"]
            if not team["imitator"]:
                del team["imitator"]
    blob = json.loads(json.dumps(_blob(team, params, model, together, SCHEDULING + EVALUATION_ONLY),
                                 sort_keys=True, default=str))
    return WatchingKey(_hash(blob), blob)


def _differences(a: Any, b: Any, path: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted path, value in a, value in b) wherever two JSON-like trees differ (a missing table is empty)."""
    if isinstance(a, dict) or isinstance(b, dict):
        if not all(isinstance(v, dict) or v is None for v in (a, b)):
            return [(path or "(all)", a, b)]
        a, b = a or {}, b or {}
        return [d for k in sorted(set(a) | set(b))
                for d in _differences(a.get(k), b.get(k), f"{path}.{k}" if path else k)]
    return [] if a == b else [(path or "(all)", a, b)]


def _short(v: Any) -> str:
    text = json.dumps(v, default=str) if v is not None else "unset"
    return text if len(text) <= 40 else text[:37] + "..."


def save_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomically(path, json.dumps(data))


def records_payload(records: Sequence[Any]) -> list[dict[str, Any]]:
    return [r.to_dict(with_trajectory=True) for r in records]

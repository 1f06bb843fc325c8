"""The imitator's primitive recogniser: one shared codebook, one HMM per primitive.

Trained from self-observation (the imitator watching itself execute each of
its primitives from random starts), it answers three questions for the
online segmenter: how well does each primitive explain a run of frames
(length-normalised log-likelihood), is that good enough (a rejection
threshold calibrated on held-out self data), and is the robot just standing
still (idle, decided from net motion, not by an HMM).

Model files use the project's one file format (runtime/modelfile.py: ``.npz``
archives of plain arrays plus a JSON header, loaded with ``allow_pickle=False``,
so a model file can never execute code). The header holds the params, the
primitive names, the idle model, the per-primitive summaries and the held-out
report; the arrays are the codebook, the HMM bank and the thresholds.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from protege.agents.recognition.features import (MIN_ROTATION, MIN_TRANSLATION, Frame, as_pose_array, check_frame,
                                     compose_changes, moved, net_change, pose_changes)
from protege.agents.recognition.hmm import DiscreteHMM, HMMBank, HMMParams, baum_welch, initial_model
from protege.agents.recognition.vq import Codebook, VQParams, train_codebook
from protege.runtime import modelfile
from protege.runtime.modelfile import ModelFileError

MODEL_FORMAT = "protege-recognizer"
MODEL_VERSION = 1
_ARRAYS = ("codebook_mean", "codebook_std", "codebook_centroids", "hmm_pi", "hmm_A", "hmm_B", "thresholds")


@dataclass(frozen=True)
class RecognizerParams:
    frame: str = "robot"  # change frame of the features: "robot" (default) or "world" (paper's ablation)
    vq: VQParams = field(default_factory=VQParams)  # shared codebook
    hmm: HMMParams = field(default_factory=HMMParams)  # every primitive's HMM
    holdout_fraction: float = 0.25  # share of each primitive's executions kept for testing and calibration
    split_seed: int = 0  # rng seed of the train/held-out split
    min_translation: float = MIN_TRANSLATION  # m; an execution moving less (and turning less) was a lost command
    min_rotation: float = MIN_ROTATION  # rad; see min_translation
    threshold_quantile: float = 0.02  # quantile of held-out correct-class scores the threshold starts from
    threshold_margin: float = 0.5  # nats per frame below that quantile still accepted (a gate only under the
    # segmenter's acceptance="hmm"; by default the thresholds set the idle and gap scores, see segmenter.py)
    min_calibration: int = 10  # fewer held-out executions than this: use the pooled quantile
    outlier_quantile: float = 0.999  # quantile of training quantisation distance ...
    outlier_scale: float = 2.0  # ... times this is "unexplainable" (own symbol); <= 0 disables
    idle_window: int = 6  # frames of net motion the idle test looks at
    idle_fraction: float = 0.35  # without still data: idle below this x the least a primitive moves in a window
    trained_min_recall: float = 0.9  # a primitive is "trained" when held-out recall reaches this

    def __post_init__(self) -> None:
        check_frame(self.frame)
        if not 0.0 <= self.holdout_fraction < 1.0:
            raise ValueError("holdout_fraction must be in [0, 1)")
        if not 0.0 <= self.threshold_quantile <= 1.0:
            raise ValueError("threshold_quantile must be in [0, 1]")
        if self.idle_window < 1:
            raise ValueError("idle_window must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "RecognizerParams":
        """Build from a (team-file) mapping; nested ``vq``/``hmm`` tables; unknown keys are an error."""
        return table_to_params(cls, data, "recognizer")


def table_to_params(cls: type, data: Mapping[str, Any], where: str):
    if not isinstance(data, Mapping):
        raise ValueError(f"{where}: expected a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown parameter(s) {unknown}; known: {sorted(fields)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        sub = {"vq": VQParams, "hmm": HMMParams}.get(name) if cls is RecognizerParams else None
        kwargs[name] = table_to_params(sub, value, f"{where}.{name}") if sub else value
    return cls(**kwargs)


@dataclass(frozen=True)
class PrimitiveSummary:
    """What one primitive does when the imitator executes it (from self-observation)."""

    name: str
    mean_change: tuple[float, float, float]  # net (dx, dy, dtheta), robot frame at the start
    std_change: tuple[float, float, float]
    mean_frames: float  # duration in change-frames
    std_frames: float
    mean_seconds: float
    std_seconds: float
    n_train: int  # executions used for training
    n_heldout: int  # executions kept for testing
    n_dropped: int  # executions dropped because the robot did not move


@dataclass(frozen=True)
class HeldOutReport:
    """Classification of held-out self data: rows = true primitive, columns = recognised."""

    labels: tuple[str, ...]
    confusion: np.ndarray  # (P, P) counts
    correct_scores: tuple[tuple[float, ...], ...]  # per primitive: length-normalised score under its own HMM

    @property
    def accuracy(self) -> float:
        n = int(self.confusion.sum())
        return float(np.trace(self.confusion)) / n if n else float("nan")

    def recall(self) -> dict[str, float]:
        rows = self.confusion.sum(1)
        return {lab: (float(self.confusion[i, i] / rows[i]) if rows[i] else float("nan"))
                for i, lab in enumerate(self.labels)}


@dataclass(frozen=True)
class IdleModel:
    """Idle = a run of poses that stays closer together than any primitive moves in ``window`` frames."""

    window: int
    trans_scale: float  # m over the window: the most-translating primitive's typical spread
    rot_scale: float  # rad over the window: the most-rotating primitive's typical heading range
    threshold: float  # normalised motion below this is idle

    def is_still(self, poses: np.ndarray) -> bool:
        """Idle test of a run of poses (k+1, >=3 columns [.., x, y, theta]): all of them stay close together.

        Uses the spread of the whole run (bounding-box diagonal, heading
        range), not the net change, so a turn-right-then-left, whose net
        change cancels, does not pass as standing still.
        """
        k = len(poses) - 1
        if k < 1:
            return False
        # plain Python: windows are a handful of poses, called once per frame per demonstrator
        xs = [float(p[-3]) for p in poses]
        ys = [float(p[-2]) for p in poses]
        th0 = float(poses[0][-1])
        dth = [(float(p[-1]) - th0 + math.pi) % (2.0 * math.pi) - math.pi for p in poses]
        spread = math.hypot(max(xs) - min(xs), max(ys) - min(ys))
        scale = max(self.window / k, 1.0)
        motion = max(spread / self.trans_scale, (max(dth) - min(dth)) / self.rot_scale) * scale
        return motion < self.threshold


class PrimitiveRecognizer:
    """A trained recogniser. Build with :meth:`fit_poses` / :meth:`fit_changes` or :meth:`load`."""

    def __init__(self, *, params: RecognizerParams, primitives: Sequence[str], codebook: Codebook,
                 bank: HMMBank, thresholds: np.ndarray, outlier_d2: float, idle: IdleModel,
                 summaries: Mapping[str, PrimitiveSummary], report: HeldOutReport, frame_period: float) -> None:
        self.params = params
        self.primitives = tuple(primitives)
        self.codebook = codebook
        self.bank = bank
        self.thresholds = np.asarray(thresholds, dtype=float)
        self.outlier_d2 = float(outlier_d2)
        self.idle = idle
        self.summaries = dict(summaries)
        self.report = report
        self.frame_period = float(frame_period)

    # ------------------------------------------------------------ using

    @property
    def frame(self) -> Frame:
        return self.params.frame  # type: ignore[return-value]

    @property
    def outlier_symbol(self) -> int:
        """Symbol for a change no codeword explains; every HMM gives it only the emission floor."""
        return self.codebook.size

    @property
    def n_symbols(self) -> int:
        return self.codebook.size + 1

    def encode(self, changes: np.ndarray) -> np.ndarray:
        """Per-frame changes (n, 3) in this model's frame -> symbols (n,)."""
        codes, d2 = self.codebook.quantize_with_distance(np.asarray(changes, dtype=float).reshape(-1, 3))
        codes[d2 > self.outlier_d2] = self.outlier_symbol
        return codes

    def log_likelihoods(self, symbols: np.ndarray) -> np.ndarray:
        """(P,) log P(symbols | primitive p)."""
        return self.bank.prefix_loglik(symbols)[:, -1]

    def classify(self, changes: np.ndarray) -> tuple[str, np.ndarray]:
        """Best primitive for one execution's changes, and every primitive's length-normalised score."""
        ch = np.asarray(changes, dtype=float).reshape(-1, 3)
        if ch.shape[0] == 0:
            raise ValueError("cannot classify an empty run of changes")
        scores = self.log_likelihoods(self.encode(ch)) / ch.shape[0]
        return self.primitives[int(np.argmax(scores))], scores

    def accepts(self, index: int, normalised_score: float) -> bool:
        return bool(normalised_score >= self.thresholds[index])

    def hmm(self, name: str) -> DiscreteHMM:
        return self.bank.model(self.primitives.index(name))

    # ------------------------------------------------------------ training

    @classmethod
    def fit_poses(cls, self_data: Mapping[str, Sequence[np.ndarray]],
                  params: RecognizerParams = RecognizerParams()) -> "PrimitiveRecognizer":
        """Train from self-observation pose streams {primitive: [(n, 4) [t, x, y, theta] per execution]}.

        Executions in which the robot did not move (lost command) are dropped;
        the kept ones are used unfiltered, so the HMMs learn vision's noise.
        """
        features: dict[str, list[np.ndarray]] = {}
        nets: dict[str, list[tuple[float, float, float]]] = {}
        secs: dict[str, list[float]] = {}
        dropped: dict[str, int] = {}
        periods: list[float] = []
        still: list[np.ndarray] = []  # lost commands: what vision reports of a robot standing still
        for name, runs in self_data.items():
            features[name], nets[name], secs[name], dropped[name] = [], [], [], 0
            for run in runs:
                arr = as_pose_array(run)
                if arr.shape[0] < 2 or not moved(arr, params.min_translation, params.min_rotation):
                    dropped[name] += 1
                    if arr.shape[0] >= 2:
                        still.append(arr)
                    continue
                features[name].append(pose_changes(arr, params.frame))  # type: ignore[arg-type]
                nets[name].append(net_change(arr))
                secs[name].append(float(arr[-1, 0] - arr[0, 0]))
                periods.extend(np.diff(arr[:, 0]).tolist())
        if not periods:
            raise ValueError("no self-observation execution moved: nothing to train on")
        return cls._fit(features, nets, secs, dropped, params, float(np.median(periods)), still)

    @classmethod
    def fit_changes(cls, changes: Mapping[str, Sequence[np.ndarray]],
                    params: RecognizerParams = RecognizerParams(),
                    frame_period: float = 1.0 / 30.0) -> "PrimitiveRecognizer":
        """Train from per-frame changes {primitive: [(n, 3) per execution]} already in ``params.frame``.

        No motion filter here (the caller filtered). Mean state changes are
        composed robot-frame changes (for ``frame="world"`` they are sums in
        the field frame: the ablation only measures recognition).
        """
        features: dict[str, list[np.ndarray]] = {}
        nets: dict[str, list[tuple[float, float, float]]] = {}
        secs: dict[str, list[float]] = {}
        for name, runs in changes.items():
            features[name] = [np.asarray(r, dtype=float).reshape(-1, 3) for r in runs]
            if params.frame == "robot":
                nets[name] = [compose_changes(r) for r in features[name]]
            else:
                nets[name] = [tuple(float(v) for v in r.sum(0)) for r in features[name]]  # type: ignore[misc]
            secs[name] = [r.shape[0] * frame_period for r in features[name]]
        return cls._fit(features, nets, secs, {k: 0 for k in changes}, params, frame_period)

    @classmethod
    def _fit(cls, features, nets, secs, dropped, params: RecognizerParams, frame_period: float,
             still: Sequence[np.ndarray] = ()):
        names = tuple(features)
        if len(names) < 1:
            raise ValueError("self-observation data names no primitive")
        rng = np.random.default_rng(params.split_seed)
        train: dict[str, list[int]] = {}
        held: dict[str, list[int]] = {}
        for name in names:
            runs = features[name]
            if not runs or any(r.shape[0] == 0 for r in runs):
                raise ValueError(f"primitive {name!r} has no usable execution (all dropped or empty)")
            order = rng.permutation(len(runs))
            n_hold = int(round(params.holdout_fraction * len(runs))) if len(runs) >= 2 else 0
            if params.holdout_fraction > 0.0 and len(runs) >= 2:
                n_hold = min(max(n_hold, 1), len(runs) - 1)
            held[name] = sorted(order[:n_hold].tolist())
            train[name] = sorted(order[n_hold:].tolist())

        X = np.concatenate([features[n][i] for n in names for i in train[n]])
        codebook, _ = train_codebook(X, params.vq)
        _, d2 = codebook.quantize_with_distance(X)
        if params.outlier_scale > 0.0:
            outlier_d2 = float(np.quantile(d2, params.outlier_quantile)) * params.outlier_scale ** 2
            outlier_d2 = max(outlier_d2, 1e-12)
        else:
            outlier_d2 = math.inf
        n_sym = codebook.size + 1

        def encode(ch: np.ndarray) -> np.ndarray:
            c, dd = codebook.quantize_with_distance(ch)
            c[dd > outlier_d2] = codebook.size
            return c

        models = []
        for p_idx, name in enumerate(names):
            seqs = [encode(features[name][i]) for i in train[name]]
            hp = dataclasses.replace(params.hmm, seed=params.hmm.seed + p_idx)
            models.append(baum_welch(seqs, n_sym, hp, init=initial_model(seqs, n_sym, hp)).model)
        bank = HMMBank.from_models(models)

        # held-out confusion and the scores of the correct class
        P = len(names)
        confusion = np.zeros((P, P), dtype=np.int64)
        correct: list[list[float]] = [[] for _ in names]
        calib = held if any(held.values()) else train  # no held-out data: calibrate on training data
        for i, name in enumerate(names):
            for k in calib[name]:
                ch = features[name][k]
                s = bank.prefix_loglik(encode(ch))[:, -1] / ch.shape[0]
                correct[i].append(float(s[i]))
                if calib is held:
                    confusion[i, int(np.argmax(s))] += 1
        report = HeldOutReport(names, confusion, tuple(tuple(c) for c in correct))

        pooled = np.concatenate([np.asarray(c) for c in correct])
        pooled_q = float(np.quantile(pooled, params.threshold_quantile))
        thresholds = np.array([
            (float(np.quantile(c, params.threshold_quantile)) if len(c) >= params.min_calibration else pooled_q)
            - params.threshold_margin for c in correct])

        idle = _calibrate_idle(features, train, names, params, still)
        summaries = {}
        for name in names:
            net = np.asarray(nets[name], dtype=float)
            frames = np.array([r.shape[0] for r in features[name]], dtype=float)
            sec = np.asarray(secs[name], dtype=float)
            summaries[name] = PrimitiveSummary(
                name, tuple(float(v) for v in net.mean(0)), tuple(float(v) for v in net.std(0)),
                float(frames.mean()), float(frames.std()), float(sec.mean()), float(sec.std()),
                len(train[name]), len(held[name]), int(dropped.get(name, 0)))
        return cls(params=params, primitives=names, codebook=codebook, bank=bank, thresholds=thresholds,
                   outlier_d2=outlier_d2, idle=idle, summaries=summaries, report=report,
                   frame_period=frame_period)

    def trained(self) -> dict[str, bool]:
        """Per primitive: does held-out self data classify correctly often enough?"""
        rec = self.report.recall()
        return {n: bool(rec[n] >= self.params.trained_min_recall) for n in self.primitives}

    # ------------------------------------------------------------ files

    def save(self, path: str | os.PathLike) -> None:
        """Write the model atomically (runtime/modelfile.py: arrays + JSON header, no pickle)."""
        arrays = {
            "codebook_mean": self.codebook.mean, "codebook_std": self.codebook.std,
            "codebook_centroids": self.codebook.centroids, "hmm_pi": self.bank.pi, "hmm_A": self.bank.A,
            "hmm_B": self.bank.B, "thresholds": self.thresholds,
        }
        header = {
            "params": self.params.to_dict(),
            "primitives": list(self.primitives),
            "frame_period": self.frame_period,
            "outlier_d2": None if math.isinf(self.outlier_d2) else self.outlier_d2,
            "idle": dataclasses.asdict(self.idle),
            "summaries": [dataclasses.asdict(self.summaries[n]) for n in self.primitives],
            "heldout": {"confusion": self.report.confusion.tolist(),
                        "correct_scores": [list(c) for c in self.report.correct_scores]},
        }
        modelfile.save(path, MODEL_FORMAT, MODEL_VERSION, header, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "PrimitiveRecognizer":
        """Read a model written by :meth:`save`; anything else raises :class:`ModelFileError` naming the file."""
        header, raw = modelfile.load(path, MODEL_FORMAT, MODEL_VERSION, required=_ARRAYS)
        try:
            return cls._from_parts(header, raw)
        except ModelFileError as exc:
            raise ModelFileError(path, exc.reason) from None
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ModelFileError(path, f"inconsistent model file ({type(exc).__name__}: {exc})") from None

    @classmethod
    def _from_parts(cls, header: dict, raw: dict[str, np.ndarray]) -> "PrimitiveRecognizer":
        for k in _ARRAYS:
            if raw[k].dtype.kind != "f" or not np.all(np.isfinite(raw[k])):
                raise ModelFileError(None, f"array {k!r} is not finite floating point")
        params = RecognizerParams.from_dict(header["params"])
        names = tuple(str(n) for n in header["primitives"])
        P = len(names)
        codebook = Codebook(raw["codebook_mean"], raw["codebook_std"], raw["codebook_centroids"])
        models = [DiscreteHMM(raw["hmm_pi"][i], raw["hmm_A"][i], raw["hmm_B"][i]) for i in range(P)]
        bank = HMMBank.from_models(models)
        if raw["hmm_pi"].shape[0] != P or raw["thresholds"].shape != (P,) or bank.n_symbols != codebook.size + 1:
            raise ModelFileError(None, "array shapes do not match the header")
        idle = IdleModel(**header["idle"])
        summaries = {}
        for s in header["summaries"]:
            s = dict(s)
            s["mean_change"] = tuple(s["mean_change"])
            s["std_change"] = tuple(s["std_change"])
            summaries[s["name"]] = PrimitiveSummary(**s)
        if set(summaries) != set(names):
            raise ModelFileError(None, "summaries do not match the primitives")
        ho = header["heldout"]
        report = HeldOutReport(names, np.asarray(ho["confusion"], dtype=np.int64).reshape(P, P),
                               tuple(tuple(float(v) for v in c) for c in ho["correct_scores"]))
        od2 = header["outlier_d2"]
        return cls(params=params, primitives=names, codebook=codebook, bank=bank, thresholds=raw["thresholds"],
                   outlier_d2=math.inf if od2 is None else float(od2), idle=idle, summaries=summaries,
                   report=report, frame_period=float(header["frame_period"]))


def _window_poses(changes: np.ndarray, frame: str) -> np.ndarray:
    """Poses (n+1, 3) reached by a run of changes from the origin (spread is frame-invariant)."""
    ch = np.asarray(changes, dtype=float).reshape(-1, 3)
    if frame == "world":
        xy = np.vstack([[0.0, 0.0], np.cumsum(ch[:, :2], axis=0)])
        th = np.concatenate([[0.0], np.cumsum(ch[:, 2])])
        return np.column_stack([xy, th])
    th = np.concatenate([[0.0], np.cumsum(ch[:, 2])])
    c, s = np.cos(th[:-1]), np.sin(th[:-1])
    x = np.concatenate([[0.0], np.cumsum(c * ch[:, 0] - s * ch[:, 1])])
    y = np.concatenate([[0.0], np.cumsum(s * ch[:, 0] + c * ch[:, 1])])
    return np.column_stack([x, y, th])


def _spread(poses: np.ndarray, window: int) -> tuple[float, float]:
    """(translation spread m, heading range rad) of a pose run, scaled to ``window`` frames."""
    k = max(window / max(poses.shape[0] - 1, 1), 1.0)
    th = (poses[:, 2] - poses[0, 2] + math.pi) % (2.0 * math.pi) - math.pi
    return (math.hypot(float(np.ptp(poses[:, 0])), float(np.ptp(poses[:, 1]))) * k, float(np.ptp(th)) * k)


def _calibrate_idle(features, train, names, params: RecognizerParams,
                    still: Sequence[np.ndarray] = ()) -> IdleModel:
    """Idle test from self-observation: how much each primitive moves in an idle window, and how much
    vision says the robot moves when it stands still (the dropped lost-command executions), if any."""
    W = params.idle_window
    per_prim: list[np.ndarray] = []
    for name in names:
        vals = [_spread(_window_poses(features[name][i][:W], params.frame), W) for i in train[name]]
        per_prim.append(np.asarray(vals))
    trans_scale = max(max(float(np.median(v[:, 0])) for v in per_prim), 1e-9)
    rot_scale = max(max(float(np.median(v[:, 1])) for v in per_prim), 1e-9)

    def motion(v: np.ndarray) -> np.ndarray:
        return np.maximum(v[:, 0] / trans_scale, v[:, 1] / rot_scale)

    # the least a primitive moves (low quantile over its executions), for the least-moving primitive
    least = min(float(np.quantile(motion(v), 0.05)) for v in per_prim)
    threshold = params.idle_fraction * least
    windows = []
    for run in still:
        arr = np.asarray(run, dtype=float)
        for a in range(0, max(arr.shape[0] - W, 0) + 1):
            part = arr[a: a + W + 1, 1:4]
            if part.shape[0] >= 2:
                windows.append(_spread(part, W))
    if len(windows) >= 5:
        noise = float(np.quantile(motion(np.asarray(windows)), 0.95))
        # between the noise of standing still and the least a primitive moves
        threshold = math.sqrt(max(noise, 1e-9) * least) if noise < least else 0.5 * (noise + least)
    return IdleModel(W, trans_scale, rot_scale, threshold)

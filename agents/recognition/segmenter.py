"""Online segmentation of a demonstrator's pose stream into the imitator's own primitives.

The stream is explained piece by piece from the start of its unexplained part:
a piece is one of the imitator's primitives (its net state change matches
the primitive's and its length is one of the primitive's self-observed
durations, mean +/- k std frames), *idle* (standing still, decided from net
motion, not by an HMM) or one frame of *gap* (nothing explains it; kept with
its state change so forward models can bridge it).

What makes a piece explainable (``acceptance``). The imitator's HMMs are
trained on its own body, so they also learn its nuisance: a wheeled robot
never sways sideways between frames, never moves at a tank's speed, never
pauses mid-step. Measured through the full pipeline (bench_pipeline.py), a
per-primitive HMM threshold rejected nearly every window of a humanoid
(sway makes ~4 mm/frame sideways changes the imitator never makes) and many
of a tank's (half the speed, twice the heading noise of its small hat),
even where they plainly drive forward or turn. So by default ("change") a
piece is accepted on what the paper matches on, "the accuracy of
approximating the state change": its net change must be bigger than
standing still's and point within ``max_change_angle`` of the primitive's
mean change (direction, not size: a tank's shorter forward, a humanoid's
slower turn are still a forward and a turn), and frames no codeword
explains are no veto (they get only the emission floor under every HMM).
The HMMs still decide *which* primitive and *where* pieces start and end
(they rank explanations), and a direction cost (``change_weight``) lets the
state-change accuracy enter that ranking too. ``acceptance = "hmm"`` adds
the per-primitive HMM threshold calibrated on held-out self data (the
strict rule, right for a body like the imitator's own).

Choosing the length by the best length-normalised score alone (greedy) drifts
at boundaries: a 7-frame prefix of a 9-frame "forward" scores as well as the
whole, and the next piece starts misaligned. So the decoder compares whole
explanations of the buffered frames (a semi-Markov Viterbi over pieces: sum of
log-likelihoods, gap and idle frames at fixed per-frame scores, a duration
prior as tie-break) and commits the first pieces once they lie
``lookahead_frames`` behind the newest frame. ``lookahead_frames = 0`` is the
greedy rule.

The net change is the robust part: per-frame codes blur under vision noise
and body nuisance; the net change over a whole piece does not (its noise is
that of two poses), so a sideways drift, a side step or a wiggle is caught
there whatever the HMMs say.

Work per new frame is bounded and nothing behind the start is rescored: one
stacked forward step advances every open window (one per candidate start,
for every primitive), one vectorised Viterbi step extends the decoder, and a
commit re-runs the Viterbi recursion only over the few buffered frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from protege.agents.recognition.features import frame_change
from protege.agents.recognition.recognizer import PrimitiveRecognizer, table_to_params
from protege.runtime.geometry import body_frame_delta, wrap_angle
from protege.runtime.messages import Recognized

IDLE = "idle"
GAP = "gap"
ACCEPTANCE = ("change", "hmm")
_GAP, _IDLE = -1, -2  # piece kinds in the decoder's back-pointers (primitives are >= 0)


@dataclass(frozen=True)
class SegmenterParams:
    length_k: float = 2.0  # candidate lengths: each primitive's mean +/- length_k * std frames ...
    min_length_spread: int = 2  # ... but at least +/- this many frames (timing jitter of real robots)
    duration_weight: float = 0.5  # nats per piece per squared spread its length is off the mean (tie-break)
    gap_penalty: float = 1.0  # nats per gap frame below the lowest acceptance threshold: gaps are a last resort
    max_outlier_frames: int = -1  # frames no codeword explains that a primitive piece may still contain; -1: any
    # (such a frame gets only the emission floor under every HMM, so it is no evidence either way; another body's
    # sway is "unexplainable" per frame yet its net change can be a plain forward). 0 = the strict rule
    max_change_angle: float = 30.0  # deg; a piece's net change must point within this of its primitive's
    # (robot-frame models only; 180 disables)
    change_weight: float = 30.0  # nats a piece pays when its net change points max_change_angle off its
    # primitive's (scaled by 1 - cos: 0 when it points exactly along it): the state-change accuracy enters the
    # comparison of explanations, so a primitive does not swallow neighbouring frames that bend its direction
    acceptance: str = "change"  # what makes a piece explainable: "change" = its net state change matches the
    # primitive (direction gate) and every frame is one a codeword explains, the HMMs only rank primitives and
    # place boundaries (robust to another body's sway, slip, cadence); "hmm" = also the HMM score >= the
    # primitive's self-calibrated threshold (the imitator's own body only: other bodies fall mostly to gap)
    idle_score: float | None = None  # nats per idle frame; None: the mean acceptance threshold
    lookahead_frames: int = -1  # commit pieces this far behind the newest frame; -1: the longest candidate
    max_run_frames: int = 60  # an idle or gap run is emitted at this length even if it goes on
    max_fill_frames: int = 6  # up to this many missing camera frames are interpolated; more restarts
    frame_period: float = 0.0  # s between camera frames; 0: the recogniser's self-observation period

    def __post_init__(self) -> None:
        if self.change_weight < 0:
            raise ValueError("change_weight must be >= 0")
        if self.max_outlier_frames < -1:
            raise ValueError("max_outlier_frames must be >= 0, or -1 for no limit")
        if self.length_k < 0 or self.min_length_spread < 0 or self.duration_weight < 0:
            raise ValueError("length_k, min_length_spread and duration_weight must be >= 0")
        if self.lookahead_frames < -1:
            raise ValueError("lookahead_frames must be >= 0, or -1 for the longest candidate")
        if self.max_run_frames < 1:
            raise ValueError("max_run_frames must be >= 1")
        if self.max_fill_frames < 0 or self.frame_period < 0:
            raise ValueError("max_fill_frames and frame_period must be >= 0")
        if self.acceptance not in ACCEPTANCE:
            raise ValueError(f"unknown acceptance {self.acceptance!r}; use one of {ACCEPTANCE}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SegmenterParams":
        """Build from a (team-file) mapping; unknown keys are an error."""
        return table_to_params(cls, data, "segmenter")


@dataclass(frozen=True)
class Segment:
    """One recognised piece of a stream: a primitive, "idle" or "gap"."""

    label: str
    start_t: float  # time of the pose the piece starts from
    end_t: float  # time of the pose it ends at
    frames: int  # change-frames covered
    dx: float  # net change over the piece, robot frame at its start (m, m, rad)
    dy: float
    dtheta: float
    score: float  # length-normalised log-likelihood; idle/gap: the best rejected score (-inf if none)

    def to_recognized(self, imitator: str, demonstrator: str, t: float | None = None) -> Recognized:
        return Recognized(t=self.end_t if t is None else t, imitator=imitator, demonstrator=demonstrator,
                          label=self.label, start_t=self.start_t, end_t=self.end_t, frames=self.frames,
                          dx=self.dx, dy=self.dy, dtheta=self.dtheta,
                          score=self.score if math.isfinite(self.score) else Recognized.NO_SCORE)


@dataclass
class SegmenterStats:
    frames: int = 0  # poses accepted
    out_of_order: int = 0  # poses dropped: timestamp not after the previous one
    filled: int = 0  # missing frames interpolated
    restarts: int = 0  # stream restarted after a long loss of track


class OnlineSegmenter:
    """Segments one robot's stream as poses arrive. Feed with :meth:`push`, finish with :meth:`flush`."""

    def __init__(self, recognizer: PrimitiveRecognizer, params: SegmenterParams = SegmenterParams()) -> None:
        self.recognizer = recognizer
        self.params = params
        self.period = params.frame_period or recognizer.frame_period
        rec = recognizer
        P = len(rec.primitives)
        lo, hi, mean, spread = [], [], [], []
        for name in rec.primitives:
            s = rec.summaries[name]
            half = max(params.length_k * s.std_frames, float(params.min_length_spread))
            lo.append(max(1, int(math.floor(s.mean_frames - half))))
            hi.append(max(1, int(math.ceil(s.mean_frames + half))))
            mean.append(s.mean_frames)
            spread.append(max(s.std_frames, 1.0))
        self.max_len = K = max(hi)
        L = np.arange(1, K + 1)
        self._cand = np.zeros((P, K), dtype=bool)
        self._partial = np.zeros((P, K), dtype=bool)  # lengths a piece still running at the frontier may have
        for p in range(P):
            self._cand[p, lo[p] - 1: hi[p]] = True
            self._partial[p, : hi[p]] = True
        self._penalty = params.duration_weight * ((L[None, :] - np.array(mean)[:, None])
                                                  / np.array(spread)[:, None]) ** 2
        self._inv_len = 1.0 / L
        # the gate is a robot-frame idea; the field-frame ablation stays the paper's HMM-only match
        self._gate = params.max_change_angle < 180.0 and rec.frame == "robot"
        # "change" acceptance needs the net-change gate; without it the HMM threshold is the only test left
        self.acceptance = params.acceptance if self._gate else "hmm"
        if self.acceptance == "hmm":
            self._thr = rec.thresholds[:, None] * L[None, :]  # threshold on the summed log-likelihood
        else:  # "change": the gates below decide; any finite HMM score is good enough
            self._thr = np.full((P, K), -np.inf)
        # per-frame scores of the two non-primitive pieces, in a primitive frame's units (nats):
        # a gap frame is worth less than any accepted primitive frame; an idle frame like a barely
        # accepted one, so a frame a primitive explains well goes to the primitive even when still-ish
        lowest = float(rec.thresholds.min())
        floor = rec.params.hmm.emission_floor
        if self.acceptance == "change" and floor > 0.0:
            # every frame scores at least log(floor) under every HMM: a piece that passes the gates
            # always beats gap, so gap means "no primitive's state change matches"
            lowest = min(lowest, math.log(floor))
        self._gap_score = lowest - params.gap_penalty
        self._idle_score = float(rec.thresholds.mean()) if params.idle_score is None else float(params.idle_score)
        # direction of each primitive's mean net change, in units where a typical primitive is ~1
        self._scale = np.array([rec.idle.trans_scale, rec.idle.trans_scale, rec.idle.rot_scale])
        means = np.array([rec.summaries[n].mean_change for n in rec.primitives]) / self._scale
        self._dir = means / np.maximum(np.linalg.norm(means, axis=1, keepdims=True), 1e-12)
        self._cos_min = math.cos(math.radians(params.max_change_angle))
        self._outlier = rec.outlier_symbol
        self.lag = K if params.lookahead_frames < 0 else params.lookahead_frames
        self._W = rec.idle.window
        self._pi, self._A, self._Bt = rec.bank.pi, rec.bank.A, rec.bank._Bt
        self.stats = SegmenterStats()
        self.reset()

    def reset(self) -> None:
        """Forget the stream (buffered frames and any open idle/gap run are dropped)."""
        P, K, N = self._pi.shape[0], self.max_len, self._pi.shape[1]
        self._poses: list[tuple[float, float, float, float]] = []  # pose j starts change-frame j
        self._codes: list[int] = []
        self._idle: list[bool] = []  # per change-frame: inside a stationary window
        self._fed = 0  # change-frames fed to the decoder (their idle flag is final)
        self._base = 0  # first uncommitted change-frame
        # open windows: slot l holds the window of length l+1 ending at the decoder frontier
        self._alpha = np.zeros((P, K, N))
        self._cum = np.full((P, K), -np.inf)
        self._nout = np.zeros(K, dtype=np.int64)  # outlier frames in each open window
        self._win: list[np.ndarray] = []  # per frontier j > base: window log-likelihoods minus change cost (P, K)
        self._cost: list[np.ndarray] = []  # per frontier j > base: the change cost taken off (P, K)
        self._f: list[float] = [0.0]  # Viterbi score of explaining frames base .. base+i-1
        self._back: list[tuple[int, int]] = [(0, 0)]  # (kind, length) of the last piece
        self._run: list | None = None  # open idle/gap run: [label, start pose, frames, best score]
        self._off = 0  # absolute index of _poses[0] / _codes[0] / _idle[0]

    @property
    def buffered(self) -> int:
        """Change-frames received but not yet committed."""
        return self._off + len(self._codes) - self._base

    # ------------------------------------------------------------ input

    def push(self, t: float, x: float, y: float, theta: float) -> list[Segment]:
        """Add one pose; returns the segments this completes (often none)."""
        if not all(math.isfinite(v) for v in (t, x, y, theta)):
            raise ValueError(f"pose must be finite, got {(t, x, y, theta)}")
        out: list[Segment] = []
        new = [(float(t), float(x), float(y), wrap_angle(float(theta)))]
        if self._poses:
            last = self._poses[-1]
            dt = t - last[0]
            if dt <= 0.0:
                self.stats.out_of_order += 1
                return out
            steps = int(round(dt / self.period)) if self.period > 0 else 1
            if steps > self.params.max_fill_frames + 1:
                out.extend(self.flush())
                self._restart()
                self.stats.restarts += 1
            elif steps > 1:
                new = _interpolate(last, new[0], steps)
                self.stats.filled += steps - 1
        self.stats.frames += 1
        if not self._poses:
            self._poses.append(new[-1])
            return out
        frame = self.recognizer.frame
        prev = self._poses[-1]
        changes = []
        for p in new:
            changes.append(frame_change(prev[1:], p[1:], frame))
            prev = p
        for p, code in zip(new, self.recognizer.encode(np.array(changes)).tolist()):
            self._poses.append(p)
            self._codes.append(code)
            self._idle.append(False)
            self._mark_idle(self._W)
        # a frame's idle flag is final once every window containing it is complete
        final = self._off + len(self._codes) - (self._W - 1)
        while self._fed < final:
            self._feed()
        out.extend(self._commit(self._fed - self.lag))
        self._trim()
        return out

    def push_many(self, poses: Iterable[tuple[float, float, float, float]]) -> list[Segment]:
        out: list[Segment] = []
        for p in poses:
            out.extend(self.push(*p))
        return out

    def flush(self) -> list[Segment]:
        """Explain everything buffered (end of an episode, loss of track) and close the open run."""
        n = len(self._codes)
        if n and self._fed < self._off + n:
            self._mark_idle(min(self._W, self._off + n - self._base))
        while self._fed < self._off + n:
            self._feed()
        out = self._commit(self._fed, open_end=False)
        if self._run is not None:
            out.append(self._close_run(self._fed))
        return out

    def _restart(self) -> None:
        stats = self.stats
        self.reset()
        self.stats = stats

    # ------------------------------------------------------------ decoder

    def _mark_idle(self, w: int) -> None:
        """If the last ``w`` change-frames are stationary, flag them all as idle-eligible."""
        n = len(self._codes)
        if w < 1 or n < w:
            return
        if self.recognizer.idle.is_still(self._poses[n - w: n + 1]):
            for i in range(max(n - w, self._fed - self._off), n):
                self._idle[i] = True

    def _feed(self) -> None:
        """Advance the decoder frontier by one change-frame: one forward step, one Viterbi step."""
        j = self._fed
        o = self._codes[j - self._off]
        Bo = self._Bt[o]  # (P, N)
        a = np.matmul(self._alpha[:, :-1, :], self._A) * Bo[:, None, :]
        a = np.concatenate([(self._pi * Bo)[:, None, :], a], axis=1)
        s = a.sum(2)
        with np.errstate(divide="ignore"):
            logs = np.log(s)
        self._alpha = a / np.where(s > 0.0, s, 1.0)[:, :, None]
        self._cum = np.concatenate([logs[:, :1], self._cum[:, :-1] + logs[:, 1:]], axis=1)
        is_out = int(o == self._outlier)
        self._nout = np.concatenate([[is_out], self._nout[:-1] + is_out])
        self._fed = j + 1
        win = self._cum.copy()
        # a window holding frames no codeword explains cannot be a primitive
        if self.params.max_outlier_frames >= 0:
            win[:, self._nout > self.params.max_outlier_frames] = -np.inf
        cost = self._gate_direction(win, j + 1) if self._gate else np.zeros_like(win)
        self._win.append(win - cost)
        self._cost.append(cost)
        self._viterbi_step(len(self._win))

    def _gate_direction(self, win: np.ndarray, end: int) -> np.ndarray:
        """Reject candidate windows ending at pose ``end`` whose net change is too small or points away;
        return the change cost (P, K) of the others (``change_weight`` x (1 - cos) / (1 - cos max angle)).

        Per-frame codes blur under vision noise; the net change over a whole
        piece does not (its noise is that of two poses), so a sideways drift
        or a wiggle that the HMM would let through is caught here. Only the
        direction is checked, not the size: a tank's shorter forward is
        still a forward.
        """
        hi = end - self._off
        n = min(self.max_len, hi)
        seg = np.asarray(self._poses[hi - n: hi + 1])
        start, last = seg[-2::-1], seg[-1]  # start of the window of length 1, 2, .. n
        ddx, ddy = last[1] - start[:, 1], last[2] - start[:, 2]
        c, s = np.cos(start[:, 3]), np.sin(start[:, 3])
        dth = (last[3] - start[:, 3] + math.pi) % (2.0 * math.pi) - math.pi
        v = np.column_stack([c * ddx + s * ddy, -s * ddx + c * ddy, dth]) / self._scale
        size = np.linalg.norm(v, axis=1)
        cos = (self._dir @ v.T) / np.maximum(size, 1e-12)  # (P, n)
        # a primitive moves: a net change no bigger than standing still's is no primitive either
        bad = (cos < self._cos_min) | (size < self.recognizer.idle.threshold)[None, :]
        part = win[:, :n]
        part[bad & self._cand[:, :n]] = -np.inf
        cost = np.zeros_like(win)
        if self.params.change_weight > 0.0:
            cost[:, :n] = self.params.change_weight * np.clip(1.0 - cos, 0.0, 2.0) / max(1.0 - self._cos_min, 1e-9)
        return cost

    def _viterbi_step(self, i: int) -> None:
        """f[i] from f[i-1 ..]: frontier i frames after base (window table already appended)."""
        K = self.max_len
        win = self._win[i - 1]
        n = min(i, K)  # pieces may not reach behind base
        f = self._f
        fprev = np.asarray(f[i - 1: i - n - 1 if i - n - 1 >= 0 else None: -1])  # f[i-1], f[i-2], .. f[i-n]
        valid = self._cand[:, :n] & (win[:, :n] > -np.inf) & (win[:, :n] >= self._thr[:, :n])
        best, back = f[i - 1] + self._gap_score, (_GAP, 1)
        if self._idle[self._base + i - 1 - self._off]:
            idle = f[i - 1] + self._idle_score
            if idle > best:
                best, back = idle, (_IDLE, 1)
        if valid.any():
            tot = np.where(valid, win[:, :n] - self._penalty[:, :n] + fprev[None, :], -np.inf)
            k = int(np.argmax(tot))
            p, l_idx = divmod(k, n)
            if tot[p, l_idx] > best:
                best, back = float(tot[p, l_idx]), (p, l_idx + 1)
        if len(f) > i:
            f[i], self._back[i] = best, back
        else:
            f.append(best)
            self._back.append(back)

    def _commit(self, upto: int, open_end: bool = True) -> list[Segment]:
        """Emit the decoded pieces that end at or before absolute frame ``upto``.

        With ``open_end`` the best explanation may end in a primitive still
        running at the frontier (a prefix of it), so the frames just behind the
        frontier are not forced into gap to make a piece end there.
        """
        i = len(self._win)
        if i == 0 or upto <= self._base:
            return []
        pieces = []
        if open_end:
            n = min(i, self.max_len)
            win = self._win[i - 1][:, :n]
            ok = self._partial[:, :n] & (win > -np.inf) & (win >= self._thr[:, :n])
            if ok.any():
                fprev = np.asarray(self._f[i - 1: i - n - 1 if i - n - 1 >= 0 else None: -1])
                tot = np.where(ok, win + fprev[None, :], -np.inf)
                k = int(np.argmax(tot))
                p, l_idx = divmod(k, n)
                if tot[p, l_idx] > self._f[i]:
                    i -= l_idx + 1  # trace back from the running piece's start; it is never committed
        while i > 0:
            kind, length = self._back[i]
            pieces.append((kind, i - length, i))
            i -= length
        pieces.reverse()
        ready = [pc for pc in pieces if self._base + pc[2] <= upto]
        if open_end and not self._emits(ready) and len(self._win) < 2 * self.max_len + self.lag:
            # nothing to report yet (the open idle/gap run just grows): keep the frames
            # uncommitted, which also spares the rebase; bounded by the length check
            return []
        out: list[Segment] = []
        done = 0
        for kind, a, b in ready:
            out.extend(self._emit(kind, self._base + a, self._base + b, a))
            done = b
        if done:
            self._rebase(done)
        return out

    def _emits(self, pieces: list[tuple[int, int, int]]) -> bool:
        """Would committing these pieces complete a segment?"""
        label = self._run[0] if self._run is not None else None
        frames = self._run[2] if self._run is not None else 0
        for kind, a, b in pieces:
            if kind >= 0:
                return True
            lab = GAP if kind == _GAP else IDLE
            if label is not None and lab != label:
                return True
            label, frames = lab, (frames if label == lab else 0) + (b - a)
            if frames >= self.params.max_run_frames:
                return True
        return False

    def _emit(self, kind: int, a: int, b: int, rel: int) -> list[Segment]:
        out: list[Segment] = []
        if kind >= 0:
            if self._run is not None:
                out.append(self._close_run(a))
            win = self._win[rel + (b - a) - 1] + self._cost[rel + (b - a) - 1]
            score = float(win[kind, b - a - 1]) / (b - a)
            pa, pb = self._pose(a), self._pose(b)
            d = body_frame_delta(pa[1], pa[2], pa[3], pb[1], pb[2], pb[3])
            out.append(Segment(self.recognizer.primitives[kind], pa[0], pb[0], b - a, d[0], d[1], d[2], score))
            return out
        label = GAP if kind == _GAP else IDLE
        if self._run is not None and self._run[0] != label:
            out.append(self._close_run(a))
        if self._run is None:
            self._run = [label, a, 0, -math.inf]
        self._run[2] += b - a
        # best score of any primitive window lying inside the run and ending here: how close it came
        inside = min(b - self._run[1], self.max_len)
        win = (self._win[rel + (b - a) - 1] + self._cost[rel + (b - a) - 1])[:, :inside]
        ok = self._cand[:, :inside]
        if ok.any():
            self._run[3] = max(self._run[3], float((win * self._inv_len[:inside])[ok].max()))
        if self._run[2] >= self.params.max_run_frames:
            out.append(self._close_run(b))
        return out

    def _close_run(self, end: int) -> Segment:
        label, start, frames, score = self._run  # type: ignore[misc]
        self._run = None
        pa, pb = self._pose(start), self._pose(end)
        d = body_frame_delta(pa[1], pa[2], pa[3], pb[1], pb[2], pb[3])
        return Segment(label, pa[0], pb[0], frames, d[0], d[1], d[2], score)

    def _pose(self, j: int) -> tuple[float, float, float, float]:
        return self._poses[j - self._off]

    def _rebase(self, done: int) -> None:
        """Move base past committed frames and redo the Viterbi recursion over the rest (no HMM work)."""
        self._base += done
        del self._win[:done]
        del self._cost[:done]
        self._f, self._back = [0.0], [(0, 0)]
        for i in range(1, len(self._win) + 1):
            self._viterbi_step(i)

    def _trim(self) -> None:
        # keep poses from the oldest one still needed (an open run's start, or base)
        keep = self._base if self._run is None else min(self._base, self._run[1])
        drop = keep - self._off
        if drop > 256:
            del self._poses[:drop]
            del self._codes[:drop]
            del self._idle[:drop]
            self._off += drop


def _interpolate(a: tuple[float, float, float, float], b: tuple[float, float, float, float],
                 steps: int) -> list[tuple[float, float, float, float]]:
    """Poses for the frames the camera missed between a and b (b included), evenly spaced."""
    dth = wrap_angle(b[3] - a[3])
    out = []
    for k in range(1, steps + 1):
        f = k / steps
        out.append((a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2]),
                    wrap_angle(a[3] + f * dth)))
    return out


class MultiSegmenter:
    """One :class:`OnlineSegmenter` per observed demonstrator, created on first sight."""

    def __init__(self, recognizer: PrimitiveRecognizer, params: SegmenterParams = SegmenterParams()) -> None:
        self.recognizer = recognizer
        self.params = params
        self.segmenters: dict[str, OnlineSegmenter] = {}

    def push(self, demonstrator: str, t: float, x: float, y: float, theta: float) -> list[Segment]:
        seg = self.segmenters.get(demonstrator)
        if seg is None:
            seg = self.segmenters[demonstrator] = OnlineSegmenter(self.recognizer, self.params)
        return seg.push(t, x, y, theta)

    def flush(self, demonstrator: str | None = None) -> dict[str, list[Segment]]:
        """Flush one demonstrator (or all) at an episode's end."""
        ids = [demonstrator] if demonstrator is not None else list(self.segmenters)
        return {i: self.segmenters[i].flush() for i in ids if i in self.segmenters}

    def reset(self) -> None:
        for seg in self.segmenters.values():
            seg.reset()

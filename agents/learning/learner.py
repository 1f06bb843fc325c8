"""The learner: every demonstrator's recognised pieces in, behaviours, predictions and learning preferences out.

A pure library (no zenoh, no files, no clock): feed it pieces and referee events, read its state. One forward
model per demonstrator plus the imitator's main model; behaviours permanent in a demonstrator's model go to
the candidate buffer (behaviours of the main model flagged `candidate`) and either become the imitator's or
die. docs/learning.md explains the mechanisms and every choice the paper leaves open.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterable, Mapping

import numpy as np

from ...runtime.geometry import DEFAULT_FIELD, FieldSpec, wrap_angle
from .forward_model import MAIN, ForwardModel
from .items import GAP, IDENTITY, IDLE, Behaviour, Change, PrimitiveEffect, change_distance, compose, \
    compose_all, expand, repeat_count, repeated_unit, within
from .matching import StreamMatcher
from .params import LearningParams
from .situation import Outcome, Situation, _finite, outcome, usefulness

STATE_VERSION = 1
REFEREE_EVENTS = ("goal", "own_goal", "timeout", "reset", "start")
COUNTS = ("created", "adopted", "removed_decay", "removed_unused", "removed_evicted", "permanent", "buffered",
          "promoted", "killed", "comparisons", "practised")


@dataclass(frozen=True)
class Piece:
    """One recognised piece of a demonstrator's stream, as the segmenter emits it."""

    label: str  # an imitator primitive name, "gap" or "idle" (idle pieces are not items: skipped)
    start_t: float
    end_t: float
    change: Change  # observed net (dx, dy, dtheta), robot frame at its start
    before: Situation | None = None
    after: Situation | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.label, str) or not self.label:
            raise ValueError(f"a piece needs a label, got {self.label!r}")
        if not _finite(self.start_t, self.end_t) or self.end_t < self.start_t:
            raise ValueError(f"piece {self.label!r}: bad times {self.start_t!r} .. {self.end_t!r}")
        if len(self.change) != 3 or not _finite(*self.change):
            raise ValueError(f"piece {self.label!r}: non-finite change {self.change!r}")
        object.__setattr__(self, "start_t", float(self.start_t))
        object.__setattr__(self, "end_t", float(self.end_t))
        object.__setattr__(self, "change", tuple(float(v) for v in self.change))
        for s in (self.before, self.after):
            if s is not None and not isinstance(s, Situation):
                raise ValueError(f"piece {self.label!r}: before/after must be Situation or None")

    def to_dict(self) -> dict:
        return {"label": self.label, "t": [self.start_t, self.end_t], "change": list(self.change),
                "before": None if self.before is None else self.before.to_list(),
                "after": None if self.after is None else self.after.to_list()}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Piece":
        sit = lambda v: None if v is None else Situation.from_list(v)  # noqa: E731
        return cls(str(d["label"]), float(d["t"][0]), float(d["t"][1]), tuple(d["change"]),  # type: ignore[arg-type]
                   sit(d["before"]), sit(d["after"]))


@dataclass(frozen=True)
class ItemSeen:
    """One item parsed out of a demonstrator's stream: what acting learns from."""

    demonstrator: str
    item: str  # item name (primitive or behaviour)
    primitives: tuple[str, ...]  # what it expands to (a parameterized one: with its k)
    k: int
    start_t: float
    end_t: float
    before: Situation | None
    after: Situation | None
    outcome: Outcome
    bridged_gap: bool  # the item is the bridge of a gap piece
    change: Change = IDENTITY  # the observed net change (robot frame at its start)
    predicted: str | None = None  # what the demonstrator's model had predicted for this step (None: no context)
    right: bool | None = None  # whether that prediction was right
    amends: bool = False  # re-issues the previous item of this stream with the referee's credit added


@dataclass
class _Item:
    name: str
    k: int
    primitives: tuple[str, ...]
    change: Change
    start_t: float
    end_t: float
    before: Situation | None
    after: Situation | None
    bridged: bool = False


class _Stream:
    """Per demonstrator: pending pieces, the context (last item), the predictions awaiting evaluation."""

    def __init__(self) -> None:
        self.pending: list[Piece] = []
        self.labels: list[str] = []
        self.ctx: tuple[str, int, tuple[str, ...]] | None = None  # last item: name, k, primitives
        self.preds: dict[str, tuple[str, str]] = {}  # model -> (context used, predicted item)
        self.step = 0  # items seen
        self.last: ItemSeen | None = None  # the item a referee's goal would be credited to
        self.right = self.total = 0  # its model's evaluated predictions
        self.main_right = self.main_total = 0  # the main model's, on this stream
        self.matcher = StreamMatcher()
        self.bridge_key: object = None
        self.bridge_table: tuple[list[str], list[int], np.ndarray, np.ndarray] | None = None

    def state(self) -> dict:
        return {"pending": [p.to_dict() for p in self.pending],
                "ctx": None if self.ctx is None else [self.ctx[0], self.ctx[1], list(self.ctx[2])],
                "preds": {k: list(v) for k, v in self.preds.items()}, "step": self.step,
                "last": None if self.last is None else _seen_to_dict(self.last),
                "counts": [self.right, self.total, self.main_right, self.main_total]}

    @classmethod
    def from_state(cls, d: Mapping) -> "_Stream":
        s = cls()
        s.pending = [Piece.from_dict(p) for p in d["pending"]]
        s.labels = [p.label for p in s.pending]
        s.ctx = None if d["ctx"] is None else (str(d["ctx"][0]), int(d["ctx"][1]), tuple(d["ctx"][2]))
        s.preds = {str(k): (str(v[0]), str(v[1])) for k, v in d["preds"].items()}
        s.step = int(d["step"])
        s.last = None if d["last"] is None else _seen_from_dict(d["last"])
        s.right, s.total, s.main_right, s.main_total = (int(v) for v in d["counts"])
        return s


class Learner:
    """Online learning from many demonstrators at once (see the module docstring)."""

    def __init__(self, effects: Mapping[str, PrimitiveEffect], demonstrators: Iterable[str] = (),
                 params: LearningParams = LearningParams(), field: FieldSpec = DEFAULT_FIELD) -> None:
        if not effects:
            raise ValueError("the learner needs the imitator's primitive effects")
        for name, e in effects.items():
            if not isinstance(e, PrimitiveEffect) or e.name != name:
                raise ValueError(f"effects[{name!r}] must be a PrimitiveEffect named {name!r}")
        self.effects: dict[str, PrimitiveEffect] = dict(effects)
        self.params = params
        self.field = field
        self._prims = tuple(self.effects)
        self._main = ForwardModel(MAIN, self._prims)
        self._models: dict[str, ForwardModel] = {}
        self._streams: dict[str, _Stream] = {}
        self.lp: dict[str, float] = {}  # learning preference per demonstrator, in [0, 1]
        self.counts: dict[str, int] = {c: 0 for c in COUNTS}
        self.gaps: dict = {"seen": 0, "bridged": 0, "unbridged": 0, "still": 0, "by": {}}
        self._defs: dict[str, tuple[tuple[str, ...], bool, int]] = {}  # behaviour -> (sequence, repeat, head)
        self._geom_cache: dict[tuple[str, int], tuple[Change, float]] = {}
        self._kcache: dict[str, tuple[np.ndarray, np.ndarray, int]] = {}  # parameterized: changes, durations
        # for k = min_k .. max_k, and min_k
        for d in demonstrators:
            self._ensure(d)

    # ================================================================ public API

    def observe(self, demonstrator: str, piece: Piece) -> list[ItemSeen]:
        """Feed one recognised piece; returns the items whose parse became final with it."""
        if not isinstance(piece, Piece):
            raise TypeError(f"observe() takes a Piece, got {type(piece).__name__}")
        if piece.label not in self.effects and piece.label not in (GAP, IDLE):
            raise ValueError(f"unknown label {piece.label!r}: not a primitive ({', '.join(self._prims)}), "
                             f"{GAP!r} or {IDLE!r}")
        st = self._ensure(demonstrator)
        if piece.label == IDLE:
            return []
        if piece.label == GAP:
            item = self._bridge(demonstrator, st, piece)
            if item == IDLE:
                return []  # closest to standing still: a pause, skipped like an idle piece
            out = self._parse(demonstrator, st, final=True)
            if item is None:
                self._break(st)
            else:
                out.append(self._step(demonstrator, st, item))  # type: ignore[arg-type]
            return out
        st.pending.append(piece)
        st.labels.append(piece.label)
        return self._parse(demonstrator, st, final=False)

    def referee(self, demonstrator: str, event: str) -> list[ItemSeen]:
        """A referee event about the demonstrator's episode: finish pending items, credit a goal or own goal
        to the item just seen, and break the stream context (the next piece has no predecessor)."""
        if event not in REFEREE_EVENTS:
            raise ValueError(f"unknown referee event {event!r}; known: {', '.join(REFEREE_EVENTS)}")
        st = self._ensure(demonstrator)
        out = self._parse(demonstrator, st, final=True)
        if event in ("goal", "own_goal") and st.last is not None:
            just_parsed = bool(out) and out[-1] is st.last
            credited = self._credit(demonstrator, st, goal=event == "goal")
            if just_parsed:
                out[-1] = replace(credited, amends=False)
            else:
                out.append(credited)
        self._break(st)
        return out

    def practised(self, previous: str, item: str, primitives: tuple[str, ...], useful: float) -> bool:
        """The imitator itself did `item` after `previous` and `useful` came of it: its main model learns from its
        own play as it learns from a demonstrator's stream (the link's confidence, the item's usefulness, a
        candidate behaviour's permanency up when useful, down when harmful). False: the main model has no such
        item (any more)."""
        m, p = self._main, self.params
        name = item if item in m else (primitives[0] if len(primitives) == 1 and primitives[0] in m else None)
        if name is None:
            return False
        if previous and previous in m:
            m.learn(previous, name, p.confidence_step * p.main_rate)
        s = m.stats[name]
        s.uses += 1
        s.add(useful, p.usefulness_memory, 1.0)
        b = m.behaviours.get(name)
        if b is not None and not b.permanent:
            if useful > p.useful_min:
                self._raise(m, b, p.perm_step)
            elif useful < -p.useful_min:
                self._lower(m, b, p.perm_step)
        self.counts["practised"] += 1
        return True

    def flush(self, demonstrator: str) -> list[ItemSeen]:
        """Finish every pending item now (end of the data); the context is kept."""
        st = self._streams.get(demonstrator)
        return [] if st is None else self._parse(demonstrator, st, final=True)

    def prediction(self, demonstrator: str) -> tuple[str, float] | None:
        """The demonstrator's model's predicted next item and its confidence (None without a context)."""
        st = self._streams.get(demonstrator)
        if st is None or demonstrator not in st.preds:
            return None
        ctx, pred = st.preds[demonstrator]
        m = self._models[demonstrator]
        if ctx not in m or pred not in m:
            return None
        return pred, m.confidence(ctx, pred)

    def main_prediction(self, demonstrator: str) -> tuple[str, float] | None:
        """What the imitator's main model predicts that demonstrator does next."""
        st = self._streams.get(demonstrator)
        if st is None or MAIN not in st.preds:
            return None
        ctx, pred = st.preds[MAIN]
        if ctx not in self._main or pred not in self._main:
            return None
        return pred, self._main.confidence(ctx, pred)

    def main_repertoire(self) -> list[Behaviour]:
        """Copies of the main model's behaviours: the permanent ones, then the candidates (`candidate` True)."""
        bs = list(self._main.behaviours.values())
        return [b.copy() for b in bs if b.permanent] + [b.copy() for b in bs if not b.permanent]

    def models(self) -> Mapping[str, ForwardModel]:
        """Every forward model by demonstrator, plus "main" (live objects: read them, or seed them with add())."""
        out: dict[str, ForwardModel] = dict(self._models)
        out[MAIN] = self._main
        return out

    def demonstrators(self) -> list[str]:
        """Every demonstrator with a model, in the order first seen."""
        return list(self._models)

    def pending(self, demonstrator: str) -> int:
        """Pieces of that stream still waiting for the parse (bounded by `lookahead`)."""
        st = self._streams.get(demonstrator)
        return 0 if st is None else len(st.pending)

    def item_change(self, name: str, k: int = 1) -> Change:
        """Predicted robot-frame change of an item (primitive or known behaviour), from self-observation."""
        return self._geom(name, k)[0]

    def item_duration(self, name: str, k: int = 1) -> float:
        """Self-observed duration of an item (s): what the comparisons and the gap tie-break favour less of."""
        return self._geom(name, k)[1]

    def item_primitives(self, name: str, k: int = 1) -> tuple[str, ...]:
        """What executing the item means, primitive by primitive."""
        return self._expand(name, k)

    def summary(self) -> dict:
        """Json-able: per model its items and permanencies, LPs, accuracies, gap bridges, mechanism counts."""
        models = {}
        for key, m in self.models().items():
            models[key] = {
                "matrix_size": m.n,
                "behaviours": [{"name": b.name, "permanency": round(b.permanency, 4), "permanent": b.permanent,
                                "candidate": b.candidate, "source": b.source, "repeat": b.repeat, "head": b.head,
                                "length": len(b.sequence), "uses": m.stats[b.name].uses,
                                "usefulness": round(m.stats[b.name].usefulness, 4),
                                **({"ks": {str(k): c for k, c in sorted(b.ks.items())}} if b.repeat else {})}
                               for b in m.behaviours.values()],
            }
        acc = {}
        for d, st in self._streams.items():
            acc[d] = {"right": st.right, "total": st.total,
                      "rate": st.right / st.total if st.total else None,
                      "main_right": st.main_right, "main_total": st.main_total,
                      "main_rate": st.main_right / st.main_total if st.main_total else None}
        return {"lp": dict(self.lp), "models": models, "accuracy": acc,
                "gaps": {"seen": self.gaps["seen"], "bridged": self.gaps["bridged"],
                         "unbridged": self.gaps["unbridged"], "still": self.gaps["still"],
                         "by": dict(self.gaps["by"])},
                "counts": dict(self.counts)}

    def state(self) -> dict:
        """Everything learned, as json-able values and numpy arrays (no pickle): from_state() restores it."""
        return {"version": STATE_VERSION, "primitives": list(self._prims),
                "lp": dict(self.lp), "counts": dict(self.counts),
                "gaps": {"seen": self.gaps["seen"], "bridged": self.gaps["bridged"],
                         "unbridged": self.gaps["unbridged"], "still": self.gaps["still"],
                         "by": dict(self.gaps["by"])},
                "main": self._main.state(),
                "models": {d: m.state() for d, m in self._models.items()},
                "streams": {d: st.state() for d, st in self._streams.items()}}

    @classmethod
    def from_state(cls, state: Mapping, effects: Mapping[str, PrimitiveEffect],
                   params: LearningParams = LearningParams(), field: FieldSpec = DEFAULT_FIELD) -> "Learner":
        """Restore a learner saved by state(); a mismatch (version, primitives) is a ValueError."""
        try:
            version = int(state["version"])
        except (KeyError, TypeError, ValueError):
            raise ValueError("not a learner state: no version") from None
        if version != STATE_VERSION:
            raise ValueError(f"learner state version {version}, this code reads {STATE_VERSION}")
        lr = cls(effects, (), params, field)
        if list(state["primitives"]) != list(lr._prims):
            raise ValueError(f"state was learned with primitives {list(state['primitives'])}, not {list(lr._prims)}")
        try:
            lr._main = ForwardModel.from_state(state["main"], lr._prims)
            lr._models = {str(d): ForwardModel.from_state(m, lr._prims) for d, m in state["models"].items()}
            lr._streams = {str(d): _Stream.from_state(s) for d, s in state["streams"].items()}
            lr.lp = {str(d): float(v) for d, v in state["lp"].items()}
            lr.counts.update({str(k): int(v) for k, v in state["counts"].items()})
            g = state["gaps"]
            lr.gaps = {"seen": int(g["seen"]), "bridged": int(g["bridged"]), "unbridged": int(g["unbridged"]),
                       "still": int(g.get("still", 0)),
                       "by": {str(k): int(v) for k, v in g["by"].items()}}
        except (KeyError, TypeError, IndexError) as e:
            raise ValueError(f"malformed learner state: {e!r}") from None
        if set(lr._models) != set(lr._streams) or set(lr._models) != set(lr.lp):
            raise ValueError("malformed learner state: models, streams and LPs name different demonstrators")
        for m in (lr._main, *lr._models.values()):
            for b in m.behaviours.values():
                lr._defs[b.name] = (b.sequence, b.repeat, b.head)
        return lr

    # ================================================================ stream handling

    def _ensure(self, d: str) -> _Stream:
        st = self._streams.get(d)
        if st is not None:
            return st
        if not isinstance(d, str) or not d or d == MAIN:
            raise ValueError(f"bad demonstrator id {d!r} (non-empty, not {MAIN!r})")
        if len(self._models) >= self.params.max_demonstrators:
            raise ValueError(f"more than max_demonstrators={self.params.max_demonstrators} demonstrators")
        self._models[d] = ForwardModel(d, self._prims)
        self.lp[d] = self.params.lp_fixed if self.params.lp_fixed >= 0 else self.params.lp_default
        st = self._streams[d] = _Stream()
        return st

    def _break(self, st: _Stream) -> None:
        st.ctx = None
        st.preds = {}
        st.last = None

    def _parse(self, d: str, st: _Stream, final: bool) -> list[ItemSeen]:
        p = self.params
        model = self._models[d]
        out: list[ItemSeen] = []
        while st.pending:
            key = (model.version, self._main.version)
            if st.matcher.key != key:
                st.matcher.rebuild(list(model.behaviours.values()) + list(self._main.behaviours.values()), key)
            r = st.matcher.match(st.labels, final or len(st.pending) >= p.lookahead, p.max_k)
            if r is None:
                break
            name, k, n = r
            pieces = st.pending[:n]
            del st.pending[:n]
            del st.labels[:n]
            item = _Item(name, k, self._expand(name, k), compose_all(pc.change for pc in pieces),
                         pieces[0].start_t, pieces[-1].end_t, pieces[0].before, pieces[-1].after)
            out.append(self._step(d, st, item))
        return out

    def _bridge(self, d: str, st: _Stream, piece: Piece) -> _Item | str | None:
        """The repertoire item whose predicted change is closest to the gap's (ties: the shortest); IDLE when
        standing still (no change, no time) is closer, None when nothing comes within gap_max_distance."""
        p = self.params
        self.gaps["seen"] += 1
        key = (self._models[d].version, self._main.version)
        if st.bridge_key != key or st.bridge_table is None:
            st.bridge_table = self._bridge_candidates(d)
            st.bridge_key = key
        names, ks, ch, dur = st.bridge_table
        g = piece.change
        dth = (ch[:, 2] - g[2] + math.pi) % (2 * math.pi) - math.pi
        dist = np.sqrt((ch[:, 0] - g[0]) ** 2 + (ch[:, 1] - g[1]) ** 2 + (p.angle_length * dth) ** 2)
        best = float(dist.min())
        still = math.sqrt(g[0] ** 2 + g[1] ** 2 + (p.angle_length * wrap_angle(g[2])) ** 2)
        if min(best, still) > p.gap_max_distance:
            self.gaps["unbridged"] += 1
            return None
        if still <= best + p.gap_tie_tol:  # standing still ties every item (it takes no time)
            self.gaps["still"] += 1
            return IDLE
        tied = np.flatnonzero(dist <= best + p.gap_tie_tol)
        j = min((int(t) for t in tied), key=lambda t: (round(float(dur[t]), 9), dist[t], names[t], ks[t]))
        name, k = names[j], ks[j]
        self.gaps["bridged"] += 1
        by = self.gaps["by"]
        by[name] = by.get(name, 0) + 1
        if len(by) > 4 * p.max_behaviours:  # bounded: forget the rarest bridge
            del by[min((n for n in by if n != name), key=lambda n: (by[n], n))]
        return _Item(name, k, self._expand(name, k), piece.change, piece.start_t, piece.end_t, piece.before,
                     piece.after, bridged=True)

    def _bridge_candidates(self, d: str) -> tuple[list[str], list[int], np.ndarray, np.ndarray]:
        names: list[str] = []
        ks: list[int] = []
        changes: list[Change] = []
        durs: list[float] = []
        seen: set[str] = set()
        for m in (self._models[d], self._main):
            for name in m.items:
                if name in seen:
                    continue
                seen.add(name)
                b = m.behaviours.get(name)
                if b is not None and b.repeat:
                    kc, kd, k0 = self._kchanges(name)
                    for i in range(len(kd)):
                        names.append(name)
                        ks.append(i + k0)
                        changes.append(tuple(kc[i]))  # type: ignore[arg-type]
                        durs.append(float(kd[i]))
                else:
                    c, t = self._geom(name, 1)
                    names.append(name)
                    ks.append(1)
                    changes.append(c)
                    durs.append(t)
        return names, ks, np.array(changes, dtype=float).reshape(-1, 3), np.array(durs, dtype=float)

    # ================================================================ one item

    def _step(self, d: str, st: _Stream, it: _Item) -> ItemSeen:
        p = self.params
        model, main = self._models[d], self._main
        st.step += 1
        if it.name not in model and not model.is_primitive(it.name):
            src = main.behaviours.get(it.name)
            if src is not None:  # a main-model behaviour recognised in this stream joins the demonstrator's model
                b = src.copy()
                b.permanency, b.permanent, b.candidate, b.absorbed, b.ks = p.perm_mid, False, False, False, {}
                if self._add(model, b, st.step):
                    self.counts["adopted"] += 1
        predicted: str | None = None
        right: bool | None = None
        for key, m in ((d, model), (MAIN, main)):
            pr = st.preds.get(key)
            if pr is None:
                continue
            ok = self._evaluate(d, st, m, pr, it)
            if ok is None:
                continue
            if m is model:
                predicted, right = pr[1], ok
                st.total += 1
                st.right += int(ok)
                self._lp_move(d, p.lp_accuracy_rate, 1.0 if ok else -1.0)
            else:
                st.main_total += 1
                st.main_right += int(ok)
        out = outcome(it.before, it.after, field=self.field)
        u = usefulness(out, p)
        for m in (model, main):
            s = m.stats.get(it.name)
            if s is None:
                continue
            s.uses += 1
            s.last_used = st.step
            # the main model weighs what it sees by whom it saw do it: a saboteur's use of a behaviour says
            # little about what the behaviour does for the imitator
            s.add(u, p.usefulness_memory, self._lp(d) if m.is_main else 1.0)
            b = m.behaviours.get(it.name)
            if b is not None and b.repeat:
                b.ks[it.k] = b.ks.get(it.k, 0) + 1
        self._lp_move(d, p.lp_outcome_rate, u)
        self._decay(d, st)
        st.ctx = (it.name, it.k, it.primitives)
        self._predict_all(d, st)
        seen = ItemSeen(d, it.name, it.primitives, it.k, it.start_t, it.end_t, it.before, it.after, out,
                        it.bridged, it.change, predicted, right)
        st.last = seen
        return seen

    def _evaluate(self, d: str, st: _Stream, m: ForwardModel, pr: tuple[str, str], it: _Item) -> bool | None:
        """Check the prediction `m` made for this step; move its confidence and the item's permanency."""
        p = self.params
        ctx, pred = pr
        if ctx not in m or pred not in m:
            return None  # the item was removed since
        b = m.behaviours.get(pred)
        kp = it.k if pred == it.name else (b.mode_k() if b is not None else 1)
        ok = pred == it.name or self._same_motion(pred, b, it) or within(self._geom(pred, kp)[0], it.change,
                                                                         p.right_tol_xy, p.right_tol_theta)
        rate = p.confidence_step * (p.main_rate if m.is_main else self._lp(d))
        if not ok:
            # the predicted link falls, and the model learns what did follow (an item it does not know: as the
            # first of its primitives, the part of it the model can name)
            seen = it.name if it.name in m else it.primitives[0]
            m.learn(ctx, seen, rate)
            return False
        c = m.learn(ctx, pred, rate)
        if b is not None and not b.permanent:
            if not (m.is_main and p.main_useful_only and not self._useful(m, pred)):
                self._raise(m, b, p.perm_step)
        if not m.is_main and c > p.creation_threshold:
            kc = st.ctx[1] if st.ctx is not None and st.ctx[0] == ctx else 1
            if pred != it.name and it.name in self._defs and self._same_motion(pred, b, it):
                made = self._create(m, st, ctx, kc, it.name, it.k)  # the general form of the predicted item
            else:
                made = self._create(m, st, ctx, kc, pred, kp)
            if made and ctx in m and pred in m:
                m.reset(ctx, pred)  # only a confidence that created something starts over
        return True

    def _same_motion(self, pred: str, b: Behaviour | None, it: _Item) -> bool:
        """The same item up to its repeat count: a parameterized item and a fixed one (or a primitive) whose
        primitives are its head and unit repeated some k >= 1 times (`forward` and `forward x k`)."""
        if b is not None and b.repeat:
            return repeat_count(it.primitives, b.sequence[:b.head], b.unit) > 0
        obs = self._defs.get(it.name)
        if obs is not None and obs[1]:
            return repeat_count(self._expand(pred, 1), obs[0][:obs[2]], obs[0][obs[2]:]) > 0
        return False

    def _predict_all(self, d: str, st: _Stream) -> None:
        """Every model predicts the next item of this stream; same-outcome predictions are compared."""
        assert st.ctx is not None
        name, _, prims = st.ctx
        st.preds = {}
        preds: list[tuple[ForwardModel, str]] = []
        for key, m in list(self._models.items()) + [(MAIN, self._main)]:
            cname = name if name in m else prims[-1]
            r = m.predict(cname, lambda n, m=m: self._model_duration(m, n))
            if r is None:
                continue
            if key == d or key == MAIN:
                st.preds[key] = (cname, r[0])
            preds.append((m, r[0]))
        if self.params.compare:
            self._compare(preds)

    def _compare(self, preds: list[tuple[ForwardModel, str]]) -> None:
        """Predicted at the same time, same outcome (changes within tolerance, both useful): the faster
        behaviour gains permanency, the slower loses it (a primitive counts as the faster one, gaining nothing)."""
        p = self.params
        entries = [(m, n, m.behaviours.get(n)) for m, n in preds if self._useful(m, n)]
        if len(entries) < 2:
            return
        gain: dict[tuple[str, str], tuple[ForwardModel, Behaviour]] = {}
        lose: dict[tuple[str, str], tuple[ForwardModel, Behaviour]] = {}
        for i in range(len(entries)):
            for j in range(i + 1, len(entries)):
                (mi, ni, bi), (mj, nj, bj) = entries[i], entries[j]
                if ni == nj:
                    continue
                (ci, ti), (cj, tj) = self._compare_geometry(ni, bi, nj, bj)
                if change_distance(ci, cj, p.angle_length) > p.same_outcome_tol or abs(ti - tj) <= 1e-9:
                    continue
                self.counts["comparisons"] += 1
                fast, slow = ((mi, bi), (mj, bj)) if ti < tj else ((mj, bj), (mi, bi))
                if fast[1] is not None:
                    gain[(fast[0].name, fast[1].name)] = fast  # type: ignore[assignment]
                if slow[1] is not None:
                    lose[(slow[0].name, slow[1].name)] = slow  # type: ignore[assignment]
        for key, (m, b) in lose.items():
            if not b.permanent and b.name in m.behaviours:
                self._lower(m, b, p.compare_step)
        for key, (m, b) in gain.items():
            if key not in lose and not b.permanent and b.name in m.behaviours:
                self._raise(m, b, p.compare_step)

    def _compare_geometry(self, ni: str, bi: Behaviour | None, nj: str, bj: Behaviour | None
                          ) -> tuple[tuple[Change, float], tuple[Change, float]]:
        """Changes and durations to compare; a parameterized item against a fixed one takes its best k."""
        ri, rj = bi is not None and bi.repeat, bj is not None and bj.repeat
        ki = bi.mode_k() if ri else 1  # type: ignore[union-attr]
        kj = bj.mode_k() if rj else 1  # type: ignore[union-attr]
        if ri and not rj:
            ki = self._best_k(ni, self._geom(nj, kj)[0])
        elif rj and not ri:
            kj = self._best_k(nj, self._geom(ni, ki)[0])
        return self._geom(ni, ki), self._geom(nj, kj)

    def _best_k(self, name: str, target: Change) -> int:
        kc, _, k0 = self._kchanges(name)
        dth = (kc[:, 2] - target[2] + math.pi) % (2 * math.pi) - math.pi
        dist = (kc[:, 0] - target[0]) ** 2 + (kc[:, 1] - target[1]) ** 2 + (self.params.angle_length * dth) ** 2
        return int(dist.argmin()) + k0

    # ================================================================ repertoire changes

    def _create(self, m: ForwardModel, st: _Stream, a: str, ka: int, b: str, kb: int) -> bool:
        """The pair (a, b) was predicted often enough: a new behaviour of their flattened primitives.

        A repetition of one unit becomes the parameterized `unit x k`; an item followed by a parameterized
        one keeps the parameter (`turn_left` then `forward x k` makes `turn_left+(forward x k)`, one behaviour
        for every length of the drive); anything else is fixed (a parameterized first part at the k it had,
        with freeze_k; without, that pair is not made). True if a behaviour was created.
        """
        p = self.params
        seq = self._expand(a, ka) + self._expand(b, kb)
        da, db = self._defs.get(a), self._defs.get(b)
        if da is not None and da[1] and repeat_count(seq, da[0][:da[2]], da[0][da[2]:]):
            return False  # more of `a` itself (a run split at max_k)
        unit = repeated_unit(seq)
        if unit is not None:
            if len(unit) > p.max_sequence:
                return False
            nb = Behaviour.of(unit, True)
        elif da is not None and da[1] and not p.freeze_k:
            return False  # it would stand for one k of `a` only: parameterized behaviours exist to avoid that
        elif db is not None and db[1]:
            unit = db[0][db[2]:]
            head = self._expand(a, ka) + db[0][:db[2]]
            while len(head) >= len(unit) and head[len(head) - len(unit):] == unit:
                head = head[: len(head) - len(unit)]  # the run starts earlier: canonical heads do not end in it
            if len(head) + len(unit) > p.max_sequence:
                return False
            nb = Behaviour.of(head + unit, True, head=len(head)) if head else Behaviour.of(unit, True)
        else:
            if len(seq) > p.max_sequence:
                return False
            nb = Behaviour.of(seq, False)
        if nb.name in m:
            return False
        nb.permanency, nb.source = p.perm_mid, m.name
        if not self._add(m, nb, st.step):
            return False
        self.counts["created"] += 1
        for part in (a, b):
            pb = m.behaviours.get(part)
            if pb is not None and pb is not nb:
                pb.absorbed = True
        return True

    def _add(self, m: ForwardModel, b: Behaviour, step: int) -> bool:
        """Add to a model, making room by dropping its least permanent non-permanent behaviour if full."""
        if len(m.behaviours) >= self.params.max_behaviours:
            loose = [x for x in m.behaviours.values() if not x.permanent]
            if not loose:
                return False
            victim = min(loose, key=lambda x: (x.permanency, x.name))
            self._drop(m, victim, "removed_evicted")
        m.add(b)
        m.stats[b.name].last_used = step
        self._define(b)
        return True

    def _drop(self, m: ForwardModel, b: Behaviour, why: str) -> None:
        m.remove(b.name)
        if m.is_main and b.candidate and why != "removed_evicted":
            self.counts["killed"] += 1
            if b.source in self.lp:
                self._lp_move(b.source, self.params.lp_buffer_rate, -1.0)
        else:
            self.counts[why] += 1

    def _raise(self, m: ForwardModel, b: Behaviour, amount: float) -> None:
        p = self.params
        b.permanency = min(p.perm_max, b.permanency + amount)
        if b.permanency > p.perm_upper and not b.permanent:
            b.permanent = True
            if m.is_main:
                b.candidate = False
                self.counts["promoted"] += 1
                if b.source in self.lp:
                    self._lp_move(b.source, p.lp_buffer_rate, 1.0)
            else:
                self.counts["permanent"] += 1
                self._to_buffer(b)

    def _lower(self, m: ForwardModel, b: Behaviour, amount: float) -> None:
        b.permanency -= amount
        if b.permanency <= 0:
            self._drop(m, b, "removed_decay")

    def _to_buffer(self, b: Behaviour) -> None:
        """Permanent in its demonstrator's model: a copy joins the main model as a candidate at the midpoint."""
        if b.name in self._main:
            return
        c = b.copy()
        c.permanency, c.permanent, c.candidate, c.absorbed = self.params.perm_mid, False, True, False
        if self._add(self._main, c, 0):
            self.counts["buffered"] += 1

    def _decay(self, d: str, st: _Stream) -> None:
        """One prediction step: the demonstrator's model decays at 1 - LP, the buffer at the imitator's rate."""
        p = self.params
        model = self._models[d]
        dec = p.decay_scale * (1.0 - self._lp(d))
        doomed: list[tuple[Behaviour, str]] = []
        for b in model.behaviours.values():
            if b.permanent:
                continue
            b.permanency -= dec
            if b.permanency <= 0:
                doomed.append((b, "removed_decay"))
            elif b.absorbed and st.step - model.stats[b.name].last_used > p.unused_steps:
                doomed.append((b, "removed_unused"))
        for b, why in doomed:
            self._drop(model, b, why)
        dead = []
        for b in self._main.behaviours.values():
            if b.candidate:
                b.permanency -= p.main_decay
                if b.permanency <= 0:
                    dead.append(b)
        for b in dead:
            self._drop(self._main, b, "killed")

    def _credit(self, d: str, st: _Stream, goal: bool) -> ItemSeen:
        prev = st.last
        assert prev is not None
        o = replace(prev.outcome, goal=prev.outcome.goal or goal, own_goal=prev.outcome.own_goal or not goal)
        du = usefulness(o, self.params) - usefulness(prev.outcome, self.params)
        for m in (self._models[d], self._main):
            s = m.stats.get(prev.item)
            if s is not None:
                s.amend(du)
        self._lp_move(d, self.params.lp_outcome_rate, du)
        credited = replace(prev, outcome=o, amends=True)
        st.last = credited
        return credited

    # ================================================================ helpers

    def _lp(self, d: str) -> float:
        return min(1.0, max(0.0, self.lp[d]))

    def _lp_move(self, d: str, rate: float, g: float) -> None:
        """Move LP toward 1 (g > 0) or 0 (g < 0) by rate * |g| of the remaining way (|g| clipped to 1)."""
        if self.params.lp_fixed >= 0:
            return  # combining without comparing: every demonstrator trusted alike, always
        g = max(-1.0, min(1.0, g))
        lp = self._lp(d)
        lp += rate * g * ((1.0 - lp) if g > 0 else lp)
        self.lp[d] = min(1.0, max(0.0, lp))

    def _useful(self, m: ForwardModel, name: str) -> bool:
        s = m.stats.get(name)
        return s is not None and s.n > 0 and s.usefulness > self.params.useful_min

    def _define(self, b: Behaviour) -> None:
        if b.name in self._defs:
            return
        if len(self._defs) > 8 * self.params.max_behaviours * (len(self._models) + 1):
            live = {x.name: (x.sequence, x.repeat, x.head) for m in (self._main, *self._models.values())
                    for x in m.behaviours.values()}
            self._defs = live
            self._geom_cache = {k: v for k, v in self._geom_cache.items() if k[0] in live or k[0] in self.effects}
            self._kcache = {k: v for k, v in self._kcache.items() if k in live}
        self._defs[b.name] = (b.sequence, b.repeat, b.head)

    def _expand(self, name: str, k: int = 1) -> tuple[str, ...]:
        if name in self.effects:
            return (name,)
        got = self._defs.get(name)
        if got is None:  # added to a model from outside (seeding): learn its definition on first use
            for m in (self._main, *self._models.values()):
                if name in m.behaviours:
                    self._define(m.behaviours[name])
                    break
            got = self._defs[name]
        seq, rep, head = got
        return expand(seq, rep, head, k) if rep else seq

    def _geom(self, name: str, k: int = 1) -> tuple[Change, float]:
        key = (name, k)
        g = self._geom_cache.get(key)
        if g is None:
            prims = self._expand(name, k)
            g = (compose_all(self.effects[q].change for q in prims), sum(self.effects[q].duration for q in prims))
            self._geom_cache[key] = g
        return g

    def _kchanges(self, name: str) -> tuple[np.ndarray, np.ndarray, int]:
        """A parameterized behaviour's changes and durations for k = min_k .. max_k, and its min_k."""
        got = self._kcache.get(name)
        if got is None:
            self._expand(name, 1)  # learns the definition of a behaviour seeded from outside
            seq, _, head = self._defs[name]
            hc = compose_all(self.effects[q].change for q in seq[:head])
            hd = sum(self.effects[q].duration for q in seq[:head])
            uc = compose_all(self.effects[q].change for q in seq[head:])
            ud = sum(self.effects[q].duration for q in seq[head:])
            k0 = 1 if head else 2
            cur = compose(hc, uc)
            for _ in range(k0 - 1):
                cur = compose(cur, uc)
            rows, durs = [], []
            for k in range(k0, self.params.max_k + 1):
                rows.append(cur)
                durs.append(hd + ud * k)
                cur = compose(cur, uc)
            got = (np.array(rows, dtype=float).reshape(-1, 3), np.array(durs, dtype=float), k0)
            self._kcache[name] = got
        return got

    def _model_duration(self, m: ForwardModel, name: str) -> float:
        b = m.behaviours.get(name)
        return self._geom(name, b.mode_k() if b is not None else 1)[1]


def _seen_to_dict(s: ItemSeen) -> dict:
    sit = lambda v: None if v is None else v.to_list()  # noqa: E731
    o = s.outcome
    return {"demonstrator": s.demonstrator, "item": s.item, "primitives": list(s.primitives), "k": s.k,
            "t": [s.start_t, s.end_t], "before": sit(s.before), "after": sit(s.after),
            "outcome": [o.d_ball_goal, o.d_robot_ball, o.goal, o.own_goal], "bridged_gap": s.bridged_gap,
            "change": list(s.change), "predicted": s.predicted, "right": s.right, "amends": s.amends}


def _seen_from_dict(d: Mapping) -> ItemSeen:
    sit = lambda v: None if v is None else Situation.from_list(v)  # noqa: E731
    o = d["outcome"]
    return ItemSeen(str(d["demonstrator"]), str(d["item"]), tuple(d["primitives"]), int(d["k"]), float(d["t"][0]),
                    float(d["t"][1]), sit(d["before"]), sit(d["after"]),
                    Outcome(float(o[0]), float(o[1]), bool(o[2]), bool(o[3])), bool(d["bridged_gap"]),
                    tuple(d["change"]), d["predicted"], d["right"], bool(d["amends"]))  # type: ignore[arg-type]

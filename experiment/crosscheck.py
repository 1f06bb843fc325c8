"""Two runs' results side by side, start by start: does a figure carry over from one mode to another?

The headline table is played in one mode; the launched cross-check (docs/experiment.md) plays the imitator and
the demonstrators of two of its seeds again over the launched team. Both runs play the same starts (an
episode's placement seed names its start; launched, each body's start is a few cm off: results.json
extra.starts), so each agent's episodes pair up: per agent, each run's success with
its 95 % Wilson interval and its time over all starts, the starts one run scored and the other missed, and the
exact McNemar test on them. Only agents and starts both runs played are compared. Pure: reads two results.json
payloads (experiment/report.py's schema).

    protege experiment-compare runs/headline runs/cross-launched
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from .stats import Paired, all_starts_times, mcnemar, wilson


@dataclass(frozen=True)
class Side:
    """One agent's episodes of one run on the shared starts."""

    goals: int
    starts: int
    interval: tuple[float, float]
    median_all: float | None  # s, a miss counted as never (None unless more than half scored)
    mode: str


@dataclass(frozen=True)
class Row:
    agent: str
    a: Side
    b: Side
    paired: Paired  # A = the first run

    @property
    def overlap(self) -> bool:
        """Whether the two success intervals overlap."""
        return self.a.interval[0] <= self.b.interval[1] and self.b.interval[0] <= self.a.interval[1]


def _episodes(results: Mapping[str, Any]) -> dict[str, dict[int, Mapping[str, Any]]]:
    out: dict[str, dict[int, Mapping[str, Any]]] = {}
    for e in results.get("episodes", []):
        out.setdefault(str(e["agent"]), {})[int(e["seed"])] = e
    return out


def _side(episodes: Sequence[Mapping[str, Any]]) -> Side:
    scored = [e["outcome"] == "goal" for e in episodes]
    limit = max((float(e.get("limit") or e["time"]) for e in episodes), default=0.0)
    times = all_starts_times([float(e["time"]) for e in episodes], scored, limit)
    modes = sorted({str(e.get("mode", "")) for e in episodes})
    return Side(sum(scored), len(scored), wilson(sum(scored), len(scored)), times.median_all, ", ".join(modes))


def compare(a: Mapping[str, Any], b: Mapping[str, Any], agents: Sequence[str] | None = None) -> list[Row]:
    """One row per agent both runs played (or each of `agents`), on the starts both played, in `a`'s order."""
    ea, eb = _episodes(a), _episodes(b)
    names = list(agents) if agents else [n for n in ea if n in eb]
    rows = []
    for name in names:
        if name not in ea or name not in eb:
            raise ValueError(f"{name!r} was not played by both runs")
        shared = sorted(set(ea[name]) & set(eb[name]))
        if not shared:
            continue
        left, right = [ea[name][s] for s in shared], [eb[name][s] for s in shared]
        rows.append(Row(name, _side(left), _side(right), mcnemar([e["outcome"] == "goal" for e in left],
                                                                  [e["outcome"] == "goal" for e in right])))
    return rows


def _rate(s: Side) -> str:
    lo, hi = s.interval
    return f"{s.goals}/{s.starts} = {s.goals / max(s.starts, 1):.0%} ({lo:.0%}–{hi:.0%})"


def _time(v: float | None) -> str:
    return "–" if v is None else f"{v:.1f}"


def markdown(rows: Sequence[Row], a_name: str, b_name: str) -> str:
    """The comparison as a markdown table (A = `a_name`, B = `b_name`)."""
    lines = [f"A: {a_name}", f"B: {b_name}", "",
             "| agent | starts | success A (95 % interval) | success B (95 % interval) | intervals overlap "
             "| median time, all starts A / B (s) | scored only in A / only in B | McNemar |",
             "|---|---:|---:|---:|---|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r.agent} | {r.paired.pairs} | {_rate(r.a)} | {_rate(r.b)} | {'yes' if r.overlap else 'no'} "
                     f"| {_time(r.a.median_all)} / {_time(r.b.median_all)} | {r.paired.a_better} / "
                     f"{r.paired.b_better} | {r.paired.verdict('A', 'B')} |")
    modes = sorted({f"A {r.a.mode}" for r in rows} | {f"B {r.b.mode}" for r in rows})
    return "\n".join(lines + ["", "Modes: " + "; ".join(modes)])


def _load(path: str) -> dict[str, Any]:
    p = Path(path)
    p = p / "results.json" if p.is_dir() else p
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise SystemExit(f"protege experiment-compare: cannot read {p}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise SystemExit(f"protege experiment-compare: {p} is not JSON: {exc}") from None
    if not isinstance(data, dict) or "episodes" not in data:
        raise SystemExit(f"protege experiment-compare: {p} is not an experiment's results.json")
    return data


def main(argv: Sequence[str] | None = None) -> int:
    """Two experiment runs side by side on the starts both played (a cross-check between modes)."""
    ap = argparse.ArgumentParser(prog="protege experiment-compare", description=main.__doc__)
    ap.add_argument("a", help="a run folder (or its results.json)")
    ap.add_argument("b", help="another run folder (or its results.json)")
    ap.add_argument("--agents", help="comma-separated agents (default: every agent both runs played)")
    ap.add_argument("--json", action="store_true", help="one JSON line instead of the table")
    args = ap.parse_args(argv)
    a, b = _load(args.a), _load(args.b)
    try:
        rows = compare(a, b, [s for s in args.agents.split(",") if s] if args.agents else None)
    except ValueError as exc:
        print(f"protege experiment-compare: {exc}", file=sys.stderr)
        return 2
    if not rows:
        print("protege experiment-compare: the two runs share no agent and start", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps([{"agent": r.agent, "a": vars(r.a), "b": vars(r.b), "paired": r.paired.to_dict(),
                           "overlap": r.overlap} for r in rows]))
    else:
        print(markdown(rows, f"{args.a} ({a.get('mode', '?')})", f"{args.b} ({b.get('mode', '?')})"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

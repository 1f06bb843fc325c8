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
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

from .metrics import AgentStats, EpisodeRecord, agent_stats, paired
from .report import _cell, success_cell
from .stats import Paired


@dataclass(frozen=True)
class Side:
    """One agent's episodes of one run on the shared starts."""

    stats: AgentStats
    mode: str

    @property
    def goals(self) -> int:
        return self.stats.goals

    @property
    def starts(self) -> int:
        return self.stats.episodes

    @property
    def interval(self) -> tuple[float, float]:
        return self.stats.success_low, self.stats.success_high

    @property
    def median_all(self) -> float | None:
        """s, a miss counted as never (None unless more than half scored)."""
        return self.stats.median_time_all


@dataclass(frozen=True)
class Row:
    agent: str
    a: Side
    b: Side
    paired: Paired  # success, McNemar; A = the first run

    @property
    def overlap(self) -> bool:
        """Whether the two success intervals overlap."""
        return self.a.interval[0] <= self.b.interval[1] and self.b.interval[0] <= self.a.interval[1]


def _episodes(results: Mapping[str, Any]) -> dict[str, dict[int, EpisodeRecord]]:
    out: dict[str, dict[int, EpisodeRecord]] = {}
    for e in results.get("episodes", []):
        r = EpisodeRecord.from_dict(e)
        out.setdefault(r.agent, {})[r.seed] = r
    return out


def _side(records: Sequence[EpisodeRecord]) -> Side:
    return Side(agent_stats(records), ", ".join(sorted({r.mode for r in records})))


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
        both = [replace(r, agent="A") for r in left] + [replace(r, agent="B") for r in right]
        comparison = paired(both, "A", "B")
        assert comparison is not None  # the starts are shared
        rows.append(Row(name, _side(left), _side(right), comparison.success))
    return rows


def markdown(rows: Sequence[Row], a_name: str, b_name: str) -> str:
    """The comparison as a markdown table (A = `a_name`, B = `b_name`)."""
    lines = [f"A: {a_name}", f"B: {b_name}", "",
             "| agent | starts | success A (95 % interval) | success B (95 % interval) | intervals overlap "
             "| median time, all starts A / B (s) | scored only in A / only in B | McNemar |",
             "|---|---:|---:|---:|---|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r.agent} | {r.paired.pairs} | {success_cell(r.a.stats)} | {success_cell(r.b.stats)} "
                     f"| {'yes' if r.overlap else 'no'} | {_cell(r.a.median_all, '.1f')} / "
                     f"{_cell(r.b.median_all, '.1f')} | {r.paired.a_better} / {r.paired.b_better} "
                     f"| {r.paired.verdict('A', 'B')} |")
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
        print(json.dumps([{"agent": r.agent, "a": {**r.a.stats.to_dict(), "mode": r.a.mode},
                           "b": {**r.b.stats.to_dict(), "mode": r.b.mode}, "paired": r.paired.to_dict(),
                           "overlap": r.overlap} for r in rows]))
    else:
        print(markdown(rows, f"{args.a} ({a.get('mode', '?')})", f"{args.b} ({b.get('mode', '?')})"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

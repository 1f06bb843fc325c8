"""The experiment's report: results.json, results.md and PNG pictures under one run folder.

:class:`ExperimentResults` gathers everything a run measured (per-agent stats
from :mod:`.metrics`, final LP, the repertoire, optionally LP over time,
prediction accuracy, recognition confusion per body, the goals of issue #10 and
the episode records with trajectories). :func:`write_report` turns it into

``results.json``   the schema of docs/experiment.md (checked by :func:`validate_results`);
``results.md``     one table in one mode (success with its 95 % interval, time over every start beside the
                   successful-only median), the imitator against each agent on their shared starts, why the
                   misses missed, what decided, the LPs, recognition, the repertoire, the goals met or missed;
``*.png``          trajectories on the field, LP over time, confusion per body, the repertoire, and the
                   imitator's decisions along a failed episode.

Pictures use matplotlib's Agg backend (no display needed); matplotlib is the
``report`` extra, imported only when pictures are drawn.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from ..runtime.geometry import DEFAULT_FIELD, FieldSpec
from .metrics import (
    AgentStats,
    Confusion,
    EpisodeRecord,
    GoalCheck,
    OUTCOMES,
    best_agent,
    stats_by_agent,
)

SCHEMA_VERSION = 2
MODES: tuple[str, ...] = ("launched, vision", "in-process, vision", "in-process, truth")
ROLES: tuple[str, ...] = ("imitator", "demonstrator", "baseline")
AGENT_FIELDS: tuple[str, ...] = ("episodes", "goals", "success_rate", "success_interval", "median_time_all_starts",
                                 "mean_time_capped", "median_time_to_goal", "mean_time_to_goal", "own_goals",
                                 "path_length", "causes")
REPERTOIRE_FIELDS: tuple[str, ...] = ("name", "primitives", "permanency", "model", "source")


@dataclass(frozen=True)
class ReportParams:
    """How the report is drawn and named."""

    json_name: str = "results.json"
    markdown_name: str = "results.md"
    trajectories_name: str = "trajectories.png"
    lp_name: str = "lp.png"
    confusion_name: str = "confusion.png"
    repertoire_name: str = "repertoire.png"
    dpi: int = 110
    decisions_name: str = "decisions.png"
    trajectory_agents: int = 4  # at most this many agents drawn from the same start
    keep_trajectories: bool = False  # write every trajectory into results.json too (large)


@dataclass(frozen=True)
class RepertoireEntry:
    """One behaviour the imitator keeps: its primitives, how permanent it is, its model and where it came from."""

    name: str
    primitives: tuple[str, ...]
    permanency: float
    model: str = ""  # which forward model predicts its effect
    source: str = ""  # the demonstrator it was learned from ("self" for its own)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "primitives": list(self.primitives), "permanency": float(self.permanency),
                "model": self.model, "source": self.source}


@dataclass
class ExperimentResults:
    """Everything a run measured, ready to be written."""

    mode: str
    seeds: list[int]
    agents: dict[str, AgentStats]
    lp: dict[str, float] = field(default_factory=dict)
    repertoire: list[RepertoireEntry] = field(default_factory=list)
    roles: dict[str, str] = field(default_factory=dict)  # agent -> imitator | demonstrator | baseline
    lp_history: dict[str, list[tuple[float, float]]] | None = None  # demonstrator -> [(t s, lp)]
    prediction_accuracy: dict[str, float] | None = None
    recognition: dict[str, Confusion] | None = None  # body -> confusion
    goals: list[GoalCheck] | None = None
    episodes: list[EpisodeRecord] = field(default_factory=list)
    team: str = ""
    extra: dict[str, Any] = field(default_factory=dict)  # anything else a run wants kept (JSON-able)

    @classmethod
    def from_records(cls, mode: str, records: Sequence[EpisodeRecord], **kwargs: Any) -> "ExperimentResults":
        """Stats per agent and the seeds, from the evaluation's episode records."""
        seeds = sorted({r.seed for r in records})
        return cls(mode=mode, seeds=seeds, agents=stats_by_agent(records), episodes=list(records), **kwargs)

    def role(self, agent: str) -> str:
        if agent in self.roles:
            return self.roles[agent]
        if agent == "imitator":
            return "imitator"
        return "demonstrator" if agent in self.lp else "baseline"

    def to_dict(self, params: "ReportParams" = ReportParams()) -> dict[str, Any]:
        out: dict[str, Any] = {
            "schema": SCHEMA_VERSION,
            "mode": self.mode,
            "team": self.team,
            "seeds": [int(s) for s in self.seeds],
            "agents": {a: {**s.to_dict(), "role": self.role(a)} for a, s in self.agents.items()},
            "lp": {k: float(v) for k, v in self.lp.items()},
            "ranking": sorted(self.lp, key=lambda k: (-self.lp[k], k)),
            "repertoire": [r.to_dict() for r in self.repertoire],
        }
        if self.lp_history is not None:
            out["lp_history"] = {k: [[float(t), float(v)] for t, v in h] for k, h in self.lp_history.items()}
        if self.prediction_accuracy is not None:
            out["prediction_accuracy"] = {k: float(v) for k, v in self.prediction_accuracy.items()}
        if self.recognition is not None:
            out["recognition"] = {b: c.to_dict() for b, c in self.recognition.items()}
        if self.goals is not None:
            out["goals"] = [g.to_dict() for g in self.goals]
        if self.episodes:
            out["episodes"] = [r.to_dict(with_trajectory=params.keep_trajectories) for r in self.episodes]
        if self.extra:
            out["extra"] = self.extra
        return out


@dataclass(frozen=True)
class ReportFiles:
    """Where the report went."""

    folder: Path
    json: Path
    markdown: Path
    pictures: tuple[Path, ...]


# ---------------------------------------------------------------- validation


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def validate_results(data: Any) -> list[str]:
    """Every way `data` (a parsed results.json) departs from the documented schema; [] when it conforms."""
    errs: list[str] = []
    if not isinstance(data, dict):
        return [f"results must be an object, not {type(data).__name__}"]
    for key in ("mode", "seeds", "agents", "lp", "repertoire"):
        if key not in data:
            errs.append(f"missing required key {key!r}")
    if "mode" in data and data["mode"] not in MODES:
        errs.append(f"mode: {data['mode']!r} is not one of {', '.join(MODES)}")
    if "schema" in data and data["schema"] != SCHEMA_VERSION:
        errs.append(f"schema: {data['schema']!r}, this reader knows version {SCHEMA_VERSION}")
    seeds = data.get("seeds", [])
    if not isinstance(seeds, list) or not all(_is_int(s) for s in seeds):
        errs.append("seeds: must be a list of integers")
    elif "seeds" in data and not seeds:
        errs.append("seeds: empty")
    agents = data.get("agents", {})
    if not isinstance(agents, dict):
        errs.append("agents: must be an object mapping agent name to its stats")
        agents = {}
    for name, s in agents.items():
        at = f"agents.{name}"
        if not isinstance(s, dict):
            errs.append(f"{at}: must be an object")
            continue
        for k in AGENT_FIELDS:
            if k not in s:
                errs.append(f"{at}: missing {k!r}")
        for k in ("episodes", "goals", "own_goals"):
            if k in s and not (_is_int(s[k]) and s[k] >= 0):
                errs.append(f"{at}.{k}: must be an integer >= 0, not {s[k]!r}")
        if "success_rate" in s and not (_is_num(s["success_rate"]) and 0.0 <= s["success_rate"] <= 1.0):
            errs.append(f"{at}.success_rate: must be a number in [0, 1], not {s['success_rate']!r}")
        ci = s.get("success_interval")
        if ci is not None and not (isinstance(ci, list) and len(ci) == 2 and all(_is_num(v) for v in ci)
                                   and 0.0 <= ci[0] <= s.get("success_rate", ci[0]) <= ci[1] <= 1.0):
            errs.append(f"{at}.success_interval: must be [low, high] around the success rate, within [0, 1]")
        for k in ("median_time_to_goal", "mean_time_to_goal", "path_length", "median_time_all_starts",
                  "mean_time_capped"):
            if k in s and s[k] is not None and not (_is_num(s[k]) and s[k] >= 0):
                errs.append(f"{at}.{k}: must be a number >= 0 or null, not {s[k]!r}")
        if _is_int(s.get("goals")) and _is_int(s.get("episodes")):
            if s["goals"] + (s.get("own_goals") or 0) > s["episodes"]:
                errs.append(f"{at}: goals + own_goals exceed episodes")
            if s["goals"] == 0 and s.get("median_time_to_goal") is not None:
                errs.append(f"{at}.median_time_to_goal: must be null without a goal (successful episodes only)")
            if s["goals"] > 0 and s.get("median_time_to_goal") is None:
                errs.append(f"{at}.median_time_to_goal: null although there are goals")
        if "role" in s and s["role"] not in ROLES:
            errs.append(f"{at}.role: {s['role']!r} is not one of {', '.join(ROLES)}")
    lp = data.get("lp", {})
    if not isinstance(lp, dict) or not all(_is_num(v) for v in lp.values()):
        errs.append("lp: must map each demonstrator to a number")
    rep = data.get("repertoire", [])
    if not isinstance(rep, list):
        errs.append("repertoire: must be a list")
        rep = []
    for i, r in enumerate(rep):
        at = f"repertoire[{i}]"
        if not isinstance(r, dict):
            errs.append(f"{at}: must be an object")
            continue
        for k in REPERTOIRE_FIELDS:
            if k not in r:
                errs.append(f"{at}: missing {k!r}")
        if "primitives" in r and not (isinstance(r["primitives"], list)
                                      and all(isinstance(p, str) for p in r["primitives"])):
            errs.append(f"{at}.primitives: must be a list of primitive names")
        if "permanency" in r and not _is_num(r["permanency"]):
            errs.append(f"{at}.permanency: must be a number")
        for k in ("name", "model", "source"):
            if k in r and not isinstance(r[k], str):
                errs.append(f"{at}.{k}: must be a string")
    if "lp_history" in data:
        h = data["lp_history"]
        if not isinstance(h, dict):
            errs.append("lp_history: must map each demonstrator to [[t, lp], ...]")
        else:
            for k, rows in h.items():
                if not isinstance(rows, list) or not all(isinstance(p, list) and len(p) == 2
                                                         and all(_is_num(v) for v in p) for p in rows):
                    errs.append(f"lp_history.{k}: must be a list of [t, lp] number pairs")
    if "prediction_accuracy" in data:
        pa = data["prediction_accuracy"]
        if not isinstance(pa, dict) or not all(_is_num(v) and 0.0 <= v <= 1.0 for v in pa.values()):
            errs.append("prediction_accuracy: must map each demonstrator to a number in [0, 1]")
    if "recognition" in data:
        rec = data["recognition"]
        if not isinstance(rec, dict):
            errs.append("recognition: must map each body to its confusion")
        else:
            for body, c in rec.items():
                errs.extend(_validate_confusion(f"recognition.{body}", c))
    if "goals" in data:
        goals = data["goals"]
        if not isinstance(goals, list):
            errs.append("goals: must be a list")
        else:
            for i, g in enumerate(goals):
                if not isinstance(g, dict) or not isinstance(g.get("name"), str) \
                        or not isinstance(g.get("met"), bool):
                    errs.append(f"goals[{i}]: needs a string 'name' and a boolean 'met'")
                    continue
                for k in ("measured", "target"):
                    if k not in g:
                        errs.append(f"goals[{i}]: missing {k!r}")
                    elif g[k] is not None and not _is_num(g[k]):
                        errs.append(f"goals[{i}].{k}: must be a number or null")
    if "episodes" in data:
        eps = data["episodes"]
        if not isinstance(eps, list):
            errs.append("episodes: must be a list")
        else:
            for i, e in enumerate(eps):
                if not isinstance(e, dict) or e.get("outcome") not in OUTCOMES or "agent" not in e:
                    errs.append(f"episodes[{i}]: needs an 'agent' and an outcome in {', '.join(OUTCOMES)}")
    return errs


def _validate_confusion(at: str, c: Any) -> list[str]:
    if not isinstance(c, dict):
        return [f"{at}: must be an object"]
    errs = []
    for k in ("true_labels", "recognised_labels", "counts", "accuracy"):
        if k not in c:
            errs.append(f"{at}: missing {k!r}")
    if errs:
        return errs
    counts = c["counts"]
    if not isinstance(counts, list) or len(counts) != len(c["true_labels"]) or not all(
            isinstance(row, list) and len(row) == len(c["recognised_labels"]) and all(_is_int(v) and v >= 0
                                                                                      for v in row)
            for row in counts):
        errs.append(f"{at}.counts: must be a true-labels x recognised-labels grid of integers >= 0")
    if c["accuracy"] is not None and not (_is_num(c["accuracy"]) and 0.0 <= c["accuracy"] <= 1.0):
        errs.append(f"{at}.accuracy: must be a number in [0, 1] or null")
    return errs


# ---------------------------------------------------------------- markdown


def _cell(v: float | None, fmt: str) -> str:
    return "–" if v is None else format(v, fmt)


def success_cell(s: AgentStats) -> str:
    """'goals/episodes = rate (low–high)': a success rate with its 95 % interval."""
    return f"{s.goals}/{s.episodes} = {s.success_rate:.0%} ({s.success_low:.0%}–{s.success_high:.0%})"


def _ordered_agents(results: ExperimentResults) -> list[str]:
    order = {"imitator": 0, "demonstrator": 1, "baseline": 2}
    names = list(results.agents)
    return sorted(names, key=lambda a: (order.get(results.role(a), 3), names.index(a)))


def results_table(results: ExperimentResults) -> list[str]:
    """The one table: every agent's success with its interval and its time over every start."""
    lines = ["| agent | role | success (95 % interval) | median time, all starts (s) | mean time, miss = limit (s) | "
             "median time, goals only (s) | own goals | path (m) |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for a in _ordered_agents(results):
        s = results.agents[a]
        name = f"{a} (truth)" if a == "oracle" else a
        lines.append(f"| {name} | {results.role(a)} | {success_cell(s)} | {_cell(s.median_time_all, '.1f')} | "
                     f"{_cell(s.mean_time_capped, '.1f')} | {_cell(s.median_time_to_goal, '.1f')} | "
                     f"{s.own_goals} | {_cell(s.path_length, '.2f')} |")
    return lines


def markdown(results: ExperimentResults) -> str:
    """The results table, the paired comparisons, why misses missed, what decided, and the goals."""
    lines = [f"# Experiment results{' — ' + results.team if results.team else ''}", ""]
    x = results.extra
    run_seeds = x.get("experiment_seeds")
    lines.append(f"Every row: the **{results.mode}** run (the oracle alone on truth, marked), "
                 f"{x.get('seed_role', '')} seeds {run_seeds}: evaluation starts from placement seeds "
                 f"{', '.join(str(s) for s in results.seeds)}. Time over all starts counts a miss as never "
                 "(the median exists when more than half scored) or as the time limit (the mean); the "
                 "goals-only median is shown beside, for what it is (survivorship).")
    lines += [""] + results_table(results)
    comparisons = x.get("comparisons") or {}
    if comparisons:
        lines += ["", "## Paired comparisons: the imitator against each agent on the starts both played", "",
                  "| against | starts | success: imitator / other better | success (McNemar) | "
                  "time: imitator / other faster | time (sign test) |", "|---|---:|---:|---|---:|---|"]
        for other, c in comparisons.items():
            s, t = c["success"], c["time"]
            lines.append(f"| {other} | {s['pairs']} | {s['a_better']} / {s['b_better']} | {c['success_verdict']} | "
                         f"{t['a_better']} / {t['b_better']} | {c['time_verdict']} |")
    if any(s.causes for s in results.agents.values()):
        causes = sorted({k for s in results.agents.values() for k in s.causes})
        lines += ["", "## Why the misses missed", "", "| agent | misses | " + " | ".join(causes) + " |",
                  "|---|---:|" + "---:|" * len(causes)]
        for a in _ordered_agents(results):
            s = results.agents[a]
            if s.episodes - s.goals:
                lines.append(f"| {a} | {s.episodes - s.goals} | " + " | ".join(str(s.causes.get(k, 0))
                                                                             for k in causes) + " |")
    decisions = x.get("decisions") or {}
    if decisions:
        paths = sorted({p for d in decisions.values() for p in d["paths"]})
        lines += ["", "## What decided", "", "| agent | decisions | " + " | ".join(paths) +
                  " | behaviours chosen | time in behaviours | departed |", "|---|---:|" + "---:|" * len(paths) +
                  "---:|---:|---:|"]
        for a, d in decisions.items():
            departed = sum(v for k, v in d["ended"].items() if k in ("robot", "ball"))
            lines.append(f"| {a} | {d['decisions']} | " + " | ".join(
                f"{d['paths'].get(p, 0) / d['decisions']:.0%}" for p in paths) +
                f" | {d['behaviour_share']:.0%} | {d['behaviour_time_share']:.0%} | "
                f"{departed / d['decisions']:.0%} |")
    if results.lp:
        lines += ["", "## Learning preference (final, highest first)", "", "| demonstrator | LP |"
                  + (" prediction accuracy |" if results.prediction_accuracy else ""),
                  "|---|---:|" + ("---:|" if results.prediction_accuracy else "")]
        for d in sorted(results.lp, key=lambda k: (-results.lp[k], k)):
            row = f"| {d} | {results.lp[d]:.3f} |"
            if results.prediction_accuracy:
                row += f" {_cell(results.prediction_accuracy.get(d), '.0%')} |"
            lines.append(row)
    if results.recognition:
        lines += ["", "## Recognition against the demonstrators' command logs", "",
                  "| body | pairs | accuracy | gap fraction |", "|---|---:|---:|---:|"]
        for body, c in results.recognition.items():
            lines.append(f"| {body} | {c.pairs} | {_cell(c.accuracy, '.0%')} | {_cell(c.gap_fraction, '.0%')} |")
    lines += ["", f"## Repertoire ({len(results.repertoire)} behaviours)", ""]
    if results.repertoire:
        lines += ["| behaviour | primitives | permanency | model | source |", "|---|---|---:|---|---|"]
        for r in sorted(results.repertoire, key=lambda r: -r.permanency):
            lines.append(f"| {r.name} | {' '.join(r.primitives)} | {r.permanency:.2f} | {r.model} | {r.source} |")
    else:
        lines.append("(empty)")
    if results.goals is not None:
        lines += ["", "## Goals", "", "| goal | measured | target | |", "|---|---:|---:|---|"]
        for g in results.goals:
            mark = "met" if g.met else "**missed**"
            detail = f" ({g.detail})" if g.detail else ""
            lines.append(f"| {g.name}{detail} | {_cell(g.measured, '.4g')} | {_cell(g.target, '.4g')} | {mark} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- pictures


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _no_data(ax: Any, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} in this run", ha="center", va="center", transform=ax.transAxes, fontsize=12)
    ax.set_xticks([])
    ax.set_yticks([])


def draw_field(ax: Any, spec: FieldSpec = DEFAULT_FIELD) -> None:
    """The playing area, centre line and circle, and both goals (attacked +x in green, own -x in red)."""
    from matplotlib.patches import Circle, Rectangle

    hl, hw = spec.half_length, spec.half_width
    ax.add_patch(Rectangle((-hl, -hw), spec.length, spec.width, facecolor="#d9f2d9", edgecolor="black", lw=1.5,
                           zorder=0))
    ax.plot([0, 0], [-hw, hw], color="white", lw=1.5, zorder=1)
    ax.add_patch(Circle((0, 0), spec.centre_circle_radius, fill=False, edgecolor="white", lw=1.5, zorder=1))
    gw, gd = spec.goal_width, spec.goal_depth
    ax.add_patch(Rectangle((hl, -gw / 2), gd, gw, facecolor="#8fd18f", edgecolor="darkgreen", lw=1.5, zorder=1,
                           label="attacked goal (+x)"))
    ax.add_patch(Rectangle((-hl - gd, -gw / 2), gd, gw, facecolor="#f2a0a0", edgecolor="darkred", lw=1.5, zorder=1,
                           label="own goal (−x)"))
    ax.set_xlim(-hl - gd - 0.05, hl + gd + 0.05)
    ax.set_ylim(-hw - 0.05, hw + 0.05)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _trajectory_episodes(results: ExperimentResults, params: ReportParams) -> tuple[int | None, list[EpisodeRecord]]:
    """The start to draw and its episodes: imitator, best demonstrator, oracle first, then others."""
    with_traj = [r for r in results.episodes if r.trajectory]
    if not with_traj:
        return None, []
    demos = [a for a in results.agents if results.role(a) == "demonstrator"]
    best = best_agent(results.agents, demos)
    preferred = [a for a in ("imitator", best, "oracle") if a]
    by_seed: dict[int, dict[str, EpisodeRecord]] = {}
    for r in with_traj:
        by_seed.setdefault(r.seed, {}).setdefault(r.agent, r)

    def score(seed: int) -> tuple[int, int, int]:
        agents = by_seed[seed]
        return (sum(a in agents for a in preferred), sum(r.outcome == "goal" for r in agents.values()), -seed)

    seed = max(by_seed, key=score)
    agents = by_seed[seed]
    chosen = [agents[a] for a in preferred if a in agents]
    chosen += [r for a, r in agents.items() if a not in preferred]
    return seed, chosen[:params.trajectory_agents]


def plot_trajectories(results: ExperimentResults, path: Path, params: ReportParams = ReportParams(),
                      spec: FieldSpec = DEFAULT_FIELD) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 5.6), layout="constrained")
    seed, episodes = _trajectory_episodes(results, params)
    draw_field(ax, spec)
    colours = plt.get_cmap("tab10")
    for i, r in enumerate(episodes):
        c = colours(i % 10)
        xs = [p.x for p in r.trajectory]
        ys = [p.y for p in r.trajectory]
        bx = [p.ball_x for p in r.trajectory]
        by = [p.ball_y for p in r.trajectory]
        label = f"{r.agent}: {r.outcome.replace('_', ' ')} after {r.time:.1f} s"
        ax.plot(xs, ys, color=c, lw=1.8, label=f"{label} (robot)", zorder=3)
        ax.plot(bx, by, color=c, lw=1.4, ls="--", label=f"{r.agent} (ball)", zorder=3)
        ax.plot(xs[-1], ys[-1], marker="s", color=c, ms=6, zorder=4)
    if episodes:
        s0 = episodes[0].start
        ax.plot(*s0.robot[:2], marker="o", color="black", ms=8, zorder=5, ls="none", label="robot start")
        ax.plot(*s0.ball, marker="o", color="orange", mec="black", ms=8, zorder=5, ls="none", label="ball start")
        ax.set_title(f"Trajectories from the same start (seed {seed}); solid = robot, dashed = ball")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=8, frameon=False)
    else:
        ax.set_title("Trajectories (none recorded in this run)")
    fig.savefig(path, dpi=params.dpi, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_lp(results: ExperimentResults, path: Path, params: ReportParams = ReportParams()) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    history = results.lp_history or {}
    if any(history.values()):
        for d, rows in history.items():
            if rows:
                ax.plot([t for t, _ in rows], [v for _, v in rows], lw=1.8, label=d, drawstyle="steps-post")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("learning preference (LP)")
        ax.legend(title="demonstrator", fontsize=9)
        ax.grid(alpha=0.3)
    else:
        _no_data(ax, "LP history")
    ax.set_title("Learning preference per demonstrator over time")
    fig.savefig(path, dpi=params.dpi, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_confusion(results: ExperimentResults, path: Path, params: ReportParams = ReportParams()) -> Path:
    plt = _pyplot()
    rec = {b: c for b, c in (results.recognition or {}).items() if c.pairs}
    n = max(1, len(rec))
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n + 0.8, 4.6), squeeze=False, layout="constrained")
    if not rec:
        _no_data(axes[0][0], "recognition pairs")
        axes[0][0].set_title("Recognition confusion")
    image = None
    for ax, (body, c) in zip(axes[0], rec.items()):
        rows = [sum(r) for r in c.counts]
        share = [[v / rows[i] if rows[i] else 0.0 for v in row] for i, row in enumerate(c.counts)]
        image = ax.imshow(share, vmin=0.0, vmax=1.0, cmap="Blues")
        ax.set_xticks(range(len(c.recognised_labels)), labels=c.recognised_labels, rotation=45, ha="right")
        ax.set_yticks(range(len(c.true_labels)), labels=c.true_labels)
        for i, row in enumerate(c.counts):
            for j, v in enumerate(row):
                if v:
                    ax.text(j, i, str(v), ha="center", va="center", fontsize=8,
                            color="white" if share[i][j] > 0.5 else "black")
        acc = "–" if c.accuracy is None else f"{c.accuracy:.0%}"
        ax.set_title(f"{body}: accuracy {acc} ({c.pairs} pieces)")
        ax.set_xlabel("recognised as (imitator's primitive)")
        ax.set_ylabel("true command")
    if image is not None:
        fig.colorbar(image, ax=list(axes[0]), label="share of the true label's pieces", shrink=0.8)
    fig.suptitle("Recognition confusion per demonstrator body (counts in cells)")
    fig.savefig(path, dpi=params.dpi, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_repertoire(results: ExperimentResults, path: Path, params: ReportParams = ReportParams()) -> Path:
    plt = _pyplot()
    from matplotlib.patches import Patch

    rep = sorted(results.repertoire, key=lambda r: r.permanency)
    fig, ax = plt.subplots(figsize=(8, max(3.0, 0.35 * len(rep) + 1.5)))
    if rep:
        sources = list(dict.fromkeys(r.source or "?" for r in rep))
        cmap = plt.get_cmap("tab10")
        colour = {s: cmap(i % 10) for i, s in enumerate(sources)}
        ax.barh(range(len(rep)), [r.permanency for r in rep], color=[colour[r.source or "?"] for r in rep])
        ax.set_yticks(range(len(rep)), labels=[f"{r.name} ({len(r.primitives)} prim.)" for r in rep], fontsize=8)
        ax.set_xlabel("permanency")
        ax.legend(handles=[Patch(color=colour[s], label=s) for s in sources], title="learned from", fontsize=8)
        ax.grid(axis="x", alpha=0.3)
    else:
        _no_data(ax, "behaviours")
    ax.set_title(f"Repertoire: {len(rep)} behaviours by permanency")
    fig.savefig(path, dpi=params.dpi, bbox_inches="tight")
    plt.close(fig)
    return path


def failed_episode(results: ExperimentResults, agent: str = "imitator") -> tuple[EpisodeRecord, list[dict]] | None:
    """The agent's first missed episode that has its decisions recorded (and them), else None."""
    decisions = results.extra.get("episode_decisions", {}).get(agent, {})
    for r in results.episodes:
        if r.agent == agent and r.outcome != "goal" and r.trajectory:
            found = decisions.get(str(r.seed))
            if found:
                return r, found
    return None


def plot_decisions(results: ExperimentResults, path: Path, params: ReportParams = ReportParams(),
                   spec: FieldSpec = DEFAULT_FIELD) -> Path:
    """The imitator's decisions along one failed episode: where it decided what, coloured by what decided."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 5.6), layout="constrained")
    draw_field(ax, spec)
    found = failed_episode(results)
    if found is None:
        ax.set_title("Decisions along a failed episode (the imitator missed none, or recorded no decisions)")
    else:
        r, decisions = found
        ax.plot([p.x for p in r.trajectory], [p.y for p in r.trajectory], color="0.3", lw=1.2, label="robot (truth)")
        ax.plot([p.ball_x for p in r.trajectory], [p.ball_y for p in r.trajectory], color="orange", lw=1.2, ls="--",
                label="ball (truth)")
        colours = {"vote": "tab:blue", "model": "tab:green", "stall": "tab:red", "prediction": "tab:purple"}
        seen: set[str] = set()
        for d in decisions:
            x, y, th = d["pose"]
            c = colours.get(d["path"], "black")
            label = d["path"] if d["path"] not in seen else None
            seen.add(d["path"])
            ax.plot(x, y, marker="o" if d["behaviour"] else ".", color=c, ms=7 if d["behaviour"] else 5, ls="none",
                    label=label, zorder=4)
            ax.annotate("", xy=(x + 0.08 * math.cos(th), y + 0.08 * math.sin(th)), xytext=(x, y),
                        arrowprops={"arrowstyle": "->", "color": c, "lw": 0.8}, zorder=4)
        ax.set_title(f"Imitator, seed {r.seed}: {r.outcome.replace('_', ' ')} ({r.cause or 'miss'}) after "
                     f"{r.time:.0f} s; {len(decisions)} decisions (large dot = a behaviour)")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=4, fontsize=8, frameon=False)
    fig.savefig(path, dpi=params.dpi, bbox_inches="tight")
    plt.close(fig)
    return path


# ---------------------------------------------------------------- writing


def rounded(value: Any, digits: int = 6) -> Any:
    """`value` with every float rounded to `digits` decimals (µm, µs): 16.2, not 16.199999983799998."""
    if isinstance(value, float):
        return round(value, digits)
    if isinstance(value, dict):
        return {k: rounded(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [rounded(v, digits) for v in value]
    return value


def write_report(results: ExperimentResults, folder: str | Path, params: ReportParams = ReportParams(),
                 spec: FieldSpec = DEFAULT_FIELD) -> ReportFiles:
    """Write results.json, results.md and the pictures under `folder` (created); refuse invalid results."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    data = results.to_dict(params)
    problems = validate_results(data)
    if problems:
        raise ValueError("results do not match the schema: " + "; ".join(problems))
    jpath = out / params.json_name
    jpath.write_text(json.dumps(rounded(data), indent=2, allow_nan=False) + "\n")
    mpath = out / params.markdown_name
    mpath.write_text(markdown(results))
    pictures = (
        plot_trajectories(results, out / params.trajectories_name, params, spec),
        plot_lp(results, out / params.lp_name, params),
        plot_confusion(results, out / params.confusion_name, params),
        plot_repertoire(results, out / params.repertoire_name, params),
        plot_decisions(results, out / params.decisions_name, params, spec),
    )
    return ReportFiles(out, jpath, mpath, pictures)


def load_results(path: str | Path) -> dict[str, Any]:
    """A results.json as a dict, after checking it against the schema (ValueError naming every problem)."""
    data = json.loads(Path(path).read_text())
    problems = validate_results(data)
    if problems:
        raise ValueError(f"{path}: " + "; ".join(problems))
    return data


def agent_names(results: Mapping[str, Any] | ExperimentResults) -> list[str]:
    """The agents of a results dict or object, in table order."""
    if isinstance(results, ExperimentResults):
        return _ordered_agents(results)
    return list(results["agents"])


def repertoire_from(entries: Iterable[Mapping[str, Any]]) -> list[RepertoireEntry]:
    """Repertoire entries from plain mappings (the learning side's export)."""
    return [RepertoireEntry(str(e["name"]), tuple(e.get("primitives", ())), float(e.get("permanency", 0.0)),
                            str(e.get("model", "")), str(e.get("source", ""))) for e in entries]

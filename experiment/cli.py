"""``protege experiment``: the command (registered with the console's CLI through the ``protege.commands``
entry-point group), the report it writes and the table it prints."""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from pathlib import Path
from typing import Any, Sequence

from ..console.team import load_team
from ..runtime.config import ConfigError
from .experiment import default_folder, run_experiment
from .params import BASELINE_NAMES, QUICK, ExperimentError, ExperimentParams
from .progress import SUMMARY_NAME, Progress, write_summary
from .report import ExperimentResults, ReportFiles, markdown, write_report


def write_experiment(results: ExperimentResults, folder: str | Path,
                     params: ExperimentParams = ExperimentParams()) -> ReportFiles:
    """The report (report.write_report), then what the table alone does not say: how each row was produced."""
    files = write_report(results, folder, params.report)
    x = results.extra
    lines = ["", "## How each row was produced", "",
             f"Every row: the **{results.mode}** run (the oracle alone on truth: its row says so). "
             f"Seeds: {x.get('seed_role', '?')} seeds {x.get('experiment_seeds')}. "
             f"Self-model: {x.get('self_model', '?')}.", ""]
    st = x.get("starts", {})
    lines += [f"Starts: every agent played the same evaluation seeds; {st.get('note', '')}: robot starts at "
              f"most {st.get('max_robot_offset_m', 0.0) * 100:.1f} cm and ball starts at most "
              f"{st.get('max_ball_offset_m', 0.0) * 100:.1f} cm from the imitator's.",
              f"Demonstrations: K = {x.get('demo_episodes')} per demonstrator"
              f"{' (all at once on one ball)' if x.get('together') else ' (one at a time)'}, "
              f"E = {x.get('eval_episodes')} evaluation starts per seed, {x.get('time_limit')} s per episode.", ""]
    reused = x.get("demonstrations_from")
    if reused:
        lines += [f"The demonstrations of seeds {reused['seeds']} were watched by an earlier run with the same "
                  f"settings for watching ({', '.join(reused['folders'])}) and reused, not watched again.", ""]
    g = x.get("gaps", {})
    if g:
        by = ", ".join(f"{k} {v}" for k, v in sorted(g.get("by", {}).items())) or "none"
        lines.append(f"Gaps in the recognised streams (the learner's count): {g.get('seen', 0)} seen, "
                     f"{g.get('bridged', 0)} bridged (by {by}), {g.get('unbridged', 0)} left unbridged.")
    lines += ["", "| seed | LP ranking | loops in main repertoire | imitator | main repertoire |", "|---|---|---|---|---|"]
    for s, row in x.get("per_seed", {}).items():
        im = row["imitator"]
        lines.append(f"| {s} | {' > '.join(row['ranking'])} | {', '.join(row['loops_in_main_repertoire']) or 'none'}"
                     f" | {im['goals']}/{im['episodes']} | {len(row['repertoire'])} behaviours |")
    with files.markdown.open("a") as fh:
        fh.write("\n".join(lines) + "\n")
    return files


def table(results: ExperimentResults) -> str:
    """The agents table, the comparisons and the goals, as the terminal shows them at the end."""
    text = markdown(results)
    keep, skip = [], False
    for line in text.splitlines():
        if line.startswith("## "):
            skip = not line.startswith(("## Goals", "## Paired"))
        if not skip:
            keep.append(line)
    return "\n".join(keep)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="protege experiment",
                                description="Watch, learn, play, compare against every baseline, report "
                                            "(docs/experiment.md).")
    p.add_argument("team_file")
    p.add_argument("--in-process", action="store_true", help="one process (the runner) instead of the launched team")
    p.add_argument("--truth", action="store_true", help="everything on truth poses (with --in-process: fast sweeps)")
    p.add_argument("--quick", action="store_true", help=f"a short run: {QUICK}")
    p.add_argument("--role", choices=("headline", "tuning"), default="headline",
                   help="what the seeds are for: headline (1-99; default 1-5) for reported figures, tuning "
                        "(100-999; default 101-110) for every parameter choice")
    p.add_argument("--seeds", help="experiment seeds, e.g. 1,2,3 (default: the role's)")
    p.add_argument("--demos", type=int, help="K: demonstration episodes per demonstrator")
    p.add_argument("--evals", type=int, help="E: evaluation starts per seed")
    p.add_argument("--practice", type=int, help="P: practice episodes before each practising agent's evaluation "
                                                "(default 10; 0: none)")
    p.add_argument("--time-limit", type=float, help="s per episode (default: the team file's)")
    p.add_argument("--frame-delay", type=int, help="in-process: frames between a capture and the agents seeing it "
                                                   "(default 1, as in the launched team; 0: the frame of the instant "
                                                   "they act)")
    p.add_argument("--together", action="store_true", default=None,
                   help="every demonstrator at once on one ball (default: the team file's rotation decides)")
    p.add_argument("--baselines", help=f"comma-separated subset of {','.join(BASELINE_NAMES)}")
    p.add_argument("--jobs", type=int, help="parts run at once in this machine's processes (default 1; "
                                            "'auto' is not a number: give one, e.g. the cores)")
    p.add_argument("--cluster", help="run the parts on the Ray cluster at this address ('local': start one here; "
                                     "needs pip install 'protege[cluster]')")
    p.add_argument("--self-model", help="a recogniser file to use as is (default: a matching saved one, or observe)")
    p.add_argument("--out", help="report folder (default: runs/experiment-<team>-<role>-<mode>-<time>)")
    p.add_argument("--demonstrations-from", metavar="FOLDER",
                   help="reuse this earlier run's demonstrations of the same seeds (watched with the same settings: "
                        "only [imitator.acting] fields and evaluation settings may differ) instead of watching again")
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override a team-file field")
    return p


def params_from_args(args: argparse.Namespace) -> ExperimentParams:
    kw: dict[str, Any] = dict(QUICK) if args.quick else {}
    if args.seeds:
        kw["seeds"] = tuple(int(s) for s in args.seeds.split(",") if s.strip())
    elif args.quick and args.role == "tuning":
        kw["seeds"] = (101,)
    for flag, name in (("demos", "demo_episodes"), ("evals", "eval_episodes"), ("practice", "practice_episodes"),
                       ("time_limit", "time_limit"),
                       ("self_model", "self_model"), ("out", "out"), ("jobs", "jobs"), ("cluster", "cluster"),
                       ("demonstrations_from", "demonstrations_from")):
        if getattr(args, flag) is not None:
            kw[name] = getattr(args, flag)
    if args.baselines is not None:
        kw["baselines"] = tuple(b for b in args.baselines.split(",") if b.strip())
    if args.frame_delay is not None:
        kw["runner"] = dataclasses.replace(ExperimentParams.runner, frame_delay=args.frame_delay)
    return ExperimentParams(in_process=args.in_process, truth=args.truth, together=args.together, role=args.role,
                            **kw)


def main(argv: Sequence[str] | None = None) -> int:
    """Watch, learn, play, compare against every baseline, report.

    ``protege experiment``: exit 0 with the report written, 1 when a part failed, 2 for bad arguments.
    """
    args = build_parser().parse_args(argv)
    try:
        params = params_from_args(args)
        team = load_team(args.team_file, args.set or [])
        problems = team.check()
        if problems:
            for pr in problems:
                print(f"protege experiment: {pr}", file=sys.stderr)
            return 2
    except (ConfigError, ValueError) as exc:
        print(f"protege experiment: {exc}", file=sys.stderr)
        return 2
    folder = Path(params.out) if params.out else default_folder(team, params)
    progress = Progress(0)
    try:
        results = run_experiment(team, params, folder=folder, progress=progress)
    except (ExperimentError, RuntimeError) as exc:
        print(f"protege experiment: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\nprotege experiment: interrupted", file=sys.stderr)
        argv_list = list(sys.argv[1:] if argv is None else argv)
        again = shlex.join(["protege", "experiment", *argv_list] + ([] if params.out else ["--out", str(folder)]))
        _, lines = write_summary(folder, "interrupted", progress, command=again)
        print("\n".join(lines))
        return 130
    files = write_experiment(results, folder, params)
    print()
    print(table(results))
    write_summary(folder, "complete", progress,
                  report={"markdown": str(files.markdown), "results": str(files.folder / "results.json"),
                          "pictures": ", ".join(str(p) for p in files.pictures)})
    print(f"\nreport: {files.markdown} (results.json, pictures: "
          f"{', '.join(p.name for p in files.pictures)}) in {files.folder}; summary: {folder / SUMMARY_NAME}")
    return 0




if __name__ == "__main__":
    raise SystemExit(main())

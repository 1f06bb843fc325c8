"""The experiment end to end on the small team: in-process (vision and truth), once over a launched team, and the
command line; the same seed gives the same starts; a self-model is reused only when it matches."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from protege.experiment.cli import build_parser, main, params_from_args, write_experiment
from protege.experiment.combine import check_one_mode
from protege.experiment.experiment import run_experiment
from protege.experiment.metrics import EpisodeRecord, Start
from protege.experiment.params import BASELINE_NAMES, ExperimentError, ExperimentParams, seed_role
from protege.experiment.plan import evaluation_starts, plan_team, self_model, self_model_key
from protege.experiment.report import validate_results
from protege.console.team import load_team

from conftest import TEAMS

pytest.importorskip("matplotlib")

PNG = b"\x89PNG\r\n\x1a\n"
SMALL = TEAMS / "small.toml"
#: fewer self-observed executions than a real run: a usable recogniser in a few seconds
QUICK_SELF = ["imitator.self_observation.executions=12"]


def _team(*overrides: str):
    return load_team(SMALL, [*QUICK_SELF, *overrides])


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    """The small team's self-model, observed once for the module (in-process, through vision)."""
    cache = tmp_path_factory.mktemp("self-model")
    plan = plan_team(_team(), ExperimentParams())
    _rec, path, source = self_model(plan, ExperimentParams(cache_dir=str(cache)), lambda s: None)
    assert "self-observation in-process now" in source
    return path


def _short(model: Path, **kw) -> ExperimentParams:
    base = dict(seeds=(3,), demo_episodes=1, eval_episodes=2, practice_episodes=1, time_limit=6.0, self_model=str(model))
    return ExperimentParams(**{**base, **kw})


def _check_report(folder: Path, results, demonstrators: list[str], episodes: int) -> dict:
    data = json.loads((folder / "results.json").read_text())
    assert validate_results(data) == []
    assert set(data["agents"]) == {"imitator", *demonstrators, *BASELINE_NAMES}
    assert all(s["episodes"] == episodes for s in data["agents"].values()), data["agents"]
    md = (folder / "results.md").read_text()
    assert "| imitator | imitator |" in md and "## Goals" in md and "## How each row was produced" in md
    for name in ("trajectories.png", "lp.png", "confusion.png", "repertoire.png"):
        png = (folder / name).read_bytes()
        assert png.startswith(PNG) and len(png) > 5000, name
    # every agent played the same evaluation seeds
    seeds = {a: sorted(e["seed"] for e in data["episodes"] if e["agent"] == a) for a in data["agents"]}
    assert len({tuple(v) for v in seeds.values()}) == 1, seeds
    assert data["seeds"] == seeds["imitator"]
    assert set(data["lp"]) == set(demonstrators)
    return data


def test_the_same_seed_gives_the_same_starts_and_evaluation_never_replays_a_demonstration():
    params = ExperimentParams(eval_episodes=4, demo_episodes=3)
    plan = plan_team(load_team(SMALL), params)
    a, b = evaluation_starts(plan, params, 7), evaluation_starts(plan, params, 7)
    assert a == b and len(a) == 4
    assert [s for s, _ in a] == [7 * params.seed_stride + params.eval_offset + i for i in range(4)]
    other = evaluation_starts(plan, params, 8)
    assert all(x[1] != y[1] for x, y in zip(a, other))
    demo_seeds = {params.demo_seed(7) + j for j in range(params.demo_episodes)}
    assert demo_seeds.isdisjoint(s for s, _ in a)
    with pytest.raises(ValueError, match="overlap"):
        ExperimentParams(demo_episodes=600)


def test_a_self_model_is_reused_only_when_body_and_camera_match():
    base = plan_team(load_team(SMALL), ExperimentParams())
    moved = plan_team(load_team(SMALL, ["camera.main.position=[0.0, -1.5, 2.8]"]), ExperimentParams())
    tank = plan_team(load_team(SMALL, ["robots.imitator.body=\"tank\""]), ExperimentParams())
    again = plan_team(load_team(SMALL), ExperimentParams())
    keys = [self_model_key(p)[1] for p in (base, moved, tank, again)]
    assert keys[0] == keys[3]
    assert len(set(keys[:3])) == 3


def test_in_process_end_to_end_under_vision(model, tmp_path):
    params = _short(model, in_process=True)
    lines: list[str] = []
    results = run_experiment(_team(), params, out=lines.append, folder=tmp_path)
    files = write_experiment(results, tmp_path, params)
    data = _check_report(files.folder, results, ["tank", "saboteur"], 2)
    assert data["mode"] == "in-process, vision" and data["extra"]["seed_role"] == "headline"
    assert set(data["extra"]["modes"].values()) == {"in-process, vision", "in-process, truth (the oracle)"}
    assert data["extra"]["modes"]["oracle"] == "in-process, truth (the oracle)"
    # every decision the imitator played was recorded, and what decided is counted
    assert data["extra"]["decisions"]["imitator"]["decisions"] > 0
    assert set(data["extra"]["decisions"]["imitator"]["paths"]) <= {"vote", "model", "stall", "prediction"}
    assert all(s["goals"] + sum(s["causes"].values()) == s["episodes"] for s in data["agents"].values())
    # in-process every agent starts exactly where the imitator does (a tank is narrower: it fits)
    assert data["extra"]["starts"] == {**data["extra"]["starts"], "max_robot_offset_m": 0.0, "max_ball_offset_m": 0.0}
    # recognition was scored against the demonstrators' own command logs, per body
    assert {"tank", "wheeled"} <= set(data["recognition"])
    assert all(c["pairs"] > 0 for c in data["recognition"].values())
    # progress: the phases, episode i/N, goals so far, elapsed and remaining
    assert any("demonstrations" in s and "episode 2/2" in s for s in lines)
    assert any("evaluation of oracle" in s and "goals so far" in s and "remaining" in s for s in lines)
    assert any("self-model: given self-model" in s for s in lines)


def test_in_process_on_truth_with_everyone_at_once_is_repeatable(model, tmp_path):
    params = _short(model, in_process=True, truth=True, together=True)
    first = run_experiment(_team(), params, out=None, folder=tmp_path / "a")
    second = run_experiment(_team(), params, out=None, folder=tmp_path / "b")
    assert first.extra["together"] and first.extra["truth"]
    assert set(first.extra["modes"].values()) == {"in-process, truth", "in-process, truth (the oracle)"}
    assert [(r.agent, r.seed, r.start, r.outcome, r.time) for r in first.episodes] == \
        [(r.agent, r.seed, r.start, r.outcome, r.time) for r in second.episodes]
    assert first.lp == second.lp
    write_experiment(first, tmp_path / "a", params)
    assert validate_results(json.loads((tmp_path / "a" / "results.json").read_text())) == []
    # a finished seed is kept: the same run in the same folder resumes it instead of playing it again
    lines: list[str] = []
    resumed = run_experiment(_team(), params, out=lines.append, folder=tmp_path / "a")
    assert any("resumed from" in s for s in lines) and not any("episode 1/" in s for s in lines)
    assert [(r.agent, r.seed, r.outcome, r.time, r.trajectory) for r in resumed.episodes] == \
        [(r.agent, r.seed, r.outcome, r.time, r.trajectory) for r in first.episodes]
    assert resumed.lp == first.lp and resumed.agents == first.agents
    # a seed stopped in its evaluation resumes at the agent it was playing
    seed_dir = tmp_path / "a" / "seed-3"
    (seed_dir / "eval-bc.json").unlink()
    lines.clear()
    again = run_experiment(_team(), params, out=lines.append, folder=tmp_path / "a")
    played = {s.split("evaluation of ")[1].split(" ")[0] for s in lines if "episode 1/" in s and "evaluation of" in s}
    assert played == {"bc"} and any("demonstrations: resumed from" in s for s in lines)
    assert [(r.agent, r.seed, r.outcome, r.time) for r in again.episodes] == \
        [(r.agent, r.seed, r.outcome, r.time) for r in first.episodes]
    # ... but not with other settings: other evaluation settings keep the demonstrations only
    lines.clear()
    run_experiment(_team(), _short(model, in_process=True, truth=True, together=True, eval_episodes=1), out=lines.append,
                   folder=tmp_path / "a")
    resumed_parts = [s for s in lines if "resumed from" in s]
    assert len(resumed_parts) == 1 and "demonstrations: resumed from" in resumed_parts[0]
    lines.clear()
    run_experiment(_team(), _short(model, in_process=True, truth=True, together=True, demo_episodes=2),
                   out=lines.append, folder=tmp_path / "a")
    assert not any("resumed from" in s for s in lines)


def test_a_run_reuses_another_runs_demonstrations_only_when_they_were_watched_alike(model, tmp_path):
    """--demonstrations-from: a run that changes only how the imitator plays watches nothing again and plays what
    a run watching afresh would; one that changes what watching reads is refused, naming the field."""
    params = _short(model, in_process=True, truth=True, together=True, baselines=(), practice_episodes=0)
    run_experiment(_team(), params, out=None, folder=tmp_path / "first")
    playing = _team("imitator.acting.prediction_weight=0.5")
    lines: list[str] = []
    reusing = ExperimentParams(**{**vars(params), "demonstrations_from": str(tmp_path / "first")})
    reused = run_experiment(playing, reusing, out=lines.append, folder=tmp_path / "reused")
    assert any("demonstrations: reused from" in s for s in lines)
    assert not any("demonstrations" in s and "episode 1/" in s for s in lines)  # nothing watched again
    assert reused.extra["demonstrations_from"] == {"folders": [str(tmp_path / "first")], "seeds": [3]}
    state = "seed-3/imitator-state.npz"
    assert (tmp_path / "reused" / state).read_bytes() == (tmp_path / "first" / state).read_bytes()
    resumed = run_experiment(playing, params, out=lines.append, folder=tmp_path / "reused")  # no flag: resumed
    assert resumed.extra["demonstrations_from"] == reused.extra["demonstrations_from"]  # ... and still said
    fresh = run_experiment(playing, params, out=None, folder=tmp_path / "fresh")
    assert [(r.agent, r.seed, r.start, r.outcome, r.time) for r in reused.episodes] == \
        [(r.agent, r.seed, r.start, r.outcome, r.time) for r in fresh.episodes]
    with pytest.raises(ExperimentError, match=r"imitator\.acting\.discount_half_life: 5\.0 here, unset there"):
        run_experiment(_team("imitator.acting.discount_half_life=5.0"), reusing, out=None, folder=tmp_path / "refused")
    assert not (tmp_path / "refused" / "seed-3").exists()  # refused before anything was played
    with pytest.raises(ExperimentError, match="no finished demonstrations at .*seed-4"):
        run_experiment(_team(), ExperimentParams(**{**vars(params), "seeds": (3, 4),
                                                    "demonstrations_from": str(tmp_path / "first")}),
                       out=None, folder=tmp_path / "missing")
    assert not (tmp_path / "missing" / "seed-3").exists()  # every seed is checked before any is copied
    args = build_parser().parse_args([str(SMALL), "--demonstrations-from", str(tmp_path / "first")])
    assert params_from_args(args).demonstrations_from == str(tmp_path / "first")


def test_the_command_prints_the_table_and_where_the_report_is(model, tmp_path, capsys):
    out = tmp_path / "report"
    code = main([str(SMALL), "--in-process", "--truth", "--seeds", "2", "--demos", "1", "--evals", "1", "--practice", "1",
                 "--time-limit", "6", "--self-model", str(model), "--out", str(out)])
    captured = capsys.readouterr()
    text = captured.out
    assert code == 0, captured.err
    assert "| imitator | imitator | " in text and "## Goals" in text and "## Paired comparisons" in text
    assert f"report: {out / 'results.md'}" in text and f"summary: {out / 'summary.json'}" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "complete" and summary["evaluation"]["imitator"]["episodes"] == 1
    assert summary["report"]["results"] == str(out / "results.json")
    assert validate_results(json.loads((out / "results.json").read_text())) == []
    assert main([str(SMALL), "--in-process", "--baselines", "bogus"]) == 2
    assert main([str(SMALL), "--truth"]) == 2  # a launched team sees through its vision server
    assert "add --in-process" in capsys.readouterr().err


def test_a_stopped_command_prints_and_writes_what_it_played_and_how_to_resume(model, tmp_path, capsys, monkeypatch):
    from protege.experiment import progress as exp

    out = tmp_path / "stopped"
    args = [str(SMALL), "--in-process", "--truth", "--seeds", "2", "--demos", "1", "--evals", "2", "--practice", "1",
            "--time-limit", "6", "--baselines", "random", "--self-model", str(model), "--out", str(out)]
    real_episode = exp.Progress.episode

    def ctrl_c_after_the_imitators_first(self, who, outcome, seconds):  # as if Ctrl-C came right then
        real_episode(self, who, outcome, seconds)
        if "evaluation of imitator" in self.phase:
            raise KeyboardInterrupt

    monkeypatch.setattr(exp.Progress, "episode", ctrl_c_after_the_imitators_first)
    assert main(args) == 130
    text = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert summary["evaluation"] == {"imitator": {**summary["evaluation"]["imitator"], "episodes": 1}}
    assert set(summary["demonstrations"]) == {"tank", "saboteur"}
    # the imitator practised once (from tuning-role starts) before its evaluation
    assert [e["agent"] for e in summary["episodes"]] == ["tank", "saboteur", "imitator (practice)", "imitator"]
    assert summary["episodes_done"] == 4 and summary["episodes_planned"] == 2 + 2 * 4 + 1  # 4 agents, 1 practice
    assert "interrupted: 4 of 11 episodes played" in text and f"summary: {out / 'summary.json'}" in text
    assert "  imitator " in text and summary["resume"] in text and "  demonstrations: tank " in text
    # the printed command resumes the run where it stopped
    monkeypatch.setattr(exp.Progress, "episode", real_episode)
    resume = summary["resume"].split()[2:]
    assert main(resume) == 0
    assert "demonstrations: resumed from" in capsys.readouterr().out
    assert json.loads((out / "summary.json").read_text())["status"] == "complete"
    # given one more baseline, the same run plays only that one: every finished part is reused
    more = [a if a != "random" else "random,mimic_best" for a in args]
    assert main(more) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "complete"
    assert [e["agent"] for e in summary["episodes"]] == ["mimic_best", "mimic_best"]
    assert {"imitator", "random", "mimic_best"} <= set(json.loads((out / "results.json").read_text())["agents"])


def test_seeds_have_roles_and_a_run_has_one():
    assert seed_role(1) == seed_role(99) == "headline" and seed_role(101) == "tuning"
    assert ExperimentParams().run_seeds == (1, 2, 3, 4, 5)
    assert ExperimentParams(role="tuning").run_seeds == tuple(range(101, 111))
    with pytest.raises(ValueError, match="not tuning seeds"):
        ExperimentParams(role="tuning", seeds=(1, 101))
    with pytest.raises(ValueError, match="not headline seeds"):
        ExperimentParams(seeds=(102,))
    with pytest.raises(ValueError, match="no role"):
        seed_role(5000)


def test_the_in_process_runner_is_a_frame_late_unless_told_and_the_mode_says_so():
    args = build_parser().parse_args([str(SMALL), "--in-process"])
    params = params_from_args(args)
    assert params.runner.frame_delay == 1 and params.mode == "in-process, vision"  # as the launched team sees
    args = build_parser().parse_args([str(SMALL), "--in-process", "--truth", "--frame-delay", "0"])
    params = params_from_args(args)
    assert params.runner.frame_delay == 0 and params.mode == "in-process, truth, no frame delay"
    launched = params_from_args(build_parser().parse_args([str(SMALL), "--frame-delay", "0"]))
    assert launched.mode == "launched, vision"  # the launched team's delay is its own


def test_one_table_has_one_mode():
    def rec(agent: str, mode: str) -> EpisodeRecord:
        return EpisodeRecord(agent, 1, Start((0, 0, 0), (0, 0)), "goal", 10.0, mode=mode)

    same = [rec("imitator", "launched, vision"), rec("tank", "launched, vision"),
            rec("oracle", "in-process, truth (the oracle)")]
    assert check_one_mode(same) == "launched, vision"
    with pytest.raises(ExperimentError, match="one table, one mode"):
        check_one_mode(same + [rec("bc", "in-process, vision")])


@pytest.mark.integration
def test_launched_end_to_end_every_row_over_the_launched_team(model, tmp_path):
    params = _short(model, baselines=("pooled", "bc", "oracle"))
    lines: list[str] = []
    results = run_experiment(_team(), params, out=lines.append, folder=tmp_path)
    files = write_experiment(results, tmp_path, params)
    data = json.loads((files.folder / "results.json").read_text())
    assert validate_results(data) == [] and data["mode"] == "launched, vision"
    assert set(data["agents"]) == {"imitator", "tank", "saboteur", "pooled", "bc", "oracle"}
    assert all(s["episodes"] == 2 for s in data["agents"].values())
    modes = data["extra"]["modes"]
    assert {modes[a] for a in ("imitator", "tank", "saboteur", "pooled", "bc")} == {"launched, vision"}
    assert modes["oracle"] == "in-process, truth (the oracle)"  # the one row on truth, marked
    # the launched imitator learned, saved its state, was evaluated from it, and recorded its decisions
    assert (tmp_path / "seed-3" / "imitator-state.npz").is_file()
    assert (tmp_path / "seed-3" / "demonstrations" / "demonstrations" / "logs" / "imitator.log").is_file()
    decided = list((tmp_path / "seed-3" / "team" / "evaluation-team" / "state").glob("decisions-*.jsonl"))
    assert decided and decided[0].read_text().strip(), "the launched imitator wrote its decisions in the run folder"
    assert data["extra"]["decisions"]["imitator"]["decisions"] > 0
    assert data["lp_history"] and all(data["lp_history"].values())
    # the sim drew every robot's start from the same seed: the same ball, the robot's pose for its body
    assert data["extra"]["starts"]["max_ball_offset_m"] < 1e-6
    assert data["extra"]["starts"]["max_robot_offset_m"] < 0.1
    assert any("launched team" in s and "episode 2/2" in s for s in lines)

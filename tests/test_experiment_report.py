"""The experiment's metrics and report, from hand-made episode records (no sim)."""

from __future__ import annotations

import json

import pytest

from types import SimpleNamespace

from protege.experiment.combine import experiment_goals
from protege.experiment.metrics import (
    EpisodeRecord,
    GoalCheck,
    LabelPair,
    Start,
    TrajectoryPoint,
    agent_stats,
    confusion_by_body,
    gap_fraction,
    paired,
    path_length,
    stats_by_agent,
)
from protege.experiment.params import ExperimentParams as Params
from protege.experiment.report import (
    ExperimentResults,
    RepertoireEntry,
    markdown,
    validate_results,
    write_report,
)

pytest.importorskip("matplotlib")

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _line(start: tuple[float, float], end: tuple[float, float], seconds: float, n: int = 20) -> tuple:
    """A robot driving straight from `start` to `end`, pushing a ball 0.1 m ahead of it."""
    pts = []
    for i in range(n + 1):
        k = i / n
        x = start[0] + k * (end[0] - start[0])
        y = start[1] + k * (end[1] - start[1])
        pts.append(TrajectoryPoint(k * seconds, x, y, 0.0, x + 0.1, y))
    return tuple(pts)


def _record(agent: str, seed: int, outcome: str, time: float, **kw) -> EpisodeRecord:
    start = Start((-0.8, 0.1 * seed, 0.0), (-0.7, 0.1 * seed))
    traj = _line((-0.8, 0.1 * seed), (1.2, 0.0), time)
    return EpisodeRecord(agent, seed, start, outcome, time, traj, **kw)


def _records() -> list[EpisodeRecord]:
    recs = []
    plan = {
        "imitator": [("goal", 20.0), ("goal", 24.0), ("timeout", 40.0)],
        "tank": [("goal", 30.0), ("goal", 34.0), ("timeout", 40.0)],
        "saboteur": [("own_goal", 15.0), ("own_goal", 18.0), ("timeout", 40.0)],
        "oracle": [("goal", 15.0), ("goal", 16.0), ("goal", 18.0)],
        "random": [("timeout", 40.0)] * 3,
        "bc": [("goal", 35.0), ("timeout", 40.0), ("timeout", 40.0)],
    }
    for agent, eps in plan.items():
        for seed, (outcome, t) in enumerate(eps):
            recs.append(_record(agent, seed, outcome, t))
    return recs


def test_agent_stats_give_the_interval_and_times_over_every_start_beside_the_goals_only_ones():
    s = agent_stats([_record("a", 0, "goal", 10.0), _record("a", 1, "goal", 30.0), _record("a", 2, "goal", 14.0),
                     _record("a", 3, "timeout", 60.0), _record("a", 4, "own_goal", 5.0)])
    assert (s.episodes, s.goals, s.own_goals, s.timeouts) == (5, 3, 1, 1)
    assert s.success_rate == pytest.approx(0.6)
    assert (s.success_low, s.success_high) == pytest.approx((0.2307, 0.8824), abs=1e-3)  # Wilson, 95 %
    assert s.median_time_to_goal == 14.0 and s.mean_time_to_goal == pytest.approx(18.0)  # goals only
    assert s.median_time_all == 30.0  # 10, 14, 30, never, never: the middle start scored in 30 s
    assert s.mean_time_capped == pytest.approx((10 + 30 + 14 + 60 + 60) / 5)  # a miss counts as the limit
    assert s.causes == {"own_goal": 1, "timeout": 1}
    none = agent_stats([_record("b", 0, "timeout", 60.0)])
    assert none.median_time_to_goal is None and none.mean_time_to_goal is None and none.success_rate == 0.0
    assert none.median_time_all is None and none.success_low == 0.0
    quick_but_rare = agent_stats([_record("c", 0, "goal", 5.0)] + [_record("c", i, "timeout", 60.0) for i in (1, 2)])
    assert quick_but_rare.median_time_to_goal == 5.0 and quick_but_rare.median_time_all is None  # no survivorship


def test_path_length_from_trajectory_or_record():
    traj = (TrajectoryPoint(0, 0, 0, 0, 0, 0), TrajectoryPoint(1, 3, 4, 0, 0, 0), TrajectoryPoint(2, 3, 5, 0, 0, 0))
    assert path_length(traj) == pytest.approx(6.0)
    rec = EpisodeRecord("a", 0, Start((0, 0, 0), (0, 0)), "timeout", 2.0, traj)
    assert rec.travelled == pytest.approx(6.0)
    assert EpisodeRecord("a", 0, Start((0, 0, 0), (0, 0)), "timeout", 2.0, traj, path_length=1.5).travelled == 1.5
    with pytest.raises(ValueError, match="outcome"):
        EpisodeRecord("a", 0, Start((0, 0, 0), (0, 0)), "scored", 2.0)


def test_confusion_per_body_and_gap_fraction():
    pairs = ([LabelPair("tank", "forward", "forward")] * 6 + [LabelPair("tank", "turn_left", "forward")] * 2
             + [LabelPair("tank", "gap", "turn_left")] * 2
             + [LabelPair("humanoid", "gap", "side_step_left")] * 3 + [LabelPair("humanoid", "forward", "step_forward")])
    conf = confusion_by_body(pairs)
    assert list(conf) == ["tank", "humanoid"]
    tank = conf["tank"]
    assert tank.pairs == 10 and tank.accuracy == pytest.approx(0.6) and tank.gap_fraction == pytest.approx(0.2)
    assert tank.count("forward", "turn_left") == 2 and tank.count("turn_left", "gap") == 2
    assert conf["humanoid"].accuracy == 0.0 and conf["humanoid"].gap_fraction == pytest.approx(0.75)
    assert gap_fraction(["gap", "forward", "gap", "idle"]) == 0.5 and gap_fraction([]) == 0.0


def test_goals_are_measured_honestly_and_marked():
    stats = stats_by_agent(_records())
    recs = _records()
    comparisons = {b: paired(recs, "imitator", b).to_dict() for b in ("bc",)}
    plan = SimpleNamespace(demonstrators=("tank", "saboteur"), skills={"tank": "expert", "saboteur": "saboteur"})
    goals = {g.name.split(" (")[0]: g for g in experiment_goals(plan, stats, comparisons,
                                                                 {1: {"tank": 0.9, "saboteur": 0.1}}, [], Params())}
    assert goals["success >= the best demonstrator's"].met
    ci = goals["success interval's lower bound >= 80 %"]
    assert not ci.met and ci.measured == pytest.approx(stats["imitator"].success_low)  # 3 starts prove little
    oracle = goals["median time over all starts <= 1.25 x the oracle's"]
    assert oracle.target == pytest.approx(1.25 * 16.0) and not oracle.met
    bc = goals["higher success than bc, distinguishable"]
    assert not bc.met and "not distinguishable" in bc.detail  # 3 starts: a higher count is not yet a win
    assert goals["saboteur end with the lowest LPs in every seed"].met


def _results() -> ExperimentResults:
    recs = _records()
    lp = {"tank": 0.82, "saboteur": 0.05}
    pairs = ([LabelPair("tank", "forward", "forward")] * 8 + [LabelPair("tank", "gap", "turn_left")] * 2
             + [LabelPair("wheeled", "turn_left", "turn_left")] * 5 + [LabelPair("wheeled", "backward", "forward")])
    return ExperimentResults.from_records(
        "in-process, vision", recs, lp=lp, team="small",
        roles={"imitator": "imitator", "tank": "demonstrator", "saboteur": "demonstrator", "oracle": "baseline",
               "random": "baseline", "bc": "baseline"},
        repertoire=[RepertoireEntry("push", ("forward", "forward"), 0.9, "fm-wheeled", "tank"),
                    RepertoireEntry("turn", ("turn_left",), 0.4, "fm-wheeled", "self"),
                    RepertoireEntry("own", ("forward", "turn_right"), 0.1, "fm-wheeled", "saboteur")],
        lp_history={"tank": [(0.0, 0.5), (40.0, 0.7), (80.0, 0.82)], "saboteur": [(0.0, 0.5), (40.0, 0.2), (80.0, 0.05)]},
        prediction_accuracy={"tank": 0.8, "saboteur": 0.7},
        recognition=confusion_by_body(pairs),
        goals=[GoalCheck("success >= the best demonstrator's", 1.0, 0.67, True), GoalCheck("a goal missed", 0.2, 0.8,
                                                                                          False)],
    )


def test_report_writes_valid_json_table_and_pictures(tmp_path):
    results = _results()
    files = write_report(results, tmp_path / "run")
    data = json.loads(files.json.read_text())
    assert validate_results(data) == []
    assert data["mode"] == "in-process, vision" and data["seeds"] == [0, 1, 2]
    assert set(data["agents"]) == {"imitator", "tank", "saboteur", "oracle", "random", "bc"}
    assert data["agents"]["imitator"]["median_time_to_goal"] == 22.0
    assert data["agents"]["random"]["median_time_to_goal"] is None
    assert data["ranking"] == ["tank", "saboteur"]
    md = files.markdown.read_text()
    for agent in data["agents"]:
        assert f"| {agent} |" in md or (agent == "oracle" and "| oracle (truth) |" in md)
    assert "in-process, vision" in md and "goals-only median" in md and "(95 % interval)" in md
    assert "met" in md and "**missed**" in md
    names = {p.name for p in files.pictures}
    assert names == {"trajectories.png", "lp.png", "confusion.png", "repertoire.png", "decisions.png"}
    for p in files.pictures:
        blob = p.read_bytes()
        assert blob[:8] == PNG_SIGNATURE, p
        assert len(blob) > 15_000, (p, len(blob))


def test_report_pictures_are_drawn_without_optional_data(tmp_path):
    recs = [_record("imitator", 0, "timeout", 40.0)]
    files = write_report(ExperimentResults.from_records("launched, vision", recs), tmp_path)
    for p in files.pictures:
        assert p.read_bytes()[:8] == PNG_SIGNATURE and p.stat().st_size > 5_000
    assert validate_results(json.loads(files.json.read_text())) == []


@pytest.mark.parametrize("mutate, expected", [
    (lambda d: d.pop("lp"), "missing required key 'lp'"),
    (lambda d: d.update(mode="threads"), "mode: 'threads'"),
    (lambda d: d["agents"]["imitator"].update(success_rate=1.5), "agents.imitator.success_rate"),
    (lambda d: d["agents"]["random"].update(median_time_to_goal=12.0), "successful episodes only"),
    (lambda d: d["agents"]["random"].update(success_interval=[0.5, 0.9]), "agents.random.success_interval"),
    (lambda d: d["agents"]["tank"].pop("own_goals"), "agents.tank: missing 'own_goals'"),
    (lambda d: d["repertoire"][0].pop("source"), "repertoire[0]: missing 'source'"),
    (lambda d: d["recognition"]["tank"]["counts"].append([1]), "recognition.tank.counts"),
    (lambda d: d["goals"][0].update(met="yes"), "goals[0]"),
    (lambda d: d.update(seeds=["a"]), "seeds"),
])
def test_validate_results_names_each_problem(mutate, expected):
    data = json.loads(json.dumps(_results().to_dict()))
    assert validate_results(data) == []
    mutate(data)
    problems = validate_results(data)
    assert any(expected in p for p in problems), problems


def test_write_report_refuses_invalid_results(tmp_path):
    results = _results()
    results.mode = "threads"
    with pytest.raises(ValueError, match="mode"):
        write_report(results, tmp_path)
    assert not (tmp_path / "results.json").exists()


def test_markdown_lists_imitator_then_demonstrators_then_baselines():
    md = markdown(_results())
    rows = [line.split("|")[1].strip() for line in md.splitlines() if line.startswith("| ") and "role" not in line]
    table = rows[:6]
    assert table[0] == "imitator" and set(table[1:3]) == {"tank", "saboteur"}


def test_results_json_holds_no_float_noise():
    from protege.experiment.report import rounded

    assert rounded({"t": 16.199999983799998, "xs": [0.1 + 0.2, 3], "n": 2, "s": "a"}) == \
        {"t": 16.2, "xs": [0.3, 3], "n": 2, "s": "a"}

"""`protege experiment-compare` (experiment/crosscheck.py): two runs paired start by start."""

from __future__ import annotations

import json

import pytest

from protege.experiment.crosscheck import compare, main


def _run(mode: str, outcomes: dict[str, dict[int, float | None]]) -> dict:
    """A results.json payload: agent -> {placement seed: goal time, or None for a timeout}."""
    start = {"robot": [0.0, 0.0, 0.0], "ball": [0.3, 0.0]}
    episodes = [{"agent": agent, "seed": seed, "start": start, "outcome": "goal" if t is not None else "timeout",
                 "time": t if t is not None else 45.0, "limit": 45.0, "mode": mode}
                for agent, by_seed in outcomes.items() for seed, t in by_seed.items()]
    return {"mode": mode, "episodes": episodes}


IN_PROCESS = _run("in-process, vision", {"imitator": {1500: 20.0, 1501: None, 1502: 30.0, 1503: 25.0, 2500: 10.0},
                                         "tank": {1500: 40.0, 1501: 41.0, 1502: 42.0, 1503: 43.0},
                                         "pooled": {1500: 20.0}})
LAUNCHED = _run("launched, vision", {"imitator": {1500: None, 1501: 22.0, 1502: 31.0, 1503: None},
                                     "tank": {1500: 39.0, 1501: 40.0, 1502: 44.0, 1503: 45.0}})


def test_agents_pair_up_on_the_starts_both_runs_played():
    rows = {r.agent: r for r in compare(IN_PROCESS, LAUNCHED)}
    assert set(rows) == {"imitator", "tank"}  # pooled was not played launched
    im = rows["imitator"]
    assert (im.a.goals, im.a.starts, im.b.goals, im.b.starts) == (3, 4, 2, 4)  # seed 2500: one run only
    assert (im.paired.a_better, im.paired.b_better) == (2, 1)  # 1500 and 1503 / 1501
    assert not im.paired.distinguishable and im.overlap
    assert im.a.median_all == pytest.approx(27.5) and im.b.median_all is None  # half scored: no median
    assert im.a.mode == "in-process, vision" and im.b.mode == "launched, vision"
    with pytest.raises(ValueError, match="'pooled' was not played by both runs"):
        compare(IN_PROCESS, LAUNCHED, ["pooled"])


def test_the_command_prints_the_table_and_refuses_what_is_not_a_run(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    for folder, data in ((a, IN_PROCESS), (b, LAUNCHED)):
        folder.mkdir()
        (folder / "results.json").write_text(json.dumps(data))
    assert main([str(a), str(b)]) == 0
    out = capsys.readouterr().out
    assert "| imitator | 4 | 3/4 = 75% (30%–95%) | 2/4 = 50% (15%–85%) | yes |" in out
    assert "not distinguishable (p = 1)" in out and "launched, vision" in out
    assert main([str(a), str(b), "--agents", "tank", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["agent"] == "tank" and row["paired"]["pairs"] == 4
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "results.json").write_text("[1, 2")
    with pytest.raises(SystemExit, match="is not JSON"):
        main([str(a), str(tmp_path / "c")])
    with pytest.raises(SystemExit, match="cannot read"):
        main([str(a), str(tmp_path / "missing")])

"""The protocol's parts give the same figures whoever runs them: serially, in --jobs processes, on Ray."""

from __future__ import annotations

import pytest

from protege.console.team import load_team
from protege.experiment.experiment import run_experiment
from protege.experiment.params import ExperimentParams

from conftest import TEAMS

pytestmark = pytest.mark.slow  # each run plays two seeds through every agent


def _params(model, **kw) -> ExperimentParams:
    return ExperimentParams(seeds=(6, 7), demo_episodes=1, eval_episodes=2, practice_episodes=1, time_limit=6.0, in_process=True,
                            truth=True, baselines=("pooled", "bc", "oracle"), self_model=str(model), **kw)


def _figures(results):
    return ([(r.agent, r.seed, r.start, r.outcome, r.time, r.trajectory) for r in results.episodes],
            results.lp, results.agents, results.extra["decisions"])


@pytest.fixture(scope="module")
def serial(self_model, tmp_path_factory):
    team = load_team(TEAMS / "small.toml")
    return _figures(run_experiment(team, _params(self_model), out=None, folder=tmp_path_factory.mktemp("serial")))


def test_two_jobs_reproduce_the_serial_run(serial, self_model, tmp_path):
    team = load_team(TEAMS / "small.toml")
    assert _figures(run_experiment(team, _params(self_model, jobs=2), out=None, folder=tmp_path)) == serial


def test_a_local_ray_cluster_reproduces_the_serial_run(serial, self_model, tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is the cluster extra: pip install 'protege[cluster]'")
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    except Exception as exc:  # a sandbox that forbids what Ray needs (shared memory, ports)
        pytest.skip(f"a local Ray instance cannot start here: {exc}")
    try:
        team = load_team(TEAMS / "small.toml")
        assert _figures(run_experiment(team, _params(self_model, cluster="local"), out=None, folder=tmp_path)) == serial
    finally:
        ray.shutdown()

"""The experiment: in-process episode runner, baselines, metrics, report."""

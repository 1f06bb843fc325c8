"""experiment: the experiment (floor 6, the top).

The protocol (watch, learn, play from the same seeded starts, in a launched team or in one process), the
baselines, the metrics and the report, registered as `protege experiment` through the ``protege.commands``
entry-point group. May import every floor below it.
"""

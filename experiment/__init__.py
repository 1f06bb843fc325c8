"""experiment: the experiment (floor 6, the top).

The protocol (watch, learn, play every agent from the same seeded starts; one table in one mode, launched or
in-process), split into parts (pure jobs) run serially, in ``--jobs`` processes or on a Ray cluster; the
baselines, the statistics, the combining into one report. Registered as `protege experiment` through the
``protege.commands`` entry-point group. May import every floor below it.
"""

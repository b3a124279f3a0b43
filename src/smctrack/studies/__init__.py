"""Studies over many runs: ``compare`` (controllers x trajectories, ranked) and ``sweep``
(Monte-Carlo over a scenario's ``[sweep.vary]`` distributions, streamed in chunks).

The top-level ``smctrack.compare(...)`` and ``smctrack.sweep(...)`` return their results as
DataFrames; these modules hold the machinery (``from smctrack.studies.sweep import SweepPlan,
run_sweep``).
"""

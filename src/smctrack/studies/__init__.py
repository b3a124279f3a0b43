"""Studies over many runs: ``compare`` (controllers x trajectories, ranked) and ``sweep``
(Monte-Carlo over a scenario's ``[sweep.vary]`` distributions, streamed in chunks), the paper's
reproduction (:mod:`.reproduce`, :mod:`.claims`, with the paper's data in :mod:`.paper`), and
the scenario schema they all read (:mod:`.scenario`, its ``[sweep]`` table in
:mod:`.distributions`, its one-line error messages in :mod:`.errors`).

The top-level ``smctrack.compare(...)`` and ``smctrack.sweep(...)`` return their results as
DataFrames; these modules hold the machinery (``from smctrack.studies.sweep import SweepPlan,
run_sweep``).
"""

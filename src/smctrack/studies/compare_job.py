"""The job of ``smctrack compare`` / ``st.compare``: check the memory and the draws before the
folder is touched, claim the output folder, and run the comparison once
(:func:`smctrack.studies.compare._compare_into`) or on K draws with intervals
(:func:`smctrack.studies.compare_draws.compare_draws`)."""

from __future__ import annotations

from ..output.outdir import claim, job_fingerprint
from .compare import Progress, _compare_into, check_compare_memory
from .compare_draws import check_draws, compare_draws
from .scenario import Scenario

__all__ = ["compare"]


def compare(
    scenario: Scenario,
    out_dir,
    progress: Progress | None = None,
    figures: bool = True,
    html: bool = True,
    overwrite: bool = False,
    draws: int = 1,
) -> dict:
    """Run the comparison and write compare.json, ranking.md/.csv (and ranking.parquet with
    pyarrow), figures and report.html.  ``draws`` > 1: on that many draws of [sweep.vary],
    with intervals (:mod:`smctrack.studies.compare_draws`; compare.json, ranking.md/.csv).

    ``out_dir`` is locked and checked as :func:`smctrack.output.outdir.output_folder` describes (a
    folder holding another job's files needs ``overwrite=True``).
    """
    check_compare_memory(scenario, figures)  # before the folder is touched
    if draws > 1:
        check_draws(scenario, draws)
    job = job_fingerprint("compare", scenario, figures=figures, html=html)
    if draws > 1:  # (draws = 1 keeps the fingerprint of before)
        job = job_fingerprint("compare", scenario, figures=figures, html=html, draws=draws)
    with claim(out_dir, "compare", job, overwrite=overwrite):
        if draws > 1:  # (common random numbers and intervals: studies/compare_draws.py)
            return compare_draws(scenario, out_dir, draws, progress, figures, html)
        return _compare_into(scenario, out_dir, progress, figures, html)

"""Running studies: all controllers of a scenario, and the paper reproduction with sensitivity."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from importlib import resources
from pathlib import Path
from typing import Any

from ..engine.metrics import compute_metrics
from ..engine.profiling import phase
from ..engine.result import Result
from ..engine.simulate import simulate
from ..output.io import atomic_write_json, atomic_write_text
from ..output.report import PaperTable
from .builtins import (
    BUILTIN_SCENARIOS,
    _scenario_dir,  # noqa: F401  (the package's scenario folder; tests read it from here)
    builtin_descriptions,
    builtin_path,
    builtin_scenario_text,
)
from .claims import REL_TOL, claims_markdown, evaluate_claims
from .paper import (
    BASELINES,
    PAPER_CONTROLLERS,
    PAPER_TABLE_I,
    PROPOSED,
    TABLE_I_COLUMNS,
    TABLE_I_ORDER,
)
from .scenario import Scenario, ScenarioError, load_scenario

__all__ = [
    "builtin_scenario",
    "builtin_scenario_text",
    "builtin_descriptions",
    "BUILTIN_SCENARIOS",
    "run_scenario",
    "write_run_outputs",
    "reproduce",
    "realism_claims",
    "check_reproducible",
    "REPRODUCE_CONTROLLERS",
    "SENSITIVITY_VARIANTS",
    "PAPER_TABLE_I",
]

#: the reproduction's sensitivity study: label -> changes applied to every controller/control
SENSITIVITY_VARIANTS: dict[str, dict[str, Any]] = {
    "h = 1 ms, sign (paper study)": {},
    "h = 0.1 ms, sign": {"control": {"period": 1e-4}},
    "h = 1 ms, sat, boundary layer 1.0": {"switching": "sat", "boundary_layer": 1.0},
}

Progress = Callable[[str], None]


#: why smctrack's ISV values are not the paper's (docs/results.md, "Table I")
ISV_NOTE = (
    "ISV: the paper's values ({lo:.3g}-{hi:.3g}) cannot be integral tau^2 dt of this plant in "
    "N^2 m^2 s: a torque of RMS T over the paper's 30 s task gives T^2 x 30 s, and the "
    "switching term "
    "Mbar0 kappa sign(s) alone makes tau_l chatter at about +-435 N m at 1 kHz "
    "(435^2 x 30 = 5.7e6).  The paper's ISV is evidently another normalisation, which it does "
    "not state: compare the controllers' order, not the values (docs/results.md)."
)
#: why NTSM and NFTSM agree (measured on the paper's task and the library's paths)
NTSM_NFTSM_NOTE = (
    "NTSM and NFTSM agree to within {rel:.1g} (relative) here: NFTSM's surface is NTSM's plus "
    "mu sig^gamma(eps1) (docs/model.md), and eps1, the integral of eps2 from eps1(0) = 0, stays "
    "small while eps2 chatters about 0.  On the paper's task |eps1| stays below about 3e-3, so "
    "with mu = 30, gamma = 2.1 the added term is below about 1.2e-4: the two surfaces differ by "
    "at most 2.4e-6 (|s| up to 3.4), sign(s) is the same at every sample, and the wheel torques "
    "differ by under 2e-3 N m; on each of the library's six paths every metric agrees within "
    "6e-6."
)


def _close_pair(metrics: dict, a: str, b: str) -> float | None:
    """The largest relative difference of ``a``'s and ``b``'s Table I values, or None."""
    if a not in metrics or b not in metrics:
        return None
    rel = []
    for c in TABLE_I_COLUMNS:
        x, y = metrics[a].get(c), metrics[b].get(c)
        if x is None or y is None or not max(abs(x), abs(y)) > 0:
            return None
        rel.append(abs(x - y) / max(abs(x), abs(y)))
    return max(rel)


def table_i_notes(metrics: dict) -> list[str]:
    """The notes under Table I: why the ISV values are not the paper's, and why NTSM and NFTSM
    agree where they agree to 4 digits (relative difference below 5e-5)."""
    isv = [row[c] for row in PAPER_TABLE_I.values() for c in TABLE_I_COLUMNS if "isv" in c]
    notes = [ISV_NOTE.format(lo=min(isv), hi=max(isv))]
    rel = _close_pair(metrics, "ntsm", "nftsm")
    if rel is not None and rel < 5e-5:
        notes.append(NTSM_NFTSM_NOTE.format(rel=max(rel, 1e-16)))
    return notes


def table_i(metrics: dict) -> PaperTable:
    """The paper's Table I (:data:`~smctrack.studies.paper.PAPER_TABLE_I`) to print beside
    ``metrics`` (controller label -> metric -> value), with :func:`table_i_notes`."""
    return PaperTable(
        title="Table I: quantitative analysis under uncertainties and external disturbances",
        rows=TABLE_I_ORDER,
        columns=TABLE_I_COLUMNS,
        headings=("IAE (u_d - u)", "IAE (w_d - w)", "ISV tau_l", "ISV tau_r"),
        printed=PAPER_TABLE_I,
        notes=tuple(table_i_notes(metrics)),
        tie_tol=REL_TOL,
    )


def builtin_scenario(name: str) -> Scenario:
    """A scenario shipped with the package, by name: ``paper`` (the paper's study),
    ``realistic`` (its task with motors, limits, noise and seven controllers), ``library``
    (the paper's controllers on every kind of path) or ``mujoco`` (the task on the MuJoCo
    plant, :mod:`smctrack.engine.simulate_mujoco`).  ``smctrack scenarios`` lists them and
    ``smctrack show NAME`` prints the file.

    Examples:
        >>> import smctrack as st
        >>> st.builtin_scenario("paper").control.period
        0.001
    """
    with resources.as_file(builtin_path(name)) as p:
        return load_scenario(p)


def resolve_scenario(name_or_path) -> Scenario:
    """A path to a TOML file, or the name of a built-in scenario."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return load_scenario(p)
    return builtin_scenario(str(name_or_path))


def run_scenario(
    scenario: Scenario, progress: Progress | None = None, only: list[str] | None = None
) -> dict[str, Result]:
    """Simulate every controller of ``scenario`` (or those labelled ``only``) on its
    ``[reference]``: label -> Result (the reference robot is sampled once for all).
    ``progress(message)`` sees each run start.

    Examples:
        >>> import smctrack as st
        >>> res = st.run_scenario(st.builtin_scenario("paper").with_changes(final_time=1.0))
        >>> sorted(res)
        ['nftsm', 'ntsm', 'tntsm']
    """
    from ..engine.memory import check_runs_memory

    check_runs_memory(scenario)  # every controller's run is kept (before the reference robot)
    setups = scenario.setups(only)
    ref = setups[0].reference_samples()
    results = {}
    for s in setups:
        if progress:
            progress(f"simulating {s.label} (h = {s.period:g} s, {ref.t.size - 1} steps)")
        r = simulate(s, reference=ref)
        results[r.label] = r  # the setup's label
    return results


def metrics_document(scenario: Scenario, results: dict[str, Result]) -> dict:
    return {
        "scenario": scenario.name,
        "period": scenario.control.period,
        "final_time": scenario.final_time,
        "controllers": {k: compute_metrics(r) for k, r in results.items()},
    }


def write_run_outputs(
    scenario: Scenario,
    results: dict[str, Result],
    out_dir,
    signals: bool = False,
    overwrite: bool = False,
) -> list[Path]:
    """metrics.json (+ optional per-controller signals .npz) for one scenario run.

    The saved signals carry the robot's nominal geometry in ``meta["robot"]`` (for ``animate``).
    ``out_dir`` is locked and checked as :func:`smctrack.output.outdir.output_folder` describes,
    unless the caller (``smctrack simulate``) holds it already.
    """
    from ..output.outdir import claim, job_fingerprint

    out_dir = Path(out_dir)
    with claim(
        out_dir,
        "simulate",
        job_fingerprint("simulate", scenario, signals=signals),
        overwrite=overwrite,
    ):
        written = [atomic_write_json(out_dir / "metrics.json", metrics_document(scenario, results))]
        if signals:
            robot = scenario.robot.model_dump()
            for label, r in results.items():
                r = replace(r, meta={**r.meta, "robot": robot})
                written.append(r.save(out_dir / f"signals_{label}.npz"))
    return written


def _variant(scenario: Scenario, changes: dict) -> Scenario:
    ctrl_changes = {k: v for k, v in changes.items() if k in ("switching", "boundary_layer")}
    other = {k: v for k, v in changes.items() if k not in ctrl_changes}
    if ctrl_changes:
        other["controllers"] = {
            lab: {**c.model_dump(), **ctrl_changes} for lab, c in scenario.controllers.items()
        }
    return scenario.with_changes(**other) if other else scenario


#: the controllers (labels) the paper study compares (:data:`.paper.PAPER_CONTROLLERS`)
REPRODUCE_CONTROLLERS = PAPER_CONTROLLERS


def check_reproducible(
    scenario: Scenario, sensitivity: bool = True, source: str | None = None, signals: bool = False
) -> None:
    """Raise :class:`~smctrack.ScenarioError` (one line per problem, ``SOURCE: field: message``)
    unless :func:`reproduce` can run ``scenario``: it needs the controllers ntsm, nftsm and
    tntsm and, with ``sensitivity``, every variant of :data:`SENSITIVITY_VARIANTS` must be a
    valid scenario too.  ``source`` names the scenario in the lines (default its name).  Then
    :class:`~smctrack.engine.memory.MemoryBudgetError` when its runs (``signals``: saved too) or a
    variant's exceed the memory budget.

    Examples:
        >>> import smctrack as st
        >>> st.check_reproducible(st.builtin_scenario("paper"))     # None: it can run
    """
    source = source or scenario.name
    missing = [c for c in REPRODUCE_CONTROLLERS if c not in scenario.controllers]
    if missing:
        raise ScenarioError(
            [
                f"{source}: controllers: reproduce needs tables ntsm, nftsm and "
                f"tntsm; missing {', '.join(sorted(missing))}"
            ]
        )
    if not sensitivity:
        _check_memory(scenario, sensitivity, signals)
        return
    lines = []
    for label, changes in SENSITIVITY_VARIANTS.items():
        try:
            _variant(scenario, changes)
        except ScenarioError as exc:
            lines += [
                f"{source}: {ln.removeprefix(f'{scenario.name} (changed): ')} (in the "
                f"sensitivity run '{label}'; use --no-sensitivity to skip it)"
                for ln in exc.lines
            ]
    if lines:
        raise ScenarioError(lines)
    _check_memory(scenario, sensitivity, signals)


def _check_memory(scenario: Scenario, sensitivity: bool, signals: bool) -> None:
    from ..engine.memory import check_runs_memory

    check_runs_memory(scenario, signals=signals, figures=True)
    if sensitivity:  # (h = 0.1 ms: ten times the samples)
        for changes in SENSITIVITY_VARIANTS.values():
            if changes:
                check_runs_memory(_variant(scenario, changes))


#: the realism pack's re-check of the claims: the scenario (its sensing and actuation chain) and
#: the plants it runs on (:func:`realism_claims`)
REALISM_SCENARIO = "robot-realistic"
REALISM_PLANTS = ("reduced", "mujoco")


def realism_claims(
    scenario: Scenario | None = None,
    plants: tuple[str, ...] = REALISM_PLANTS,
    progress: Progress | None = None,
) -> dict[str, list]:
    """The paper's claims re-checked with the realism pack: NTSM, NFTSM and T-NTSM of
    ``scenario`` (default the built-in ``robot-realistic``: the realistic drive behind a small
    robot's encoders, fused pose, one sample of delay, dead band and friction) on each of
    ``plants``; header ("with the realism pack, reduced" ...) -> :func:`evaluate_claims`'s
    claims, for :func:`~smctrack.studies.claims.claims_markdown`'s ``columns``."""
    sc = scenario or builtin_scenario(REALISM_SCENARIO)
    labels = [PROPOSED, *BASELINES]
    out = {}
    for plant in plants:
        v = sc.with_changes(plant={"kind": plant}) if plant != sc.plant.kind else sc

        def say(message: str, plant: str = plant) -> None:
            if progress:
                progress(f"{message}, with the realism pack on the {plant} plant")

        results = run_scenario(v, say, only=labels)
        out[f"with the realism pack, {plant}"] = evaluate_claims(
            results, v.disturbance.pulses, v.robot.d
        )
    return out


def reproduce(
    out_dir,
    scenario: Scenario | None = None,
    progress: Progress | None = None,
    sensitivity: bool = True,
    signals: bool = False,
    overwrite: bool = False,
    realism: bool = False,
) -> dict:
    """The paper study into ``out_dir``: metrics.json, Table I, Figs. 2-7, the claims with
    verdicts, the sensitivity section (unless ``sensitivity=False``) and report.html, as
    ``smctrack reproduce`` writes them.  ``scenario`` (default the built-in ``paper``) needs
    controllers ntsm, nftsm and tntsm, and valid sensitivity variants (:func:`check_reproducible`,
    checked before anything is written); ``signals`` also saves every run's signals (.npz).
    Returns a dict with ``metrics``, ``claims`` and the written ``files``.  ``realism``: the
    claims also re-checked with the realism pack on both plants (:func:`realism_claims`: columns
    of claims.md, ``"realism"`` in claims.json and in the result; needs the mujoco extra).

    ``out_dir`` is locked and checked as :func:`smctrack.output.outdir.output_folder` describes (a
    folder
    holding another job's files needs ``overwrite=True``); it is marked ``INCOMPLETE`` until the
    last file is written.

    Examples:
        >>> import smctrack as st
        >>> res = st.reproduce("out/reproduce")               # doctest: +SKIP
    """
    from ..output.outdir import claim, job_fingerprint

    scenario = scenario or builtin_scenario("paper")
    check_reproducible(scenario, sensitivity, signals=signals)  # before anything is written
    if realism:  # before anything is written
        from ..engine.simulate_mujoco import _mujoco

        try:
            _mujoco()
        except ImportError as exc:
            raise ValueError(f"realism: the claims on the MuJoCo plant need it: {exc}") from None
    extra: dict[str, Any] = {"realism": True} if realism else {}  # without: the job of before
    job = job_fingerprint("reproduce", scenario, sensitivity=sensitivity, signals=signals, **extra)
    with claim(out_dir, "reproduce", job, overwrite=overwrite) as out:
        res = _reproduce_into(Path(out_dir), scenario, progress, sensitivity, signals, realism)
        out.record(res["files"])  # figures are drawn by forked workers
    return res


def _reproduce_into(
    out_dir: Path,
    scenario: Scenario,
    progress: Progress | None,
    sensitivity: bool,
    signals: bool,
    realism: bool = False,
) -> dict:
    from ..output import plots, report

    pulses = scenario.disturbance.pulses
    true_d = scenario.robot.d
    results = run_scenario(scenario, progress)
    written = write_run_outputs(scenario, results, out_dir, signals=signals)
    claims = evaluate_claims(results, pulses, true_d)
    columns = realism_claims(progress=progress) if realism else {}
    doc: dict[str, Any] = {"claims": claims, **({"realism": columns} if realism else {})}
    written.append(atomic_write_json(out_dir / "claims.json", doc))
    text = claims_markdown(claims, columns=columns)
    written.append(atomic_write_text(out_dir / "claims.md", text))
    metrics = metrics_document(scenario, results)["controllers"]
    table = table_i(metrics)
    written.append(atomic_write_text(out_dir / "table.md", report.table_i_markdown(metrics, table)))
    if progress:
        progress("drawing figures")
    figures = plots.start_paper_figures(results, out_dir, pulses)  # drawn while we go on
    del results

    sens = {}
    if sensitivity:
        for label, changes in SENSITIVITY_VARIANTS.items():
            if not changes:
                sens[label] = {"metrics": metrics, "claims": claims}
                continue
            v = _variant(scenario, changes)
            res = run_scenario(v, progress)
            sens[label] = {
                "metrics": {k: compute_metrics(r) for k, r in res.items()},
                "claims": evaluate_claims(res, pulses, true_d),
            }
            del res
        written.append(atomic_write_json(out_dir / "sensitivity.json", sens))
    with phase("figures"):  # (waiting for the workers that draw them)
        written += figures()  # the report embeds them
    written.append(
        atomic_write_text(
            out_dir / "report.md", report.study_markdown(scenario, metrics, claims, sens, table)
        )
    )
    written.append(
        atomic_write_text(
            out_dir / "report.html",
            report.study_html(scenario, metrics, claims, sens, out_dir, table),
        )
    )
    return {
        "metrics": metrics,
        "claims": claims,
        **({"realism": columns} if realism else {}),
        "sensitivity": sens,
        "files": [str(p) for p in written],
    }

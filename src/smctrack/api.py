"""Studies from Python, returning pandas DataFrames: :func:`compare` and :func:`sweep`.

Both take a :class:`~smctrack.Scenario`, a TOML file or a built-in name.  Without ``out`` nothing
is written anywhere (a sweep streams its chunks through a temporary folder that is removed
before it returns); with ``out`` the folder gets exactly what ``smctrack compare`` /
``smctrack sweep`` write.  Both need the ``pandas`` extra.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .engine.metrics import METRIC_KEYS
from .studies.scenario import Scenario

__all__ = [
    "CompareResult",
    "SweepResult",
    "TuneResult",
    "compare",
    "sweep",
    "tune",
    "identify",
    "excite",
]


def _pandas():
    try:
        import pandas as pd
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "smctrack.compare and smctrack.sweep return pandas DataFrames: "
            "pip install 'smctrack[pandas]'"
        ) from exc
    return pd


def _scenario(scenario) -> Scenario:
    from .studies.reproduce import resolve_scenario

    return scenario if isinstance(scenario, Scenario) else resolve_scenario(scenario)


@dataclass(frozen=True)
class CompareResult:
    """What :func:`compare` returns.

    ``frame``: one row per (trajectory, controller): ``status``, ``t_stop`` [s], every metric
    of :data:`~smctrack.METRIC_KEYS` (units as in :mod:`smctrack.engine.metrics`),
    ``rank_METRIC`` for each ranked metric, ``trajectory_score`` (mean rank on that trajectory) and
    ``trajectory_rank``; with ``[compare.conditions]`` one row per (trajectory, condition,
    controller), a ``condition`` column after ``trajectory`` and the case's scores in
    ``trajectory_score``/``_rank``.  ``ranking``: one row per controller, best first, indexed by
    controller: ``score`` (mean rank over trajectories x metrics, lower is better), ``rank``
    and ``diverged`` (number of diverged runs).  ``out``: the folder written, or None.
    """

    frame: object
    ranking: object
    out: Path | None = None

    def __repr__(self) -> str:
        r: Any = self.ranking
        f: Any = self.frame
        cases = len(f) // max(len(r), 1) if len(r) else 0
        best = f"; best {r.index[0]} (score {r['score'].iloc[0]:.2f})" if len(r) else ""
        where = f", out={str(self.out)!r}" if self.out is not None else ""
        return (
            f"<CompareResult: {len(r)} controllers x {cases} case{'s' if cases != 1 else ''}, "
            f"{int(r['diverged'].sum()) if len(r) else 0} diverged runs{best}{where}>"
        )

    def _repr_html_(self) -> str:
        import html

        r: Any = self.ranking
        return (
            f"<p>{html.escape(repr(self))}<br>score: mean rank over cases x metrics, lower is "
            f"better</p>{r.to_html()}"
        )

    def plot(self, fig=None):
        """A matplotlib Figure of :attr:`ranking`: one bar per controller, lower is better
        (``fig``: draw into this Figure)."""
        from .output.plots import ranking_figure

        return ranking_figure(self.ranking, fig)


@dataclass(frozen=True)
class SweepResult:
    """What :func:`sweep` returns.

    ``frame``: one row per (run, controller), as ``runs.csv``: ``run``, ``controller``, the
    drawn value of every ``[sweep.vary]`` path, every metric, ``status`` and ``t_stop`` [s].
    ``summary``: one row per (controller, metric) with ``mean``, ``p5``, ``p50``, ``p95``.
    ``out``: the folder written, or None.
    """

    frame: object
    summary: object
    out: Path | None = None

    def __repr__(self) -> str:
        f: Any = self.frame
        ctrls = list(dict.fromkeys(f["controller"])) if len(f) else []
        runs = len(f) // max(len(ctrls), 1)
        diverged = int((f["status"] == "diverged").sum()) if len(f) else 0
        where = f", out={str(self.out)!r}" if self.out is not None else ""
        return (
            f"<SweepResult: {runs} runs x {len(ctrls)} controllers "
            f"({', '.join(map(str, ctrls))}), {diverged} diverged{where}>"
        )

    def _repr_html_(self) -> str:
        import html

        s: Any = self.summary
        table = s.pivot(index="metric", columns="controller", values="p50")
        return (
            f"<p>{html.escape(repr(self))}<br>median (p50) of each metric over the runs</p>"
            f"{table.to_html()}"
        )

    def plot(self, metric: str = "rms_position_error", fig=None):
        """A matplotlib Figure of ``metric``'s distribution per controller over the runs
        (``fig``: draw into this Figure)."""
        from .output.plots import metric_distribution_figure

        if metric not in METRIC_KEYS:
            raise ValueError(f"metric: must be one of {', '.join(METRIC_KEYS)}, got {metric!r}")
        return metric_distribution_figure(self.frame, metric, fig)


def compare(
    scenario, out=None, figures: bool | None = None, progress: Callable[[str], None] | None = None
) -> CompareResult:
    """Run the scenario's ``[compare]`` table (controllers x trajectories) and rank it.

    ``out``: also write the folder of ``smctrack compare`` there (``figures`` default True
    with ``out``; without ``out`` nothing is written).  ``progress(message)`` sees each step.

    Examples:
        >>> import smctrack as st
        >>> res = st.compare("library")                       # doctest: +SKIP
        >>> res.ranking                                       # doctest: +SKIP
        >>> res.frame.pivot(index="trajectory", columns="controller",
        ...                 values="rms_position_error")      # doctest: +SKIP
    """
    from .studies.compare import case_key, compare_plan, rank_table, run_compare
    from .studies.compare_job import compare as write_compare

    pd = _pandas()
    sc = _scenario(scenario)
    plan = compare_plan(sc)
    if out is not None:
        out = Path(out)
        res = write_compare(
            sc, out, progress=progress, figures=True if figures is None else figures
        )
        metrics, ranking = res["metrics"], res["ranking"]
    else:
        metrics = run_compare(sc, progress)
        groups = {c: [case_key(t, c) for t in ts] for c, ts in plan.conditions.items()}
        ranking = rank_table(
            metrics, plan.rank_metrics, plan.tie_tolerance, conditions=groups or None
        )
    cases = plan.cases
    rows = []
    for traj, per in metrics.items():
        path, cond = cases[traj]
        where = {"trajectory": path} | ({"condition": cond} if plan.conditions else {})
        for ctrl in ranking["order"]:
            if ctrl not in per:
                continue
            m = per[ctrl]
            rows.append(
                {
                    **where,
                    "controller": ctrl,
                    "status": m.get("status"),
                    "t_stop": m.get("t_stop"),
                    **{k: m.get(k) for k in METRIC_KEYS},
                    **{f"rank_{k}": ranking["ranks"][traj][ctrl][k] for k in ranking["keys"]},
                    "trajectory_score": ranking["trajectory_score"][traj][ctrl],
                    "trajectory_rank": ranking["trajectory_rank"][traj][ctrl],
                }
            )
    overall = pd.DataFrame(
        {
            "score": [ranking["score"][c] for c in ranking["order"]],
            "rank": [ranking["rank"][c] for c in ranking["order"]],
            "diverged": [ranking["diverged"][c] for c in ranking["order"]],
        },
        index=pd.Index(ranking["order"], name="controller"),
    )
    return CompareResult(frame=pd.DataFrame(rows), ranking=overall, out=out)


def sweep(
    scenario,
    runs: int | None = None,
    seed: int | None = None,
    out=None,
    chunk_size: int = 256,
    figures: bool | None = None,
    resume: bool = False,
    scheduler=None,
    progress: Callable[[int, int], None] | None = None,
    precision: str | None = None,
) -> SweepResult:
    """Monte-Carlo sweep over the scenario's ``[sweep.vary]`` table.

    ``runs`` / ``seed`` default to the scenario's ``[sweep]`` values; run i depends on
    (seed, i) only.  ``out``: also keep the folder of ``smctrack sweep`` there (``figures``
    default True with ``out``; ``resume`` keeps its finished chunks); without ``out`` the
    chunks go through a temporary folder that is removed before returning.  ``scheduler``: a
    Dask distributed address or client.  ``progress(done_runs, total_runs)`` after each chunk.
    ``precision``: the batch kernel, "exact" or "fast" (default: the scenario's
    ``sweep.precision``, docs/scenario-format.md).

    Examples:
        >>> import smctrack as st
        >>> res = st.sweep("paper", runs=32, seed=1)          # doctest: +SKIP
        >>> res.frame.groupby("controller")["rms_position_error"].describe()  # doctest: +SKIP
    """
    from .studies.sweep import SweepPlan, read_rows, run_sweep, worst_run_results

    pd = _pandas()
    sc = _scenario(scenario)
    if precision is not None and sc.sweep is not None:
        sc = sc.with_changes(sweep={"precision": None if precision == "exact" else precision})
    plan = SweepPlan.from_scenario(sc, runs=runs, seed=seed, chunk_size=chunk_size)

    def run_into(folder: Path):
        summary = run_sweep(plan, folder, resume=resume, scheduler=scheduler, progress=progress)
        return summary, read_rows(folder / "runs.csv")

    if out is None:
        with tempfile.TemporaryDirectory(prefix="smctrack-sweep-") as tmp:
            summary, rows = run_into(Path(tmp))
    else:
        out = Path(out)
        summary, rows = run_into(out)
        if figures is None or figures:
            from .output.plots import sweep_figures
            from .studies.sweep import SweepColumns

            columns = SweepColumns.from_rows(rows)
            sweep_figures(columns, worst_run_results(plan, summary["worst"]), out)
    stats = [
        {"controller": label, "metric": k, **(entry[k] or {})}
        for label, entry in summary["controllers"].items()
        for k in METRIC_KEYS
    ]
    table = pd.DataFrame(stats, columns=["controller", "metric", "mean", "p5", "p50", "p95"])
    return SweepResult(frame=pd.DataFrame(rows), summary=table, out=out)


@dataclass(frozen=True)
class TuneResult:
    """What :func:`tune` returns: the tuned ``scenario`` (best.toml), the ``trials`` of each
    controller (one DataFrame, column ``controller``), the summary document (``doc``, as
    ``tune.json``) and the folder (``out``, None when nothing was kept)."""

    scenario: Scenario
    trials: object
    doc: dict
    out: Path | None

    def __repr__(self) -> str:
        t: Any = self.trials
        labels = list(dict.fromkeys(t["controller"])) if len(t) else []
        where = f", out={str(self.out)!r}" if self.out is not None else ""
        return f"<TuneResult: {', '.join(map(str, labels))}; {len(t)} trials{where}>"


def tune(
    scenario,
    controller: str | list[str] | None = None,
    trials: int = 100,
    out=None,
    *,
    draws: int | None = None,
    seed: int | None = None,
    sampler: str = "tpe",
    storage: str | None = None,
    resume: bool = False,
    workers: int = 1,
    all: bool = False,  # noqa: A002 - the CLI's --all
    figures: bool | None = None,
    overwrite: bool = False,
    precision: str | None = None,
    kinematic: str | None = None,
) -> TuneResult:
    """Tune the gains of ``controller`` (a label or several; ``all=True``: every controller,
    then ``compare`` on the tuned gains) as ``smctrack tune`` does (docs/tuning.md).

    Without ``out`` the study goes through a temporary folder removed before returning
    (``figures`` default: only with ``out``).  ``precision``: the batch kernel, "exact" or
    "fast" (default: the scenario's ``tune.precision``); ``kinematic``: "fixed", "shared" or
    "joint" (default: the scenario's ``tune.kinematic``, else "fixed").  Needs the ``tune`` and
    ``pandas`` extras.

    Examples:
        >>> import smctrack as st
        >>> res = st.tune("paper", "tntsm", trials=50, draws=16)   # doctest: +SKIP
        >>> res.scenario.controllers["tntsm"]                        # doctest: +SKIP
    """
    from .studies.scenario import load_scenario
    from .studies.tune import ALL_AND_CONTROLLER, TuneOptions, run_tune, tunable_labels

    if all and controller:
        raise ValueError(ALL_AND_CONTROLLER)
    pd = _pandas()
    sc = _scenario(scenario)
    if precision is not None:
        sc = sc.with_changes(tune={"precision": None if precision == "exact" else precision})
    if kinematic is not None:
        sc = sc.with_changes(tune={"kinematic": None if kinematic == "fixed" else kinematic})
    if all:
        labels = tunable_labels(sc)
    elif controller is None:
        raise ValueError("controller: name the controller to tune (or all=True)")
    else:
        labels = [controller] if isinstance(controller, str) else list(controller)
    if out is not None and figures is None:
        figures = True
    options = TuneOptions(
        labels,
        trials=trials,
        draws=draws,
        seed=seed,
        sampler=sampler,
        storage=storage,
        resume=resume,
        workers=workers,
        overwrite=overwrite,
        figures=bool(figures),
        compare=all,
    )

    def run_into(folder: Path):
        doc = run_tune(sc, folder, options)
        subs = {lab: folder if len(labels) == 1 else folder / lab for lab in labels}
        frame = pd.concat(
            [pd.read_csv(subs[lab] / "trials.csv").assign(controller=lab) for lab in labels],
            ignore_index=True,
        )
        return doc, frame, load_scenario(folder / "best.toml")

    if out is None:
        with tempfile.TemporaryDirectory(prefix="smctrack-tune-") as tmp:
            doc, frame, best = run_into(Path(tmp) / "tune")
        return TuneResult(best, frame, doc, None)
    doc, frame, best = run_into(Path(out))
    return TuneResult(best, frame, doc, Path(out))


def identify(
    log,
    out=None,
    robot=None,
    holdout: float = 0.2,
    segment: float = 2.0,
    figures: bool = True,
    overwrite: bool = False,
):
    """Identify the reduced model's base parameters (mbar, Ibar, m_c d) from the log file
    ``log`` as ``smctrack identify`` does (docs/identify.md): returns an
    :class:`~smctrack.studies.identify.Identification` (``.theta``, ``.se``, ``.cov``,
    ``.interval()``, ``.robot``, ``.holdout``, ``.document()``).  With ``out`` the folder gets
    robot.toml, identify.md, identify.json and the figures.  ``robot``: the geometry (b, r, d)
    and prior, a :class:`~smctrack.RobotParams`, a robot.toml, a scenario file or a built-in
    name (default: the standard robot).

    Examples:
        >>> import smctrack as st
        >>> ident = st.identify("log.csv", robot="paper")       # doctest: +SKIP
        >>> ident.theta, ident.se                              # doctest: +SKIP
    """
    from .studies.identify import identify as run

    return run(log, out, robot, holdout, segment, figures, overwrite)


def excite(
    scenario="paper",
    out=None,
    simulate: bool = False,
    figures: bool = True,
    overwrite: bool = False,
    **limits,
):
    """Design a persistently exciting torque profile on ``scenario``'s nominal robot as
    ``smctrack excite`` does; ``limits``: the fields of
    :class:`~smctrack.studies.excite.ExciteSpec` (duration, torque_limit, speed_limit,
    turn_limit, space, period, bandwidth, fade, noise, seed, segment; the sample time is the
    scenario's control period).  ``simulate``: also play it on the scenario's true plant and
    write log.csv (with ``out``).  Returns (Excitation, excite.json's content).

    Examples:
        >>> import smctrack as st
        >>> exc, doc = st.excite("paper", duration=20.0)       # doctest: +SKIP
        >>> doc["expected"]["parameters"]["mbar"]["se"]        # doctest: +SKIP
    """
    from .studies.excite import ExciteSpec, run_excite

    sc = _scenario(scenario)
    limits.setdefault("sample", sc.control.period)
    if sc.control.torque_limit is not None:
        limits.setdefault("torque_limit", sc.control.torque_limit)
    return run_excite(ExciteSpec(**limits), sc, out, simulate, figures, overwrite)


def validate(
    scenario,
    controller: str | list[str] | None = None,
    out=None,
    draws: int | None = None,
    seed: int | None = None,
    threshold: float = 0.2,
    mujoco: bool | None = None,
    overwrite: bool = False,
) -> dict:
    """The robustness checks of ``smctrack validate`` (docs/tuning.md): the scenario's gains of
    each ``controller`` (default all) re-run on ``draws`` draws of ``[sweep.vary]`` with the
    control period +-20 %, ten times the substeps, measurement noise and the MuJoCo plant
    (``mujoco``: default when installed); a metric whose mean moves by more than ``threshold``
    is flagged fragile.  Returns validation.json's document; with ``out`` also writes
    validation.md and validation.json there.

    Examples:
        >>> import smctrack as st
        >>> doc = st.validate("paper", "tntsm", draws=4)            # doctest: +SKIP
        >>> doc["controllers"]["tntsm"]["fragile"]                  # doctest: +SKIP
    """
    from .studies.robustness import validate as run

    sc = _scenario(scenario)
    if controller is not None:
        labels = [controller] if isinstance(controller, str) else list(controller)
        labels = [sc.controller_label(c, "controller") for c in labels]
    else:
        labels = None
    return run(sc, out, labels, draws, seed, threshold, mujoco, overwrite)

"""Controllers x trajectories on the same plant, disturbances and seeds, ranked metric by metric.

What runs is the scenario's ``[compare]`` table (see ``docs/scenario-format.md``): every selected
controller on every selected trajectory, each run built from the scenario's own settings with only
the reference (and, for ``initial = "relative"``, the start pose) replaced.

Ranking (:func:`rank_table`), lower is better for every metric of :data:`METRIC_KEYS`:

* per trajectory and metric, the controllers are ranked 1..n by value; values tied within the
  relative tolerance ``tie_tolerance`` (default 1 %, as the claims) of the best value of their
  group share the mean of their places (fractional ranking: 1, 2.5, 2.5, 4);
* runs that diverged have no metrics and take the last places (sharing them); a metric that is
  n/a for a run that finished (None or NaN) gives that run no rank for it;
* a controller's score on a trajectory is its mean rank over ``rank_metrics``; its overall score is
  its mean rank over all (trajectory, metric) pairs; the overall rank orders the scores (ties: fewer
  diverged runs first, then equal rank);
* an ideal bound (a registry entry with ``ideal_bound``, the kinematic-only baseline) is no
  realisable controller: it is run and reported as a reference row (a reference line in the bar
  charts) but takes no place in the ranking.

Simulation is here, figures in :mod:`smctrack.output.plots`, tables and HTML in
:mod:`smctrack.output.report`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..metrics import METRIC_KEYS, REPORTED_KEYS, compute_metrics
from ..model.reference import Curve, start_heading
from ..output.io import atomic_write_json, atomic_write_text
from ..profiling import phase
from ..result import Result
from ..simulate import Setup, simulate
from .claims import REL_TOL
from .scenario import OWN_REFERENCE, ReferenceParams, Scenario, check_name

__all__ = [
    "ComparePlan",
    "compare_plan",
    "start_state",
    "on_curve",
    "single_setup",
    "run_compare",
    "rank_table",
    "ranking_csv",
    "compare",
    "COMPARE_FILES",
]

Progress = Callable[[str], None]

#: the files :func:`compare` writes besides the figures
COMPARE_FILES = ("compare.json", "ranking.md", "ranking.csv", "report.html")
#: written besides them when pyarrow is installed (smctrack.output.tables)
COMPARE_PARQUET = "ranking.parquet"


@dataclass(frozen=True)
class ComparePlan:
    """The resolved ``[compare]`` table: what to run and how to rank it."""

    controllers: tuple[str, ...]
    trajectories: dict[str, ReferenceParams]
    initial: str
    rank_metrics: tuple[str, ...]
    tie_tolerance: float = REL_TOL
    references: tuple[str, ...] = ()  # labels of ideal bounds: reported, not ranked


def compare_plan(scenario: Scenario) -> ComparePlan:
    """Controllers and trajectories of ``scenario``'s ``[compare]`` table, with the defaults."""
    from ..control.smc import CONTROLLERS

    c = scenario.compare
    names = c.trajectories if c and c.trajectories else (OWN_REFERENCE, *scenario.trajectories)
    curves = {
        n: scenario.reference if n == OWN_REFERENCE else scenario.trajectories[n] for n in names
    }
    controllers = tuple(c.controllers if c and c.controllers else scenario.controllers)
    return ComparePlan(
        controllers=controllers,
        trajectories=curves,
        initial=c.initial if c else "relative",
        rank_metrics=tuple(c.rank_metrics if c else METRIC_KEYS),
        tie_tolerance=c.tie_tolerance if c else REL_TOL,
        references=tuple(
            lab for lab in controllers if CONTROLLERS[scenario.controllers[lab].kind].ideal_bound
        ),
    )


def start_state(
    scenario: Scenario, curve: Curve, initial: str = "relative", t0: float = 0.0
) -> tuple[float, ...]:
    """The plant's start state for a run on ``curve``.

    ``absolute``: the scenario's ``[initial]`` as it stands.  ``relative``: the pose that has the
    same tracking error (position offset in the reference robot's frame, heading offset) with
    respect to the start of ``curve`` as ``[initial]`` has with respect to the start of the
    scenario's ``[reference]``; u and w unchanged.  On the scenario's own reference both agree.
    """
    x, y, phi, u, w = scenario.initial.as_tuple()
    if initial == "absolute":
        return (x, y, phi, u, w)
    own = scenario.reference
    p0, h0 = own.position(np.array([t0]))[0], start_heading(own, t0)
    c, s = math.cos(h0), math.sin(h0)
    ex, ey = c * (x - p0[0]) + s * (y - p0[1]), -s * (x - p0[0]) + c * (y - p0[1])
    q0, g0 = curve.position(np.array([t0]))[0], start_heading(curve, t0)
    c, s = math.cos(g0), math.sin(g0)
    return (
        float(q0[0] + c * ex - s * ey),
        float(q0[1] + s * ex + c * ey),
        float(phi - h0 + g0),
        u,
        w,
    )


def on_curve(scenario: Scenario, setup: Setup, curve: Curve, initial: str) -> Setup:
    """``setup`` run on ``curve`` instead of its reference, from :func:`start_state` (mode
    ``initial``): how compare runs each controller on each trajectory."""
    return replace(setup, reference=curve, initial=start_state(scenario, curve, initial, setup.t0))


def single_setup(
    scenario: Scenario, controller: str | None = None, trajectory: str | None = None
) -> Setup:
    """The Setup of one controller of ``scenario`` (by label; default the first) on its
    ``[reference]``, or on ``[trajectories.NAME]`` started as compare starts it
    (``smctrack animate``).  ``ValueError`` naming an unknown controller or trajectory."""
    label = controller or next(iter(scenario.controllers))
    if label not in scenario.controllers:
        raise ValueError(
            f"controller: '{label}' is not in the scenario "
            f"(known: {', '.join(scenario.controllers)})"
        )
    setup = scenario.setups([label])[0]
    if trajectory is None:
        return setup
    if trajectory not in scenario.trajectories:
        raise ValueError(
            f"trajectory: '{trajectory}' is not in the scenario's "
            f"[trajectories] (known: {', '.join(scenario.trajectories) or 'none'})"
        )
    curve = scenario.trajectories[trajectory]
    return on_curve(scenario, setup, curve, compare_plan(scenario).initial)


def run_compare(
    scenario: Scenario,
    progress: Progress | None = None,
    on_results: Callable[[str, dict[str, Result]], None] | None = None,
) -> dict[str, dict[str, dict]]:
    """Simulate the plan; returns metrics[trajectory][controller] (:func:`compute_metrics`).

    Every reference robot is sampled before the first simulation, so a bad path fails fast.
    ``on_results(trajectory, {controller: Result})`` sees each trajectory's runs (e.g. to draw
    them) before they are released.
    """
    plan = compare_plan(scenario)
    base = scenario.setups(list(plan.controllers))
    runs = {}
    for name, curve in plan.trajectories.items():
        if progress:
            progress(f"reference robot for trajectory {name}")
        setups = [on_curve(scenario, s, curve, plan.initial) for s in base]
        try:
            with phase("reference"):
                ref = setups[0].reference_samples()
        except ValueError as exc:
            where = "reference" if name == OWN_REFERENCE else f"trajectories.{name}"
            raise ValueError(f"{where}: {exc}") from None
        runs[name] = (setups, ref)
    table: dict[str, dict[str, dict]] = {}
    for name, (setups, ref) in runs.items():
        results = {}
        for s in setups:
            if progress:
                progress(
                    f"simulating {s.label} on {name} (h = {s.period:g} s, {ref.t.size - 1} steps)"
                )
            r = simulate(s, reference=ref)
            results[r.label] = r  # the setup's label
        with phase("metrics"):
            table[name] = {lab: compute_metrics(r) for lab, r in results.items()}
        if on_results:
            with phase("figures"):
                on_results(name, results)
        del results
    return table


def _failed(m: Mapping) -> bool:
    return m.get("status") == "diverged" or all(m.get(k) is None for k in METRIC_KEYS)


def _value(m: Mapping, key: str) -> float | None:
    v = m.get(key)
    return None if v is None or not math.isfinite(v) else float(v)


def _fractional_ranks(values: dict[str, float | None], failed: set[str], tol: float = 0.0) -> dict:
    """Ranks 1..n of ``values`` (ascending; a value within ``tol`` (relative) of the smallest of
    its group ties with it and the group shares the mean place), failed runs last."""
    ok = sorted((v, k) for k, v in values.items() if k not in failed and v is not None)
    ranks: dict[str, float | None] = {k: None for k in values}
    i = 0
    while i < len(ok):
        j = i
        while j + 1 < len(ok) and ok[j + 1][0] <= ok[i][0] + tol * abs(ok[i][0]):
            j += 1
        for _, k in ok[i : j + 1]:
            ranks[k] = (i + j) / 2 + 1
        i = j + 1
    bad = [k for k in values if k in failed]
    for k in bad:
        ranks[k] = len(ok) + (len(bad) + 1) / 2
    return ranks


def _competition(scores: dict[str, tuple]) -> dict[str, int]:
    """1 + the number of entries with a strictly better (lower) score; None scores last."""
    key = {k: (math.inf if s[0] is None else round(s[0], 9), *s[1:]) for k, s in scores.items()}
    return {k: 1 + sum(1 for o in key.values() if o < key[k]) for k in key}


def _mean(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def rank_table(
    metrics: Mapping[str, Mapping[str, Mapping]],
    keys: tuple[str, ...] = METRIC_KEYS,
    tie_tolerance: float = REL_TOL,
    references: tuple[str, ...] = (),
) -> dict:
    """Ranks of metrics[trajectory][controller] (module docstring has the definition).

    Returns ``ranks[traj][ctrl][key]``, ``trajectory_score[traj][ctrl]`` (mean rank),
    ``trajectory_rank[traj][ctrl]``, ``score[ctrl]`` (overall mean rank), ``rank[ctrl]``,
    ``diverged[ctrl]`` (number of diverged runs), ``order`` (controllers, best first) and
    ``references``: the controllers of ``references`` found in ``metrics``, left out of all the
    rest (ideal bounds, reported beside the ranking).
    """
    ranks, tscore, trank = {}, {}, {}
    ctrls: list[str] = []
    refs = [c for c in dict.fromkeys(c for row in metrics.values() for c in row) if c in references]
    for traj, row in metrics.items():
        row = {c: m for c, m in row.items() if c not in refs}
        ctrls += [c for c in row if c not in ctrls]
        failed = {c for c, m in row.items() if _failed(m)}
        per: dict[str, dict[str, float]] = {c: {} for c in row}
        for key in keys:
            for c, r in _fractional_ranks(
                {c: _value(m, key) for c, m in row.items()}, failed, tie_tolerance
            ).items():
                per[c][key] = r
        ranks[traj] = per
        tscore[traj] = {c: _mean(per[c].values()) for c in row}
        trank[traj] = _competition({c: (tscore[traj][c], int(c in failed)) for c in row})
    diverged = {
        c: sum(1 for row in metrics.values() if c in row and _failed(row[c])) for c in ctrls
    }
    score = {
        c: _mean(r for traj in ranks.values() if c in traj for r in traj[c].values()) for c in ctrls
    }
    rank = _competition({c: (score[c], diverged[c]) for c in ctrls})
    order = sorted(ctrls, key=lambda c: (rank[c], ctrls.index(c)))
    return {
        "keys": list(keys),
        "tie_tolerance": tie_tolerance,
        "ranks": ranks,
        "trajectory_score": tscore,
        "trajectory_rank": trank,
        "score": score,
        "rank": rank,
        "diverged": diverged,
        "order": order,
        "references": refs,
    }


def ranking_csv(
    metrics: Mapping[str, Mapping[str, Mapping]],
    ranking: dict,
    kinds: Mapping[str, str] | None = None,
) -> str:
    """One row per (trajectory, controller): role (``ranked`` or ``ideal bound``), status, every
    metric, its rank, the scores (empty for an ideal bound)."""
    kinds = kinds or {}
    keys = ranking["keys"]
    head = (
        ["trajectory", "trajectory_kind", "controller", "role", "status", "t_stop"]
        + list(REPORTED_KEYS)
        + [f"rank_{k}" for k in keys]
        + ["trajectory_score", "trajectory_rank", "overall_score", "overall_rank"]
    )

    def cell(v):
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:.10g}"
        return str(v)

    lines = [",".join(head)]
    for traj, row in metrics.items():
        for c in [*ranking["order"], *ranking.get("references", ())]:
            if c not in row:
                continue
            m = row[c]
            ranked = c in ranking["rank"]
            vals = (
                [
                    traj,
                    kinds.get(traj, ""),
                    c,
                    "ranked" if ranked else "ideal bound",
                    m.get("status"),
                    m.get("t_stop"),
                ]
                + [m.get(k) for k in REPORTED_KEYS]
                + (
                    [ranking["ranks"][traj][c][k] for k in keys]
                    + [
                        ranking["trajectory_score"][traj][c],
                        ranking["trajectory_rank"][traj][c],
                        ranking["score"][c],
                        ranking["rank"][c],
                    ]
                    if ranked
                    else [None] * (len(keys) + 4)
                )
            )
            lines.append(",".join(_csv_quote(cell(v)) for v in vals))
    return "\n".join(lines) + "\n"


def _csv_quote(s: str) -> str:
    return f'"{s.replace(chr(34), chr(34) * 2)}"' if any(ch in s for ch in ',"\n') else s


def slug(name: str) -> str:
    """A trajectory name as a file name: names are file-safe once validated
    (:func:`~smctrack.studies.scenario.check_name`), so this is the name itself, or ValueError."""
    return check_name(name)


def compare(
    scenario: Scenario,
    out_dir,
    progress: Progress | None = None,
    figures: bool = True,
    html: bool = True,
    overwrite: bool = False,
) -> dict:
    """Run the comparison and write compare.json, ranking.md/.csv (and ranking.parquet with
    pyarrow), figures and report.html.

    ``out_dir`` is locked and checked as :func:`smctrack.output.outdir.output_folder` describes (a
    folder holding another job's files needs ``overwrite=True``).
    """
    from ..output.outdir import claim, job_fingerprint

    job = job_fingerprint("compare", scenario, figures=figures, html=html)
    with claim(out_dir, "compare", job, overwrite=overwrite):
        return _compare_into(scenario, out_dir, progress, figures, html)


def _compare_into(
    scenario: Scenario, out_dir, progress: Progress | None, figures: bool, html: bool
) -> dict:
    from ..output import report, tables

    out_dir = Path(out_dir)
    plan = compare_plan(scenario)
    path_figs: dict[str, Path] = {}
    colors = None
    draw: Callable[[str, dict[str, Result]], None] | None = None
    if figures:
        from ..output import plots

        colors = plots.palette(plan.controllers)

        def draw_paths(name: str, results: dict[str, Result]) -> None:
            path_figs[name] = plots.compare_path_figure(
                results,
                out_dir / f"paths_{slug(name)}.png",
                f"{name} ({plan.trajectories[name].kind})",
                colors,
            )

        draw = draw_paths
    metrics = run_compare(scenario, progress, on_results=draw)
    ranking = rank_table(metrics, plan.rank_metrics, plan.tie_tolerance, plan.references)
    kinds = {n: c.kind for n, c in plan.trajectories.items()}
    doc = {
        "scenario": scenario.name,
        "period": scenario.control.period,
        "final_time": scenario.final_time,
        "initial": plan.initial,
        "trajectories": {n: c.model_dump(mode="json") for n, c in plan.trajectories.items()},
        "controllers": {
            lab: scenario.controllers[lab].model_dump(mode="json") for lab in plan.controllers
        },
        "metrics": metrics,
        "ranking": ranking,
    }
    with phase("writing"):
        written = [
            atomic_write_json(out_dir / "compare.json", doc),
            atomic_write_text(out_dir / "ranking.md", report.compare_markdown(doc)),
            atomic_write_text(out_dir / "ranking.csv", ranking_csv(metrics, ranking, kinds)),
        ]
        written += [
            p
            for p in [tables.csv_to_parquet(out_dir / "ranking.csv", out_dir / "ranking.parquet")]
            if p
        ]
    written += list(path_figs.values())
    bar_figs: dict[str, Path] = {}
    if figures:
        if progress:
            progress("drawing figures")
        with phase("figures"):
            bar_figs = plots.compare_bar_figures(
                metrics, out_dir, colors, ranking["keys"], references=plan.references
            )
        written += list(bar_figs.values())
    if html:
        with phase("writing"):
            written.append(
                atomic_write_text(
                    out_dir / "report.html", report.compare_html(doc, path_figs, bar_figs)
                )
            )
    return {"metrics": metrics, "ranking": ranking, "files": [str(p) for p in written]}

"""Controllers x trajectories on the same plant, disturbances and seeds, ranked metric by metric.

What runs is the scenario's ``[compare]`` table (see ``docs/scenario-format.md``): every selected
controller on every selected trajectory, each run built from the scenario's own settings with only
the reference (and, for ``initial = "relative"``, the start pose) replaced.  Named
``[compare.conditions.NAME]`` (field overrides, :func:`~.scenario.condition_scenario`) multiply the
trajectories: each condition runs on its trajectories, and a *case* is one (trajectory,
condition) pair, keyed ``TRAJECTORY@CONDITION`` (:func:`case_key`); without conditions a case is
a trajectory, keyed by its name.

Ranking (:func:`rank_table`), lower is better for every metric of :data:`METRIC_KEYS`:

* per case (a trajectory, or a trajectory under a condition) and metric, the controllers are
  ranked 1..n by value; values tied within the relative tolerance ``tie_tolerance`` (default
  1 %, as the claims) of the best value of their group share the mean of their places
  (fractional ranking: 1, 2.5, 2.5, 4);
* runs that diverged have no metrics and take the last places (sharing them); a metric that is
  n/a for a run that finished (None or NaN) gives that run no rank for it;
* a controller's score on a case is its mean rank over ``rank_metrics``; its overall score is
  its mean rank over all (case, metric) pairs; the overall rank orders the scores (ties: fewer
  diverged runs first, then equal rank); with conditions, a condition's score is the mean rank
  over its cases' (case, metric) pairs, ranked the same way;
* an ideal bound (a registry entry with ``ideal_bound``, the kinematic-only baseline) is no
  realisable controller: it is run and reported as a reference row (a reference line in the bar
  charts) but takes no place in the ranking.

Simulation is here, figures in :mod:`smctrack.output.plots`, tables and HTML in
:mod:`smctrack.output.report`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..engine.metrics import METRIC_KEYS, REPORTED_KEYS, compute_metrics
from ..engine.profiling import phase
from ..engine.result import Result
from ..engine.simulate import Setup, simulate
from ..model.reference import Curve, start_heading
from ..output.io import atomic_write_json, atomic_write_text
from .claims import REL_TOL
from .scenario import OWN_REFERENCE, ReferenceParams, Scenario, check_name, condition_scenario

__all__ = [
    "ComparePlan",
    "case_key",
    "slip_rms",
    "compare_plan",
    "start_state",
    "on_curve",
    "single_setup",
    "run_compare",
    "rank_table",
    "ranking_csv",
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
    #: condition name -> the trajectories it runs on (empty: no conditions)
    conditions: dict[str, tuple[str, ...]] = field(default_factory=dict)

    @property
    def cases(self) -> dict[str, tuple[str, str | None]]:
        """Case key -> (trajectory, condition or None), in run order: without conditions the
        trajectories; with them, condition by condition (file order), each on its trajectories."""
        if not self.conditions:
            return {t: (t, None) for t in self.trajectories}
        return {case_key(t, c): (t, c) for c, trajs in self.conditions.items() for t in trajs}


def case_key(trajectory: str, condition: str | None) -> str:
    """The key (and file-name part) of a case: ``TRAJECTORY@CONDITION``, or the trajectory's
    name without a condition ('@' is in no name, so the key splits back uniquely)."""
    return trajectory if condition is None else f"{trajectory}@{condition}"


def compare_plan(scenario: Scenario) -> ComparePlan:
    """Controllers and trajectories of ``scenario``'s ``[compare]`` table, with the defaults."""
    from ..control.smc import CONTROLLERS

    c = scenario.compare
    names = c.trajectories if c and c.trajectories else (OWN_REFERENCE, *scenario.trajectories)
    curves = {
        n: scenario.reference if n == OWN_REFERENCE else scenario.trajectories[n] for n in names
    }
    controllers = tuple(c.controllers if c and c.controllers else scenario.controllers)
    conditions = {
        name: tuple(cond.trajectories or names)
        for name, cond in ((c.conditions or {}) if c else {}).items()
    }
    return ComparePlan(
        controllers=controllers,
        trajectories=curves,
        initial=c.initial if c else "relative",
        rank_metrics=tuple(c.rank_metrics if c else METRIC_KEYS),
        tie_tolerance=c.tie_tolerance if c else REL_TOL,
        references=tuple(
            lab for lab in controllers if CONTROLLERS[scenario.controllers[lab].kind].ideal_bound
        ),
        conditions=conditions,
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
    label = (
        scenario.controller_label(controller) if controller else next(iter(scenario.controllers))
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


def check_compare_memory(scenario: Scenario, figures: bool = True) -> None:
    """:func:`~smctrack.engine.memory.check_runs_memory` of :func:`compare` (before anything
    runs)."""
    plan = compare_plan(scenario)
    variants = {None: scenario} | {c: condition_scenario(scenario, c) for c in plan.conditions}
    _check_memory(plan, variants, figures)


def _check_memory(plan: ComparePlan, variants: dict, figures: bool) -> None:
    """:func:`~smctrack.engine.memory.check_runs_memory` of a comparison: every case's reference
    robot is kept from the start, and one case's runs (one per controller) at a time."""
    from ..engine.memory import check_runs_memory, samples_of

    n = max(samples_of(v) for v in variants.values())
    check_runs_memory(
        scenario=variants[None],
        runs=len(plan.controllers),
        references=len(plan.cases),
        figures=figures,
        samples=n,
    )


def run_compare(
    scenario: Scenario,
    progress: Progress | None = None,
    on_results: Callable[[str, dict[str, Result]], None] | None = None,
) -> dict[str, dict[str, dict]]:
    """Simulate the plan; returns metrics[case][controller] (:func:`compute_metrics`; a case is
    a trajectory, or ``TRAJECTORY@CONDITION`` with conditions, :attr:`ComparePlan.cases`).

    Each condition's runs are built from :func:`~.scenario.condition_scenario` (its overrides
    applied), started as on its scenario.  Every reference robot is sampled before the first
    simulation, so a bad path fails fast.  ``on_results(case, {controller: Result})`` sees each
    case's runs (e.g. to draw them) before they are released.  ``progress(message)`` sees each
    step: each run's message starts with "simulating " (the CLI's progress bar counts them).
    """
    plan = compare_plan(scenario)
    variants = {None: scenario} | {c: condition_scenario(scenario, c) for c in plan.conditions}
    _check_memory(plan, variants, figures=False)
    bases = {c: v.setups(list(plan.controllers)) for c, v in variants.items()}
    runs = {}
    for name, (traj, cond) in plan.cases.items():
        variant = variants[cond]
        curve = variant.reference if traj == OWN_REFERENCE else variant.trajectories[traj]
        if progress:
            progress(f"reference robot for trajectory {name}")
        setups = [on_curve(variant, s, curve, plan.initial) for s in bases[cond]]
        try:
            with phase("reference"):
                ref = setups[0].reference_samples()
        except ValueError as exc:
            where = "reference" if traj == OWN_REFERENCE else f"trajectories.{traj}"
            where += "" if cond is None else f" (compare.conditions.{cond})"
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


def slip_rms(result: Result) -> float:
    """RMS over time and both wheels of the slip (rim speed minus ground speed) [m/s]: 0 on the
    reduced plant, whose wheels roll."""
    s = result.slip
    return float(np.sqrt(np.mean(np.square(s)))) if s.size else 0.0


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
    conditions: Mapping[str, Sequence[str]] | None = None,
) -> dict:
    """Ranks of metrics[case][controller] (module docstring has the definition; a case is a
    trajectory, or a trajectory under a condition).

    Returns ``ranks[case][ctrl][key]``, ``trajectory_score[case][ctrl]`` (mean rank),
    ``trajectory_rank[case][ctrl]``, ``score[ctrl]`` (overall mean rank), ``rank[ctrl]``,
    ``diverged[ctrl]`` (number of diverged runs), ``order`` (controllers, best first) and
    ``references``: the controllers of ``references`` found in ``metrics``, left out of all the
    rest (ideal bounds, reported beside the ranking).  With ``conditions`` (name -> its case
    keys) also ``condition_score[cond][ctrl]`` (mean rank over its cases x metrics) and
    ``condition_rank[cond][ctrl]``.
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
    extra: dict[str, dict] = {}
    if conditions:
        cscore: dict[str, dict] = {}
        crank: dict[str, dict] = {}
        for cond, cases in conditions.items():
            cscore[cond] = {
                c: _mean(r for k in cases if c in ranks[k] for r in ranks[k][c].values())
                for c in ctrls
            }
            div = {
                c: sum(1 for k in cases if c in metrics[k] and _failed(metrics[k][c]))
                for c in ctrls
            }
            crank[cond] = _competition({c: (cscore[cond][c], div[c]) for c in ctrls})
        extra = {"condition_score": cscore, "condition_rank": crank}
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
        **extra,
    }


def ranking_csv(
    metrics: Mapping[str, Mapping[str, Mapping]],
    ranking: dict,
    kinds: Mapping[str, str] | None = None,
    cases: Mapping[str, tuple[str, str | None]] | None = None,
) -> str:
    """One row per (case, controller): role (``ranked`` or ``ideal bound``), status, every
    metric, its rank, the scores (empty for an ideal bound).  With conditions (``cases``: key ->
    (trajectory, condition), :attr:`ComparePlan.cases`) a ``condition`` column follows the
    trajectory's, the case's scores stay in ``trajectory_score``/``_rank`` and the condition's
    follow as ``condition_score``/``_rank``."""
    kinds = kinds or {}
    keys = ranking["keys"]
    split = bool(cases) and any(c is not None for _, c in (cases or {}).values())
    head = (
        ["trajectory", "trajectory_kind"]
        + (["condition"] if split else [])
        + ["controller", "role", "status", "t_stop"]
        + list(REPORTED_KEYS)
        + [f"rank_{k}" for k in keys]
        + ["trajectory_score", "trajectory_rank"]
        + (["condition_score", "condition_rank"] if split else [])
        + ["overall_score", "overall_rank"]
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
            path, cond = (cases or {}).get(traj, (traj, None))
            scores: list = [None] * (4 if split else 2)
            if ranked:
                scores[:2] = [
                    ranking["trajectory_score"][traj][c],
                    ranking["trajectory_rank"][traj][c],
                ]
                if split and cond is not None:
                    scores[2:] = [
                        ranking["condition_score"][cond][c],
                        ranking["condition_rank"][cond][c],
                    ]
            vals = (
                [path, kinds.get(path, "")]
                + ([cond] if split else [])
                + [c, "ranked" if ranked else "ideal bound", m.get("status"), m.get("t_stop")]
                + [m.get(k) for k in REPORTED_KEYS]
                + (
                    [ranking["ranks"][traj][c][k] for k in keys]
                    + scores
                    + [ranking["score"][c], ranking["rank"][c]]
                    if ranked
                    else [None] * (len(keys) + len(scores) + 2)
                )
            )
            lines.append(",".join(_csv_quote(cell(v)) for v in vals))
    return "\n".join(lines) + "\n"


def _csv_quote(s: str) -> str:
    return f'"{s.replace(chr(34), chr(34) * 2)}"' if any(ch in s for ch in ',"\n') else s


def slug(name: str) -> str:
    """A case key (a trajectory name, or ``TRAJECTORY@CONDITION``) as a file name: names are
    file-safe once validated (:func:`~smctrack.studies.scenario.check_name`) and so is '@', so
    this is the key itself, or ValueError."""
    for part in name.split("@") if name.count("@") == 1 else [name]:
        check_name(part)
    return name


def doc_head(scenario: Scenario, plan) -> dict:
    """The first keys of compare.json: the scenario, its period and final time, the initial
    state, the trajectories and the controllers' gains (one run per case or ``--draws``)."""
    return {
        "scenario": scenario.name,
        "period": scenario.control.period,
        "final_time": scenario.final_time,
        "initial": plan.initial,
        "trajectories": {n: c.model_dump(mode="json") for n, c in plan.trajectories.items()},
        "controllers": {
            lab: scenario.controllers[lab].model_dump(mode="json") for lab in plan.controllers
        },
    }


def path_drawer(
    plan: ComparePlan, out_dir: Path, path_figs: dict[str, Path], colors, note: str = ""
) -> Callable[[str, dict[str, Result]], None]:
    """:func:`run_compare`'s ``on_results`` that draws each case's paths figure
    (``paths_CASE.png``, titled by trajectory, kind and condition, then ``note``) and keeps
    its path in ``path_figs``."""
    from ..output import plots

    def draw_paths(name: str, results: dict[str, Result]) -> None:
        traj, cond = plan.cases[name]
        title = f"{traj} ({plan.trajectories[traj].kind})"
        title += "" if cond is None else f", condition {cond}"
        path_figs[name] = plots.compare_path_figure(
            results, out_dir / f"paths_{slug(name)}.png", title + note, colors
        )

    return draw_paths


def _compare_into(
    scenario: Scenario, out_dir, progress: Progress | None, figures: bool, html: bool
) -> dict:
    from ..output import report, tables

    out_dir = Path(out_dir)
    plan = compare_plan(scenario)
    cases = plan.cases
    path_figs: dict[str, Path] = {}
    colors = None
    draw: Callable[[str, dict[str, Result]], None] | None = None
    if figures:
        from ..output import plots

        colors = plots.palette(plan.controllers)
        draw = path_drawer(plan, out_dir, path_figs, colors)
    slip: dict[str, dict[str, float]] = {}
    seen = draw
    if plan.conditions:  # the study of conditions also reports the wheels' slip

        def seen(name: str, results: dict[str, Result]) -> None:
            slip[name] = {lab: slip_rms(r) for lab, r in results.items()}
            if draw:
                draw(name, results)

    metrics = run_compare(scenario, progress, on_results=seen)
    by_condition = {c: [case_key(t, c) for t in ts] for c, ts in plan.conditions.items()}
    ranking = rank_table(
        metrics, plan.rank_metrics, plan.tie_tolerance, plan.references, by_condition or None
    )
    kinds = {n: c.kind for n, c in plan.trajectories.items()}
    doc: dict = {
        **doc_head(scenario, plan),
        "metrics": metrics,
        "ranking": ranking,
    }
    if plan.conditions:
        assert scenario.compare is not None and scenario.compare.conditions is not None
        doc["conditions"] = {
            c: {"trajectories": list(ts), "overrides": scenario.compare.conditions[c].overrides}
            for c, ts in plan.conditions.items()
        }
        doc["cases"] = {k: {"trajectory": t, "condition": c} for k, (t, c) in cases.items()}
        doc["slip_rms"] = slip
    with phase("writing"):
        written = [
            atomic_write_json(out_dir / "compare.json", doc),
            atomic_write_text(out_dir / "ranking.md", report.compare_markdown(doc)),
            atomic_write_text(out_dir / "ranking.csv", ranking_csv(metrics, ranking, kinds, cases)),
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
                metrics,
                out_dir,
                colors,
                ranking["keys"],
                references=plan.references,
                tick_labels={k: f"{t}\n{c}" for k, (t, c) in cases.items() if c is not None},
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

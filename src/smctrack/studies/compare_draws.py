"""``compare --draws K``: the comparison on K common-random-number draws, with intervals.

Draw i is run i of ``smctrack sweep`` with the scenario's ``[sweep] seed`` (the fields of
``[sweep.vary]`` drawn from (seed, i)); every controller runs every case on every draw, so the
controllers' metrics pair draw by draw.  Per case, controller and metric: the mean over the
draws that finished and its bootstrap 95 % interval (:func:`~.stats.mean_ci`).  The ranking is
:func:`~.compare.rank_table` of those means; per case and metric, and overall (the per-draw
overall scores), each controller is set against the next one in the order of their means
(lowest first) by the *paired* bootstrap interval of their per-draw difference
(:func:`~.stats.paired_difference`): a tie where it contains 0, significant where it does not.
With K = 1 :func:`~.compare.compare` runs as before (this module is not used).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..engine.metrics import METRIC_KEYS, REALISM_METRIC_KEYS, REPORTED_KEYS
from .compare import (
    case_key,
    compare_plan,
    doc_head,
    path_drawer,
    rank_table,
    ranking_csv,
    run_compare,
)
from .stats import LEVEL, mean_ci, paired_difference

__all__ = ["check_draws", "draw_scenarios", "compare_draws", "paired_markdown"]


def check_draws(scenario, draws: int) -> None:
    """ValueError when ``draws`` > 1 and ``scenario`` has nothing to draw from."""
    if draws > 1 and scenario.sweep is None:
        raise ValueError(f"{scenario.name}: --draws: needs a [sweep.vary] table to draw from")


def draw_scenarios(scenario, draws: int) -> list:
    """The K scenarios of the draws (run i of a sweep with ``[sweep] seed``), each with the
    ``[compare]`` table of ``scenario`` (a sweep's runs are built without it)."""
    from .sweep import SweepPlan

    check_draws(scenario, draws)
    plan = SweepPlan.from_scenario(scenario, runs=draws)
    return [
        plan.run_scenario(i)[0].model_copy(update={"compare": scenario.compare})
        for i in range(draws)
    ]


def _values(per_draw: list[dict], case: str, ctrl: str, key: str) -> np.ndarray:
    out = []
    for m in per_draw:
        row = m[case].get(ctrl, {})
        v = None if row.get("status") == "diverged" else row.get(key)
        out.append(np.nan if v is None else float(v))
    return np.array(out)


def _by_mean(ctrls: list[str], series: dict[str, np.ndarray]) -> list[str]:
    """``ctrls`` by the mean of their finite values (lowest first; none finite: last)."""

    def key(c: str) -> tuple:
        v = series[c][np.isfinite(series[c])]
        return (0, float(np.mean(v)), ctrls.index(c)) if v.size else (1, 0.0, ctrls.index(c))

    return sorted(ctrls, key=key)


def _adjacent(order: list[str], series: dict[str, np.ndarray]) -> list[dict]:
    """Each controller of ``order`` against the next: the paired difference next - this."""
    rows = []
    for a, b in zip(order, order[1:], strict=False):
        d = paired_difference(series[b], series[a])
        rows.append({"better": a, "worse": b, **d})
    return rows


def compare_draws(
    scenario,
    out_dir,
    draws: int,
    progress: Callable[[str], None] | None = None,
    figures: bool = True,
    html: bool = True,
) -> dict:
    """Run the comparison on ``draws`` draws and write compare.json, ranking.md, ranking.csv
    (and .parquet) of the means with the intervals, the bar charts of the means with their
    intervals as error bars, the path overlays of the first draw and report.html; returns
    ``{"metrics", "ranking", "files"}`` as :func:`~.compare.compare`.  The caller holds the
    output folder."""
    from ..engine.result import Result
    from ..output import report, tables
    from ..output.io import atomic_write_json, atomic_write_text

    out_dir = Path(out_dir)
    plan = compare_plan(scenario)
    path_figs: dict[str, Path] = {}
    colors = None
    draw: Callable[[str, dict[str, Result]], None] | None = None
    if figures:
        from ..output import plots

        colors = plots.palette(plan.controllers)
        draw = path_drawer(plan, out_dir, path_figs, colors, ", draw 0")
    per_draw = []
    for i, sc in enumerate(draw_scenarios(scenario, draws)):
        per_draw.append(run_compare(sc, progress, on_results=draw if i == 0 else None))
    cases = list(per_draw[0])
    ctrls = list(plan.controllers)
    keys = plan.rank_metrics
    by_condition = {c: [case_key(t, c) for t in ts] for c, ts in plan.conditions.items()}
    means: dict[str, dict[str, dict]] = {}
    stats: dict[str, dict[str, dict]] = {}
    for case in cases:
        means[case], stats[case] = {}, {}
        for c in ctrls:
            # every metric the runs report (the peak torque command with a motor, the realism
            # pack's metrics with the pack), not only the ranked ones
            reported = [
                k
                for k in (*REPORTED_KEYS, *REALISM_METRIC_KEYS)
                if k in METRIC_KEYS or any(k in m[case][c] for m in per_draw)
            ]
            st = {k: mean_ci(_values(per_draw, case, c, k)) for k in reported}
            n_div = sum(1 for m in per_draw if m[case][c].get("status") == "diverged")
            row: dict = {k: st[k]["mean"] for k in reported}
            row["status"] = "diverged" if n_div == draws else "ok"
            row["diverged_draws"] = n_div
            means[case][c], stats[case][c] = row, st
    ranking = rank_table(means, keys, plan.tie_tolerance, plan.references, by_condition or None)
    ranked = ranking["order"]
    paired: dict[str, dict[str, list]] = {}
    for case in cases:
        paired[case] = {}
        for k in keys:
            series = {c: _values(per_draw, case, c, k) for c in ranked}
            paired[case][k] = _adjacent(_by_mean(ranked, series), series)
    draw_scores = [
        rank_table(m, keys, plan.tie_tolerance, plan.references)["score"] for m in per_draw
    ]
    score_series = {
        c: np.array([np.nan if s.get(c) is None else s[c] for s in draw_scores]) for c in ranked
    }
    overall = _adjacent(_by_mean(ranked, score_series), score_series)
    doc: dict = {
        **doc_head(scenario, plan),
        "draws": draws,
        "seed": scenario.sweep.seed if scenario.sweep else None,
        "confidence_level": LEVEL,
        "metrics": means,
        "intervals": stats,
        "ranking": ranking,
        "paired": paired,
        "paired_overall": overall,
        "overall_score_ci": {c: mean_ci(score_series[c]) for c in ranked},
    }
    if plan.conditions:
        assert scenario.compare is not None and scenario.compare.conditions is not None
        doc["conditions"] = {
            c: {"trajectories": list(ts), "overrides": scenario.compare.conditions[c].overrides}
            for c, ts in plan.conditions.items()
        }
        doc["cases"] = {k: {"trajectory": t, "condition": c} for k, (t, c) in plan.cases.items()}
        doc["slip_rms"] = {}
    kinds = {n: c.kind for n, c in plan.trajectories.items()}
    md = report.compare_markdown(doc) + "\n" + paired_markdown(doc)
    written = [
        atomic_write_json(out_dir / "compare.json", doc),
        atomic_write_text(out_dir / "ranking.md", md),
        atomic_write_text(out_dir / "ranking.csv", ranking_csv(means, ranking, kinds, plan.cases)),
    ]
    pq = tables.csv_to_parquet(out_dir / "ranking.csv", out_dir / "ranking.parquet")
    written += [pq] if pq else []
    written += list(path_figs.values())
    bar_figs: dict[str, Path] = {}
    if figures:
        bar_figs = plots.compare_bar_figures(
            means,
            out_dir,
            colors,
            ranking["keys"],
            references=plan.references,
            tick_labels={k: f"{t}\n{c}" for k, (t, c) in plan.cases.items() if c is not None},
            intervals=stats,
        )
        written += list(bar_figs.values())
    if html:
        written.append(
            atomic_write_text(
                out_dir / "report.html", report.compare_html(doc, path_figs, bar_figs)
            )
        )
    return {"metrics": means, "ranking": ranking, "files": [str(p) for p in written]}


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.4g}"


def paired_markdown(doc: dict) -> str:
    """The statistics section of ranking.md: the overall score's interval per controller, and
    per case and metric each controller against the next (paired difference, interval,
    significant or tie)."""
    pct = f"{100 * doc['confidence_level']:g} %"
    lines = [
        f"## Statistics over {doc['draws']} draws",
        "",
        f"Each value above is the mean over {doc['draws']} common-random-number draws of "
        f"[sweep.vary] (seed {doc['seed']}). Below: the {pct} bootstrap interval of each "
        "controller's overall score (mean rank per draw), and each controller against the next "
        "in the order: the mean of the paired per-draw difference (next minus this; > 0: this "
        f"one is better) with its paired bootstrap {pct} interval; **significant** where the "
        "interval excludes 0, *tie* where it contains 0.",
        "",
        "### Overall",
        "",
        "| controller | score | interval |",
        "|---|---|---|",
    ]
    for c, s in doc["overall_score_ci"].items():
        lines.append(f"| {c} | {_fmt(s['mean'])} | [{_fmt(s['low'])}, {_fmt(s['high'])}] |")
    lines += ["", *_pair_rows(doc["paired_overall"])]
    for case, per in doc["paired"].items():
        lines += ["", f"### {case}", ""]
        for k, rows in per.items():
            lines += [f"{k}:", "", *_pair_rows(rows), ""]
    return "\n".join(lines).rstrip() + "\n"


def _pair_rows(rows: list[dict]) -> list[str]:
    out = ["| better | worse | difference | interval | |", "|---|---|---|---|---|"]
    for r in rows:
        mark = (
            "n/a"
            if r["significant"] is None
            else ("**significant**" if r["significant"] else "*tie*")
        )
        out.append(
            f"| {r['better']} | {r['worse']} | {_fmt(r['mean'])} | "
            f"[{_fmt(r['low'])}, {_fmt(r['high'])}] | {mark} |"
        )
    return out

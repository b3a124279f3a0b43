"""Markdown tables, the study report and the self-contained HTML reports.

Reads metrics, claims and figure files; never simulates.  The HTML reports embed every figure as a
base64 PNG data URI and need no server, script or network.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from ..engine.metrics import METRICS, REALISM_METRIC_KEYS, REALISM_METRICS, REPORTED_KEYS
from . import style
from .plots import FIGURES, title_of

__all__ = [
    "PaperTable",
    "table_i_markdown",
    "metrics_table_markdown",
    "study_markdown",
    "compare_markdown",
    "study_html",
    "compare_html",
    "RANKING_RULE",
]

#: how compare ranks, in one paragraph (ranking.md and report.html)
RANKING_RULE = (
    "Lower is better for every metric.  Per trajectory and metric the controllers are ranked "
    "1..n; values within the tie tolerance of the best of their group share the mean place; "
    "diverged runs take the last places.  A "
    "controller's score is its mean rank over the ranked metrics, per trajectory and overall "
    "(all trajectories x metrics); the overall rank orders the scores, ties broken by fewer "
    "diverged runs."
)


def _g(x) -> str:
    return "n/a" if x is None else f"{x:.4g}"


@dataclass(frozen=True)
class PaperTable:
    """A table a paper prints, shown beside this run's values: ``rows`` (controller labels, in
    the paper's order), ``columns`` (metric keys) with their ``headings``, the ``printed``
    values (row -> column -> value), the ``notes`` printed under it and ``tie_tol``, the
    relative difference within which the claims call two values a tie.  The study that owns
    the table builds it (:func:`smctrack.studies.reproduce.table_i`); this module only lays
    it out."""

    title: str
    rows: tuple[str, ...]
    columns: tuple[str, ...]
    headings: tuple[str, ...]
    printed: Mapping[str, Mapping[str, float]]
    notes: tuple[str, ...] = ()
    tie_tol: float = 0.0


def table_i_markdown(metrics: dict, table: PaperTable) -> str:
    """Our values beside the paper's ``table`` (same rows and columns as the paper), with its
    notes."""
    cols = table.columns
    heads = table.headings
    lines = [
        f"# {table.title}",
        "",
        "smctrack's values (this run) and, in brackets, the paper's.  IAE = integral |V_d - V| dt "
        "[m, rad]; ISV = integral tau^2 dt [N^2 m^2 s].",
        "",
        "| controller | " + " | ".join(heads) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for k in table.rows:
        if k not in metrics:
            continue
        cells = [f"{_g(metrics[k][c])} ({table.printed[k][c]})" for c in cols]
        lines.append(f"| {title_of(k)} | " + " | ".join(cells) + " |")
    lines.append("")
    for note in table.notes:
        lines += [f"Note: {note}", ""]
    return "\n".join(lines)


def _heading(key: str) -> str:
    """A metric's table heading, ``symbol [unit]`` (from
    :data:`smctrack.engine.metrics.METRICS`)."""
    defs = {**METRICS, **REALISM_METRICS}
    return defs[key].heading if key in defs else key


def _shown_keys(metrics: dict) -> tuple[str, ...]:
    """The reported metrics, and the realism pack's where a run has them (runs with the pack:
    tables of runs without it keep their columns)."""
    extra = any(REALISM_METRIC_KEYS[0] in m for m in metrics.values())
    return REPORTED_KEYS + (REALISM_METRIC_KEYS if extra else ())


def metrics_table_markdown(metrics: dict) -> str:
    """Every reported metric of each controller, headed by symbol and unit."""
    keys = _shown_keys(metrics)
    lines = [
        "| controller | " + " | ".join(_heading(k) for k in keys) + " | status |",
        "|---|" + "---|" * (len(keys) + 1),
    ]
    for k, m in metrics.items():
        lines.append(
            f"| {title_of(k)} | " + " | ".join(_g(m.get(c)) for c in keys) + f" | {m['status']} |"
        )
    return "\n".join(lines) + "\n"


def _ranking(metrics: dict, key: str) -> str:
    vals = [(m[key], k) for k, m in metrics.items() if m[key] is not None]
    return " < ".join(title_of(k) for _, k in sorted(vals))


def study_markdown(
    scenario, metrics: dict, claims: list, sensitivity: dict, table: PaperTable
) -> str:
    lines = [
        f"# smctrack reproduction: {scenario.name}",
        "",
        scenario.description,
        "",
        "## Setup",
        "",
        f"- final time {scenario.final_time:g} s, control period {scenario.control.period:g} s "
        f"(zero-order hold, RK4 with {scenario.control.substeps} step(s) per period)",
        f"- uncertainty factors: {scenario.uncertainty.model_dump()}",
        f"- disturbance frame `{scenario.disturbance.frame}`, pulses: "
        + "; ".join(
            f"{p.amplitude:g} on {p.channel} for {p.start:g} <= t < {p.start + p.width:g} s"
            for p in scenario.disturbance.pulses
        ),
        "",
        "### Assumptions (the paper leaves these open)",
        "",
    ]
    lines += [f"- `{k}`: {v}" for k, v in scenario.assumptions.items()]
    lines += [
        "",
        table_i_markdown(metrics, table).replace("# ", "## ", 1),
        "",
        "## All metrics",
        "",
        metrics_table_markdown(metrics),
        "Definitions (`smctrack.engine.metrics.METRICS`):",
        "",
        _definitions_markdown(),
        "",
        "## Claims",
        "",
        f"Ties within {table.tie_tol:.0%}; criteria and numbers in `claims.md`.",
        "",
        "| claim | verdict |",
        "|---|---|",
    ]
    lines += [f"| {c['claim']} | **{c['verdict']}** |" for c in claims]
    if sensitivity:
        keys = [c["id"] for c in claims]
        lines += [
            "",
            "## Sensitivity: how much the ranking depends on h and switching",
            "",
            "Ranking (lowest first) per metric and the claim verdicts, for each variant:",
            "",
            "| variant | IAE u | IAE w | ISV r | ISV l | peak torque |",
            "|---|---|---|---|---|---|",
        ]
        for label, s in sensitivity.items():
            m = s["metrics"]
            lines.append(
                f"| {label} | "
                + " | ".join(
                    _ranking(m, k) for k in ("iae_u", "iae_w", "isv_r", "isv_l", "peak_abs_torque")
                )
                + " |"
            )
        lines += [
            "",
            "| claim | " + " | ".join(sensitivity) + " |",
            "|---|" + "---|" * len(sensitivity),
        ]
        for cid in keys:
            row = []
            for s in sensitivity.values():
                v = next((c["verdict"] for c in s["claims"] if c["id"] == cid), "n/a")
                row.append(v)
            lines.append(f"| {cid} | " + " | ".join(row) + " |")
        lines += ["", "Metrics per variant:", ""]
        for label, s in sensitivity.items():
            lines += [f"### {label}", "", metrics_table_markdown(s["metrics"])]
    lines += ["", "## Figures", ""]
    lines += [f"- [{title}]({style.with_format(name).name})" for name, title in FIGURES.items()]
    lines.append("")
    return "\n".join(lines)


def _definitions_markdown() -> str:
    from ..engine.metrics import metric_definitions_markdown

    return metric_definitions_markdown()


# --------------------------------------------------------------------------------------------
# compare

REFERENCE_NOTE = "ideal bound, not ranked"


def _score(x) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def _rank(x) -> str:
    return "-" if x is None else (f"{x:g}")


def _compare_overview_rows(doc: dict) -> tuple[list[str], list[list[str]]]:
    """The overall ranking: a score (rank) column per trajectory, or with conditions per
    condition (its mean rank over its cases x metrics)."""
    rk, trajs = doc["ranking"], list(doc["metrics"])
    conds = list(doc.get("conditions", ()))
    cols, score, rank = (
        (conds, rk["condition_score"], rk["condition_rank"])
        if conds
        else (trajs, rk["trajectory_score"], rk["trajectory_rank"])
    )
    head = (
        ["rank", "controller", "score (mean rank)"]
        + [f"{t}: score (rank)" for t in cols]
        + ["diverged runs"]
    )
    rows = []
    for c in rk["order"]:
        cells = [str(rk["rank"][c]), title_of(c), _score(rk["score"][c])]
        for t in cols:
            if score[t].get(c) is not None:
                cells.append(f"{_score(score[t][c])} ({rank[t][c]})")
            else:
                cells.append("-")
        cells.append(f"{rk['diverged'][c]} / {len(trajs)}")
        rows.append(cells)
    for c in rk.get("references", ()):
        n_div = sum(1 for t in trajs if doc["metrics"][t].get(c, {}).get("status") == "diverged")
        rows.append(
            [
                "ref.",
                f"{title_of(c)} ({REFERENCE_NOTE})",
                "-",
                *("-" for _ in cols),
                f"{n_div} / {len(trajs)}",
            ]
        )
    return head, rows


def _compare_traj_rows(doc: dict, traj: str) -> tuple[list[str], list[list[str]]]:
    rk = doc["ranking"]
    keys = rk["keys"]
    row = doc["metrics"][traj]
    head = (
        ["rank", "controller", "status"]
        + [f"{_heading(k)} (rank)" if k in keys else _heading(k) for k in REPORTED_KEYS]
        + ["score"]
    )
    refs = [c for c in rk.get("references", ()) if c in row]
    ranked = [c for c in row if c not in refs]
    order = sorted(ranked, key=lambda c: (rk["trajectory_rank"][traj][c], rk["order"].index(c)))
    rows = []
    for c in [*order, *refs]:
        m = row[c]
        status = m["status"] + (f" at {m['t_stop']:g} s" if m.get("t_stop") is not None else "")
        if c in refs:
            cells = ["ref.", f"{title_of(c)} ({REFERENCE_NOTE})", status]
            cells += [_g(m.get(k)) for k in REPORTED_KEYS] + ["-"]
            rows.append(cells)
            continue
        cells = [str(rk["trajectory_rank"][traj][c]), title_of(c), status]
        for k in REPORTED_KEYS:
            v = _g(m.get(k))
            cells.append(f"{v} ({_rank(rk['ranks'][traj][c][k])})" if k in keys else v)
        cells.append(_score(rk["trajectory_score"][traj][c]))
        rows.append(cells)
    return head, rows


def _md_table(head, rows) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + [
        "| " + " | ".join(r) + " |" for r in rows
    ]


def _reference_lines(doc: dict) -> list[str]:
    refs = doc["ranking"].get("references", ())
    if not refs:
        return []
    return [
        f"Reference rows ({REFERENCE_NOTE}): {', '.join(title_of(c) for c in refs)}: an "
        "ideal bound, not a realisable controller, shown beside the ranking.",
        "",
    ]


def _what_ran(doc: dict) -> str:
    """'N controllers x M trajectories' (with conditions: 'x K conditions = C cases')."""
    n = f"{len(doc['controllers'])} controllers x "
    if "conditions" not in doc:
        return n + f"{len(doc['metrics'])} trajectories"
    t, c, k = len(doc["trajectories"]), len(doc["conditions"]), len(doc["metrics"])
    return (
        n + f"{_count(t, 'trajectory', 'trajectories')} x {_count(c, 'condition')} "
        f"({_count(k, 'case')}: each condition on its trajectories)"
    )


def _what_is_shared(doc: dict) -> str:
    """What the runs of a comparison share (conditions change the plant or the disturbances)."""
    same = "same plant, disturbances and seeds"
    return f"within a condition the {same}" if "conditions" in doc else same


def _count(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else (many or one + 's')}"


def _overrides_text(cond: dict) -> str:
    return ", ".join(f"{k} = {v:g}" for k, v in cond["overrides"].items()) or "the scenario as is"


def _conditions_rows(doc: dict) -> tuple[list[str], list[list[str]]]:
    head = ["condition", "overrides", "trajectories"]
    return head, [
        [n, _overrides_text(c), ", ".join(c["trajectories"])]
        for n, c in doc.get("conditions", {}).items()
    ]


#: how conditions enter the ranking (ranking.md and report.html, with conditions)
CONDITIONS_RULE = (
    "With conditions each trajectory under each of its conditions is one case, ranked as a "
    "trajectory is; a condition's score is the mean rank over its cases x metrics, the overall "
    "score the mean over all cases x metrics."
)


#: what the slip table shows
SLIP_NOTE = (
    "Rim speed minus ground speed of each wheel (Result.slip), RMS over the run and both "
    "wheels; zero on the reduced plant, whose wheels roll."
)


def _case_title(doc: dict, case: str) -> tuple[str, str, str]:
    """(trajectory, its kind, the condition's name and overrides or '') of a case."""
    where = doc.get("cases", {}).get(case, {"trajectory": case, "condition": None})
    t, c = where["trajectory"], where["condition"]
    kind = doc["trajectories"].get(t, {}).get("kind", "")
    cond = "" if c is None else f"{c}: {_overrides_text(doc['conditions'][c])}"
    return t, kind, cond


def _case_rows(doc: dict, value) -> tuple[list[str], list[list[str]]]:
    """``value(case, controller)`` per controller (rows) and case (columns); 'diverged' where
    the run did, '-' where it did not run."""
    cases = list(doc["metrics"])
    rk = doc["ranking"]
    head = ["controller", *(c.replace("@", " @ ") for c in cases)]
    rows = []
    for c in [*rk["order"], *rk.get("references", ())]:
        cells = [title_of(c)]
        for k in cases:
            m = doc["metrics"][k].get(c)
            if m is None:
                cells.append("-")
            elif m.get("status") == "diverged":
                cells.append("diverged")
            else:
                cells.append(_g(value(k, c)))
        rows.append(cells)
    return head, rows


def _error_rows(doc: dict) -> tuple[list[str], list[list[str]]]:
    return _case_rows(doc, lambda k, c: doc["metrics"][k][c].get("rms_position_error"))


def _slip_rows(doc: dict) -> tuple[list[str], list[list[str]]] | None:
    """RMS wheel slip per case, or None when no run slipped (the reduced plant)."""
    slip = doc.get("slip_rms", {})
    if not any(v for row in slip.values() for v in row.values()):
        return None
    return _case_rows(doc, lambda k, c: slip.get(k, {}).get(c))


def compare_markdown(doc: dict) -> str:
    """ranking.md: the overall ranking and one table per trajectory (value (rank) per metric);
    with conditions, the conditions, the overall ranking per condition, the RMS position error
    per case and one table per case."""
    lines = [
        f"# Controller comparison: {doc['scenario']}",
        "",
        f"{_what_ran(doc)}, "
        f"final time {doc['final_time']:g} s, control period {doc['period']:g} s, "
        f"{_what_is_shared(doc)}; start pose `{doc['initial']}` to each path.",
        "",
        RANKING_RULE,
        "",
        f"Ranked metrics: {', '.join(doc['ranking']['keys'])}; tie "
        f"tolerance {100 * doc['ranking']['tie_tolerance']:g} %.",
        "",
        *_reference_lines(doc),
        "Metric definitions:",
        "",
        _definitions_markdown(),
        "## Overall ranking",
        "",
    ]
    if "conditions" in doc:
        table = _md_table(*_conditions_rows(doc))
        lines[-2:-2] = ["## Conditions", "", CONDITIONS_RULE, "", *table, ""]
    lines += _md_table(*_compare_overview_rows(doc))
    if "conditions" in doc:
        lines += ["", "## RMS position error [m] per case", ""]
        lines += _md_table(*_error_rows(doc))
        slip = _slip_rows(doc)
        if slip:
            lines += ["", "## RMS wheel slip [m/s] per case (not ranked)", "", SLIP_NOTE, ""]
            lines += _md_table(*slip)
    for t in doc["metrics"]:
        traj, kind, cond = _case_title(doc, t)
        lines += ["", f"## Trajectory `{traj}` ({kind})" + (f", condition {cond}" if cond else "")]
        lines += [""] + _md_table(*_compare_traj_rows(doc, t))
    lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# HTML

_CSS = """
*{box-sizing:border-box}
body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:2em auto;max-width:1100px;
color:#222;line-height:1.45;padding:0 1em;overflow-wrap:break-word}
.scroll{overflow-x:auto;max-width:100%;margin:.8em 0}.scroll table{margin:0}
tr.ref td{font-style:italic;color:#555;background:#f3f3f3}
h1{border-bottom:3px solid #1f77b4;padding-bottom:.2em}h2{margin-top:1.8em;color:#1f4e79}
table{border-collapse:collapse;margin:.8em 0;font-size:.86em}
th,td{border:1px solid #ccc;padding:.3em .6em;text-align:left;vertical-align:top}
th{background:#eef3f8}tr:nth-child(even) td{background:#fafafa}
td.num{text-align:right;font-variant-numeric:tabular-nums}
.holds{background:#d4edda !important;color:#155724;font-weight:bold}
.fails{background:#f8d7da !important;color:#721c24;font-weight:bold}
.unsure{background:#fff3cd !important;color:#856404;font-weight:bold}
.diverged{background:#f8d7da !important}
figure{margin:1.2em 0;text-align:center}
figure img{max-width:100%;height:auto;border:1px solid #ddd}
figcaption{font-size:.9em;color:#555}.note{color:#555;font-size:.9em}
details{font-size:.85em}code{background:#f3f3f3;padding:0 .2em}
@media (max-width:600px){body{margin:1em auto;padding:0 .6em}h1{font-size:1.5em}
table{font-size:.78em}th,td{padding:.25em .4em}}
"""

_VERDICT_CLASS = {"holds": "holds", "does not hold": "fails", "inconclusive": "unsure"}


def _e(x) -> str:
    return html.escape(str(x))


def _html_table(head, rows, classes=None, row_classes=None) -> str:
    """A table in a horizontally scrolling box (wide tables never widen the page)."""
    out = [
        '<div class="scroll"><table>',
        "<tr>" + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr>",
    ]
    for i, r in enumerate(rows):
        cls = (classes or {}).get(i, {})
        cells = []
        for j, c in enumerate(r):
            k = cls.get(j, "")
            cells.append(f'<td class="{k}">{_e(c)}</td>' if k else f"<td>{_e(c)}</td>")
        rc = (row_classes or {}).get(i)
        out.append((f'<tr class="{rc}">' if rc else "<tr>") + "".join(cells) + "</tr>")
    out.append("</table></div>")
    return "\n".join(out)


def _ref_rows(rows) -> dict:
    return {i: "ref" for i, r in enumerate(rows) if r and r[0] == "ref."}


def _definitions_html() -> str:
    rows = [
        [d.key, d.name, d.symbol, d.unit, d.meaning, "lower" if d.lower_is_better else "higher"]
        for d in METRICS.values()
    ]
    return _html_table(["key", "metric", "symbol", "unit", "meaning", "better"], rows)


_MIME = {".png": "image/png", ".svg": "image/svg+xml"}


def _figure_file(path) -> Path | None:
    """The figure ``path`` names in the format it was written in (``--format``: the same stem
    as .png, .svg or .pdf), or None."""
    from .style import FORMATS

    p = Path(path)
    for q in (p, *(p.with_suffix("." + f) for f in FORMATS)):
        if q.is_file():
            return q
    return None


def _figure(path, caption: str) -> str:
    """The figure at ``path`` (in whichever format it was written) with its caption as text: a
    PNG or SVG embedded as a data URI, a PDF linked by its file name (browsers do not show PDFs
    as images); '' when the file is missing."""
    p = _figure_file(path)
    if p is None:
        return ""
    cap = f"<figcaption>{_e(caption)}</figcaption>"
    mime = _MIME.get(p.suffix.lower())
    if mime is None:
        return (
            f'<figure><p><a href="{_e(p.name)}">{_e(p.name)}</a> (PDF, beside this page)</p>'
            f"{cap}</figure>"
        )
    from .io import read_regular

    try:
        raw = read_regular(p)
    except OSError:
        return ""
    size = ""
    if raw[:8] == b"\x89PNG\r\n\x1a\n" and raw[12:16] == b"IHDR":  # at half its pixels:
        size = f' width="{int.from_bytes(raw[16:20], "big") // 2}"'  # 150 px per inch at 300 dpi
    data = base64.b64encode(raw).decode("ascii")
    return f'<figure><img alt="{_e(caption)}"{size} src="data:{mime};base64,{data}">{cap}</figure>'


def _page(title: str, body: list[str]) -> str:
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>\n"
        + "\n".join(body)
        + "\n</body></html>\n"
    )


def _metrics_rows(metrics: dict) -> tuple[list[str], list[list[str]], dict]:
    keys = _shown_keys(metrics)
    head = ["controller", *(_heading(k) for k in keys), "status"]
    rows, classes = [], {}
    for i, (k, m) in enumerate(metrics.items()):
        rows.append([title_of(k), *(_g(m.get(c)) for c in keys), m["status"]])
        if m["status"] == "diverged":
            classes[i] = {len(head) - 1: "diverged"}
    return head, rows, classes


def _claims_html(claims: list) -> str:
    rows, classes = [], {}
    for i, c in enumerate(claims):
        rows.append([c["claim"], c.get("source", ""), c["verdict"], c.get("criterion", "")])
        classes[i] = {2: _VERDICT_CLASS.get(c["verdict"], "")}
    out = [
        _html_table(["claim", "source", "verdict", "criterion"], rows, classes),
        "<h3>Evidence</h3>",
    ]
    for c in claims:
        ev = "".join(
            f"<li><code>{_e(k)}</code>: {_e(v)}</li>" for k, v in c.get("evidence", {}).items()
        )
        out.append(
            f"<details><summary>{_e(c['id'])}: {_e(c['verdict'])}</summary><ul>{ev}</ul></details>"
        )
    return "\n".join(out)


def study_html(
    scenario, metrics: dict, claims: list, sensitivity: dict, out_dir, table: PaperTable
) -> str:
    """report.html of ``reproduce``: setup, Table I, metrics, claims, sensitivity, figures."""
    out_dir = Path(out_dir)
    body = [
        f"<h1>smctrack reproduction: {_e(scenario.name)}</h1>",
        f"<p>{_e(scenario.description)}</p>",
        "<h2>Setup</h2><ul>",
        f"<li>final time {scenario.final_time:g} s, control period "
        f"{scenario.control.period:g} s (zero-order hold, RK4 with "
        f"{scenario.control.substeps} step(s) per period)</li>",
        f"<li>uncertainty factors: {_e(scenario.uncertainty.model_dump())}</li>",
        f"<li>disturbance frame <code>{_e(scenario.disturbance.frame)}</code>, pulses: "
        + _e(
            "; ".join(
                f"{p.amplitude:g} on {p.channel} for {p.start:g} <= t < {p.start + p.width:g} s"
                for p in scenario.disturbance.pulses
            )
        )
        + "</li></ul>",
    ]
    if scenario.assumptions:
        body.append(
            "<h3>Assumptions (the paper leaves these open)</h3><ul>"
            + "".join(
                f"<li><code>{_e(k)}</code>: {_e(v)}</li>" for k, v in scenario.assumptions.items()
            )
            + "</ul>"
        )
    cols = table.columns
    rows = [
        [title_of(k), *(f"{_g(metrics[k][c])} ({table.printed[k][c]})" for c in cols)]
        for k in table.rows
        if k in metrics
    ]
    body += [
        f"<h2>{_e(table.title.split(':')[0])}: ours (paper's)</h2>",
        _html_table(["controller", *table.headings], rows),
        *(f"<p class=note>{_e(note)}</p>" for note in table.notes),
        "<h2>All metrics</h2>",
        _html_table(*_metrics_rows(metrics)),
        "<details><summary>Metric definitions</summary>",
        _definitions_html(),
        "</details>",
        "<h2>Claims of the paper, checked</h2>",
        f"<p class=note>Ties within {table.tie_tol:.0%}; verdicts are computed from this run.</p>",
        _claims_html(claims),
    ]
    if sensitivity:
        body.append("<h2>Sensitivity: how much the verdicts depend on h and switching</h2>")
        ids = [c["id"] for c in claims]
        rows = []
        classes: dict[int, dict[int, str]] = {}
        for i, cid in enumerate(ids):
            row = [cid]
            for j, s in enumerate(sensitivity.values()):
                v = next((c["verdict"] for c in s["claims"] if c["id"] == cid), "n/a")
                row.append(v)
                classes.setdefault(i, {})[j + 1] = _VERDICT_CLASS.get(v, "")
            rows.append(row)
        body.append(_html_table(["claim", *sensitivity], rows, classes))
        for label, s in sensitivity.items():
            body += [f"<h3>{_e(label)}</h3>", _html_table(*_metrics_rows(s["metrics"]))]
    body.append("<h2>Figures</h2>")
    body += [_figure(out_dir / name, title) for name, title in FIGURES.items()]
    return _page(f"smctrack reproduction: {scenario.name}", body)


def compare_html(doc: dict, path_figs: dict, bar_figs: dict) -> str:
    """report.html of ``compare``: the ranking, per-trajectory tables, overlays and bar charts."""
    body = [
        f"<h1>Controller comparison: {_e(doc['scenario'])}</h1>",
        f"<p>{_e(_what_ran(doc))}, "
        f"final time {doc['final_time']:g} s, control period {doc['period']:g} s, "
        f"{_e(_what_is_shared(doc))}; start pose <code>{_e(doc['initial'])}</code> to "
        "each path.</p>",
        f"<p class=note>{_e(RANKING_RULE)} Ranked metrics: "
        f"{_e(', '.join(doc['ranking']['keys']))}; tie tolerance "
        f"{100 * doc['ranking']['tie_tolerance']:g} %.</p>",
        "<h2>Overall ranking</h2>",
    ]
    if "conditions" in doc:
        body[-1:-1] = [
            "<h2>Conditions</h2>",
            f"<p class=note>{_e(CONDITIONS_RULE)}</p>",
            _html_table(*_conditions_rows(doc)),
        ]
    head, rows = _compare_overview_rows(doc)
    body.append(_html_table(head, rows, row_classes=_ref_rows(rows)))
    if "conditions" in doc:
        head, rows = _error_rows(doc)
        body += ["<h2>RMS position error [m] per case</h2>", _html_table(head, rows)]
        slip = _slip_rows(doc)
        if slip:
            body += [
                "<h2>RMS wheel slip [m/s] per case (not ranked)</h2>",
                f"<p class=note>{_e(SLIP_NOTE)}</p>",
                _html_table(*slip),
            ]
    body += [f"<p class=note>{_e(line)}</p>" for line in _reference_lines(doc) if line]
    body += ["<details><summary>Metric definitions</summary>", _definitions_html(), "</details>"]
    for t in doc["metrics"]:
        traj, kind, cond = _case_title(doc, t)
        head, rows = _compare_traj_rows(doc, t)
        classes = {i: {2: "diverged"} for i, r in enumerate(rows) if r[2].startswith("diverged")}
        body += [
            f"<h2>Trajectory <code>{_e(traj)}</code> ({_e(kind)})"
            + (f", condition {_e(cond)}" if cond else "")
            + "</h2>",
            _html_table(head, rows, classes, _ref_rows(rows)),
        ]
        if t in path_figs:
            body.append(
                _figure(path_figs[t], f"Paths on {traj}" + (f", condition {cond}" if cond else ""))
            )
    if bar_figs:
        body.append("<h2>Metrics per trajectory</h2>")
        body += [_figure(p, METRICS[k].name if k in METRICS else k) for k, p in bar_figs.items()]
    return _page(f"smctrack compare: {doc['scenario']}", body)

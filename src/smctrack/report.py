"""Markdown tables and the study report.  Reads metrics and claims; never simulates."""

from __future__ import annotations

from .claims import REL_TOL
from .metrics import METRIC_KEYS
from .plots import FIGURES, TITLES

__all__ = ["table_i_markdown", "metrics_table_markdown", "study_markdown"]

ORDER = ("tntsm", "nftsm", "ntsm")


def _g(x) -> str:
    return "n/a" if x is None else f"{x:.4g}"


def table_i_markdown(metrics: dict) -> str:
    """Our Table I beside the paper's (same rows and columns as the paper)."""
    from .study import PAPER_TABLE_I

    cols = ("iae_u", "iae_w", "isv_l", "isv_r")
    heads = ("IAE (u_d - u)", "IAE (w_d - w)", "ISV tau_l", "ISV tau_r")
    lines = [
        "# Table I: quantitative analysis under uncertainties and external disturbances",
        "",
        "smctrack's values (this run) and, in brackets, the paper's.  IAE = integral |V_d - V| dt "
        "[m, rad]; ISV = integral tau^2 dt [N^2 m^2 s].",
        "",
        "| controller | " + " | ".join(heads) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for k in ORDER:
        if k not in metrics:
            continue
        cells = [f"{_g(metrics[k][c])} ({PAPER_TABLE_I[k][c]})" for c in cols]
        lines.append(f"| {TITLES[k]} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def metrics_table_markdown(metrics: dict) -> str:
    lines = ["| controller | " + " | ".join(METRIC_KEYS) + " | status |",
             "|---|" + "---|" * (len(METRIC_KEYS) + 1)]
    for k, m in metrics.items():
        lines.append(f"| {TITLES.get(k, k)} | " + " | ".join(_g(m[c]) for c in METRIC_KEYS)
                     + f" | {m['status']} |")
    return "\n".join(lines) + "\n"


def _ranking(metrics: dict, key: str) -> str:
    vals = [(m[key], k) for k, m in metrics.items() if m[key] is not None]
    return " < ".join(TITLES.get(k, k) for _, k in sorted(vals))


def study_markdown(scenario, metrics: dict, claims: list, sensitivity: dict) -> str:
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
        + "; ".join(f"{p.amplitude:g} on {p.channel} for {p.start:g} <= t < "
                    f"{p.start + p.width:g} s" for p in scenario.disturbance.pulses),
        "",
        "### Assumptions (the paper leaves these open)",
        "",
    ]
    lines += [f"- `{k}`: {v}" for k, v in scenario.assumptions.items()]
    lines += ["", table_i_markdown(metrics).replace("# Table I", "## Table I", 1), "",
              "## All metrics", "", metrics_table_markdown(metrics),
              "Definitions: see `smctrack.metrics` (IAE trapezoidal; ISV exact for held torques; "
              "chattering = total variation of the torques per second, mean of both wheels).", "",
              "## Claims", "", f"Ties within {REL_TOL:.0%}; criteria and numbers in `claims.md`.",
              "", "| claim | verdict |", "|---|---|"]
    lines += [f"| {c['claim']} | **{c['verdict']}** |" for c in claims]
    if sensitivity:
        keys = [c["id"] for c in claims]
        lines += ["", "## Sensitivity: how much the ranking depends on h and switching", "",
                  "Ranking (lowest first) per metric and the claim verdicts, for each variant:", "",
                  "| variant | IAE u | IAE w | ISV r | ISV l | peak torque |",
                  "|---|---|---|---|---|---|"]
        for label, s in sensitivity.items():
            m = s["metrics"]
            lines.append(f"| {label} | " + " | ".join(
                _ranking(m, k) for k in ("iae_u", "iae_w", "isv_r", "isv_l", "peak_abs_torque"))
                + " |")
        lines += ["", "| claim | " + " | ".join(sensitivity) + " |",
                  "|---|" + "---|" * len(sensitivity)]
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
    lines += [f"- [{title}]({name})" for name, title in FIGURES.items()]
    lines.append("")
    return "\n".join(lines)

"""The paper's claims (abstract, section V, conclusion) as verdicts computed from a run.

Each claim compares the proposed T-NTSM with NTSM and NFTSM on the same plant, reference and
disturbances.  A comparison "A lower than B" counts as lower only when A < (1 - REL_TOL) B and as
higher when A > (1 + REL_TOL) B; otherwise it is a tie.  Verdicts are ``holds``, ``does not hold``
or ``inconclusive``; each comes with its criterion and the numbers behind it.  Nothing here is
tuned toward the paper: the thresholds are fixed below and documented in the report.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..engine.metrics import compute_metrics
from ..engine.result import Result
from .paper import BASELINES, PROPOSED

__all__ = [
    "evaluate_claims",
    "claims_markdown",
    "ClaimInputs",
    "CLAIM_CHECKS",
    "REL_TOL",
    "SURFACE_BAND",
]

REL_TOL = 0.01  # ties within 1 %
SURFACE_BAND = 0.01  # |s| below this counts as "on the surface" (finite-time convergence)
INITIAL_WINDOW = 1.0  # s, "beginning of the robot motion"
RECOVERY = 1.0  # s after a pulse ends that still counts as its response
POSITION_TOL = 0.01  # m, settling band of the position error

HOLDS, FAILS, UNSURE = "holds", "does not hold", "inconclusive"
OTHERS = BASELINES


def _cmp(a: float | None, b: float | None) -> str:
    if a is None or b is None:  # a metric that overflowed: no comparison
        return "n/a"
    if a < (1.0 - REL_TOL) * b:
        return "lower"
    if a > (1.0 + REL_TOL) * b:
        return "higher"
    return "tie"


def _lower_verdict(values: dict[str, dict[str, float]], keys) -> tuple[str, dict]:
    """T-NTSM lower than both others on every key -> holds; any higher -> does not hold."""
    outcomes = {}
    for k in keys:
        for o in OTHERS:
            outcomes[f"{k}: tntsm vs {o}"] = _cmp(values[PROPOSED][k], values[o][k])
    if all(v == "lower" for v in outcomes.values()):
        return HOLDS, outcomes
    if any(v == "higher" for v in outcomes.values()):
        return FAILS, outcomes
    return UNSURE, outcomes


def _window(r: Result, a: float, b: float) -> np.ndarray:
    return (r.t >= a) & (r.t < b)


def _reach_time(r: Result, t_end: float) -> float | None:
    """First time after which max |s| stays within SURFACE_BAND up to t_end (None: never)."""
    sel = r.t < t_end
    inside = np.max(np.abs(r.surface[sel]), axis=1) <= SURFACE_BAND
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    return float(r.t[0] if outside.size == 0 else r.t[outside[-1] + 1])


def _settling_time(r: Result) -> float | None:
    """First time after which the position error stays below POSITION_TOL (None: never)."""
    pe = r.position_error
    if pe[-1] >= POSITION_TOL:
        return None
    above = np.flatnonzero(pe >= POSITION_TOL)
    return float(r.t[0] if above.size == 0 else r.t[above[-1] + 1])


@dataclass(frozen=True)
class ClaimInputs:
    """What the claims read: the finished runs of the paper's controllers by label, their
    metrics, the end time, the disturbance pulses the runs saw and the plant's true d."""

    results: dict[str, Result]
    metrics: dict[str, dict]
    t_end: float
    pulses: list
    true_d: float | None
    names: tuple[str, ...] = (PROPOSED, *OTHERS)


def _claim(cid: str, claim: str, source: str, verdict: str, criterion: str, evidence) -> dict:
    return {
        "id": cid,
        "claim": claim,
        "source": source,
        "verdict": verdict,
        "criterion": criterion,
        "evidence": evidence,
    }


def _not_evaluated(results: dict[str, Result]) -> list:
    """The one verdict when a run did not finish."""
    bad = {k: r.status for k, r in results.items() if not r.ok}
    t_stop = {k: r.t_stop for k, r in results.items() if not r.ok}
    return [
        _claim(
            "all",
            "every claim (not evaluated: a run did not finish)",
            "-",
            UNSURE,
            "runs must finish",
            {"status": bad, "t_stop_s": t_stop},
        )
    ]


def claim_no_reaching_phase(c: ClaimInputs) -> dict:
    """1. T-NTSM starts on its surface and stays near it (abstract; Theorem 2)."""
    rt, rn = c.results[PROPOSED], c.results["ntsm"]
    s0_t = float(np.max(np.abs(rt.surface[0])))
    s0_n = float(np.max(np.abs(rn.surface[0])))
    w = _window(rt, rt.t[0], rt.t[0] + INITIAL_WINDOW)
    smax_t = float(np.max(np.abs(rt.surface[w])))
    ratio = smax_t / s0_n if s0_n > 0 else float("inf")
    if s0_t > 1e-9 or ratio >= 0.5:
        v = FAILS
    elif ratio <= 0.1:
        v = HOLDS
    else:
        v = UNSURE
    return _claim(
        "no_reaching_phase",
        "T-NTSM removes the reaching phase (starts and stays on its surface)",
        "abstract; Theorem 2",
        v,
        "s_T(0) = 0 and max |s_T| over the first second <= 0.1 x |s_NTSM(0)| (holds); "
        ">= 0.5 x or s_T(0) != 0 (does not hold)",
        {
            "tntsm_abs_s0": s0_t,
            "ntsm_abs_s0": s0_n,
            "tntsm_max_abs_s_first_second": smax_t,
            "ratio": ratio,
        },
    )


def _max_abs_s_before(r: Result, t_first: float) -> float:
    """max |s| over the last 3 s (at least one sample) before ``t_first``."""
    start = min(max(r.t[0], t_first - 3.0), t_first - r.period)
    return float(np.max(np.abs(r.surface[_window(r, start, t_first + 0.5 * r.period)])))


def claim_finite_time_convergence(c: ClaimInputs) -> dict:
    """2. Every surface reaches the band before the first disturbance (section V; Theorem 1)."""
    t_first = min((p.start for p in c.pulses), default=c.t_end)
    reach = {k: _reach_time(c.results[k], t_first) for k in c.names}
    band_before = {k: _max_abs_s_before(c.results[k], t_first) for k in c.names}
    v = HOLDS if all(r is not None for r in reach.values()) else FAILS
    return _claim(
        "finite_time_convergence",
        "the surfaces converge in finite time (Fig. 7)",
        "section V; Theorem 1",
        v,
        f"every controller brings max |s| within {SURFACE_BAND} and keeps it there before the "
        "first disturbance (a simulation can show arrival in a band, not finite time itself)",
        {"reach_time_s": reach, "max_abs_s_before_first_pulse": band_before},
    )


def claim_smaller_initial_torques(c: ClaimInputs) -> dict:
    """3. T-NTSM's peak torque over the first second is the lowest (section V; Table I)."""
    peak0 = {}
    for k in c.names:
        r = c.results[k]
        peak0[k] = float(np.max(np.abs(r.torque[_window(r, r.t[0], r.t[0] + INITIAL_WINDOW)])))
    v, out = _lower_verdict({k: {"peak": peak0[k]} for k in c.names}, ["peak"])
    return _claim(
        "smaller_initial_torques",
        "T-NTSM produces smaller torques at the beginning of the motion",
        "section V; Table I",
        v,
        "peak |tau| over the first second lower than NTSM's and NFTSM's",
        {"peak_abs_torque_first_second": peak0, "comparison": out},
    )


def claim_lower_iae(c: ClaimInputs) -> dict:
    """4. Table I: lower IAE of the velocity errors."""
    m = c.metrics
    v, out = _lower_verdict(m, ["iae_u", "iae_w"])
    return _claim(
        "lower_iae",
        "T-NTSM gives lower IAE of the velocity errors (Table I)",
        "section V",
        v,
        "iae_u and iae_w lower than NTSM's and NFTSM's",
        {
            "iae_u": {k: m[k]["iae_u"] for k in c.names},
            "iae_w": {k: m[k]["iae_w"] for k in c.names},
            "comparison": out,
        },
    )


def claim_lower_isv(c: ClaimInputs) -> dict:
    """5. Table I: lower ISV of the torques."""
    m = c.metrics
    v, out = _lower_verdict(m, ["isv_r", "isv_l"])
    return _claim(
        "lower_isv",
        "T-NTSM gives lower ISV of the torques (Table I)",
        "section V; abstract",
        v,
        "isv_r and isv_l lower than NTSM's and NFTSM's",
        {
            "isv_r": {k: m[k]["isv_r"] for k in c.names},
            "isv_l": {k: m[k]["isv_l"] for k in c.names},
            "comparison": out,
        },
    )


def claim_lower_tracking_error(c: ClaimInputs) -> dict:
    """6. Lower posture tracking errors (Fig. 3)."""
    m = c.metrics
    v, out = _lower_verdict(m, ["rms_position_error"])
    return _claim(
        "lower_tracking_error",
        "T-NTSM's posture tracking errors are lower (Fig. 3)",
        "section V",
        v,
        "RMS position error lower than NTSM's and NFTSM's",
        {
            "rms_position_error": {k: m[k]["rms_position_error"] for k in c.names},
            "final_position_error": {k: m[k]["final_position_error"] for k in c.names},
            "comparison": out,
        },
    )


def claim_disturbance_peaks_removed(c: ClaimInputs) -> dict:
    """7. The velocity peaks under the disturbance pulses are removed (Figs. 4-6)."""
    if not c.pulses:
        return _claim(
            "disturbance_peaks_removed",
            "velocity peaks under the pulses are removed by T-NTSM",
            "section V",
            UNSURE,
            "needs disturbance pulses",
            {},
        )
    peaks: dict[str, list[float]] = {}
    tq: dict[str, list[float]] = {}
    for k in c.names:
        r = c.results[k]
        peaks[k], tq[k] = [], []
        for p in c.pulses:
            sel = _window(r, p.start, p.start + p.width + RECOVERY)
            peaks[k].append(float(np.max(np.abs(r.eps2[sel]))) if sel.any() else 0.0)
            tq[k].append(float(np.max(np.abs(r.torque[sel]))) if sel.any() else 0.0)
    ratios = [
        peaks[PROPOSED][i] / max(peaks["ntsm"][i], peaks["nftsm"][i], 1e-300)
        for i in range(len(c.pulses))
    ]
    if all(x <= 0.5 for x in ratios):
        v = HOLDS
    elif any(x >= 0.9 for x in ratios):
        v = FAILS
    else:
        v = UNSURE
    return _claim(
        "disturbance_peaks_removed",
        "the velocity peaks at the pulses (10 s, 17 s) are removed by T-NTSM (Figs. 4-6)",
        "section V",
        v,
        "peak |V_d - V| during each pulse (+1 s) for T-NTSM <= 0.5 x the larger of NTSM/NFTSM "
        "(holds); >= 0.9 x for any pulse (does not hold)",
        {
            "pulse_windows": [[p.start, p.start + p.width + RECOVERY] for p in c.pulses],
            "peak_abs_eps2": peaks,
            "peak_abs_torque": tq,
            "ratio_tntsm_to_worst": ratios,
        },
    )


def claim_smooth_torques(c: ClaimInputs) -> dict:
    """8. Smooth torques (Fig. 6): lower chattering."""
    m = c.metrics
    v, out = _lower_verdict(m, ["chattering"])
    return _claim(
        "smooth_torques",
        "T-NTSM's torques are smooth (Fig. 6)",
        "section V",
        v,
        "chattering (total variation of the torques per second) lower than NTSM's and NFTSM's",
        {"chattering": {k: m[k]["chattering"] for k in c.names}, "comparison": out},
    )


def claim_faster_convergence(c: ClaimInputs) -> dict:
    """9. Faster convergence (conclusion): shorter settling time of the position error."""
    st = {k: _settling_time(c.results[k]) for k in c.names}
    if any(x is None for x in st.values()):
        v = FAILS if st[PROPOSED] is None else UNSURE
        out: dict = {}
    else:
        v, out = _lower_verdict({k: {"t": t} for k, t in st.items() if t is not None}, ["t"])
    return _claim(
        "faster_convergence",
        "T-NTSM converges faster than NTSM and NFTSM",
        "conclusion",
        v,
        f"time after which the position error stays below {POSITION_TOL} m is shorter",
        {"settling_time_s": st, "comparison": out},
    )


def claim_d_estimated(c: ClaimInputs) -> dict:
    """10. The adaptive kinematic law estimates d (section III; introduction)."""
    if c.true_d is None:
        return _claim(
            "d_estimated",
            "the adaptive law estimates d",
            "section III; introduction",
            UNSURE,
            "needs the true d",
            {},
        )
    true_d = c.true_d
    dh = {k: float(c.results[k].dhat[-1]) for k in c.names}
    err = {k: abs(dh[k] - true_d) / true_d for k in c.names}
    v = HOLDS if all(e <= 0.1 for e in err.values()) else FAILS
    return _claim(
        "d_estimated",
        "the adaptive kinematic law estimates d",
        "section III; introduction",
        v,
        "|dhat(t_f) - d| <= 10 % of d for every controller",
        {"true_d": true_d, "dhat_final": dh, "relative_error": err},
    )


#: the checks, in the order of the report: each takes :class:`ClaimInputs`, gives one verdict
CLAIM_CHECKS: tuple[Callable[[ClaimInputs], dict], ...] = (
    claim_no_reaching_phase,
    claim_finite_time_convergence,
    claim_smaller_initial_torques,
    claim_lower_iae,
    claim_lower_isv,
    claim_lower_tracking_error,
    claim_disturbance_peaks_removed,
    claim_smooth_torques,
    claim_faster_convergence,
    claim_d_estimated,
)


def evaluate_claims(results: dict[str, Result], pulses=(), true_d: float | None = None) -> list:
    """Verdicts for the paper's claims (:data:`CLAIM_CHECKS`); ``results`` maps ntsm / nftsm /
    tntsm to their runs.

    ``pulses`` are the disturbance pulses (objects with start and width); ``true_d`` the plant's d.
    """
    missing = {PROPOSED, *OTHERS} - set(results)
    if missing:
        raise ValueError(f"claims: need runs of ntsm, nftsm and tntsm; missing {sorted(missing)}")
    if any(not results[k].ok for k in (PROPOSED, *OTHERS)):
        return _not_evaluated(results)
    t_end = float(results[PROPOSED].t[-1])
    inputs = ClaimInputs(
        results=results,
        metrics={k: compute_metrics(results[k]) for k in (PROPOSED, *OTHERS)},
        t_end=t_end,
        pulses=[p for p in pulses if p.start < t_end],  # only pulses the run actually saw
        true_d=true_d,
    )
    return [check(inputs) for check in CLAIM_CHECKS]


def _fmt(x) -> str:
    if isinstance(x, float):
        return f"{x:.4g}"
    if isinstance(x, dict):
        return "; ".join(f"{k}: {_fmt(v)}" for k, v in x.items())
    if isinstance(x, list | tuple):
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    return str(x)


def claims_markdown(
    claims: list,
    title: str = "Claims of the paper, checked",
    columns: dict[str, list] | None = None,
) -> str:
    """``claims`` (:func:`evaluate_claims`) as Markdown: the summary table, then each claim's
    criterion and evidence.  ``columns``: more verdicts of the same claims, header -> claims
    (e.g. the claims re-checked with the realism pack, :func:`smctrack.studies.reproduce.
    realism_claims`), as further columns of the summary table and a section of their own."""
    columns = columns or {}
    lines = [
        f"# {title}",
        "",
        f"Ties: within {REL_TOL:.0%}. Verdicts are computed from the run; see `claims.json`.",
        "",
        "| claim | source | verdict |" + "".join(f" {h} |" for h in columns),
        "|---|---|---|" + "---|" * len(columns),
    ]
    by_id = {h: {c["id"]: c["verdict"] for c in cs} for h, cs in columns.items()}
    lines += [
        f"| {c['claim']} | {c['source']} | **{c['verdict']}** |"
        + "".join(f" {by_id[h].get(c['id'], '-')} |" for h in columns)
        for c in claims
    ]
    lines.append("")
    for c in claims:
        lines += [
            f"## {c['id']}: {c['verdict']}",
            "",
            f"*{c['claim']}* ({c['source']})",
            "",
            f"Criterion: {c['criterion']}",
            "",
        ]
        lines += [f"- {k}: {_fmt(v)}" for k, v in c["evidence"].items()]
        lines.append("")
    for h, cs in columns.items():
        lines += [f"## {h}", ""]
        for c in cs:
            lines += [f"### {c['id']}: {c['verdict']}", ""]
            lines += [f"- {k}: {_fmt(v)}" for k, v in c["evidence"].items()]
            lines.append("")
    return "\n".join(lines)

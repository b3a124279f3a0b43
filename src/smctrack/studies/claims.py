"""The paper's claims (abstract, section V, conclusion) as verdicts computed from a run.

Each claim compares the proposed T-NTSM with NTSM and NFTSM on the same plant, reference and
disturbances.  A comparison "A lower than B" counts as lower only when A < (1 - REL_TOL) B and as
higher when A > (1 + REL_TOL) B; otherwise it is a tie.  Verdicts are ``holds``, ``does not hold``
or ``inconclusive``; each comes with its criterion and the numbers behind it.  Nothing here is
tuned toward the paper: the thresholds are fixed below and documented in the report.
"""

from __future__ import annotations

import numpy as np

from ..metrics import compute_metrics
from ..result import Result
from .paper import BASELINES, PROPOSED

__all__ = ["evaluate_claims", "claims_markdown", "REL_TOL", "SURFACE_BAND"]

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


def evaluate_claims(results: dict[str, Result], pulses=(), true_d: float | None = None) -> list:
    """Verdicts for the paper's claims; ``results`` maps ntsm / nftsm / tntsm to their runs.

    ``pulses`` are the disturbance pulses (objects with start and width); ``true_d`` the plant's d.
    """
    missing = {PROPOSED, *OTHERS} - set(results)
    if missing:
        raise ValueError(f"claims: need runs of ntsm, nftsm and tntsm; missing {sorted(missing)}")
    if any(not results[k].ok for k in (PROPOSED, *OTHERS)):
        bad = {k: r.status for k, r in results.items() if not r.ok}
        t_stop = {k: r.t_stop for k, r in results.items() if not r.ok}
        return [
            {
                "id": "all",
                "claim": "every claim (not evaluated: a run did not finish)",
                "source": "-",
                "verdict": UNSURE,
                "criterion": "runs must finish",
                "evidence": {"status": bad, "t_stop_s": t_stop},
            }
        ]
    m = {k: compute_metrics(results[k]) for k in (PROPOSED, *OTHERS)}
    names = (PROPOSED, *OTHERS)
    t_end = float(results[PROPOSED].t[-1])
    pulses = [p for p in pulses if p.start < t_end]  # only pulses the run actually saw
    claims = []

    def add(cid, claim, source, verdict, criterion, evidence):
        claims.append(
            {
                "id": cid,
                "claim": claim,
                "source": source,
                "verdict": verdict,
                "criterion": criterion,
                "evidence": evidence,
            }
        )

    # 1. no reaching phase --------------------------------------------------------------
    rt, rn = results[PROPOSED], results["ntsm"]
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
    add(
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

    # 2. finite-time convergence of the surfaces ----------------------------------------
    t_first = min((p.start for p in pulses), default=t_end)
    reach = {k: _reach_time(results[k], t_first) for k in names}
    band_before = {
        k: float(
            np.max(
                np.abs(
                    results[k].surface[
                        _window(
                            results[k],
                            min(max(results[k].t[0], t_first - 3.0), t_first - results[k].period),
                            t_first + 0.5 * results[k].period,
                        )
                    ]
                )
            )
        )
        for k in names
    }
    v = HOLDS if all(r is not None for r in reach.values()) else FAILS
    add(
        "finite_time_convergence",
        "the surfaces converge in finite time (Fig. 7)",
        "section V; Theorem 1",
        v,
        f"every controller brings max |s| within {SURFACE_BAND} and keeps it there before the "
        "first disturbance (a simulation can show arrival in a band, not finite time itself)",
        {"reach_time_s": reach, "max_abs_s_before_first_pulse": band_before},
    )

    # 3. smaller initial torques ---------------------------------------------------------
    peak0 = {
        k: float(
            np.max(
                np.abs(
                    results[k].torque[
                        _window(results[k], results[k].t[0], results[k].t[0] + INITIAL_WINDOW)
                    ]
                )
            )
        )
        for k in names
    }
    v, out = _lower_verdict({k: {"peak": peak0[k]} for k in names}, ["peak"])
    add(
        "smaller_initial_torques",
        "T-NTSM produces smaller torques at the beginning of the motion",
        "section V; Table I",
        v,
        "peak |tau| over the first second lower than NTSM's and NFTSM's",
        {"peak_abs_torque_first_second": peak0, "comparison": out},
    )

    # 4./5. Table I ------------------------------------------------------------------------
    v, out = _lower_verdict(m, ["iae_u", "iae_w"])
    add(
        "lower_iae",
        "T-NTSM gives lower IAE of the velocity errors (Table I)",
        "section V",
        v,
        "iae_u and iae_w lower than NTSM's and NFTSM's",
        {
            "iae_u": {k: m[k]["iae_u"] for k in names},
            "iae_w": {k: m[k]["iae_w"] for k in names},
            "comparison": out,
        },
    )
    v, out = _lower_verdict(m, ["isv_r", "isv_l"])
    add(
        "lower_isv",
        "T-NTSM gives lower ISV of the torques (Table I)",
        "section V; abstract",
        v,
        "isv_r and isv_l lower than NTSM's and NFTSM's",
        {
            "isv_r": {k: m[k]["isv_r"] for k in names},
            "isv_l": {k: m[k]["isv_l"] for k in names},
            "comparison": out,
        },
    )

    # 6. posture tracking errors lower (Fig. 3) ----------------------------------------------
    v, out = _lower_verdict(m, ["rms_position_error"])
    add(
        "lower_tracking_error",
        "T-NTSM's posture tracking errors are lower (Fig. 3)",
        "section V",
        v,
        "RMS position error lower than NTSM's and NFTSM's",
        {
            "rms_position_error": {k: m[k]["rms_position_error"] for k in names},
            "final_position_error": {k: m[k]["final_position_error"] for k in names},
            "comparison": out,
        },
    )

    # 7. disturbance peaks removed -------------------------------------------------------------
    if not pulses:
        add(
            "disturbance_peaks_removed",
            "velocity peaks under the pulses are removed by T-NTSM",
            "section V",
            UNSURE,
            "needs disturbance pulses",
            {},
        )
    else:
        peaks: dict[str, list[float]] = {}
        tq: dict[str, list[float]] = {}
        for k in names:
            r = results[k]
            peaks[k], tq[k] = [], []
            for p in pulses:
                sel = _window(r, p.start, p.start + p.width + RECOVERY)
                peaks[k].append(float(np.max(np.abs(r.eps2[sel]))) if sel.any() else 0.0)
                tq[k].append(float(np.max(np.abs(r.torque[sel]))) if sel.any() else 0.0)
        ratios = [
            peaks[PROPOSED][i] / max(peaks["ntsm"][i], peaks["nftsm"][i], 1e-300)
            for i in range(len(pulses))
        ]
        if all(x <= 0.5 for x in ratios):
            v = HOLDS
        elif any(x >= 0.9 for x in ratios):
            v = FAILS
        else:
            v = UNSURE
        add(
            "disturbance_peaks_removed",
            "the velocity peaks at the pulses (10 s, 17 s) are removed by T-NTSM (Figs. 4-6)",
            "section V",
            v,
            "peak |V_d - V| during each pulse (+1 s) for T-NTSM <= 0.5 x the larger of NTSM/NFTSM "
            "(holds); >= 0.9 x for any pulse (does not hold)",
            {
                "pulse_windows": [[p.start, p.start + p.width + RECOVERY] for p in pulses],
                "peak_abs_eps2": peaks,
                "peak_abs_torque": tq,
                "ratio_tntsm_to_worst": ratios,
            },
        )

    # 8. smooth torques ---------------------------------------------------------------------
    v, out = _lower_verdict(m, ["chattering"])
    add(
        "smooth_torques",
        "T-NTSM's torques are smooth (Fig. 6)",
        "section V",
        v,
        "chattering (total variation of the torques per second) lower than NTSM's and NFTSM's",
        {"chattering": {k: m[k]["chattering"] for k in names}, "comparison": out},
    )

    # 9. faster convergence ---------------------------------------------------------------------
    st = {k: _settling_time(results[k]) for k in names}
    if any(x is None for x in st.values()):
        v = FAILS if st[PROPOSED] is None else UNSURE
        out = {}
    else:
        v, out = _lower_verdict({k: {"t": t} for k, t in st.items() if t is not None}, ["t"])
    add(
        "faster_convergence",
        "T-NTSM converges faster than NTSM and NFTSM",
        "conclusion",
        v,
        f"time after which the position error stays below {POSITION_TOL} m is shorter",
        {"settling_time_s": st, "comparison": out},
    )

    # 10. d estimated --------------------------------------------------------------------
    if true_d is None:
        add(
            "d_estimated",
            "the adaptive law estimates d",
            "section III; introduction",
            UNSURE,
            "needs the true d",
            {},
        )
    else:
        dh = {k: float(results[k].dhat[-1]) for k in names}
        err = {k: abs(dh[k] - true_d) / true_d for k in names}
        v = HOLDS if all(e <= 0.1 for e in err.values()) else FAILS
        add(
            "d_estimated",
            "the adaptive kinematic law estimates d",
            "section III; introduction",
            v,
            "|dhat(t_f) - d| <= 10 % of d for every controller",
            {"true_d": true_d, "dhat_final": dh, "relative_error": err},
        )
    return claims


def _fmt(x) -> str:
    if isinstance(x, float):
        return f"{x:.4g}"
    if isinstance(x, dict):
        return "; ".join(f"{k}: {_fmt(v)}" for k, v in x.items())
    if isinstance(x, list | tuple):
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    return str(x)


def claims_markdown(claims: list, title: str = "Claims of the paper, checked") -> str:
    lines = [
        f"# {title}",
        "",
        f"Ties: within {REL_TOL:.0%}. Verdicts are computed from the run; see `claims.json`.",
        "",
        "| claim | source | verdict |",
        "|---|---|---|",
    ]
    lines += [f"| {c['claim']} | {c['source']} | **{c['verdict']}** |" for c in claims]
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
    return "\n".join(lines)

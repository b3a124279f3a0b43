"""The files of ``smctrack tune``'s results: trials.csv (and .parquet), validation.md, the
figures (history, Pareto front, parameter importance) and report.html.

Imports nothing of :mod:`smctrack.studies`: a run (:class:`TuneRunData`, e.g.
:class:`smctrack.studies.tune.TuneRun`), the ``[tune]`` table, the objective's metric names
and the columns' units come in as data."""

from __future__ import annotations

import csv
import io
import warnings
from pathlib import Path
from typing import Any, Protocol

import numpy as np


class _Scales(Protocol):
    @property
    def unscaled(self) -> tuple[str, ...]: ...


class TuneRunData(Protocol):
    """What the writers read of one controller's tuning (:class:`smctrack.studies.tune.TuneRun`
    is one): the controller's label, the Optuna study, the best trials' numbers and their
    held-out scores beside the untuned gains', and the metrics whose scale fell back to 1."""

    label: str
    study: Any
    best_numbers: list[int]
    validation: list[dict]
    untuned_validation: dict

    @property
    def objective(self) -> _Scales: ...


def trial_draws(t, metrics: tuple[str, ...]) -> tuple[int | None, int | None, dict[str, float]]:
    """(diverged, saturated, risk per metric of ``metrics``) of a stored trial: its scalar
    attributes (:func:`smctrack.studies.tune_objective.score_attrs`), or the one ``draws``
    attribute of studies written before them."""
    old = t.user_attrs.get("draws")
    if isinstance(old, dict):
        return old.get("diverged"), old.get("saturated"), dict(old.get("risk", {}))
    a = t.user_attrs
    risk = {k: a[f"risk_{k}"] for k in metrics if f"risk_{k}" in a}
    return a.get("diverged"), a.get("saturated"), risk


def finished_trials(study) -> list:
    """The study's trials that finished (not those another process is still running)."""
    return [t for t in study.get_trials(deepcopy=False) if t.state.is_finished()]


#: the reason of a failed trial that did not record one: Optuna failed it when its process
#: stopped sending heartbeats (a shared --storage)
STALE_REASON = "no heartbeat (its process died)"


def _fail_reason(t) -> str:
    reason = t.user_attrs.get("fail_reason", "")
    return reason or (STALE_REASON if t.state.name == "FAIL" else "")


def trials_csv(run: TuneRunData, names: tuple[str, ...], metrics: tuple[str, ...]) -> str:
    """Every finished trial: number, state, objective values (``names``), risk per metric (of
    ``metrics``), draws, gains, reason."""
    trials = finished_trials(run.study)
    params = sorted({k for t in trials for k in t.params})
    cols = [
        "number",
        "state",
        *names,
        *(f"risk_{k}" for k in metrics),
        "diverged",
        "saturated",
        *params,
        "seconds",
        "fail_reason",
    ]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for t in trials:
        vals = t.values or [None] * len(names)
        diverged, saturated, r = trial_draws(t, metrics)
        dur = t.duration.total_seconds() if t.duration is not None else None
        w.writerow(
            [
                t.number,
                t.state.name,
                *vals,
                *(r.get(k) for k in metrics),
                diverged,
                saturated,
                *(t.params.get(k) for k in params),
                dur,
                _fail_reason(t),
            ]
        )
    return buf.getvalue()


#: the integer columns of trials.csv (int64 in trials.parquet; empty where a trial failed
#: before its draws ran)
TRIALS_INTEGERS = ("number", "diverged", "saturated")


def validation_markdown(
    run: TuneRunData,
    spec: Any,
    names: tuple[str, ...],
    plant: str | None = None,
    scaled: str | None = None,
) -> str:
    """validation.md: the held-out scores of the untuned and the best trials' gains
    (``spec``: the ``[tune]`` table the run was made with; ``plant``: the plant the scores are
    of, named in the title, e.g. ``"reduced"`` for a MuJoCo tune's second table; ``scaled``:
    what the scores are scaled by, in the title when not the tuning scales)."""
    o = spec.objective
    what = f"{o.risk}" + ("" if o.risk == "mean" else f" at level {o.level:g}")
    on = ("" if plant is None else f", on the {plant} plant") + (
        "" if scaled is None else f" ({scaled})"
    )
    lines = [
        f"# Held-out validation: {run.label}{on}",
        "",
        f"{spec.validation_draws} fresh draws of [sweep.vary] (seed {spec.held_out_seed}; the "
        f"tuning used seed {spec.seed}); risk measure: {what}; lower is better.",
        "",
        "| gains | "
        + " | ".join(names)
        + " | diverged | saturated | "
        + " | ".join(f"mean {k}" for k in ("rms_position_error", "isv", "chattering"))
        + " |",
        "|---|" + "---|" * (len(names) + 5),
    ]

    def row(title, d):
        means = [d["mean"].get(k) for k in ("rms_position_error", "isv", "chattering")]
        return (
            f"| {title} | "
            + " | ".join(f"{v:.4g}" for v in d["values"])
            + f" | {d['diverged']}/{d['draws']} | {d['saturated']}/{d['draws']} | "
            + " | ".join("-" if v is None else f"{v:.4g}" for v in means)
            + " |"
        )

    lines.append(row("untuned (the scenario's)", run.untuned_validation))
    for n, d in zip(run.best_numbers, run.validation, strict=True):
        lines.append(row(f"tuned (trial {n})", d))
    used = set(o.pareto or ()) | {k for k, w in o.weights.items() if w > 0}
    flat = [k for k in run.objective.unscaled if k in used]
    if flat:
        lines += [
            "",
            f"Note: the scale of {', '.join(flat)} is 1.0 (unnormalised): every tuning draw "
            "diverged with the untuned gains, or the metric's mean was 0.",
        ]
    return "\n".join(lines) + "\n"


def _history_png(run: TuneRunData, path: Path, names) -> Path:
    """Score per trial and the running best; trials without a score (failed: every draw
    diverged, invalid gains, interrupted) are marked at the top of each panel."""
    from matplotlib.ticker import MaxNLocator

    from . import style
    from .plots import _legend_below, _plt, _save

    plt = _plt()
    every = run.study.get_trials(deepcopy=False)
    trials = [t for t in every if t.values is not None]
    failed = np.array([t.number for t in every if t.values is None and t.state.name != "RUNNING"])
    with style.context():
        fig, axes = plt.subplots(
            len(names),
            1,
            figsize=(style.SINGLE_COLUMN, 1.7 * len(names) + 0.7),
            squeeze=False,
            sharex=True,
        )
        for j, (ax, name) in enumerate(zip(axes[:, 0], names, strict=True)):
            x = np.array([t.number for t in trials])
            y = np.array([t.values[j] for t in trials])
            ax.plot(x, y, ls="", marker="o", ms=3, alpha=0.7, color="#1f77b4", label="trial")
            if y.size:
                best = np.minimum.accumulate(y)
                ax.step(x, best, where="post", color="#d62728", label="running best")
                pos = y[np.isfinite(y) & (y > 0)]
                if pos.size and pos.max() > 20 * pos.min():  # decades: log, plain tick labels
                    ax.set_yscale("log")
                    ax.yaxis.set_minor_formatter(style.eng_formatter())
                ax.yaxis.set_major_formatter(style.eng_formatter())
            if failed.size:
                ax.plot(
                    failed,
                    np.full(failed.size, 0.97),
                    ls="",
                    marker="x",
                    ms=5,
                    mew=1.3,
                    color="#c00000",
                    transform=ax.get_xaxis_transform(),
                    clip_on=False,
                    label=f"failed, no score ({failed.size})",
                )
            ax.set_ylabel(f"{name} (lower is better)")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        axes[-1, 0].set_xlabel("trial")
        _legend_below(fig, ncol=3)
        return _save(fig, path)


def _pareto_png(run: TuneRunData, path: Path, names) -> Path:
    from . import style
    from .plots import _plt, _save

    plt = _plt()
    trials = [t for t in run.study.get_trials(deepcopy=False) if t.values is not None]
    front = {t.number for t in run.study.best_trials}
    fig, ax = plt.subplots(figsize=(style.SINGLE_COLUMN, 3.0))
    v = np.array([t.values for t in trials])
    on = np.array([t.number in front for t in trials])
    c = v[:, 2] if v.shape[1] > 2 else None
    ax.scatter(
        v[~on, 0], v[~on, 1], s=10, alpha=0.4, c=None if c is None else c[~on], label="trial"
    )
    ax.scatter(v[on, 0], v[on, 1], s=30, color="C3", label="Pareto front")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.legend()
    ax.set_title(f"tune {run.label}: Pareto front")
    return _save(fig, path)


def _importance_png(run: TuneRunData, path: Path) -> Path:
    import optuna

    from . import style
    from .plots import _plt, _save

    plt = _plt()
    fig, ax = plt.subplots(figsize=(style.SINGLE_COLUMN, 2.6))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # PED-ANOVA's note on "low targets"
            imp = optuna.importance.get_param_importances(
                run.study,
                evaluator=optuna.importance.PedAnovaImportanceEvaluator(),
                target=(lambda t: t.values[0]) if len(run.study.directions) > 1 else None,
            )
    except (ValueError, RuntimeError, ZeroDivisionError) as exc:
        imp = {}
        ax.text(0.5, 0.5, f"no importance: {exc}"[:80], ha="center", wrap=True)
    names = list(imp)[::-1]
    ax.barh(names, [imp[k] for k in names])
    ax.set_xlabel("importance (PED-ANOVA)")
    ax.set_title(f"tune {run.label}: parameter importance")
    return _save(fig, path)


def tune_html(doc: dict, spec: Any, untuned: dict[str, dict], folders: dict[str, Path]) -> str:
    """report.html of ``tune``: per controller the held-out table, the tuned gains beside the
    scenario's (``untuned``: label -> the scenario's law as JSON data; ``spec``: the ``[tune]``
    table), and the figures (embedded), in the style of the other reports."""
    from .report import _e, _figure, _html_table, _page

    o = spec.objective
    what = o.risk + ("" if o.risk == "mean" else f" at level {o.level:g}")
    terms = " + ".join(f"{w:g} {k}/s_{k}" for k, w in o.weights.items() if w > 0)
    body = [
        f"<h1>Gain tuning: {_e(doc['scenario'])}</h1>",
        f"<p>{doc['trials']} trials per controller ({_e(doc['sampler'])} sampler, seed "
        f"{doc['seed']}), each on the same {doc['draws']} draws of [sweep.vary]; held-out: "
        f"{spec.validation_draws} draws with seed {spec.held_out_seed}.</p>",
        "<p class=note>Objective: "
        + (
            f"risk ({_e(what)}) of J = {_e(terms)}"
            if o.pareto is None
            else f"Pareto front of {_e(', '.join(o.pareto))}, each by its risk ({_e(what)})"
        )
        + f"; a diverged draw costs {o.diverged_penalty:g}, saturation "
        f"{o.saturated_penalty:g} x the fraction of samples at the limit; lower is better "
        "(docs/tuning.md).</p>",
    ]
    if "compare" in doc:
        body.append(
            '<p>Comparison on the tuned gains: <a href="compare/report.html">'
            "compare/report.html</a>.</p>"
        )
    for lab, d in doc["controllers"].items():
        v = d["validation"]
        head = [
            "gains",
            *d["objectives"],
            "diverged",
            "saturated",
            "mean rms_position_error",
            "mean isv",
            "mean chattering",
        ]

        def row(title, x):
            means = [x["mean"].get(k) for k in ("rms_position_error", "isv", "chattering")]
            return [
                title,
                *(f"{y:.4g}" for y in x["values"]),
                f"{x['diverged']}/{x['draws']}",
                f"{x['saturated']}/{x['draws']}",
                *("-" if y is None else f"{y:.4g}" for y in means),
            ]

        rows = [row("untuned (the scenario's)", v["untuned"])]
        rows += [
            row(f"tuned (trial {n})", x) for n, x in zip(d["best_trials"], v["tuned"], strict=True)
        ]
        old = untuned[lab]
        new = d["best_gains"][0]
        gains = [[k, str(old[k]), str(new[k])] for k in new if k != "kind" and old[k] != new[k]]
        states = ", ".join(f"{n} {k.lower()}" for k, n in d["trial_states"].items())
        in_kernel = 100 * d["kernel_seconds"] / max(d["optimize_seconds"], 1e-9)
        body += [
            f"<h2>{_e(lab)} ({_e(old['kind'])})</h2>",
            f"<p>Trials: {_e(states)}; {d['optimize_seconds']:.1f} s for the trials run now "
            f"({d['trials_run']}), {in_kernel:.0f} % of it in the batch kernel.</p>",
            "<h3>Held-out validation</h3>",
            _html_table(head, rows),
            "<h3>Gains</h3>",
            _html_table(["gain", "scenario", "tuned"], gains),
        ]
        for name, cap in (
            ("history.png", "score per trial, running best; failed trials (no score) marked x"),
            ("pareto.png", "Pareto front"),
            ("importance.png", "parameter importance"),
        ):
            body.append(_figure(folders[lab] / name, f"{lab}: {cap}"))
    return _page(f"smctrack tune: {doc['scenario']}", body)


def write_tune_files(
    run: TuneRunData,
    spec: Any,
    folder: Path,
    *,
    metrics: tuple[str, ...],
    units: dict[str, str],
    figures: bool = True,
) -> list[Path]:
    """trials.csv (.parquet, with the columns' ``units``), validation.md and the figures of one
    controller's study in ``folder`` (``spec``: the ``[tune]`` table; ``metrics``: the
    objective's metric names, a ``risk_METRIC`` column each); the files written."""
    from . import tables
    from .io import atomic_write_text, makedirs

    names = spec.objective.names
    makedirs(folder)
    files = [
        atomic_write_text(folder / "trials.csv", trials_csv(run, names, metrics)),
        atomic_write_text(folder / "validation.md", validation_markdown(run, spec, names)),
    ]
    pq = tables.csv_to_parquet(
        folder / "trials.csv",
        folder / "trials.parquet",
        units=units,
        integers=TRIALS_INTEGERS,
    )
    if pq:
        files.append(pq)
    if figures:
        files.append(_history_png(run, folder / "history.png", names))
        files.append(_importance_png(run, folder / "importance.png"))
        if len(names) > 1:
            files.append(_pareto_png(run, folder / "pareto.png", names))
    return files

"""Figures of a study (paper Figs. 2-7) and of a comparison.  Reads Results and metrics, never
simulates; matplotlib is imported lazily so that the core does not pay for it."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..result import Result

__all__ = [
    "paper_figures",
    "start_paper_figures",
    "FIGURES",
    "palette",
    "title_of",
    "compare_path_figure",
    "compare_bar_figures",
    "panel_letter",
    "line_style",
]

ZOOM_PERIODS = 20  # control periods shown by the chattering panels of Figs. 6 and 7
#: line styles in legend order, so that curves lying on top of each other stay distinguishable
_DASHES = (
    "-",
    (0, (6, 2)),
    (0, (1, 1.5)),
    (0, (6, 2, 1, 2)),
    (0, (3, 1.5)),
    (0, (8, 2, 1, 2, 1, 2)),
    (0, (2, 3)),
    (0, (10, 3)),
)
_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
DISTURBANCE = "disturbance pulse"
FIGURES = {
    "fig2_trajectory.png": "Fig. 2: trajectory tracking",
    "fig3_errors.png": "Fig. 3: tracking errors e1, e2, e3",
    "fig4_linear_velocity.png": "Fig. 4: desired and actual linear velocity",
    "fig5_angular_velocity.png": "Fig. 5: desired and actual angular velocity",
    "fig6_torques.png": "Fig. 6: input torques",
    "fig7_surfaces.png": "Fig. 7: sliding manifolds s1, s2",
    "fig_dhat.png": "Estimate of d (adaptive law)",
}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    plt.rcParams.update(
        {
            "figure.dpi": 110,
            "figure.constrained_layout.use": True,
            "axes.grid": True,
            "grid.alpha": 0.3,
            "axes.spines.top": False,
            "axes.spines.right": False,
            "font.size": 9,
            "legend.fontsize": 8,
            "legend.frameon": False,
        }
    )
    return plt


def envelope(t, y, max_points: int = 2000):
    """Points to draw for a long signal: per bin its minimum and maximum, in time order.

    A chattering signal keeps its band exactly (every local extreme of a bin is drawn) while the
    figure gets a few thousand points instead of 10^5; short signals are returned unchanged.
    """
    t = np.asarray(t)
    y = np.asarray(y)
    n = y.shape[0]
    bins = max_points // 2
    if n <= max_points:
        return t, y
    w = n // bins
    m = bins * w
    blocks = y[:m].reshape(bins, w)
    base = np.arange(bins) * w
    lo, hi = base + np.argmin(blocks, axis=1), base + np.argmax(blocks, axis=1)
    idx = np.unique(np.concatenate([lo, hi, np.arange(m, n)]))  # sorted, no repeats
    return t[idx], y[idx]


def fixed_color(label: str) -> str | None:
    """The registry's colour of the law named ``label`` (the paper's three have one), or None."""
    from ..control.smc import CONTROLLERS

    spec = CONTROLLERS.get(label)
    return spec.color if spec is not None else None


def _color(label: str, i: int) -> str:
    return fixed_color(label) or f"C{i}"


def panel_letter(i: int) -> str:
    """Panel letter of the i-th panel: a, b, ..., z, aa, ab, ... (never repeats)."""
    letters = "abcdefghijklmnopqrstuvwxyz"
    out = ""
    i += 1
    while i > 0:
        i, r = divmod(i - 1, 26)
        out = letters[r] + out
    return out


def line_style(i: int, n: int = 1) -> dict:
    """Matplotlib style of the i-th of n curves: its own dash pattern and marker (placed at
    staggered positions, so coinciding curves show every marker); the first is solid and widest,
    later ones narrower, so each stays visible on top of the ones before it."""
    return {
        "ls": _DASHES[i % len(_DASHES)],
        "marker": _MARKERS[i % len(_MARKERS)],
        "ms": 4,
        "markevery": (0.03 + 0.09 * (i % 8) / 8, 0.09),
        "lw": max(0.9, 2.0 - 0.25 * i),
        "mfc": "none" if i % 2 else None,
    }


def title_of(label: str) -> str:
    """Display name of a controller label: the registry's title of that law, or the label."""
    from ..control.smc import CONTROLLERS

    spec = CONTROLLERS.get(label)
    return getattr(spec, "title", label) if spec is not None else label


def _title(r: Result) -> str:
    return title_of(r.label)


_TAB10 = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)


def palette(labels) -> dict[str, str]:
    """One colour per label: a law's own (registry) colour, the others distinct from them."""
    fixed = {lab: fixed_color(lab) for lab in labels}
    out = {lab: c for lab, c in fixed.items() if c is not None}
    free = [c for c in _TAB10 if c not in out.values()]
    for i, lab in enumerate(lab for lab in labels if lab not in out):
        out[lab] = free[i % len(free)]
    return {lab: out[lab] for lab in labels}


def _shade(ax, pulses):
    """Grey bands over the disturbance pulses within the time the axes show (drawn after the
    curves: a pulse after the end of a short run neither widens the axis nor enters the
    legend); returns the legend handles (none without)."""
    lo, hi = ax.dataLim.intervalx if ax.has_data() else (-np.inf, np.inf)
    shown = [p for p in pulses if p.start < hi and p.start + p.width > lo]
    for i, p in enumerate(shown):
        ax.axvspan(
            max(p.start, lo),
            min(p.start + p.width, hi),
            color="0.85",
            alpha=0.5,
            lw=0,
            zorder=0,
            label=DISTURBANCE if i == 0 else None,
        )
    return _disturbance_handles(shown)


def _disturbance_handles(pulses) -> list:
    from matplotlib.patches import Patch

    return [Patch(color="0.85", alpha=0.5, lw=0, label=DISTURBANCE)] if len(pulses) else []


def _save(fig, path: Path) -> Path:
    import io

    from .io import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png")  # constrained layout (a tight bbox would draw twice)
    _plt().close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _fig_trajectory(plt, runs, pulses):
    ref = runs[0]
    fig, ax = plt.subplots(figsize=(8, 2.6))
    ax.plot(ref.ref[:, 0], ref.ref[:, 1], "k--", lw=1.6, label="reference")
    for i, r in enumerate(runs):
        ax.plot(
            r["x"], r["y"], color=_color(r.label, i), label=_title(r), **line_style(i, len(runs))
        )
    ax.plot(ref["x"][0], ref["y"][0], "ko", ms=4)
    ax.set(xlabel="x [m]", ylabel="y [m]", title=FIGURES["fig2_trajectory.png"])
    ax.set_aspect("equal", adjustable="datalim")  # equal scales, the axes fill the figure
    fig.legend(loc="outside lower center", ncol=len(runs) + 1)
    return fig


def _fig_errors(plt, runs, pulses):
    fig, axes = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True)
    for j, (name, unit) in enumerate([("e1", "m"), ("e2", "m"), ("e3", "rad")]):
        for i, r in enumerate(runs):
            axes[j].plot(
                *envelope(r.t, r.error[:, j]),
                color=_color(r.label, i),
                label=_title(r),
                **line_style(i, len(runs)),
            )
        _shade(axes[j], pulses)
        axes[j].set_ylabel(f"{name} [{unit}]")
    axes[0].legend(ncol=len(runs) + 1)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(FIGURES["fig3_errors.png"])
    return fig


def _fig_velocity(plt, runs, pulses, fname, j, sym, unit):
    """Figs. 4, 5: one panel per controller, desired and actual."""
    fig, axes = plt.subplots(len(runs), 1, figsize=(7, 2.2 * len(runs)), sharex=True, squeeze=False)
    for i, r in enumerate(runs):
        ax = axes[i, 0]
        ax.plot(
            *envelope(r.t, r.velocity[:, j]),
            color=_color(r.label, i),
            lw=0.9,
            label=f"{sym} (actual)",
        )
        ax.plot(
            *envelope(r.t, r.velocity_cmd[:, j]),
            color="k",
            ls="--",
            lw=1.2,
            zorder=3,
            label=f"{sym}_d (desired)",
        )
        dist = _shade(ax, pulses)
        lo, hi = np.percentile(np.r_[r.velocity_cmd[:, j], r.velocity[:, j]], [0.5, 99.5])
        pad = 0.15 * (hi - lo + 1e-9)
        ax.set_ylim(lo - pad, hi + pad)
        ax.set(ylabel=f"{sym} [{unit}]", title=f"({panel_letter(i)}) {_title(r)}")
        ax.legend(loc="upper right", ncol=3 if dist else 2)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(FIGURES[fname])
    return fig


def _chatter_window(r: Result) -> tuple[np.ndarray, float]:
    """Samples of the ZOOM_PERIODS control periods from the middle of the run (mask, start)."""
    k0 = max(0, r.n // 2 - ZOOM_PERIODS // 2)
    sel = np.zeros(r.n, dtype=bool)
    sel[k0 : k0 + ZOOM_PERIODS + 1] = True
    return sel, float(r.t[k0])


_PAIR_STYLE = (("#9467bd", "-"), ("#ff7f0e", (0, (4, 1.5))))


def _pair_figure(plt, runs, pulses, fname, signal, names, unit, steps):
    """One row per run: each of the two channels of ``signal(r)`` over the whole run in a panel
    of its own (same y scale), and both over ZOOM_PERIODS control periods, so that the
    chattering of each shows (drawn as steps when the values are held over the period)."""
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(
        len(runs),
        3,
        figsize=(11, 2.3 * len(runs)),
        squeeze=False,
        gridspec_kw={"width_ratios": [2.2, 2.2, 1.4]},
    )
    for i, r in enumerate(runs):
        y = signal(r)
        for j, (color, _) in enumerate(_PAIR_STYLE):
            ax = axes[i, j]
            ax.plot(*envelope(r.t[: len(y)], y[:, j]), lw=0.6, color=color)
            _shade(ax, pulses)
            ax.set_title(f"({panel_letter(2 * i + j)}) {_title(r)}: {names[j]}")
            ax.set_ylabel(f"{names[j]} [{unit}]" if unit else names[j])
        axes[i, 1].sharey(axes[i, 0])
        sel, ta = _chatter_window(r)
        sel = sel[: len(y)]
        ax = axes[i, 2]
        for j, (color, ls) in enumerate(_PAIR_STYLE):
            ax.plot(
                1e3 * (r.t[: len(y)][sel] - ta),
                y[sel, j],
                color=color,
                ls=ls,
                lw=1.1,
                **({"drawstyle": "steps-post"} if steps else {"marker": ".", "ms": 4}),
            )
        ax.set_title(f"{ZOOM_PERIODS} control periods")
        ax.set_xlabel(f"t - {ta:g} s [ms]")
        ax.xaxis.set_major_locator(MaxNLocator(5))
    for ax in axes[-1, :2]:
        ax.set_xlabel("t [s]")
    handles = [
        Line2D([], [], color=c, ls=ls, lw=1.2, label=n)
        for n, (c, ls) in zip(names, _PAIR_STYLE, strict=True)
    ]
    fig.legend(handles=handles + _disturbance_handles(pulses), loc="outside lower center", ncol=3)
    fig.suptitle(FIGURES[fname])
    return fig


def _fig_torques(plt, runs, pulses):
    """Fig. 6: tau_r and tau_l, each in its own panel, and both over a few control periods."""
    return _pair_figure(
        plt,
        runs,
        pulses,
        "fig6_torques.png",
        lambda r: r.torque[:-1],
        ("tau_r", "tau_l"),
        "N m",
        steps=True,
    )


def _fig_surfaces(plt, runs, pulses):
    """Fig. 7: s1 and s2, each in its own panel, and both over a few control periods."""
    return _pair_figure(
        plt, runs, pulses, "fig7_surfaces.png", lambda r: r.surface, ("s1", "s2"), "", steps=False
    )


def _fig_dhat(plt, runs, pulses):
    ref = runs[0]
    fig, ax = plt.subplots(figsize=(7, 2.8))
    for i, r in enumerate(runs):
        ax.plot(
            *envelope(r.t, r.dhat),
            color=_color(r.label, i),
            label=_title(r),
            **line_style(i, len(runs)),
        )
    if "true_d" in ref.meta:
        ax.axhline(ref.meta["true_d"], color="k", ls="--", lw=1, label="true d")
    ax.set(xlabel="t [s]", ylabel="d-hat [m]", title=FIGURES["fig_dhat.png"])
    ax.legend(ncol=len(runs) + 1)
    return fig


_PAPER: dict[str, tuple[Callable[..., Any], tuple]] = {
    "fig2_trajectory.png": (_fig_trajectory, ()),
    "fig3_errors.png": (_fig_errors, ()),
    "fig4_linear_velocity.png": (_fig_velocity, ("fig4_linear_velocity.png", 0, "u", "m/s")),
    "fig5_angular_velocity.png": (_fig_velocity, ("fig5_angular_velocity.png", 1, "w", "rad/s")),
    "fig6_torques.png": (_fig_torques, ()),
    "fig7_surfaces.png": (_fig_surfaces, ()),
    "fig_dhat.png": (_fig_dhat, ()),
}
_JOB: dict = {}  # what forked figure workers read (inherited, never pickled)


def _draw_paper_figure(name: str, runs, out_dir: Path, pulses) -> Path:
    fn, extra = _PAPER[name]
    return _save(fn(_plt(), runs, pulses, *extra), out_dir / name)


def _draw_forked(name: str) -> Path:
    return _draw_paper_figure(name, **_JOB)


def _forked_worker_init() -> None:
    """A figure worker leaves interrupts to its parent (which shuts the pool down and reports
    them once), ends silently on SIGTERM, and dies with its parent (Linux: PR_SET_PDEATHSIG), so
    that a killed command leaves no idle worker behind."""
    import ctypes
    import os
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the pool's own shutdown still ends it
        pass
    if os.getppid() == 1:  # the parent died before prctl took effect
        os._exit(1)


def start_paper_figures(
    results: Mapping[str, Result], out_dir, pulses=(), workers: int | None = None
) -> Callable[[], list[Path]]:
    """Start drawing Figs. 2-7 and the d-hat figure into ``out_dir``; returns ``wait()``, which
    returns the written paths.  With ``workers`` > 1 (default: the CPU count) and a fork-capable
    OS the figures are drawn by forked worker processes while the caller goes on (matplotlib
    spends most of a figure in Python); otherwise they are drawn here, before returning."""
    import multiprocessing as mp
    import os

    _plt()  # import matplotlib once, before forking
    job: dict[str, Any] = {
        "runs": list(results.values()),
        "out_dir": Path(out_dir),
        "pulses": tuple(pulses),
    }
    names = list(_PAPER)
    if workers is None:
        workers = os.cpu_count() or 1
    if workers <= 1 or "fork" not in mp.get_all_start_methods():
        paths = [_draw_paper_figure(n, **job) for n in names]
        return lambda: paths
    from concurrent.futures import ProcessPoolExecutor

    _JOB.update(job)
    pool = ProcessPoolExecutor(
        min(workers, len(names)), mp_context=mp.get_context("fork"), initializer=_forked_worker_init
    )
    futures = [pool.submit(_draw_forked, n) for n in names]

    def wait() -> list[Path]:
        try:
            return [f.result() for f in futures]
        finally:
            pool.shutdown()
            _JOB.clear()

    return wait


def paper_figures(
    results: Mapping[str, Result], out_dir, pulses=(), workers: int | None = 1
) -> list[Path]:
    """Write Figs. 2-7 (and the d-hat figure) for the runs in ``results`` into ``out_dir``."""
    return start_paper_figures(results, out_dir, pulses, workers)()


ERROR_WINDOWS = 150  # windows of the RMS position-error curve of the path figures


def _windowed_rms(t, x, windows: int):
    """(window centre times, RMS of x per window): a noisy error as a readable curve."""
    t, x = np.asarray(t), np.asarray(x)
    w = max(1, t.size // windows)
    m = (t.size // w) * w
    tc = t[:m].reshape(-1, w).mean(axis=1)
    return tc, np.maximum(np.sqrt(np.mean(x[:m].reshape(-1, w) ** 2, axis=1)), 1e-12)


def compare_path_figure(
    results: Mapping[str, Result], path, title: str, colors: Mapping[str, str] | None = None
) -> Path:
    """Overlay of the reference and every controller's path on one trajectory (each controller
    with its own dash pattern and markers), and below it each one's position error |(e1, e2)|
    over time on a log scale, where paths too close to tell apart on the map separate."""
    plt = _plt()
    runs = list(results.values())
    colors = colors or palette([r.label for r in runs])
    ref = max(runs, key=lambda r: r.n)
    # limits: the reference and the runs that finished (a diverged path may run off far away)
    xy = np.vstack([ref.ref[:, :2], *(r.pose[:, :2] for r in runs if r.ok)])
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    pad = 0.08 * max(hi - lo) + 0.1
    span = hi - lo + 2 * pad
    map_h = float(np.clip(5.4 * span[1] / span[0], 1.6, 5.5))  # the map's height at equal scales
    fig, (ax, ax_e) = plt.subplots(
        2, 1, figsize=(7.5, map_h + 2.6), gridspec_kw={"height_ratios": [map_h, 2.0]}
    )
    ax.plot(ref.ref[:, 0], ref.ref[:, 1], "k--", lw=1.6, label="reference", zorder=4)
    for i, r in enumerate(runs):
        lab = _title(r) + ("" if r.ok else f" (diverged at {r.t_stop:g} s)")
        style = line_style(i, len(runs))
        ax.plot(r["x"], r["y"], color=colors.get(r.label), label=lab, **style)
        ax_e.plot(
            *_windowed_rms(r.t, np.hypot(r["e1"], r["e2"]), ERROR_WINDOWS),
            color=colors.get(r.label),
            **style,
        )
        if not r.ok:
            ax.plot(r["x"][-1], r["y"][-1], "x", color=colors.get(r.label), ms=8, mew=2)
    ax.plot(ref["x"][0], ref["y"][0], "ko", ms=4)
    ax.set(xlabel="x [m]", ylabel="y [m]", title=f"Paths: {title}", aspect="equal")
    ax.set(xlim=(lo[0] - pad, hi[0] + pad), ylim=(lo[1] - pad, hi[1] + pad))
    ax_e.set(
        xlabel="t [s]",
        ylabel="|(e1, e2)| [m]",
        yscale="log",
        title=f"position error (RMS over {ERROR_WINDOWS} windows of the run)",
    )
    fig.legend(*ax.get_legend_handles_labels(), loc="outside right upper")
    return _save(fig, Path(path))


def compare_bar_figures(
    metrics: Mapping[str, Mapping[str, Mapping]],
    out_dir,
    colors: Mapping[str, str] | None = None,
    keys=None,
    references=(),
    tick_labels: Mapping[str, str] | None = None,
) -> dict[str, Path]:
    """One grouped bar chart per metric: trajectories (cases) on the axis, one bar per
    controller; ``tick_labels`` names a case on the axis (default: its key).

    ``metrics[trajectory][controller]`` as :func:`smctrack.compute_metrics` returns them;
    diverged runs get a red cross instead of a bar; the controllers of ``references`` (ideal
    bounds) get a black dashed line across their trajectory's group instead of a bar.  Titles
    and axis labels come from :data:`smctrack.metrics.METRICS`.  Log scale when the values span
    > 50x.
    """
    from ..metrics import METRIC_KEYS, METRICS

    plt = _plt()
    out_dir = Path(out_dir)
    trajs = list(metrics)
    ctrls: list[str] = []
    for row in metrics.values():
        ctrls += [c for c in row if c not in ctrls]
    colors = colors or palette(ctrls)
    refs = [c for c in ctrls if c in references]
    ctrls = [c for c in ctrls if c not in refs]
    width = 0.8 / max(1, len(ctrls))
    written = {}
    for key in keys or METRIC_KEYS:
        fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * len(trajs) * len(ctrls) + 1.5), 3.6))
        vals = [metrics[t][c].get(key) for t in trajs for c in ctrls + refs if c in metrics[t]]
        pos = [v for v in vals if v is not None and np.isfinite(v) and v > 0]
        log = bool(pos) and max(pos) / min(pos) > 50
        diverged = _bars(ax, metrics, key, trajs, ctrls, colors, width)
        _bound_lines(ax, metrics, key, trajs, refs)
        ax.set_xticks(np.arange(len(trajs)), [(tick_labels or {}).get(t, t) for t in trajs])
        if log:
            ax.set_yscale("log")
        d = METRICS.get(key)
        better = (
            ""
            if d is None
            else (" (lower is better)" if d.lower_is_better else " (higher is better)")
        )
        per = "per trajectory and condition" if tick_labels else "per trajectory"
        ax.set(ylabel=d.label if d else key, title=f"{d.name if d else key} {per}{better}")
        handles = _bar_legend(ctrls, refs, colors, diverged)
        fig.legend(handles=handles, loc="outside lower center", ncol=min(4, len(handles)))
        written[key] = _save(fig, out_dir / f"bar_{key}.png")
    return written


def _bars(ax, metrics, key: str, trajs, ctrls, colors, width: float) -> bool:
    """The bars of metric ``key`` (a red cross where a run diverged): whether one did."""
    diverged = False
    for j, c in enumerate(ctrls):
        xs = np.arange(len(trajs)) + (j - (len(ctrls) - 1) / 2) * width
        for i, t in enumerate(trajs):
            m = metrics[t].get(c)
            if m is None:
                continue
            v = m.get(key)
            if v is None or not np.isfinite(v):
                if m.get("status") == "diverged":
                    diverged = True
                    ax.plot(
                        xs[i],
                        0.02,
                        "x",
                        color="#c00000",
                        ms=8,
                        mew=2,
                        clip_on=False,
                        transform=ax.get_xaxis_transform(),
                    )
                continue
            ax.bar(xs[i], v, width, color=colors[c])
    return diverged


def _bound_lines(ax, metrics, key: str, trajs, refs) -> None:
    """A dashed line across each trajectory's group per ideal bound (``refs``)."""
    for j, c in enumerate(refs):
        for i, t in enumerate(trajs):
            v = metrics[t].get(c, {}).get(key)
            if v is not None and np.isfinite(v):
                ax.hlines(
                    v,
                    i - 0.45,
                    i + 0.45,
                    colors="k",
                    linestyles=_DASHES[1 + j],
                    lw=1.4,
                    zorder=3,
                )


def _bar_legend(ctrls, refs, colors, diverged: bool) -> list:
    """Legend handles: a patch per controller, a dashed line per ideal bound, the cross."""
    from matplotlib.artist import Artist
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles: list[Artist] = [Patch(color=colors[c], label=title_of(c)) for c in ctrls]
    handles += [
        Line2D(
            [],
            [],
            color="k",
            ls=_DASHES[1 + j],
            lw=1.4,
            label=f"{title_of(c)} (ideal bound, not ranked)",
        )
        for j, c in enumerate(refs)
    ]
    if diverged:
        handles.append(Line2D([], [], ls="", marker="x", color="#c00000", mew=2, label="diverged"))
    return handles


def sweep_figures(
    columns, worst: dict, out_dir, worst_key: str = "rms_position_error"
) -> list[Path]:
    """Distributions of every metric per controller, and each controller's worst run.

    ``columns``: the sweep's :class:`smctrack.studies.sweep.SweepColumns` (or its rows as dicts);
    ``worst``: label -> (run index, Result), the run with the largest ``worst_key`` (as
    :func:`smctrack.studies.sweep.worst_runs` picks it).
    """
    from ..studies.sweep import SweepColumns

    if not isinstance(columns, SweepColumns):
        columns = SweepColumns.from_rows(columns)
    plt = _plt()
    out_dir = Path(out_dir)
    written = [_save(_distributions_figure(plt, columns), out_dir / "distributions.png")]
    if worst:
        written.append(_save(_worst_runs_figure(plt, worst, worst_key), out_dir / "worst_runs.png"))
    return written


def _distributions_figure(plt, columns):
    """A box plot per metric, one box per controller (log scale when the values span > 50x)."""
    from ..metrics import METRIC_KEYS, METRICS

    labels = list(columns.labels)
    ncol = 4
    nrow = math.ceil(len(METRIC_KEYS) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.8 * nrow), squeeze=False)
    for ax, key in zip(axes.flat, METRIC_KEYS, strict=False):
        data = [columns.metric(key, lab) for lab in labels]
        keep = [i for i, d in enumerate(data) if d.size]
        if keep:
            bp = ax.boxplot(
                [data[i] for i in keep],
                tick_labels=[title_of(labels[i]) for i in keep],
                showfliers=True,
                patch_artist=True,
                widths=0.6,
                medianprops={"color": "k", "lw": 1.8, "gid": "median"},
            )
            for patch, i in zip(bp["boxes"], keep, strict=True):
                patch.set_facecolor(_color(labels[i], i))
                patch.set_alpha(0.45)
        ax.set(title=METRICS[key].name, ylabel=f"{METRICS[key].symbol} [{METRICS[key].unit}]")
        ax.tick_params(axis="x", rotation=30, labelsize=7)
        positive = all(bool((d > 0).all()) for d in data)
        if (
            positive
            and keep
            and max(d.max() for d in data if d.size) > 50 * min(d.min() for d in data if d.size)
        ):
            ax.set_yscale("log")
    for ax in list(axes.flat)[len(METRIC_KEYS) :]:
        ax.set_visible(False)
    fig.suptitle(f"Metric distributions over {columns.runs} runs")
    return fig


def _worst_runs_figure(plt, worst: dict, worst_key: str):
    """The path of each controller's worst run beside the reference."""
    from matplotlib.lines import Line2D

    from ..metrics import METRICS, compute_metrics

    d = METRICS[worst_key]
    ncol = min(3, len(worst))
    nrow = math.ceil(len(worst) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.3 * ncol, 3.3 * nrow + 0.4), squeeze=False)
    for ax, (i, (label, (idx, r))) in zip(axes.flat, enumerate(worst.items()), strict=False):
        ax.plot(r.ref[:, 0], r.ref[:, 1], "k--", lw=1.2)
        ax.plot(r["x"], r["y"], color=_color(label, i), lw=1.3)
        ax.plot(r["x"][0], r["y"][0], "o", color=_color(label, i), ms=4)
        v = compute_metrics(r)[worst_key]
        why = f"diverged at t = {r.t_stop:g} s" if not r.ok else f"{d.symbol} = {v:.3g} {d.unit}"
        ax.set(
            xlabel="x [m]",
            ylabel="y [m]",
            aspect="equal",
            title=f"({panel_letter(i)}) {title_of(label)}: run #{idx}\n{why}, {r.status}",
        )
        ax.set_aspect("equal", adjustable="datalim")  # the axes fill their cell
    for ax in list(axes.flat)[len(worst) :]:
        ax.set_visible(False)
    fig.legend(
        handles=[
            Line2D([], [], color="k", ls="--", lw=1.2, label="reference"),
            Line2D(
                [],
                [],
                color="0.3",
                lw=1.3,
                marker="o",
                ms=4,
                markevery=[0],
                label="robot (start marked)",
            ),
        ],
        loc="outside lower center",
        ncol=2,
    )
    fig.suptitle(f"Worst run of each controller: the largest {d.name}")
    return fig


def ranking_figure(ranking, fig=None):
    """A Figure of a compare ranking (``CompareResult.ranking``: one row per controller, best
    first, with ``score``, the mean rank over cases x metrics, and ``diverged``): one bar per
    controller, lower is better, the value written on each bar."""
    from matplotlib.figure import Figure

    labels = [str(c) for c in ranking.index]
    colors = palette(labels)
    fig = fig if fig is not None else Figure(figsize=(6, 0.45 * len(labels) + 1.2))
    ax = fig.subplots()
    y = np.arange(len(labels))
    scores = np.asarray(ranking["score"], dtype=float)
    ax.barh(y, scores, color=[colors[c] for c in labels])
    for yi, v, d in zip(y, scores, ranking["diverged"], strict=True):
        ax.text(v, yi, f" {v:.2f}" + (f" ({int(d)} diverged)" if d else ""), va="center")
    ax.set_yticks(y, [title_of(c) for c in labels])
    ax.invert_yaxis()  # best on top
    ax.set_xlabel("score: mean rank over cases x metrics (lower is better)")
    ax.set_xlim(0, max(scores.max(initial=0.0) * 1.25, 1.0))
    fig.set_layout_engine("constrained")
    return fig


def metric_distribution_figure(frame, metric: str, fig=None):
    """A Figure of one metric's distribution per controller over a sweep's runs
    (``SweepResult.frame``): a box per controller (5-95 % whiskers) over the runs that did not
    diverge, on a log axis when the values span more than two decades."""
    from matplotlib.figure import Figure

    from ..metrics import METRICS

    labels = list(dict.fromkeys(str(c) for c in frame["controller"]))
    colors = palette(labels)
    data = []
    for lab in labels:
        v = np.asarray(frame.loc[frame["controller"] == lab, metric], dtype=float)
        data.append(v[np.isfinite(v)])
    fig = fig if fig is not None else Figure(figsize=(6, 3.5))
    ax = fig.subplots()
    box = ax.boxplot(
        data, whis=(5, 95), patch_artist=True, showfliers=False, medianprops={"color": "k"}
    )
    for patch, lab in zip(box["boxes"], labels, strict=True):
        patch.set(facecolor=colors[lab], alpha=0.6)
    ax.set_xticks(range(1, len(labels) + 1), [title_of(c) for c in labels])
    values = np.concatenate(data) if data else np.array([])
    positive = values[values > 0]
    if positive.size and positive.max() > 100 * positive.min():
        ax.set_yscale("log")
    unit = METRICS[metric].unit if metric in METRICS else ""
    ax.set_ylabel(f"{metric} [{unit}]" if unit else metric)
    n = len(frame) // max(len(labels), 1)
    ax.set_title(f"{metric} over {n} runs (box: 25-75 %, whiskers: 5-95 %)", fontsize="medium")
    fig.set_layout_engine("constrained")
    return fig

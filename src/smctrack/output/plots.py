"""Figures of a study (paper Figs. 2-7) and of a comparison.  Reads Results and metrics, never
simulates; matplotlib is imported lazily so that the core does not pay for it."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..engine.result import Result
from . import style
from .style import envelope, title_of  # (here too: the figures' helpers, one copy)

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
#: file -> caption (the captions are the document's: report.md and report.html write them as
#: text, the images carry none)
FIGURES = {
    "fig2_trajectory.png": "Fig. 2: trajectory tracking: the reference and each controller's path",
    "fig3_errors.png": "Fig. 3: tracking errors (a) e1, (b) e2, (c) e3",
    "fig4_linear_velocity.png": (
        "Fig. 4: desired and actual linear velocity, one panel per controller; the y range "
        "shows the whole run, the start-up from u = 0 included"
    ),
    "fig5_angular_velocity.png": "Fig. 5: desired and actual angular velocity, one panel per "
    "controller",
    "fig6_torques.png": (
        f"Fig. 6: input torques tau_r, tau_l per controller (its colour), and both over "
        f"{ZOOM_PERIODS} control periods from the middle of the run (right column)"
    ),
    "fig7_surfaces.png": (
        f"Fig. 7: sliding variables s1, s2, and both over {ZOOM_PERIODS} control periods; one "
        "y scale per column. The terminal laws' surfaces are in units of the integrated "
        "velocity error (m, rad). T-NTSM's surface is 0 at t = 0 by construction (its "
        "time-varying term cancels the initial value), so its row has no reaching peak"
    ),
    "fig_dhat.png": "Estimate of d (adaptive law)",
}


def _plt():
    """pyplot on the Agg backend with the figures' style (:data:`smctrack.output.style.RC`)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    plt.rcParams.update(style.RC)  # type: ignore[arg-type]
    return plt


def colors_of(runs) -> dict[str, str]:
    """Label -> colour of the runs (:func:`smctrack.output.style.palette` of their labels: the
    same as every other figure of the same controllers gives them)."""
    return style.palette([r.label for r in runs])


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
        "ms": 3,
        "markevery": (0.03 + 0.09 * (i % 8) / 8, 0.09),
        "lw": max(0.7, 1.5 - 0.2 * i),
        "mfc": "none" if i % 2 else None,
    }


def _title(r: Result) -> str:
    return title_of(r.label)


def palette(labels) -> dict[str, str]:
    """One colour per label, the same in every figure (:func:`smctrack.output.style.palette`)."""
    return style.palette(labels)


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


def _save(fig, path: Path, fmt: str | None = None) -> Path:
    """Write ``fig`` to ``path`` in ``fmt`` (default: :func:`smctrack.output.style.current_format`;
    the suffix follows the format) atomically; returns the path written."""
    import io

    from .io import atomic_write_bytes

    fmt = fmt or style.current_format()
    path = style.with_format(path, fmt)
    buf = io.BytesIO()
    # constrained layout (a tight bbox would draw twice); no dates: the same figure, same bytes
    meta = {"png": {"Software": None}, "pdf": {"CreationDate": None}, "svg": {"Date": None}}
    fig.savefig(buf, format=fmt, metadata=meta[fmt])
    _plt().close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _legend_below(fig, handles=None, ncol: int = 4, **kw):
    """The figure's legend under the axes, on a background (never on the data)."""
    if handles is None:
        handles, labels = fig.axes[0].get_legend_handles_labels()
        kw.setdefault("labels", labels)
    return fig.legend(
        handles=handles, loc="outside lower center", ncol=min(ncol, max(1, len(handles))), **kw
    )


def _letter(ax, i: int, text: str = "") -> None:
    """Panel letter (and name) above the axes, on the left: never on the data."""
    ax.set_title(f"({panel_letter(i)})" + (f" {text}" if text else ""), loc="left")


def _fig_trajectory(plt, runs, pulses):
    ref = runs[0]
    colors = colors_of(runs)
    fig, ax = plt.subplots(figsize=(style.DOUBLE_COLUMN, 2.3))
    ax.plot(ref.ref[:, 0], ref.ref[:, 1], "k--", lw=1.2, label="reference")
    for i, r in enumerate(runs):
        ax.plot(r["x"], r["y"], color=colors[r.label], label=_title(r), **line_style(i, len(runs)))
    ax.plot(ref["x"][0], ref["y"][0], "ko", ms=3)
    ax.set(xlabel="$x$ [m]", ylabel="$y$ [m]")
    ax.set_aspect("equal", adjustable="datalim")  # equal scales, the axes fill the figure
    _legend_below(fig, ncol=len(runs) + 1)
    return fig


def _fig_errors(plt, runs, pulses):
    colors = colors_of(runs)
    fig, axes = plt.subplots(3, 1, figsize=(style.SINGLE_COLUMN, 4.4), sharex=True)
    names = [("e_1", "m"), ("e_2", "m"), ("e_3", "rad")]
    for j, (name, unit) in enumerate(names):
        for i, r in enumerate(runs):
            axes[j].plot(
                *envelope(r.t, r.error[:, j]),
                color=colors[r.label],
                label=_title(r),
                **line_style(i, len(runs)),
            )
        dist = _shade(axes[j], pulses)
        axes[j].set_ylabel(f"${name}$ [{unit}]")
        _letter(axes[j], j)
    axes[-1].set_xlabel("$t$ [s]")
    handles, labels = axes[0].get_legend_handles_labels()
    handles = handles[: len(runs)] + dist
    _legend_below(fig, handles, ncol=2)
    return fig


def _fig_velocity(plt, runs, pulses, fname, j, sym, unit):
    """Figs. 4, 5: one panel per controller, desired and actual (the y range shows the whole
    run, the start-up from rest included)."""
    from matplotlib.lines import Line2D

    colors = colors_of(runs)
    fig, axes = plt.subplots(
        len(runs),
        1,
        figsize=(style.SINGLE_COLUMN, 1.25 * len(runs) + 0.75),
        sharex=True,
        squeeze=False,
    )
    dist: list = []
    for i, r in enumerate(runs):
        ax = axes[i, 0]
        ax.plot(*envelope(r.t, r.velocity[:, j]), color=colors[r.label], lw=0.8)
        ax.plot(*envelope(r.t, r.velocity_cmd[:, j]), color="k", ls="--", lw=1.0, zorder=3)
        dist = _shade(ax, pulses) or dist
        both = np.r_[r.velocity_cmd[:, j], r.velocity[:, j]]
        both = both[np.isfinite(both)]
        if both.size:
            lo, hi = float(both.min()), float(both.max())
            pad = 0.06 * (hi - lo + 1e-9)
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel(f"${sym}$ [{unit}]")
        _letter(ax, i, _title(r))
    axes[-1, 0].set_xlabel("$t$ [s]")
    handles = [
        Line2D([], [], color="0.35", lw=1.2, label=f"${sym}$ (actual, controller colour)"),
        Line2D([], [], color="k", ls="--", lw=1.0, label=f"${sym}_d$ (desired)"),
    ]
    _legend_below(fig, handles + dist, ncol=2)
    return fig


def _chatter_window(r: Result) -> tuple[np.ndarray, float]:
    """Samples of the ZOOM_PERIODS control periods from the middle of the run (mask, start)."""
    k0 = max(0, r.n // 2 - ZOOM_PERIODS // 2)
    sel = np.zeros(r.n, dtype=bool)
    sel[k0 : k0 + ZOOM_PERIODS + 1] = True
    return sel, float(r.t[k0])


#: line style of the two channels of Figs. 6 and 7 (the colour is the controller's)
_PAIR_STYLE = ("-", (0, (3, 1.5)))
#: units of the sliding variables s1 (u channel), s2 (w channel) per law: the terminal laws'
#: surfaces are in units of eps1 (an integrated velocity error), the linear ones' of eps2
SURFACE_UNITS = {
    **dict.fromkeys(("ntsm", "nftsm", "tntsm"), ("m", "rad")),
    **dict.fromkeys(("ctc", "lsmc", "sta"), ("m/s", "rad/s")),
}


def _pair_figure(plt, runs, pulses, signal, names, both, units, steps):
    """One row per run: each of the two channels of ``signal(r)`` over the whole run in a panel
    of its own, and both over ZOOM_PERIODS control periods, so that the chattering of each
    shows (drawn as steps when the values are held over the period).  All in the controller's
    colour; the channels differ by line style.  Rows whose channels have the same units share
    one y scale per column.  ``units(r)``: the two units of the run's channels."""
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    colors = colors_of(runs)
    fig, axes = plt.subplots(
        len(runs),
        3,
        figsize=(style.DOUBLE_COLUMN, 1.45 * len(runs) + 0.6),
        squeeze=False,
        gridspec_kw={"width_ratios": [2.1, 2.1, 1.5]},
    )
    first: dict = {}
    dist: list = []  # the legend's disturbance entry, when a pulse falls within a run
    for i, r in enumerate(runs):
        y = signal(r)
        color = colors[r.label]
        unit = units(r)
        for j in range(2):
            ax = axes[i, j]
            ax.plot(*envelope(r.t[: len(y)], y[:, j]), lw=0.6, color=color, ls="-")
            dist = _shade(ax, pulses) or dist
            _letter(ax, 3 * i + j, f"{_title(r)}: {names[j]}")
            ax.set_ylabel(f"{names[j]} [{unit[j]}]" if unit[j] else f"{names[j]} [-]")
            key = (j, unit[j])
            if key in first:
                ax.sharey(first[key])
            else:
                first[key] = ax
        sel, ta = _chatter_window(r)
        sel = sel[: len(y)]
        ax = axes[i, 2]
        for j, ls in enumerate(_PAIR_STYLE):
            ax.plot(
                1e3 * (r.t[: len(y)][sel] - ta),
                y[sel, j],
                color=color,
                ls=ls,
                lw=1.0,
                alpha=1.0 if j == 0 else 0.8,
                **({"drawstyle": "steps-post"} if steps else {"marker": ".", "ms": 3}),
            )
        _letter(ax, 3 * i + 2, f"{ZOOM_PERIODS} periods, {ta:.2f} s")
        same = unit[0] == unit[1]
        if same:
            ax.set_ylabel(f"{both} [{unit[0] or '-'}]")
        else:  # e.g. s1 [m] and s2 [rad]
            ax.set_ylabel(f"{names[0]} [{unit[0] or '-'}], {names[1]} [{unit[1] or '-'}]")
        ax.xaxis.set_major_locator(MaxNLocator(4))
        if i == len(runs) - 1:
            ax.set_xlabel("time in the window [ms]")
    for ax in axes[-1, :2]:
        ax.set_xlabel("$t$ [s]")
    handles = [
        Line2D([], [], color="0.3", ls=ls, lw=1.2, label=f"{n} ({w})")
        for n, ls, w in zip(names, _PAIR_STYLE, ("solid", "dashed"), strict=True)
    ]
    _legend_below(fig, handles + dist, ncol=3)
    return fig


def _fig_torques(plt, runs, pulses):
    """Fig. 6: tau_r and tau_l, each in its own panel, and both over a few control periods."""
    return _pair_figure(
        plt,
        runs,
        pulses,
        lambda r: r.torque[:-1],
        (r"$\tau_r$", r"$\tau_l$"),
        r"$\tau$",
        lambda r: ("N m", "N m"),
        steps=True,
    )


def _fig_surfaces(plt, runs, pulses):
    """Fig. 7: s1 and s2, each in its own panel, and both over a few control periods."""
    return _pair_figure(
        plt,
        runs,
        pulses,
        lambda r: r.surface,
        ("$s_1$", "$s_2$"),
        "$s$",
        lambda r: SURFACE_UNITS.get(r.controller, ("", "")),
        steps=False,
    )


def _fig_dhat(plt, runs, pulses):
    ref = runs[0]
    colors = colors_of(runs)
    fig, ax = plt.subplots(figsize=(style.SINGLE_COLUMN, 2.2))
    for i, r in enumerate(runs):
        ax.plot(
            *envelope(r.t, r.dhat),
            color=colors[r.label],
            label=_title(r),
            **line_style(i, len(runs)),
        )
    if "true_d" in ref.meta:
        ax.axhline(ref.meta["true_d"], color="k", ls="--", lw=1, label="true $d$")
    ax.set(xlabel="$t$ [s]", ylabel=r"$\hat{d}$ [m]")
    _legend_below(fig, ncol=2)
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


def _draw_paper_figure(name: str, runs, out_dir: Path, pulses, fmt: str = "png") -> Path:
    fn, extra = _PAPER[name]
    with style.context():
        return _save(fn(_plt(), runs, pulses, *extra), out_dir / name, fmt)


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
    results: Mapping[str, Result],
    out_dir,
    pulses=(),
    workers: int | None = None,
    fmt: str | None = None,
) -> Callable[[], list[Path]]:
    """Start drawing Figs. 2-7 and the d-hat figure into ``out_dir``; returns ``wait()``, which
    returns the written paths.  With ``workers`` > 1 (default: the CPU count) and a fork-capable
    OS the figures are drawn by forked worker processes while the caller goes on (matplotlib
    spends most of a figure in Python); otherwise they are drawn here, before returning.
    ``fmt``: png, pdf or svg (default :func:`smctrack.output.style.current_format`)."""
    import multiprocessing as mp
    import os

    _plt()  # import matplotlib once, before forking
    job: dict[str, Any] = {
        "runs": list(results.values()),
        "out_dir": Path(out_dir),
        "pulses": tuple(pulses),
        "fmt": style.current_format() if fmt is None else fmt,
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
    results: Mapping[str, Result],
    out_dir,
    pulses=(),
    workers: int | None = 1,
    fmt: str | None = None,
) -> list[Path]:
    """Write Figs. 2-7 (and the d-hat figure) for the runs in ``results`` into ``out_dir``."""
    return start_paper_figures(results, out_dir, pulses, workers, fmt)()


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
    """Small multiples of the paths on one trajectory: one map per controller (its path in
    its colour and line style over the reference and, in light grey, the others), and below
    them every controller's position error |(e1, e2)| over time on a log scale, where paths too
    close to tell apart on a map separate.  ``title`` names the trajectory (for the caption;
    the image has none)."""
    plt = _plt()
    runs = list(results.values())
    colors = colors or colors_of(runs)
    ref = max(runs, key=lambda r: r.n)
    # limits: the reference and the runs that finished (a diverged path may run off far away)
    xy = np.vstack([ref.ref[:, :2], *(r.pose[:, :2] for r in runs if r.ok)])
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    pad = 0.06 * max(hi - lo) + 0.05
    span = hi - lo + 2 * pad
    ncol = min(4, len(runs))
    nrow = math.ceil(len(runs) / ncol)
    cell_w = style.DOUBLE_COLUMN / ncol
    cell_h = float(np.clip(cell_w * span[1] / span[0], 0.9, 2.4)) + 0.35
    with style.context():
        fig = plt.figure(figsize=(style.DOUBLE_COLUMN, nrow * cell_h + 2.3))
        gs = fig.add_gridspec(nrow + 1, ncol, height_ratios=[cell_h] * nrow + [1.6])
        ax_e = fig.add_subplot(gs[nrow, :])
        for i, r in enumerate(runs):
            ax = fig.add_subplot(gs[i // ncol, i % ncol])
            ax.plot(ref.ref[:, 0], ref.ref[:, 1], "k--", lw=0.9, zorder=4)
            for o in runs:
                if o is not r:
                    ax.plot(o["x"], o["y"], color="0.8", lw=0.6, zorder=1)
            lab = _title(r) + ("" if r.ok else f" (diverged at {r.t_stop:g} s)")
            style_i = line_style(i, len(runs))
            ax.plot(r["x"], r["y"], color=colors.get(r.label), zorder=3, **style_i)
            if not r.ok:
                ax.plot(r["x"][-1], r["y"][-1], "x", color=colors.get(r.label), ms=6, mew=1.5)
            ax.plot(ref["x"][0], ref["y"][0], "ko", ms=3)
            ax.set(xlim=(lo[0] - pad, hi[0] + pad), ylim=(lo[1] - pad, hi[1] + pad))
            ax.set_aspect("equal", adjustable="box")
            _letter(ax, i, lab)
            if i % ncol == 0:
                ax.set_ylabel("$y$ [m]")
            if i // ncol == nrow - 1 or i + ncol >= len(runs):
                ax.set_xlabel("$x$ [m]")
            ax_e.plot(
                *_windowed_rms(r.t, np.hypot(r["e1"], r["e2"]), ERROR_WINDOWS),
                color=colors.get(r.label),
                label=lab,
                **style_i,
            )
        ax_e.set(xlabel="$t$ [s]", ylabel=r"$|(e_1, e_2)|$ [m]", yscale="log")
        ax_e.yaxis.set_major_formatter(style.eng_formatter())
        ax_e.yaxis.set_minor_formatter(style.eng_formatter())
        _letter(ax_e, len(runs), f"position error (RMS over {ERROR_WINDOWS} windows)")
        handles, labels = ax_e.get_legend_handles_labels()
        from matplotlib.lines import Line2D

        handles.insert(0, Line2D([], [], color="k", ls="--", lw=0.9))
        labels.insert(0, "reference")
        fig.legend(handles, labels, loc="outside lower center", ncol=4)
        return _save(fig, Path(path))


def _relative(v: float, best: float) -> str:
    """A value and its difference to the best of its group: ``5.12`` / ``5.21 (+1.8 %)``."""
    text = style.short_number(v)
    if v == best:
        text += " (best)"
    elif best and np.isfinite(best):
        text += f" ({100.0 * (v / best - 1.0):+.1f} %)"
    return text


def compare_bar_figures(
    metrics: Mapping[str, Mapping[str, Mapping]],
    out_dir,
    colors: Mapping[str, str] | None = None,
    keys=None,
    references=(),
    tick_labels: Mapping[str, str] | None = None,
    intervals: Mapping[str, Mapping[str, Mapping]] | None = None,
) -> dict[str, Path]:
    """One figure per metric: a panel per trajectory (case; ``tick_labels`` names it, default
    its key) with a horizontal bar per controller on a linear axis, each bar labelled with its
    value and its difference to the best of the panel in %, so that differences of 1 % read.

    ``metrics[trajectory][controller]`` as :func:`smctrack.compute_metrics` returns them;
    diverged runs get the word "diverged" instead of a bar; the controllers of ``references``
    (ideal bounds) get a hatched, unranked bar.  The axis label comes from
    :data:`smctrack.engine.metrics.METRICS` (units in mathtext).  A panel whose values span > 50x is
    drawn on a log axis.  ``intervals[trajectory][controller][metric]`` (``{"low", "high"}``,
    ``compare --draws``: the values are means over draws) adds an error bar per bar; without
    it no error bars: each value is one run (there is no uncertainty to show).
    """
    from ..engine.metrics import METRIC_KEYS, METRICS

    plt = _plt()
    out_dir = Path(out_dir)
    trajs = list(metrics)
    ctrls: list[str] = []
    for row in metrics.values():
        ctrls += [c for c in row if c not in ctrls]
    colors = colors or palette(ctrls)
    refs = [c for c in ctrls if c in references]
    ctrls = [c for c in ctrls if c not in refs]
    rows = ctrls + refs
    ncol = min(3, len(trajs))
    nrow = math.ceil(len(trajs) / ncol)
    panel_h = 0.17 * len(rows) + 0.5
    written = {}
    for key in keys or METRIC_KEYS:
        d = METRICS.get(key)
        with style.context():
            fig, axes = plt.subplots(
                nrow,
                ncol,
                figsize=(style.DOUBLE_COLUMN, nrow * panel_h + 0.55),
                squeeze=False,
                sharey=True,
            )
            for n, t in enumerate(trajs):
                ax = axes.flat[n]
                iv = None if intervals is None else intervals.get(t)
                _bar_panel(ax, metrics[t], key, ctrls, refs, colors, d, iv)
                _letter(ax, n, (tick_labels or {}).get(t, t))
            for ax in list(axes.flat)[len(trajs) :]:
                ax.set_visible(False)
            ys = np.arange(len(rows))
            axes[0, 0].set_yticks(
                ys, [title_of(c) + (" (bound)" if c in refs else "") for c in rows]
            )
            axes[0, 0].invert_yaxis()
            better = "" if d is None else ("lower" if d.lower_is_better else "higher")
            unit = style.unit_tex(d.unit) if d else ""
            label = f"{d.name} [{unit}]" if d else key
            fig.supxlabel(
                label + (f"; {better} is better; (%): difference to the best" if d else "")
            )
            written[key] = _save(fig, out_dir / f"bar_{key}.png")
    return written


def _bar_panel(ax, row, key, ctrls, refs, colors, d, iv=None) -> None:
    """One case of :func:`compare_bar_figures`: a bar and a value label per controller (and
    with ``iv``, controller -> metric -> interval, an error bar)."""
    vals = {}
    for c in ctrls + refs:
        m = row.get(c)
        v = None if m is None else m.get(key)
        vals[c] = v if v is not None and np.isfinite(v) else None
    ranked = [v for c, v in vals.items() if v is not None and c in ctrls]
    lower = d is None or d.lower_is_better
    best = (min(ranked) if lower else max(ranked)) if ranked else float("nan")
    shown = [v for v in vals.values() if v is not None]
    pos = [v for v in shown if v > 0]
    log = bool(pos) and len(pos) == len(shown) and max(pos) / min(pos) > 50
    left = 10 ** math.floor(math.log10(min(pos))) if log else 0.0
    for y, c in enumerate(ctrls + refs):
        v = vals[c]
        if v is None:
            m = row.get(c)
            word = "diverged" if m is not None and m.get("status") == "diverged" else "no value"
            ax.text(left if log else 0.0, y, f" {word}", va="center", color="#c00000")
            continue
        bound = c in refs
        ax.barh(
            y,
            v - left,
            left=left,
            height=0.72,
            color="white" if bound else colors[c],
            edgecolor="k" if bound else colors[c],
            hatch="////" if bound else None,
            lw=0.6,
        )
        text = style.short_number(v) + " (bound)" if bound else _relative(v, best)
        at, gap = v, 2  # (points between the bar, or its error bar's cap, and the label)
        ci = None if iv is None else (iv.get(c) or {}).get(key)
        if ci and ci.get("low") is not None and ci.get("high") is not None:
            lo, hi = min(ci["low"], v), max(ci["high"], v)
            ax.errorbar(v, y, xerr=[[v - lo], [hi - v]], fmt="none", ecolor="k", lw=0.8, capsize=2)
            at, gap = hi, 4
            shown.append(hi)
        ax.annotate(
            text, (at, y), xytext=(gap, 0), textcoords="offset points", va="center", fontsize=8
        )
    top = max(shown) if shown else 1.0
    if log:
        ax.set_xscale("log")
        lo, hi = math.log10(left), math.log10(top)
        ax.set_xlim(left, 10 ** (lo + (hi - lo) / 0.5))
    else:
        ax.set_xlim(0.0, (top if top > 0 else 1.0) / 0.5)  # the labels fit beside the bars
        ax.xaxis.set_major_formatter(style.eng_formatter())
    ax.grid(axis="y", visible=False)


def sweep_figures(
    columns, worst: dict, out_dir, worst_key: str = "rms_position_error"
) -> list[Path]:
    """Distributions of every metric per controller, and each controller's worst run.

    ``columns``: the sweep's :class:`smctrack.output.sweep_files.SweepColumns` (``labels``,
    ``metric(key, label)``, ``status``);
    ``worst``: label -> (run index, Result), the run with the largest ``worst_key`` (as
    :func:`smctrack.studies.sweep.worst_runs` picks it).
    """
    plt = _plt()
    out_dir = Path(out_dir)
    with style.context():
        written = [_save(_distributions_figure(plt, columns), out_dir / "distributions.png")]
        if worst:
            written.append(
                _save(_worst_runs_figure(plt, worst, worst_key), out_dir / "worst_runs.png")
            )
    return written


def _horizontal() -> dict:
    import matplotlib

    new = tuple(int(v) for v in matplotlib.__version__.split(".")[:2]) >= (3, 10)
    return {"orientation": "horizontal"} if new else {"vert": False}


#: most points per controller of the strip plots of distributions.png (a random subset beyond)
STRIP_POINTS = 400


def _distributions_figure(plt, columns):
    """A violin and a strip of the runs per metric and controller, horizontal (the controller
    names read unrotated); on a log10 axis when the values span > 50x and are positive."""
    from ..engine.metrics import METRIC_KEYS, METRICS

    labels = list(columns.labels)
    colors = palette(labels)
    ncol = 2
    nrow = math.ceil(len(METRIC_KEYS) / ncol)
    panel_h = 0.28 * len(labels) + 0.75
    fig, axes = plt.subplots(
        nrow,
        ncol,
        figsize=(style.DOUBLE_COLUMN, panel_h * nrow + 0.3),
        squeeze=False,
        sharey=True,
    )
    rng = np.random.default_rng(0)
    horizontal = _horizontal()
    for n, (ax, key) in enumerate(zip(axes.flat, METRIC_KEYS, strict=False)):
        data = [columns.metric(key, lab) for lab in labels]
        data = [d[np.isfinite(d)] for d in data]
        shown = [d for d in data if d.size]
        log = bool(shown) and all(bool((d > 0).all()) for d in shown)
        log = log and max(d.max() for d in shown) > 50 * min(d.min() for d in shown)
        for i, d in enumerate(data):
            if not d.size:
                ax.text(0.02, i, "no finished run", va="center", transform=ax.get_yaxis_transform())
                continue
            x = np.log10(d) if log else d
            if np.ptp(x) > 0:
                vp = ax.violinplot(x, [i], widths=0.8, showextrema=False, **horizontal)
                for body in vp["bodies"]:
                    body.set_facecolor(colors[labels[i]])
                    body.set_edgecolor(colors[labels[i]])
                    body.set_alpha(0.35)
            pick = x if x.size <= STRIP_POINTS else rng.choice(x, STRIP_POINTS, replace=False)
            ax.plot(
                pick,
                i + rng.uniform(-0.18, 0.18, pick.size),
                ls="",
                marker="o",
                ms=1.8,
                alpha=0.6,
                color=colors[labels[i]],
            )
            ax.plot([np.median(x)], [i], ls="", marker="|", ms=9, mew=1.6, color="k", gid="median")
        unit = style.unit_tex(METRICS[key].unit)
        ax.set_xlabel(f"{METRICS[key].symbol} [{unit}]" + (", log scale" if log else ""))
        _letter(ax, n, METRICS[key].name)
        if log:
            from matplotlib.ticker import FuncFormatter, MaxNLocator

            ax.xaxis.set_major_locator(MaxNLocator(5, integer=True))
            ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _p: f"$10^{{{v:g}}}$"))
        else:
            ax.xaxis.set_major_formatter(style.eng_formatter())
        ax.grid(axis="y", visible=False)
    axes[0, 0].set_yticks(np.arange(len(labels)), [title_of(lab) for lab in labels])
    axes[0, 0].invert_yaxis()
    for ax in list(axes.flat)[len(METRIC_KEYS) :]:
        ax.set_visible(False)
    fig.supxlabel(f"{columns.runs} runs per controller; |: median", fontsize=8)
    return fig


def _worst_runs_figure(plt, worst: dict, worst_key: str):
    """The path of each controller's worst run beside the reference."""
    from matplotlib.lines import Line2D

    from ..engine.metrics import METRICS, compute_metrics

    d = METRICS[worst_key]
    ncol = min(3, len(worst))
    nrow = math.ceil(len(worst) / ncol)
    cell = style.DOUBLE_COLUMN / ncol
    fig, axes = plt.subplots(
        nrow, ncol, figsize=(style.DOUBLE_COLUMN, 0.85 * cell * nrow + 0.5), squeeze=False
    )
    colors = palette(list(worst))
    for ax, (i, (label, (idx, r))) in zip(axes.flat, enumerate(worst.items()), strict=False):
        ax.plot(r.ref[:, 0], r.ref[:, 1], "k--", lw=1.2)
        ax.plot(r["x"], r["y"], color=colors[label], lw=1.1)
        ax.plot(r["x"][0], r["y"][0], "o", color=colors[label], ms=3)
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

    from ..engine.metrics import METRICS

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


def result_figure(result: Result, fig=None):
    """:meth:`smctrack.Result.plot`: a Figure of one run (path against the reference, position
    error [m], the wheel torques [N m]), drawn into ``fig`` or a new double-column one."""
    from matplotlib.figure import Figure

    color = style.palette([result.label])[result.label]
    mark = {"marker": "o"} if result.n < 2 else {}  # (a run stopped at its first sample)
    name = title_of(result.label)
    with style.context():
        if fig is None:
            fig = Figure(figsize=(style.DOUBLE_COLUMN, 3.0), layout="constrained")
        grid = fig.add_gridspec(2, 3, width_ratios=[1.3, 1, 1])
        path = fig.add_subplot(grid[:, 0])
        err = fig.add_subplot(grid[:, 1])
        tau_r = fig.add_subplot(grid[0, 2])
        tau_l = fig.add_subplot(grid[1, 2], sharex=tau_r, sharey=tau_r)
        path.plot(
            result.ref_pose[:, 0], result.ref_pose[:, 1], "k--", lw=1.0, label="reference", **mark
        )
        path.plot(result.pose[:, 0], result.pose[:, 1], color=color, lw=1.3, label=name, **mark)
        path.set(xlabel="$x$ [m]", ylabel="$y$ [m]", aspect="equal")
        path.set_title("(a) path", loc="left")
        err.plot(*envelope(result.t, result.position_error), color=color, **mark)
        err.set(xlabel="$t$ [s]", ylabel=r"$|(e_1, e_2)|$ [m]")
        err.set_title("(b) position error", loc="left")
        held = slice(None, -1) if result.n > 1 else slice(None)
        for j, (ax, wheel) in enumerate(((tau_r, "right"), (tau_l, "left"))):
            ax.plot(*envelope(result.t[held], result.torque[held, j]), color=color, lw=0.6, **mark)
            ax.set_ylabel(rf"$\tau_{wheel[0]}$ [N m]")
            ax.set_title(f"({'cd'[j]}) {wheel} wheel torque", loc="left")
        tau_r.tick_params(labelbottom=False)
        tau_l.set_xlabel("$t$ [s]")
        fig.legend(*path.get_legend_handles_labels(), loc="outside lower center", ncol=2)
        stop = f" at t = {result.t_stop:g} s" if result.t_stop is not None else ""
        fig.suptitle(f"{name} ({result.controller}): {result.status}{stop}")
    return fig

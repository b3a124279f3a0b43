"""The one style of every figure smctrack draws (the commands' figures and :meth:`Result.plot`).

* Sizes: figures are drawn at the width they are printed at, :data:`SINGLE_COLUMN` (3.5 in) or
  :data:`DOUBLE_COLUMN` (7.16 in), with every font >= :data:`MIN_FONT_PT` (8 pt) at that size,
  so that a figure placed at its width needs no scaling.
* Colours: one per controller in every figure of every command, derived from the law registry
  (:func:`law_color`, :func:`palette`).
* Format: :func:`figure_format` chooses what the commands write (``png``, ``pdf`` or ``svg``);
  ``smctrack COMMAND --format pdf`` sets it.
* No figure numbers or captions in the images: captions belong to the document (report.html
  writes them as text).

matplotlib is imported only by :func:`context` and the formatters.
"""

from __future__ import annotations

import contextlib
import contextvars
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "SINGLE_COLUMN",
    "DOUBLE_COLUMN",
    "MIN_FONT_PT",
    "RC",
    "FORMATS",
    "context",
    "law_color",
    "palette",
    "figure_format",
    "current_format",
    "with_format",
    "unit_tex",
    "eng_formatter",
    "short_number",
]

#: single-column figure width [in] (IEEE, Elsevier, IFAC: 3.3-3.5 in)
SINGLE_COLUMN = 3.5
#: double-column (full page) figure width [in]
DOUBLE_COLUMN = 7.16
#: the smallest font of any text in a figure [pt], at the figure's own width
MIN_FONT_PT = 8.0

#: matplotlib rcParams of every figure (:func:`context`)
RC: dict[str, Any] = {
    "figure.dpi": 200,
    "savefig.dpi": 300,
    "figure.constrained_layout.use": True,
    "figure.constrained_layout.h_pad": 0.02,
    "figure.constrained_layout.w_pad": 0.02,
    "font.size": 8.0,
    "axes.titlesize": 8.0,
    "axes.labelsize": 8.0,
    "xtick.labelsize": 8.0,
    "ytick.labelsize": 8.0,
    "legend.fontsize": 8.0,
    "legend.title_fontsize": 8.0,
    "figure.titlesize": 8.0,
    "figure.labelsize": 8.0,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.5,
    "axes.linewidth": 0.6,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.titlepad": 3.0,
    "xtick.major.width": 0.6,
    "ytick.major.width": 0.6,
    "xtick.major.size": 2.5,
    "ytick.major.size": 2.5,
    "lines.linewidth": 1.0,
    "lines.markersize": 3.0,
    "legend.frameon": True,
    "legend.framealpha": 0.9,
    "legend.edgecolor": "0.8",
    "legend.fancybox": False,
    "legend.borderaxespad": 0.3,
    "legend.handlelength": 2.2,
    "axes.formatter.use_mathtext": True,
    "axes.formatter.limits": (-3, 4),
    "pdf.fonttype": 42,  # TrueType in PDFs (journals refuse Type 3 fonts)
    "ps.fonttype": 42,
    "svg.fonttype": "none",  # text stays text in SVGs
    "savefig.bbox": None,  # constrained layout already fits (a tight bbox changes the width)
}

#: the formats the commands write (``--format``)
FORMATS = ("png", "pdf", "svg")

#: the palette of laws without a colour of their own, in registration order
_FREE = (
    "#ff7f0e",
    "#9467bd",
    "#8c564b",
    "#7f7f7f",
    "#e377c2",
    "#17becf",
    "#bcbd22",
    "#1b9e77",
    "#e6ab02",
    "#666666",
)

_FORMAT: contextvars.ContextVar[str] = contextvars.ContextVar(
    "smctrack_figure_format", default="png"
)


def context():
    """A matplotlib ``rc_context`` with :data:`RC`: ``with style.context(): ...``."""
    import matplotlib

    return matplotlib.rc_context(RC)  # type: ignore[arg-type]


def law_color(name: str) -> str | None:
    """The colour of the registered law ``name``: its own (``ControllerSpec.color``), else one
    of :data:`_FREE` fixed by its position among the laws without one (the same in every figure
    and every command); None for a name that is not a law."""
    from ..control.smc import CONTROLLERS

    spec = CONTROLLERS.get(name)
    if spec is None:
        return None
    if spec.color is not None:
        return spec.color
    own = {s.color for s in CONTROLLERS.values() if s.color is not None}
    free = [c for c in _FREE if c not in own] or list(_FREE)
    plain = [n for n, s in CONTROLLERS.items() if s.color is None]
    return free[plain.index(name) % len(free)]


def palette(labels) -> dict[str, str]:
    """One colour per label, the same in every figure of every command: a label that names a
    law gets the law's colour (:func:`law_color`), the others, in order, the colours of
    :data:`_FREE` that no registered law has (then any)."""
    from ..control.smc import CONTROLLERS

    labels = list(labels)
    out = {lab: c for lab in labels if (c := law_color(lab)) is not None}
    taken = {law_color(n) for n in CONTROLLERS}
    spare = [c for c in _FREE if c not in taken] or list(_FREE)
    for i, lab in enumerate(lab for lab in labels if lab not in out):
        out[lab] = spare[i % len(spare)]
    return {lab: out[lab] for lab in labels}


@contextlib.contextmanager
def figure_format(fmt: str) -> Iterator[str]:
    """Within the block, the commands write their figures as ``fmt`` (``png``, ``pdf`` or
    ``svg``; ``FILE.png`` becomes ``FILE.pdf``)."""
    fmt = fmt.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"format: must be one of {', '.join(FORMATS)}, got {fmt!r}")
    token = _FORMAT.set(fmt)
    try:
        yield fmt
    finally:
        _FORMAT.reset(token)


def current_format() -> str:
    """The format the figures are written in now (:func:`figure_format`; default ``png``)."""
    return _FORMAT.get()


def with_format(path, fmt: str | None = None) -> Path:
    """``path`` with the suffix of ``fmt`` (default: :func:`current_format`)."""
    return Path(path).with_suffix("." + (fmt or current_format()))


_POWER = re.compile(r"\^(-?\d+)")


def unit_tex(unit: str) -> str:
    """A unit as mathtext, upright with thin spaces: ``N^2 m^2 s`` -> ``$\\mathrm{N^{2}\\,m^{2}
    \\,s}$``, ``N m/s`` -> ``$\\mathrm{N\\,m/s}$``; "" stays ""."""
    if not unit:
        return ""
    body = r"\,".join(_POWER.sub(r"^{\1}", part) for part in unit.split())
    return rf"$\mathrm{{{body}}}$"


def short_number(v: float) -> str:
    """A tick value in at most 3 significant digits: 510000 -> 5.1e5, 0.00012 -> 1.2e-4,
    12.5 -> 12.5 (no ``x10^0``, no offset)."""
    if v == 0 or not (1e-3 <= abs(v) < 1e4):
        if v == 0:
            return "0"
        m, e = f"{v:.2e}".split("e")
        return f"{float(m):g}e{int(e)}"
    return f"{v:.3g}"


def eng_formatter():
    """Tick labels by :func:`short_number` (510000 -> 5.1e5)."""
    from matplotlib.ticker import FuncFormatter

    return FuncFormatter(lambda v, _pos: short_number(v))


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


def title_of(label: str) -> str:
    """Display name of a controller label: the registry's title of that law, or the label."""
    from ..control.smc import CONTROLLERS

    spec = CONTROLLERS.get(label)
    if spec is not None:
        return getattr(spec, "title", label)
    # (a label of a saved result or of Python code may hold '$', which matplotlib would parse
    # as mathematics and fail on: drawn as it is written; scenario labels have no '$')
    return label.replace("$", r"\$")

"""What the figures show: labels from the metric table, panel letters, line styles, separate
torque panels, the worst-run figure, ideal bounds as reference lines; and the docs table."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from smctrack import METRIC_KEYS, simulate
from smctrack.engine.metrics import METRICS, metric_definitions_markdown
from smctrack.model.disturbance import Pulse
from smctrack.output import plots, style
from smctrack.studies.sweep import SweepColumns

DOCS = Path(__file__).resolve().parents[1] / "docs"


@pytest.fixture(scope="module")
def runs(paper):
    """0.3 s of the paper's task for NTSM and NFTSM (whose curves coincide) and T-NTSM."""
    sc = paper.with_changes(final_time=0.3)
    return {s.label: simulate(s) for s in sc.setups(["ntsm", "nftsm", "tntsm"])}


def _metrics(**per):
    return {
        t: {c: {**{k: v for k in METRIC_KEYS}, "status": "ok"} for c, v in row.items()}
        for t, row in per.items()
    }


def test_every_metric_has_a_definition_with_a_unit():
    assert set(METRIC_KEYS) <= set(METRICS)
    for d in METRICS.values():
        assert d.name and d.symbol and d.unit and d.meaning and d.lower_is_better
        assert d.label == f"{d.name} [{d.unit}]"
        assert "|" not in d.name + d.symbol + d.unit + d.meaning  # Markdown table cells
    assert METRICS["iae_u"].unit == "m" and METRICS["chattering"].unit == "N m/s"


def test_docs_table_of_metrics_matches_the_definitions():
    assert metric_definitions_markdown() in (DOCS / "results.md").read_text()


def test_bar_titles_and_labels_come_from_the_metric_table(captured, tmp_path):
    plots.compare_bar_figures(_metrics(p={"a": 1.0, "b": 2.0}), tmp_path)
    for key in METRIC_KEYS:
        d = METRICS[key]
        label = captured[f"bar_{key}.png"].get_supxlabel()  # e.g. "chattering [N m/s]; ..."
        assert label.startswith(f"{d.name} [{style.unit_tex(d.unit)}]; lower is better")


def test_panel_letters_never_repeat(captured, runs, tmp_path):
    assert [plots.panel_letter(i) for i in (0, 1, 2, 3, 25, 26, 27)] == [
        "a",
        "b",
        "c",
        "d",
        "z",
        "aa",
        "ab",
    ]
    r = next(iter(runs.values()))
    seven = {f"c{i}": dataclasses.replace(r, label=f"c{i}") for i in range(7)}
    plots._save(
        plots._fig_velocity(
            plots._plt(), list(seven.values()), (), "fig4_linear_velocity.png", 0, "u", "m/s"
        ),
        tmp_path / "f4.png",
    )
    letters = [ax.get_title(loc="left").split(")")[0] + ")" for ax in captured["f4.png"].axes]
    assert letters == [f"({c})" for c in "abcdefg"]


def test_coinciding_curves_get_distinct_styles(captured, runs, tmp_path):
    styles = [plots.line_style(i) for i in range(8)]
    assert len({(str(s["ls"]), s["marker"]) for s in styles}) == 8
    plots._save(plots._fig_errors(plots._plt(), list(runs.values()), ()), tmp_path / "f3.png")
    lines = captured["f3.png"].axes[0].get_lines()
    assert len(lines) == 3
    assert len({(str(ln.get_linestyle()), ln.get_marker()) for ln in lines}) == 3
    assert lines[0].get_linewidth() > lines[1].get_linewidth()  # the one below is wider


def test_torques_get_a_panel_each_and_a_few_period_zoom(captured, runs, tmp_path):
    pulses = (Pulse(start=0.1, width=0.05, channel="u", amplitude=5.0),)
    plots._save(plots._fig_torques(plots._plt(), list(runs.values()), pulses), tmp_path / "f6.png")
    fig = captured["f6.png"]
    axes = np.array(fig.axes).reshape(3, 3)
    for row in axes:
        assert len(row[0].get_lines()) == len(row[1].get_lines()) == 1  # tau_r, tau_l alone
        assert row[0].get_title(loc="left").endswith(r"$\tau_r$")
        assert row[1].get_title(loc="left").endswith(r"$\tau_l$")
        t = row[2].get_lines()[0].get_xdata()
        assert t.size == plots.ZOOM_PERIODS + 1  # a few control periods
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == [r"$\tau_r$ (solid)", r"$\tau_l$ (dashed)", plots.DISTURBANCE]


def test_disturbance_bands_are_in_the_legend(captured, runs, tmp_path):
    pulses = (Pulse(start=0.1, width=0.05, channel="u", amplitude=5.0),)
    for name, (fn, extra) in plots._PAPER.items():
        if name in ("fig2_trajectory.png", "fig_dhat.png"):
            continue
        plots._save(fn(plots._plt(), list(runs.values()), pulses, *extra), tmp_path / name)
        fig = captured[name]
        texts = [
            t.get_text()
            for leg in [*fig.legends, *(a.get_legend() for a in fig.axes)]
            if leg is not None
            for t in leg.get_texts()
        ]
        assert texts.count(plots.DISTURBANCE) >= 1, name


def test_worst_runs_name_the_metric_and_fill_the_figure(captured, runs, tmp_path):
    rows = [
        {"run": 0, "controller": c, **{k: 1.0 for k in METRIC_KEYS}, "status": "ok", "t_stop": None}
        for c in runs
    ]
    worst = {lab: (0, r) for lab, r in runs.items()}
    plots.sweep_figures(SweepColumns.from_rows(rows), worst, tmp_path)
    fig = captured["worst_runs.png"]
    titles = [ax.get_title() for ax in fig.axes if ax.get_visible()]
    assert len(titles) == 3 and all("RMS e = " in t and " m," in t for t in titles)
    assert "RMS position error" in fig.get_suptitle()
    fig.canvas.draw()
    for ax in fig.axes:  # equal scales by the data limits: each map fills its cell
        full, drawn = ax.get_position(original=True), ax.get_position(original=False)
        assert drawn.width > 0.95 * full.width and drawn.height > 0.95 * full.height
    dist = captured["distributions.png"]
    for ax in dist.axes:
        if ax.get_visible():
            med = [ln for ln in ax.get_lines() if ln.get_gid() == "median"]
            assert len(med) == 3 and all(ln.get_color() == "k" for ln in med), ax.get_title()
            assert "]" in ax.get_xlabel()  # with its unit


def test_ideal_bound_is_a_reference_line_not_a_bar(captured, tmp_path):
    metrics = _metrics(p={"a": 1.0, "b": 2.0, "kin": 0.5}, q={"a": 3.0, "b": 2.0, "kin": 0.1})
    plots.compare_bar_figures(metrics, tmp_path, references=("kin",))
    fig = captured["bar_iae_u.png"]
    p, q = fig.axes[:2]  # a panel per trajectory
    for ax, bound in ((p, 0.5), (q, 0.1)):
        assert len(ax.patches) == 3  # a, b and the bound
        hatched = [b for b in ax.patches if b.get_hatch()]
        assert len(hatched) == 1 and hatched[0].get_width() == pytest.approx(bound)
        texts = [t.get_text() for t in ax.texts]
        assert f"{bound:g} (bound)" in texts  # labelled, not ranked against the best
    assert [t.get_text() for t in p.get_yticklabels()][-1] == "kin (bound)"

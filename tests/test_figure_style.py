"""Figures a journal accepts: one style (print widths, fonts >= 8 pt), one colour per controller
from the registry, no figure numbers in the images, vector formats, the panels a reader needs."""

import dataclasses
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from smctrack import METRIC_KEYS, simulate
from smctrack.output import plots, style
from smctrack.studies.sweep import SweepColumns


@pytest.fixture(scope="module")
def runs(paper):
    """0.2 s of the paper's task for its three controllers, and a CTC run."""
    sc = paper.with_changes(final_time=0.2)
    out = {s.label: simulate(s) for s in sc.setups(["ntsm", "nftsm", "tntsm"])}
    return out


def _paper_figures(runs, captured):
    for name, (fn, extra) in plots._PAPER.items():
        with style.context():
            plots._save(fn(plots._plt(), list(runs.values()), (), *extra), Path(name))
    return captured


def _texts(fig):
    from matplotlib.text import Text

    return [t for t in fig.findobj(Text) if t.get_text() and t.get_visible()]


def _metrics(**per):
    return {
        t: {c: {**{k: v for k in METRIC_KEYS}, "status": "ok"} for c, v in row.items()}
        for t, row in per.items()
    }


def test_style_fonts_are_8_pt_or_more_at_print_width():
    assert style.SINGLE_COLUMN == 3.5
    for key, value in style.RC.items():
        if key.endswith("size") and "font" in key or key.endswith("labelsize"):
            assert value >= style.MIN_FONT_PT >= 8, key


def test_paper_figures_are_print_width_with_no_small_text_and_no_figure_number(runs, captured):
    figs = _paper_figures(runs, captured)
    assert set(figs) == set(plots.FIGURES)
    for name, fig in figs.items():
        assert fig.get_figwidth() in (style.SINGLE_COLUMN, style.DOUBLE_COLUMN), name
        for t in _texts(fig):
            assert t.get_fontsize() >= 8, (name, t.get_text())
            assert "Fig. " not in t.get_text(), (name, t.get_text())


def test_fig3_has_panel_letters(runs, captured):
    fig = _paper_figures(runs, captured)["fig3_errors.png"]
    assert [ax.get_title(loc="left") for ax in fig.axes] == ["(a)", "(b)", "(c)"]


def test_fig5_legend_is_off_the_data_on_a_background(runs, captured):
    fig = _paper_figures(runs, captured)["fig5_angular_velocity.png"]
    assert all(ax.get_legend() is None for ax in fig.axes)  # none inside an axes
    (leg,) = fig.legends
    assert leg.get_frame_on()
    fig.canvas.draw()
    box = leg.get_window_extent()
    for ax in fig.axes:
        assert not box.overlaps(ax.get_window_extent()), "the legend covers a panel"


def test_fig4_y_range_shows_the_start_from_rest(runs, captured):
    fig = _paper_figures(runs, captured)["fig4_linear_velocity.png"]
    for ax, r in zip(fig.axes, runs.values(), strict=True):
        lo, hi = ax.get_ylim()
        assert lo <= r.velocity[0, 0] <= hi and lo <= r.velocity[:, 0].min()


def test_fig6_fig7_wheels_in_the_controller_colour_zoom_with_letters_and_labels(runs, captured):
    figs = _paper_figures(runs, captured)
    colors = style.palette(runs)
    for name in ("fig6_torques.png", "fig7_surfaces.png"):
        axes = np.array(figs[name].axes).reshape(len(runs), 3)
        letters = [ax.get_title(loc="left").split(")")[0] + ")" for ax in axes.flat]
        assert letters == [f"({plots.panel_letter(i)})" for i in range(axes.size)], name
        for row, label in zip(axes, runs, strict=True):
            for ax in row:
                assert {ln.get_color() for ln in ax.get_lines()} == {colors[label]}, name
                assert ax.get_ylabel(), name
        assert "14.99" not in axes[-1, 2].get_xlabel() and "[ms]" in axes[-1, 2].get_xlabel()
        assert " - " not in axes[-1, 2].get_xlabel()
    s_axes = np.array(figs["fig7_surfaces.png"].axes).reshape(len(runs), 3)
    assert s_axes[0, 0].get_ylabel() == "$s_1$ [m]" and s_axes[0, 1].get_ylabel() == "$s_2$ [rad]"
    # T-NTSM's row on the scale of the others (one y scale per column)
    assert s_axes[2, 0].get_ylim() == s_axes[0, 0].get_ylim()


def test_every_figure_takes_a_controllers_colour_from_the_registry(runs, captured, tmp_path):
    import smctrack as st

    ctc = st.CONTROLLERS["ctc"]
    assert style.law_color("ctc") == style.palette(["ntsm", "ctc"])["ctc"]
    assert style.law_color("ctc") != style.law_color("tntsm")  # CTC is never T-NTSM's red
    r = runs["ntsm"]
    mixed = [r, dataclasses.replace(r, label="ctc", controller=ctc.name)]
    figs = {}
    for name, (fn, extra) in plots._PAPER.items():
        figs[name] = fn(plots._plt(), mixed, (), *extra)
    want = style.law_color("ctc")
    for name in ("fig2_trajectory.png", "fig3_errors.png", "fig_dhat.png"):
        lines = [ln for ln in figs[name].axes[0].get_lines() if ln.get_label() == "CTC"]
        assert lines and all(ln.get_color() == want for ln in lines), name
    plots.compare_bar_figures(_metrics(p={"ntsm": 1.0, "ctc": 2.0}), tmp_path)
    bars = captured["bar_iae_u.png"].axes[0].patches
    from matplotlib.colors import to_hex

    assert to_hex(bars[1].get_facecolor()) == want
    plots._plt().close("all")


def test_bar_charts_print_values_and_the_difference_to_the_best(captured, tmp_path):
    plots.compare_bar_figures(_metrics(p={"a": 1.00, "b": 1.02}, q={"a": 3.0, "b": 2.94}), tmp_path)
    fig = captured["bar_iae_u.png"]
    texts = [t.get_text() for t in _texts(fig)]
    assert "1 (best)" in texts and "1.02 (+2.0 %)" in texts and "2.94 (best)" in texts
    assert r"$\mathrm{m}$" in fig.get_supxlabel()
    for ax in fig.axes:
        if ax.get_visible():
            assert ax.get_xscale() == "linear"  # 2 % differences read on a linear axis
            assert not ax.containers or all(c.errorbar is None for c in ax.containers)


def test_units_are_mathtext():
    assert style.unit_tex("N^2 m^2 s") == r"$\mathrm{N^{2}\,m^{2}\,s}$"
    assert style.unit_tex("N m/s") == r"$\mathrm{N\,m/s}$"
    assert style.short_number(510000) == "5.1e5" and style.short_number(1.18) == "1.18"


def test_sweep_distributions_are_violins_on_a_log_axis_for_decades(captured, runs, tmp_path):
    rng = np.random.default_rng(1)
    rows = []
    for i in range(60):
        for c in runs:
            isv = 4e4 if i % 3 == 0 else 5.5e6  # two peaks, decades apart
            rows.append(
                {"run": i, "controller": c, **{k: 1.0 + rng.random() for k in METRIC_KEYS}}
                | {"isv_r": isv * (1 + 0.1 * rng.random()), "chattering": 5.1e5 + i}
                | {"status": "ok", "t_stop": None}
            )
    plots.sweep_figures(SweepColumns.from_rows(rows), {}, tmp_path)
    fig = captured["distributions.png"]
    axes = [ax for ax in fig.axes if ax.get_visible()]
    isv = next(ax for ax in axes if "right torque" in ax.get_title(loc="left"))
    assert "log" in isv.get_xlabel() and any(
        "PolyCollection" in type(c).__name__ for c in isv.collections
    )  # a violin
    fig.canvas.draw()
    for ax in axes:
        for t in ax.get_yticklabels() + ax.get_xticklabels():
            assert t.get_rotation() == 0 and t.get_fontsize() >= 8
    chat = next(ax for ax in axes if ax.get_title(loc="left").endswith("chattering"))
    labels = [t.get_text() for t in chat.get_xticklabels() if t.get_text()]
    assert labels and all("e5" in s for s in labels), labels


def test_result_plot_uses_the_style_and_a_panel_per_wheel(runs):
    r = runs["tntsm"]
    fig = r.plot()
    assert fig.get_figwidth() == style.DOUBLE_COLUMN
    tau = [ax for ax in fig.axes if "wheel torque" in ax.get_title(loc="left")]
    assert len(tau) == 2 and all(len(ax.get_lines()) == 1 for ax in tau)
    assert {ax.get_lines()[0].get_color() for ax in tau} == {style.law_color("tntsm")}
    assert all(ax.get_legend() is None for ax in fig.axes)  # the legend is the figure's
    for t in _texts(fig):
        assert t.get_fontsize() >= 8, t.get_text()


@pytest.mark.parametrize("fmt", ["pdf", "svg"])
def test_simulate_format_writes_vector_figures(paper, tmp_path, fmt):
    from click.testing import CliRunner

    from smctrack.cli import main

    f = tmp_path / "s.toml"
    from smctrack.studies.builtins import builtin_scenario_text

    f.write_text(builtin_scenario_text("paper").replace("final_time = 30.0", "final_time = 0.1", 1))
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["simulate", str(f), "--out", str(out), "--format", fmt])
    assert res.exit_code == 0, res.output
    files = sorted(out.glob(f"fig*.{fmt}"))
    assert len(files) == len(plots.FIGURES) and not list(out.glob("*.png"))
    for p in files:
        data = p.read_bytes()
        if fmt == "pdf":
            assert data.startswith(b"%PDF") and b"/Type3" not in data  # TrueType fonts
        else:
            assert ET.fromstring(data).tag.endswith("svg")
            assert "Fig. " not in data.decode()


def test_report_embeds_svg_and_links_pdf(tmp_path):
    from smctrack.output.report import _figure

    (tmp_path / "a.svg").write_text('<svg xmlns="http://www.w3.org/2000/svg"/>')
    (tmp_path / "b.pdf").write_bytes(b"%PDF-1.4")
    assert "data:image/svg+xml;base64," in _figure(tmp_path / "a.png", "cap A")
    html = _figure(tmp_path / "b.png", "cap B")
    assert 'href="b.pdf"' in html and "<figcaption>cap B</figcaption>" in html


def test_engine_view_draws_paths_into_the_scene_and_labels_frames():
    pytest.importorskip("mujoco")
    import mujoco

    from smctrack.output.animate import add_path, label_frame

    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
    scene = mujoco.MjvScene(model, maxgeom=50)
    t = np.linspace(0, 1, 20)
    assert add_path(scene, np.c_[t, t**2], (0, 0, 0, 1)) == 19 and scene.ngeom == 19
    im = label_frame(np.zeros((120, 200, 3), np.uint8), ["NTSM", "t = 1.00 s"])
    assert im.shape == (120, 200, 3) and im[:20, :60].max() == 255  # the white label box


def test_engine_view_without_opengl_is_one_error_and_no_glfw_warnings(monkeypatch, tmp_path):
    pytest.importorskip("mujoco")
    import warnings

    import mujoco

    import smctrack as st
    from smctrack.output.animate import engine_view

    class GLFWError(UserWarning):
        pass

    def no_context(*args, **kwargs):
        warnings.warn(
            "(65550) b'X11: The DISPLAY environment variable is missing'", GLFWError, stacklevel=2
        )
        warnings.warn("(65537) b'The GLFW library is not initialized'", GLFWError, stacklevel=2)
        raise mujoco.FatalError("an OpenGL platform library has not been loaded")

    monkeypatch.setattr(mujoco, "Renderer", no_context)
    setup = st.builtin_scenario("mujoco").with_changes(final_time=0.05).setups()[0]
    with warnings.catch_warnings(record=True) as seen, pytest.raises(ValueError, match="OpenGL"):
        warnings.simplefilter("always")
        engine_view(setup, tmp_path / "x.png", frames=1, fps=10, dpi=50, still_t=0.0)
    assert [str(w.message) for w in seen] == []


def test_animation_torque_legend_is_off_the_curves(runs):
    from smctrack.output.animate import _Scene, geometry_of

    r = runs["ntsm"]
    scene = _Scene(r, geometry_of(r), 50)
    try:
        scene.fig.canvas.draw()
        at = next(ax for ax in scene.fig.axes if ax.get_title(loc="left") == "wheel torques")
        leg = at.get_legend()
        assert not leg.get_window_extent().overlaps(at.get_window_extent().shrunk(1.0, 0.98))
        right, left = at.get_lines()[:2]
        assert right.get_zorder() > left.get_zorder()  # the right wheel is not hidden
        assert right.get_color() == style.law_color("ntsm")
    finally:
        scene.close()


def test_no_disturbance_entry_for_a_pulse_after_the_run(runs, captured):
    from smctrack.model.disturbance import Pulse

    late = (Pulse(start=9.0, width=2.0, channel="u", amplitude=10.0),)  # the runs end at 0.2 s
    for fn in (plots._fig_torques, plots._fig_surfaces):
        fig = fn(plots._plt(), list(runs.values()), late)
        texts = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
        assert plots.DISTURBANCE not in texts
    plots._plt().close("all")


def test_report_shows_a_png_at_its_print_size(runs, tmp_path):
    from smctrack.output.report import _figure

    with style.context():
        fig = plots._fig_errors(plots._plt(), list(runs.values()), ())
        path = plots._save(fig, tmp_path / "f.png", "png")
    html = _figure(path, "cap")
    assert f'width="{int(style.SINGLE_COLUMN * 300) // 2}"' in html  # 150 px per inch


def test_a_label_keeps_its_colour_whatever_else_is_plotted():
    import smctrack as st

    laws = {style.law_color(n) for n in st.CONTROLLERS}
    assert len(laws) == len(st.CONTROLLERS)  # every law its own colour
    alone = style.palette(["fast"])["fast"]
    assert alone not in laws  # a label that is no law's name never looks like a law
    assert style.palette(["ntsm", "ctc", "fast"])["fast"] == alone
    assert style.palette(["ctc"])["ctc"] == style.palette(["tntsm", "lsmc", "ctc"])["ctc"]

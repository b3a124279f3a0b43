"""Result behaves like the tools people know: a short repr, a notebook table, pandas, a plot."""

import dataclasses
import warnings

import numpy as np
import pytest

from smctrack import LinearSMCParams, Result, compute_metrics, simulate
from smctrack.engine.metrics import run_status


@pytest.fixture(scope="module")
def run(paper):
    return simulate(paper.with_changes(final_time=0.5).setups(["tntsm"])[0])


@pytest.fixture(scope="module")
def saturated(paper):
    return simulate(
        paper.with_changes(final_time=0.5, control={"torque_limit": 20.0}).setups(["ntsm"])[0]
    )


def test_repr_is_one_short_line_with_the_key_numbers(run):
    text = repr(run)
    assert "\n" not in text and len(text) < 250
    m = compute_metrics(run)
    for part in (
        "'tntsm'",
        "501 samples",
        "0.5 s",
        "h = 0.001 s",
        "ok",
        f"rms_position_error={m['rms_position_error']:.4g}",
        f"peak_abs_torque={m['peak_abs_torque']:.4g}",
    ):
        assert part in text, (part, text)


def test_html_repr_is_a_small_table(run):
    html = run._repr_html_()
    assert html.startswith("<table>") and html.count("<tr>") == len(run.summary())
    assert "rms_position_error" in html and "tntsm" in html


def test_status_says_saturated_where_compute_metrics_does(saturated, run):
    assert saturated.status == compute_metrics(saturated)["status"] == "saturated"
    assert saturated.ok  # saturated runs finished: their metrics are computed
    assert compute_metrics(saturated)["iae_u"] is not None
    assert run.status == compute_metrics(run)["status"] == "ok"
    assert run_status(True, 0.5) == "diverged" and run_status(False, 0.0) == "ok"


def test_saved_saturated_result_loads_saturated(saturated, tmp_path):
    back = Result.load(saturated.save(tmp_path / "r.npz"))
    assert back.status == "saturated"


def test_diverged_result_status(paper):
    from smctrack import NTSMParams, Setup

    r = simulate(
        Setup(
            controller=NTSMParams(eta=200.0, kappa=0.0, switching="sat"),
            period=0.01,
            final_time=10.0,
            state_bound=1e3,
        )
    )
    assert r.status == "diverged" and not r.ok and "diverged at t = " in repr(r)


def test_a_run_that_diverges_at_its_first_sample_shows_and_converts(tmp_path):
    """One sample: repr, the notebook table, summary, pandas, the plot and a saved copy."""
    from smctrack import NTSMParams, Setup

    r = simulate(Setup(controller=NTSMParams(), period=1.0, final_time=5.0))
    assert (r.n, r.status, r.t_stop, r.period) == (1, "diverged", 0.0, 1.0)
    text = repr(r)  # (IndexError: the period was t[1] - t[0])
    assert "1 samples" in text and "h = 1 s" in text and "diverged at t = 0 s" in text
    assert "rms_position_error=-" in text
    d = r.summary()
    assert d["period"] == 1.0 and d["rms_position_error"] is None
    assert r._repr_html_().count("<tr>") == len(d)
    fig = r.plot()
    assert len(fig.axes) == 4 and all(len(ax.lines[0].get_xdata()) == 1 for ax in fig.axes)
    assert all(ax.lines[0].get_marker() == "o" for ax in fig.axes)  # one point: visible
    assert "diverged at t = 0 s" in fig.get_suptitle()
    back = Result.load(r.save(tmp_path / "r.npz"))
    assert repr(back) == text
    bare = Result(r.t, r.data, r.ref, "ntsm", "x", status="diverged", t_stop=0.0)
    assert np.isnan(bare.period) and "h = nan s" in repr(bare)  # no setting to tell
    pd = pytest.importorskip("pandas")
    df = r.to_pandas()
    assert isinstance(df, pd.DataFrame) and len(df) == 1


def test_to_pandas_and_its_alias(run):
    pd = pytest.importorskip("pandas")
    df = run.to_pandas()
    assert isinstance(df, pd.DataFrame) and list(df.columns) == list(run.to_columns())
    assert len(df) == run.n
    np.testing.assert_array_equal(df["e1"].to_numpy(), run["e1"])
    assert Result.to_frame is Result.to_pandas


def test_csv_round_trip(run, tmp_path):
    p = run.to_csv(tmp_path / "r.csv")
    header = p.read_text().splitlines()[0].split(",")
    assert header == list(run.to_columns())
    back = np.loadtxt(p, delimiter=",", skiprows=1)
    want = np.column_stack(list(run.to_columns().values()))
    np.testing.assert_array_equal(back, want)  # %.17g: every float64 comes back exactly
    every = np.loadtxt(run.to_csv(tmp_path / "e.csv", every=3), delimiter=",", skiprows=1)
    np.testing.assert_array_equal(every, want[::3])
    with pytest.raises(ValueError, match="every"):
        run.to_csv(tmp_path / "x.csv", every=0)


def test_plot_returns_a_figure_and_simulating_never_imports_pyplot(run):
    import subprocess
    import sys

    from matplotlib.figure import Figure

    fig = run.plot()
    assert isinstance(fig, Figure) and len(fig.axes) == 4  # path, error, a panel per wheel
    code = (
        "import sys, smctrack as st; st.simulate(st.Setup(final_time=0.01));"
        "print('matplotlib' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.stdout.strip() == "False", out.stderr


def test_every_signal_property_documents_its_unit():
    for name, attr in vars(Result).items():
        if isinstance(attr, property) and name not in ("n", "ok", "realism"):
            assert "[" in (attr.__doc__ or ""), name


def _law(kind, g, t, h, eps1, eps2, s0, z):
    return eps2, 0.5 * eps2, z


def test_channel_law_with_the_default_backend_warns(paper):
    setup = dataclasses.replace(
        paper.with_changes(final_time=0.05).setups(["ntsm"])[0], controller=LinearSMCParams()
    )
    with pytest.warns(UserWarning, match="backend='python'") as seen:
        a = simulate(setup, channel_law=_law)
    assert seen[0].filename == __file__  # the warning names the caller's line
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = simulate(setup, channel_law=_law, backend="python")
    np.testing.assert_array_equal(a.data, b.data)

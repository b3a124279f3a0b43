"""compare --draws K: means with bootstrap intervals on common random numbers, paired
differences between neighbours in the ranking; K = 1 is today's compare, byte for byte."""

import json

from click.testing import CliRunner

from smctrack import dump_scenario
from smctrack.cli import main
from smctrack.studies.reproduce import builtin_scenario


def _short(tmp_path):
    f = tmp_path / "short.toml"
    f.write_text(dump_scenario(builtin_scenario("paper").with_changes(final_time=2.0, name="s")))
    return f


def test_draws_1_writes_todays_files_byte_for_byte(tmp_path):
    """--draws 1 (and no --draws) writes what the compare of before (``_compare_into``, the
    one-run-per-case path) writes, byte for byte."""
    from smctrack.studies.compare import _compare_into
    from smctrack.studies.scenario import load_scenario

    f = _short(tmp_path)
    a, b, ref = tmp_path / "a", tmp_path / "b", tmp_path / "ref"
    base = ["compare", str(f), "--no-figures"]
    assert CliRunner().invoke(main, [*base, "--out", str(a)]).exit_code == 0
    assert CliRunner().invoke(main, [*base, "--draws", "1", "--out", str(b)]).exit_code == 0
    ref.mkdir()
    _compare_into(load_scenario(f), ref, None, False, True)
    for name in ("compare.json", "ranking.md", "ranking.csv", "report.html"):
        old = (ref / name).read_bytes()
        assert (a / name).read_bytes() == old and (b / name).read_bytes() == old, name
    assert b"Statistics over" not in (b / "ranking.md").read_bytes()


def test_draws_k_reports_means_intervals_and_paired_differences(tmp_path):
    f = _short(tmp_path)
    out = tmp_path / "k"
    res = CliRunner().invoke(main, ["compare", str(f), "--draws", "4", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "Over 4 draws (95 % intervals; paired bootstrap)" in res.output
    assert (out / "bar_rms_position_error.png").exists() and (out / "report.html").exists()
    doc = json.loads((out / "compare.json").read_text())
    assert doc["draws"] == 4
    iv = doc["intervals"]["reference"]["ntsm"]["rms_position_error"]
    assert iv["n"] == 4 and iv["low"] <= iv["mean"] <= iv["high"]
    assert doc["metrics"]["reference"]["ntsm"]["rms_position_error"] == iv["mean"]
    pairs = doc["paired_overall"]
    scores = doc["overall_score_ci"]
    assert [p["better"] for p in pairs] == sorted(scores, key=lambda c: scores[c]["mean"])[:-1]
    assert all(p["significant"] in (True, False) for p in pairs)
    for per in doc["paired"].values():  # each metric's neighbours in the order of the means
        for rows in per.values():
            assert all(r["mean"] is None or r["mean"] >= -1e-12 for r in rows)
    md = (out / "ranking.md").read_text()
    assert "## Statistics over 4 draws" in md and ("*tie*" in md or "**significant**" in md)
    assert "4 runs" not in res.output and "12 runs" in res.output


def test_every_diverged_draw_counts_in_the_last_line_and_the_exit_status(tmp_path):
    """A law that diverges on each of 3 draws: 3 diverged runs of 9, exit status 3 (not one
    diverged case)."""
    f = _short(tmp_path)
    args = ["compare", str(f), "--draws", "3", "--set", "controllers.ntsm.eta=5000"]
    res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "d")])
    assert res.exit_code == 3, res.output
    last = res.output.strip().splitlines()[-1]
    assert "9 runs (trajectories x controllers x 3 draws), 3 diverged (exit status 3)" in last
    # the report's overview counts draws too: NTSM's 3 of 3, not its one all-diverged case
    from smctrack.output.report import _compare_overview_rows

    doc = json.loads((tmp_path / "d" / "compare.json").read_text())
    head, rows = _compare_overview_rows(doc)
    cells = {r[1]: r[head.index("diverged runs")] for r in rows}
    assert cells["NTSM"] == "3 / 3" and set(cells.values()) - {"3 / 3"} == {"0 / 3"}


def test_draws_need_a_sweep_table(tmp_path):
    sc = builtin_scenario("paper").with_changes(final_time=2.0, name="nosweep")
    data = dump_scenario(sc)
    f = tmp_path / "n.toml"
    f.write_text(data.split("[sweep]")[0] + '\n[controllers.ntsm]\nkind = "ntsm"\n')
    res = CliRunner().invoke(
        main, ["compare", str(f), "--draws", "3", "--out", str(tmp_path / "o")]
    )
    assert res.exit_code == 2 and res.output.startswith("error: ")


def test_bar_panels_get_error_bars_from_the_intervals():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.container import ErrorbarContainer

    from smctrack.engine.metrics import METRICS
    from smctrack.output.plots import _bar_panel

    row = {"a": {"iae_u": 1.0}, "b": {"iae_u": 2.0}}
    iv = {"a": {"iae_u": {"low": 0.8, "high": 1.3}}, "b": {"iae_u": {"low": 1.5, "high": 2.2}}}
    colors = {"a": "C0", "b": "C1"}
    fig, ax = plt.subplots()
    _bar_panel(ax, row, "iae_u", ["a", "b"], [], colors, METRICS["iae_u"], iv)
    bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    assert len(bars) == 2
    fig2, ax2 = plt.subplots()
    _bar_panel(ax2, row, "iae_u", ["a", "b"], [], colors, METRICS["iae_u"])  # one run: none
    assert not [c for c in ax2.containers if isinstance(c, ErrorbarContainer)]
    plt.close("all")


def test_draws_report_every_metric_the_runs_report_not_only_the_ranked_ones(tmp_path):
    """With motors each run reports its peak torque command; over draws it was left out (the
    report's column read n/a) because only the ranked metrics were averaged."""
    sc = builtin_scenario("realistic").with_changes(final_time=1.0, name="m")
    f = tmp_path / "m.toml"
    f.write_text(dump_scenario(sc))
    res = CliRunner().invoke(
        main, ["compare", str(f), "--draws", "2", "--out", str(tmp_path / "d")]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "d" / "compare.json").read_text())
    row = doc["metrics"]["reference"]["ntsm"]
    assert row["peak_abs_torque_command"] is not None and row["peak_abs_torque_command"] > 0
    assert doc["intervals"]["reference"]["ntsm"]["peak_abs_torque_command"]["low"] is not None

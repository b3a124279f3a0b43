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
    f = _short(tmp_path)
    a, b = tmp_path / "a", tmp_path / "b"
    base = ["compare", str(f), "--no-figures"]
    assert CliRunner().invoke(main, [*base, "--out", str(a)]).exit_code == 0
    assert CliRunner().invoke(main, [*base, "--draws", "1", "--out", str(b)]).exit_code == 0
    for name in ("compare.json", "ranking.md", "ranking.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_draws_k_reports_means_intervals_and_paired_differences(tmp_path):
    f = _short(tmp_path)
    out = tmp_path / "k"
    res = CliRunner().invoke(main, ["compare", str(f), "--draws", "4", "--out", str(out)])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "compare.json").read_text())
    assert doc["draws"] == 4
    iv = doc["intervals"]["reference"]["ntsm"]["rms_position_error"]
    assert iv["n"] == 4 and iv["low"] <= iv["mean"] <= iv["high"]
    assert doc["metrics"]["reference"]["ntsm"]["rms_position_error"] == iv["mean"]
    pairs = doc["paired_overall"]
    assert [p["better"] for p in pairs] == doc["ranking"]["order"][:-1]
    assert all(p["significant"] in (True, False) for p in pairs)
    md = (out / "ranking.md").read_text()
    assert "## Statistics over 4 draws" in md and ("*tie*" in md or "**significant**" in md)
    assert "4 runs" not in res.output and "12 runs" in res.output


def test_draws_need_a_sweep_table(tmp_path):
    sc = builtin_scenario("paper").with_changes(final_time=2.0, name="nosweep")
    data = dump_scenario(sc)
    f = tmp_path / "n.toml"
    f.write_text(data.split("[sweep]")[0] + '\n[controllers.ntsm]\nkind = "ntsm"\n')
    res = CliRunner().invoke(
        main, ["compare", str(f), "--draws", "3", "--out", str(tmp_path / "o")]
    )
    assert res.exit_code == 2 and res.output.startswith("error: ")

"""Parquet tables: units in the schema, streaming conversion, and the note without pyarrow."""

import csv
import io

import pytest

from smctrack.engine.metrics import METRICS
from smctrack.output import tables

pq = pytest.importorskip("pyarrow.parquet")


def _csv(path, rows):
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerows(rows)
    path.write_text(buf.getvalue())
    return path


def test_units_round_trip_and_blocks_of_any_type(tmp_path):
    # first rows: integers and empty cells only; later rows: floats and text, so that a reader
    # inferring the types from the first block would fail
    head = ["run", "controller", "m_c", "iae_u", "chattering", "status", "t_stop"]
    rows = [[i, "ntsm", 1, 2, "", "ok", ""] for i in range(400)]
    rows += [[400, "tntsm", 1.5, 0.25, 3.5e5, "diverged", 0.125]]
    src = _csv(tmp_path / "runs.csv", [head, *rows])
    out = tables.csv_to_parquet(src, tmp_path / "runs.parquet", block_size=1024)
    assert out == tmp_path / "runs.parquet"
    assert tables.read_units(out) == {"iae_u": "m", "chattering": "N m/s", "t_stop": "s"}
    assert tables.read_units(out)["iae_u"] == METRICS["iae_u"].unit
    t = pq.read_table(out)
    assert t.num_rows == 401 and pq.ParquetFile(out).metadata.num_row_groups > 1  # streamed
    assert str(t.schema.field("run").type) == "int64"
    assert str(t.schema.field("m_c").type) == "double"
    col = t.column("chattering").to_pylist()
    assert col[0] is None and col[-1] == 3.5e5
    assert t.column("status").to_pylist()[-1] == "diverged"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs.csv", "runs.parquet"]  # no temp


def test_without_pyarrow_no_file_and_a_note(tmp_path, monkeypatch, sweep_cli_args):
    from click.testing import CliRunner

    from smctrack.cli import main

    monkeypatch.setattr(tables, "have_pyarrow", lambda: False)
    src = _csv(tmp_path / "r.csv", [["run", "iae_u"], [0, 1.0]])
    assert tables.csv_to_parquet(src, tmp_path / "r.parquet") is None
    assert not (tmp_path / "r.parquet").exists()
    res = CliRunner().invoke(main, sweep_cli_args(tmp_path / "out"))
    assert res.exit_code == 0, res.output
    assert (
        "note: runs.parquet not written: Parquet output needs pyarrow "
        "(pip install 'smctrack[parquet]')"
    ) in res.output
    assert not (tmp_path / "out" / "runs.parquet").exists()


@pytest.fixture
def sweep_cli_args(paper, tmp_path):
    from smctrack import dump_scenario

    f = tmp_path / "s.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=0.2)) + SWEEP)
    return lambda out: ["sweep", str(f), "--runs", "3", "--out", str(out), "--no-figures"]


SWEEP = """
[sweep]
runs = 3
seed = 1

[sweep.vary."uncertainty.m_c"]
dist = "uniform"
low = 0.8
high = 1.2
"""


def test_sweep_and_compare_write_parquet_with_units(tmp_path, sweep_cli_args, compare_run):
    from click.testing import CliRunner

    from smctrack.cli import main

    res = CliRunner().invoke(main, sweep_cli_args(tmp_path / "out"))
    assert res.exit_code == 0, res.output
    runs = pq.read_table(tmp_path / "out" / "runs.parquet")
    with open(tmp_path / "out" / "runs.csv") as fh:
        assert runs.num_rows == sum(1 for _ in fh) - 1 == 9
    assert tables.read_units(tmp_path / "out" / "runs.parquet")["rms_position_error"] == "m"
    _, out = compare_run
    rk = pq.read_table(out / "ranking.parquet")
    assert rk.num_rows == 9 and "overall_rank" in rk.column_names
    units = tables.read_units(out / "ranking.parquet")
    assert units["peak_abs_torque_command"] == "N m" and "rank_iae_u" not in units


def test_the_drawn_parameters_of_runs_parquet_carry_their_units(tmp_path, paper):
    """The [sweep.vary] columns get the unit the schema documents for their field: a heading
    in rad, a pulse's start in s, its amplitude in N (channel u) or N m (w), the mass factor 1."""
    from click.testing import CliRunner

    from smctrack import dump_scenario
    from smctrack.cli import main

    vary = {
        "uncertainty.m_c": "1",
        "initial.phi": "rad",
        "disturbance.pulses.0.start": "s",
        "disturbance.pulses.0.amplitude": "N",
        "disturbance.pulses.1.amplitude": "N m",
    }
    spec = "".join(
        f'\n[sweep.vary."{k}"]\ndist = "normal"\nmean = {v}\nstd = 0.0\n'
        for k, v in zip(vary, [1.0, 1.0, 9.0, 10.0, 5.0], strict=True)
    )
    f = tmp_path / "s.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=0.2)) + "\n[sweep]\nruns = 2\n" + spec)
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["sweep", str(f), "--out", str(out), "--no-figures"])
    assert res.exit_code == 0, res.output
    units = tables.read_units(out / "runs.parquet")
    assert {k: units.get(k) for k in vary} == vary
    assert units["rms_position_error"] == "m"

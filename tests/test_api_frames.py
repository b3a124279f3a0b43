"""st.compare and st.sweep from Python: DataFrames, an optional output folder, nothing left
behind without one."""

import tempfile

import pytest

import smctrack as st
from smctrack import dump_scenario, load_scenario
from smctrack.studies.sweep import SweepPlan

pd = pytest.importorskip("pandas")


@pytest.fixture
def clean_tmp(tmp_path, monkeypatch):
    """A private temporary folder and working directory, both empty at the start."""
    tmpdir, cwd = tmp_path / "tmp", tmp_path / "cwd"
    tmpdir.mkdir()
    cwd.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmpdir))
    monkeypatch.chdir(cwd)
    return tmpdir, cwd


@pytest.fixture(scope="module")
def sweep_scenario():
    return st.builtin_scenario("paper").with_changes(final_time=0.5, name="short-sweep")


def test_compare_returns_frames_and_writes_nothing(compare_scenario_file, clean_tmp):
    res = st.compare(compare_scenario_file)
    assert res.out is None
    assert all(not list(d.iterdir()) for d in clean_tmp)
    assert len(res.frame) == 3 * 3
    assert set(res.frame["trajectory"]) == {"reference", "line", "circle"}
    assert list(res.ranking.index) == list(res.ranking.sort_values("rank", kind="stable").index)
    assert res.ranking.loc["wild", "diverged"] == 3
    assert {"rms_position_error", "rank_iae_u", "trajectory_rank"} <= set(res.frame.columns)


def test_compare_with_out_writes_the_cli_folder_and_the_same_frames(
    compare_scenario_file, tmp_path
):
    mem = st.compare(load_scenario(compare_scenario_file))
    res = st.compare(compare_scenario_file, out=tmp_path / "cmp", figures=False)
    assert res.out == tmp_path / "cmp" and (res.out / "ranking.csv").is_file()
    pd.testing.assert_frame_equal(res.frame, mem.frame)
    pd.testing.assert_frame_equal(res.ranking, mem.ranking)


def test_sweep_returns_frames_and_leaves_nothing_behind(sweep_scenario, clean_tmp):
    res = st.sweep(sweep_scenario, runs=3, seed=5, chunk_size=2)
    assert res.out is None
    assert all(not list(d.iterdir()) for d in clean_tmp)
    assert len(res.frame) == 3 * len(sweep_scenario.controllers)
    assert "initial.phi" in res.frame.columns and set(res.frame["run"]) == {0, 1, 2}
    assert set(res.summary["metric"]) == set(st.METRIC_KEYS)
    row = res.summary.query("controller == 'ntsm' and metric == 'iae_u'").iloc[0]
    assert row["mean"] == pytest.approx(res.frame.query("controller == 'ntsm'")["iae_u"].mean())


def test_sweep_with_out_matches_runs_csv(sweep_scenario, tmp_path):
    res = st.sweep(sweep_scenario, runs=3, seed=5, out=tmp_path / "sw", figures=False)
    disk = pd.read_csv(tmp_path / "sw" / "runs.csv")
    assert list(disk.columns) == list(res.frame.columns)
    pd.testing.assert_frame_equal(
        res.frame[list(st.METRIC_KEYS)].astype(float), disk[list(st.METRIC_KEYS)].astype(float)
    )
    again = st.sweep(sweep_scenario, runs=3, seed=5)
    pd.testing.assert_frame_equal(again.frame, res.frame)


def test_sweep_plan_from_a_scenario(sweep_scenario):
    plan = SweepPlan.from_scenario(sweep_scenario, runs=7)
    assert plan == SweepPlan(dump_scenario(sweep_scenario), 7, sweep_scenario.sweep.seed)
    assert SweepPlan.from_scenario(sweep_scenario).runs == sweep_scenario.sweep.runs
    with pytest.raises(ValueError, match="no \\[sweep.vary\\] table"):
        SweepPlan.from_scenario(sweep_scenario.model_copy(update={"sweep": None}))


def test_package_names_stay_the_functions_after_importing_the_modules():
    import importlib

    importlib.import_module("smctrack.studies.compare")
    importlib.import_module("smctrack.studies.sweep")
    from smctrack.studies.compare import compare_plan  # noqa: F401
    from smctrack.studies.sweep import run_sweep  # noqa: F401

    assert callable(st.compare) and st.compare.__module__ == "smctrack.api"
    assert callable(st.sweep) and st.sweep.__module__ == "smctrack.api"


def test_sweep_plan_takes_a_scenario_as_it_is(sweep_scenario):
    from smctrack import dump_scenario

    plan = SweepPlan(sweep_scenario, 4, 3)
    assert plan.scenario_toml == dump_scenario(sweep_scenario)
    assert plan.fingerprint == SweepPlan(dump_scenario(sweep_scenario), 4, 3).fingerprint
    with pytest.raises(TypeError, match="expected TOML text or a Scenario"):
        SweepPlan(42, 4, 3)  # type: ignore[arg-type]

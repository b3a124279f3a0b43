"""Exit statuses that tell the truth: 3 when a job ran to its end but its runs diverged
(simulate, reproduce, compare: any run; sweep: --fail-on; tune: every trial failed), and a
last line that says how many diverged (docs/outputs.md "Exit codes")."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from smctrack import dump_scenario
from smctrack.cli import DIVERGED_EXIT, main

VARY = """
[sweep]
[sweep.vary."controllers.ntsm.eta"]
dist = "choice"
values = [12.0, 4000.0]
"""


def _last(res) -> str:
    return res.output.strip().splitlines()[-1]


def _complete(out) -> bool:
    doc = json.loads((out / ".smctrack.json").read_text())
    return doc["complete"] is True and not (out / "INCOMPLETE").exists()


@pytest.fixture(scope="module")
def diverging(paper, tmp_path_factory):
    """1 s of the paper's task at control.period = 1 s: ntsm and nftsm diverge at their first
    sample, tntsm runs to the end."""
    f = tmp_path_factory.mktemp("div") / "p1.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=1.0, control={"period": 1.0})))
    return f


def test_simulate_exits_3_when_a_run_diverged_and_says_how_many(diverging, paper, tmp_path):
    out = tmp_path / "o"
    res = CliRunner().invoke(main, ["simulate", str(diverging), "--out", str(out)])
    assert res.exit_code == DIVERGED_EXIT == 3, res.output
    assert _last(res).endswith("; 3 runs, 2 diverged (exit status 3)"), res.output
    assert "Traceback" not in res.output and _complete(out)  # the outputs are complete
    assert (out / "fig2_trajectory.png").stat().st_size > 0  # (runs of one sample drawn)
    ok = tmp_path / "ok.toml"
    ok.write_text(dump_scenario(paper.with_changes(final_time=0.2)))
    res = CliRunner().invoke(main, ["simulate", str(ok), "--out", str(tmp_path / "k")])
    assert res.exit_code == 0 and _last(res).endswith("; 3 runs, none diverged"), res.output


def test_reproduce_exits_3_when_a_run_diverged(diverging, tmp_path):
    out = tmp_path / "r"
    args = ["reproduce", "--scenario", str(diverging), "--out", str(out), "--no-sensitivity"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 3, res.output
    assert _last(res).endswith("; 3 runs, 2 diverged (exit status 3)") and _complete(out)


def test_compare_exits_3_when_a_case_diverged(compare_run):
    res, out = compare_run  # "wild" diverges on each of the 3 trajectories
    assert res.exit_code == 3, res.output
    assert _last(res).endswith(
        "; 9 runs (trajectories x controllers), 3 diverged (exit status 3)"
    ), res.output
    assert _complete(out)


@pytest.fixture(scope="module")
def sweep_file(paper, tmp_path_factory):
    """0.2 s of the paper's task; ntsm diverges in the runs that draw eta = 4000."""
    f = tmp_path_factory.mktemp("sw") / "sw.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=0.2)) + VARY)
    return f


def test_sweep_exits_3_from_the_fail_on_fraction(sweep_file, tmp_path):
    base = ["sweep", str(sweep_file), "--runs", "6", "--seed", "5", "--no-figures"]
    res = CliRunner().invoke(main, [*base, "--out", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output  # default 1: only when every run diverged
    doc = json.loads((tmp_path / "a" / "summary.json").read_text())
    k = doc["controllers"]["ntsm"]["status"]["diverged"]
    assert 0 < k < 6 and sum(c["status"]["diverged"] for c in doc["controllers"].values()) == k
    pct = f"{100 * k / 18:.3g}%"
    assert _last(res).endswith(f"; 18 runs (6 draws x 3 controllers), {k} diverged ({pct})")
    for fail_on, code in (("0", 3), (str(k / 18), 3), (str((k + 0.5) / 18), 0)):
        out = tmp_path / f"f{fail_on}"
        res = CliRunner().invoke(main, [*base, "--out", str(out), "--fail-on", fail_on])
        assert res.exit_code == code, (fail_on, res.output)
        assert _complete(out)
        assert _last(res).endswith(" (exit status 3)") == (code == 3), res.output
    res = CliRunner().invoke(main, [*base, "--out", str(tmp_path / "x"), "--fail-on", "1.5"])
    assert res.exit_code == 2 and "--fail-on" in res.output and not (tmp_path / "x").exists()


def test_tune_exits_3_when_every_trial_failed(tmp_path, monkeypatch):
    pytest.importorskip("optuna")
    from smctrack import builtin_scenario
    from smctrack.engine.simulate import BATCH_COLUMNS
    from smctrack.studies.tune import DrawSet

    def diverged(self, law):
        rows = np.ones((self.draws, len(BATCH_COLUMNS)))
        rows[:, BATCH_COLUMNS.index("status")] = 1
        return rows

    f = tmp_path / "t.toml"
    f.write_text(dump_scenario(builtin_scenario("paper").with_changes(final_time=0.2)))
    monkeypatch.setattr(DrawSet, "run", diverged)
    out = tmp_path / "t"
    args = ["tune", str(f), "--controller", "ntsm", "--trials", "2", "--draws", "2"]
    res = CliRunner().invoke(main, [*args, "--out", str(out), "--no-figures"])
    assert res.exit_code == 3, res.output
    assert _last(res).startswith("error: ntsm: no trial finished with a score"), res.output
    assert (out / "INCOMPLETE").exists() and (out / "study.db").exists()

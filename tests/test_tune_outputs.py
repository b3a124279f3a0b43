"""What tune and compare tell the user and what tune's files hold: the progress of each trial
(its score, the failed ones and why, the best so far), compare's progress bar, trials.parquet's
types and units, best.toml's header, and the study's attributes in study.db."""

import json

import pytest
from click.testing import CliRunner

from smctrack import dump_scenario
from smctrack.cli import main
from smctrack.studies.reproduce import builtin_scenario

pytest.importorskip("optuna")


@pytest.fixture(scope="module")
def tiny():
    """The paper's scenario over 1 s: a trial on a few draws takes milliseconds."""
    return builtin_scenario("paper").with_changes(final_time=1.0, name="tiny")


@pytest.fixture(scope="module")
def diverging_file(tiny, tmp_path_factory):
    """CTC with kd up to 1e5: some trials diverge on every draw (they fail)."""
    sc = tiny.with_changes(
        controllers={"ctc": {"kind": "ctc"}},
        tune={"gains": {"ctc": {"kd": {"low": 1.0, "high": 1e5}}}},
    )
    f = tmp_path_factory.mktemp("div") / "div.toml"
    f.write_text(dump_scenario(sc))
    return f


@pytest.fixture(scope="module")
def diverging_run(diverging_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("divout") / "t"
    args = ["tune", str(diverging_file), "--controller", "ctc", "--trials", "12", "--draws", "4"]
    res = CliRunner().invoke(
        main, [*args, "--sampler", "random", "--out", str(out), "--no-figures"]
    )
    assert res.exit_code == 0, res.output
    return res, out


def test_tune_progress_says_each_trials_score_which_failed_and_the_best_so_far(diverging_run):
    res, out = diverging_run
    lines = res.output.splitlines()
    trial_lines = [ln for ln in lines if ln.startswith("ctc: trial ")]
    assert len(trial_lines) == 12
    failed = [ln for ln in trial_lines if "FAILED (all 4 draws diverged)" in ln]
    scored = [ln for ln in trial_lines if ": score " in ln]
    assert failed and scored and len(failed) + len(scored) == 12
    assert all("; best " in ln for ln in scored)
    assert any(ln.startswith("ctc: trial 0 (1/12): ") for ln in trial_lines)
    # what the score is, once, before the trials (the console wraps long lines)
    text = " ".join(res.output.split())
    assert text.count("ctc: 12 trials; score = the mean of the worst 25 % over 4 draws") == 1
    assert "each divided by its mean with the untuned gains); lower is better" in text


def test_tunes_held_out_line_says_what_the_score_is_and_that_lower_is_better(diverging_run):
    res, _ = diverging_run
    (line,) = [ln for ln in res.output.splitlines() if "held-out" in ln]
    assert line.startswith("ctc: best trial ") and "held-out score " in line
    assert "over 64 fresh draws" in line and "lower is better" in line


def test_compare_shows_one_progress_bar_not_a_line_per_run(compare_scenario_file, tmp_path):
    from smctrack.studies.compare import compare_plan
    from smctrack.studies.scenario import load_scenario

    plan = compare_plan(load_scenario(compare_scenario_file))
    n = len(plan.cases) * len(plan.controllers)
    args = ["compare", str(compare_scenario_file), "--out", str(tmp_path / "o"), "--no-figures"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 3, res.output  # (finished; its "wild" controller diverges)
    assert "simulating" not in res.output
    assert f"{n}/{n}" in res.output


def test_trials_parquet_has_integer_counts_text_reasons_and_units(diverging_run):
    """number, diverged, saturated are int64 (integers in the CSV too); seconds in s, the
    scores and risks dimensionless (1), the gain kd in 1/s."""
    pq = pytest.importorskip("pyarrow.parquet")
    from smctrack.output import tables

    _, out = diverging_run
    schema = pq.read_schema(out / "trials.parquet")
    for name in ("number", "diverged", "saturated"):
        assert str(schema.field(name).type) == "int64", name
    assert str(schema.field("seconds").type) == "double"
    assert str(schema.field("fail_reason").type) == "string"  # (text, even when all empty)
    units = tables.read_units(out / "trials.parquet")
    assert units["seconds"] == "s" and units["score"] == "1" and units["risk_isv"] == "1"
    assert units["kd"] == "1/s"
    assert json.loads(schema.metadata[b"smctrack.units"]) == units
    table = pq.read_table(out / "trials.parquet")
    assert table.column("number").to_pylist() == list(range(12))


@pytest.fixture(scope="module")
def tntsm_run(tiny, tmp_path_factory):
    from smctrack.studies.tune import TuneOptions, run_tune

    out = tmp_path_factory.mktemp("tntsm") / "t"
    doc = run_tune(tiny, out, TuneOptions(["tntsm"], trials=4, draws=2, seed=3, figures=False))
    return out, doc


def test_best_toml_has_a_header_naming_the_study_trial_and_scores(tntsm_run):
    out, doc = tntsm_run
    d = doc["controllers"]["tntsm"]
    text = (out / "best.toml").read_text()
    header = " ".join(ln.lstrip("# ") for ln in text.split("\n\n", 1)[0].splitlines())
    assert text.startswith("# The scenario 'tiny' with the gains tuned by smctrack tune")
    assert f"study tune-tntsm, trial {d['best_trials'][0]}: score " in header
    held = d["validation"]["tuned"][0]["values"][0]
    assert f"held-out score {held:.4g} (untuned " in header and "on 64 fresh draws" in header
    assert "score: the mean of the worst 25 %" in header and "lower is better" in header
    assert "studies in study.db" in header


def test_best_toml_gains_are_rounded_and_the_held_out_score_is_theirs(tntsm_run, tiny):
    """6 significant digits, and the held-out validation ran those very gains."""
    from smctrack.studies.scenario import load_scenario
    from smctrack.studies.tune import DrawSet, Objective, TuneSpec

    out, doc = tntsm_run
    d = doc["controllers"]["tntsm"]
    law = load_scenario(out / "best.toml").controllers["tntsm"]
    for k in ("eta", "kappa", "lam", "theta", "singular_floor"):
        v = getattr(law, k)
        assert v == float(f"{v:.6g}"), k
    assert d["best_gains_rounded"][0] and law.model_dump(mode="json") == d["best_gains"][0]
    # the held-out score of the written gains, recomputed
    spec = TuneSpec(draws=2, seed=3)
    objective = Objective(spec.objective, d["scales"])
    held = DrawSet.build(tiny, "tntsm", spec.validation_draws, spec.held_out_seed)
    assert objective.score(held.run(law)).values[0] == d["validation"]["tuned"][0]["values"][0]


def test_best_toml_assumptions_do_not_contradict_the_tuned_gains(tntsm_run, tiny):
    from smctrack.studies.scenario import load_scenario

    out, doc = tntsm_run
    best = load_scenario(out / "best.toml")
    assert "controllers.tntsm.singular_floor" in tiny.assumptions  # ("floored at 1e-3")
    assert "controllers.tntsm.singular_floor" not in best.assumptions
    note = best.assumptions["controllers.tntsm"]
    trial = doc["controllers"]["tntsm"]["best_trials"][0]
    assert f"tuned by smctrack tune (study tune-tntsm, trial {trial})" in note
    assert "singular_floor" in note and "theta" in note
    assert best.description.endswith("(gains of tntsm tuned by smctrack tune)")
    assert best.assumptions["robot"] == tiny.assumptions["robot"]  # the others kept


def test_study_db_holds_scalar_trial_attributes_and_the_tuning_scales(tntsm_run):
    """optuna-dashboard lists (and sorts) scalar user attributes: one per count, risk and mean
    metric, not one nested blob; the study holds the scales the costs were divided by."""
    import optuna

    out, doc = tntsm_run
    study = optuna.load_study(study_name="tune-tntsm", storage=f"sqlite:///{out / 'study.db'}")
    complete = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert complete
    for t in complete:
        assert all(isinstance(v, int | float) for v in t.user_attrs.values()), t.user_attrs
        assert "draws" not in t.user_attrs
        assert {"diverged", "saturated", "risk_isv", "mean_rms_position_error"} <= set(t.user_attrs)
    scales = {k.removeprefix("scale_"): v for k, v in study.user_attrs.items() if "scale_" in k}
    assert scales == doc["controllers"]["tntsm"]["scales"]


def test_a_study_of_the_nested_draws_attribute_still_resumes_and_lists(tiny_file, tmp_path):
    """A study.db written before the scalar attributes (each trial's one ``draws`` attribute,
    no scales on the study) resumes: trials.csv lists its trials' counts and risks as before,
    and the study gains the scales."""
    import csv
    import sqlite3

    out = tmp_path / "t"
    args = ["tune", str(tiny_file), "--controller", "ntsm", "--draws", "2", "--out", str(out)]
    first = CliRunner().invoke(main, [*args, "--trials", "3", "--no-figures"])
    assert first.exit_code == 0, first.output
    with open(out / "trials.csv", newline="") as fh:
        before = list(csv.DictReader(fh))
    con = sqlite3.connect(out / "study.db")
    with con:
        rows = con.execute("SELECT trial_id, key, value_json FROM trial_user_attributes").fetchall()
        by_trial: dict[int, dict] = {}
        for tid, key, value in rows:
            by_trial.setdefault(tid, {})[key] = json.loads(value)
        for tid, attrs in by_trial.items():
            risk = {k.removeprefix("risk_"): v for k, v in attrs.items() if k.startswith("risk_")}
            blob = {"diverged": attrs["diverged"], "saturated": attrs["saturated"], "risk": risk}
            con.execute("DELETE FROM trial_user_attributes WHERE trial_id = ?", (tid,))
            con.execute(
                "INSERT INTO trial_user_attributes (trial_id, key, value_json) VALUES (?, ?, ?)",
                (tid, "draws", json.dumps(blob)),
            )
        con.execute("DELETE FROM study_user_attributes WHERE key LIKE 'scale_%'")
    con.close()
    again = CliRunner().invoke(main, [*args, "--trials", "5", "--no-figures", "--resume"])
    assert again.exit_code == 0, again.output
    with open(out / "trials.csv", newline="") as fh:
        after = list(csv.DictReader(fh))
    assert len(after) == 5
    for old, new in zip(before, after, strict=False):
        assert {k: new[k] for k in old if k != "seconds"} == {
            k: v for k, v in old.items() if k != "seconds"
        }
    assert all(r["risk_isv"] and r["diverged"] for r in after)
    con = sqlite3.connect(out / "study.db")
    keys = {k for (k,) in con.execute("SELECT key FROM study_user_attributes")}
    con.close()
    assert "scale_rms_position_error" in keys


@pytest.fixture(scope="module")
def tiny_file(tiny, tmp_path_factory):
    f = tmp_path_factory.mktemp("tiny") / "tiny.toml"
    f.write_text(dump_scenario(tiny))
    return f

"""smctrack tune: search space, robust objective, study on SQLite, resume, workers, bad input."""

import csv
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("optuna")

from smctrack import CONTROLLERS, builtin_scenario, dump_scenario, load_scenario  # noqa: E402
from smctrack.cli import main  # noqa: E402
from smctrack.studies.tune import (  # noqa: E402
    Objective,
    TuneObjective,
    TuneOptions,
    odd_pairs,
    risk,
    run_tune,
    search_space,
    suggest,
)

SRC = str(Path(__file__).resolve().parents[1] / "src")


def _env():
    return {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}


@pytest.fixture(scope="module")
def short():
    """The paper's scenario over 2 s (its [sweep.vary] table: mass, inertia, pulses, heading)."""
    return builtin_scenario("paper").with_changes(final_time=2.0, name="short")


@pytest.fixture
def short_file(short, tmp_path):
    f = tmp_path / "short.toml"
    f.write_text(dump_scenario(short))
    return f


def _trials(folder: Path) -> list[dict]:
    with open(folder / "trials.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _db_trials(db: Path) -> list[tuple]:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return con.execute("SELECT number, state FROM trials ORDER BY number").fetchall()
    finally:
        con.close()


# -- search space -----------------------------------------------------------------------------


def test_every_tunable_law_declares_its_gains_with_valid_defaults():
    for name, spec in CONTROLLERS.items():
        tun = spec.params.TUNABLE
        if spec.ideal_bound:
            assert tun == {}
            continue
        assert tun, name
        for gain, t in tun.items():
            assert t.low < t.high and t.scale in ("log", "linear", "odd-ratio"), (name, gain)
            if t.scale not in ("odd-ratio",) and t.above is None:
                assert gain in spec.params.model_fields, (name, gain)


def test_pq_pairs_are_odd_in_lowest_terms_and_gamma_exceeds_pq(short):
    import optuna

    pairs = odd_pairs(1.0, 2.0, 15)
    assert (7, 5) in pairs and (15, 9) not in pairs  # 15/9 is 5/3
    assert all(p % 2 and q % 2 and 1 < p / q < 2 for p, q in pairs)
    space = search_space(short.with_changes(controllers={"nftsm": {"kind": "nftsm"}}), "nftsm")
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=3))
    base = short.controllers["nftsm"]
    for _ in range(50):
        law = suggest(study.ask(), space, base, 15)
        assert law.gamma > law.p / law.q and (law.p, law.q) in pairs


def test_boundary_layer_is_tuned_only_where_a_switching_function_uses_it(short):
    assert "boundary_layer" not in search_space(short, "tntsm")  # switching = "sign"
    sat = short.with_changes(controllers={"tntsm": {"switching": "sat"}})
    assert "boundary_layer" in search_space(sat, "tntsm")


def test_tune_table_narrows_a_range(short):
    sc = short.with_changes(tune={"gains": {"tntsm": {"eta": {"low": 5.0, "high": 6.0}}}})
    t = search_space(sc, "tntsm")["eta"]
    assert (t.low, t.high, t.scale) == (5.0, 6.0, "log")


# -- objective --------------------------------------------------------------------------------


def test_risk_measures():
    x = np.arange(1.0, 11.0)  # 1 .. 10
    assert risk(x, "mean", 0.9) == 5.5
    assert risk(x, "quantile", 0.5) == 5.5
    assert risk(x, "cvar", 0.8) == 9.5  # the worst 2 of 10
    assert risk(x, "cvar", 0.95) == 10.0  # at least one draw


def test_diverged_and_saturated_draws_are_penalised_not_dropped():
    from smctrack.engine.simulate import BATCH_COLUMNS

    rows = np.ones((4, len(BATCH_COLUMNS)))
    rows[:, BATCH_COLUMNS.index("status")] = 0
    rows[:, BATCH_COLUMNS.index("saturated_fraction")] = 0
    obj = Objective.from_baseline(TuneObjective(weights={"iae": 1.0}, risk="mean"), rows)
    assert obj.score(rows).values == (1.0,)
    bad = rows.copy()
    bad[0, BATCH_COLUMNS.index("status")] = 1  # diverged: the penalty, not left out
    bad[1, BATCH_COLUMNS.index("saturated_fraction")] = 0.5
    s = obj.score(bad)
    assert s.values == pytest.approx(((1000.0 + 1.5 + 1 + 1) / 4,))
    assert (s.diverged, s.saturated) == (1, 1)


# -- a small tuning ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_tuning(short, tmp_path_factory):
    out = tmp_path_factory.mktemp("tune") / "t"
    doc = run_tune(short, out, TuneOptions(["tntsm"], trials=20, draws=8, seed=0))
    return out, doc


def test_small_tuning_beats_the_scenario_gains_on_held_out_draws(small_tuning):
    out, doc = small_tuning
    d = doc["controllers"]["tntsm"]
    untuned, tuned = d["validation"]["untuned"], d["validation"]["tuned"][0]
    assert untuned["draws"] == tuned["draws"] == 64
    assert tuned["values"][0] < untuned["values"][0]
    text = (out / "validation.md").read_text()
    assert "untuned (the scenario's)" in text and f"tuned (trial {d['best_trials'][0]})" in text


def test_outputs_and_best_toml_loads_with_the_tuned_gains(small_tuning):
    out, doc = small_tuning
    for name in (
        "best.toml",
        "trials.csv",
        "history.png",
        "importance.png",
        "validation.md",
        "tune.json",
        "study.db",
        "report.html",
    ):
        assert (out / name).is_file(), name
    assert not (out / "INCOMPLETE").exists()
    manifest = json.loads((out / ".smctrack.json").read_text())
    assert "study.db" in manifest["files"] and manifest["complete"]
    best = load_scenario(out / "best.toml")
    gains = doc["controllers"]["tntsm"]["best_gains"][0]
    assert best.controllers["tntsm"].model_dump(mode="json") == gains
    rows = _trials(out)
    assert [int(r["number"]) for r in rows] == list(range(20))
    best_row = rows[doc["controllers"]["tntsm"]["best_trials"][0]]
    assert float(f"{float(best_row['eta']):.6g}") == gains["eta"]  # (best.toml's: 6 digits)


def test_same_seed_gives_the_same_best_trial(short, tmp_path, small_tuning):
    _, doc = small_tuning
    again = run_tune(
        short, tmp_path / "again", TuneOptions(["tntsm"], trials=20, draws=8, seed=0, figures=False)
    )
    a, b = doc["controllers"]["tntsm"], again["controllers"]["tntsm"]
    assert a["best_trials"] == b["best_trials"] and a["best_gains"] == b["best_gains"]


def _stored(db: Path) -> dict:
    """Every stored trial by number: state, parameters (value, distribution), values, user and
    system attributes (what a study's trials are, without ids and times)."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        number = dict(con.execute("SELECT trial_id, number FROM trials"))
        out = {n: {"state": s} for n, s in con.execute("SELECT number, state FROM trials")}
        for table, cols in (
            ("trial_params", "param_name, param_value, distribution_json"),
            ("trial_values", "objective, value, value_type"),
            ("trial_user_attributes", "key, value_json"),
            ("trial_system_attributes", "key, value_json"),
        ):
            for tid, *row in con.execute(f"SELECT trial_id, {cols} FROM {table} ORDER BY 2"):
                out[number[tid]].setdefault(table, []).append(tuple(row))
        return out
    finally:
        con.close()


@pytest.mark.parametrize("case", ["tpe", "random-failing"])
def test_the_own_study_stores_what_optunas_optimize_stores(short, tmp_path, case):
    # the default storage samples from an in-memory copy and writes each trial through in two
    # transactions; --storage runs Optuna's study.optimize on the database: same trials stored
    sc, label, sampler = short, "tntsm", "tpe"
    if case == "random-failing":  # failed trials (every draw diverged) beside finished ones
        sc = short.with_changes(
            controllers={"ctc": {"kind": "ctc"}},
            tune={"gains": {"ctc": {"kd": {"low": 1.0, "high": 1e5}}}},
        )
        label, sampler = "ctc", "random"
    kw = dict(trials=14, draws=2, seed=5, sampler=sampler, figures=False)
    run_tune(sc, tmp_path / "own", TuneOptions([label], **kw))
    shared = tmp_path / "shared.db"
    run_tune(sc, tmp_path / "opt", TuneOptions([label], storage=f"sqlite:///{shared}", **kw))
    own, opt = _stored(tmp_path / "own" / "study.db"), _stored(shared)
    assert sorted(own) == list(range(14))
    assert own == opt
    states = {t["state"] for t in own.values()}
    assert "COMPLETE" in states and (case == "tpe" or states == {"COMPLETE", "FAIL"})
    if case == "tpe":  # TPE's relative sampling ran (its attributes are stored) after startup
        assert any("trial_system_attributes" in t for t in own.values())


def test_an_optuna_outside_the_checked_versions_runs_optimize(short, tmp_path, monkeypatch):
    # WriteThrough writes Optuna's private table models: on a version it was not checked on,
    # the own study falls back to study.optimize, and stores the same trials
    import optuna

    from smctrack.studies import tune

    kw = dict(trials=6, draws=2, seed=3, figures=False)
    run_tune(short, tmp_path / "a", TuneOptions(["tntsm"], **kw))

    def refused(*args):
        raise AssertionError("WriteThrough used")

    monkeypatch.setattr(tune, "WriteThrough", refused)
    monkeypatch.setattr(optuna, "__version__", "6.0.0")
    assert not tune.write_through_supported(optuna)
    run_tune(short, tmp_path / "b", TuneOptions(["tntsm"], **kw))
    assert _stored(tmp_path / "a" / "study.db") == _stored(tmp_path / "b" / "study.db")
    monkeypatch.setattr(optuna, "__version__", "5.1.0")
    assert tune.write_through_supported(optuna)


def test_a_trial_of_the_own_study_costs_a_few_sql_statements(short, tmp_path, monkeypatch):
    # Optuna's RDB storage issues ~57 statements per trial (each suggest, attribute and state a
    # transaction; the trials read back for sampling and tell); written through: ~6, no reads
    from sqlalchemy import event

    from smctrack.studies import tune

    rdb = tune._rdb
    seen: list[str] = []

    def counting(optuna, url, own):
        storage = rdb(optuna, url, own)
        event.listen(
            storage.engine, "before_cursor_execute", lambda c, cur, sql, *a: seen.append(sql)
        )
        return storage

    monkeypatch.setattr(tune, "_rdb", counting)
    counts = {}
    for n in (4, 12):
        seen.clear()
        run_tune(
            short, tmp_path / f"n{n}", TuneOptions(["tntsm"], trials=n, draws=2, figures=False)
        )
        counts[n] = (len(seen), sum(q.lstrip().upper().startswith("SELECT") for q in seen))
    per_trial = [(counts[12][i] - counts[4][i]) / 8 for i in (0, 1)]
    assert per_trial[0] <= 8, per_trial
    assert per_trial[1] <= 1, per_trial


def test_a_second_ctrl_c_inside_a_trials_first_write_leaves_one_failed_trial(
    short, tmp_path, monkeypatch
):
    # a KeyboardInterrupt after the trial's row was flushed, before its commit: rolled back, and
    # the trial is stored once, failed and marked interrupted (not also as a RUNNING half-row)
    from smctrack.studies import tune_writethrough

    insert = tune_writethrough._insert_rows
    raised: list[bool] = []

    def interrupted(session, model, rows):
        if model.__tablename__ == "trial_params" and not raised:
            raised.append(True)
            raise KeyboardInterrupt
        return insert(session, model, rows)

    monkeypatch.setattr(tune_writethrough, "_insert_rows", interrupted)
    out = tmp_path / "c"
    with pytest.raises(KeyboardInterrupt):
        run_tune(short, out, TuneOptions(["tntsm"], trials=3, draws=2, figures=False))
    monkeypatch.setattr(tune_writethrough, "_insert_rows", insert)
    assert _db_trials(out / "study.db") == [(0, "FAIL")]
    stored = _stored(out / "study.db")[0]
    assert ("interrupted", "true") in stored["trial_user_attributes"]
    assert len(stored["trial_params"]) == len(search_space(short, "tntsm"))


def test_a_trial_whose_draws_all_diverge_fails_with_its_reason_and_the_study_goes_on(
    short, tmp_path
):
    sc = short.with_changes(
        controllers={"ctc": {"kind": "ctc"}},
        tune={"gains": {"ctc": {"kd": {"low": 1.0, "high": 1e5}}}},
    )
    out = tmp_path / "div"
    run_tune(sc, out, TuneOptions(["ctc"], trials=12, draws=4, sampler="random", figures=False))
    rows = _trials(out)
    states = {r["state"] for r in rows}
    assert len(rows) == 12 and states == {"COMPLETE", "FAIL"}
    assert {r["fail_reason"] for r in rows if r["state"] == "FAIL"} == {"all 4 draws diverged"}


def test_two_workers_finish_n_trials_with_unique_numbers(short_file, tmp_path):
    out = tmp_path / "w"
    res = CliRunner().invoke(
        main,
        [
            "tune",
            str(short_file),
            "--controller",
            "tntsm",
            "--trials",
            "10",
            "--draws",
            "4",
            "--workers",
            "2",
            "--out",
            str(out),
            "--no-figures",
        ],
    )
    assert res.exit_code == 0, res.output
    numbers = [n for n, _ in _db_trials(out / "study.db")]
    assert numbers == list(range(10))
    rows = _trials(out)
    assert [int(r["number"]) for r in rows] == list(range(10))
    assert all(r["state"] == "COMPLETE" or r["fail_reason"] for r in rows)


def test_resume_after_sigkill_keeps_finished_trials(short_file, tmp_path):
    out = tmp_path / "k"
    cmd = [
        sys.executable,
        "-m",
        "smctrack.cli",
        "tune",
        str(short_file),
        "--controller",
        "tntsm",
        "--draws",
        "4",
        "--out",
        str(out),
        "--no-figures",
    ]
    proc = subprocess.Popen(
        [*cmd, "--trials", "100000"],
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 180
    done: list = []
    while time.monotonic() < deadline:
        time.sleep(0.2)
        if (out / "study.db").exists():
            try:
                done = [n for n, s in _db_trials(out / "study.db") if s == "COMPLETE"]
            except sqlite3.Error:
                continue
            if len(done) >= 3:
                break
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert len(done) >= 3
    before = _db_trials(out / "study.db")
    con = sqlite3.connect(out / "study.db")
    params_before = con.execute(
        "SELECT trial_id, param_name, param_value FROM trial_params ORDER BY trial_id, param_name"
    ).fetchall()
    con.close()
    total = sum(s != "RUNNING" for _, s in before) + 5
    r = subprocess.run(
        [*cmd, "--trials", str(total), "--resume"],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    after = _db_trials(out / "study.db")
    # every trial finished before the kill is kept as it was, none is run again
    assert after[: len(before)] == [(n, "FAIL" if s == "RUNNING" else s) for n, s in before]
    con = sqlite3.connect(out / "study.db")
    params_after = con.execute(
        "SELECT trial_id, param_name, param_value FROM trial_params ORDER BY trial_id, param_name"
    ).fetchall()
    con.close()
    assert params_after[: len(params_before)] == params_before
    rows = _trials(out)
    counted = [r for r in rows if r["fail_reason"] != "interrupted"]
    assert len(counted) == total
    assert all(r["state"] == "COMPLETE" or r["fail_reason"].endswith("diverged") for r in counted)
    assert all(r["state"] == "FAIL" for r in rows if r["fail_reason"] == "interrupted")
    assert not (out / "INCOMPLETE").exists()


# -- bad input ---------------------------------------------------------------------------------

BAD = [
    (
        "[tune.gains.tntsm.zeta]\nlow = 1.0\n",
        "tune.gains.tntsm.zeta: unknown gain of tntsm (tunable: eta, kappa, lam, pq, "
        "boundary_layer, theta, singular_floor)",
    ),
    (
        "[tune.gains.tntsm.eta]\nlow = 10.0\nhigh = 1.0\n",
        "tune.gains.tntsm.eta: empty or inverted range low = 10, high = 1 (need low < high)",
    ),
    (
        "[tune.gains.tntsm.eta]\nlow = 10.0\nhigh = 10.0\n",
        "tune.gains.tntsm.eta: empty or inverted range low = 10, high = 10 (need low < high)",
    ),
    (
        "[tune.gains.tntsm.pq]\nlow = 1.41\nhigh = 1.42\n",
        "tune.gains.tntsm.pq: no odd p, q with q <= 15 and 1.41 < p/q < 1.42 (widen the range "
        "or raise tune.max_q)",
    ),
    (
        '[tune.gains.tntsm.eta]\nlow = 0.0\nscale = "linear"\n',
        "tune.gains.tntsm.eta.low: eta must be > 0, got 0",
    ),
    (
        "[tune.gains.nope.eta]\nlow = 1.0\n",
        "tune.gains.nope: unknown controller (known: ntsm, nftsm, tntsm)",
    ),
    (
        "[tune.objective.weights]\nisv = -1.0\n",
        "tune.objective.weights.isv: weight must be a finite number >= 0, got -1.0",
    ),
    (
        '[tune.objective]\nrisk = "quantile"\nlevel = 1.5\n',
        "tune.objective.level: must be a finite number in (0, 1), got 1.5",
    ),
    (
        '[tune.objective]\nrisk = "cvar"\nlevel = 0.0\n',
        "tune.objective.level: must be a finite number in (0, 1), got 0.0",
    ),
    (
        "[tune.objective.weights]\nfoo = 1.0\n",
        "tune.objective.weights: unknown metric 'foo' (known: iae, isv, chattering, "
        "peak_torque, rms_position_error, final_position_error)",
    ),
    (
        '[tune.objective]\npareto = ["iae"]\n',
        "tune.objective.pareto: must be 2 or 3 metric names, got 1",
    ),
    (
        '[tune.objective]\npareto = ["iae", "isv", "chattering", "peak_torque"]\n',
        "tune.objective.pareto: must be 2 or 3 metric names, got 4",
    ),
    (
        '[tune.objective]\npareto = "iae"\n',
        'tune.objective.pareto: must be an array of strings, got "iae" (string)',
    ),
    (
        "[tune.objective]\nweights = {}\n",
        "tune.objective.weights: must name at least one metric with a weight > 0",
    ),
    (
        "[tune.objective]\nweights = { iae = 0.0 }\n",
        "tune.objective.weights: must name at least one metric with a weight > 0",
    ),
    (
        "[tune.objective]\ndiverged_penalty = 0.5\n",
        "tune.objective.diverged_penalty: must exceed 2.1 (the weights' sum, at least 1, + "
        "saturated_penalty), got 0.5",
    ),
    (
        '[tune.objective]\npareto = ["rms_position_error", "bar"]\n',
        "tune.objective.pareto: unknown metric 'bar' (known: iae, isv, chattering, "
        "peak_torque, rms_position_error, final_position_error)",
    ),
]


@pytest.mark.parametrize(
    "table,message", BAD, ids=[m.split(":")[0] + str(i) for i, (_, m) in enumerate(BAD)]
)
def test_bad_tune_table_is_one_line_and_writes_nothing(short, tmp_path, table, message):
    f = tmp_path / "bad.toml"
    f.write_text(dump_scenario(short) + "\n" + table)
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main, ["tune", str(f), "--controller", "tntsm", "--trials", "2", "--out", str(out)]
    )
    assert res.exit_code == 2
    assert res.output == f"error: {f}: {message}\n"
    assert not out.exists()


def test_bad_controller_options(short_file, tmp_path):
    out = tmp_path / "out"
    cases = [
        (
            ["--controller", "zzz"],
            "--controller: no controller 'zzz' in the scenario (known: ntsm, nftsm, tntsm)",
        ),
        ([], "--controller: missing; name the controller to tune (or --all)"),
    ]
    for args, message in cases:
        res = CliRunner().invoke(
            main, ["tune", str(short_file), *args, "--trials", "2", "--out", str(out)]
        )
        assert (res.exit_code, res.output) == (2, f"error: {message}\n")
        assert not out.exists()


def test_resume_of_a_study_for_another_controller_or_scenario(short, short_file, tmp_path):
    out = tmp_path / "r"
    run_tune(short, out, TuneOptions(["tntsm"], trials=2, draws=2, figures=False))
    files = sorted(p.name for p in out.iterdir())
    db = out / "study.db"
    res = CliRunner().invoke(
        main,
        [
            "tune",
            str(short_file),
            "--controller",
            "ntsm",
            "--trials",
            "3",
            "--draws",
            "2",
            "--out",
            str(out),
            "--resume",
        ],
    )
    assert res.exit_code == 2
    assert res.output == (
        f"error: {db}: --resume: holds no study 'tune-ntsm' (it holds 'tune-tntsm'): "
        "another controller; use a new --out\n"
    )
    other = tmp_path / "other.toml"
    other.write_text(dump_scenario(short.with_changes(name="other")))
    res = CliRunner().invoke(
        main,
        [
            "tune",
            str(other),
            "--controller",
            "tntsm",
            "--trials",
            "3",
            "--draws",
            "2",
            "--out",
            str(out),
            "--resume",
        ],
    )
    assert res.exit_code == 2
    assert res.output == (
        f"error: {db}: --resume: the study was made for scenario 'short', controller 'tntsm' "
        "with another scenario ('short', this run: 'other'); use a new --out\n"
    )
    assert sorted(p.name for p in out.iterdir()) == files


@pytest.mark.parametrize(
    "sig,code,word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_a_signal_stops_after_the_trial_in_flight_and_keeps_every_trial(
    short_file, tmp_path, sig, code, word
):
    out = tmp_path / "s"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "smctrack.cli",
            "tune",
            str(short_file),
            "--controller",
            "tntsm",
            "--draws",
            "4",
            "--trials",
            "100000",
            "--out",
            str(out),
            "--no-figures",
        ],
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        time.sleep(0.2)
        try:
            if len(_db_trials(out / "study.db")) >= 3:
                break
        except sqlite3.Error:
            continue
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert err.strip().splitlines()[-1] == (
        f"{word}: every finished trial is in the study; rerun with --resume to continue"
    )
    states = [s for _, s in _db_trials(out / "study.db")]
    assert "RUNNING" not in states and len(states) >= 3
    assert (out / "INCOMPLETE").exists()


# -- multi-objective, several controllers, the Python API ---------------------------------------


def test_pareto_mode_gives_a_front_and_validates_each_point(short, tmp_path):
    sc = short.with_changes(tune={"objective": {"pareto": ["rms_position_error", "isv"]}})
    out = tmp_path / "p"
    doc = run_tune(sc, out, TuneOptions(["tntsm"], trials=8, draws=4))
    d = doc["controllers"]["tntsm"]
    assert d["objectives"] == ["rms_position_error", "isv"]
    assert len(d["best_trials"]) == len(d["validation"]["tuned"]) >= 1
    assert all(len(v["values"]) == 2 for v in d["validation"]["tuned"])
    assert (out / "pareto.png").is_file()
    header = (out / "trials.csv").read_text().splitlines()[0].split(",")
    assert header[2:4] == ["rms_position_error", "isv"]
    # no single point is dominated by another of the front
    vals = d["best_values"]
    for a in vals:
        assert not any(all(x <= y for x, y in zip(b, a, strict=True)) and b != a for b in vals)


def test_pareto_mode_refuses_cmaes(short_file, tmp_path):
    f = tmp_path / "p.toml"
    f.write_text(short_file.read_text() + '\n[tune.objective]\npareto = ["iae", "isv"]\n')
    res = CliRunner().invoke(
        main,
        [
            "tune",
            str(f),
            "--controller",
            "tntsm",
            "--trials",
            "2",
            "--sampler",
            "cmaes",
            "--out",
            str(tmp_path / "o"),
        ],
    )
    assert (res.exit_code, res.output) == (
        2,
        "error: --sampler: cmaes is single-objective; use tpe or random with "
        "tune.objective.pareto\n",
    )
    assert not (tmp_path / "o").exists()


def test_several_controllers_share_the_budget_and_best_toml_holds_each(short, tmp_path):
    out = tmp_path / "two"
    doc = run_tune(short, out, TuneOptions(["ntsm", "tntsm"], trials=3, draws=2, figures=False))
    best = load_scenario(out / "best.toml")
    for lab in ("ntsm", "tntsm"):
        assert len(_trials(out / lab)) == 3
        assert (
            best.controllers[lab].model_dump(mode="json")
            == (doc["controllers"][lab]["best_gains"][0])
        )
    assert best.controllers["nftsm"] == short.controllers["nftsm"]  # not tuned: as it was
    text = (out / "validation.md").read_text()
    assert "Held-out validation: ntsm" in text and "Held-out validation: tntsm" in text


def test_st_tune_returns_the_tuned_scenario_and_writes_nothing_without_out(
    short, tmp_path, monkeypatch
):
    import smctrack as st

    pytest.importorskip("pandas")
    monkeypatch.chdir(tmp_path)
    res = st.tune(short, "tntsm", trials=3, draws=2)
    assert res.out is None and list(tmp_path.iterdir()) == []
    assert len(res.trials) == 3 and set(res.trials["controller"]) == {"tntsm"}
    assert (
        res.scenario.controllers["tntsm"].model_dump(mode="json")
        == (res.doc["controllers"]["tntsm"]["best_gains"][0])
    )


def test_all_with_controller_is_refused_alike_by_the_cli_and_st_tune(short, short_file, tmp_path):
    import smctrack as st

    message = "--all: give either --all or --controller, not both"
    out = tmp_path / "o"
    res = CliRunner().invoke(
        main,
        [
            "tune",
            str(short_file),
            "--all",
            "--controller",
            "tntsm",
            "--trials",
            "2",
            "--out",
            str(out),
        ],
    )
    assert (res.exit_code, res.output) == (2, f"error: {message}\n")
    for controller in ("tntsm", ["tntsm", "ntsm"]):
        with pytest.raises(ValueError) as err:
            st.tune(short, controller, all=True, trials=2, draws=2, out=out)
        assert str(err.value) == message
    assert not out.exists()


def test_without_optuna_one_line_names_the_extra(short_file, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "optuna", None)  # import optuna raises ImportError
    out = tmp_path / "o"
    res = CliRunner().invoke(
        main, ["tune", str(short_file), "--controller", "tntsm", "--trials", "2", "--out", str(out)]
    )
    assert (res.exit_code, res.output) == (
        2,
        "error: smctrack tune needs Optuna: pip install 'smctrack[tune]'\n",
    )
    assert not out.exists()


def test_report_html_shows_the_held_out_table_and_figures(small_tuning):
    out, _ = small_tuning
    text = (out / "report.html").read_text()
    assert "<h1>Gain tuning: short</h1>" in text and "Held-out validation" in text
    assert text.count("data:image/png;base64,") == 2  # history and importance


def test_processes_on_one_storage_share_the_study_and_a_bad_storage_is_one_line(
    short, short_file, tmp_path
):
    url = f"sqlite:///{tmp_path / 'shared.db'}"
    run_tune(
        short, tmp_path / "a", TuneOptions(["tntsm"], trials=3, draws=2, storage=url, figures=False)
    )
    doc = run_tune(
        short, tmp_path / "b", TuneOptions(["tntsm"], trials=5, draws=2, storage=url, figures=False)
    )
    assert doc["controllers"]["tntsm"]["trials_run"] == 2  # joined: 3 there, 2 more
    assert [int(r["number"]) for r in _trials(tmp_path / "b")] == list(range(5))
    assert not (tmp_path / "b" / "study.db").exists()
    other = tmp_path / "other.toml"
    other.write_text(dump_scenario(short.with_changes(name="other")))
    cases = [
        (
            str(other),
            url,
            "--storage: study 'tune-tntsm': the study was made for scenario 'short', controller "
            "'tntsm' with another scenario ('short', this run: 'other'); use a new --out",
        ),
        (
            str(short_file),
            "nosuch://x",
            "--storage: cannot open 'nosuch://x': Can't load plugin: sqlalchemy.dialects:nosuch",
        ),
    ]
    for scenario, storage, message in cases:
        out = tmp_path / "c"
        res = CliRunner().invoke(
            main,
            [
                "tune",
                scenario,
                "--controller",
                "tntsm",
                "--trials",
                "6",
                "--draws",
                "2",
                "--storage",
                storage,
                "--out",
                str(out),
            ],
        )
        assert (res.exit_code, res.output) == (2, f"error: {message}\n")
        assert not out.exists()


def test_a_sweep_that_varies_the_tuned_gains_is_one_line(short, tmp_path):
    from test_sweep import SWEEP  # varies controllers.*.kappa

    f = tmp_path / "v.toml"
    f.write_text(dump_scenario(short.model_copy(update={"sweep": None})) + SWEEP)
    out = tmp_path / "o"
    res = CliRunner().invoke(
        main, ["tune", str(f), "--controller", "tntsm", "--trials", "2", "--out", str(out)]
    )
    assert (res.exit_code, res.output) == (
        2,
        f"error: {f}: sweep.vary.controllers.*.kappa: varies a gain of controller 'tntsm', "
        "which tune sets; remove it from [sweep.vary] to tune this controller\n",
    )
    assert not out.exists()


def test_all_tunes_every_controller_then_compares_the_tuned_gains(short_file, tmp_path):
    out = tmp_path / "all"
    res = CliRunner().invoke(
        main,
        [
            "tune",
            str(short_file),
            "--all",
            "--trials",
            "2",
            "--draws",
            "2",
            "--out",
            str(out),
            "--no-figures",
        ],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "tune.json").read_text())
    assert list(doc["controllers"]) == ["ntsm", "nftsm", "tntsm"]
    ranked = json.loads((out / "compare" / "compare.json").read_text())
    best = load_scenario(out / "best.toml")
    for lab in doc["controllers"]:
        assert ranked["controllers"][lab] == best.controllers[lab].model_dump(mode="json")
    assert "compare/report.html" in (out / "report.html").read_text()


def test_two_processes_on_one_sqlite_storage_finish_n_trials_in_all(short_file, tmp_path):
    db = tmp_path / "shared.db"
    url = f"sqlite:///{db}"
    cmd = [
        sys.executable,
        "-m",
        "smctrack.cli",
        "tune",
        str(short_file),
        "--controller",
        "tntsm",
        "--draws",
        "2",
        "--trials",
        "12",
        "--storage",
        url,
        "--no-figures",
    ]
    procs = [
        subprocess.Popen(
            [*cmd, "--out", str(tmp_path / f"p{i}")],
            env=_env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    rows = _db_trials(db)
    assert [n for n, _ in rows] == list(range(len(rows)))  # no number twice
    # each process counts the other's trials; a race at the very end may add one more
    assert 12 <= len(rows) <= 13 and {s for _, s in rows} <= {"COMPLETE", "FAIL"}
    ran = [
        json.loads((tmp_path / f"p{i}" / "tune.json").read_text())["controllers"]["tntsm"][
            "trials_run"
        ]
        for i in range(2)
    ]
    assert sum(ran) == len(rows)


# -- issue 12 ---------------------------------------------------------------------------------


def test_a_diverged_draw_never_scores_better_than_a_finished_one():
    from smctrack.engine.simulate import BATCH_COLUMNS

    rows = np.ones((4, len(BATCH_COLUMNS)))
    rows[:, BATCH_COLUMNS.index("status")] = 0
    rows[:, BATCH_COLUMNS.index("saturated_fraction")] = 0
    spec = TuneObjective(weights={"iae": 1.0}, risk="mean", diverged_penalty=3.0)
    obj = Objective.from_baseline(spec, rows)
    bad = rows.copy()
    bad[1, BATCH_COLUMNS.index("iae_u")] = 19.0  # cost 10 (scale 2): above the penalty, kept
    bad[2, BATCH_COLUMNS.index("status")] = 1  # diverged: at least the worst finished draw
    assert obj.score(bad).values == pytest.approx(((1 + 10 + 10 + 1) / 4,))
    assert obj.unscaled == ()
    rows[:, BATCH_COLUMNS.index("chattering")] = 0.0
    assert Objective.from_baseline(spec, rows).unscaled == ("chattering",)


def test_cmaes_runs_trials_and_without_cmaes_is_one_line(short, short_file, tmp_path, monkeypatch):
    out = tmp_path / "c"
    run_tune(short, out, TuneOptions(["tntsm"], trials=4, draws=2, sampler="cmaes", figures=False))
    rows = _trials(out)
    assert len(rows) == 4 and {r["state"] for r in rows} <= {"COMPLETE", "FAIL"}
    assert any(r["state"] == "COMPLETE" for r in rows)
    monkeypatch.setitem(sys.modules, "cmaes", None)  # import cmaes raises ImportError
    out2 = tmp_path / "c2"
    res = CliRunner().invoke(
        main,
        ["tune", str(short_file), "--controller", "tntsm", "--trials", "2", "--sampler", "cmaes"]
        + ["--out", str(out2)],
    )
    assert (res.exit_code, res.output) == (
        2,
        "error: --sampler: cmaes needs the cmaes package: pip install 'smctrack[tune]'\n",
    )
    assert not out2.exists()


def test_a_stale_running_trial_on_a_shared_storage_is_waited_for_and_not_listed(
    short, tmp_path, monkeypatch
):
    import optuna

    import smctrack.studies.tune as tune_mod

    db = tmp_path / "shared.db"
    url = f"sqlite:///{db}"
    run_tune(
        short, tmp_path / "a", TuneOptions(["tntsm"], trials=2, draws=2, storage=url, figures=False)
    )
    # a process killed in the middle of a trial: RUNNING, its last heartbeat long ago
    storage = optuna.storages.RDBStorage(url, heartbeat_interval=10, grace_period=60)
    trial = optuna.load_study(study_name="tune-tntsm", storage=storage).ask()
    storage.record_heartbeat(trial._trial_id)
    storage.engine.dispose()
    con = sqlite3.connect(db)
    con.execute("UPDATE trial_heartbeats SET heartbeat = datetime('now', '-1 hour')")
    con.commit()
    con.close()
    monkeypatch.setattr(tune_mod, "SHARED_POLL_S", 0.05)
    doc = run_tune(
        short, tmp_path / "b", TuneOptions(["tntsm"], trials=4, draws=2, storage=url, figures=False)
    )
    states = [s for _, s in _db_trials(db)]
    assert states.count("RUNNING") == 0 and len(states) == 4  # 2, the stale one, 1 more
    rows = _trials(tmp_path / "b")
    assert [r["state"] for r in rows].count("RUNNING") == 0 and len(rows) == 4
    assert rows[2]["fail_reason"] == "no heartbeat (its process died)"
    assert doc["controllers"]["tntsm"]["trials_run"] == 1
    assert "RUNNING" not in doc["controllers"]["tntsm"]["trial_states"]


def test_sqlite_side_files_stay_the_jobs_own_for_a_resume(small_tuning, tmp_path, short):
    import shutil

    out, _ = small_tuning
    assert not (out / "study.db-wal").exists() and not (out / "study.db-shm").exists()
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    for side in ("study.db-wal", "study.db-shm"):  # left by a connection closed late
        (copy / side).write_bytes(b"")
    doc = run_tune(short, copy, TuneOptions(["tntsm"], trials=21, draws=8, seed=0, resume=True))
    assert doc["controllers"]["tntsm"]["trials_run"] == 1


def test_resume_with_other_draws_seed_or_sampler_names_the_option(short, tmp_path):
    out = tmp_path / "r"
    run_tune(short, out, TuneOptions(["tntsm"], trials=2, draws=2, figures=False))
    db = out / "study.db"
    head = f"{db}: --resume: the study was made for scenario 'short', controller 'tntsm' with "
    for kw, what in (
        ({"draws": 3}, "another --draws (2, this run: 3)"),
        ({"seed": 5}, "another --seed (0, this run: 5)"),
        ({"sampler": "random"}, "another --sampler ('tpe', this run: 'random')"),
    ):
        args = {"draws": 2, **kw}
        with pytest.raises(ValueError) as err:
            run_tune(
                short, out, TuneOptions(["tntsm"], trials=3, resume=True, figures=False, **args)
            )
        assert str(err.value) == head + what + "; use a new --out"
    # another precision (or any other field) said "another scenario contents" (found by review)
    fast = short.with_changes(tune={"precision": "fast"})
    with pytest.raises(ValueError) as err:
        run_tune(fast, out, TuneOptions(["tntsm"], trials=3, draws=2, resume=True, figures=False))
    assert str(err.value) == (
        f'{db}: --resume: [tune] precision: the study was run with "exact", this run asks for '
        '"fast" (or --precision); use a new --out'
    )
    heavier = short.with_changes(robot={"m_c": 20.0})
    with pytest.raises(ValueError) as err:
        run_tune(
            heavier, out, TuneOptions(["tntsm"], trials=3, draws=2, resume=True, figures=False)
        )
    assert str(err.value) == (
        f"{db}: --resume: robot: the study was made with another robot (scenario 'short', "
        "controller 'tntsm'); use a new --out"
    )


def test_resume_ignores_fields_no_trial_reads_and_names_a_real_edit(short, short_file, tmp_path):
    """--resume after an edit of the description, the assumptions or [sweep] runs / seed alone
    continues the study (description alone refused it, while a sweep resumed through it); an
    edit of a gain is still refused, naming the field."""
    out = tmp_path / "r"
    run_tune(short, out, TuneOptions(["tntsm"], trials=2, draws=2, figures=False))
    sweep = short.sweep.model_dump(mode="python")
    harmless = short.with_changes(
        description="edited",
        assumptions={"final_time": "an edited assumption"},
        sweep={**sweep, "runs": sweep["runs"] + 7, "seed": sweep["seed"] + 1},
    )
    assert dump_scenario(harmless) != dump_scenario(short)
    edited = tmp_path / "edited.toml"
    edited.write_text(dump_scenario(harmless))
    res = CliRunner().invoke(
        main,
        ["tune", str(edited), "--controller", "tntsm", "--trials", "3", "--draws", "2"]
        + ["--out", str(out), "--resume", "--no-figures"],
    )
    assert res.exit_code == 0, res.output
    assert len(_trials(out)) == 3
    eta = short.controllers["ntsm"].eta
    edited.write_text(dump_scenario(harmless.with_changes(controllers={"ntsm": {"eta": eta + 1}})))
    res = CliRunner().invoke(
        main,
        ["tune", str(edited), "--controller", "tntsm", "--trials", "4", "--draws", "2"]
        + ["--out", str(out), "--resume", "--no-figures"],
    )
    assert res.exit_code == 2
    assert res.output.splitlines()[-1] == (
        f"error: {out / 'study.db'}: --resume: controllers: the study was made with another "
        "controllers (scenario 'short', controller 'tntsm'); use a new --out"
    )
    assert len(_trials(out)) == 3


def test_a_study_that_hashed_every_field_is_not_said_to_differ_in_one(short):
    """A study made before RESUME_IGNORES hashed [sweep] with its runs and seed: its digest of
    'sweep' differs although the sweep did not change, so the line must not name it."""
    from smctrack.studies.tune import _mismatch, study_identity

    want = study_identity(short, "tntsm", 2, 0)
    old = {**want, "scenario_sha": "0" * 16}
    old["scenario_fields"] = {**want["scenario_fields"], "sweep": "0" * 12}
    del old["unread"]
    assert _mismatch("db", old, want) == (
        "db: the study was made for scenario 'short', controller 'tntsm' with another scenario "
        f"contents ('{'0' * 16}', this run: '{want['scenario_sha']}'); use a new --out"
    )


@pytest.mark.parametrize(
    "kw,message",
    [
        ({"trials": 0}, "trials: must be an integer in [1, 1000000], got 0"),
        ({"draws": 0}, "draws: must be an integer in [1, 100000], got 0"),
        ({"seed": -1}, "seed: must be an integer >= 0, got -1"),
        ({"workers": 0}, "workers: must be an integer in [1, 256], got 0"),
        ({"trials": 2.5}, "trials: must be an integer in [1, 1000000], got 2.5"),
    ],
)
def test_st_tune_checks_its_arguments_like_the_cli(short, tmp_path, kw, message):
    import smctrack as st

    args = {"trials": 2, "draws": 2, **kw}
    with pytest.raises(ValueError) as err:
        st.tune(short, "tntsm", out=tmp_path / "o", **args)
    assert str(err.value) == message
    assert not (tmp_path / "o").exists()


def test_a_tune_whose_every_trial_diverges_says_what_to_do(short, tmp_path, monkeypatch):
    from smctrack.engine.simulate import BATCH_COLUMNS
    from smctrack.studies.tune import DrawSet

    def diverged(self, law, kin=None):
        rows = np.ones((self.draws, len(BATCH_COLUMNS)))
        rows[:, BATCH_COLUMNS.index("status")] = 1
        return rows

    monkeypatch.setattr(DrawSet, "run", diverged)
    with pytest.raises(ValueError) as err:
        run_tune(short, tmp_path / "d", TuneOptions(["tntsm"], trials=2, draws=2, figures=False))
    assert str(err.value) == (
        "tntsm: no trial finished with a score (every draw diverged in every trial); narrow "
        "the ranges in [tune.gains], then rerun with --overwrite (--resume would only add "
        "trials to these failed ones)"
    )


def test_an_error_after_a_deferred_signal_ends_the_study_as_the_signal():
    """A Ctrl-C while a trial runs is deferred until the trial is stored; an error raised
    before the study stops (a bug, a bad input) must still end it as the interrupt, as the CLI
    treats any error after a signal (docs/outputs.md)."""
    import signal as sig

    from smctrack.studies.tune import _deferred_signals

    with pytest.raises(KeyboardInterrupt) as info:
        with _deferred_signals([]):
            sig.raise_signal(sig.SIGINT)  # deferred: recorded, the block goes on
            raise ValueError("controllers.ntsm.eta: a failure after the signal")
    assert isinstance(info.value.__context__, ValueError)
    assert sig.getsignal(sig.SIGINT) is sig.default_int_handler
    with pytest.raises(ValueError):  # without a signal an error stays the error
        with _deferred_signals([]):
            raise ValueError("no signal")


# -- a study is never replaced, repeated, shared past its lock or read back damaged -----------


@pytest.fixture(scope="module")
def tiny():
    """The paper's scenario over 1 s: a trial on one or two draws takes milliseconds."""
    return builtin_scenario("paper").with_changes(final_time=1.0, name="tiny")


@pytest.fixture(scope="module")
def tiny_file(tiny, tmp_path_factory):
    f = tmp_path_factory.mktemp("tiny") / "tiny.toml"
    f.write_text(dump_scenario(tiny))
    return f


def _tune_args(scenario_file, out, *extra, trials=4):
    return [
        "tune",
        str(scenario_file),
        "--controller",
        "ntsm",
        "--trials",
        str(trials),
        "--draws",
        "1",
        "--out",
        str(out),
        "--no-figures",
        *extra,
    ]


def _snapshot(folder: Path) -> dict:
    """Every entry of ``folder``: a regular file's bytes, else its type."""
    out = {}
    for p in sorted(folder.rglob("*")):
        st = os.lstat(p)
        key = p.relative_to(folder).as_posix()
        out[key] = p.read_bytes() if p.is_file() and not p.is_symlink() else oct(st.st_mode)
    return out


def _params(folder: Path) -> list[tuple]:
    """The gain set of each trial of trials.csv (its parameter columns), by number."""
    rows = _trials(folder)
    names = [k for k in rows[0] if k not in _NOT_PARAMS and not k.startswith("risk_")]
    return [tuple(r[k] for k in names) for r in rows]


_NOT_PARAMS = {"number", "state", "score", "diverged", "saturated", "seconds", "fail_reason"}


def test_a_rerun_without_resume_refuses_to_replace_the_study(tiny, tiny_file, tmp_path):
    out = tmp_path / "d"
    run_tune(tiny, out, TuneOptions(["ntsm"], trials=3, draws=1, figures=False))
    before = _snapshot(out)
    res = CliRunner().invoke(main, _tune_args(tiny_file, out, trials=2))
    assert res.exit_code == 2, res.output
    assert res.output == (
        f"error: {out / 'study.db'}: holds the study of an earlier tune; use --resume to "
        "continue it (a larger --trials adds trials), --overwrite to replace it, or another "
        "--out\n"
    )
    assert _snapshot(out) == before  # the 3 trials are still there, nothing was touched
    res = CliRunner().invoke(main, _tune_args(tiny_file, out, "--overwrite", trials=2))
    assert res.exit_code == 0, res.output
    assert [n for n, _ in _db_trials(out / "study.db")] == [0, 1]


@pytest.mark.parametrize("sampler", ["tpe", "random", "cmaes"])
def test_a_resumed_study_continues_the_samplers_stream(tiny, tmp_path, sampler):
    # the sampler restarted from --seed drew trials 0-3's gains again as trials 4-7
    import shutil

    import optuna

    kw = dict(draws=1, seed=3, sampler=sampler, figures=False)
    a, b = tmp_path / "a", tmp_path / "b"
    run_tune(tiny, a, TuneOptions(["ntsm"], trials=4, **kw))
    shutil.copytree(a, b)
    run_tune(tiny, a, TuneOptions(["ntsm"], trials=8, resume=True, **kw))
    gains = _params(a)
    assert len(gains) == 8 and len(set(gains)) == 8, gains
    # the same seed and the same interruptions give the same trials
    run_tune(tiny, b, TuneOptions(["ntsm"], trials=8, resume=True, **kw))
    assert _params(b) == gains
    # and a plain Optuna reads the same study back
    study = optuna.load_study(study_name="tune-ntsm", storage=f"sqlite:///{a / 'study.db'}")
    assert [t.number for t in study.get_trials()] == list(range(8))


def test_a_storage_in_another_smctrack_folder_is_refused(tiny, tiny_file, tmp_path):
    import fcntl

    from smctrack.output.outdir import LOCK_NAME

    tc = tmp_path / "tc"
    run_tune(tiny, tc, TuneOptions(["ntsm"], trials=2, draws=1, figures=False))
    (tc / "sub").mkdir()
    (tmp_path / "link.db").symlink_to(tc / "study.db")
    before = _snapshot(tc)
    # the lock held, as while that tune runs
    fd = os.open(tc / LOCK_NAME, os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        for url in (
            f"sqlite:///{tc / 'study.db'}",
            f"sqlite:///{tc / 'sub' / '..' / 'study.db'}",
            f"sqlite:///{tc / 'sub' / 'other.db'}",
            f"sqlite:///{tmp_path / 'link.db'}",  # resolved
        ):
            out = tmp_path / "tc2"
            res = CliRunner().invoke(main, _tune_args(tiny_file, out, "--storage", url))
            assert res.exit_code == 2, res.output
            assert res.output == (
                f"error: --storage: {url!r} lies in {tc}, the output folder of another "
                "smctrack job (its files are that job's alone); use a database outside "
                "smctrack's output folders, or that folder as --out with --resume\n"
            )
            assert not out.exists()
        # a hard link made outside the folder: the file is the same study
        os.link(tc / "study.db", tmp_path / "hard.db")
        try:
            url = f"sqlite:///{tmp_path / 'hard.db'}"
            res = CliRunner().invoke(
                main, _tune_args(tiny_file, tmp_path / "tc3", "--storage", url)
            )
            assert res.exit_code == 2 and res.output == (
                f"error: --storage: {tmp_path / 'hard.db'} has 2 hard links: one may be another "
                "smctrack job's study (a folder's files are that job's alone); use a copy of the "
                "file\n"
            ), res.output
        finally:
            os.unlink(tmp_path / "hard.db")
    finally:
        os.close(fd)
    assert _snapshot(tc) == before
    # a database outside any output folder is still shared as before
    url = f"sqlite:///{tmp_path / 'shared.db'}"
    res = CliRunner().invoke(main, _tune_args(tiny_file, tmp_path / "x", "--storage", url))
    assert res.exit_code == 0, res.output


def test_the_own_study_never_writes_a_second_row_for_a_number(tiny, tmp_path, monkeypatch):
    # another process adds a trial to the study between two of this one's: the next trial is
    # refused with one line (no row for it), rather than stored beside the other's number
    import optuna

    from smctrack.studies import tune_writethrough

    out = tmp_path / "t"
    db = out / "study.db"
    insert = tune_writethrough._insert_trial
    calls: list[int] = []

    def intruded(rdb, study_id, t):
        calls.append(t.number)
        if len(calls) == 3:
            other = optuna.load_study(study_name="tune-ntsm", storage=f"sqlite:///{db}")
            other.ask()  # number 2, RUNNING, written by "another process"
        return insert(rdb, study_id, t)

    monkeypatch.setattr(tune_writethrough, "_insert_trial", intruded)
    with pytest.raises(ValueError) as err:
        run_tune(tiny, out, TuneOptions(["ntsm"], trials=5, draws=1, figures=False))
    assert str(err.value) == (
        f"{db}: trial 2: the study holds 3 trials, not 2: another process writes it; "
        "nothing was written for this trial"
    )
    numbers = [n for n, _ in _db_trials(db)]
    assert numbers == [0, 1, 2]


def test_a_stale_duplicate_row_is_renumbered_and_every_trial_listed_once(tiny, tmp_path):
    # a RUNNING row of a dead process beside the COMPLETE trial of the same number (left by a
    # --storage into a running tune's study.db): Optuna read only the RUNNING one back, so
    # --resume kept it RUNNING and trials.csv omitted the finished trial
    import optuna

    out = tmp_path / "t"
    db = out / "study.db"
    run_tune(tiny, out, TuneOptions(["ntsm"], trials=3, draws=1, figures=False))
    con = sqlite3.connect(db)
    con.execute(
        "INSERT INTO trials (number, study_id, state, datetime_start) "
        "VALUES (1, 1, 'RUNNING', '2026-01-01 00:00:00')"
    )
    con.commit()
    con.close()
    complete = [r["score"] for r in _trials(out)]
    run_tune(tiny, out, TuneOptions(["ntsm"], trials=5, draws=1, figures=False, resume=True))
    rows = _trials(out)
    assert [int(r["number"]) for r in rows] == list(range(6))
    assert [r["score"] for r in rows[:3]] == complete  # the finished trials, as they were
    assert (rows[3]["state"], rows[3]["fail_reason"]) == ("FAIL", "interrupted")
    assert [s for _, s in _db_trials(db)].count("RUNNING") == 0
    study = optuna.load_study(study_name="tune-ntsm", storage=f"sqlite:///{db}")
    assert [t.number for t in study.get_trials()] == list(range(6))


@pytest.fixture(scope="module")
def tiny_study(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "base"
    run_tune(tiny, out, TuneOptions(["ntsm"], trials=3, draws=1, figures=False))
    return out


def _sql(*statements):
    def apply(db: Path) -> None:
        con = sqlite3.connect(db)
        for s in statements:
            con.execute(s)
        con.commit()
        con.close()

    return apply


def _bytes_at(offset: int, n: int):
    def apply(db: Path) -> None:
        b = bytearray(db.read_bytes())
        b[offset : offset + n] = bytes(range(256)) * (n // 256) + bytes(n % 256)
        db.write_bytes(bytes(b))

    return apply


def _replace_by_schema(db: Path) -> None:
    db.unlink()
    _sql("CREATE TABLE foo (x)")(db)


def _directory(db: Path) -> None:
    db.unlink()
    db.mkdir()


def _fifo(suffix: str):
    return lambda db: os.mkfifo(f"{db}{suffix}")


NO_STUDY = "restore it from a copy, or use --overwrite without --resume to start a new study"
NOT_REGULAR = (
    "the study database and SQLite's side files must be regular files (move it away, or "
    "choose another --out)"
)
CORRUPT = {
    "truncated": (
        lambda db: db.write_bytes(db.read_bytes()[:20000]),
        f"--resume: not a readable Optuna study database (database disk image is malformed); "
        f"{NO_STUDY}",
    ),
    "empty": (
        lambda db: db.write_bytes(b""),
        "--resume: not a readable Optuna study database (no such table: "
        f"study_user_attributes); {NO_STUDY}",
    ),
    "garbage": (
        lambda db: db.write_bytes(bytes(range(256)) * 200),
        f"--resume: not a readable Optuna study database (file is not a database); {NO_STUDY}",
    ),
    "damaged page": (
        _bytes_at(4096 * 3, 4096),
        f"--resume: not a readable Optuna study database (database disk image is malformed); "
        f"{NO_STUDY}",
    ),
    "wrong schema": (
        _replace_by_schema,
        "--resume: not a readable Optuna study database (no such table: "
        f"study_user_attributes); {NO_STUDY}",
    ),
    "no values table": (
        _sql("DROP TABLE trial_values"),
        f"--resume: study 'tune-ntsm': not Optuna's tables (no such table: trial_values); "
        f"{NO_STUDY}",
    ),
    "nan value": (
        _sql("UPDATE trial_values SET value = 'nan' WHERE trial_id = 2"),
        f"--resume: study 'tune-ntsm': trial 1: objective 0 is 'nan', not a number; {NO_STUDY}",
    ),
    "null value": (
        _sql("UPDATE trial_values SET value = NULL WHERE trial_id = 2"),
        f"--resume: study 'tune-ntsm': trial 1: objective 0 is NULL, not a number; {NO_STUDY}",
    ),
    "complete without values": (
        _sql("DELETE FROM trial_values WHERE trial_id = 3"),
        f"--resume: study 'tune-ntsm': trial 2 is COMPLETE with 0 value(s), not 1; {NO_STUDY}",
    ),
    "complete without a parameter": (
        _sql("DELETE FROM trial_params WHERE trial_id = 3"),
        "--resume: study 'tune-ntsm': trial 2 is COMPLETE without its parameter(s) eta, kappa, "
        f"lam, pq; {NO_STUDY}",
    ),
    "attribute not json": (
        _sql("UPDATE study_user_attributes SET value_json = '{bad'"),
        "--resume: study 'tune-ntsm': an attribute is not JSON (Expecting property name "
        f"enclosed in double quotes: line 1 column 2 (char 1)); {NO_STUDY}",
    ),
    "distribution not json": (
        _sql("UPDATE trial_params SET distribution_json = '{bad' WHERE trial_id = 1"),
        "--resume: study 'tune-ntsm': Optuna cannot read it back (Expecting property name "
        f"enclosed in double quotes: line 1 column 2 (char 1)); {NO_STUDY}",
    ),
    "unknown state": (
        _sql("UPDATE trials SET state = 'WHAT' WHERE trial_id = 1"),
        "--resume: study 'tune-ntsm': Optuna cannot read it back ('WHAT' is not among the "
        "defined enum values. Enum name: trialstate. Possible values: RUNNING, COMPLETE, "
        f"PRUNED, ..., WAITING); {NO_STUDY}",
    ),
    "schema version": (
        _sql("UPDATE alembic_version SET version_num = 'v9.9.9'"),
        "--resume: study 'tune-ntsm': Optuna cannot read it back (The runtime optuna version",
    ),
    "a directory": (_directory, f"is a directory; {NOT_REGULAR}"),
    "deleted": (
        lambda db: db.unlink(),
        "--resume: missing, though {out}/.smctrack.json lists it (the study of an earlier "
        "run); restore it, or use --overwrite without --resume to start a new study",
    ),
}
FIFOS = {"journal fifo": "-journal", "wal fifo": "-wal", "shm fifo": "-shm"}


@pytest.mark.parametrize("case", [*CORRUPT, *FIFOS])
def test_a_damaged_study_is_one_line_and_leaves_the_folder_as_it_was(
    tiny_study, tiny_file, tmp_path, case
):
    import shutil

    out = tmp_path / "c"
    shutil.copytree(tiny_study, out)
    db = out / "study.db"
    if case in FIFOS:
        _fifo(FIFOS[case])(db)
        where, message = Path(f"{db}{FIFOS[case]}"), f"is a FIFO; {NOT_REGULAR}"
    else:
        damage, message = CORRUPT[case]
        damage(db)
        where, message = db, message.replace("{out}", str(out))
    before = _snapshot(out)
    for extra in (["--resume"], []):  # continued, or (without --resume) replaced: neither
        if case == "deleted" and not extra:
            continue  # (no study left to keep: a rerun starts a new one)
        args = _tune_args(tiny_file, out, *extra)
        if case in FIFOS:  # a subprocess: SQLite would block for ever opening the FIFO
            r = subprocess.run(
                [sys.executable, "-m", "smctrack.cli", *args],
                env=_env(),
                capture_output=True,
                text=True,
                timeout=120,
            )
            code, output = r.returncode, r.stderr
        else:
            res = CliRunner().invoke(main, args)
            code, output = res.exit_code, res.output
        assert code == 2, output
        lines = output.splitlines()
        assert len(lines) == 1, output
        if extra or case in FIFOS or case == "a directory":
            assert lines[0].startswith(f"error: {where}: {message}"), lines[0]
        else:  # without --resume: the study is kept, whatever its state
            assert lines[0].startswith(f"error: {db}: holds the study of an earlier tune")
        assert _snapshot(out) == before


#: a FIFO or a link put at a study file after check_db_files looked (the check made a no-op)
_RACED = """
import sys
from pathlib import Path
import smctrack.studies.tune_storage as t
if {raced}:
    t.check_db_files = lambda out: None
try:
    {call}
except ValueError as exc:
    print(exc)
    sys.exit(2)
print("no error")
"""


def _run_raced(call: str, timeout: float = 30, raced: bool = True) -> subprocess.CompletedProcess:
    """``call`` (in ``smctrack.studies.tune_storage``, as ``t``; ``raced``: with check_db_files a
    no-op) in a subprocess, so that a blocked open fails the test with ``TimeoutExpired``
    rather than hanging pytest."""
    return subprocess.run(
        [sys.executable, "-c", _RACED.format(call=call, raced=raced)],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.parametrize("suffix", ["", "-journal", "-wal"])
@pytest.mark.parametrize("kind", ["fifo", "symlink"])
def test_the_resume_check_reads_only_regular_study_files(tiny_study, tmp_path, suffix, kind):
    """The read-only copy of study.db and its -journal / -wal opens each as a regular file only:
    a FIFO (it would block the copy) or a link (followed out of the folder) swapped in after
    check_db_files looked is one line naming it (a FIFO or link was skipped or followed)."""
    import shutil

    out = tmp_path / "c"
    shutil.copytree(tiny_study, out)
    db = out / "study.db"
    target = Path(f"{db}{suffix}")
    target.unlink(missing_ok=True)
    if kind == "fifo":
        os.mkfifo(target)
    else:
        outside = tmp_path / "outside.db"
        shutil.copyfile(tiny_study / "study.db", outside)
        target.symlink_to(outside)
    before = _snapshot(out)
    r = _run_raced(f"t.check_sqlite_study(Path({str(db)!r}), 'tune-ntsm', {{}})")
    assert r.returncode == 2, r.stdout + r.stderr
    what = "a FIFO" if kind == "fifo" else "a symbolic link"
    assert r.stdout.splitlines() == [
        f"{target}: is {what}; {NOT_REGULAR}",
    ], r.stdout + r.stderr
    assert _snapshot(out) == before


@pytest.mark.parametrize("suffix", ["-wal", "-journal"])
def test_closing_the_wal_never_waits_on_a_fifo(tmp_path, suffix):
    """_close_wal at the end of a tune connects to study.db, and SQLite would open a FIFO put at
    study.db-wal (or -journal) during the job and block for ever reading it: one line naming
    it instead, within seconds."""
    db = tmp_path / "study.db"
    con = sqlite3.connect(db)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("CREATE TABLE x (v)")
    con.execute("INSERT INTO x VALUES (1)")
    con.commit()
    con.close()
    os.mkfifo(f"{db}{suffix}")
    t0 = time.monotonic()
    r = _run_raced(f"t._close_wal(Path({str(db)!r}))", timeout=20, raced=False)
    assert time.monotonic() - t0 < 20
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stdout.splitlines() == [f"{db}{suffix}: is a FIFO; {NOT_REGULAR}"]

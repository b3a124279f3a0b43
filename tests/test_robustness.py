"""Robustness checks (smctrack.studies.robustness, ``smctrack validate``, tune's validation):
gain sets re-run under perturbations of the evaluation, fragile metrics flagged with the
perturbation that moved them, and the robust objective's expanded draws."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from smctrack import dump_scenario
from smctrack.cli import main
from smctrack.studies import robustness as rb
from smctrack.studies.reproduce import builtin_scenario

#: the T-NTSM gains `smctrack tune paper --controller tntsm --trials 24 --draws 6 --seed 3`
#: found (issue 25), with tanh switching: a regime of the 1 ms discretisation
FRAGILE_TNTSM = {
    "kind": "tntsm",
    "eta": 2.027498644532994,
    "kappa": 0.44118690293408874,
    "lam": 0.1904300134181193,
    "p": 23,
    "q": 13,
    "switching": "tanh",
    "boundary_layer": 0.05,
    "theta": 49.63986771607273,
    "singular_floor": 1.2896402743306092e-05,
}


@pytest.fixture(scope="module")
def fragile():
    """The paper's scenario over 6 s (a whole number of 0.8 and 1.2 ms periods) with the
    fragile gains and the tuned kinematic gains of the same file."""
    return builtin_scenario("paper").with_changes(
        final_time=6.0,
        name="fragile",
        kinematic={"k1": 0.19, "k2": 0.19},
        controllers={"tntsm": FRAGILE_TNTSM},
    )


def test_the_fragile_tuned_tntsm_is_flagged_naming_the_perturbation(fragile):
    doc = rb.check_gains(
        fragile, "tntsm", {"tuned": fragile.controllers["tntsm"]}, 4, 0, mujoco=False
    )
    names = [p["name"] for p in doc["perturbations"]]
    assert names == ["period -20 %", "period +20 %", "substeps x10", "noise"]
    moved = {(f["metric"], f["perturbation"]) for f in doc["fragile"]}
    assert ("isv", "period +20 %") in moved and ("peak_torque", "period +20 %") in moved
    isv = doc["results"]["period +20 %"]["tuned"]["change"]["isv"]
    assert isv > 1.0  # (more than doubles)
    line = rb.fragile_line(doc)
    assert line.startswith("tntsm: fragile (tuned): ") and "under period +20 %" in line
    md = rb.robustness_markdown(doc)
    assert "fragile**" in md and "| period +20 % |" in md


def test_the_papers_gains_with_a_smooth_switch_are_not_flagged_under_substeps(fragile):
    """Finer plant integration moves no metric of the scenario's own (smooth) gains."""
    own = (
        builtin_scenario("paper")
        .controllers["tntsm"]
        .model_copy(update={"switching": "tanh", "boundary_layer": 0.05})
    )
    doc = rb.check_gains(fragile, "tntsm", {"own": own}, 3, 0, mujoco=False)
    assert not [f for f in doc["fragile"] if f["perturbation"] == "substeps x10"]
    ch = doc["results"]["substeps x10"]["own"]["change"]
    assert all(abs(v) < 0.01 for v in ch.values() if v is not None)


def test_a_gain_set_made_period_sensitive_on_purpose_is_flagged():
    """Sign switching (the paper's NTSM): the torque jumps by about 2 eta every period, so its
    total variation per second (chattering) scales as 1/h, about +25 % at 0.8 h: flagged; the
    same gains with a wide boundary layer do not chatter and no metric of theirs moves with h."""
    sc = builtin_scenario("paper").with_changes(final_time=3.0, name="sens")
    sign = sc.controllers["ntsm"]
    assert sign.switching == "sign"
    smooth = sign.model_copy(update={"switching": "tanh", "boundary_layer": 50.0})
    doc = rb.check_gains(sc, "ntsm", {"sign": sign, "smooth": smooth}, 3, 0, mujoco=False)
    c = doc["results"]["period -20 %"]["sign"]["change"]["chattering"]
    assert c == pytest.approx(0.25, abs=0.05)
    flagged = {(f["gains"], f["metric"], f["perturbation"]) for f in doc["fragile"]}
    assert ("sign", "chattering", "period -20 %") in flagged
    assert not any(g == "smooth" and p.startswith("period") for g, _, p in flagged)
    # a threshold above the change: not flagged
    loose = rb.check_gains(sc, "ntsm", {"sign": sign}, 3, 0, threshold=0.5, mujoco=False)
    assert ("chattering", "period -20 %") not in {
        (f["metric"], f["perturbation"]) for f in loose["fragile"]
    }


def test_perturbed_periods_divide_the_final_time():
    sc = builtin_scenario("paper").with_changes(final_time=1.0)
    perts, _ = rb.perturbations(sc, mujoco=False)
    for p in perts[:2]:
        h = p.changes["control"]["period"]
        assert abs(1.0 / h - round(1.0 / h)) < 1e-9
    assert perts[0].changes["control"]["period"] == pytest.approx(0.8e-3)
    sc = builtin_scenario("paper").with_changes(final_time=0.007)  # 7 periods: 0.8h -> 9
    perts, _ = rb.perturbations(sc, mujoco=False)
    assert perts[0].changes["control"]["period"] == pytest.approx(0.007 / 9)


def test_noise_perturbation_is_the_default_level_or_twice_the_scenarios():
    perts, _ = rb.perturbations(builtin_scenario("paper"), mujoco=False)
    (noise,) = [p for p in perts if p.name == "noise"]
    assert noise.changes["noise"]["pose_std"] == (0.001, 0.001, 0.002)
    perts, _ = rb.perturbations(builtin_scenario("realistic"), mujoco=False)
    (noise,) = [p for p in perts if p.name == "noise x2"]
    assert noise.changes["noise"]["pose_std"] == (0.002, 0.002, 0.004)


def test_a_draw_that_diverges_only_under_a_perturbation_is_fragile(monkeypatch):
    sc = builtin_scenario("paper").with_changes(final_time=1.0)
    real = rb._rows

    def rows(scenario, label, laws, draws, seed, threads):
        out = real(scenario, label, laws, draws, seed, threads)
        if scenario.control.substeps > 1:  # the substeps run "diverges" on its first draw
            out[0][0, 8] = 1.0  # (BATCH_COLUMNS: status)
        return out

    monkeypatch.setattr(rb, "_rows", rows)
    doc = rb.check_gains(sc, "ntsm", {"own": sc.controllers["ntsm"]}, 2, 0, mujoco=False)
    (f,) = [f for f in doc["fragile"] if f["metric"] == "diverged"]
    assert f["perturbation"] == "substeps x10" and f["diverged"] == 1
    assert "1/2 draws diverged under substeps x10" in rb.fragile_line(doc)


def test_mujoco_plant_check_runs_when_installed():
    pytest.importorskip("mujoco")
    sc = builtin_scenario("paper").with_changes(final_time=0.5)
    own = sc.controllers["ntsm"].model_copy(update={"switching": "tanh", "boundary_layer": 1.0})
    doc = rb.check_gains(sc, "ntsm", {"own": own}, 2, 0)
    assert doc["perturbations"][-1]["name"] == "mujoco plant"
    assert doc["results"]["mujoco plant"]["own"]["draws"] == 2


def test_validate_cli_writes_validation_md_and_json(fragile, tmp_path):
    f = tmp_path / "fragile.toml"
    f.write_text(dump_scenario(fragile))
    out = tmp_path / "v"
    args = ["validate", str(f), "--controller", "tntsm", "--draws", "3", "--no-mujoco"]
    res = CliRunner().invoke(main, [*args, "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "tntsm: fragile (scenario's): " in res.output and "under period +20 %" in res.output
    doc = json.loads((out / "validation.json").read_text())
    assert doc["controllers"]["tntsm"]["fragile"]
    assert "# Robustness checks: fragile" in (out / "validation.md").read_text()
    assert not (out / "INCOMPLETE").exists()
    # the folder's rules: a rerun into it without --overwrite is its own job, refused otherwise
    res = CliRunner().invoke(main, ["validate", str(f), "--draws", "2", "--out", str(out)])
    assert res.exit_code == 2 and res.output.startswith("error: ")


def test_validate_refuses_a_bad_threshold_in_one_line(tmp_path):
    res = CliRunner().invoke(
        main, ["validate", "paper", "--threshold", "0", "--out", str(tmp_path / "v")]
    )
    assert res.exit_code == 2 and res.output.startswith("error: ")
    assert "--threshold" in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "v").exists()


def test_robust_tuning_draws_stack_the_perturbed_draws():
    sc = builtin_scenario("paper").with_changes(final_time=1.0)
    plain = rb.tuning_draws(sc, "ntsm", 3, 0)
    assert plain.draws == 3 and not isinstance(plain, rb.RobustDrawSet)
    robust = rb.tuning_draws(sc.with_changes(tune={"robust": True}), "ntsm", 3, 0)
    assert isinstance(robust, rb.RobustDrawSet)
    assert robust.names == ["nominal", "period -20 %", "period +20 %", "substeps x10", "noise"]
    rows = robust.run(robust.base)
    assert rows.shape[0] == robust.draws == 15
    np.testing.assert_array_equal(rows[:3], plain.run(plain.base))


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    pytest.importorskip("optuna")
    sc = builtin_scenario("paper").with_changes(final_time=1.0, name="tiny")
    f = tmp_path_factory.mktemp("rb") / "tiny.toml"
    f.write_text(dump_scenario(sc.with_changes(tune={"validation_draws": 3})))
    out = tmp_path_factory.mktemp("rbout") / "t"
    args = ["tune", str(f), "--controller", "ntsm", "--trials", "3", "--draws", "2"]
    made = []
    real = rb.tuning_draws

    def spy(*a):
        made.append(real(*a))
        return made[-1]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rb, "tuning_draws", spy)
        res = CliRunner().invoke(main, [*args, "--robust", "--no-figures", "--out", str(out)])
    assert res.exit_code == 0, res.output
    return res, out, made, f


def test_tune_validation_carries_the_robustness_checks(tuned):
    res, out, _, _ = tuned
    doc = json.loads((out / "tune.json").read_text())
    entry = doc["controllers"]["ntsm"]
    check = entry["robustness"]
    assert list(check["gains"]) == ["untuned", "tuned"] and check["draws"] == 3
    assert entry["fragile"] == rb.fragile_line(check, "tuned")
    if entry["fragile"]:
        assert entry["fragile"] in res.output
    md = (out / "validation.md").read_text()
    assert "# Held-out validation: ntsm" in md and "## Robustness: ntsm" in md


def test_robust_tune_scores_every_trial_over_the_perturbed_draws(tuned):
    _, out, made, _ = tuned
    (drawset,) = made
    assert isinstance(drawset, rb.RobustDrawSet) and drawset.draws == 2 * 5
    assert "robust = true" in (out / "best.toml").read_text()


def test_robust_is_part_of_the_studys_identity(tuned):
    """A --resume of the robust study without --robust is refused, nothing written."""
    _, out, _, f = tuned
    before = (out / "study.db").read_bytes()
    args = ["tune", str(f), "--controller", "ntsm", "--trials", "4", "--draws", "2", "--resume"]
    res = CliRunner().invoke(main, [*args, "--no-figures", "--out", str(out)])
    assert res.exit_code == 2 and res.output.startswith("error: ")
    assert "--resume" in res.output and "tune" in res.output
    assert (out / "study.db").read_bytes() == before

"""smctrack tune on the MuJoCo plant: trials on the engine, the wall-time estimate, held-out
validation on both plants, resume, the missing extra."""

import builtins
import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

pytest.importorskip("optuna")
pytest.importorskip("mujoco")

from smctrack import builtin_scenario, dump_scenario  # noqa: E402
from smctrack.cli import main  # noqa: E402
from smctrack.studies import robustness  # noqa: E402
from smctrack.studies.tune import TuneOptions, run_tune  # noqa: E402


@pytest.fixture(scope="module")
def mj():
    """The MuJoCo scenario over 0.5 s, 2 held-out draws: an engine run takes milliseconds."""
    return builtin_scenario("mujoco").with_changes(
        final_time=0.5, name="mj", tune={"validation_draws": 2}
    )


@pytest.fixture(scope="module")
def mj_file(mj, tmp_path_factory):
    f = tmp_path_factory.mktemp("mj") / "mj.toml"
    f.write_text(dump_scenario(mj))
    return f


def _trials(folder: Path) -> list[tuple]:
    """Each trial's number, gains and score (trials.csv without its wall times)."""
    lines = (folder / "trials.csv").read_text().splitlines()
    head = lines[0].split(",")
    keep = [i for i, k in enumerate(head) if k != "seconds"]
    return [tuple(row.split(",")[i] for i in keep) for row in lines[1:]]


def test_tune_on_mujoco_resumes(mj, tmp_path):
    # a study on the engine stopped after 2 trials and resumed to 4 ends with 4 trials; the
    # same interruptions give the same trials, and the first 2 are those of an uninterrupted run
    kw = dict(draws=2, seed=3, figures=False)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    run_tune(mj, a, TuneOptions(["ntsm"], trials=2, **kw))
    shutil.copytree(a, b)
    doc = run_tune(mj, a, TuneOptions(["ntsm"], trials=4, resume=True, **kw))
    run_tune(mj, b, TuneOptions(["ntsm"], trials=4, resume=True, **kw))
    trials = _trials(a)
    assert [t[0] for t in trials] == ["0", "1", "2", "3"]
    assert _trials(b) == trials
    assert (a / "best.toml").read_text() == (b / "best.toml").read_text()
    run_tune(mj, c, TuneOptions(["ntsm"], trials=4, **kw))
    assert _trials(c)[:2] == trials[:2]
    d = doc["controllers"]["ntsm"]
    assert d["plant"] == "mujoco" and sum(d["trial_states"].values()) == 4
    assert d["validation"]["untuned"]["draws"] == 2


def test_tune_on_mujoco_validates_on_both_plants_and_estimates_its_time(mj_file, tmp_path):
    out = tmp_path / "out"
    args = ["tune", str(mj_file), "--controller", "ntsm", "--draws", "1", "--no-figures"]
    res = CliRunner().invoke(main, [*args, "--trials", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    est = [ln for ln in lines if "estimated wall time" in ln]
    assert len(est) == 1 and est[0].startswith("ntsm: estimated wall time about ")
    assert "2 trials x 1 draws" in est[0] and " s a run" in est[0]
    assert lines.index(est[0]) < min(i for i, ln in enumerate(lines) if "trial 0" in ln)
    doc = json.loads((out / "tune.json").read_text())
    d = doc["controllers"]["ntsm"]
    assert d["plant"] == "mujoco"
    for v in (d["validation"], d["validation_reduced"]):
        assert v["untuned"]["draws"] == 2 and len(v["tuned"]) == 1
    # the two plants give other scores on the same draws (the engine's slip and contacts)
    assert d["validation_reduced"]["untuned"]["values"] != d["validation"]["untuned"]["values"]
    md = (out / "validation.md").read_text()
    assert "# Held-out validation: ntsm, on the mujoco plant" in md
    assert "# Held-out validation: ntsm, on the reduced plant" in md
    assert any(ln.startswith("ntsm: on the reduced plant: held-out score ") for ln in lines)
    # the robustness checks of a MuJoCo tune include the reduced plant
    assert "reduced plant" in [p["name"] for p in d["robustness"]["perturbations"]]
    res = CliRunner().invoke(main, [*args, "--trials", "3", "--out", str(out), "--resume"])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "tune.json").read_text())
    assert sum(doc["controllers"]["ntsm"]["trial_states"].values()) == 3


def test_tune_on_mujoco_without_the_extra_names_it(mj_file, monkeypatch, tmp_path):
    real = builtins.__import__

    def no_mujoco(name, *a, **kw):
        if name == "mujoco" or name.startswith("mujoco."):
            raise ImportError("no mujoco")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_mujoco)
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main, ["tune", str(mj_file), "--controller", "ntsm", "--trials", "2", "--out", str(out)]
    )
    assert res.exit_code == 2
    (line,) = res.output.strip().splitlines()
    assert line.startswith("error: ") and "plant.kind: " in line and "smctrack[mujoco]" in line
    assert not out.exists()


def test_robustness_of_a_mujoco_scenario_with_more_draws_than_the_engine_runs(mj, monkeypatch):
    # the reduced-plant perturbation runs every draw, the engine's nominal the first
    # ENGINE_DRAWS: they are compared on the draws both have (a shape error before)
    monkeypatch.setattr(robustness, "ENGINE_DRAWS", 1)
    doc = robustness.check_gains(mj, "ntsm", {"untuned": mj.controllers["ntsm"]}, 2, 5)
    (p,) = [p for p in doc["perturbations"] if p["name"] == "reduced plant"]
    assert p["draws"] == 1 and doc["results"]["reduced plant"]["untuned"]["draws"] == 1


def test_a_robust_tune_on_mujoco_leaves_out_the_periods_the_engine_cannot_run(mj, tmp_path):
    # the 0.5 ms engine timestep divides neither 0.8 nor 1.2 ms: those perturbed draws are left
    # out of the robust objective (the tune stopped with the scenario's error before)
    sc = mj.with_changes(tune={"robust": True})
    doc = run_tune(sc, tmp_path / "r", TuneOptions(["ntsm"], trials=1, draws=1, figures=False))
    d = doc["controllers"]["ntsm"]
    assert sum(d["trial_states"].values()) == 1 and "validation_reduced" in d
    ds = robustness.tuning_draws(sc, "ntsm", 1, 0)
    assert ds.names == ["nominal", "substeps x10", "noise"] and ds.draws == 3


def test_engine_draws_run_the_kinematic_loop_they_are_given(mj):
    # a joint or shared tune hands each trial's kinematic loop to the draws: on the engine as
    # in the batch kernel (the engine's draws took the law alone)
    from smctrack.studies.tune_draws import EngineDrawSet

    ds = EngineDrawSet.build(mj, "ntsm", 1, 0)
    base = ds.run(ds.base)
    assert (ds.run(ds.base, mj.kinematic_of("ntsm")) == base).all()
    other = mj.kinematic_of("ntsm").model_copy(update={"k1": 0.5, "k2": 0.5})
    assert not (ds.run(ds.base, other) == base).all()


def _reduced_is_its_own_baseline(v: dict) -> None:
    # the reduced plant's held-out scores are scaled by its own untuned run on those draws (the
    # MuJoCo draws' scales made them ~0.01 against the engine's ~2)
    for k, s in v["scales"].items():
        assert s == pytest.approx(v["untuned"]["mean"][k]), k
    assert 0.5 < v["untuned"]["values"][0] < 5


def test_a_joint_tune_on_mujoco_tunes_the_engine_runs_loop(mj, tmp_path):
    sc = mj.with_changes(tune={"kinematic": "joint"})
    out = tmp_path / "j"
    doc = run_tune(sc, out, TuneOptions(["ntsm"], trials=2, draws=1, figures=False))
    d = doc["controllers"]["ntsm"]
    assert d["plant"] == "mujoco" and doc["kinematic"] == "joint"
    (kin,) = d["best_kinematic"]
    best = (out / "best.toml").read_text()
    assert "[kinematics.ntsm]" in best and f"k1 = {kin['k1']:g}" in best
    _reduced_is_its_own_baseline(d["validation_reduced"])
    md = (out / "validation.md").read_text()
    assert "on the reduced plant (scaled by its own untuned run on these draws)" in md


def test_a_shared_tune_on_mujoco_estimates_and_validates_the_loop(mj_file, tmp_path):
    out = tmp_path / "s"
    res = CliRunner().invoke(
        main,
        ["tune", str(mj_file), "--controller", "ntsm", "--kinematic", "shared", "--draws", "1"]
        + ["--trials", "2", "--no-figures", "--out", str(out)],
    )
    assert res.exit_code == 0, res.output
    est = [ln for ln in res.output.splitlines() if "estimated wall time" in ln]
    assert [ln.split(":")[0] for ln in est] == ["kinematic-loop", "ntsm"]
    assert "2 trials x 1 draws x 1 laws, 4 held-out runs" in est[0]
    doc = json.loads((out / "tune.json").read_text())
    loop = doc["kinematic_loop"]
    assert loop["plant"] == "mujoco" and "best_kinematic" in loop
    v = loop["validation_reduced"]
    assert set(v["scales"]) >= {"ntsm.rms_position_error"} and len(v["tuned"]) == 1
    assert 0.5 < v["untuned"]["values"][0] < 5
    _reduced_is_its_own_baseline(doc["controllers"]["ntsm"]["validation_reduced"])

"""best.toml's [assumptions] say what the written values are: an assumption about a gain of
several laws (keyed by the field alone, or controllers.*.FIELD) says which laws' value a tune
replaced; the per-gain ones are dropped (test_tune_outputs)."""

import pytest

from smctrack.studies.assumptions import rewrite_tuned
from smctrack.studies.reproduce import builtin_scenario

pytest.importorskip("optuna")


def test_a_tune_rewrites_an_assumption_about_a_field_it_tuned(tmp_path):
    from smctrack.studies.scenario import load_scenario
    from smctrack.studies.tune import TuneOptions, run_tune

    sc = builtin_scenario("paper").with_changes(
        final_time=1.0,
        name="tiny",
        controllers={"tntsm": {"switching": "tanh", "boundary_layer": 10.0}},
        assumptions={
            "boundary_layer": "phi = 10 for the terminal laws.",
            "controllers.*.theta": "theta = 10 throughout.",
            "kinematic.k1": "the paper's k1.",
        },
        tune={"validation_draws": 2},
    )
    run_tune(sc, tmp_path / "t", TuneOptions(["tntsm"], trials=2, draws=2, seed=3, figures=False))
    best = load_scenario(tmp_path / "t" / "best.toml")
    assert best.controllers["tntsm"].boundary_layer != 10.0
    a = best.assumptions
    assert a["boundary_layer"] == (
        "phi = 10 for the terminal laws. (Not for tntsm: smctrack tune set their "
        "boundary_layer; see controllers.tntsm.)"
    )
    assert a["controllers.*.theta"].endswith("set their theta; see controllers.tntsm.)")
    assert a["kinematic.k1"] == "the paper's k1."  # (no gain of a law: kept)
    assert "controllers.tntsm.singular_floor" not in a  # (dropped, as before)


def test_rewrite_leaves_assumptions_about_untuned_fields_alone():
    sc = builtin_scenario("realistic")
    assert rewrite_tuned(sc, {"ctc": ["kp", "kd"]}) is sc
    out = rewrite_tuned(sc, {"ntsm": ["eta", "boundary_layer"], "lsmc": ["c"]})
    assert (
        "Not for ntsm: smctrack tune set their boundary_layer" in out.assumptions["boundary_layer"]
    )
    assert out.assumptions["noise"] == sc.assumptions["noise"]

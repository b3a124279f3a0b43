"""Claim verdicts: computed from runs, and the verdict logic itself."""

import pytest

from smctrack import evaluate_claims
from smctrack.studies.claims import _cmp, _lower_verdict
from smctrack.studies.reproduce import run_scenario


def test_comparison_logic():
    assert _cmp(0.5, 1.0) == "lower" and _cmp(1.5, 1.0) == "higher" and _cmp(1.005, 1.0) == "tie"
    vals = {"tntsm": {"a": 1.0}, "ntsm": {"a": 2.0}, "nftsm": {"a": 3.0}}
    assert _lower_verdict(vals, ["a"])[0] == "holds"
    vals["tntsm"]["a"] = 2.5
    assert _lower_verdict(vals, ["a"])[0] == "does not hold"
    vals["tntsm"]["a"] = 2.001
    assert _lower_verdict(vals, ["a"])[0] == "inconclusive"


@pytest.fixture(scope="module")
def short_results(paper):
    sc = paper.with_changes(final_time=12.0)
    return run_scenario(sc), sc


def test_claims_on_short_paper_run(short_results):
    results, sc = short_results
    claims = {c["id"]: c for c in evaluate_claims(results, sc.disturbance.pulses, sc.robot.d)}
    # s_T(0) = 0 by construction; smaller initial torque is what the equations imply
    assert claims["no_reaching_phase"]["evidence"]["tntsm_abs_s0"] == 0.0
    assert claims["smaller_initial_torques"]["verdict"] == "holds"
    # d-hat drifts away from d (paper-notes 2): the claim is reported as not holding
    assert claims["d_estimated"]["verdict"] == "does not hold"
    for c in claims.values():
        assert c["criterion"] and isinstance(c["evidence"], dict)


def test_claims_need_all_three(short_results):
    results, sc = short_results
    with pytest.raises(ValueError, match="missing"):
        evaluate_claims({"ntsm": results["ntsm"]})

"""Claim verdicts: computed from runs, and the verdict logic itself."""

import json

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


def test_claims_markdown_takes_more_verdict_columns(short_results):
    from smctrack.studies.claims import claims_markdown

    results, sc = short_results
    claims = evaluate_claims(results, sc.disturbance.pulses, sc.robot.d)
    plain = claims_markdown(claims)
    assert claims_markdown(claims, columns={}) == plain
    other = [{**c, "verdict": "holds"} for c in claims]
    md = claims_markdown(claims, columns={"with the realism pack, reduced": other})
    lines = md.splitlines()
    assert lines[4] == "| claim | source | verdict | with the realism pack, reduced |"
    assert lines[5] == "|---|---|---|---|"
    for c, line in zip(claims, lines[6 : 6 + len(claims)], strict=True):
        assert line == f"| {c['claim']} | {c['source']} | **{c['verdict']}** | holds |"
    assert "## with the realism pack, reduced" in md
    assert plain[plain.index("\n## ") :].rstrip("\n") in md  # the sections as before


def test_realism_claims_run_the_pack_on_both_plants(tmp_path, monkeypatch):
    pytest.importorskip("mujoco")
    from smctrack import builtin_scenario
    from smctrack.studies import reproduce as rp

    short = builtin_scenario("robot-realistic").with_changes(final_time=0.5)
    assert short.sensing.on and short.actuation.on
    cols = rp.realism_claims(short)
    assert list(cols) == ["with the realism pack, reduced", "with the realism pack, mujoco"]
    ids = [c["id"] for c in cols["with the realism pack, reduced"]]
    assert ids == [c["id"] for c in cols["with the realism pack, mujoco"]] and ids
    # reproduce --realism: the columns in claims.md and claims.json (here on the short run)
    monkeypatch.setattr(rp, "realism_claims", lambda progress=None: cols)
    paper = builtin_scenario("paper").with_changes(final_time=0.5)
    res = rp.reproduce(tmp_path / "rep", paper, sensitivity=False, realism=True)
    assert res["realism"] == cols
    md = (tmp_path / "rep" / "claims.md").read_text()
    assert "| verdict | with the realism pack, reduced | with the realism pack, mujoco |" in md
    doc = json.loads((tmp_path / "rep" / "claims.json").read_text())
    assert set(doc) == {"claims", "realism"}

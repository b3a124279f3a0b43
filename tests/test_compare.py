"""compare: the ranking rule, the start pose, same plant/disturbances, and the CLI outputs."""

import csv
import io
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

import smctrack
from smctrack import METRIC_KEYS, load_scenario
from smctrack.cli import main
from smctrack.studies.compare import (
    compare_plan,
    rank_table,
    run_compare,
    single_setup,
    start_state,
)


def _m(status="ok", **vals):
    return {**{k: None for k in METRIC_KEYS}, **vals, "status": status}


DIV = _m("diverged", t_stop=0.1)


def test_ranks_lower_is_better_ties_share_and_diverged_last():
    metrics = {
        "p": {"a": _m(iae_u=1.0, chattering=5.0), "b": _m(iae_u=2.0, chattering=5.02), "c": DIV}
    }
    rk = rank_table(metrics, ("iae_u", "chattering"))
    r = rk["ranks"]["p"]
    assert r["a"] == {"iae_u": 1, "chattering": 1.5}  # 5.02 is within 1 % of 5.0: a tie
    assert r["b"] == {"iae_u": 2, "chattering": 1.5}
    assert r["c"] == {"iae_u": 3, "chattering": 3}
    assert rk["trajectory_score"]["p"] == {"a": 1.25, "b": 1.75, "c": 3.0}
    assert rk["order"] == ["a", "b", "c"] and rk["rank"] == {"a": 1, "b": 2, "c": 3}
    assert rk["diverged"] == {"a": 0, "b": 0, "c": 1}
    strict = rank_table(metrics, ("iae_u", "chattering"), tie_tolerance=0.0)["ranks"]["p"]
    assert strict["a"]["chattering"] == 1 and strict["b"]["chattering"] == 2


def test_two_diverged_share_the_last_places_and_na_is_not_ranked():
    metrics = {
        "p": {
            "a": _m(iae_u=3.0, chattering=math.nan),
            "b": _m(iae_u=1.0, chattering=2.0),
            "c": DIV,
            "d": DIV,
        }
    }
    r = rank_table(metrics, ("iae_u", "chattering"))["ranks"]["p"]
    assert r["b"]["iae_u"] == 1 and r["a"]["iae_u"] == 2
    assert r["c"]["iae_u"] == r["d"]["iae_u"] == 3.5
    assert r["a"]["chattering"] is None and r["b"]["chattering"] == 1
    assert r["c"]["chattering"] == 2.5


def test_overall_is_the_mean_rank_over_trajectories_and_metrics():
    metrics = {
        "p": {"a": _m(iae_u=1.0), "b": _m(iae_u=2.0), "c": _m(iae_u=3.0)},
        "q": {"a": _m(iae_u=3.0), "b": _m(iae_u=1.0), "c": _m(iae_u=2.0)},
        "r": {"a": _m(iae_u=3.0), "b": _m(iae_u=1.0), "c": DIV},
    }
    rk = rank_table(metrics, ("iae_u",))
    assert rk["score"] == {
        "a": pytest.approx(6 / 3),
        "b": pytest.approx(4 / 3),
        "c": pytest.approx(8 / 3),
    }
    assert rk["order"] == ["b", "a", "c"] and rk["rank"] == {"b": 1, "a": 2, "c": 3}
    assert rk["trajectory_rank"]["q"] == {"b": 1, "c": 2, "a": 3}
    # equal scores: fewer diverged runs first
    tie = {"p": {"a": _m(iae_u=1.0), "b": _m(iae_u=2.0)}, "q": {"a": DIV, "b": _m(iae_u=1.0)}}
    rk = rank_table(tie, ("iae_u",))
    assert rk["score"]["a"] == rk["score"]["b"] == 1.5
    assert rk["rank"] == {"b": 1, "a": 2}


def test_plan_defaults_and_relative_start(compare_scenario_file):
    sc = load_scenario(compare_scenario_file)
    plan = compare_plan(sc)
    assert list(plan.trajectories) == ["reference", "line", "circle"]  # default: all, in order
    assert plan.controllers == ("ntsm", "tntsm", "wild") and plan.initial == "relative"
    assert start_state(sc, sc.reference) == pytest.approx(sc.initial.as_tuple(), abs=1e-12)
    assert start_state(sc, sc.trajectories["line"], "absolute") == sc.initial.as_tuple()


def test_one_controller_on_a_trajectory_is_the_run_compare_makes(compare_scenario_file):
    """smctrack animate --trajectory runs the very Setup that compare runs (one function)."""
    sc = load_scenario(compare_scenario_file).with_changes(final_time=0.2)
    seen = {}
    run_compare(sc, on_results=lambda name, res: seen.update({name: res["tntsm"]}))
    for name in ("line", "circle"):
        r = smctrack.simulate(single_setup(sc, "tntsm", name))
        np.testing.assert_array_equal(r.data, seen[name].data)
    assert single_setup(sc) == sc.setups()[0]  # default: the first controller, [reference]
    with pytest.raises(ValueError, match="^trajectory: 'reference' is not in"):
        single_setup(sc, trajectory="reference")  # the scenario's own path is the default
    with pytest.raises(ValueError, match="^controller: no controller 'x' in the scenario"):
        single_setup(sc, "x")


def test_same_start_error_and_same_disturbance_on_every_path(compare_scenario_file):
    """relative start: each path starts with the scenario's initial tracking error; the
    disturbance (and every other setting) is the scenario's on every run."""
    sc = load_scenario(compare_scenario_file).with_changes(
        compare={"controllers": ["ntsm"]},
        final_time=0.5,
        disturbance={"pulses": [{"start": 0.1, "width": 0.2, "channel": "u", "amplitude": 7.0}]},
    )
    seen = {}
    metrics = run_compare(sc, on_results=lambda name, res: seen.update({name: res["ntsm"]}))
    assert set(metrics) == set(seen) == {"reference", "line", "circle"}
    e0 = {n: r.error[0] for n, r in seen.items()}
    for n in ("line", "circle"):
        np.testing.assert_allclose(e0[n], e0["reference"], atol=1e-12)
        np.testing.assert_array_equal(seen[n]["dist_f"], seen["reference"]["dist_f"])
        assert seen[n].meta == seen["reference"].meta
    assert np.max(seen["reference"]["dist_f"]) == 7.0
    assert not np.allclose(seen["line"].ref[:, :2], seen["reference"].ref[:, :2])


def test_compare_cli_writes_ranked_tables_and_figures(compare_run):
    res, out = compare_run
    assert res.exit_code == 3, res.output  # finished, "wild" diverged (test_exit_status.py)
    assert "Overall ranking" in res.output and "T-NTSM" in res.output
    for name in (
        "compare.json",
        "ranking.md",
        "ranking.csv",
        "report.html",
        "paths_reference.png",
        "paths_line.png",
        "paths_circle.png",
        *(f"bar_{k}.png" for k in METRIC_KEYS),
    ):
        assert (out / name).stat().st_size > 0, name
    rows = list(csv.DictReader(io.StringIO((out / "ranking.csv").read_text())))
    assert len(rows) == 9
    assert {(r["trajectory"], r["controller"]) for r in rows} == {
        (t, c) for t in ("reference", "line", "circle") for c in ("ntsm", "tntsm", "wild")
    }
    for r in rows:
        if r["controller"] == "wild":  # diverges: last on every metric and overall
            assert r["status"] == "diverged" and float(r["t_stop"]) < 0.1
            assert all(r[f"rank_{k}"] == "3" for k in METRIC_KEYS) and r["iae_u"] == ""
            assert r["trajectory_rank"] == "3" and r["overall_rank"] == "3"
        else:
            assert r["status"] == "ok" and float(r["iae_u"]) > 0
            assert float(r[f"rank_{METRIC_KEYS[0]}"]) in (1.0, 1.5, 2.0)
    doc = json.loads((out / "compare.json").read_text())
    assert doc["ranking"]["order"][-1] == "wild" and doc["trajectories"]["circle"]["radius"] == 1.5
    md = (out / "ranking.md").read_text()
    assert "## Trajectory `circle` (circle)" in md and "diverged at" in md


def test_compare_bad_path_fails_before_simulating(compare_scenario_file, tmp_path):
    sc = load_scenario(compare_scenario_file)
    f = tmp_path / "tight.toml"
    from smctrack import dump_scenario

    f.write_text(
        dump_scenario(
            sc.with_changes(
                trajectories={"line": {"kind": "figure_eight", "a": 0.3, "b": 0.15, "omega": 2.0}}
            )
        )
    )
    # the tightest turn, radius 0.209 a, is below d: found when the reference robot is built
    # (a circle with radius < d is rejected at load, test_input.py)
    res = CliRunner().invoke(main, ["compare", str(f), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1
    assert errors[0].startswith(
        f"error: {f}: trajectories.line: reference: the reference robot would have to reverse"
    )  # named by file, as load errors are
    assert "simulating" not in res.output and not (tmp_path / "o").exists()


def test_builtin_library_scenario_covers_every_trajectory_kind():
    from dataclasses import replace

    from smctrack import TRAJECTORIES, builtin_scenario

    sc = builtin_scenario("library")
    plan = compare_plan(sc)
    assert {c.kind for c in plan.trajectories.values()} == set(TRAJECTORIES)
    setup = sc.setups()[0]
    for curve in plan.trajectories.values():  # every reference robot is valid for the whole run
        ref = replace(setup, reference=curve).reference_samples()
        assert ref.t[-1] == sc.final_time and np.min(ref.column("u")) > 0.05


def test_ideal_bound_is_reported_beside_the_ranking_not_in_it(paper, tmp_path):
    from smctrack import CONTROLLERS
    from smctrack.output.report import compare_html, compare_markdown
    from smctrack.studies.compare import ranking_csv

    assert CONTROLLERS["kinematic"].ideal_bound
    assert not any(s.ideal_bound for k, s in CONTROLLERS.items() if k != "kinematic")
    metrics = {
        "p": {"a": _m(iae_u=2.0), "b": _m(iae_u=3.0), "kin": _m(iae_u=0.0)},
        "q": {"a": _m(iae_u=2.0), "b": _m(iae_u=1.0), "kin": _m(iae_u=0.5)},
    }
    rk = rank_table(metrics, ("iae_u",), references=("kin",))
    assert rk["order"] == ["a", "b"] and rk["rank"] == {"a": 1, "b": 1}
    assert rk["references"] == ["kin"] and "kin" not in rk["ranks"]["p"]
    assert rk["ranks"]["q"] == {"a": {"iae_u": 2}, "b": {"iae_u": 1}}  # no place taken by kin
    rows = list(csv.DictReader(io.StringIO(ranking_csv(metrics, rk))))
    kin = [r for r in rows if r["controller"] == "kin"]
    assert len(kin) == 2 and all(
        r["role"] == "ideal bound" and r["overall_rank"] == "" and r["rank_iae_u"] == ""
        for r in kin
    )
    assert float(kin[0]["iae_u"]) == 0.0
    doc = {
        "scenario": "s",
        "period": 1e-3,
        "final_time": 1.0,
        "initial": "relative",
        "controllers": {"a": {}, "b": {}, "kin": {}},
        "trajectories": {"p": {}, "q": {}},
        "metrics": metrics,
        "ranking": rk,
    }
    md = compare_markdown(doc)
    overall = md.split("## Overall ranking", 1)[1].split("\n## ", 1)[0]
    assert "| ref. | kin (ideal bound, not ranked) |" in overall
    assert "| 1 | kin" not in md
    assert '<tr class="ref"><td>ref.</td>' in compare_html(doc, {}, {})
    # the plan knows the bound from the registry, whatever its label
    sc = paper.with_changes(
        controllers={"ideal": {"kind": "kinematic"}, "ntsm": paper.controllers["ntsm"].model_dump()}
    )
    assert compare_plan(sc).references == ("ideal",)

"""compare's [compare.conditions]: field overrides that multiply the trajectories, their ranking,
their outputs, their validation, and that a scenario without them compares as before."""

import csv
import io
import json

import pytest
from click.testing import CliRunner

import smctrack as st
from smctrack.cli import main
from smctrack.studies.compare import compare_plan, rank_table, run_compare, slip_rms
from smctrack.studies.scenario import condition_scenario

CONDITIONS = {
    "nominal": {},
    "heavy": {"uncertainty.m_c": 2.0, "trajectories": ["reference"]},
    "kick": {"disturbance.pulses.0.amplitude": 40.0},
}


def _m(**vals):
    return {**{k: None for k in st.METRIC_KEYS}, **vals, "status": "ok"}


@pytest.fixture(scope="module")
def short(paper):
    """0.5 s of the paper's task: two controllers on the sinusoid and a line."""
    return paper.with_changes(
        final_time=0.5,
        name="short-conditions",
        compare={"controllers": ["ntsm", "tntsm"]},
        trajectories={"line": {"kind": "line", "heading": 0.7, "speed": 0.25}},
        disturbance={"pulses": [{"start": 0.1, "width": 0.2, "channel": "u", "amplitude": 5.0}]},
    )


@pytest.fixture(scope="module")
def with_conditions(short):
    return short.with_changes(compare={"conditions": CONDITIONS})


def test_conditions_multiply_the_trajectories_condition_by_condition(with_conditions):
    plan = compare_plan(with_conditions)
    assert plan.conditions == {
        "nominal": ("reference", "line"),
        "heavy": ("reference",),
        "kick": ("reference", "line"),
    }
    assert list(plan.cases) == [
        "reference@nominal",
        "line@nominal",
        "reference@heavy",
        "reference@kick",
        "line@kick",
    ]
    assert plan.cases["line@kick"] == ("line", "kick")
    # the TOML table is flat and reads back equal
    text = st.dump_scenario(with_conditions)
    assert '"uncertainty.m_c" = 2.0' in text and "overrides" not in text
    assert st.loads_scenario(text) == with_conditions


def test_a_condition_overrides_its_fields_and_nothing_else(with_conditions, short):
    heavy = condition_scenario(with_conditions, "heavy")
    assert heavy.uncertainty.m_c == 2.0 and short.uncertainty.m_c == 1.2
    assert heavy.with_changes(uncertainty={"m_c": 1.2}).robot == short.robot
    assert condition_scenario(with_conditions, "kick").disturbance.pulses[0].amplitude == 40.0
    nominal = condition_scenario(with_conditions, "nominal")
    assert nominal.model_dump(exclude={"compare"}) == short.model_dump(exclude={"compare"})
    with pytest.raises(ValueError, match="no condition 'wet'"):
        condition_scenario(with_conditions, "wet")


def test_conditions_change_the_runs_and_nominal_is_the_plain_run(with_conditions, short):
    metrics = run_compare(with_conditions)
    plain = run_compare(short)
    assert list(metrics) == list(compare_plan(with_conditions).cases)
    for traj in ("reference", "line"):  # the empty condition: the scenario as it is, to the bit
        assert metrics[f"{traj}@nominal"] == plain[traj]
    for case in ("reference@heavy", "reference@kick", "line@kick"):
        nominal = metrics[case.split("@")[0] + "@nominal"]
        for c in ("ntsm", "tntsm"):
            assert metrics[case][c]["iae_u"] != nominal[c]["iae_u"], (case, c)


def test_a_mujoco_condition_runs_the_engine_with_its_friction(tmp_path):
    """mu = 0.1 on the built-in mujoco scenario: the wheels slip more than at mu = 1."""
    sc = st.builtin_scenario("mujoco")
    data = sc.model_dump()
    data["final_time"] = 0.5
    data["compare"] = {
        "trajectories": ["reference"],
        "controllers": ["ctc"],
        "conditions": {"nominal": {}, "mu_0_1": data["compare"]["conditions"]["mu_0_1"]},
    }
    short = st.Scenario.model_validate(data)
    slip = {}

    def keep(case, results):
        slip[case] = slip_rms(results["ctc"])

    metrics = run_compare(short, on_results=keep)
    assert set(metrics) == {"reference@nominal", "reference@mu_0_1"}
    assert slip["reference@mu_0_1"] > 5 * slip["reference@nominal"] > 0
    assert metrics["reference@mu_0_1"]["ctc"] != metrics["reference@nominal"]["ctc"]


def test_ranking_per_condition_is_the_mean_over_its_cases():
    metrics = {
        "p@a": {"x": _m(iae_u=1.0), "y": _m(iae_u=2.0)},
        "q@a": {"x": _m(iae_u=1.0), "y": _m(iae_u=2.0)},
        "p@b": {"x": _m(iae_u=3.0), "y": _m(iae_u=2.0)},
    }
    rk = rank_table(metrics, ("iae_u",), conditions={"a": ["p@a", "q@a"], "b": ["p@b"]})
    assert rk["trajectory_rank"]["p@b"] == {"y": 1, "x": 2}
    assert rk["condition_score"] == {"a": {"x": 1.0, "y": 2.0}, "b": {"x": 2.0, "y": 1.0}}
    assert rk["condition_rank"] == {"a": {"x": 1, "y": 2}, "b": {"y": 1, "x": 2}}
    assert rk["score"] == {"x": pytest.approx(4 / 3), "y": pytest.approx(5 / 3)}
    assert "condition_score" not in rank_table(metrics, ("iae_u",))


def test_compare_cli_shows_the_conditions_in_every_output(with_conditions, tmp_path):
    f = tmp_path / "cond.toml"
    f.write_text(st.dump_scenario(with_conditions))
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["compare", str(f), "--out", str(out)])
    assert res.exit_code == 0, res.output
    cases = ["reference@nominal", "line@nominal", "reference@heavy", "reference@kick", "line@kick"]
    assert "nominal: score (rank)" in res.output and "kick: score (rank)" in res.output
    assert "mean rank over cases (trajectory x condition) x metrics" in res.output
    doc = json.loads((out / "compare.json").read_text())
    assert list(doc["metrics"]) == cases
    assert doc["conditions"]["heavy"] == {
        "trajectories": ["reference"],
        "overrides": {"uncertainty.m_c": 2.0},
    }
    assert doc["cases"]["line@kick"] == {"trajectory": "line", "condition": "kick"}
    assert set(doc["ranking"]["condition_rank"]) == {"nominal", "heavy", "kick"}
    rows = list(csv.DictReader(io.StringIO((out / "ranking.csv").read_text())))
    assert [(r["trajectory"], r["condition"]) for r in rows[::2]] == [
        tuple(c.split("@")) for c in cases
    ]
    heavy = [r for r in rows if r["condition"] == "heavy"]
    rk = doc["ranking"]
    for r in heavy:
        assert float(r["condition_score"]) == pytest.approx(
            rk["condition_score"]["heavy"][r["controller"]]
        )
        assert int(r["condition_rank"]) == rk["condition_rank"]["heavy"][r["controller"]]
    md = (out / "ranking.md").read_text()
    assert "## Conditions" in md and "| heavy | uncertainty.m_c = 2 | reference |" in md
    assert "2 trajectories x 3 conditions (5 cases" in md
    assert "within a condition the same plant, disturbances and seeds" in md
    assert "## Trajectory `line` (line), condition kick: disturbance.pulses.0.amplitude = 40" in md
    html = (out / "report.html").read_text()
    assert "<h2>Conditions</h2>" in html and "condition heavy: uncertainty.m_c = 2" in html
    assert "within a condition the same plant, disturbances and seeds" in html
    for c in cases:
        assert (out / f"paths_{c}.png").stat().st_size > 0
    pq = pytest.importorskip("pyarrow.parquet")
    table = pq.read_table(out / "ranking.parquet")
    assert table.column("condition").to_pylist()[::2] == [c.split("@")[1] for c in cases]


def test_without_conditions_the_outputs_have_no_condition_fields(short, tmp_path):
    f = tmp_path / "plain.toml"
    f.write_text(st.dump_scenario(short))
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["compare", str(f), "--out", str(out), "--no-figures"])
    assert res.exit_code == 0, res.output
    assert "mean rank over trajectories x metrics" in res.output
    doc = json.loads((out / "compare.json").read_text())
    assert list(doc["metrics"]) == ["reference", "line"]
    assert "conditions" not in doc and "cases" not in doc
    assert "condition_score" not in doc["ranking"]
    head = (out / "ranking.csv").read_text().splitlines()[0].split(",")
    assert head[:3] == ["trajectory", "trajectory_kind", "controller"]
    assert not any("condition" in h for h in head)
    assert "## Conditions" not in (out / "ranking.md").read_text()


@pytest.mark.parametrize(
    ("table", "line"),
    [
        (
            '"plant.friction" = -0.3',
            'compare.conditions.wet."plant.friction": must be a finite number in (0, 100], '
            "got -0.3",
        ),
        (
            '"plant.frict" = 0.3',
            'compare.conditions.wet."plant.frict": no such field in the scenario',
        ),
        ('"plant.kind" = 1.0', 'compare.conditions.wet."plant.kind": field is not a number'),
        (
            '"plant.friction" = "low"',
            'compare.conditions.wet."plant.friction": must be a finite number (the field\'s new '
            "value), got 'low'",
        ),
        (
            '"final_time" = 1.0',
            "compare.conditions.wet.final_time: the cases of a compare share one time grid "
            "(final_time and control.period cannot be overridden)",
        ),
        (
            '"control.period" = 0.002',
            'compare.conditions.wet."control.period": the cases of a compare share one time '
            "grid (final_time and control.period cannot be overridden)",
        ),
        (  # an integer field: it would run rounded to 9 while the outputs said 9.4
            '"control.substeps" = 9.4',
            'compare.conditions.wet."control.substeps": must be a whole number, the field is '
            "an integer (got 9.4)",
        ),
        (
            'trajectories = ["moon"]',
            "compare.conditions.wet.trajectories: unknown trajectory 'moon' "
            "(known: reference, circle, eight)",
        ),
    ],
)
def test_a_bad_condition_is_one_error_line_and_nothing_is_written(tmp_path, table, line):
    sc = st.builtin_scenario("mujoco").with_changes(final_time=0.5)
    f = tmp_path / "bad.toml"
    f.write_text(st.dump_scenario(sc) + f"\n[compare.conditions.wet]\n{table}\n")
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["compare", str(f), "--out", str(out)])
    assert res.exit_code == 2
    assert res.output == f"error: {f}: {line}\n"
    assert not out.exists()


def test_the_python_api_frame_has_a_condition_column(with_conditions):
    pytest.importorskip("pandas")
    res = st.compare(with_conditions)
    got = list(dict.fromkeys(zip(res.frame["trajectory"], res.frame["condition"], strict=True)))
    assert got == [tuple(c.split("@")) for c in compare_plan(with_conditions).cases]
    assert list(res.frame.columns[:3]) == ["trajectory", "condition", "controller"]


def test_condition_names_differing_only_in_case_are_refused(short):
    with pytest.raises(st.ScenarioError) as err:
        short.with_changes(compare={"conditions": {"wet": {}, "Wet": {}}})
    assert err.value.lines == [
        "short-conditions (changed): compare.conditions.Wet: differs from 'wet' only in case "
        "(the two would name the same file on a case-insensitive file system); rename one"
    ]


def test_fields_the_plant_ignores_get_a_note(short, tmp_path):
    # plant.* overrides on the reduced plant, and precision = "fast" on the MuJoCo plant, were
    # accepted without a word (found by the review)
    from smctrack.cli import _no_effect_notes

    sc = short.with_changes(compare={"conditions": {"wet": {"plant.friction": 0.3}, "dry": {}}})
    f = tmp_path / "wet.toml"
    f.write_text(st.dump_scenario(sc))
    res = CliRunner().invoke(
        main, ["compare", str(f), "--out", str(tmp_path / "o"), "--no-figures"]
    )
    assert res.exit_code == 0, res.output
    note = (
        "note: compare.conditions.wet: plant.friction change only the MuJoCo plant; on the "
        "reduced plant they have no effect"
    )
    assert note in res.output and "compare.conditions.dry" not in res.output
    assert _no_effect_notes(short) == []
    mj = st.builtin_scenario("mujoco")
    assert _no_effect_notes(mj) == []
    assert _no_effect_notes(mj.with_changes(sweep={"precision": "fast"})) == [
        'note: sweep.precision: "fast" applies to the batch kernel; the mujoco plant runs the '
        "engine, at its own precision"
    ]
    assert _no_effect_notes(mj.with_changes(plant={"kind": "reduced"}))[-1] == (
        "note: sweep.vary: plant.friction, plant.payload_mass, plant.payload_y, "
        "plant.caster_friction, plant.slope change only the MuJoCo plant; on the reduced plant "
        "they have no effect"
    )

"""The kinematic loop in tune's search space: ``[tune] kinematic = "fixed" | "shared" | "joint"``,
its ranges (``KinematicGains.TUNABLE``, ``[tune.kinematic_gains]``), the per-law loops of
``[kinematics.LABEL]`` that best.toml writes, resume and the study's identity."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as hst

pytest.importorskip("optuna")

from smctrack import KinematicGains, builtin_scenario, dump_scenario, loads_scenario  # noqa: E402
from smctrack.cli import main  # noqa: E402
from smctrack.studies.scenario import ScenarioError, load_scenario  # noqa: E402
from smctrack.studies.tune import (  # noqa: E402
    DrawSet,
    TuneOptions,
    kinematic_space,
    run_tune,
)
from smctrack.studies.tune_sampling import suggest_kinematic  # noqa: E402


@pytest.fixture(scope="module")
def tiny():
    """The paper's scenario over 1 s, 2 held-out draws (the robustness checks run on them)."""
    return builtin_scenario("paper").with_changes(
        final_time=1.0, name="tiny", tune={"validation_draws": 2}
    )


def _mode(sc, mode):
    return sc.with_changes(tune={"kinematic": None if mode == "fixed" else mode})


# -- the search space -------------------------------------------------------------------------


def test_the_default_kinematic_ranges_lie_within_the_fields_bounds():
    space = kinematic_space(None)
    assert set(space) == {"k1", "k2", "adaptation_gain"}
    for name, t in space.items():
        assert 0 < t.low < getattr(KinematicGains(), name) < t.high
        KinematicGains(**{name: t.low})
        KinematicGains(**{name: t.high})


@settings(max_examples=25, deadline=None)
@given(
    low=hst.floats(1e-4, 1.0),
    width=hst.floats(1.01, 1e3),
    scale=hst.sampled_from(["log", "linear"]),
    seed=hst.integers(0, 2**16),
)
def test_sampled_kinematic_gains_respect_their_ranges(low, width, scale, seed):
    import optuna

    from smctrack.studies.tunespec import TuneSpec

    high = low * width
    spec = TuneSpec(kinematic_gains={"k1": {"low": low, "high": high, "scale": scale}})
    space = kinematic_space(spec)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed))
    for _ in range(5):
        kin = suggest_kinematic(study.ask(), space, KinematicGains())
        for name, t in space.items():
            v = getattr(kin, name)
            assert t.low <= v <= t.high and math.isfinite(v)
        assert kin.dhat0 == 0.0  # (not in the space: the scenario's)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ("[tune.kinematic_gains.k3]\nlow = 0.1", "tune.kinematic_gains.k3: unknown gain of the"),
        ("[tune.kinematic_gains.k1]\nlow = 2.0\nhigh = 1.0", "empty or inverted range"),
        ("[tune.kinematic_gains.k2]\nlow = 0.0", "tune.kinematic_gains.k2.low: a log-scale"),
        (
            '[tune.kinematic_gains.k1]\nlow = 0.0\nscale = "linear"',
            "tune.kinematic_gains.k1.low: k1 must be > 0",
        ),
    ],
)
def test_a_bad_kinematic_range_is_one_line(tiny, table, message):
    with pytest.raises(ScenarioError) as exc:
        loads_scenario(dump_scenario(tiny) + "\n" + table)
    lines = str(exc.value).splitlines()
    assert len(lines) == 1 and message in lines[0]


# -- [kinematics.LABEL] -----------------------------------------------------------------------


def test_a_per_controller_kinematic_table_overrides_only_its_fields_and_its_law(tiny):
    sc = loads_scenario(dump_scenario(tiny) + "\n[kinematics.ntsm]\nk1 = 0.5\n")
    assert sc.kinematic_of("ntsm") == KinematicGains(k1=0.5, k2=0.19)
    assert sc.kinematic_of("tntsm") == sc.kinematic
    setups = {s.label: s for s in sc.setups()}
    assert setups["ntsm"].kinematic.k1 == 0.5 and setups["nftsm"].kinematic.k1 == 0.19
    assert loads_scenario(dump_scenario(sc)) == sc
    assert "kinematics" not in dump_scenario(tiny)  # (no table: today's text)
    with pytest.raises(ScenarioError, match=r"kinematics\.foo: unknown controller"):
        loads_scenario(dump_scenario(tiny) + "\n[kinematics.foo]\nk1 = 0.5\n")


def test_a_drawsets_kinematic_loop_is_the_scenarios_with_that_loop(tiny):
    kin = KinematicGains(k1=0.7, k2=0.05, adaptation_gain=3.0)
    ds = DrawSet.build(tiny, "ntsm", 3, 0)
    other = DrawSet.build(tiny.with_changes(kinematic=kin.model_dump()), "ntsm", 3, 0)
    rows = ds.run(ds.base, kin)
    np.testing.assert_array_equal(rows, other.run(other.base))
    assert not np.array_equal(rows, ds.run(ds.base))  # (the loop changes the run)


# -- tune -------------------------------------------------------------------------------------


def _texts(folder: Path) -> dict[str, str]:
    """The outputs of a tune, without the wall times."""
    doc = json.loads((folder / "tune.json").read_text())
    for c in doc["controllers"].values():
        for k in ("seconds", "optimize_seconds", "kernel_seconds"):
            c.pop(k)
    trials = [
        ",".join(cell for i, cell in enumerate(line.split(",")) if i != col)
        for lines in [(folder / "trials.csv").read_text().splitlines()]
        for col in [lines[0].split(",").index("seconds")]
        for line in lines
    ]
    return {
        "tune.json": json.dumps(doc, sort_keys=True),
        "trials.csv": "\n".join(trials),
        "best.toml": (folder / "best.toml").read_text(),
        "validation.md": (folder / "validation.md").read_text(),
    }


def test_a_fixed_tune_is_todays_tune(tiny, tmp_path):
    """``kinematic = "fixed"`` (and --kinematic fixed) writes what a tune without the field
    writes, byte for byte (wall times aside); the outputs name no kinematic mode."""
    opts = {"trials": 3, "draws": 2, "seed": 1, "figures": False}
    run_tune(tiny, tmp_path / "a", TuneOptions(["ntsm"], **opts))
    run_tune(_mode(tiny, "fixed"), tmp_path / "b", TuneOptions(["ntsm"], **opts))
    a, b = _texts(tmp_path / "a"), _texts(tmp_path / "b")
    assert a == b
    assert "kinematic" not in json.loads(a["tune.json"])
    assert "kinematics" not in a["best.toml"] and "kinematic." not in a["trials.csv"]


@pytest.fixture(scope="module")
def joint(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("joint") / "t"
    sc = _mode(tiny, "joint")
    doc = run_tune(sc, out, TuneOptions(["ntsm", "tntsm"], trials=4, draws=2, figures=False))
    return sc, out, doc


def test_joint_tunes_each_laws_loop_and_best_toml_runs_the_tuned_pairs(joint):
    sc, out, doc = joint
    assert doc["kinematic"] == "joint"
    best = load_scenario(out / "best.toml")
    space = kinematic_space(sc.tune)
    for lab in ("ntsm", "tntsm"):
        entry = doc["controllers"][lab]
        kin = KinematicGains(**entry["best_kinematic"][0])
        assert best.kinematic_of(lab) == kin
        assert best.setups([lab])[0].kinematic == kin  # (compare best.toml runs this pair)
        for name, t in space.items():
            assert t.low <= getattr(kin, name) <= t.high
        text = best.assumptions[f"kinematics.{lab}"]
        assert f"k1 = {kin.k1:g}" in text and f"study tune-{lab}" in text
        # the held-out score is that of the written pair
        held = DrawSet.build(sc, lab, 2, sc.tune.held_out_seed)
        rows = held.run(best.controllers[lab], kin)
        assert entry["robustness"]["kinematic"]["tuned"] == kin.model_dump(mode="json")
        assert np.isfinite(rows).all()
        header = [ln for ln in (out / lab / "trials.csv").read_text().splitlines()][0]
        assert "kinematic.k1" in header and "kinematic.adaptation_gain" in header
    assert best.kinematic == sc.kinematic  # (the untuned laws' loop)
    assert "not tuned" in best.assumptions["kinematic"]


def test_a_joint_study_resumes_and_refuses_another_mode(joint, tiny, tmp_path):
    sc, _, _ = joint
    out = tmp_path / "r"
    run_tune(sc, out, TuneOptions(["ntsm"], trials=2, draws=2, figures=False))
    run_tune(sc, out, TuneOptions(["ntsm"], trials=4, draws=2, figures=False, resume=True))
    lines = (out / "trials.csv").read_text().splitlines()
    assert len(lines) == 5  # header + 4 trials
    col = lines[0].split(",").index("kinematic.k1")
    assert len({ln.split(",")[col] for ln in lines[1:]}) == 4  # (the stream went on)
    f = tmp_path / "tiny.toml"
    f.write_text(dump_scenario(tiny))
    res = CliRunner().invoke(
        main,
        ["tune", str(f), "--controller", "ntsm", "--trials", "6", "--draws", "2"]
        + ["--kinematic", "fixed", "--resume", "--no-figures", "--out", str(out)],
    )
    assert res.exit_code == 2, res.output
    err = res.output.strip().splitlines()
    assert len(err) == 1 and '[tune] kinematic: the study was run with "joint"' in err[0]
    assert 'this run asks for "fixed"' in err[0]


def test_shared_tunes_one_loop_first_then_each_law_with_it(tiny, tmp_path):
    sc = _mode(tiny, "shared")
    out = tmp_path / "s"
    doc = run_tune(sc, out, TuneOptions(["ntsm", "tntsm"], trials=3, draws=2, figures=False))
    loop = doc["kinematic_loop"]
    kin = KinematicGains(**loop["best_kinematic"][0])
    best = load_scenario(out / "best.toml")
    assert best.kinematic == kin and best.kinematics is None
    assert (out / "kinematic-loop" / "trials.csv").exists()
    assert "tuned once by smctrack tune for ntsm, tntsm" in best.assumptions["kinematic"]
    for lab in ("ntsm", "tntsm"):
        assert "best_kinematic" not in doc["controllers"][lab]  # (the laws keep the loop)
        assert best.kinematic_of(lab) == kin


def test_joint_refuses_a_sweep_that_varies_the_kinematic_loop(tiny, tmp_path):
    sc = _mode(tiny, "joint").with_changes(
        sweep={"vary": {"kinematic.k1": {"dist": "uniform", "low": 0.1, "high": 0.3}}}
    )
    with pytest.raises(ValueError, match=r"sweep\.vary\.kinematic\.k1: varies the kinematic"):
        run_tune(sc, tmp_path / "v", TuneOptions(["ntsm"], trials=1, draws=2, figures=False))
    assert not (tmp_path / "v").exists()


def test_a_shared_study_resumes_with_its_loop_and_refuses_joint(tiny, tmp_path):
    sc = _mode(tiny, "shared")
    out = tmp_path / "s"
    opts = {"draws": 2, "figures": False}
    first = run_tune(sc, out, TuneOptions(["ntsm"], trials=2, **opts))
    again = run_tune(sc, out, TuneOptions(["ntsm"], trials=2, resume=True, **opts))
    assert again["kinematic_loop"]["best_kinematic"] == first["kinematic_loop"]["best_kinematic"]
    with pytest.raises(ValueError, match=r'kinematic: the study was run with "shared", this run'):
        run_tune(_mode(tiny, "joint"), out, TuneOptions(["ntsm"], trials=2, resume=True, **opts))


def test_the_cli_says_what_the_shared_loop_scored(tiny, tmp_path):
    f = tmp_path / "tiny.toml"
    f.write_text(dump_scenario(tiny))
    res = CliRunner().invoke(
        main,
        ["tune", str(f), "--controller", "ntsm", "--trials", "2", "--draws", "2"]
        + ["--kinematic", "shared", "--no-figures", "--out", str(tmp_path / "o")],
    )
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    loop = next(ln for ln in lines if ln.startswith("kinematic-loop: best trial"))
    assert loop.endswith("(the mean over the tuned laws at their scenario gains)")
    assert "4 trials (1 controller and the shared kinematic loop), none failed" in res.output

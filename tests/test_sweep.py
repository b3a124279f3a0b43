"""Batch kernel and Monte-Carlo sweeps: agreement, determinism, resume, Dask."""

import dataclasses
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from smctrack import (
    CONTROLLERS,
    METRIC_KEYS,
    NTSMParams,
    ScenarioError,
    Setup,
    compute_metrics,
    dump_scenario,
    loads_scenario,
    simulate,
)
from smctrack.engine.batch import (
    BATCH_COLUMNS,
    batch_arrays,
    rows_to_metrics,
    run_batch_arrays,
    simulate_batch,
)
from smctrack.engine.metrics import REPORTED_KEYS
from smctrack.model.actuation import MotorParams, NoiseParams
from smctrack.studies.sweep import SweepPlan, draw_values, read_rows, run_sweep

SWEEP = """
[sweep]
runs = 6
seed = 11

[sweep.vary."uncertainty.m_c"]
dist = "uniform"
low = 0.8
high = 1.4

[sweep.vary."disturbance.pulses.0.amplitude"]
dist = "normal"
mean = 10.0
std = 3.0

[sweep.vary."controllers.*.kappa"]
dist = "choice"
values = [60.0, 90.0]

[sweep.vary."initial.phi"]
dist = "uniform"
low = 0.0
high = 2.0
"""


@pytest.fixture
def sweep_toml(paper):
    sc = paper.with_changes(
        final_time=0.5,
        disturbance={"pulses": [{"start": 0.1, "width": 0.2, "channel": "u", "amplitude": 10.0}]},
    )
    return dump_scenario(sc) + SWEEP


def _equal_metrics(setups, layout):
    """Batch rows of ``setups`` against compute_metrics of single runs: every metric of
    METRIC_KEYS (to summation order), status, t_stop and saturated_fraction (exactly)."""
    rows = run_batch_arrays(batch_arrays(setups), layout)
    statuses = []
    for s, row, b in zip(setups, rows, rows_to_metrics(rows), strict=True):
        r = simulate(s)
        m = compute_metrics(r)
        assert m["status"] == b["status"] == r.status
        assert row[BATCH_COLUMNS.index("saturated_fraction")] == r.meta["saturated_fraction"]
        if m["status"] == "diverged":
            assert b["t_stop"] == m["t_stop"] == r.t_stop
            assert all(b[k] is None and m[k] is None for k in METRIC_KEYS)
        for k in METRIC_KEYS:
            if m[k] is not None:
                assert b[k] == pytest.approx(m[k], rel=1e-9, abs=1e-12), k
        statuses.append(m["status"])
    return statuses


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_compute_metrics_equals_the_batch_accumulator(paper, name):
    """The one place that proves metrics.compute_metrics (numpy, from a Result) and the
    kernels' accumulator (simulate._accumulate/_finish) compute the same metrics: every
    controller kind, sign and sat switching, torque limits, noise, a motor, a diverging run."""
    # peak_abs_torque_command is reported by compute_metrics only (the batch keeps no commands)
    assert set(REPORTED_KEYS) - set(METRIC_KEYS) == {"peak_abs_torque_command"}
    spec = CONTROLLERS[name]
    base = paper.with_changes(final_time=0.5).setups(["ntsm"])[0]
    base = dataclasses.replace(base, controller=spec.params())
    noise = NoiseParams(pose_std=(1e-3, 1e-3, 1e-3), velocity_std=(1e-3, 1e-3), seed=5)
    runs = [
        dataclasses.replace(base, initial=(0.0, 0.0, 1.0 + 0.1 * i, 0.0, 0.0)) for i in range(2)
    ]
    runs += [dataclasses.replace(base, torque_limit=2.0), dataclasses.replace(base, noise=noise)]
    got = _equal_metrics(runs, "soa")
    assert "ok" in got and ("saturated" in got or name == "kinematic")  # it commands no torque
    if "switching" in spec.params.model_fields:
        sat = spec.params(switching="sat", boundary_layer=1.0)
        _equal_metrics([dataclasses.replace(r, controller=sat) for r in runs[:2]], "soa")
    # a motor (voltage limit, applied torque N Kt i) with noise, limits and substeps: the
    # per-run layout (test_soa proves the SoA kernel equal to it bit for bit)
    motor = [
        dataclasses.replace(
            base,
            motor=MotorParams(),
            torque_limit=20.0,
            substeps=4,
            noise=noise.model_copy(update={"seed": i}),
        )
        for i in range(2)
    ]
    _equal_metrics(motor, "per-run")
    if name == "ntsm":
        bad = Setup(
            controller=NTSMParams(eta=200.0, kappa=0.0, switching="sat"),
            period=0.01,
            final_time=2.0,
            state_bound=1e3,
        )
        assert _equal_metrics([bad], "per-run") == ["diverged"]


def test_draws_depend_on_seed_and_index_only(sweep_toml):
    plan = SweepPlan(sweep_toml, runs=6, seed=11)
    spec = plan.spec
    a = [draw_values(spec, 11, i) for i in range(6)]
    assert a == [draw_values(spec, 11, i) for i in range(6)]
    assert a != [draw_values(spec, 12, i) for i in range(6)]
    assert all(v["controllers.*.kappa"] in (60.0, 90.0) for v in a)


def _csv(path):
    return (path / "runs.csv").read_text()


def test_same_seed_same_results_whatever_the_chunking(sweep_toml, tmp_path):
    run_sweep(SweepPlan(sweep_toml, 6, 11, chunk_size=2), tmp_path / "a")
    run_sweep(SweepPlan(sweep_toml, 6, 11, chunk_size=6), tmp_path / "b")
    assert _csv(tmp_path / "a") == _csv(tmp_path / "b")
    rows = read_rows(tmp_path / "a" / "runs.csv")
    assert len(rows) == 6 * 3 and {r["controller"] for r in rows} == {"ntsm", "nftsm", "tntsm"}
    assert all(math.isfinite(r["iae_u"]) for r in rows)
    # drawn values differ between runs and the metrics react to them
    assert len({r["uncertainty.m_c"] for r in rows}) == 6
    assert len({r["iae_u"] for r in rows if r["controller"] == "ntsm"}) == 6


def test_interrupted_sweep_resumes_without_losing_or_redoing_runs(
    sweep_toml, tmp_path, monkeypatch
):
    import importlib

    sw = importlib.import_module("smctrack.studies.sweep")

    plan = SweepPlan(sweep_toml, 6, 11, chunk_size=2)
    calls = []
    real = sw.compute_chunk

    def counting(p, idx):
        calls.append(list(idx))
        return real(p, idx)

    monkeypatch.setattr(sw, "compute_chunk", counting)

    def stop_after_two(done, total):
        if done >= 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(plan, tmp_path / "s", progress=stop_after_two)
    chunks = sorted((tmp_path / "s" / "chunks").glob("chunk_*.csv"))
    assert [c.name for c in chunks] == ["chunk_000000.csv", "chunk_000001.csv"]
    assert not list((tmp_path / "s").rglob("*.tmp"))
    calls.clear()
    run_sweep(plan, tmp_path / "s", resume=True)
    assert calls == [[4, 5]]  # only the missing chunk ran
    run_sweep(plan, tmp_path / "fresh")
    assert _csv(tmp_path / "s") == _csv(tmp_path / "fresh")
    seed_line = r"--seed or \[sweep\] seed: the sweep there ran with 11, this run has 99"
    with pytest.raises(ValueError, match=seed_line):
        run_sweep(SweepPlan(sweep_toml, 6, 99, chunk_size=2), tmp_path / "s", resume=True)


def test_a_resume_with_another_precision_names_the_option(sweep_toml, tmp_path):
    run_sweep(SweepPlan(sweep_toml, 2, 11, chunk_size=2), tmp_path / "s")
    fast = sweep_toml.replace("[sweep]\n", '[sweep]\nprecision = "fast"\n', 1)
    want = r'\[sweep\] precision \(or --precision\): the sweep there ran with "exact", this run '
    with pytest.raises(ValueError, match=want + 'has "fast"'):
        run_sweep(SweepPlan(fast, 2, 11, chunk_size=2), tmp_path / "s", resume=True)


def test_the_kept_count_of_an_interrupt_is_what_resume_keeps(sweep_toml, tmp_path):
    """Interrupted, rerun without --resume and interrupted again: the count printed is what a
    --resume then keeps (it counted only the chunks the second run had written: 1, not 2)."""
    from smctrack.cli import _interrupt_note
    from smctrack.studies.sweep import SweepInterrupted

    plan, out = SweepPlan(sweep_toml, 6, 11, chunk_size=2), tmp_path / "s"

    def stop_at(runs):
        def progress(done, total):
            if done >= runs:
                raise KeyboardInterrupt

        return progress

    with pytest.raises(SweepInterrupted) as err:
        run_sweep(plan, out, progress=stop_at(4))  # chunks 0 and 1 on disk
    assert err.value.done_chunks == 2
    with pytest.raises(SweepInterrupted) as err:
        run_sweep(plan, out, progress=stop_at(2))  # chunk 0 written again, chunk 1 still there
    assert err.value.done_chunks == 2
    assert _interrupt_note([err.value]).startswith("kept 2 of 3 chunks")
    summary = run_sweep(plan, out, resume=True)
    assert (summary["kept_chunks"], summary["computed_chunks"]) == (2, 1)


def test_resume_ignores_fields_no_run_reads_and_names_the_field_that_changed(sweep_toml, tmp_path):
    """--resume after an edit of the description, [compare] or [tune] keeps every chunk; after
    an edit of a field the runs read it is refused with one line naming that field (it said
    only 'another `smctrack sweep` job' and refused both)."""
    from smctrack.cli import main

    out = tmp_path / "s"
    run_sweep(SweepPlan(sweep_toml, 4, 11, chunk_size=2), out)
    before = _csv(out)
    harmless = (
        sweep_toml.replace('description = "', 'description = "edited: ', 1)
        + '\n[compare]\ncontrollers = ["ntsm"]\n\n[tune]\ndraws = 5\n'
    )
    assert harmless != sweep_toml
    summary = run_sweep(SweepPlan(harmless, 4, 11, chunk_size=2), out, resume=True)
    assert (summary["kept_chunks"], summary["computed_chunks"]) == (2, 0)
    assert _csv(out) == before
    edited = tmp_path / "edited.toml"
    sc = loads_scenario(sweep_toml)
    eta = sc.controllers["ntsm"].eta
    edited.write_text(dump_scenario(sc.with_changes(controllers={"ntsm": {"eta": eta + 10.0}})))
    res = CliRunner().invoke(
        main,
        ["sweep", str(edited), "--runs", "4", "--seed", "11", "--chunk-size", "2"]
        + ["--out", str(out), "--resume", "--no-figures"],
    )
    assert res.exit_code == 2
    assert res.output.splitlines()[-1] == (
        f"error: {out}: --resume: the folder holds another sweep: controllers.ntsm.eta: the "
        f"sweep there ran with {eta!r}, this run has {eta + 10.0!r}; use a new --out, or "
        "--overwrite without --resume to replace it"
    )
    assert _csv(out) == before


def test_resume_ignores_the_noise_seed_that_no_run_reads(sweep_toml, tmp_path):
    """Each run draws its noise seed from the sweep's seed (run_scenario_of), so an edit of
    noise.seed alone resumes with every chunk kept and the same rows; an edit of the noise's
    std is still refused, naming the field (noise.seed refused --resume)."""
    from smctrack.cli import main

    sc = loads_scenario(sweep_toml)
    noisy = sc.with_changes(noise={"pose_std": [0.001, 0.001, 0.002], "seed": 3})
    text = dump_scenario(noisy)
    out = tmp_path / "s"
    run_sweep(SweepPlan(text, 4, 11, chunk_size=2), out)
    before = _csv(out)
    reseeded = dump_scenario(noisy.with_changes(noise={"seed": 99}))
    assert reseeded != text
    summary = run_sweep(SweepPlan(reseeded, 4, 11, chunk_size=2), out, resume=True)
    assert (summary["kept_chunks"], summary["computed_chunks"]) == (2, 0)
    assert _csv(out) == before
    fresh = tmp_path / "fresh"  # the same rows computed anew from the edited seed
    run_sweep(SweepPlan(reseeded, 4, 11, chunk_size=2), fresh)
    assert _csv(fresh) == before
    edited = tmp_path / "edited.toml"
    edited.write_text(dump_scenario(noisy.with_changes(noise={"pose_std": [0.002, 0.001, 0.002]})))
    res = CliRunner().invoke(
        main,
        ["sweep", str(edited), "--runs", "4", "--seed", "11", "--chunk-size", "2"]
        + ["--out", str(out), "--resume", "--no-figures"],
    )
    assert res.exit_code == 2
    assert res.output.splitlines()[-1] == (
        f"error: {out}: --resume: the folder holds another sweep: noise.pose_std[0]: the sweep "
        "there ran with 0.001, this run has 0.002; use a new --out, or --overwrite without "
        "--resume to replace it"
    )


def test_dask_local_cluster_gives_identical_results(sweep_toml, tmp_path):
    distributed = pytest.importorskip("distributed")
    plan = SweepPlan(sweep_toml, 6, 11, chunk_size=2)
    run_sweep(plan, tmp_path / "local")
    with distributed.LocalCluster(
        n_workers=3, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster:
        run_sweep(plan, tmp_path / "dask", scheduler=cluster.scheduler_address)
    assert _csv(tmp_path / "local") == _csv(tmp_path / "dask")


def test_sweep_cli_end_to_end(sweep_toml, tmp_path):
    from smctrack.cli import main

    f = tmp_path / "s.toml"
    f.write_text(sweep_toml)
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main,
        ["sweep", str(f), "--runs", "4", "--seed", "3", "--out", str(out), "--chunk-size", "2"],
    )
    assert res.exit_code == 0, res.output
    for name in (
        "runs.csv",
        "summary.md",
        "summary.json",
        "distributions.png",
        "worst_runs.png",
        "sweep.json",
    ):
        assert (out / name).stat().st_size > 0, name
    assert "p95" in (out / "summary.md").read_text()


@pytest.mark.parametrize(
    "extra,needle",
    [
        ('[sweep.vary."robot.nope"]\ndist = "uniform"\nlow = 0.0\nhigh = 1.0\n', "no such field"),
        (
            '[sweep.vary."uncertainty.m_c"]\ndist = "uniform"\nlow = 2.0\nhigh = 1.0\n',
            "low <= high",
        ),
        ('[sweep.vary."uncertainty.m_c"]\ndist = "normal"\nmean = 1.0\n', "std"),
        (  # one batch kernel runs every run of a sweep on one time grid
            '[sweep.vary."control.substeps"]\ndist = "uniform"\nlow = 1.0\nhigh = 3.0\n',
            'sweep.vary."control.substeps": the time grid (control.period, control.substeps, '
            "final_time) is shared by every run of a sweep",
        ),
        (
            '[sweep.vary."final_time"]\ndist = "choice"\nvalues = [0.2, 0.4]\n',
            "sweep.vary.final_time: the time grid",
        ),
        (  # the runs are built without [compare] and [tune] (their edits keep --resume)
            '[sweep.vary."tune.objective.level"]\ndist = "uniform"\nlow = 0.5\nhigh = 0.6\n',
            'sweep.vary."tune.objective.level": the [tune] table does not enter a sweep\'s runs',
        ),
    ],
)
def test_sweep_spec_errors(paper, tmp_path, extra, needle):
    from smctrack.cli import main

    f = tmp_path / "bad.toml"
    f.write_text(
        dump_scenario(paper.with_changes(final_time=0.2)) + "\n[sweep]\nruns = 2\n" + extra
    )
    res = CliRunner().invoke(main, ["sweep", str(f), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    assert needle in res.output and "Traceback" not in res.output
    _ = np


def test_varying_the_noise_seed_is_refused(tmp_path):
    """Each run of a sweep draws its own noise seed (run_scenario_of): a [sweep.vary] of
    noise.seed would be overwritten in every run while runs.csv recorded the draw."""
    from smctrack.cli import main
    from smctrack.studies.reproduce import builtin_scenario

    sc = builtin_scenario("realistic").with_changes(final_time=0.2)
    assert sc.noise is not None
    f = tmp_path / "bad.toml"
    f.write_text(
        dump_scenario(sc) + '\n[sweep.vary."noise.seed"]\ndist = "choice"\nvalues = [1, 2]\n'
    )
    res = CliRunner().invoke(main, ["sweep", str(f), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2, res.output
    assert 'sweep.vary."noise.seed": noise.seed is drawn for each run' in res.output
    assert "Traceback" not in res.output and not (tmp_path / "o").exists()


def test_sweep_of_a_scenario_with_a_csv_path(tmp_path):
    """Scenario data with file paths survives the per-run copy (library: a CSV trajectory)."""
    from smctrack.studies.reproduce import builtin_scenario

    sc = builtin_scenario("library").with_changes(final_time=0.3)
    toml = dump_scenario(sc) + (
        '\n[sweep]\n[sweep.vary."uncertainty.m_c"]\ndist = "uniform"\nlow = 0.9\nhigh = 1.1\n'
    )
    summary = run_sweep(SweepPlan(toml, 2, 0, 2), tmp_path / "s")
    assert set(summary["controllers"]) == set(sc.controllers)
    assert all(e["status"]["ok"] == 2 for e in summary["controllers"].values())


def test_sweep_that_changes_the_grid_builds_the_runs_reference(paper, tmp_path):
    """Every run draws a control period other than the scenario's: the scenario's reference
    robot (sampled on its own grid) must not be shared with them."""
    sc = paper.with_changes(final_time=0.2)
    toml = dump_scenario(sc) + (
        '\n[sweep]\n[sweep.vary."control.period"]\ndist = "choice"\nvalues = [0.002]\n'
    )
    run_sweep(SweepPlan(toml, 2, 0), tmp_path / "s")
    rows = read_rows(tmp_path / "s" / "runs.csv")
    single = compute_metrics(
        simulate(sc.with_changes(control={"period": 0.002}).setups(["ntsm"])[0])
    )
    row = next(r for r in rows if r["controller"] == "ntsm")
    assert row["iae_u"] == pytest.approx(single["iae_u"], rel=1e-9)


def test_batch_rejects_a_reference_of_another_grid(paper):
    s = paper.with_changes(final_time=0.2).setups(["ntsm"])[0]
    other = dataclasses.replace(s, final_time=0.4).reference_samples()
    with pytest.raises(ValueError, match="reference: samples do not match"):
        simulate_batch([s], reference=other)


def test_a_chunk_whose_runs_all_diverged_is_summarised(paper, tmp_path):
    # every metric cell of such a chunk is empty: its text column had dtype <U1, and the
    # "nan" written into the empty cells became "n" (the sweep failed at the end with exit 2)
    from smctrack.cli import main

    sc = paper.with_changes(
        final_time=0.3,
        disturbance={"pulses": [{"start": 0.1, "width": 0.1, "channel": "u", "amplitude": 1e12}]},
        controllers={"ntsm": paper.controllers["ntsm"].model_dump()},
    )
    f = tmp_path / "div.toml"
    vary = '[sweep]\nruns = 4\n\n[sweep.vary."uncertainty.m_c"]\n'
    vary += 'dist = "uniform"\nlow = 0.8\nhigh = 1.4\n'
    f.write_text(dump_scenario(sc) + vary)
    out = tmp_path / "out"
    args = ["sweep", str(f), "--runs", "4", "--chunk-size", "2", "--out", str(out), "--no-figures"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 3, res.output  # finished; every run diverged (--fail-on 1)
    n = len(sc.controllers)
    assert res.output.strip().endswith(
        f"{4 * n} runs (4 draws x {n} controllers), {4 * n} diverged (100%) (exit status 3)"
    )
    rows = (out / "runs.csv").read_text().splitlines()[1:]
    assert len(rows) == 4 * len(sc.controllers) and all(",diverged," in r for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 4


def test_an_integer_field_is_varied_with_whole_numbers_and_recorded_as_run(paper):
    """A draw for an integer field runs rounded: runs.csv records the rounded value, a choice of
    non-whole values is refused, and one path over integer and other fields is refused."""
    base = dump_scenario(paper.with_changes(final_time=0.2)) + "\n[sweep]\nruns = 4\n"
    p = "controllers.ntsm.p"  # an odd integer, 7 in the paper (p/q in (1, 2): 7 is the only one)
    plan = SweepPlan(base + f'[sweep.vary."{p}"]\ndist = "uniform"\nlow = 6.6\nhigh = 7.4\n', 4, 3)
    for i in range(4):
        sc, values = plan.run_scenario(i)
        assert values[p] == sc.controllers["ntsm"].p == 7  # (it said 6.9..., ran 7)
        assert isinstance(values[p], int)
    with pytest.raises(ScenarioError) as err:
        loads_scenario(
            base + f'[sweep.vary."{p}"]\ndist = "choice"\nvalues = [7.0, 9.4]\n', "f.toml"
        )
    assert err.value.lines == [
        f'f.toml: sweep.vary."{p}".values: must be a whole number, the field is an '
        "integer (got 9.4)"
    ]
    with pytest.raises(ScenarioError) as err:
        loads_scenario(
            base + '[sweep.vary."control.*"]\ndist = "uniform"\nlow = 1.0\nhigh = 2.0\n', "f.toml"
        )
    assert err.value.lines == [
        'f.toml: sweep.vary."control.*": matches integer and non-integer fields (an integer '
        "field runs a rounded draw); vary them under separate paths"
    ]

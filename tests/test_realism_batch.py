"""The realism pack in the structure-of-arrays batch (exact and fast), in [sweep.vary] and in
compare's conditions."""

import csv
import dataclasses

import numpy as np
import pytest

import smctrack as st
from smctrack.engine import soa
from smctrack.engine.batch import BATCH_COLUMNS, batch_arrays, run_batch_arrays
from smctrack.model.realism import ActuationParams, SensingParams
from smctrack.studies.scenario import condition_scenario
from smctrack.studies.sweep import SweepPlan, run_sweep

#: one chain per lane of a block and a padded one: every element, delays of 0 to 2 samples in
#: one batch (the rings sized by the largest), splits of the period (f > 0) beside lanes without
SENSING = (
    SensingParams(),
    SensingParams(encoder_cpr=1024),
    SensingParams(encoder_cpr=512, velocity_filter=0.005, measurement_delay=2),
    SensingParams(pose="odometry", encoder_cpr=2048),
    SensingParams(
        pose="fused",
        external_rate=100.0,
        external_noise_xy=1e-3,
        external_noise_phi=1e-3,
        fusion_gain=0.5,
        measurement_delay=1,
    ),
)
ACTUATION = (
    ActuationParams(),
    ActuationParams(delay=1),
    ActuationParams(delay=2, delay_fraction=0.3, slew_rate=500.0),
    ActuationParams(dead_zone=0.2, coulomb=0.1, viscous=0.01),
    ActuationParams(bandwidth=50.0, delay_fraction=0.5),
)


@pytest.fixture(scope="module")
def mixed(paper):
    base = paper.with_changes(final_time=0.3).setups(["tntsm"])[0]
    setups = [
        dataclasses.replace(
            base,
            sensing=SENSING[i % 5],
            actuation=ACTUATION[(i // 5) % 5 if i % 7 else i % 5],
            uncertainty=st.Uncertainty(m_c=0.9 + 0.02 * i),
        )
        for i in range(21)
    ]
    return batch_arrays(setups)


def test_soa_with_the_pack_equals_the_per_run_kernel_bit_for_bit(mixed):
    """The SoA lanes run the pack in their own kernel (soa._soa_block_rx), the per-run kernel
    in simulate._batch_rx: the same pieces in the same order, the same bits."""
    out = np.empty((21, len(BATCH_COLUMNS)))
    got = soa.run_soa(mixed, out)
    per_run = run_batch_arrays(mixed, "per-run")
    assert np.array_equal(got, per_run, equal_nan=True)
    assert np.all(np.isfinite(got[got[:, 8] == 0, :8]))
    assert (got[:, 8] == 0).sum() >= 15  # most runs ok: the comparison is not vacuous
    assert got[:, BATCH_COLUMNS.index("speed_estimate_rms")].max() > 0  # the pack acted
    assert got[:, BATCH_COLUMNS.index("odometry_drift")].max() > 0
    assert any(sig[-1] is not None for sig in soa._soa_block_rx.signatures)  # its own kernel


def test_fast_with_the_pack_stays_within_1e10_of_exact(mixed):
    """precision="fast" with the pack: the one-sincos RK4 with the torque lag and friction
    (fastmath._rk4_chain_torque_rot); every metric within the fast path's 1e-10 relative."""
    exact = run_batch_arrays(mixed)
    fast = run_batch_arrays(mixed, precision="fast")
    same = (fast == exact) | (np.isnan(fast) & np.isnan(exact))
    rel = np.where(same, 0.0, np.abs(fast - exact) / np.maximum(np.abs(exact), 1e-300))
    assert rel.max() <= 1e-10  # measured 1e-12
    assert not np.array_equal(fast, exact)  # the fast kernel ran


def _tiny(paper, **extra):
    return paper.with_changes(
        final_time=0.2,
        controllers={"tntsm": paper.controllers["tntsm"].model_dump()},
        **extra,
    )


def test_sweep_varies_a_realism_field_and_an_integer_stays_an_integer(paper, tmp_path):
    """[sweep.vary] over fields of tables the scenario leaves out ([actuation] absent) and of
    optional fields left unset (encoder_cpr None): the draws set them, integers rounded."""
    text = st.dump_scenario(_tiny(paper)) + (
        '\n[sweep]\n[sweep.vary."actuation.delay"]\ndist = "choice"\nvalues = [0, 1]\n'
        '[sweep.vary."sensing.encoder_cpr"]\ndist = "uniform"\nlow = 256\nhigh = 4096\n'
    )
    plan = SweepPlan(text, 4, 3, chunk_size=4)
    sc, values = plan.run_scenario(1)
    assert isinstance(values["sensing.encoder_cpr"], int) and values["actuation.delay"] in (0, 1)
    assert sc.sensing.encoder_cpr == values["sensing.encoder_cpr"]
    assert sc.actuation.delay == values["actuation.delay"]
    run_sweep(plan, tmp_path / "out")
    with open(tmp_path / "out" / "runs.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 * len(plan.scenario.controllers)
    for r in rows:  # (runs.csv writes every drawn value as a float, as for any integer field)
        assert float(r["sensing.encoder_cpr"]).is_integer()
        assert float(r["actuation.delay"]) in (0, 1)
    ok = {r["iae_u"] for r in rows if r["controller"] == "tntsm" and r["status"] != "diverged"}
    assert len(ok) >= 2  # the draws act


def test_compare_conditions_set_realism_fields(paper):
    """A [compare.conditions] table sets a field of an absent table and changes the runs."""
    sc = _tiny(
        paper,
        compare={
            "controllers": ["tntsm"],
            "conditions": {
                "nominal": {},
                "delayed": {"actuation.delay": 1, "sensing.encoder_cpr": 1024},
            },
        },
    )
    delayed = condition_scenario(sc, "delayed")
    assert delayed.actuation.delay == 1 and delayed.sensing.encoder_cpr == 1024
    assert condition_scenario(sc, "nominal").actuation is None
    from smctrack.studies.compare import run_compare

    metrics = run_compare(sc)
    nominal, late = metrics["reference@nominal"]["tntsm"], metrics["reference@delayed"]["tntsm"]
    assert nominal["iae_u"] != late["iae_u"]


@pytest.mark.parametrize("value", [1.5, -1])
def test_a_bad_realism_override_is_one_line_naming_it(paper, value):
    with pytest.raises(st.ScenarioError) as exc:
        _tiny(paper, compare={"conditions": {"late": {"actuation.delay": value}}})
    assert 'compare.conditions.late."actuation.delay": ' in str(exc.value)
    assert len(str(exc.value).splitlines()) == 1


def test_the_environments_refuse_a_scenario_with_the_pack(paper):
    """The step kernel has no chain yet: a scenario with [sensing] / [actuation] (or drawing
    their fields) is one ValueError naming the table, not a run without the chain."""
    pytest.importorskip("gymnasium")
    from smctrack.envs import EnvConfig

    with pytest.raises(ValueError, match=r"^scenario: actuation: the environments do not run"):
        EnvConfig(scenario=_tiny(paper, actuation={"delay": 1}))
    vary = {"vary": {"sensing.encoder_cpr": {"dist": "choice", "values": [1024.0]}}}
    with pytest.raises(ValueError, match=r"^scenario: sweep.vary.sensing.encoder_cpr: the env"):
        EnvConfig(scenario=_tiny(paper, sweep=vary))
    EnvConfig(scenario=_tiny(paper))  # without the pack: as before

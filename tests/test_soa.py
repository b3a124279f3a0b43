"""The structure-of-arrays batch kernel: same numbers as the per-run kernel, bit for bit, and
vectorised by the compiler."""

import dataclasses
import re
import types

import numpy as np
import pytest
from numba import njit

from smctrack import CONTROLLERS, Disturbance, Pulse, Uncertainty
from smctrack.engine.batch import BATCH_COLUMNS, batch_arrays, run_batch_arrays
from smctrack.engine.soa import LANES, _soa_block
from smctrack.kernel.layouts import BatchArrays
from smctrack.model.actuation import MotorParams, NoiseParams
from smctrack.model.reference import Circle


def _varied(base, n, seed=0, **extra):
    """n runs around ``base``: perturbed masses, initial poses and pulse timing/amplitude."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        f = rng.uniform(0.8, 1.4)
        pulses = tuple(
            Pulse(
                start=rng.uniform(0.0, 0.3),
                width=rng.uniform(0.05, 0.2),
                channel=("u", "w")[j % 2],
                amplitude=rng.normal(10.0, 3.0),
            )
            for j in range(i % 3)
        )  # 0, 1 or 2 pulses per run
        out.append(
            dataclasses.replace(
                base,
                uncertainty=Uncertainty(m_c=f, I_c=2.0 - f),
                initial=(rng.normal(0, 0.1), rng.normal(0, 0.1), rng.uniform(0.5, 1.5), 0.0, 0.0),
                disturbance=Disturbance(pulses=pulses),
                **extra,
            )
        )
    return out


def _both(setups):
    a = batch_arrays(setups)
    return run_batch_arrays(a, "soa"), run_batch_arrays(a, "per-run")


# every law with sign switching (where it has one), and the other switching functions once:
# each combination is a compiled specialisation of the kernel (a few seconds each)
CASES = [(name, "sign") for name in sorted(CONTROLLERS)] + [("tntsm", "sat"), ("ntsm", "tanh")]


@pytest.mark.parametrize(("name", "switching"), CASES)
def test_soa_equals_per_run_bit_for_bit(paper, name, switching):
    fields = CONTROLLERS[name].params.model_fields
    kw = {"switching": switching, "boundary_layer": 0.5} if "switching" in fields else {}
    base = paper.with_changes(final_time=0.4).setups(["ntsm"])[0]
    base = dataclasses.replace(base, controller=CONTROLLERS[name].params(**kw))
    soa, per_run = _both(_varied(base, LANES + 5))  # one full block and a padded one
    assert np.array_equal(soa, per_run, equal_nan=True)
    assert np.all(soa[:, 8] == 0)  # all ok: the comparison is not vacuous
    assert np.all(np.isfinite(soa[:, :8]))


def test_soa_with_motor_noise_substeps_limits_and_own_references(paper):
    base = paper.with_changes(final_time=0.3, control={"substeps": 3}).setups(["tntsm"])[0]
    setups = [
        dataclasses.replace(
            s,
            motor=MotorParams(),
            torque_limit=25.0,
            noise=NoiseParams(pose_std=(1e-3, 1e-3, 1e-3), seed=i),
            reference=Circle(radius=2.0 + 0.1 * i) if i % 2 else s.reference,
        )
        for i, s in enumerate(_varied(base, 7, seed=1))
    ]
    a = batch_arrays(setups)
    assert a["ref"].shape[0] == 7 and a["noise"].shape[0] == 7
    soa, per_run = run_batch_arrays(a, "soa"), run_batch_arrays(a, "per-run")
    assert np.array_equal(soa, per_run, equal_nan=True)
    assert np.all(soa[:, 10] > 0)  # saturated: the limit is exercised


def test_diverging_lanes_are_frozen_and_the_others_unaffected(paper):
    from smctrack import NTSMParams

    base = paper.with_changes(final_time=2.0, control={"period": 0.01}).setups(["ntsm"])[0]
    good = dataclasses.replace(
        base,
        state_bound=1e3,
        controller=NTSMParams(eta=5.0, kappa=1.0, switching="sat", boundary_layer=1.0),
    )
    bad = dataclasses.replace(good, controller=NTSMParams(eta=200.0, kappa=0.0, switching="sat"))
    setups = [good, bad, good, bad, good]
    soa, per_run = _both(setups)
    assert np.array_equal(soa, per_run, equal_nan=True)
    assert list(soa[:, 8]) == [0, 1, 0, 1, 0]
    assert 0 < soa[1, 9] < 2.0  # t_stop of the diverged runs
    alone, _ = _both([good])
    assert np.array_equal(soa[0], alone[0])


def test_thread_count_does_not_change_results(paper):
    base = paper.with_changes(final_time=0.2).setups(["nftsm"])[0]
    a = batch_arrays(_varied(base, 3 * LANES + 1, seed=2))
    one = run_batch_arrays(a, "soa", threads=1)
    assert np.array_equal(one, run_batch_arrays(a, "soa", threads=2))
    assert np.array_equal(one, run_batch_arrays(a, "soa", threads=3))


@pytest.mark.simd
def test_the_lane_loops_are_vectorised(paper):
    """The point of the layout: LLVM emits packed double arithmetic for the loops over robots.
    (Compiled afresh, uncached, so that its IR can be inspected.)"""
    base = paper.with_changes(final_time=0.01).setups(["ntsm"])[0]
    a = batch_arrays([base])
    fresh = njit(error_model="numpy", nogil=True)(_soa_block.py_func)
    out = np.empty((1, len(BATCH_COLUMNS)))
    fresh(
        0, 1, BatchArrays.of(a), a["kind"], a["frame"], a["n_sub"], a["state_bound"], False, 0, out
    )
    ir = fresh.inspect_llvm(fresh.signatures[0])
    packed = re.findall(r"fmul <(\d+) x double>", ir)
    assert len(packed) > 100, "the lane loops were not vectorised"
    assert int(packed[0]) >= 2
    np.testing.assert_array_equal(out, run_batch_arrays(a, "per-run"))


def test_a_signal_while_looking_up_the_specialisation_is_not_turned_into_a_key_error():
    """A Ctrl-C / SIGTERM (raised as KeyboardInterrupt) inside a signature's ``__hash__`` while
    the batch kernel looks up its compiled specialisation must reach the CLI's handler (exit
    130 / 143), not become the ``KeyError`` that ``OrderedDict.items()`` makes of it."""
    import collections

    from smctrack.engine.soa import _specialised

    class Sig(tuple):
        calls = -1  # hashes left before the "signal" (-1: none)

        def __hash__(self):
            Sig.calls -= 1
            if Sig.calls == 0:
                raise KeyboardInterrupt
            return tuple.__hash__(self)

    class Kernel:
        overloads = collections.OrderedDict()

    entry = types.SimpleNamespace(entry_point="entry")
    Kernel.overloads[Sig((1, 2))] = entry
    assert _specialised({0: None}, Kernel) == "entry"
    for n in (1, 2):  # the signal in the first or the second hash of the key
        Sig.calls = n
        with pytest.raises(KeyboardInterrupt):
            _specialised({0: None}, Kernel)

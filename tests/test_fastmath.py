"""The opt-in fast-math batch path (``precision="fast"``, smctrack.engine.fastmath)."""

import dataclasses
import json
import re
from typing import Literal

import numpy as np
import pytest
from click.testing import CliRunner
from numba import njit
from pydantic import Field

import smctrack as st
from smctrack import dump_scenario
from smctrack.cli import main
from smctrack.engine import fastmath
from smctrack.engine.batch import batch_arrays, run_batch_arrays
from smctrack.engine.simulate import BATCH_COLUMNS, _rk4_torque
from smctrack.engine.soa import _soa_block
from smctrack.kernel.jit import python_callable
from smctrack.kernel.layouts import BatchArrays, Held, StageDist, State

#: the fast functions, callable from Python (they are kernel pieces)
py_fexp, py_flog, py_fpow, py_fsincos = (
    python_callable(fastmath.fexp),
    python_callable(fastmath.flog),
    python_callable(fastmath.fpow),
    python_callable(fastmath.fsincos),
)

#: every test here compiles fast-math copies of the kernels (left out of make test-bounds)
pytestmark = pytest.mark.recompiles


def _batch(paper, n, final_time=1.0, label="tntsm"):
    base = paper.with_changes(final_time=final_time).setups([label])[0]
    rng = np.random.default_rng(5)
    return batch_arrays(
        [
            dataclasses.replace(
                base,
                uncertainty=st.Uncertainty(m_c=m, I_c=i),
                initial=(*base.initial[:2], base.initial[2] + dphi, *base.initial[3:]),
            )
            for m, i, dphi in zip(
                rng.uniform(0.8, 1.4, n),
                rng.uniform(0.8, 1.4, n),
                rng.uniform(-0.2, 0.2, n),
                strict=True,
            )
        ]
    )


def _rel(fast, exact):
    """Largest relative difference of each column (0 where both are equal, NaN included)."""
    same = (fast == exact) | (np.isnan(fast) & np.isnan(exact))
    d = np.abs(fast - exact) / np.maximum(np.abs(exact), np.finfo(float).tiny)
    return np.where(same, 0.0, d).max(axis=0)


@pytest.fixture(scope="module")
def thousand(paper):
    a = _batch(paper, 1000)
    return a, run_batch_arrays(a), run_batch_arrays(a, precision="fast")


def test_every_metric_of_a_1000_run_batch_is_within_1e10_of_exact(thousand):
    a, exact, fast = thousand
    assert (exact[:, BATCH_COLUMNS.index("status")] == 0).all()
    rel = _rel(fast, exact)
    assert rel.max() <= 1e-10, dict(zip(BATCH_COLUMNS, rel, strict=True))


def test_the_fast_path_is_not_the_exact_kernel(thousand):
    """Not silently the same code: the results differ (by rounding), and the kernel is another."""
    a, exact, fast = thousand
    assert not np.array_equal(fast, exact)
    assert fastmath.fast_variant(_soa_block) is not _soa_block


def test_simulate_batch_takes_precision(paper):
    runs = paper.with_changes(final_time=0.3).setups(["ntsm"]) * 3
    fast = st.simulate_batch(runs, precision="fast")
    exact = st.simulate_batch(runs)
    for f, e in zip(fast, exact, strict=True):
        assert f["status"] == e["status"]
        assert f["iae_u"] == pytest.approx(e["iae_u"], rel=1e-10)


@pytest.mark.parametrize("bad", ["quick", "FAST", None, 1])
def test_a_bad_precision_is_one_value_error_naming_it(paper, bad):
    a = _batch(paper, 2, final_time=0.01)
    with pytest.raises(ValueError, match=r"^precision: must be one of \('exact', 'fast'\)"):
        run_batch_arrays(a, precision=bad)


def test_fast_runs_the_soa_layout_only(paper):
    a = _batch(paper, 2, final_time=0.01)
    with pytest.raises(ValueError, match="^precision: 'fast' runs the 'soa' layout only"):
        run_batch_arrays(a, "per-run", precision="fast")


@pytest.mark.simd
def test_the_fast_kernel_is_vectorised(paper):
    """The fast variant's lane loops are packed double arithmetic too (8 wide on AVX-512).
    (Compiled afresh, uncached, so that its IR can be inspected.)"""
    a = _batch(paper, 2, final_time=0.01)
    k = fastmath._rebuilt(_soa_block, fastmath.fast_overrides("poly"), "inspect", cache=False)
    out = np.empty((2, len(BATCH_COLUMNS)))
    k(0, 2, BatchArrays.of(a), a["kind"], a["frame"], a["n_sub"], a["state_bound"], False, 0, out)
    ir = k.inspect_llvm(k.signatures[0])
    packed = re.findall(r"fmul [a-z ]*<(\d+) x double>", ir)
    assert len(packed) > 100, "the lane loops were not vectorised"
    assert max(int(w) for w in packed) >= 4
    assert "afn" in ir and "contract" in ir  # compiled with the fast-math flags
    assert "nnan" not in ir and "reassoc" not in ir
    assert _rel(out, run_batch_arrays(a)).max() <= 1e-10


def test_without_svml_the_svml_route_falls_back_to_poly(monkeypatch):
    monkeypatch.setattr(fastmath, "svml_symbols", lambda: {})
    assert not fastmath.svml_present()
    assert fastmath.resolve_route("svml") == "poly"
    assert fastmath.fast_variant(_soa_block, "svml") is fastmath.fast_variant(_soa_block, "poly")
    with pytest.raises(ValueError, match="^route: must be one of"):
        fastmath.resolve_route("avx")


@pytest.mark.skipif(not fastmath.svml_present(), reason="no SVML in this NumPy / no AVX-512F")
def test_the_svml_route_stays_within_1e10(paper):
    a = _batch(paper, 32)
    exact = run_batch_arrays(a)
    from smctrack.engine import soa

    out = np.empty_like(exact)
    orig = soa.fast_variant
    soa.fast_variant = lambda kernel: fastmath.fast_variant(kernel, "svml")
    try:
        soa.run_soa(a, out, precision="fast")
    finally:
        soa.fast_variant = orig
    assert _rel(out, exact).max() <= 1e-10
    assert not np.array_equal(out, exact)


@pytest.mark.simd
@pytest.mark.skipif(not fastmath.svml_present(), reason="no SVML in this NumPy / no AVX-512F")
def test_the_svml_route_calls_the_8_lane_routines(paper):
    k = fastmath._rebuilt(_soa_block, fastmath.fast_overrides("svml"), "inspect", cache=False)
    short = _batch(paper, 2, final_time=0.01)
    k(
        0,
        2,
        BatchArrays.of(short),
        short["kind"],
        short["frame"],
        short["n_sub"],
        short["state_bound"],
        False,
        0,
        np.empty((2, len(BATCH_COLUMNS))),
    )
    ir = k.inspect_llvm(k.signatures[0])
    assert re.search(r"call [a-z ]*<8 x double> @__svml_pow8\(", ir)
    assert re.search(r"call [a-z ]*<8 x double> @__svml_sin8\(", ir)


def _ulps(got, want):
    return np.abs(got - want) / np.spacing(np.abs(want))


def test_poly_functions_are_within_their_documented_accuracy():
    rng = np.random.default_rng(0)
    n = 20_000
    x = rng.uniform(-1000.0, 1000.0, n)
    sc = np.array([py_fsincos(v) for v in x])
    ulp_s = _ulps(sc[:, 0], np.sin(x))
    ulp_c = _ulps(sc[:, 1], np.cos(x))
    # near a zero of sin / cos the result is absolute-accurate: judge those against 1
    big_s, big_c = np.abs(np.sin(x)) > 1e-3, np.abs(np.cos(x)) > 1e-3
    assert ulp_s[big_s].max() <= 2 and ulp_c[big_c].max() <= 2
    assert np.abs(sc[:, 0] - np.sin(x)).max() <= 4e-16 * 1000
    e = rng.uniform(-700.0, 700.0, n)
    assert _ulps(np.array([py_fexp(v) for v in e]), np.exp(e)).max() <= 2
    lg = np.exp(rng.uniform(-700.0, 700.0, n))
    assert _ulps(np.array([py_flog(v) for v in lg]), np.log(lg)).max() <= 1
    b, p = rng.uniform(0.0, 10.0, n), rng.uniform(0.3, 1.5, n)
    got = np.array([py_fpow(u, v) for u, v in zip(b, p, strict=True)])
    np.testing.assert_allclose(got, b**p, rtol=1e-14)
    specials = [
        (py_fexp(1000.0), np.inf),
        (py_fexp(-1000.0), 0.0),
    ]
    specials += [
        (py_flog(0.0), -np.inf),
        (py_fpow(0.0, 0.5), 0.0),
    ]
    specials += [(py_fpow(3.0, 0.0), 1.0)]
    for got_v, want_v in specials:
        assert got_v == want_v
    assert np.isnan(py_flog(-1.0)) and np.isnan(py_fexp(np.nan))
    assert all(np.isnan(py_fsincos(v)[0]) for v in (np.nan, np.inf))


def test_fast_exp_and_pow_over_the_whole_double_range():
    """fexp (argument clamped, overflow/underflow by the scaling) and fpow (2^(a log2 x), the
    special cases at the end) against numpy on 10^5 points each, to the ends of the range."""
    rng = np.random.default_rng(1)
    n = 100_000
    e = np.concatenate([rng.uniform(-745.0, 709.7, n), rng.uniform(-1.0, 1.0, n // 10)])
    assert _ulps(np.array([py_fexp(v) for v in e]), np.exp(e)).max() <= 2
    edge = [709.78, 709.79, 710.0, 1e308, -745.1, -745.2, -746.0, -1e308, -np.inf, np.inf, 0.0]
    with np.errstate(over="ignore"):
        assert [py_fexp(v) for v in edge] == np.exp(edge).tolist()
    x, a = np.exp(rng.uniform(-700.0, 700.0, n)), rng.uniform(-1.0, 1.0, n)
    want = x**a
    got = np.array([py_fpow(u, v) for u, v in zip(x, a, strict=True)])
    bound = (np.abs(a * np.log(x)) + 1.0) * 2.0**-52
    assert (np.abs(got - want) / want <= 1.1 * bound).all()
    cases = [(0.0, 0.5), (0.0, -0.5), (0.0, 0.0), (3.0, 0.0), (np.inf, 0.5), (np.inf, -0.5)]
    cases += [(1e300, 2.0), (1e-300, 2.0), (2.0, 1024.0), (2.0, -1074.0), (2.0, -1075.0)]
    cases += [(2.0, 1023.5), (1e-300, 1.5), (7.0, 1.0), (1.0, 0.7)]
    with np.errstate(over="ignore", under="ignore", divide="ignore"):
        for u, v in cases:
            assert py_fpow(u, v) == pytest.approx(np.float64(u) ** v, rel=1e-15), (u, v)
    assert np.isnan(py_fpow(-1.0, 0.5)) and np.isnan(py_fpow(np.nan, 0.5))


def test_sweep_precision_field_reaches_the_kernel(paper):
    from smctrack.studies.sweep import SweepPlan, compute_chunk

    sc = paper.with_changes(final_time=0.5)
    toml = dump_scenario(sc.model_copy(update={"sweep": None})) + (
        '\n[sweep]\n[sweep.vary."uncertainty.m_c"]\ndist = "uniform"\nlow = 0.8\nhigh = 1.4\n'
    )
    exact = compute_chunk(SweepPlan(toml, 20, 0), range(20))
    fast = compute_chunk(
        SweepPlan(toml.replace("[sweep]\n", '[sweep]\nprecision = "fast"\n'), 20, 0), range(20)
    )
    assert [r["run"] for r in fast] == [r["run"] for r in exact]
    assert any(f["iae_u"] != e["iae_u"] for f, e in zip(fast, exact, strict=True))
    for f, e in zip(fast, exact, strict=True):
        assert f["iae_u"] == pytest.approx(e["iae_u"], rel=1e-10)


def test_tune_precision_field_reaches_the_kernel(paper):
    from smctrack.studies.tune import DrawSet

    sc = paper.with_changes(final_time=0.3)
    sc = sc.with_changes(
        sweep={"vary": {"uncertainty.m_c": {"dist": "uniform", "low": 0.8, "high": 1.4}}}
    )
    exact = DrawSet.build(sc, "tntsm", 4, 0)
    fast = DrawSet.build(sc.with_changes(tune={"precision": "fast"}), "tntsm", 4, 0)
    assert (exact.precision, fast.precision) == ("exact", "fast")
    e, f = exact.run(exact.base), fast.run(fast.base)
    assert not np.array_equal(e, f)
    assert _rel(f, e).max() <= 1e-10


@pytest.mark.parametrize("table", ["sweep", "tune"])
def test_a_bad_precision_field_is_one_error_line(paper, tmp_path, table):
    sc = paper.with_changes(final_time=0.2)
    text = dump_scenario(sc.model_copy(update={"sweep": None, "tune": None}))
    text += '\n[sweep]\nprecision = "quick"\n[sweep.vary."uncertainty.m_c"]\ndist = "uniform"\n'
    text += "low = 0.8\nhigh = 1.4\n"
    if table == "tune":
        text = text.replace('precision = "quick"\n', "") + '[tune]\nprecision = "quick"\n'
    f = tmp_path / "bad.toml"
    f.write_text(text)
    out = tmp_path / "o"
    args = ["sweep", str(f), "--runs", "4"] if table == "sweep" else ["tune", str(f)]
    if table == "tune":
        args += ["--controller", "tntsm", "--trials", "1"]
    res = CliRunner().invoke(main, [*args, "--out", str(out)])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith("error: ") and "bad.toml" in lines[0]
    assert f"{table}.precision" in lines[0] and "'exact'" in lines[0] and "'fast'" in lines[0]
    assert not out.exists()


def test_a_bad_precision_option_exits_2(paper, tmp_path):
    res = CliRunner().invoke(main, ["sweep", "paper", "--precision", "quick", "--out", "o"])
    assert res.exit_code == 2
    assert "--precision" in res.output and "'quick'" in res.output


class _PDParams(st.LawParams):
    """PD on the integrated velocity error (test only), the CTC law written anew."""

    kind: Literal["pd_fast"] = "pd_fast"
    kp: float = Field(100.0, gt=0, allow_inf_nan=False)
    kd: float = Field(20.0, gt=0, allow_inf_nan=False)

    def as_array(self) -> np.ndarray:
        return np.array([self.kp, self.kd])


@njit
def _pd_channel(g, t, h, eps1, eps2, s0, z):
    return eps2 + (g[0] / g[1]) * eps1, g[1] * eps2 + g[0] * eps1, z


def test_a_registered_law_runs_the_fast_path_too(paper):
    st.register_law(_PDParams, _pd_channel, title="PD (fast test)", equations="test law")
    try:
        base = paper.with_changes(final_time=0.5).setups(["tntsm"])[0]
        runs = [
            dataclasses.replace(base, controller=_PDParams(kp=k), uncertainty=st.Uncertainty(m_c=m))
            for k, m in zip((50.0, 100.0, 150.0), (0.9, 1.0, 1.2), strict=True)
        ]
        a = batch_arrays(runs)
        exact, fast = run_batch_arrays(a), run_batch_arrays(a, precision="fast")
        assert not np.array_equal(exact, fast)
        assert _rel(fast, exact).max() <= 1e-10
    finally:
        st.unregister_law("pd_fast")


def test_sweep_precision_option_runs_the_fast_kernel(tmp_path):
    import csv

    f = tmp_path / "short.toml"
    sc = st.builtin_scenario("paper").with_changes(final_time=0.3, name="short")
    f.write_text(dump_scenario(sc))
    rows = {}
    for p in ("exact", "fast"):
        out = tmp_path / p
        args = ["sweep", str(f), "--runs", "4", "--precision", p, "--no-figures"]
        res = CliRunner().invoke(main, [*args, "--out", str(out)])
        assert res.exit_code == 0, res.output
        with open(out / "runs.csv", newline="") as fh:
            rows[p] = list(csv.DictReader(fh))
        # the outputs say which kernel ran (summary.md only when it is not the default)
        assert json.loads((out / "summary.json").read_text())["precision"] == p
        assert json.loads((out / "sweep.json").read_text())["precision"] == p
        md = (out / "summary.md").read_text()
        assert ("Batch kernel precision: fast" in md) == (p == "fast")
    e, fa = rows["exact"], rows["fast"]
    assert [r["run"] for r in e] == [r["run"] for r in fa] and len(e) == 12
    iae = [(float(a["iae_u"]), float(b["iae_u"])) for a, b in zip(e, fa, strict=True)]
    assert any(x != y for x, y in iae)
    assert all(y == pytest.approx(x, rel=1e-10) for x, y in iae)


def test_the_default_precision_leaves_the_scenario_text_as_it_was():
    """Sweep fingerprints and tune identities hash the scenario text: "exact" (the default, and
    ``--precision exact``) must not change it, so earlier sweeps and studies still resume."""
    from smctrack.cli import _with_precision

    sc = st.builtin_scenario("paper")
    text = dump_scenario(sc)
    assert "precision" not in text
    for table in ("sweep", "tune"):
        assert dump_scenario(_with_precision(sc, table, "exact")) == dump_scenario(
            sc.with_changes(**{table: {}})
        )
        fast = dump_scenario(_with_precision(sc, table, "fast"))
        assert 'precision = "fast"' in fast


# --------------------------------------------------------------------------------------------
# the RK4 of one sincos (fastmath._rk4_torque_rot, soa._integrate_lanes_rot)


@njit(fastmath=set(fastmath.FLAGS))
def _rotations(s, c, d):
    out = np.empty((2, s.size))
    for i in range(s.size):
        out[0, i], out[1, i] = fastmath.frotate(s[i], c[i], d[i])
    return out


def test_the_rotation_by_a_small_angle_is_within_an_ulp_of_one():
    """frotate(sin phi, cos phi, d) against numpy's long-double sin and cos of phi + d, 10^5
    points with |d| <= _ROT_MAX (the tiny and zero steps included)."""
    rng = np.random.default_rng(2)
    n = 100_000
    phi = rng.uniform(-50.0, 50.0, n)
    m = fastmath._ROT_MAX
    d = np.concatenate([rng.uniform(-m, m, n - 1000), rng.uniform(-1e-6, 1e-6, 998), [0.0, m]])
    got = _rotations(np.sin(phi), np.cos(phi), d)
    angle = phi.astype(np.longdouble) + d.astype(np.longdouble)
    assert np.abs(got[0] - np.sin(angle)).max() <= 2.0**-52  # measured 0.51 ulp of 1
    assert np.abs(got[1] - np.cos(angle)).max() <= 2.0**-52


@njit
def _both_rk4(v, hs, truep):
    """(simulate._rk4_torque, fastmath._rk4_torque_rot) of the state and inputs ``v``
    (x, y, phi, u, w, fb, tb, then the three stage disturbances); compiled, so that neither
    needs a Python wrapper of its own."""
    X = State(v[0], v[1], v[2], v[3], v[4], 0.0, 0.0)
    held = Held(v[5], v[6], 0.0, 0.0)
    dist = StageDist((v[7], v[8]), (v[9], v[10]), (v[11], v[12]))
    want = _rk4_torque(X, held, hs, truep, dist)
    got, ok = fastmath._rk4_torque_rot(X, held, hs, truep, dist)
    return np.array(want), np.array(got), ok


def test_the_rotated_rk4_step_matches_the_one_of_four_sincos(paper):
    from smctrack.kernel.layouts import pack_robot

    truep = python_callable(pack_robot)(_batch(paper, 1, final_time=0.01)["truep"][0])
    rng = np.random.default_rng(3)
    scale = np.array([5.0, 5.0, 50.0, 2.0, 20.0, 30.0, 30.0] + [5.0] * 6)
    for _ in range(300):
        want, got, ok = _both_rk4(rng.uniform(-1.0, 1.0, 13) * scale, 1e-3, truep)
        assert ok
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)
    # angle steps beyond _ROT_MAX (a big step, a fast spin, a non-finite rate): not ok
    for hs, w in ((0.1, 5.0), (1e-3, 200.0), (1e-3, np.inf)):
        v = np.zeros(13)
        v[2], v[4] = 1.0, w
        assert not _both_rk4(v, hs, truep)[2], (hs, w)


def test_a_batch_of_big_angle_steps_takes_the_fallback_and_stays_within_1e10(paper):
    """Period 2 ms, initial spins up to 100 rad/s (three of the four runs diverge): the angle
    steps exceed _ROT_MAX, those lanes are integrated with four sincos.  Without the fallback
    (_ROT_MAX = inf) the same batch is off by 1e-3."""
    base = paper.with_changes(final_time=1.0).setups(["tntsm"])[0]
    runs = [
        dataclasses.replace(
            base,
            period=0.002,
            initial=(*base.initial[:4], w),
            uncertainty=st.Uncertainty(m_c=m),
        )
        for w, m in ((100.0, 1.0), (-100.0, 1.1), (50.0, 0.9), (0.0, 1.2))
    ]
    a = batch_arrays(runs)
    exact, fast = run_batch_arrays(a), run_batch_arrays(a, precision="fast")
    assert _rel(fast, exact).max() <= 1e-10  # measured 4e-12
    from smctrack.engine import soa

    no_fallback = fastmath._rebuilt(
        _soa_block, {**fastmath.fast_overrides("poly"), "_ROT_MAX": np.inf}, "nofb", cache=False
    )
    out = np.empty_like(exact)
    orig = soa.fast_variant
    soa.fast_variant = lambda kernel: no_fallback
    try:
        soa.run_soa(a, out, precision="fast")
    finally:
        soa.fast_variant = orig
    assert _rel(out, exact).max() > 1e-6

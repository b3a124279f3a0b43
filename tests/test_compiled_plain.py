"""The compiled kernels against the same source run as plain Python."""

import dataclasses
import math

import numpy as np
import pytest

from smctrack import CONTROLLERS, METRIC_KEYS, compute_metrics, simulate
from smctrack.model.actuation import MotorParams, NoiseParams

CASES = []
for name, spec in sorted(CONTROLLERS.items()):
    fields = spec.params.model_fields
    for sw in ("sign", "sat", "tanh") if "switching" in fields else (None,):
        CASES.append((name, sw))


@pytest.mark.parametrize("name,switching", CASES)
def test_compiled_equals_plain_python(paper, name, switching):
    spec = CONTROLLERS[name]
    kw = {"switching": switching, "boundary_layer": 0.5} if switching else {}
    base = paper.with_changes(final_time=0.3, control={"torque_limit": 200.0}).setups(["ntsm"])[0]
    setup = dataclasses.replace(base, controller=spec.params(**kw), label=name)
    a = simulate(setup)
    b = simulate(setup, backend="python")
    np.testing.assert_allclose(a.data, b.data, rtol=0, atol=1e-9)
    ma, mb = compute_metrics(a), compute_metrics(b)
    for k in METRIC_KEYS:
        assert ma[k] == pytest.approx(mb[k], rel=1e-9, abs=1e-300)


def test_plain_path_with_motor_and_noise(paper):
    base = paper.with_changes(final_time=0.1, control={"substeps": 4}).setups(["tntsm"])[0]
    setup = dataclasses.replace(
        base, motor=MotorParams(), noise=NoiseParams(pose_std=(1e-3, 1e-3, 1e-3), seed=4)
    )
    np.testing.assert_allclose(
        simulate(setup).data, simulate(setup, backend="python").data, rtol=0, atol=1e-9
    )


def test_user_supplied_python_law(paper):
    """A Python law equal to the built-in linear SMC reproduces it; a different one does not."""
    from smctrack import LinearSMCParams

    def my_lsmc(kind, g, t, h, eps1, eps2, s0, z):
        c, eta, kappa, phi = 5.0, 10.0, 2.0, 0.05
        s = eps2 + c * eps1
        return s, c * eps2 + eta * s + kappa * min(1.0, max(-1.0, s / phi)), z

    def lazy(kind, g, t, h, eps1, eps2, s0, z):
        return eps2, 0.5 * eps2, z

    base = paper.with_changes(final_time=0.5).setups(["ntsm"])[0]
    setup = dataclasses.replace(base, controller=LinearSMCParams())
    ref = simulate(setup)
    mine = simulate(setup, channel_law=my_lsmc, backend="python")
    np.testing.assert_allclose(mine.data, ref.data, rtol=0, atol=1e-12)
    other = simulate(setup, channel_law=lazy, backend="python")
    assert np.max(np.abs(other.eps2 - ref.eps2)) > 1e-3
    assert math.isfinite(compute_metrics(other)["iae_u"])


def test_backend_name_is_checked(paper):
    with pytest.raises(ValueError, match="backend"):
        simulate(paper.setups(["ntsm"])[0], backend="gpu")

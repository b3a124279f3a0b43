"""The realism pack (issue 26) on the MuJoCo plant: wheel friction on the hinges (MuJoCo's
``frictionloss`` and ``damping``), and the sensing / actuation chain through the same pieces as
the reduced plant (engine/chain.py), in the compiled loop and the Python loop alike."""

import numpy as np
import pytest

import smctrack as st
from smctrack.engine import simulate_mujoco as pm

mujoco = pytest.importorskip("mujoco")

MJ = st.PlantParams(kind="mujoco")


def test_the_model_without_friction_is_todays():
    r = st.RobotParams()
    assert pm.mjcf(r, MJ, 0.0, 0.0) == pm.mjcf(r, MJ)
    assert "frictionloss" not in pm.mjcf(r, MJ) and "damping" not in pm.mjcf(r, MJ)
    model = pm.build_model(r, MJ, coulomb=0.3, viscous=0.2)
    for side in ("r", "l"):
        j = model.joint(f"hinge_{side}")
        assert model.dof_frictionloss[j.dofadr[0]] == 0.3
        assert model.dof_damping[j.dofadr[0]] == 0.2


@pytest.mark.parametrize("coulomb, viscous", [(0.4, 0.5), (0.4, 0.0), (0.0, 0.5)])
def test_wheel_friction_on_the_hinges_is_coulomb_plus_viscous(coulomb, viscous):
    """Both wheels driven by 1 N m, rolling straight: mbar u' = 2 (tau - coulomb - viscous u /
    r) / r, so the speed tends to r (tau - coulomb) / viscous with the time constant
    mbar r^2 / (2 viscous), or without viscous friction accelerates at 2 (tau - coulomb) /
    (r mbar)."""
    rb = st.RobotParams()
    t = np.arange(4001) * 1e-3
    tau = np.ones((t.size - 1, 2))
    mj, slip = pm.open_loop(rb, MJ, (0.0, 0.0, 0.0, 0.0, 0.0), tau, t, coulomb, viscous)
    u = mj[:, 3]
    if viscous:
        T = rb.mbar * rb.r**2 / (2 * viscous)
        u_inf = rb.r * (1.0 - coulomb) / viscous
        exact = u_inf * (1.0 - np.exp(-t / T))
        # the dry friction's soft constraint lets the wheels start before it holds (1 % of the
        # final speed, measured), the soft contacts and the implicit damping less
        assert np.abs(u - exact).max() < (1.5e-2 if coulomb else 1e-3) * u_inf
        assert u[-1] == pytest.approx(exact[-1], rel=1e-4)
    else:
        acc = 2 * (1.0 - coulomb) / (rb.r * rb.mbar)
        slope = np.polyfit(t[1000:], u[1000:], 1)[0]
        assert slope == pytest.approx(acc, rel=1e-4)
    assert np.abs(mj[:, 4]).max() < 1e-9 and np.abs(slip).max() < 1e-3


import numpy as np

from smctrack import (
    Disturbance,
    KinematicGains,
    Pulse,
    RobotParams,
    Setup,
    Uncertainty,
)

PAPER_UNCERTAINTY = Uncertainty(m_c=1.2, m_w=1.2, I_c=1.2, I_w=1.2, I_m=1.2)
PAPER_PULSES = Disturbance(pulses=(Pulse(start=9, width=2, channel="u", amplitude=10),
                                   Pulse(start=16, width=2, channel="w", amplitude=10)))


def ideal_setup(controller, **kw):
    """Nominal plant, no disturbance, starting on the reference with the reference velocity."""
    from smctrack import Sinusoid, reference_robot

    t = np.array([0.0, 1e-3])
    ref = reference_robot(Sinusoid(), t, d=RobotParams().d)
    x0 = (*ref.data[0, :3], ref.data[0, 3], ref.data[0, 4])
    base = dict(controller=controller, initial=x0,
                kinematic=KinematicGains(dhat0=RobotParams().d), final_time=5.0)
    base.update(kw)
    return Setup(**base)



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
PAPER_PULSES = Disturbance(
    pulses=(
        Pulse(start=9, width=2, channel="u", amplitude=10),
        Pulse(start=16, width=2, channel="w", amplitude=10),
    )
)


def ideal_setup(controller, reference=None, **kw):
    """Nominal plant, no disturbance, starting on the reference with the reference velocity."""
    from smctrack import Sinusoid, reference_robot

    reference = Sinusoid() if reference is None else reference
    t = np.array([0.0, 1e-3])
    ref = reference_robot(reference, t, d=RobotParams().d)
    x0 = (*ref.data[0, :3], ref.data[0, 3], ref.data[0, 4])
    base = dict(
        controller=controller,
        initial=x0,
        reference=reference,
        kinematic=KinematicGains(dhat0=RobotParams().d),
        final_time=5.0,
    )
    base.update(kw)
    return Setup(**base)


#: a CSV path (t, x, y) for the tests: a gentle S through 7 points over 12 s
CSV_TEXT = (
    "# test path\nt,x,y\n"
    + "\n".join(
        f"{t:g},{0.3 + 0.2 * t:.6f},{0.5 + 0.3 * np.sin(0.4 * t):.6f}" for t in range(0, 13, 2)
    )
    + "\n"
)


def example_trajectories(tmp_path) -> dict:
    """One instance of every registered trajectory kind, each defined on at least [0, 12] s."""
    from smctrack.model.reference import Circle, CsvPath, FigureEight, Line, Sinusoid, Waypoints

    f = tmp_path / "path.csv"
    f.write_text(CSV_TEXT)
    return {
        "sinusoid": Sinusoid(),
        "line": Line(heading=0.7, speed=0.25),
        "circle": Circle(radius=1.2, speed=0.2, direction="cw"),
        "figure_eight": FigureEight(),
        "waypoints": Waypoints(
            points=((0, 0.3, 0.5), (4, 1.1, 0.9), (8, 1.9, 0.6), (12, 2.6, 1.1))
        ),
        "csv": CsvPath(file=str(f)),
    }

"""smctrack: robust path tracking of wheeled mobile robots with sliding-mode control.

The public API: parameters (:class:`RobotParams`, :class:`Uncertainty`, :class:`KinematicGains`,
the dynamic-law parameters), the plant :func:`plant_derivative`, references, the simulator
(:class:`Setup`, :func:`simulate`), the :class:`Result`, metrics, claims and scenarios.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("smctrack")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

from . import jitcache  # noqa: F401  (first: registers the kernel cache before any @njit)
from .api import CompareResult, SweepResult, TuneResult, compare, sweep, tune
from .control.controller import TrackingController
from .control.kinematic import KinematicGains, kinematic_law
from .control.registry import ControllerSpec, register_law, unregister_law
from .control.smc import (
    CONTROLLERS,
    CTCParams,
    KinematicOnlyParams,
    LawParams,
    LinearSMCParams,
    NFTSMParams,
    NTSMParams,
    SuperTwistingParams,
    TNTSMParams,
)
from .engine.batch import simulate_batch
from .metrics import METRIC_KEYS, compute_metrics
from .model.actuation import MotorParams, NoiseParams
from .model.disturbance import Disturbance, Pulse
from .model.plant import PlantParams
from .model.reference import (
    TRAJECTORIES,
    Circle,
    CsvPath,
    FigureEight,
    FunctionCurve,
    Line,
    ReferenceSamples,
    Sinusoid,
    Waypoints,
    reference_robot,
)
from .model.robot import RobotParams, Uncertainty, kinetic_energy, plant_derivative
from .result import Result
from .simulate import Setup, rk4_plant, simulate, time_grid
from .studies.claims import evaluate_claims
from .studies.reproduce import builtin_scenario, check_reproducible, reproduce, run_scenario
from .studies.scenario import (
    Scenario,
    ScenarioError,
    dump_scenario,
    load_scenario,
    loads_scenario,
    register_trajectory,
    unregister_trajectory,
)

__all__ = [
    "__version__",
    "CONTROLLERS",
    "TRAJECTORIES",
    "METRIC_KEYS",
    "RobotParams",
    "Uncertainty",
    "KinematicGains",
    "LawParams",
    "NTSMParams",
    "NFTSMParams",
    "TNTSMParams",
    "CTCParams",
    "LinearSMCParams",
    "SuperTwistingParams",
    "KinematicOnlyParams",
    "ControllerSpec",
    "register_law",
    "unregister_law",
    "MotorParams",
    "NoiseParams",
    "PlantParams",
    "Disturbance",
    "Pulse",
    "Sinusoid",
    "Line",
    "Circle",
    "FigureEight",
    "Waypoints",
    "CsvPath",
    "FunctionCurve",
    "register_trajectory",
    "unregister_trajectory",
    "ReferenceSamples",
    "plant_derivative",
    "kinetic_energy",
    "reference_robot",
    "kinematic_law",
    "rk4_plant",
    "TrackingController",
    "Setup",
    "simulate",
    "simulate_batch",
    "time_grid",
    "Result",
    "compute_metrics",
    "evaluate_claims",
    "Scenario",
    "ScenarioError",
    "load_scenario",
    "loads_scenario",
    "dump_scenario",
    "builtin_scenario",
    "run_scenario",
    "reproduce",
    "check_reproducible",
    "compare",
    "sweep",
    "tune",
    "TuneResult",
    "CompareResult",
    "SweepResult",
]

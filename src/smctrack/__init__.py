"""smctrack: robust path tracking of wheeled mobile robots with sliding-mode control.

The public API: parameters (:class:`RobotParams`, :class:`Uncertainty`, :class:`KinematicGains`,
the dynamic-law parameters), the plant :func:`plant_derivative`, references, the simulator
(:class:`Setup`, :func:`simulate`), the :class:`Result`, metrics, claims and scenarios.
"""

from __future__ import annotations

import importlib

TYPE_CHECKING = False  # (typing.TYPE_CHECKING without importing typing: start-up time)

#: where each public name lives (module relative to the package: names); ``import smctrack``
#: imports none of them, each is imported on first use (PEP 562), so that the command line's
#: ``--version``, ``--help``, ``scenarios`` and ``show`` start without numba
_EXPORTS: dict[str, tuple[str, ...]] = {
    "api": (
        "identify",
        "excite",
        "CompareResult",
        "SweepResult",
        "TuneResult",
        "compare",
        "sweep",
        "tune",
        "validate",
    ),
    "control.controller": ("TrackingController",),
    "control.kinematic": (
        "KinematicGains",
        "kinematic_law",
    ),
    "control.registry": (
        "ControllerSpec",
        "LawParams",
        "register_law",
        "unregister_law",
    ),
    "control.smc": (
        "CONTROLLERS",
        "CTCParams",
        "KinematicOnlyParams",
        "LinearSMCParams",
        "NFTSMParams",
        "NTSMParams",
        "SuperTwistingParams",
        "TNTSMParams",
    ),
    "engine.batch": ("simulate_batch",),
    "engine.metrics": (
        "METRIC_KEYS",
        "compute_metrics",
    ),
    "model.actuation": (
        "MotorParams",
        "NoiseParams",
    ),
    "model.disturbance": (
        "Disturbance",
        "Pulse",
    ),
    "model.plant": ("PlantParams",),
    "model.realism": (
        "ActuationParams",
        "SensingParams",
    ),
    "model.reference": (
        "TRAJECTORIES",
        "Circle",
        "CsvPath",
        "FigureEight",
        "FunctionCurve",
        "Line",
        "ReferenceSamples",
        "Sinusoid",
        "Waypoints",
        "reference_robot",
    ),
    "model.robot": (
        "RobotParams",
        "Uncertainty",
        "kinetic_energy",
        "plant_derivative",
    ),
    "engine.result": ("Result",),
    "engine.simulate": (
        "Setup",
        "rk4_plant",
        "simulate",
        "time_grid",
    ),
    "studies.claims": ("evaluate_claims",),
    "studies.reproduce": (
        "builtin_scenario",
        "check_reproducible",
        "reproduce",
        "run_scenario",
    ),
    "studies.scenario": (
        "Scenario",
        "ScenarioError",
        "dump_scenario",
        "load_scenario",
        "loads_scenario",
        "register_trajectory",
        "unregister_trajectory",
    ),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

if TYPE_CHECKING:  # what the names are, for type checkers and editors
    from typing import Any

    __version__: str
    from .api import (
        CompareResult,
        SweepResult,
        TuneResult,
        compare,
        excite,
        identify,
        sweep,
        tune,
        validate,
    )
    from .control.controller import TrackingController
    from .control.kinematic import KinematicGains, kinematic_law
    from .control.registry import ControllerSpec, LawParams, register_law, unregister_law
    from .control.smc import (
        CONTROLLERS,
        CTCParams,
        KinematicOnlyParams,
        LinearSMCParams,
        NFTSMParams,
        NTSMParams,
        SuperTwistingParams,
        TNTSMParams,
    )
    from .engine.batch import simulate_batch
    from .engine.metrics import METRIC_KEYS, compute_metrics
    from .engine.result import Result
    from .engine.simulate import Setup, rk4_plant, simulate, time_grid
    from .model.actuation import MotorParams, NoiseParams
    from .model.disturbance import Disturbance, Pulse
    from .model.plant import PlantParams
    from .model.realism import ActuationParams, SensingParams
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
    "SensingParams",
    "ActuationParams",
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
    "identify",
    "excite",
    "validate",
    "TuneResult",
    "CompareResult",
    "SweepResult",
]


def _is_submodule(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(f"{__name__}.{name}") is not None


def __getattr__(name: str) -> Any:
    """The public name ``name``, imported from its module on first use; a subpackage or
    module of the package (``smctrack.kernel.jitcache``) is imported as ``import smctrack.X``
    would."""
    if name == "__version__":
        from ._version import version

        value: Any = version()
    elif name in _MODULE_OF:
        value = getattr(importlib.import_module("." + _MODULE_OF[name], __name__), name)
    elif not name.startswith("__") and _is_submodule(name):
        return importlib.import_module("." + name, __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The public names and the module's own dunders (not the helpers of this module)."""
    return sorted({n for n in globals() if n.startswith("__")} | set(__all__))

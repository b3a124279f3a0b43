"""Registered learning tasks: short randomised episodes of the paper's study with an agent
slower than the control loop, normalised actions and bounded observations (docs/gym.md,
"Tasks").

Each task is a scenario (the built-in one with its episode shortened to :data:`EPISODE_S`, the
pulses drawn inside it and the initial pose drawn around the paper's) and the environment's
arguments: the agent acts every :data:`AGENT_PERIOD` control periods (10 ms; the law and the
plant keep 1 kHz, the action is held), the action box is [-1, 1] times ``action_scale`` N m,
the observations are normalised (``normalize_obs``).  ``gymnasium.make(id)`` and
``gymnasium.make_vec(id, num_envs, vectorization_mode="vector_entry_point")`` make them;
keyword arguments override the task's.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

__all__ = [
    "TASKS",
    "Task",
    "task_scenario",
    "make_env",
    "make_vec_env",
    "EPISODE_S",
    "AGENT_PERIOD",
]

#: the episode [s] of every task
EPISODE_S = 6.0
#: control periods per agent step (1 ms each: the agent acts at 100 Hz)
AGENT_PERIOD = 10

#: what each task draws per episode, on top of the scenario's own [sweep.vary] (uncertainty,
#: pulse amplitudes, initial heading): both pulses start inside the episode, the start is off
#: the paper's by up to 0.1 m in x and y
_VARY = {
    "disturbance.pulses.0.start": {"dist": "uniform", "low": 0.5, "high": 4.0},
    "disturbance.pulses.1.start": {"dist": "uniform", "low": 0.5, "high": 4.0},
    "initial.x": {"dist": "uniform", "low": -0.1, "high": 0.1},
    "initial.y": {"dist": "uniform", "low": -0.1, "high": 0.1},
}


@dataclass(frozen=True)
class Task:
    """A registered task: its id, the built-in scenario it shortens and the environment's
    arguments."""

    id: str
    scenario: str
    kwargs: tuple[tuple[str, Any], ...]
    doc: str

    def env_kwargs(self) -> dict[str, Any]:
        return {"scenario": task_scenario(self.scenario), **dict(self.kwargs)}


_COMMON = (("agent_period", AGENT_PERIOD), ("normalize_obs", True))

TASKS = {
    t.id: t
    for t in (
        Task(
            "smctrack/PaperResidual-v0",
            "paper",
            (("action", "residual"), ("controller", "tntsm"), ("action_scale", 5.0), *_COMMON),
            "a residual of +-5 N m on T-NTSM's torques, the paper's robot and pulses",
        ),
        Task(
            "smctrack/PaperTorque-v0",
            "paper",
            (("action", "torque"), ("controller", "tntsm"), ("action_scale", 50.0), *_COMMON),
            "the wheel torques themselves (+-50 N m), the paper's robot and pulses",
        ),
        Task(
            "smctrack/RealisticResidual-v0",
            "realistic",
            (("action", "residual"), ("controller", "tntsm"), ("action_scale", 5.0), *_COMMON),
            "a residual of +-5 N m on T-NTSM's commands, DC motors, 30 N m limits, noise",
        ),
    )
}


@cache
def task_scenario(name: str):
    """The built-in scenario ``name`` with the episode of a task (:data:`EPISODE_S`) and its
    draws (:data:`_VARY`)."""
    from ..studies.reproduce import builtin_scenario
    from ..studies.scenario import Scenario

    data = builtin_scenario(name).model_dump(mode="json", exclude_none=True)
    data["final_time"] = EPISODE_S
    data["sweep"]["vary"].update(_VARY)
    return Scenario.model_validate(data)


def _kwargs(task: str, overrides: dict) -> dict:
    if task not in TASKS:
        raise ValueError(f"task: unknown {task!r} (known: {', '.join(TASKS)})")
    return {**TASKS[task].env_kwargs(), **overrides}


def make_env(task: str, **kwargs):
    """The single env of ``task`` (``kwargs`` override its arguments)."""
    from .tracking import PathTrackingEnv

    return PathTrackingEnv(**_kwargs(task, kwargs))


def make_vec_env(task: str, num_envs: int = 1, max_episode_steps: int | None = None, **kwargs):
    """The vector env of ``task`` with ``num_envs`` robots (``max_episode_steps``, which
    ``gymnasium.make_vec`` passes from the spec, must be the task's: the episode is the
    scenario's time grid)."""
    from .vector import PathTrackingVectorEnv

    venv = PathTrackingVectorEnv(num_envs=num_envs, **_kwargs(task, kwargs))
    steps = venv.config.max_episode_steps
    if max_episode_steps is not None and max_episode_steps != steps:
        raise ValueError(
            f"max_episode_steps: the episodes of {task} are {steps} steps (final_time / "
            f"(agent_period x control.period)); change final_time instead, got "
            f"{max_episode_steps!r}"
        )
    return venv

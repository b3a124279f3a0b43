"""Gymnasium environments of smctrack (the ``gym`` extra: ``pip install 'smctrack[gym]'``).

``import smctrack.envs`` registers ``smctrack/PathTracking-v0`` and the learning tasks of
:mod:`smctrack.envs.tasks` (:func:`register_envs`).
Gymnasium >= 1.0 loads no plugins: ``gymnasium.make("smctrack.envs:smctrack/PathTracking-v0")``
imports this module itself.  See docs/gym.md.
"""

from __future__ import annotations

try:
    import gymnasium
except ImportError:  # pragma: no cover - exercised by a subprocess test
    raise ImportError("smctrack.envs needs gymnasium: pip install 'smctrack[gym]'") from None

from ._kernel import ACTION_MODES, OBS_NAMES
from .tasks import AGENT_PERIOD, EPISODE_S, TASKS
from .tracking import DEFAULT_TORQUE_BOUND, OBS_CLIP, OBS_SCALES, EnvConfig, PathTrackingEnv
from .vector import MAX_RESET_S, MAX_SAMPLE_BYTES, PathTrackingVectorEnv

__all__ = [
    "ENV_ID",
    "ACTION_MODES",
    "OBS_NAMES",
    "DEFAULT_TORQUE_BOUND",
    "OBS_SCALES",
    "OBS_CLIP",
    "TASKS",
    "MAX_SAMPLE_BYTES",
    "MAX_RESET_S",
    "EnvConfig",
    "PathTrackingEnv",
    "PathTrackingVectorEnv",
    "register_envs",
]

ENV_ID = "smctrack/PathTracking-v0"


def register_envs() -> None:
    """Register ``smctrack/PathTracking-v0`` and the tasks of :data:`TASKS` (single and
    vector entry points, each task with its ``max_episode_steps``) with Gymnasium; calling it
    again does nothing."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="smctrack.envs.tracking:PathTrackingEnv",
            vector_entry_point="smctrack.envs.vector:PathTrackingVectorEnv",
        )
    for task in TASKS:
        if task not in gymnasium.registry:
            gymnasium.register(
                id=task,
                entry_point="smctrack.envs.tasks:make_env",
                vector_entry_point="smctrack.envs.tasks:make_vec_env",
                kwargs={"task": task},
                max_episode_steps=-(-round(EPISODE_S * 1000) // AGENT_PERIOD),
            )


register_envs()

"""The simulation engine: the closed loops on the reduced plant (:mod:`.simulate`) and on
MuJoCo (:mod:`.simulate_mujoco`), batches (:mod:`.batch`) and the structure-of-arrays kernel
(:mod:`.soa`) with its fast-math variants (:mod:`.fastmath`), the :class:`~.result.Result` and
its metrics (:mod:`.metrics`), memory budgets (:mod:`.memory`) and phase timing
(:mod:`.profiling`).
"""

from .. import kernel  # noqa: F401  (first: the kernel cache, before any @njit is defined)

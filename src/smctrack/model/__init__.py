"""The plant: robot parameters and dynamics (:mod:`.robot`), motors and measurement noise
(:mod:`.actuation`), disturbances (:mod:`.disturbance`) and reference paths (:mod:`.reference`).

The public names are exported from ``smctrack`` itself.
"""

from .. import kernel  # noqa: F401  (first: the kernel cache, before any @njit is defined)

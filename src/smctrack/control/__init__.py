"""The controllers: the adaptive kinematic law (:mod:`.kinematic`), the dynamic laws and their
registry (:mod:`.smc`) and the compiled controller step (:mod:`.controller`).

The public names are exported from ``smctrack`` itself.
"""

from .. import kernel  # noqa: F401  (first: the kernel cache, before any @njit is defined)

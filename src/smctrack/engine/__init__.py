"""The simulation engine below :func:`smctrack.simulate`: branch-free vector math
(:mod:`.vmath`), the plain-Python path (:mod:`.purepy`), batches (:mod:`.batch`) and the
structure-of-arrays kernel (:mod:`.soa`), array-shape checks at kernel entries (:mod:`.shapes`).
"""

from .. import jitcache  # noqa: F401  (first: the kernel cache, before any @njit is defined)

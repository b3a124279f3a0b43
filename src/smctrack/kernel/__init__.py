"""The ground floor under the plant and the laws: numba's decorators and compiled pieces
(:mod:`.jit`), named layouts (:mod:`.layouts`), shape checks at kernel entries (:mod:`.shapes`),
tuple helpers (:mod:`.tuples`), branch-free vector math (:mod:`.vmath`), the plain-Python path
(:mod:`.purepy`), relinking of registered laws (:mod:`.relink`) and the kernel cache
(:mod:`.jitcache`).  Nothing here imports the rest of smctrack.
"""

from . import jitcache  # noqa: F401  (first: the kernel cache, before any @njit is defined)

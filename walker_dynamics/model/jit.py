"""The one switch between compiled and interpreted kernels.

Every float kernel of the model (terms, loads, contact rules, the KKT solve, the integrator) is plain
Python decorated with :func:`kernel`. With numba installed they are compiled by ``numba.njit``
(``cache=True``: compiled once, then loaded from numba's cache: next to the sources when that is
writable, else in the per-user cache directory, or ``NUMBA_CACHE_DIR``); with
``NUMBA_DISABLE_JIT=1`` (or without numba) the very same functions run interpreted, which is the
reference the tests compare the compiled kernels with.
"""
from __future__ import annotations

try:
    import numba
except ImportError:  # pragma: no cover - numba is a runtime dependency; this keeps the reference runnable
    numba = None

COMPILED = numba is not None and not numba.config.DISABLE_JIT
"""True when the kernels run as machine code (numba present and NUMBA_DISABLE_JIT unset)."""


def kernel(function):
    """Compile ``function`` with numba (nopython, cached, GIL released), or return it unchanged."""
    if numba is None:
        return function
    # error_model='numpy': a float division by zero gives ±inf/NaN (caught as a non-finite result)
    # instead of a branch per division; every division of the kernels has a guarded denominator.
    return numba.njit(cache=True, nogil=True, error_model='numpy')(function)

"""numba kernels; the only subpackage that imports numba.

Every kernel here is private: call the validating public functions elsewhere in fabplace.
Each kernel is written as a plain Python function and compiled with :func:`jit`, so the
same source gives a serial and, where useful, a ``parallel=True`` variant.
"""
import numba

def jit(fn=None, *, parallel=False, cache=False):
    """Compile ``fn`` with ``nopython=True, nogil=True``."""
    def wrap(f):
        return numba.njit(f, nogil=True, parallel=parallel, cache=cache, fastmath=False)
    return wrap(fn) if fn is not None else wrap

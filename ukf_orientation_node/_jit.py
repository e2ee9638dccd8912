"""``njit`` and ``prange``: numba's compiler when available, else the identity (plain numpy, same code).

Set ``NUMBA_DISABLE_JIT=1`` to run the kernels uncompiled (slow, for debugging and for the
benchmark's numpy figure).
"""
from __future__ import annotations

try:
    from numba import njit as _numba_njit
    from numba import prange
except ImportError:  # pragma: no cover - numba is a declared dependency
    _numba_njit = None
    prange = range


def njit(*args, **kwargs):
    """``numba.njit`` with the given options, or a no-op decorator without numba."""
    if _numba_njit is not None:
        return _numba_njit(*args, **kwargs)
    if len(args) == 1 and callable(args[0]) and not kwargs:
        return args[0]
    return lambda fn: fn

"""``njit``: numba's compiler when available, else the identity (plain numpy, same code).

Set ``NUMBA_DISABLE_JIT=1`` to run the kernels uncompiled (slow, for debugging and for the
benchmark's numpy figure).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

try:
    from numba import njit as _numba_njit
except ImportError:  # pragma: no cover - numba is a declared dependency
    _numba_njit = None  # type: ignore[assignment]


def njit(*args: Any, **kwargs: Any) -> Any:
    """``numba.njit`` with the given options, or a no-op decorator without numba."""
    if _numba_njit is not None:
        return _numba_njit(*args, **kwargs)
    if len(args) == 1 and callable(args[0]) and not kwargs:
        return args[0]

    def identity(fn: Callable[..., Any]) -> Callable[..., Any]:
        return fn
    return identity

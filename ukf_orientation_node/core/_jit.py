"""``njit``: numba's compiler when available, else the identity (plain numpy, same code).

Set ``NUMBA_DISABLE_JIT=1`` to run the kernels uncompiled (slow, for debugging and for the
benchmark's numpy figure). Cached kernels (``cache=True``) use :class:`RepairingCache`: a damaged
cache file is recompiled, never an ``UnpicklingError`` at start-up.
"""
from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any

try:
    from numba import njit as _numba_njit
except ImportError:  # pragma: no cover - numba is a declared dependency
    _numba_njit = None  # type: ignore[assignment]


@functools.cache
def _repairing_cache() -> type:
    from numba.core.caching import FunctionCache

    class RepairingCache(FunctionCache):
        """numba's on-disk function cache, except that an entry that cannot be loaded (a truncated
        or corrupt ``.nbi``/``.nbc`` file: a full disk, a write cut off, bit rot) is a cache miss:
        its index file is removed, one line on stderr names it, and numba compiles the function
        again and re-caches it."""

        def load_overload(self, sig, target_context):
            try:
                return super().load_overload(sig, target_context)
            except Exception as exc:  # noqa: BLE001 - numba and pickle raise assorted types on damaged files
                index = getattr(self._cache_file, "_index_path", "?")
                try:
                    import os
                    os.unlink(index)
                    done = "removed its index; compiling it again"
                except OSError as os_exc:
                    done = f"could not remove it ({os_exc.strerror}); compiling it in memory"
                print(f"ukf_orientation: damaged kernel cache entry {index} ({type(exc).__name__}: "
                      f"{' '.join(str(exc).split())[:120]}): {done}", file=sys.stderr, flush=True)
                return None

    return RepairingCache


def njit(*args: Any, **kwargs: Any) -> Any:
    """``numba.njit`` with the given options, or a no-op decorator without numba."""
    if len(args) == 1 and callable(args[0]) and not kwargs:
        return njit()(args[0])
    if _numba_njit is None:
        def identity(fn: Callable[..., Any]) -> Callable[..., Any]:
            return fn
        return identity
    decorate = _numba_njit(*args, **kwargs)

    def compiled(fn: Callable[..., Any]) -> Any:
        dispatcher = decorate(fn)
        if kwargs.get("cache") and hasattr(dispatcher, "_cache"):
            dispatcher._cache = _repairing_cache()(dispatcher.py_func)
        return dispatcher
    return compiled

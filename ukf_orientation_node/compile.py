"""``ukf_compile``: compile the filter's numba kernels into numba's on-disk cache, once per machine.

``make install`` runs it (so ``make demo``, ``make test`` and every node start find the kernels
compiled); on a colcon install run it once after ``colcon build``::

    ros2 run ukf_orientation ukf_compile

The cache sits next to ``kernels.py`` (``__pycache__``) where that folder is writable, else in the
user's cache folder (numba's rule: ``~/.cache/numba/...``, or ``NUMBA_CACHE_DIR`` if set), so a
read-only install space works too. numba keys each entry on the source file's modification time
and size and on the CPU, so an edited ``kernels.py`` (every kernel lives there) is compiled afresh,
never served stale.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from collections.abc import Sequence

from ukf_orientation_node import kernels

#: Rough cold compile time on the 2-core development machine, s (``benchmarks/startup.py``).
TYPICAL_COMPILE_SECONDS = 20


def _cached(dispatcher) -> bool:
    try:
        return bool(dispatcher._cache._cache_file._load_index())      # empty when missing or stale (file changed)
    except Exception:  # noqa: BLE001 - private numba API; unknown means "not known to be cached"
        return False


def kernels_cached(batch: bool = True) -> bool:
    """True when numba's cache holds the filter step (and, with ``batch``, the whole-log loop) for
    this version of ``kernels.py``: loading then takes about a second instead of compiling."""
    return _cached(kernels._step) and (not batch or _cached(kernels._run_log))


def cache_dir() -> Path:
    """Where numba keeps this machine's compiled kernels."""
    try:
        return Path(kernels._step._cache._cache_path)
    except AttributeError:  # numba disabled (NUMBA_DISABLE_JIT=1) or missing
        return Path(kernels.__file__).parent / "__pycache__"


def compile_kernels(batch: bool = True) -> float:
    """Compile (or load) every kernel signature; returns the seconds it took."""
    from ukf_orientation_node.ukf import warm_up
    started = time.perf_counter()
    warm_up(batch=batch)
    return time.perf_counter() - started


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``ukf_compile``."""
    parser = argparse.ArgumentParser(prog="ukf_compile", description=__doc__.split("\n")[0])
    parser.parse_args(argv)
    if kernels_cached():
        print(f"ukf_compile: filter kernels already compiled for this machine ({cache_dir()}); "
              f"loaded in {compile_kernels():.1f} s", flush=True)
        return 0
    print(f"ukf_compile: compiling the filter kernels into {cache_dir()} (once per machine and code "
          f"version; about {TYPICAL_COMPILE_SECONDS} s on 2 cores) ...", flush=True)
    seconds = compile_kernels()
    print(f"ukf_compile: compiled in {seconds:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

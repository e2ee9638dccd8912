"""``ukf_compile``: compile the filter's numba kernels into numba's on-disk cache, once per machine.

``make install`` runs it (so ``make demo``, ``make test`` and every node start find the kernels
compiled); on a colcon install run it once after ``colcon build``::

    ros2 run ukf_orientation ukf_compile

The cache sits next to ``kernels.py`` (``__pycache__``) where that folder is writable, else in the
user's cache folder (numba's rule: ``~/.cache/numba/...``, or ``NUMBA_CACHE_DIR`` if set), so a
read-only install space works too. numba keys each entry on the source file's modification time
and size and on the CPU, so an edited ``kernels.py`` (every kernel lives there) is compiled afresh,
never served stale.

Two processes share the work (``jobs=2``): while this one compiles the filter loop
(``kernels.run_log``), a helper process compiles ``kernels.separately_compiled()`` alone, in the signatures
the loop calls them with, into the same cache; the loop, reaching those calls, loads them from
there instead of compiling them itself (numba checks the cache for every function it compiles).
If the helper is late or fails, the loop compiles them itself: the result is the same either way.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from collections.abc import Sequence

from ukf_orientation_node.core import kernels

#: Rough cold compile time on the 2-core development machine, s (``benchmarks/startup.py``).
TYPICAL_COMPILE_SECONDS = 15


def _cached(dispatcher) -> bool:
    try:
        return bool(dispatcher._cache._cache_file._load_index())      # empty when missing or stale (file changed)
    except Exception:  # noqa: BLE001 - private numba API; unknown means "not known to be cached"
        return False


def kernels_cached(batch: bool = True) -> bool:
    """True when numba's cache holds the filter loop (what the node and the batch run) and, with
    ``batch``, the smoother for this version of ``kernels.py``: loading then takes about a second
    instead of compiling."""
    return _cached(kernels.run_log) and (not batch or _cached(kernels.rts_smooth))


def cache_dir() -> Path:
    """Where numba keeps this machine's compiled kernels."""
    try:
        return Path(kernels.run_log._cache._cache_path)
    except AttributeError:  # numba disabled (NUMBA_DISABLE_JIT=1) or missing
        return Path(kernels.__file__).parent / "__pycache__"


def helper_signatures() -> dict[str, tuple]:
    """numba signatures of the kernels the helper compiles (``kernels.separately_compiled()``):
    exactly the argument types ``run_log`` passes (C-contiguous float64 arrays, an int64 counter
    array, a bool flag array, bools and floats; the test suite checks that the cache holds no
    other signature of them)."""
    from numba import types
    f1, f2, f3 = types.float64[::1], types.float64[:, ::1], types.float64[:, :, ::1]
    i1, b1, b, f = types.int64[::1], types.boolean[::1], types.boolean, types.float64
    return {
        # q, v, cov, aux, counts, params, mag, dt
        "mag_step": (f1, f1, f2, f1, i1, f1, f1, f),
        # q, v, cov, z, noise, rows, params, decouple
        "update": (f1, f1, f2, f1, f1, b1, f1, b),
        # q, v, cov, q_p, v_p, cov_p, cross, decouple
        "rts_smooth": (f2, f2, f3, f2, f2, f3, f3, b),
    }


def compile_helper_kernels(batch: bool = True) -> None:
    """Compile (or load) the separately compiled kernels into the cache (``rts_smooth`` only with ``batch``)."""
    dispatchers = kernels.separately_compiled()
    for name, signature in helper_signatures().items():
        if batch or name != "rts_smooth":
            dispatchers[name].compile(signature)


def compile_kernels(batch: bool = True, jobs: int = 2) -> float:
    """Compile (or load) every kernel signature, on ``jobs`` (1 or 2) processes when something
    needs compiling; returns the seconds it took."""
    from ukf_orientation_node.core.ukf import warm_up
    started = time.perf_counter()
    if jobs < 2 or not hasattr(kernels.run_log, "compile") or kernels_cached(batch):   # (no numba: NUMBA_DISABLE_JIT)
        warm_up(batch=batch)
        return time.perf_counter() - started
    command = [sys.executable, "-m", "ukf_orientation_node.core.compile", "--helper"] + ([] if batch else ["--node"])
    with tempfile.TemporaryFile(mode="w+") as errors:      # a file, not a pipe: the helper never blocks on it
        helper = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=errors, text=True)
        try:
            warm_up(batch=batch)
        finally:
            if helper.wait() != 0:        # harmless: warm_up compiled what the helper did not
                errors.seek(0)
                print(f"ukf_compile: the helper process failed ({helper.returncode}), compiled without it:\n"
                      f"{errors.read()[-2000:]}", file=sys.stderr, flush=True)
    return time.perf_counter() - started


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``ukf_compile``."""
    parser = argparse.ArgumentParser(prog="ukf_compile", description=__doc__.split("\n")[0])
    parser.add_argument("--jobs", type=int, choices=(1, 2), default=2,
                        help="processes that compile (default 2: the filter loop and, beside it, its update kernels)")
    parser.add_argument("--helper", action="store_true", help=argparse.SUPPRESS)   # the second process
    parser.add_argument("--node", action="store_true", help=argparse.SUPPRESS)     # ... for the node only
    args = parser.parse_args(argv)
    if args.helper:
        compile_helper_kernels(batch=not args.node)
        return 0
    if kernels_cached():
        print(f"ukf_compile: filter kernels already compiled for this machine ({cache_dir()}); "
              f"loaded in {compile_kernels():.1f} s", flush=True)
        return 0
    print(f"ukf_compile: compiling the filter kernels into {cache_dir()} (once per machine and code "
          f"version; about {TYPICAL_COMPILE_SECONDS} s on 2 cores) ...", flush=True)
    seconds = compile_kernels(jobs=args.jobs)
    print(f"ukf_compile: compiled in {seconds:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

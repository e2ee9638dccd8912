#!/usr/bin/env python3
"""First-run and start-up times: cold kernel compile, warm ``ukf_batch``, warm node readiness.

Command (from the project root)::

    .venv/bin/python benchmarks/startup.py [--cold-runs 3] [--warm-runs 5] [--out benchmarks]

Each figure is a whole process, started as a user starts it, timed from ``Popen`` to the event
(min / median / max over the runs):

* **cold compile**: ``python -m ukf_orientation_node.core.compile`` (what ``make install`` and
  ``ukf_compile`` run: two processes) with ``NUMBA_CACHE_DIR`` pointing at a new empty folder:
  every kernel is compiled, nothing loaded; once more with ``--jobs 1`` (one process);
* **warm ukf_batch**: ``ukf_batch --data-dir data --dataset 0 --out <tmp>`` (the demo log, 4023
  samples: load, calibrate, filter, CSV, accuracy table) to exit, with the project's cache;
* **warm node ready**: ``ukf_orientation_node --ros-args --params-file config/ukf.yaml`` until it
  logs ``ready:`` (it logs that after its subscription exists), then SIGINT;
* **per-call cost of the packed layout**: why the kernels take the configuration as one float
  array and not a NamedTuple: numba unboxes a NamedTuple field by field on every call from Python
  (the node calls the step once per message).

ROS traffic stays on localhost (domain 94 unless ``UKF_BENCH_DOMAIN_ID``). Writes section
``startup`` of ``<out>/results.md`` and ``<out>/startup.json``.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import signal  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

from ukf_orientation_node.offline.demo import executable  # noqa: E402

REPO = _common.REPO


def _timed(cmd: list[str], env: dict, timeout: float) -> float:
    """Wall seconds from start to exit of ``cmd`` (which must succeed)."""
    started = time.perf_counter()
    done = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    seconds = time.perf_counter() - started
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {done.returncode}: {done.stderr[-2000:]}")
    return seconds


def cold_compile(runs: int, jobs: int = 2) -> list[float]:
    """Seconds of ``python -m ukf_orientation_node.core.compile --jobs JOBS`` with an empty numba cache."""
    times = []
    for _ in range(runs):
        with tempfile.TemporaryDirectory(prefix="ukf_cold_cache_") as cache:
            env = dict(os.environ, NUMBA_CACHE_DIR=cache)
            times.append(_timed([sys.executable, "-m", "ukf_orientation_node.core.compile", "--jobs", str(jobs)], env,
                                timeout=900))
    return times


def warm_batch(runs: int) -> list[float]:
    """Seconds of ``ukf_batch`` on the demo log, warm cache (one unmeasured run first)."""
    times = []
    with tempfile.TemporaryDirectory(prefix="ukf_batch_out_") as out:
        cmd = executable("ukf_batch") + ["--data-dir", "data", "--dataset", "0", "--out", out]
        _timed(cmd, dict(os.environ), timeout=600)
        for _ in range(runs):
            times.append(_timed(cmd, dict(os.environ), timeout=600))
    return times


def _node_ready_once(timeout: float = 600.0) -> float:
    cmd = executable("ukf_orientation_node") + ["--ros-args", "--params-file", str(REPO / "config" / "ukf.yaml")]
    started = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    ready = threading.Event()
    seen: list[float] = []

    def reader() -> None:
        for line in proc.stdout:
            if "ready:" in line and not ready.is_set():
                seen.append(time.perf_counter() - started)
                ready.set()
    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    try:
        if not ready.wait(timeout):
            raise RuntimeError("ukf_orientation_node did not log 'ready:'")
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return seen[0]


def warm_node(runs: int) -> list[float]:
    """Seconds from process start to the node's ``ready:`` line (one unmeasured run first)."""
    _node_ready_once()
    return [_node_ready_once() for _ in range(runs)]


def layout_call_cost(calls: int = 100_000) -> dict[str, float]:
    """Per-call cost (us) of a compiled function taking the configuration as a packed float array
    vs as a NamedTuple of the same fields (14 floats, 3 six-element arrays)."""
    from typing import NamedTuple

    import numpy as np
    from numba import njit

    class Packed(NamedTuple):
        gravity: float
        mean_tolerance: float
        mean_max_iterations: float
        accel_norm_gate: float
        accel_mahalanobis_gate: float
        frozen_gyro_samples: float
        frozen_gyro_tolerance: float
        frozen_accel_motion: float
        frozen_gyro_pseudo_std: float
        gyro_saturation: float
        startup_bias_seconds: float
        static_gyro_threshold: float
        static_accel_threshold: float
        max_dt: float
        initial_covariance: np.ndarray
        process_noise: np.ndarray
        measurement_noise: np.ndarray

    @njit
    def from_array(p, x):
        return p[0] * x + p[13] + p[20] + p[26]

    @njit
    def from_tuple(p, x):
        return p.gravity * x + p.max_dt + p.process_noise[0] + p.measurement_noise[0]

    arr = np.arange(32.0)
    tup = Packed(*[float(i) for i in range(14)], np.ones(6), np.ones(6), np.ones(6))
    out = {}
    for name, fn, arg in (("packed float array", from_array, arr), ("NamedTuple", from_tuple, tup)):
        fn(arg, 1.0)
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(calls):
                fn(arg, 1.0)
            best = min(best, time.perf_counter() - t0)
        out[name] = best / calls * 1e6
    return out


def step_call_us(calls: int = 20_000) -> float:
    """Per-call cost (us) of ``QuaternionUKF.advance`` (the node's per-message filter call: one
    compiled call over a stretch of one sample), generic defaults, best of 3."""
    import numpy as np

    from ukf_orientation_node.core.ukf import FilterConfig, QuaternionUKF
    ukf = QuaternionUKF(FilterConfig())
    gyro, accel = np.array([0.01, -0.02, 0.03]), np.array([0.1, -0.2, 9.8])
    for k in range(100):
        ukf.advance(0.005 * k, gyro, accel)
    best = float("inf")
    for r in range(3):
        t0 = time.perf_counter()
        for k in range(calls):
            ukf.advance(1.0 + 0.005 * (r * calls + k), gyro, accel)
        best = min(best, time.perf_counter() - t0)
    return best / calls * 1e6


def _stats(xs: list[float]) -> str:
    return f"{min(xs):.2f} / {statistics.median(xs):.2f} / {max(xs):.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cold-runs", type=int, default=3)
    ap.add_argument("--warm-runs", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    args = ap.parse_args(argv)
    _common.ros_environment(os.environ.get("UKF_BENCH_DOMAIN_ID", "94"))
    load_before = os.getloadavg()[0]
    results = {"cold_compile_s": cold_compile(args.cold_runs), "cold_compile_one_process_s": cold_compile(1, jobs=1),
               "warm_ukf_batch_s": warm_batch(args.warm_runs),
               "warm_node_ready_s": warm_node(args.warm_runs), "layout_call_us": layout_call_cost(),
               "step_call_us": step_call_us(),
               "load_before": load_before, "load_after": os.getloadavg()[0]}
    rows = [["cold compile of every kernel (`ukf_compile`, empty cache)", _stats(results["cold_compile_s"]),
             "<= 15", str(args.cold_runs)],
            ["... the same on one process (`ukf_compile --jobs 1`)", _stats(results["cold_compile_one_process_s"]),
             "", "1"],
            ["`ukf_batch` on the demo log (4023 samples), warm cache", _stats(results["warm_ukf_batch_s"]),
             "<= 1.5", str(args.warm_runs)],
            ["filter node start to `ready:` (subscribed), warm cache", _stats(results["warm_node_ready_s"]),
             "<= 1.5", str(args.warm_runs)]]
    layout = results["layout_call_us"]
    body = f"""Command: `{_common.command_line()}`; code: {_common.code_state()}; load average {load_before:.2f} before,
{results['load_after']:.2f} after (2 cores).

{_common.md_table(['whole process', 'seconds, min / median / max', 'target', 'runs'], rows)}

Per call from Python into a compiled function (what the node does once per message), configuration
passed as a packed float array: {layout['packed float array']:.2f} us; as a NamedTuple of the same fields:
{layout['NamedTuple']:.2f} us (numba unboxes a tuple field by field). The filter step costs {results['step_call_us']:.1f} us
per call (`QuaternionUKF.advance`, generic defaults), so named structures would add about
{100 * (layout['NamedTuple'] - layout['packed float array']) / results['step_call_us']:.0f} %
to the node's per-message filter time: the kernels keep the packed arrays, with named index constants.

{_common.machine_table()}
"""
    print(body)
    _common.update_section(args.out / "results.md", "startup", body)
    (args.out / "startup.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Time and memory per sample as logs grow: 1x, 10x, 100x dataset 1.

Command (from the project root)::

    .venv/bin/python benchmarks/scaling.py --data-dir ../shared/data/hw2_p2 [--factors 1 10 100]
        [--node-factor 100] [--out benchmarks]

* ``run_filter``: dataset 1 calibrated with the shipped calibration, tiled ``k`` times with
  continuing timestamps (each copy starts one mean sample period after the previous one ends).
  Each size runs in a fresh subprocess (clean RSS): seconds per sample (best of 3 below 500k
  samples, else one run) and the RSS growth over the call (peak from ``getrusage`` when the call set
  a new peak, else the RSS after it), compared with the bytes of the arrays ``run_filter`` returns
  (q, omega, covariance, two flags: 346 B per sample). Then the same samples through
  ``QuaternionUKF.step`` without keeping outputs (what the node does): its RSS must not grow.
* node: ``UkfOrientationNode._on_imu`` fed in-process ``node-factor`` x dataset 1 messages
  (increasing stamps; outputs published on an otherwise empty ROS domain), RSS and time per
  message sampled in 20 segments.

Writes section ``scaling`` of ``<out>/results.md`` and ``<out>/scaling.json``.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()
_common.ros_environment()

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import psutil  # noqa: E402

OUTPUT_BYTES_PER_SAMPLE = (4 + 3 + 36) * 8 + 2   # q, omega, covariance (float64), accel_used, gyro_used (bool)
SEGMENTS = 20
TRACEMALLOC_MAX_SAMPLES = 20_000


def rss() -> int:
    return psutil.Process().memory_info().rss


def maxrss() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024   # KiB on Linux


def tiled(data_dir: str, dataset: str, factor: int):
    t, gyro, accel, _imu, _vic = _common.load_signals(data_dir, dataset)
    span = t[-1] - t[0] + float(np.mean(np.diff(t)))
    tt = np.concatenate([t + i * span for i in range(factor)])
    return tt, np.tile(gyro, (factor, 1)), np.tile(accel, (factor, 1))


def filter_worker(data_dir: str, dataset: str, factor: int) -> dict:
    import gc

    from ukf_orientation_node.core.profiles import load_filter_config
    from ukf_orientation_node.core.ukf import QuaternionUKF, run_filter, warm_up

    config = load_filter_config()
    warm_up()
    t, gyro, accel = tiled(data_dir, dataset, factor)
    n = t.size
    run_filter(t[:50], gyro[:50], accel[:50], config)
    repeats = 7 if n < 20_000 else (3 if n < 500_000 else 1)
    times = []
    growth = None
    for r in range(repeats):
        gc.collect()
        r0, m0 = rss(), maxrss()
        t0 = time.perf_counter()
        out = run_filter(t, gyro, accel, config)
        times.append(time.perf_counter() - t0)
        r1, m1 = rss(), maxrss()
        if r == 0:
            growth = (m1 if m1 > m0 else r1) - r0
        del out
    gc.collect()
    traced = None
    traced_excess = None
    if n <= TRACEMALLOC_MAX_SAMPLES:      # exact allocation peak (tracemalloc slows the loop ~12x)
        import tracemalloc
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        out = run_filter(t, gyro, accel, config)
        traced = (tracemalloc.get_traced_memory()[1] - base) / n
        traced_excess = (tracemalloc.get_traced_memory()[1] - base) - n * OUTPUT_BYTES_PER_SAMPLE
        tracemalloc.stop()
        del out
        gc.collect()
    # streaming: the node's pattern (one QuaternionUKF, nothing kept)
    ukf = QuaternionUKF(config)
    marks = np.linspace(0, n, SEGMENTS + 1).astype(int)
    rss_trace = [rss()]
    t0 = time.perf_counter()
    for a, b in zip(marks[:-1], marks[1:]):
        for k in range(a, b):
            ukf.step(t[k], gyro[k], accel[k])
        rss_trace.append(rss())
    stream_s = time.perf_counter() - t0
    return dict(factor=factor, samples=n, run_filter_best_s=min(times), run_filter_times=times,
                us_per_sample=1e6 * min(times) / n, samples_per_s=n / min(times),
                rss_growth_bytes=int(growth), rss_growth_per_sample=growth / n,
                output_bytes_per_sample=OUTPUT_BYTES_PER_SAMPLE, tracemalloc_peak_per_sample=traced,
                tracemalloc_excess_bytes=traced_excess,
                stream_us_per_sample=1e6 * stream_s / n, stream_rss_mb=[x / 2 ** 20 for x in rss_trace],
                stream_rss_growth_mb=(max(rss_trace) - rss_trace[0]) / 2 ** 20,
                final_q=[float(x) for x in ukf.q])


def run_worker(script: Path, data_dir: str, dataset: str, factor: int) -> dict:
    cmd = [sys.executable, str(script), "--data-dir", data_dir, "--dataset", dataset,
           "--filter-worker", str(factor)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, check=False, env=os.environ.copy())
    if res.returncode != 0:
        raise RuntimeError(f"worker {factor}x failed ({res.returncode}): {res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def node_feed(data_dir: str, dataset: str, factor: int) -> dict:
    import gc

    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from imu_replay_node.ros.messages import raw_imu_message
    from ukf_orientation_node.ros.filter_node import UkfOrientationNode

    _t, gyro, accel, _imu, _vic = _common.load_signals(data_dir, dataset)
    base = len(gyro)
    total = base * factor
    ctx = Context()
    # a domain of its own: the node's outputs have no subscribers, nothing else listens
    rclpy.init(context=ctx, domain_id=(int(os.environ["ROS_DOMAIN_ID"]) + 2) % 100,
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = UkfOrientationNode(context=ctx)
        pool = [raw_imu_message(0.0, "imu_link", accel[i], gyro[i], [0.01] * 3, [1e-4] * 3) for i in range(base)]
        t0_ns = 1_700_000_000 * 10 ** 9
        period_ns = 10_000_000
        # a first pass so that every lazily created object exists before the baseline
        for k in range(200):
            m = pool[k]
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(t0_ns + k * period_ns, 10 ** 9)
            node._on_imu(m)
        gc.collect()
        marks = np.linspace(200, total, SEGMENTS + 1).astype(int)
        trace = [dict(messages=200, rss_mb=rss() / 2 ** 20, us_per_msg=float("nan"))]
        started = time.perf_counter()
        for a, b in zip(marks[:-1], marks[1:]):
            ts = time.perf_counter()
            for k in range(a, b):
                m = pool[k % base]
                m.header.stamp.sec, m.header.stamp.nanosec = divmod(t0_ns + k * period_ns, 10 ** 9)
                node._on_imu(m)
            trace.append(dict(messages=int(b), rss_mb=rss() / 2 ** 20,
                              us_per_msg=1e6 * (time.perf_counter() - ts) / (b - a)))
        elapsed = time.perf_counter() - started
        counters = dict(node.counters)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    rs = [p["rss_mb"] for p in trace]
    us = [p["us_per_msg"] for p in trace[1:]]
    return dict(factor=factor, messages=total, seconds=elapsed, trace=trace, counters=counters,
                rss_first_mb=rs[0], rss_last_mb=rs[-1], rss_max_mb=max(rs),
                rss_growth_mb=rs[-1] - rs[0], rss_growth_second_half_mb=rs[-1] - rs[len(rs) // 2],
                us_per_msg_first=us[0], us_per_msg_last=us[-1], us_per_msg_median=float(np.median(us)))


def section(filter_rows: list[dict], node: dict | None, elapsed: float) -> str:
    rows = []
    for r in filter_rows:
        rows.append([f"{r['factor']}x", f"{r['samples']:,}", f"{r['us_per_sample']:.1f}", f"{r['samples_per_s']:,.0f}",
                     f"{len(r['run_filter_times'])}", f"{r['rss_growth_bytes'] / 2 ** 20:.1f}",
                     f"{r['rss_growth_per_sample']:.0f}",
                     "-" if r.get("tracemalloc_peak_per_sample") is None else
                     f"{r['tracemalloc_peak_per_sample']:.0f} ({r['tracemalloc_excess_bytes'] / 1024:+.0f} KiB in all)",
                     f"{r['output_bytes_per_sample']}",
                     f"{r['stream_us_per_sample']:.1f}", f"{r['stream_rss_growth_mb']:.2f}"])
    base = filter_rows[0]["us_per_sample"] if filter_rows else float("nan")
    ratio = ", ".join(f"{r['factor']}x: {r['us_per_sample'] / base:.2f}" for r in filter_rows)
    text = f"""## Scaling with log length (`benchmarks/scaling.py`)

Command: `{_common.command_line()}` (run time {elapsed:.0f} s).

Dataset 1 (calibrated, shipped calibration) tiled with continuing timestamps. Each size in a
fresh subprocess. `run_filter` keeps every output (q, omega, 6x6 covariance, two flags: 346 B per
sample), so its memory is expected to grow by exactly that per sample and nothing more; the
streaming loop (`QuaternionUKF.step` only, as in the node) must not grow at all.

### `run_filter` (batch) and `QuaternionUKF.step` (streaming)

{_common.md_table(['length', 'samples', 'run_filter us/sample', 'samples/s', 'runs (best of)', 'RSS growth [MB]', 'RSS growth per sample [B]', 'tracemalloc peak per sample [B] (excess over outputs)', 'output arrays per sample [B]', 'streaming us/sample', 'streaming RSS growth [MB]'], rows)}

Time per sample relative to 1x: {ratio}. RSS growth of a short log is below the allocator's
granularity (freed input temporaries are reused), hence the exact `tracemalloc` peak for logs up to
{TRACEMALLOC_MAX_SAMPLES:,} samples (it slows the loop about tenfold, so not for the long ones).
Timings are best-of-N on a shared 2-core machine: compare with the load average below.
"""
    if node:
        tr = node["trace"]
        pick = [tr[0]] + tr[1::4] + ([tr[-1]] if (len(tr) - 1) % 4 else [])
        nrows = [[f"{p['messages']:,}", f"{p['rss_mb']:.1f}",
                  "-" if p["us_per_msg"] != p["us_per_msg"] else f"{p['us_per_msg']:.0f}"] for p in pick]
        text += f"""
### Node: long in-process feed ({node['factor']}x dataset 1 = {node['messages']:,} messages)

`UkfOrientationNode._on_imu` called directly with increasing stamps (filter step, the three output
messages built and published; no subscribers), {node['seconds']:.0f} s in total. RSS after each
segment and the time per message within it:

{_common.md_table(['messages processed', 'RSS [MB]', 'us/msg in segment'], nrows)}

RSS growth over the whole feed {node['rss_growth_mb']:+.2f} MB (second half {node['rss_growth_second_half_mb']:+.2f} MB);
time per message first/median/last segment {node['us_per_msg_first']:.0f}/{node['us_per_msg_median']:.0f}/{node['us_per_msg_last']:.0f} us.
Node counters at the end: {node['counters']}.
"""
    text += f"\n### Machine\n\n{_common.machine_table()}\n"
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, required=True, help="folder with imu/ (dataset 1 is tiled)")
    ap.add_argument("--dataset", default="1", help="dataset to tile (default 1)")
    ap.add_argument("--factors", nargs="+", type=int, default=[1, 10, 100], help="lengths, multiples of the log")
    ap.add_argument("--node-factor", type=int, default=100, help="length of the node feed (0: skip)")
    ap.add_argument("--out", type=Path, default=_common.BENCH_DIR, help="output folder (default benchmarks/)")
    ap.add_argument("--filter-worker", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.filter_worker:
        print(json.dumps(filter_worker(str(args.data_dir), args.dataset, args.filter_worker)))
        return 0

    started = time.monotonic()
    rows = []
    for f in args.factors:
        r = run_worker(Path(__file__).resolve(), str(args.data_dir), args.dataset, f)
        rows.append(r)
        print(f"{f:4d}x {r['samples']:>8,} samples: run_filter {r['us_per_sample']:.1f} us/sample, RSS growth "
              f"{r['rss_growth_bytes'] / 2 ** 20:.1f} MB ({r['rss_growth_per_sample']:.0f} B/sample); streaming "
              f"{r['stream_us_per_sample']:.1f} us/sample, RSS growth {r['stream_rss_growth_mb']:.2f} MB", flush=True)
    node = None
    if args.node_factor > 0:
        node = node_feed(str(args.data_dir), args.dataset, args.node_factor)
        print(f"node feed {node['messages']:,} messages in {node['seconds']:.0f} s: RSS {node['rss_first_mb']:.1f} -> "
              f"{node['rss_last_mb']:.1f} MB, {node['us_per_msg_first']:.0f} -> {node['us_per_msg_last']:.0f} us/msg",
              flush=True)
    elapsed = time.monotonic() - started
    args.out.mkdir(parents=True, exist_ok=True)
    _common.update_section(args.out / "results.md", "scaling", section(rows, node, elapsed))
    (args.out / "scaling.json").write_text(json.dumps(dict(command=_common.command_line(), run_filter=rows,
                                                           node_feed=node, machine=_common.machine_info(),
                                                           elapsed_s=elapsed), indent=1))
    print(f"wrote {args.out / 'results.md'} ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

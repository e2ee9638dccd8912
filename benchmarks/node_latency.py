#!/usr/bin/env python3
"""End-to-end latency and throughput of ``ukf_orientation_node`` at increasing input rates.

Command (from the project root)::

    .venv/bin/python benchmarks/node_latency.py --data-dir ../shared/data/hw2_p2 [--rates 100 500 1000 2000 4000]
        [--duration 4] [--no-recorder] [--no-executor-comparison] [--out benchmarks]

Set-up, per configuration ("node only", "node + recorder", both with the default ``--executor events``,
then "node only" with ``--executor single_threaded`` for comparison):

* the filter node in its own process: ``python -m ukf_orientation_node.node --executor E --ros-args --params-file
  config/ukf.yaml`` (``qos_depth`` 1000, reliable); with the recorder also ``python -m
  ukf_orientation_node.recorder`` (all five default topics, mcap bag in a temp dir);
* in this process: a publisher of ``sensor_msgs/Imu`` on ``imu/data_raw`` (reliable, depth 1000)
  replaying dataset 1 calibrated with ``load_calibration()`` (cyclically), stamped with the wall
  clock at publication; a subscriber on ``orientation`` (reliable, depth 10000) in a spinning
  ``EventsExecutor`` thread. The node copies each input's ``header.stamp`` to its output, so a dict
  stamp -> publish time gives latency = receive time - publish time (``time.perf_counter_ns``,
  one clock, one process);
* per rate: ``rate * duration`` messages on a fixed schedule, then a drain until every message has
  come back or nothing arrived for 1 s; loss = published - received.

Also measured: the node process's CPU time per message and RSS after each phase (psutil), the
node's own counters (printed at shutdown), and, in this process, what one callback of the node
costs, piece by piece (filter step, message construction, publishing, deserialisation).

Targets reported against: p99 <= 2 ms at 100 Hz; >= 2000 msg/s sustained without loss.

ROS traffic stays on localhost (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``), domain 93 unless
``UKF_BENCH_DOMAIN_ID`` says otherwise, ROS logs in a temp dir. Every wait has a timeout.
Writes section ``node_latency`` of ``<out>/results.md`` and ``<out>/node_latency.json``.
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
import re  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import psutil  # noqa: E402

REPO = _common.REPO
DEFAULT_RATES = (100, 500, 1000, 2000, 4000)
STARTUP_TIMEOUT = 120.0   # the node compiles its numba kernels when the cache is stale
BACKLOG_P99_MS = 50.0     # 'sustained': zero loss and no queue building up
DRAIN_IDLE = 1.0
DRAIN_MAX = 15.0
WARMUP_MESSAGES = 200
TARGET_P99_MS = 2.0
TARGET_RATE = 2000


# ---------------------------------------------------------------------------------------------
class Child:
    """A child process of ours with its output in files; stopped with SIGINT, then harder."""

    def __init__(self, name: str, cmd: list[str], workdir: Path):
        self.name = name
        self.out_path = workdir / f"{name}.out"
        self.err_path = workdir / f"{name}.err"
        self._out = self.out_path.open("w")
        self._err = self.err_path.open("w")
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=self._out, stderr=self._err, env=os.environ.copy())
        self.ps = psutil.Process(self.proc.pid)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def cpu_seconds(self) -> float:
        try:
            c = self.ps.cpu_times()
            return c.user + c.system
        except psutil.Error:
            return float("nan")

    def rss_mb(self) -> float:
        try:
            return self.ps.memory_info().rss / 2 ** 20
        except psutil.Error:
            return float("nan")

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.alive():
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout=5.0)
        self._out.close()
        self._err.close()
        return self.proc.returncode

    def text(self) -> str:
        return self.out_path.read_text(errors="replace") + self.err_path.read_text(errors="replace")


def node_counters(text: str) -> dict:
    m = re.search(r"shutting down: (\{.*\})", text)
    if not m:
        return {}
    try:
        import ast
        return ast.literal_eval(m.group(1))
    except (ValueError, SyntaxError):
        return {}


# ---------------------------------------------------------------------------------------------
class Bench:
    """Publisher + subscriber in this process (own context, executor thread)."""

    def __init__(self, accel: np.ndarray, gyro: np.ndarray, history: str = "keep_all"):
        import rclpy
        from rclpy.context import Context
        from rclpy.experimental import EventsExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from geometry_msgs.msg import QuaternionStamped
        from sensor_msgs.msg import Imu

        from imu_replay_node.messages import raw_imu_message

        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("latency_bench", context=self.ctx)
        # like imu_replay_node: reliable, depth 1000, keep_all (back-pressure) unless told keep_last
        pub_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                             history=HistoryPolicy.KEEP_ALL if history == "keep_all" else HistoryPolicy.KEEP_LAST)
        self.pub = self.node.create_publisher(Imu, "imu/data_raw", pub_qos)
        self.publish_errors = 0
        self.sub = self.node.create_subscription(QuaternionStamped, "orientation", self._on_orientation,
                                                 QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE))
        # a pool of input messages (dataset 1, calibrated); only the stamp changes per publication
        self.msgs = [raw_imu_message(0.0, "imu_link", accel[i], gyro[i], [0.01] * 3, [1e-4] * 3)
                     for i in range(len(accel))]
        self.sent: dict[int, int] = {}      # stamp ns -> publish perf_counter_ns
        self.recv: list[tuple[int, int]] = []   # (stamp ns, receive perf_counter_ns)
        self._last_stamp = 0
        self._k = 0
        self.executor = EventsExecutor(context=self.ctx)     # the lightest receiver rclpy has
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def _on_orientation(self, msg) -> None:
        now = time.perf_counter_ns()
        st = msg.header.stamp
        self.recv.append((st.sec * 1_000_000_000 + st.nanosec, now))

    def publish_one(self) -> None:
        msg = self.msgs[self._k % len(self.msgs)]
        self._k += 1
        ns = max(time.time_ns(), self._last_stamp + 1000)     # unique, increasing, us-spaced at least
        self._last_stamp = ns
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
        self.sent[ns] = time.perf_counter_ns()
        try:
            self.pub.publish(msg)
        except Exception:  # noqa: BLE001 - a keep_all writer that stays full times out
            self.publish_errors += 1
            del self.sent[ns]

    def wait_for(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.05)
        return bool(predicate())

    def run_phase(self, rate: float, count: int) -> dict:
        """Publish ``count`` messages at ``rate`` Hz, drain, return raw phase data."""
        first_recv = len(self.recv)
        stamps_before = len(self.sent)
        period = 1.0 / rate
        t0 = time.perf_counter()
        sent = 0
        max_behind = 0.0
        while sent < count:
            now = time.perf_counter()
            due = t0 + sent * period
            if now < due:
                time.sleep(min(due - now, 0.01))
                continue
            max_behind = max(max_behind, now - due)
            # publish everything that is due (catch-up after an oversleep)
            while sent < count and t0 + sent * period <= time.perf_counter():
                self.publish_one()
                sent += 1
        t_pub = time.perf_counter() - t0
        # drain
        last_n, last_change = len(self.recv), time.monotonic()
        deadline = time.monotonic() + DRAIN_MAX
        while time.monotonic() < deadline:
            n = len(self.recv)
            got = n - first_recv
            if got >= count:
                break
            if n != last_n:
                last_n, last_change = n, time.monotonic()
            elif time.monotonic() - last_change > DRAIN_IDLE:
                break
            time.sleep(0.02)
        t_all = time.perf_counter() - t0
        keys = list(self.sent)[stamps_before:]
        return dict(keys=set(keys), recv=self.recv[first_recv:], publish_seconds=t_pub, total_seconds=t_all,
                    max_publisher_lag_ms=max_behind * 1e3)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        import rclpy
        rclpy.try_shutdown(context=self.ctx)


def summarize(bench: Bench, rate: float, raw: dict) -> dict:
    keys = raw["keys"]
    lat = np.array([(r - bench.sent[s]) / 1e6 for s, r in raw["recv"] if s in keys])
    n_pub = len(keys)
    n_recv = int(lat.size)
    pct = (lambda p: float(np.percentile(lat, p))) if lat.size else (lambda p: float("nan"))
    return dict(rate=rate, published=n_pub, received=n_recv, lost=n_pub - n_recv,
                loss_pct=100.0 * (n_pub - n_recv) / max(n_pub, 1),
                achieved_publish_rate=n_pub / raw["publish_seconds"],
                received_per_s=n_recv / raw["total_seconds"] if raw["total_seconds"] > 0 else float("nan"),
                p50_ms=pct(50), p90_ms=pct(90), p99_ms=pct(99), max_ms=float(lat.max()) if lat.size else float("nan"),
                mean_ms=float(lat.mean()) if lat.size else float("nan"),
                max_publisher_lag_ms=raw["max_publisher_lag_ms"])


def run_configuration(label: str, with_recorder: bool, rates: list[float], duration: float,
                      accel: np.ndarray, gyro: np.ndarray, workdir: Path, history: str,
                      params_file: str = "config/ukf.yaml", executor: str = "events") -> dict:
    print(f"== {label}", flush=True)
    node_cmd = [sys.executable, "-m", "ukf_orientation_node.node", "--executor", executor,
                "--ros-args", "--params-file", params_file]
    node = Child("node", node_cmd, workdir)
    recorder = None
    bag = workdir / "bag"
    bench = None
    phases = []
    info: dict = dict(label=label, with_recorder=with_recorder, executor=executor)
    try:
        if with_recorder:
            rec_cmd = [sys.executable, "-m", "ukf_orientation_node.recorder", "--executor", executor, "--ros-args",
                       "-p", f"output:={bag}", "-p", "stop_after_idle:=5.0"]
            recorder = Child("recorder", rec_cmd, workdir)
        bench = Bench(accel, gyro, history)
        want_subs = 2 if with_recorder else 1
        t_start = time.monotonic()
        ok = bench.wait_for(lambda: bench.pub.get_subscription_count() >= want_subs
                            and bench.sub.get_publisher_count() >= 1
                            and (not with_recorder or bench.node.count_subscribers("orientation") >= 2)
                            or not node.alive(), STARTUP_TIMEOUT)
        if not ok or not node.alive():
            raise RuntimeError(f"node not ready after {STARTUP_TIMEOUT:.0f} s (alive={node.alive()}): "
                               + node.text()[-2000:])
        info["startup_seconds"] = time.monotonic() - t_start
        time.sleep(0.5)   # let the recorder's subscriptions on the other topics settle
        warm = bench.run_phase(100.0, WARMUP_MESSAGES)
        info["warmup"] = summarize(bench, 100.0, warm)
        print(f"  ready after {info['startup_seconds']:.1f} s; warm-up {info['warmup']['received']}/"
              f"{info['warmup']['published']} back", flush=True)
        for rate in rates:
            cpu0, w0 = node.cpu_seconds(), time.monotonic()
            rcpu0 = recorder.cpu_seconds() if recorder else float("nan")
            raw = bench.run_phase(float(rate), int(round(rate * duration)))
            s = summarize(bench, float(rate), raw)
            wall = time.monotonic() - w0
            s["node_cpu_pct"] = 100.0 * (node.cpu_seconds() - cpu0) / wall
            s["node_cpu_us_per_msg"] = 1e6 * (node.cpu_seconds() - cpu0) / max(s["published"], 1)
            s["node_rss_mb"] = node.rss_mb()
            if recorder:
                s["recorder_cpu_pct"] = 100.0 * (recorder.cpu_seconds() - rcpu0) / wall
                s["recorder_alive"] = recorder.alive()
            s["system_load_1min"] = os.getloadavg()[0]
            phases.append(s)
            print(f"  {rate:6.0f} Hz: sent {s['published']} got {s['received']} (loss {s['loss_pct']:.2f} %), "
                  f"p50 {s['p50_ms']:.2f} p99 {s['p99_ms']:.2f} max {s['max_ms']:.2f} ms, "
                  f"published at {s['achieved_publish_rate']:.0f}/s, node CPU {s['node_cpu_pct']:.0f} % "
                  f"({s['node_cpu_us_per_msg']:.0f} us/msg), RSS {s['node_rss_mb']:.0f} MB", flush=True)
            if not node.alive():
                print("  node died", flush=True)
                break
            time.sleep(0.3)
    finally:
        if bench is not None:
            bench.close()
        info["node_exit"] = node.stop()
        info["node_counters"] = node_counters(node.text())
        if recorder is not None:
            info["recorder_exit"] = recorder.stop(timeout=20.0)
            out = recorder.text()
            m = re.search(r"bag .*?: (.*)", out)
            info["recorder_summary"] = m.group(1).strip() if m else out[-500:]
            info["bag_mb"] = (sum(f.stat().st_size for f in bag.rglob("*") if f.is_file()) / 2 ** 20
                              if bag.exists() else 0.0)
    info["phases"] = phases
    print(f"  node counters: {info['node_counters']}", flush=True)
    if with_recorder:
        print(f"  recorder: {info.get('recorder_summary')}", flush=True)
    return info


# ---------------------------------------------------------------------------------------------
def callback_breakdown(accel: np.ndarray, gyro: np.ndarray, n: int = 3000) -> dict:
    """Cost of one ``_on_imu`` of the node and of its parts, in this process (us per message)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.serialization import deserialize_message, serialize_message
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import Imu

    from imu_replay_node.messages import raw_imu_message
    from ukf_orientation_node.messages import filter_messages
    from ukf_orientation_node.node import UkfOrientationNode
    from ukf_orientation_node.ukf import QuaternionUKF

    ctx = Context()
    # a domain nobody else listens on: the publishes have no subscribers (cost of the publish itself)
    rclpy.init(context=ctx, domain_id=(int(os.environ["ROS_DOMAIN_ID"]) + 1) % 100,
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = UkfOrientationNode(context=ctx)
        t0 = 1.7e9
        msgs = [raw_imu_message(t0 + 0.01 * k, "imu_link", accel[k % len(accel)], gyro[k % len(gyro)],
                                [0.01] * 3, [1e-4] * 3) for k in range(n)]
        res = {}

        def timed(name, fn, items):
            t = time.perf_counter()
            for it in items:
                fn(it)
            res[name] = 1e6 * (time.perf_counter() - t) / len(items)

        timed("whole callback (_on_imu)", node._on_imu, msgs)
        ukf = QuaternionUKF(node.ukf.config)
        data = [(t0 + 0.01 * k, gyro[k % len(gyro)], accel[k % len(accel)]) for k in range(n)]
        timed("QuaternionUKF.step", lambda d: ukf.step(*d), data)
        q, om, cov = ukf.q, ukf.omega, ukf.covariance
        timed("filter_messages, 3 new output messages",
              lambda m: filter_messages(m.header, q, om, cov, m, "world", 1e6), msgs)
        o, i, p = filter_messages(msgs[0].header, q, om, cov, msgs[0], "world", 1e6)
        timed("filter_messages, filling the same 3 again (the node's path)",
              lambda m: filter_messages(m.header, q, om, cov, m, "world", 1e6, out=(o, i, p)), msgs)
        timed("publish orientation", node.pub_orientation.publish, [o] * n)
        timed("publish imu/data", node.pub_imu.publish, [i] * n)
        timed("publish pose", node.pub_pose.publish, [p] * n)
        raw = serialize_message(msgs[0])
        timed("deserialise one Imu (subscription take)", lambda r: deserialize_message(r, Imu), [raw] * n)

        # whole path in one process: publish a burst, let each executor run the node over it
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.experimental import EventsExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        src = rclpy.create_node("burst_source", context=ctx)
        pub = src.create_publisher(Imu, "imu/data_raw", QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        burst = 1000
        for j, (kind, make) in enumerate((("EventsExecutor", EventsExecutor), ("SingleThreadedExecutor",
                                                                             SingleThreadedExecutor))):
            node.reset_filter()
            ex = make(context=ctx)
            ex.add_node(node)
            deadline = time.monotonic() + 10.0
            while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.05)
            t1 = 1.8e9 + 1000.0 * j
            bmsgs = [raw_imu_message(t1 + 0.01 * k, "imu_link", accel[k % len(accel)], gyro[k % len(gyro)],
                                     [0.01] * 3, [1e-4] * 3) for k in range(burst)]
            before = node.counters["received"]
            t = time.perf_counter()
            for m in bmsgs:
                pub.publish(m)
            t_publish = time.perf_counter() - t
            deadline = time.monotonic() + 30.0
            while node.counters["received"] - before < burst and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.05)
            got = node.counters["received"] - before
            res[f"{kind}: take + callback (burst of 1000 through DDS, in-process)"] = (
                1e6 * (time.perf_counter() - t - t_publish) / max(got, 1))
            res[f"_burst_received_{kind}"] = float(got)
            ex.remove_node(node)
            ex.shutdown(timeout_sec=2.0)
        src.destroy_node()
        node.destroy_node()
        return res
    finally:
        rclpy.try_shutdown(context=ctx)


def highest_clean_rate(phases: list[dict], backlog_ms: float | None = None) -> float | None:
    """Highest rate with zero loss and the publisher within 5 % of the rate (and, with
    ``backlog_ms``, p99 latency below it: no queue building up)."""
    best = None
    for s in phases:
        if s["lost"] == 0 and s["achieved_publish_rate"] >= 0.95 * s["rate"] and \
                (backlog_ms is None or s["p99_ms"] <= backlog_ms):
            best = s["rate"] if best is None else max(best, s["rate"])
    return best


def section(results: list[dict], breakdown: dict, args, elapsed: float) -> str:
    rows = []
    for cfg in results:
        for s in cfg["phases"]:
            rows.append([cfg["label"], f"{s['rate']:.0f}", f"{s['achieved_publish_rate']:.0f}", str(s["published"]),
                         str(s["received"]), f"{s['lost']} ({s['loss_pct']:.2f} %)", f"{s['p50_ms']:.2f}",
                         f"{s['p99_ms']:.2f}", f"{s['max_ms']:.2f}", f"{s['node_cpu_pct']:.0f}",
                         f"{s['node_cpu_us_per_msg']:.0f}", f"{s['node_rss_mb']:.0f}",
                         f"{s['recorder_cpu_pct']:.0f}" if "recorder_cpu_pct" in s else "-",
                         f"{s['system_load_1min']:.1f}"])
    verdict = []
    for cfg in results:
        ph = {s["rate"]: s for s in cfg["phases"]}
        best = highest_clean_rate(cfg["phases"])
        sustained = highest_clean_rate(cfg["phases"], BACKLOG_P99_MS)
        p99_100 = ph.get(100.0, {}).get("p99_ms", float("nan"))
        ok_lat = p99_100 <= TARGET_P99_MS
        ok_rate = sustained is not None and sustained >= TARGET_RATE
        verdict.append([cfg["label"], f"{p99_100:.2f} ms -> {'met' if ok_lat else 'NOT met'}",
                        (f"{sustained:.0f} msg/s" if sustained is not None else "none")
                        + f" -> {'met' if ok_rate else 'NOT met'}",
                        f"{best:.0f} msg/s" if best is not None else "none",
                        str(cfg.get("node_counters", {}) or "n/a"),
                        cfg.get("recorder_summary", "-")])
    bd = [[k, f"{v:.1f}"] for k, v in breakdown.items() if not k.startswith("_")]
    failures = "".join(f"\n**{cfg['label']}: FAILED** - {cfg['error'][:1500]}\n" for cfg in results if cfg.get("error"))
    return f"""## ROS node latency and throughput (`benchmarks/node_latency.py`)

Command: `{_common.command_line()}` (run time {elapsed:.0f} s).

The filter node runs in its own process (`python -m ukf_orientation_node.node --executor events --ros-args
--params-file {args.params_file}`), optionally with the recorder (`python -m ukf_orientation_node.recorder
--executor events`, all five default topics to an mcap bag in a temp dir); the last configuration
runs the node with `--executor single_threaded` (rclpy's classic executor) for comparison. This benchmark process publishes `sensor_msgs/Imu` on
`imu/data_raw` (reliable, depth 1000, {args.publisher_history}; dataset 1 calibrated with `load_calibration()`, replayed
cyclically; stamped with the wall clock) at a fixed rate for {args.duration:g} s per rate, and
subscribes to `orientation` (reliable, depth 10000) in an `EventsExecutor` thread. Latency = receive time -
publish time of the message with the same `header.stamp` (one monotonic clock, one process);
loss = published - received after a drain.
Node CPU is the node process's CPU time over the phase (100 % = one core); the machine has
{os.cpu_count()} cores shared by node, recorder and this process. ROS: localhost only, domain
{os.environ['ROS_DOMAIN_ID']}, Fast DDS (rmw default). The node's QoS is whatever `config/ukf.yaml` and
the node's defaults say (reliable; history as configured). "load" is the machine's 1-minute load
average after the phase: other work on the machine shows up there and in the latencies.

### Targets
{failures}

{_common.md_table(['configuration', 'p99 at 100 Hz (target <= 2 ms)', f'highest rate sustained: zero loss, on schedule, p99 <= {BACKLOG_P99_MS:g} ms (target >= 2000 msg/s)', 'highest rate with zero loss, backlog allowed', 'node counters at shutdown', 'recorder bag'], verdict)}

### Per rate

{_common.md_table(['configuration', 'rate [Hz]', 'published/s', 'published', 'received', 'not received (within the drain)', 'p50 [ms]', 'p99 [ms]', 'max [ms]', 'node CPU [%]', 'node CPU [us/msg]', 'node RSS [MB]', 'recorder CPU [%]', 'load'], rows)}

A rate is "sustained" when nothing was lost, the publisher kept within 5 % of the rate and p99 <=
{BACKLOG_P99_MS:g} ms, i.e. the node kept up instead of working off a queue that would grow without bound
in a longer run. With reliable keep_all QoS on both ends a slow node back-pressures instead of
dropping, so "zero loss" alone holds at rates the node cannot keep up with (see the latencies);
"not received" counts messages still queued when the drain gave up ({DRAIN_MAX:g} s after the last
publication, or {DRAIN_IDLE:g} s without any message).

### Where the node's time goes (one callback, in-process, us per message)

{_common.md_table(['part', 'us'], bd)}

"whole callback" is `UkfOrientationNode._on_imu` called directly (filter step, the three output
messages filled in again, three publishes without subscribers, input checks); the lines under it are its parts
timed alone, plus the cost of deserialising an `Imu` (what the subscription's take does). The
last lines are the full in-process path (publish a burst of 1000 into the node's subscription and
let an executor process it): per message they add the executor's overhead (for the
`SingleThreadedExecutor` a wait set rebuilt per message) and the take to the callback. The node's CPU per message under load (table above) includes
in addition the DDS threads (reliable transport, acknowledgements) and is higher at low rates,
where nothing is batched.

### Machine

{_common.machine_table()}
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, required=True, help="folder with imu/ (dataset 1 is replayed)")
    ap.add_argument("--dataset", default="1", help="dataset replayed as the input signal (default 1)")
    ap.add_argument("--rates", nargs="+", type=float, default=list(DEFAULT_RATES), help="input rates, Hz")
    ap.add_argument("--duration", type=float, default=4.0, help="seconds per rate (default 4)")
    ap.add_argument("--no-recorder", action="store_true", help="skip the 'node + recorder' configuration")
    ap.add_argument("--no-executor-comparison", action="store_true",
                    help="skip the node with the classic single_threaded executor")
    ap.add_argument("--params-file", default="config/ukf.yaml",
                    help="parameters file of the node, relative to the project root (default config/ukf.yaml)")
    ap.add_argument("--publisher-history", choices=("keep_all", "keep_last"), default="keep_all",
                    help="history of the benchmark's imu/data_raw publisher (default keep_all, as imu_replay_node)")
    ap.add_argument("--out", type=Path, default=_common.BENCH_DIR, help="output folder (default benchmarks/)")
    args = ap.parse_args(argv)
    started = time.monotonic()

    _t, gyro, accel, _imu, _vic = _common.load_signals(args.data_dir, args.dataset)
    workroot = Path(tempfile.mkdtemp(prefix="ukf_bench_latency_"))
    results = []
    try:
        configs = [("node only", False, "events")]
        configs += [] if args.no_recorder else [("node + recorder", True, "events")]
        configs += [] if args.no_executor_comparison else [("node only, single_threaded executor", False,
                                                            "single_threaded")]
        for label, rec, executor in configs:
            wd = workroot / label.replace(" ", "_").replace("+", "plus")
            wd.mkdir(parents=True)
            try:
                results.append(run_configuration(label, rec, args.rates, args.duration, accel, gyro, wd,
                                                 args.publisher_history, args.params_file, executor))
            except RuntimeError as exc:        # the node did not come up: report it, do not hide it
                print(f"  FAILED: {exc}", flush=True)
                results.append(dict(label=label, with_recorder=rec, phases=[], error=str(exc)))
        print("== callback breakdown (in-process)", flush=True)
        try:
            breakdown = callback_breakdown(accel, gyro)
        except Exception as exc:  # noqa: BLE001 - e.g. the shipped parameters do not load
            print(f"  FAILED: {type(exc).__name__}: {exc}", flush=True)
            breakdown = {f"_failed: {type(exc).__name__}: {exc}": float("nan")}
        for k, v in breakdown.items():
            print(f"  {k}: {v:.1f} us", flush=True)
    finally:
        shutil.rmtree(workroot, ignore_errors=True)
    elapsed = time.monotonic() - started
    args.out.mkdir(parents=True, exist_ok=True)
    _common.update_section(args.out / "results.md", "node_latency", section(results, breakdown, args, elapsed))
    (args.out / "node_latency.json").write_text(json.dumps(dict(
        command=_common.command_line(), configurations=results, callback_breakdown_us=breakdown,
        machine=_common.machine_info(), elapsed_s=elapsed), indent=1, default=str))
    print(f"wrote {args.out / 'results.md'} ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

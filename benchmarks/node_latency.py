#!/usr/bin/env python3
"""End-to-end latency, backlog and CPU of ``ukf_orientation_node`` at IMU rates, measured from
outside, with the probe's own cost measured separately.

Command (from the project root)::

    .venv/bin/python benchmarks/node_latency.py --data-dir ../shared/data/hw2_p2 [--rates 100 400 1000 2000]
        [--duration 6] [--no-stress] [--out benchmarks]

The probe (this process) publishes ``sensor_msgs/Imu`` on ``imu/data_raw`` (reliable keep_all, depth
1000, like ``imu_replay_node``; dataset 1 calibrated, replayed cyclically, stamped with the wall
clock, unique stamps) at a fixed rate from one thread, and receives the answers (reliable, depth
10000, ``raw=True``: it reads only the stamp) in an ``EventsExecutor`` thread; latency = receive
time - publish time of the same stamp (``perf_counter_ns``, one process). Configurations:

1. **probe loopback**: no node; the probe subscribes to its own topic (in-process delivery): the
   probe's own cost (publish, its executor, its GIL) - the floor of every number below;
2. **echo node** (``benchmarks/echo_node.py``, own process): a trivial rclpy node (same executor,
   QoS and serialized path as the filter node) echoing each stamp on ``orientation``: probe + DDS
   hop both ways + the least an rclpy Python node costs;
3. **filter node** as users run it: ``.venv/bin/ukf_orientation_node --ros-args --params-file
   config/ukf.yaml`` (all three outputs);
4. the same with ``-p imu_data_every:=0 -p pose_every:=0`` (orientation only);
5. the probe loopback and the filter node each with one CPU-bound process besides (``python -c
   'while True: pass'``) on this 2-core machine (``--no-stress`` skips them);
6. with ``--before-src DIR``, the node of an earlier source tree, for comparison.

Per rate and configuration: p50/p99/max latency; backlog = median latency of the last fifth of
the messages minus that of the first fifth (a queue that grows shows up here, a steady one not);
loss; CPU of the node process per message, split into its main thread (executor, callbacks) and
its other threads (Fast DDS transport); RSS; the node's ``/diagnostics`` ``input_queue`` and
``lag_ms`` (maxima over the phase). "node only" = filter node minus probe loopback (percentile by
percentile); "filter over echo" = filter node minus echo node.

Then, in-process (this process, no other traffic on its domain), where one input's CPU goes:
executor and take, message conversion in and out, filter step, the three publishes, diagnostics.

ROS traffic stays on localhost, domain 93 unless ``UKF_BENCH_DOMAIN_ID`` says otherwise, ROS logs
in a temp dir. Every wait has a timeout. Writes section ``node_latency`` of ``<out>/results.md``
and ``<out>/node_latency.json``.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()
_common.ros_environment()

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import struct  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import psutil  # noqa: E402

REPO = _common.REPO
BENCH = _common.BENCH_DIR
DEFAULT_RATES = (100, 400, 1000, 2000)
STARTUP_TIMEOUT = 120.0   # the node compiles its numba kernels when the cache is stale
DRAIN_IDLE = 2.0          # drain: until every message came back, or none for this long
DRAIN_MAX = 30.0
WARMUP_MESSAGES = 300
#: Targets (node only, probe removed): p99 at 100 Hz and at 1000 Hz; a backlog is growth above this.
TARGET_P99_MS = {100.0: 1.0, 1000.0: 2.0}
BACKLOG_MS = 1.0
STAMP = struct.Struct("<iI")


# ---------------------------------------------------------------------------------------------
class Child:
    """A child process of ours with its output in files; stopped with SIGINT, then harder."""

    def __init__(self, name: str, cmd: list[str], workdir: Path, cwd: Path | None = None):
        self.name = name
        self.out_path = workdir / f"{name}.out"
        self.err_path = workdir / f"{name}.err"
        self._out = self.out_path.open("w")
        self._err = self.err_path.open("w")
        self.proc = subprocess.Popen(cmd, cwd=cwd or REPO, stdout=self._out, stderr=self._err, env=os.environ.copy())
        self.ps = psutil.Process(self.proc.pid)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def cpu(self) -> tuple[float, float]:
        """(main thread, other threads) CPU seconds so far."""
        try:
            main = other = 0.0
            for t in self.ps.threads():
                if t.id == self.proc.pid:
                    main += t.user_time + t.system_time
                else:
                    other += t.user_time + t.system_time
            return main, other
        except psutil.Error:
            return float("nan"), float("nan")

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
                self.proc.kill()
                self.proc.wait(timeout=10.0)
        self._out.close()
        self._err.close()
        return self.proc.returncode

    def text(self) -> str:
        return self.out_path.read_text(errors="replace") + self.err_path.read_text(errors="replace")


def node_counters(text: str) -> dict:
    m = re.search(r"shutting down: (\{.*\})", text)
    if not m:
        return {}
    import ast
    try:
        return ast.literal_eval(m.group(1))
    except (ValueError, SyntaxError):
        return {}


# ---------------------------------------------------------------------------------------------
class Probe:
    """Publisher thread + receiving EventsExecutor thread in this process (own context)."""

    def __init__(self, accel: np.ndarray, gyro: np.ndarray, loopback: bool):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import QuaternionStamped
        from rclpy.context import Context
        from rclpy.experimental import EventsExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import Imu

        from imu_replay_node.ros.messages import raw_imu_message

        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("latency_probe", context=self.ctx)
        pub_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL)
        topic = "probe/loopback" if loopback else "imu/data_raw"
        self.pub = self.node.create_publisher(Imu, topic, pub_qos)
        sub_qos = QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE)
        if loopback:
            self.sub = self.node.create_subscription(Imu, topic, self._on_answer, sub_qos, raw=True)
        else:
            self.sub = self.node.create_subscription(QuaternionStamped, "orientation", self._on_answer, sub_qos,
                                                     raw=True)
        self.diagnostics: list[dict[str, str]] = []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 100)
        self.msgs = [raw_imu_message(0.0, "imu_link", accel[i], gyro[i], [0.01] * 3, [1e-4] * 3)
                     for i in range(len(accel))]
        self.sent: dict[tuple[int, int], int] = {}     # (sec, nanosec) -> publish perf_counter_ns
        self.recv: list[tuple[tuple[int, int], int]] = []
        self.publish_errors = 0
        self._last_stamp = 0
        self._k = 0
        self.executor = EventsExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def _on_answer(self, raw: bytes) -> None:
        now = time.perf_counter_ns()
        self.recv.append((STAMP.unpack_from(raw, 4), now))

    def _on_diagnostics(self, msg) -> None:
        for st in msg.status:
            self.diagnostics.append({kv.key: kv.value for kv in st.values})

    def publish_one(self) -> None:
        msg = self.msgs[self._k % len(self.msgs)]
        self._k += 1
        ns = max(time.time_ns(), self._last_stamp + 1000)
        self._last_stamp = ns
        key = divmod(ns, 1_000_000_000)
        msg.header.stamp.sec, msg.header.stamp.nanosec = key
        self.sent[key] = time.perf_counter_ns()
        try:
            self.pub.publish(msg)
        except Exception:  # noqa: BLE001 - a keep_all writer that stays full times out
            self.publish_errors += 1
            del self.sent[key]

    def wait_for(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(0.05)
        return bool(predicate())

    def run_phase(self, rate: float, count: int) -> dict:
        """Publish ``count`` messages at ``rate`` Hz on a fixed schedule, then drain (the probe's
        cyclic garbage collector off meanwhile: a full pass over this process's objects would stall
        the probe for tens of ms and be charged to the node)."""
        gc.collect()
        gc.disable()
        try:
            return self._run_phase(rate, count)
        finally:
            gc.enable()

    def _run_phase(self, rate: float, count: int) -> dict:
        first_recv, first_sent = len(self.recv), len(self.sent)
        first_diag = len(self.diagnostics)
        period = 1.0 / rate
        t0 = time.perf_counter()
        sent = 0
        while sent < count:
            now = time.perf_counter()
            due = t0 + sent * period
            if now < due:
                time.sleep(min(due - now, 0.01))
                continue
            while sent < count and t0 + sent * period <= time.perf_counter():
                self.publish_one()
                sent += 1
        t_pub = time.perf_counter() - t0
        last_n, last_change = len(self.recv), time.monotonic()
        deadline = time.monotonic() + DRAIN_MAX
        while time.monotonic() < deadline and len(self.recv) - first_recv < len(self.sent) - first_sent:
            n = len(self.recv)
            if n != last_n:
                last_n, last_change = n, time.monotonic()
            elif time.monotonic() - last_change > DRAIN_IDLE:
                break
            time.sleep(0.02)
        keys = list(self.sent)[first_sent:]
        return dict(keys=keys, recv=self.recv[first_recv:], publish_seconds=t_pub,
                    diagnostics=self.diagnostics[first_diag:])

    def close(self) -> None:
        import rclpy
        self._stop.set()
        self.thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def summarize(probe: Probe, rate: float, raw: dict) -> dict:
    keys = raw["keys"]
    got = dict(raw["recv"])
    lat = np.array([(got[k] - probe.sent[k]) / 1e6 for k in keys if k in got])   # in publication order
    n_pub, n_recv = len(keys), int(lat.size)

    def pct(p: float) -> float:
        return float(np.percentile(lat, p)) if lat.size else float("nan")
    fifth = max(lat.size // 5, 1)
    growth = float(np.median(lat[-fifth:]) - np.median(lat[:fifth])) if lat.size >= 10 else float("nan")
    diag = raw["diagnostics"]

    def diag_max(key: str) -> float:
        vals = [float(d[key]) for d in diag if key in d]
        return max(vals) if vals else float("nan")
    return dict(rate=rate, published=n_pub, received=n_recv, lost=n_pub - n_recv,
                achieved_publish_rate=n_pub / raw["publish_seconds"], p50_ms=pct(50), p90_ms=pct(90),
                p99_ms=pct(99), max_ms=float(lat.max()) if lat.size else float("nan"), backlog_growth_ms=growth,
                input_queue_max=diag_max("input_queue"), lag_ms_max=diag_max("lag_ms"),
                dropped_queue_full=diag_max("dropped_queue_full"))


def run_configuration(label: str, kind: str, cmd: list[str] | None, rates: list[float], duration: float,
                      accel: np.ndarray, gyro: np.ndarray, workdir: Path, stress: bool = False,
                      cwd: Path | None = None) -> dict:
    print(f"== {label}", flush=True)
    info: dict = dict(label=label, kind=kind, command=" ".join(cmd) if cmd else "-", stress=stress)
    node = Child("node", cmd, workdir, cwd) if cmd else None
    hog = (subprocess.Popen([sys.executable, "-c", "while True: pass"], cwd=REPO) if stress else None)
    probe = None
    phases = []
    try:
        probe = Probe(accel, gyro, loopback=node is None)
        t_start = time.monotonic()
        ok = probe.wait_for(lambda: (probe.pub.get_subscription_count() >= 1 and probe.sub.get_publisher_count() >= 1)
                            or (node is not None and not node.alive()), STARTUP_TIMEOUT)
        if not ok or (node is not None and not node.alive()):
            raise RuntimeError(f"not ready after {STARTUP_TIMEOUT:.0f} s: " + (node.text()[-2000:] if node else ""))
        info["startup_seconds"] = time.monotonic() - t_start
        warm = probe.run_phase(200.0, WARMUP_MESSAGES)
        info["warmup_received"] = len(warm["recv"])
        for rate in rates:
            cpu0, rss0 = (node.cpu(), node.rss_mb()) if node else ((0.0, 0.0), 0.0)
            raw = probe.run_phase(float(rate), int(round(rate * duration)))
            s = summarize(probe, float(rate), raw)
            if node:
                cpu1 = node.cpu()
                n = max(s["received"], 1)
                s["cpu_main_us"] = 1e6 * (cpu1[0] - cpu0[0]) / n
                s["cpu_other_us"] = 1e6 * (cpu1[1] - cpu0[1]) / n
                s["cpu_us"] = s["cpu_main_us"] + s["cpu_other_us"]
                s["rss_mb"], s["rss_growth_mb"] = node.rss_mb(), node.rss_mb() - rss0
            s["load_1min"] = os.getloadavg()[0]
            phases.append(s)
            print(f"  {rate:6.0f} Hz: {s['received']}/{s['published']} back, p50 {s['p50_ms']:.2f} p99 "
                  f"{s['p99_ms']:.2f} max {s['max_ms']:.2f} ms, backlog growth {s['backlog_growth_ms']:.2f} ms"
                  + (f", node CPU {s['cpu_us']:.0f} us/msg (main {s['cpu_main_us']:.0f}, DDS threads "
                     f"{s['cpu_other_us']:.0f}), input_queue max {s['input_queue_max']:g}, lag_ms max "
                     f"{s['lag_ms_max']:g}" if node else "") + f", load {s['load_1min']:.2f}", flush=True)
            if node is not None and not node.alive():
                print("  node died", flush=True)
                break
    except RuntimeError as exc:
        print(f"  FAILED: {exc}", flush=True)
        info["error"] = str(exc)
    finally:
        if probe is not None:
            probe.close()
        if hog is not None:
            hog.kill()
            hog.wait(timeout=10)
        if node is not None:
            info["node_exit"] = node.stop()
            info["node_counters"] = node_counters(node.text())
    info["phases"] = phases
    return info


# ---------------------------------------------------------------------------------------------
def breakdown(accel: np.ndarray, gyro: np.ndarray, rate: float = 1000.0, seconds: float = 4.0,
              n: int = 3000) -> dict:
    """Where one input's CPU goes, in this process (us per message). Part 1: each piece timed alone
    over ``n`` inputs. Part 2: the node spun by an EventsExecutor thread, fed at ``rate`` Hz from
    another context of this process for ``seconds``: the spinning thread's CPU per input
    (``time.thread_time``) minus the callbacks' own time = executor and take."""
    import rclpy
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message, serialize_message
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import Imu

    from imu_replay_node.ros.messages import raw_imu_message
    from ukf_orientation_node.io.cdr import OutputWriter, parse_imu
    from ukf_orientation_node.core.kernels import world_covariance
    from ukf_orientation_node.io.messages import filter_messages
    from ukf_orientation_node.ros.filter_node import UkfOrientationNode
    from ukf_orientation_node.core.ukf import QuaternionUKF

    domain = (int(os.environ["ROS_DOMAIN_ID"]) + 1) % 100       # nobody else there: publishes have no subscribers
    ctx, src_ctx = Context(), Context()
    for c in (ctx, src_ctx):
        rclpy.init(context=c, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    res: dict[str, float] = {}
    try:
        node = UkfOrientationNode(context=ctx)
        t0 = 1.7e9
        msgs = [raw_imu_message(t0 + 0.001 * k, "imu_link", accel[k % len(accel)], gyro[k % len(gyro)],
                                [0.01] * 3, [1e-4] * 3) for k in range(n)]
        raws = [serialize_message(m) for m in msgs]

        def timed(name, fn, items):
            t = time.perf_counter()
            for it in items:
                fn(it)
            res[name] = 1e6 * (time.perf_counter() - t) / len(items)

        timed("whole callback for one input (UkfOrientationNode._process)", node._process, raws)
        timed("  in: parse_imu (the node's serialized read)", parse_imu, raws)
        ukf = QuaternionUKF(node.ukf.config)
        data = [(t0 + 0.001 * k, np.ascontiguousarray(gyro[k % len(gyro)]), np.ascontiguousarray(accel[k % len(accel)]))
                for k in range(n)]
        timed("  filter step (QuaternionUKF.advance)", lambda d: ukf.advance(*d), data)
        q, om, cov = ukf.views()
        sample = parse_imu(raws[0])
        w = OutputWriter("world", 1e6)
        timed("  out: world covariance (R P R^T, kernels.world_covariance)",
              lambda _: world_covariance(q, cov), raws)
        cw = world_covariance(q, cov)
        timed("  out: the 3 outputs as bytes (OutputWriter)", lambda s: (
            w.orientation(s.sec, s.nanosec, q), w.imu(s, q, om, cw, cov[3:, 3:]), w.pose(s.sec, s.nanosec, q, cw)),
            [sample] * n)
        o, i, p = w.orientation(1, 2, q), w.imu(sample, q, om, cw, cov[3:, 3:]), w.pose(1, 2, q, cw)
        timed("  publish orientation (bytes)", node.pub_orientation.publish, [o] * n)
        timed("  publish imu/data (bytes)", node.pub_imu.publish, [i] * n)
        timed("  publish pose (bytes)", node.pub_pose.publish, [p] * n)
        d = node.diagnostics
        timed("  diagnostics, per input (counters, clocks)", lambda _: (d.on_input(), d.on_processed(1e-5),
                                                                        d.on_lag(1000)), raws)
        t = time.perf_counter()
        for _ in range(200):
            d.publish()
        res["  diagnostics, one /diagnostics message (every diagnostics_period; per input at 1 kHz: /1000)"] = \
            1e6 * (time.perf_counter() - t) / 200
        # what the previous code did per input, for comparison
        timed("before: deserialise one Imu (rclpy take of a message object)", lambda r: deserialize_message(r, Imu),
              raws)
        oi = filter_messages(msgs[0].header, ukf.q, ukf.omega, ukf.covariance, msgs[0], "world", 1e6)
        timed("before: fill the 3 output messages (filter_messages, out=)", lambda m: filter_messages(
            m.header, ukf.q, ukf.omega, ukf.covariance, m, "world", 1e6, out=oi), msgs)
        timed("before: publish the 3 message objects", lambda _: (node.pub_orientation.publish(oi[0]),
                                                                   node.pub_imu.publish(oi[1]),
                                                                   node.pub_pose.publish(oi[2])), raws)

        # part 2: the executor at `rate` Hz, in-process
        node.reset_filter()
        callback_ns = [0, 0]
        process = node._process

        def counted(raw):
            t = time.perf_counter_ns()
            process(raw)
            callback_ns[0] += time.perf_counter_ns() - t
            callback_ns[1] += 1
        node._process = counted
        ex = EventsExecutor(context=ctx)
        ex.add_node(node)
        stop = threading.Event()
        thread_cpu = [0.0]

        def spin():
            c0 = time.thread_time()
            while not stop.is_set():
                ex.spin_once(timeout_sec=0.05)
            thread_cpu[0] = time.thread_time() - c0
        src = rclpy.create_node("profile_source", context=src_ctx)
        pub = src.create_publisher(Imu, "imu/data_raw", QoSProfile(depth=1000, history=HistoryPolicy.KEEP_ALL,
                                                                   reliability=ReliabilityPolicy.RELIABLE))
        th = threading.Thread(target=spin, daemon=True)
        th.start()
        deadline = time.monotonic() + 20.0
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        count = int(rate * seconds)
        stream = [raw_imu_message(t0 + 100.0 + 0.001 * k, "imu_link", accel[k % len(accel)], gyro[k % len(gyro)],
                                  [0.01] * 3, [1e-4] * 3) for k in range(count)]
        base = node.counters["received"]
        start = time.perf_counter()
        for k, m in enumerate(stream):
            due = start + k / rate
            while time.perf_counter() < due:
                time.sleep(max(0.0, min(due - time.perf_counter(), 0.002)))
            pub.publish(m)
        deadline = time.monotonic() + 30.0
        while node.counters["received"] - base < count and time.monotonic() < deadline:
            time.sleep(0.02)
        stop.set()
        th.join(timeout=10.0)
        got = max(node.counters["received"] - base, 1)
        per_msg_thread = 1e6 * thread_cpu[0] / got
        per_msg_cb = 1e-3 * callback_ns[0] / max(callback_ns[1], 1)
        res[f"in-process at {rate:g} Hz: spinning thread CPU per input (EventsExecutor + callback)"] = per_msg_thread
        res[f"in-process at {rate:g} Hz: of which the callback (_process)"] = per_msg_cb
        res[f"in-process at {rate:g} Hz: of which executor, take and batching"] = per_msg_thread - per_msg_cb
        res["_inputs_profiled"] = float(got)
        ex.remove_node(node)
        ex.shutdown(timeout_sec=2.0)
        src.destroy_node()
        node.destroy_node()
        return res
    finally:
        for c in (ctx, src_ctx):
            rclpy.try_shutdown(context=c)


# ---------------------------------------------------------------------------------------------
def _f(x: float, digits: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.{digits}f}"


def section(results: list[dict], bd: dict, args, elapsed: float, load_before: tuple, uptime: str) -> str:
    by_kind = {r["kind"]: r for r in results}
    base = {s["rate"]: s for s in by_kind.get("loopback", {}).get("phases", [])}
    base_stress = {s["rate"]: s for s in by_kind.get("loopback_stress", {}).get("phases", [])}
    echo = {s["rate"]: s for s in by_kind.get("echo", {}).get("phases", [])}
    rows = []
    for cfg in results:
        for s in cfg["phases"]:
            b = (base_stress if cfg["stress"] else base).get(s["rate"])     # the probe under the same load
            e = None if cfg["stress"] else echo.get(s["rate"])
            node = cfg["kind"].startswith("node")
            rows.append([cfg["label"], f"{s['rate']:.0f}", f"{s['received']}/{s['published']}", _f(s["p50_ms"]),
                         _f(s["p99_ms"]), _f(s["max_ms"]), _f(s["backlog_growth_ms"]),
                         f"{_f(s['p50_ms'] - b['p50_ms'])} / {_f(s['p99_ms'] - b['p99_ms'])}" if b and node else "-",
                         f"{_f(s['p99_ms'] - e['p99_ms'])}" if e and node else "-",
                         _f(s.get("cpu_us", float("nan")), 0), _f(s.get("cpu_main_us", float("nan")), 0),
                         _f(s.get("cpu_other_us", float("nan")), 0),
                         _f(s.get("input_queue_max", float("nan")), 0), _f(s.get("lag_ms_max", float("nan")), 2),
                         _f(s.get("rss_mb", float("nan")), 0), _f(s["load_1min"])])
    verdict = []
    node_cfg = by_kind.get("node")
    if node_cfg:
        ph = {s["rate"]: s for s in node_cfg["phases"]}
        for rate, target in TARGET_P99_MS.items():
            if rate in ph and rate in base:
                v = ph[rate]["p99_ms"] - base[rate]["p99_ms"]
                verdict.append([f"p99 node only at {rate:.0f} Hz <= {target:g} ms", f"{v:.2f} ms",
                                "met" if v <= target else "NOT met"])
    for cfg in results:
        if not cfg["kind"].startswith("node"):
            continue
        for s in cfg["phases"]:
            if s["rate"] >= 1000:
                ok = s["lost"] == 0 and s["backlog_growth_ms"] <= BACKLOG_MS and s["p99_ms"] < 50
                verdict.append([f"no backlog at {s['rate']:.0f} Hz: {cfg['label']}",
                                f"growth {s['backlog_growth_ms']:.2f} ms, p99 {s['p99_ms']:.2f} ms, lost {s['lost']}",
                                "met" if ok else "NOT met"])
    bd_rows = [[k, f"{v:.1f}"] for k, v in bd.items() if not k.startswith("_")]
    failures = "".join(f"\n**{c['label']}: FAILED** - {c['error'][:1500]}\n" for c in results if c.get("error"))
    counters = "\n".join(f"* {c['label']}: {c.get('node_counters') or '-'}" for c in results if c.get("command") != "-")
    return f"""## ROS node latency, backlog and CPU, measured from outside (`benchmarks/node_latency.py`)

Command: `{_common.command_line()}` (run time {elapsed:.0f} s). Machine load when it started: `{uptime}`.

The probe (the benchmark process) publishes `sensor_msgs/Imu` on `imu/data_raw` (reliable keep_all, depth 1000;
dataset 1 calibrated, cyclic, wall-clock stamps) at each rate for {args.duration:g} s from one thread and
receives the answers (reliable, depth 10000, serialized: it reads only the stamp) in an `EventsExecutor`
thread; latency = receive - publish time of the same stamp. **probe loopback**: no node, the probe
receives its own topic - the probe's own cost. **echo node**: `benchmarks/echo_node.py`, a trivial
rclpy node (same executor, QoS, serialized path) echoing each stamp - probe + DDS hop + the least a
Python node costs. **filter node**: `.venv/bin/ukf_orientation_node --ros-args --params-file
config/ukf.yaml` as users run it. "node only" = filter node minus probe loopback (beside the CPU hog: minus the loopback beside it), percentile by percentile;
"over echo" = p99 minus the echo node's. Backlog growth = median latency of the last fifth minus the
first fifth of a phase (a growing queue shows here). Node CPU per message = the node process's CPU over
the phase / messages, split into its main thread (executor + callbacks) and other threads (Fast DDS);
100 % of one core at 1 kHz = 1000 us/msg. `input_queue` / `lag_ms`: maxima of the node's `/diagnostics`
over the phase. "load" = 1-minute load average after the phase (2 cores; the probe itself uses part of one).
{failures}
### Targets

{_common.md_table(['target', 'measured', ''], verdict)}

### Per rate

{_common.md_table(['configuration', 'rate [Hz]', 'back/sent', 'p50 [ms]', 'p99 [ms]', 'max [ms]', 'backlog growth [ms]', 'node only p50 / p99 [ms]', 'p99 over echo [ms]', 'node CPU [us/msg]', 'main thread', 'DDS threads', 'input_queue max', 'lag_ms max', 'RSS [MB]', 'load'], rows)}

Node counters at shutdown:
{counters}

### Where an input's CPU goes (in-process, us per input)

{_common.md_table(['part', 'us'], bd_rows)}

The indented lines are the parts of the callback, each timed alone over 3000 inputs (publishes
without subscribers); "before" lines are what the previous code spent on the same work (message
objects instead of bytes). The last lines spin the node in an `EventsExecutor` thread fed at 1 kHz
from another context of this process: the spinning thread's CPU per input, minus the callbacks'
own time, is the executor's dispatch and take. Out of process the node pays in addition the Fast DDS
threads (the "DDS threads" column above: shared-memory transport, reliable acknowledgements).

### Machine

{_common.machine_table()}
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, required=True, help="folder with imu/ (dataset 1 is replayed)")
    ap.add_argument("--dataset", default="1", help="dataset replayed as the input signal (default 1)")
    ap.add_argument("--rates", nargs="+", type=float, default=list(DEFAULT_RATES), help="input rates, Hz")
    ap.add_argument("--duration", type=float, default=6.0, help="seconds per rate (default 6)")
    ap.add_argument("--no-stress", action="store_true", help="skip the run beside a CPU-bound process")
    ap.add_argument("--params-file", default="config/ukf.yaml", help="the filter node's parameters file")
    ap.add_argument("--before-src", type=Path, default=None,
                    help="a source tree of earlier code (e.g. `git archive <commit> | tar -x -C DIR`): its node "
                    "(python -m ukf_orientation_node.ros.filter_node, run in DIR) is measured too, for comparison")
    ap.add_argument("--only", nargs="+", default=None, metavar="KIND",
                    help="run only these configurations: loopback echo node node_light loopback_stress node_stress "
                    "node_before")
    ap.add_argument("--out", type=Path, default=BENCH, help="output folder (default benchmarks/)")
    args = ap.parse_args(argv)
    started = time.monotonic()
    load_before = os.getloadavg()
    uptime = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"uptime: {uptime}", flush=True)

    _t, gyro, accel, _imu, _vic = _common.load_signals(args.data_dir, args.dataset)
    exe = str(Path(sys.executable).parent / "ukf_orientation_node")
    if not os.path.exists(exe):
        exe = shutil.which("ukf_orientation_node") or exe
    node_cmd = [exe, "--ros-args", "--params-file", args.params_file]
    configs = [("probe loopback (no node)", "loopback", None, False),
               ("echo node", "echo", [sys.executable, str(BENCH / "echo_node.py")], False),
               ("filter node", "node", node_cmd, False),
               ("filter node, orientation only", "node_light",
                node_cmd + ["-p", "imu_data_every:=0", "-p", "pose_every:=0"], False)]
    if not args.no_stress:
        configs += [("probe loopback + 1 CPU-bound process", "loopback_stress", None, True),
                    ("filter node + 1 CPU-bound process", "node_stress", node_cmd, True)]
    if args.before_src:
        before = args.before_src.resolve()
        rev = (before / "REVISION").read_text().strip() if (before / "REVISION").exists() else str(before)
        configs.append((f"filter node, earlier code ({rev})", "node_before",
                        [sys.executable, "-m", "ukf_orientation_node.ros.filter_node", "--ros-args", "--params-file",
                         str(before / args.params_file)], False))
    if args.only:
        configs = [c for c in configs if c[1] in args.only]
    workroot = Path(tempfile.mkdtemp(prefix="ukf_bench_latency_"))
    results = []
    try:
        for label, kind, cmd, stress in configs:
            wd = workroot / kind
            wd.mkdir(parents=True)
            results.append(run_configuration(label, kind, cmd, args.rates, args.duration, accel, gyro, wd, stress,
                                             args.before_src.resolve() if kind == "node_before" else None))
        print("== where an input's CPU goes (in-process)", flush=True)
        try:
            bd = breakdown(accel, gyro)
        except Exception as exc:  # noqa: BLE001 - report, do not hide
            print(f"  FAILED: {type(exc).__name__}: {exc}", flush=True)
            bd = {f"_failed: {type(exc).__name__}: {exc}": float("nan")}
        for k, v in bd.items():
            print(f"  {k}: {v:.1f}", flush=True)
    finally:
        shutil.rmtree(workroot, ignore_errors=True)
    elapsed = time.monotonic() - started
    args.out.mkdir(parents=True, exist_ok=True)
    _common.update_section(args.out / "results.md", "node_latency", section(results, bd, args, elapsed,
                                                                            load_before, uptime))
    (args.out / "node_latency.json").write_text(json.dumps(dict(
        command=_common.command_line(), uptime=uptime, configurations=results, breakdown_us=bd,
        machine=_common.machine_info(), elapsed_s=elapsed), indent=1, default=str))
    print(f"wrote {args.out / 'results.md'} ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

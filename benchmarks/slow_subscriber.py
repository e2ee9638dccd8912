#!/usr/bin/env python3
"""One slow consumer must not starve the others: the filter node at 1 kHz beside a slow subscriber.

Command (from the project root)::

    .venv/bin/python benchmarks/slow_subscriber.py [--seconds 20] [--rate 1000] [--out benchmarks]

Four processes on this machine (localhost discovery, the benchmark's ROS domain): the filter node
started with no parameters file (its defaults), or with ``-p qos_history:=keep_all`` (the old
default, for comparison); a driver stand-in publishing level IMU samples at ``--rate`` Hz with
sensor-data QoS (best effort, keep_last 5); a healthy subscriber on ``imu/data`` (default QoS:
reliable, keep_last 10); and a slow subscriber on ``orientation``, reliable keep_all, taking 50 ms
per message (a recorder on a slow disk). Reported: the share of the published inputs
the healthy subscriber received, its longest gap between messages, what the slow one received, and
what the node filtered. Writes section ``slow_subscriber`` of ``<out>/results.md`` and
``<out>/slow_subscriber.json``.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402

HEALTHY_SUBSCRIBER = """
import signal, sys, threading, time
import rclpy
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import Imu
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *_: stop.set())
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node("healthy_subscriber")
arrivals = []
node.create_subscription(Imu, "imu/data", lambda raw: arrivals.append((time.monotonic(), raw[4:8])), QoSProfile(depth=10),
                         raw=True)
from rclpy.executors import SingleThreadedExecutor
executor = SingleThreadedExecutor()        # one executor for the run: rclpy.spin_once builds one per call
executor.add_node(node)
while not stop.is_set():
    executor.spin_once(timeout_sec=0.05)
mine = [t for t, sec in arrivals if int.from_bytes(sec, "little") >= 100]     # the measured run's stamps
gaps = [b - a for a, b in zip(mine, mine[1:])] or [0.0]
print(f"healthy: {len(mine)} {max(gaps)}", flush=True)
"""

SLOW_SUBSCRIBER = """
import signal, sys, threading, time
import rclpy
from geometry_msgs.msg import QuaternionStamped
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *_: stop.set())
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node("slow_subscriber")
count = [0]
def crawl(msg):
    count[0] += 1
    time.sleep(0.05)
node.create_subscription(QuaternionStamped, "orientation", crawl,
                         QoSProfile(depth=1, history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE))
print("slow: ready", flush=True)
while not stop.is_set():
    rclpy.spin_once(node, timeout_sec=0.05)
print(f"slow: {count[0]}", flush=True)
"""


def _run(seconds: float, rate: float, node_args: list[str], slow_subscriber: bool = True) -> dict:
    import numpy as np
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, qos_profile_sensor_data
    from sensor_msgs.msg import Imu

    from imu_replay_node.ros.messages import raw_imu_message
    from ukf_orientation_node.offline.demo import executable
    env = os.environ.copy()
    node = subprocess.Popen(executable("ukf_orientation_node") + ["--ros-args", *node_args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    scripts = (HEALTHY_SUBSCRIBER, SLOW_SUBSCRIBER) if slow_subscriber else (HEALTHY_SUBSCRIBER,)
    subscribers = [subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True) for script in scripts]
    rclpy.init()
    probe = rclpy.create_node("driver")
    pub = probe.create_publisher(Imu, "imu/data_raw", qos_profile_sensor_data)
    answered: list[int] = []
    probe.create_subscription(Imu, "imu/data", lambda m: answered.append(1), QoSProfile(depth=10))
    ex = SingleThreadedExecutor()
    ex.add_node(probe)
    level = (np.array([0.0, 0.0, 9.81]), np.zeros(3), np.ones(3), np.ones(3))
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and (probe.count_subscribers("imu/data_raw") < 1
                                               or probe.count_subscribers("orientation") < int(slow_subscriber)
                                               or probe.count_subscribers("imu/data") < 2):
            ex.spin_once(timeout_sec=0.1)
        k = 0
        while not answered and time.monotonic() < deadline:        # until the node answers (stamps < 100 s)
            pub.publish(raw_imu_message(1.0 + 1e-4 * k, "imu_link", *level))
            k += 1
            ex.spin_once(timeout_sec=0.01)
        ex.remove_node(probe)
        time.sleep(1.0)
        n = int(seconds * rate)
        start = time.monotonic()
        for i in range(n):
            target = start + i / rate
            while (now := time.monotonic()) < target:
                time.sleep(min(target - now, 0.0005))
            pub.publish(raw_imu_message(100.0 + i / rate, "imu_link", *level))
        time.sleep(2.0)
    finally:
        for p in (node, *subscribers):
            p.send_signal(signal.SIGINT)
        node_out = node.communicate(timeout=60)[0]
        healthy_out, slow_out = ([p.communicate(timeout=60)[0] for p in subscribers] + ["slow: 0"])[:2]
        ex.shutdown()
        probe.destroy_node()
        rclpy.try_shutdown()
    healthy = next(ln.split()[1:] for ln in healthy_out.splitlines() if ln.startswith("healthy: "))
    slow_count = int(next(ln.split()[1] for ln in slow_out.splitlines() if ln.startswith("slow: ") and
                          ln.split()[1].isdigit()))
    summary = next((ln for ln in node_out.splitlines() if "shutting down" in ln), "")
    return {"published": n, "healthy_received": int(healthy[0]), "healthy_share": int(healthy[0]) / n,
            "healthy_max_gap_s": float(healthy[1]), "slow_received": slow_count, "node_summary": summary,
            "node_args": node_args}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--out", type=Path, default=_common.BENCH_DIR)
    args = parser.parse_args(argv)
    _common.ros_environment()
    runs = {"defaults (keep_last, depth 100)": _run(args.seconds, args.rate, []),
            "qos_history keep_all (the old default)": _run(args.seconds, args.rate, ["-p", "qos_history:=keep_all"]),
            "defaults, no slow subscriber (the baseline)": _run(args.seconds, args.rate, [], slow_subscriber=False)}
    rows = [[name, f"{r['healthy_received']} of {r['published']} ({100 * r['healthy_share']:.1f} %)",
             f"{r['healthy_max_gap_s']:.3f}", str(r["slow_received"]) if "baseline" not in name else "-"]
            for name, r in runs.items()]
    for r in runs.values():
        print(r)
    body = "\n".join([
        "## One slow subscriber beside a healthy one (`benchmarks/slow_subscriber.py`)", "",
        f"Command: `{_common.command_line()}`. The filter node with no parameters file at {args.rate:g} Hz for "
        f"{args.seconds:g} s (sensor-data input), a healthy default subscriber on `imu/data` and a reliable "
        "keep_all subscriber on `orientation` that takes 50 ms per message.", "",
        _common.md_table(["filter node", "healthy subscriber received", "its longest gap, s",
                          "slow subscriber received"], rows), "",
        _common.machine_table()])
    _common.update_section(args.out / "results.md", "slow_subscriber", body)
    (args.out / "slow_subscriber.json").write_text(json.dumps(runs, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

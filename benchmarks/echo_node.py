#!/usr/bin/env python3
"""A trivial echo node, the baseline of ``node_latency.py``: subscribes ``imu/data_raw`` and
publishes, for each input, a ``geometry_msgs/QuaternionStamped`` identity on ``orientation`` with
the input's stamp - what the filter node does, minus the filter. Same executor (rclpy's
EventsExecutor), QoS (reliable keep_all, depth 1000) and serialized path (``raw=True``, bytes out).

Run: ``python benchmarks/echo_node.py`` (stops on SIGINT/SIGTERM and prints its message count).
"""
from __future__ import annotations

import signal
import struct
import sys
import threading


def main() -> int:
    import rclpy
    from geometry_msgs.msg import QuaternionStamped
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import Imu

    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("echo_node")
    qos = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(QuaternionStamped, "orientation", qos)
    stamp = struct.Struct("<iI")
    # encapsulation, stamp, frame_id "world" (length 6 incl. NUL, padded to 8), quaternion x y z w
    out = struct.Struct("<4siI12s4d")
    frame = struct.pack("<I", 6) + b"world\x00" + b"\x00\x00"
    count = [0]

    def echo(raw: bytes) -> None:
        sec, nanosec = stamp.unpack_from(raw, 4)
        pub.publish(out.pack(b"\x00\x01\x00\x00", sec, nanosec, frame, 0.0, 0.0, 0.0, 1.0))
        count[0] += 1

    node.create_subscription(Imu, "imu/data_raw", echo, qos, raw=True)
    executor = EventsExecutor()
    executor.add_node(node)
    print("echo_node: ready", file=sys.stderr, flush=True)
    try:
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.05)
    finally:
        print(f"echo_node: shutting down: {{'received': {count[0]}, 'published': {count[0]}}}", file=sys.stderr,
              flush=True)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())

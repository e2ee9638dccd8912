"""``orientation_recorder``: records topics to a rosbag2 bag with ``rosbags`` (no rosbag2 needed).

* Jazzy typestore, metadata version 9, storage ``mcap`` (Jazzy's default) or ``sqlite3``.
* Subscribes with ``raw=True``: the CDR bytes from DDS go into the bag unchanged.
* Each topic is subscribed as soon as a publisher appears, with the publisher's reliability and
  durability; the offered QoS profiles are stored in the bag's metadata.
* **Bag timestamps are receive times** (the recorder's wall clock, ns), as ``ros2 bag record``
  does; the messages keep their header stamps inside.
* Never overwrites: an existing output path is an error. The bag is closed cleanly on SIGINT,
  SIGTERM, and after ``stop_after_idle`` seconds without messages (0: never); a summary of the
  messages per topic is printed at the end.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from imu_replay_node import topics
from imu_replay_node.errors import ParameterError
from imu_replay_node.ros_main import run_node

DEFAULT_TOPICS = list(topics.RECORDED)


def qos_from_rclpy(p):
    """rclpy QoSProfile -> rosbags Qos (for the bag's offered_qos_profiles)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def t(d):
        return QosTime(*divmod(d.nanoseconds, 10 ** 9))
    return Qos(QosHistory[p.history.name], p.depth, QosReliability[p.reliability.name],
               QosDurability[p.durability.name], t(p.deadline), t(p.lifespan),
               QosLiveliness[p.liveliness.name], t(p.liveliness_lease_duration), p.avoid_ros_namespace_conventions)


class OrientationRecorder(Node):
    """Raw-CDR recorder node (see module docstring)."""

    def __init__(self, **kwargs):
        super().__init__("orientation_recorder", **kwargs)
        ro = dict(read_only=True)
        self.declare_parameter("output", "", ParameterDescriptor(description="bag directory to create", **ro))
        self.declare_parameter("topics", DEFAULT_TOPICS, ParameterDescriptor(description="topics to record", **ro))
        self.declare_parameter("storage", "mcap", ParameterDescriptor(description="'mcap' or 'sqlite3'", **ro))
        self.declare_parameter("stop_after_idle", 0.0, ParameterDescriptor(
            description="stop after this many seconds without messages, once one arrived (0: never)", **ro))
        self.declare_parameter("queue_depth", 10000, ParameterDescriptor(description="subscription depth", **ro))
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        output = self.get_parameter("output").value
        storage = self.get_parameter("storage").value
        if not output:
            raise ParameterError("parameter 'output': expected a bag directory path, got ''")
        if storage not in ("mcap", "sqlite3"):
            raise ParameterError(f"parameter 'storage': expected 'mcap' or 'sqlite3', got {storage!r}")
        self.output = Path(output)
        if self.output.exists():
            raise ParameterError(f"parameter 'output': {self.output} already exists; refusing to overwrite it")
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.writer = Writer(self.output, version=9,
                             storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
        self.writer.open()
        self.topics = [self.resolve_topic_name(t) for t in self.get_parameter("topics").value]
        self.idle = float(self.get_parameter("stop_after_idle").value)
        self.depth = int(self.get_parameter("queue_depth").value)
        self.counts = {t: 0 for t in self.topics}
        self._connections = {}
        self._subs = {}
        self.last_message = None
        self.done = False
        self.discovery_timer = self.create_timer(0.05, self._discover)
        self.get_logger().info(f"ready: recording {self.topics} to {self.output} ({storage})")

    def _discover(self) -> None:
        types = dict(self.get_topic_names_and_types())
        for topic in self.topics:
            if topic in self._subs or topic not in types:
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            msgtype = types[topic][0]
            offered = [i.qos_profile for i in infos]
            qos = QoSProfile(depth=self.depth, history=HistoryPolicy.KEEP_ALL)
            qos.reliability = (ReliabilityPolicy.RELIABLE if all(o.reliability == ReliabilityPolicy.RELIABLE
                                                                for o in offered) else ReliabilityPolicy.BEST_EFFORT)
            qos.durability = (DurabilityPolicy.TRANSIENT_LOCAL if all(
                o.durability == DurabilityPolicy.TRANSIENT_LOCAL for o in offered) else DurabilityPolicy.VOLATILE)
            self._connections[topic] = self.writer.add_connection(
                topic, msgtype, typestore=self.typestore, offered_qos_profiles=[qos_from_rclpy(o) for o in offered])
            module, _, name = msgtype.rpartition("/")
            cls = getattr(__import__(module.replace("/", "."), fromlist=[name]), name)
            self._subs[topic] = self.create_subscription(cls, topic, self._callback(topic), qos, raw=True)
        if self.idle > 0 and self.last_message is not None and time.monotonic() - self.last_message > self.idle:
            self.done = True

    def _callback(self, topic: str):
        conn = self._connections[topic]

        def on_message(raw: bytes) -> None:
            self.writer.write(conn, time.time_ns(), raw)
            self.counts[topic] += 1
            self.last_message = time.monotonic()
        return on_message

    def close(self) -> None:
        """Finish the bag (metadata written); idempotent."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def summary(self) -> str:
        return f"bag {self.output}: " + ", ".join(f"{t} {n}" for t, n in self.counts.items())


def main(args: list[str] | None = None) -> int:
    """Console script ``orientation_recorder`` (``ros2 run ukf_orientation orientation_recorder``)."""
    def finish(node: OrientationRecorder) -> None:
        node.close()
        print(node.summary(), flush=True)
    return run_node("orientation_recorder", OrientationRecorder, args, done=lambda node: node.done, finish=finish)

if __name__ == "__main__":
    sys.exit(main())

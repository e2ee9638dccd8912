"""``orientation_recorder``: records topics to a rosbag2 bag with ``rosbags`` (no rosbag2 needed).

* Jazzy typestore, metadata version 9, storage ``mcap`` (Jazzy's default) or ``sqlite3``.
* Subscribes with ``raw=True``: the CDR bytes from DDS go into the bag unchanged.
* Each topic is subscribed as soon as a publisher appears, with the publisher's reliability and
  durability; the offered QoS profiles are stored in the bag's metadata.
* Default ``topics``: :data:`imu_replay_node.ros.topics.RECORDED`, including ``imu/mag``
  (sensor_msgs/MagneticField): a topic without publishers (the rig replay has no magnetometer) is
  simply never subscribed and does not appear in the bag.
* **Bag timestamps are receive times** (the recorder's wall clock, ns), as ``ros2 bag record``
  does; the messages keep their header stamps inside.
* Never overwrites: an existing output path is an error. The bag is closed cleanly on SIGINT,
  SIGTERM, and after ``stop_after_idle`` seconds without messages (0: never); a summary of the
  messages per topic is printed at the end.
"""
from __future__ import annotations

import contextlib
import sqlite3
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from imu_replay_node.common.errors import ParameterError
from imu_replay_node.common.parameter_table import ParameterSpec, ParameterTable
from imu_replay_node.ros import topics
from imu_replay_node.ros.parameters import declare_table
from imu_replay_node.ros.runtime import run_node
from ukf_orientation_node.io.bag_reader import typestore
from ukf_orientation_node.io.bags import bag_writer, qos_from_rclpy

#: Seconds between flushes of the open mcap chunk / sqlite3 transaction: a SIGKILL loses at most
#: the messages received in the last FLUSH_PERIOD s (plus the time one flush takes).
FLUSH_PERIOD = 0.5

DEFAULT_TOPICS = list(topics.RECORDED)


#: The recorder node's name (its section in parameter files).
RECORDER_NODE = "orientation_recorder"

#: The parameters of ``orientation_recorder`` (docs/nodes.md shows this table).
PARAMETERS = ParameterTable(RECORDER_NODE, (
    ParameterSpec("output", "", "", "bag folder to create (never overwritten)", runtime=False, required=True),
    ParameterSpec("topics", tuple(DEFAULT_TOPICS), "", "topics to record; each is subscribed once it has a "
                  "publisher", runtime=False, required=True),
    ParameterSpec("storage", "mcap", "", "bag storage", runtime=False, choices=("mcap", "sqlite3")),
    ParameterSpec("stop_after_idle", 0.0, "s", "stop after this long without messages, once one arrived (0: never)",
                  0.0, 1e6, runtime=False),
    ParameterSpec("queue_depth", 10000, "messages", "subscription history depth", 1, 1000000, runtime=False),
))


class OrientationRecorder(Node):
    """Raw-CDR recorder node (see module docstring); ``params_files`` as for the other nodes."""

    def __init__(self, params_files: Sequence[str] = (), **kwargs):
        super().__init__(RECORDER_NODE, **kwargs)
        p = declare_table(self, PARAMETERS, params_files=params_files)
        output, storage = p["output"], p["storage"]
        self.output = Path(output)
        if self.output.exists():
            raise ParameterError(f"parameter 'output': {self.output} already exists; refusing to overwrite it")
        self.typestore = typestore()
        self.writer = bag_writer(self.output, storage)
        try:
            self.writer.open()
        except (OSError, sqlite3.Error) as exc:
            raise ParameterError(f"parameter 'output': cannot create the bag {self.output} "
                                 f"({getattr(exc, 'strerror', None) or exc})") from None
        self.failed: str | None = None     # why writing stopped (disk full, ...), if it did
        self._flushed_at = time.monotonic()
        # bound what a SIGKILL loses: the open chunk is written out at least every FLUSH_PERIOD s
        self.flush_timer = self.create_timer(FLUSH_PERIOD, self.flush)
        self.topics = [self.resolve_topic_name(t) for t in p["topics"]]
        self.idle = float(p["stop_after_idle"])
        self.depth = int(p["queue_depth"])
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
            if self.writer is None or self.failed:
                return
            try:
                self.writer.write(conn, time.time_ns(), raw)
            except (OSError, sqlite3.Error) as exc:
                self._fail(exc)
                return
            self.counts[topic] += 1
            self.last_message = time.monotonic()
            if self.last_message - self._flushed_at >= FLUSH_PERIOD:
                self.flush()
        return on_message

    def flush(self) -> None:
        """Put everything written so far on disk: mcap closes the open chunk (completed chunks are
        what a reader recovers from a file without summary), sqlite3 commits its transaction."""
        self._flushed_at = time.monotonic()
        storage = getattr(self.writer, "storage", None)
        if storage is None or self.failed:
            return
        try:
            if hasattr(storage, "close_chunk"):           # rosbags McapWriter
                if storage.chunk.msgs:
                    storage.close_chunk()
                storage.bio.flush()
            elif hasattr(storage, "conn"):                # rosbags Sqlite3Writer
                storage.conn.commit()
        except (OSError, sqlite3.Error) as exc:
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        """Writing failed (disk full, file system gone): stop recording, abort the bag (no
        metadata.yaml claiming messages that never reached the disk) and end the node."""
        reason = getattr(exc, "strerror", None) or str(exc)
        self.failed = (f"writing {self.output} failed ({reason}); recording stopped, the bag has no "
                       f"metadata.yaml; recover what reached the disk with: ukf_bag reindex {self.output}")
        self.done = True
        writer, self.writer = self.writer, None
        if writer is not None:
            with contextlib.suppress(Exception):
                writer.abort()

    def close(self) -> None:
        """Finish the bag (metadata written); idempotent."""
        if self.writer is not None:
            writer, self.writer = self.writer, None
            try:
                writer.close()
            except (OSError, sqlite3.Error) as exc:
                self.writer = writer
                self._fail(exc)
                for stray in (self.output / "metadata.yaml", self.output / "metadata.yaml.tmp"):
                    stray.unlink(missing_ok=True)

    def summary(self) -> str:
        return f"bag {self.output}: " + ", ".join(f"{t} {n}" for t, n in self.counts.items())


def main(args: list[str] | None = None) -> int:
    """Console script ``orientation_recorder`` (``ros2 run ukf_orientation orientation_recorder``)."""
    failed = []

    def finish(node: OrientationRecorder) -> None:
        node.close()
        print(node.summary(), flush=True)
        if node.failed:
            failed.append(node.failed)
    code = run_node("orientation_recorder", lambda files: OrientationRecorder(files), args, done=lambda node: node.done,
                    finish=finish,
                    progress=lambda node: sum(node.counts.values()))
    if failed and code == 0:
        print(f"orientation_recorder: error: {failed[0]}", file=sys.stderr)
        return 1
    return code

if __name__ == "__main__":
    sys.exit(main())

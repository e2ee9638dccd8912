"""Bags: batch results written as rosbag2, ``ros2 bag info``-like summaries, and grading from a bag.

Console script ``ukf_bag``::

    ukf_bag info BAG                 topics, types, counts, duration
    ukf_bag evaluate BAG             RMSE of /orientation against /vicon/orientation
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from collections.abc import Sequence

import numpy as np

from imu_replay_node import topics
from imu_replay_node.errors import LogFormatError, one_line_errors
from imu_replay_node.logs import ViconLog
from imu_replay_node.stamps import seconds_from_stamp
from imu_replay_node.quaternion import to_matrix

#: Absolute topic names as a bag stores them.
RAW, FILTERED, ORIENTATION, POSE, VICON = ("/" + t for t in (topics.IMU_RAW, topics.IMU_FILTERED, topics.ORIENTATION,
                                                          topics.POSE, topics.VICON))


def _typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def write_batch_bag(path: Path, result, config_world_frame: str = "world", position_variance: float = 1.0e6,
                    vicon: ViconLog | None = None, frame_id: str = "imu_link",
                    accel_variance=(0.01, 0.01, 0.01), gyro_variance=(1e-4, 1e-4, 1e-4),
                    storage: str = "mcap") -> dict[str, int]:
    """Write a batch result as the nodes would publish it: imu/data_raw, orientation, imu/data, pose
    (and vicon/orientation). Bag timestamps are the header stamps. Returns messages per topic."""
    from rclpy.qos import QoSProfile
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer

    from imu_replay_node.messages import raw_imu_message, vicon_message
    from ukf_orientation_node.messages import filter_messages
    from imu_replay_node.quaternion import from_matrix
    from ukf_orientation_node.recorder import qos_from_rclpy

    if Path(path).exists():
        raise LogFormatError(path, None, "bag already exists; refusing to overwrite it")
    ts = _typestore()
    qos = [qos_from_rclpy(QoSProfile(depth=100))]
    out = result.output
    counts = {}
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(Path(path), version=9, storage_plugin=plugin) as w:
        conns = {name: w.add_connection(name, msgtype, typestore=ts, offered_qos_profiles=qos) for name, msgtype in (
            (RAW, "sensor_msgs/msg/Imu"), (ORIENTATION, "geometry_msgs/msg/QuaternionStamped"),
            (FILTERED, "sensor_msgs/msg/Imu"), (POSE, "geometry_msgs/msg/PoseWithCovarianceStamped"))}
        if vicon is not None:
            conns[VICON] = w.add_connection(VICON, "geometry_msgs/msg/QuaternionStamped", typestore=ts,
                                            offered_qos_profiles=qos)
        counts = {name: 0 for name in conns}
        events = [(float(t), 0, k) for k, t in enumerate(out.t)]
        if vicon is not None:
            vq = from_matrix(vicon.rotations[vicon.valid])
            events += [(float(t), 1, k) for k, t in enumerate(vicon.t[vicon.valid])]
        events.sort()
        for t, kind, k in events:
            ns = int(round(t * 1e9))
            if kind == 0:
                raw = raw_imu_message(t, frame_id, result.accel[k], result.gyro[k],
                                      np.asarray(accel_variance), np.asarray(gyro_variance))
                msgs = ((RAW, raw),) + tuple(zip(
                    (ORIENTATION, FILTERED, POSE),
                    filter_messages(raw.header, out.q[k], out.omega[k], out.covariance[k], raw,
                                    config_world_frame, position_variance)))
            else:
                msgs = ((VICON, vicon_message(t, config_world_frame, vq[k])),)
            for name, msg in msgs:
                w.write(conns[name], ns, serialize_message(msg))
                counts[name] += 1
    return counts


def bag_info(path: Path) -> str:
    """Summary like ``ros2 bag info``: storage, duration, and per topic its type and count."""
    from rosbags.highlevel import AnyReader
    path = Path(path)
    if not path.exists():
        raise LogFormatError(path, None, "bag not found")
    with AnyReader([path], default_typestore=_typestore()) as r:
        lines = [f"bag:       {path}",
                 f"duration:  {(r.end_time - r.start_time) * 1e-9:.3f} s" if r.message_count else "duration:  0 s",
                 f"start:     {r.start_time * 1e-9:.3f} (unix s)" if r.message_count else "start:     -",
                 f"messages:  {r.message_count}", "topics:"]
        for c in sorted(r.connections, key=lambda c: c.topic):
            lines.append(f"  {c.topic:<22} {c.msgtype:<42} {c.msgcount:8d} msgs")
    return "\n".join(lines)


def read_quaternions(path: Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Header stamps (s) and quaternions (w, x, y, z) of a QuaternionStamped topic in a bag."""
    from rosbags.highlevel import AnyReader
    with AnyReader([Path(path)], default_typestore=_typestore()) as r:
        conns = [c for c in r.connections if c.topic == topic]
        if not conns:
            raise LogFormatError(path, topic, f"expected topic {topic} in the bag, found "
                                              f"{sorted({c.topic for c in r.connections})}")
        t, q = [], []
        for conn, _, raw in r.messages(connections=conns):
            m = r.deserialize(raw, conn.msgtype)
            t.append(seconds_from_stamp(m.header.stamp.sec, m.header.stamp.nanosec))
            q.append((m.quaternion.w, m.quaternion.x, m.quaternion.y, m.quaternion.z))
    order = np.argsort(t, kind="stable")
    return np.asarray(t)[order], np.asarray(q, dtype=float).reshape(-1, 4)[order]


def evaluate_bag(path: Path, estimate_topic: str = ORIENTATION, truth_topic: str = VICON):
    """(yaw aligned, raw) accuracy of the estimate topic against the truth topic of a bag."""
    from ukf_orientation_node.evaluation import accuracy
    t_est, q_est = read_quaternions(path, estimate_topic)
    t_true, q_true = read_quaternions(path, truth_topic)
    if len(t_est) == 0 or len(t_true) < 2:
        raise LogFormatError(path, None, "expected messages on both the estimate and the truth topic")
    keep = np.r_[True, np.diff(t_true) > 0]
    vicon = ViconLog(path=Path(path), rotations=to_matrix(q_true[keep]), t=t_true[keep],
                     valid=np.ones(int(keep.sum()), bool))
    return (accuracy(q_est, t_est, vicon, yaw_aligned=True), accuracy(q_est, t_est, vicon, yaw_aligned=False))


@one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ukf_bag", description="Inspect and grade rosbag2 bags")
    sub = parser.add_subparsers(dest="command", required=True)
    p_info = sub.add_parser("info", help="topics, types, counts, duration")
    p_info.add_argument("bag", type=Path)
    p_eval = sub.add_parser("evaluate", help="RMSE of an orientation topic against Vicon")
    p_eval.add_argument("bag", type=Path)
    p_eval.add_argument("--estimate-topic", default=ORIENTATION)
    p_eval.add_argument("--truth-topic", default=VICON)
    args = parser.parse_args(argv)
    if args.command == "info":
        print(bag_info(args.bag))
    else:
        from ukf_orientation_node.evaluation import markdown_table
        aligned, raw = evaluate_bag(args.bag, args.estimate_topic, args.truth_topic)
        print(markdown_table([(str(args.bag), aligned), (str(args.bag), raw)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Bags: batch results written as rosbag2, ``ros2 bag info``-like summaries, and grading from a bag.

Console script ``ukf_bag``::

    ukf_bag info BAG                 topics, types, counts, duration
    ukf_bag evaluate BAG             RMSE of /orientation against /vicon/orientation
    ukf_bag reindex BAG              rebuild metadata.yaml of a bag whose recording was killed
"""
from __future__ import annotations

import argparse
import contextlib
import struct
import sys
from pathlib import Path
from collections.abc import Sequence

import numpy as np

from imu_replay_node import topics
from imu_replay_node.errors import LogFormatError, one_line_errors
from imu_replay_node.logs import SiLog, ViconLog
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
    from rosbags.rosbag2 import StoragePlugin, Writer

    from ukf_orientation_node.recorder import qos_from_rclpy

    if Path(path).exists():
        raise LogFormatError(path, None, "bag already exists; refusing to overwrite it")
    ts = _typestore()
    qos = [qos_from_rclpy(QoSProfile(depth=100))]
    out = result.output
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    # built in a hidden folder next to the destination and renamed into place when complete: an
    # interrupted or failed write leaves no half bag under the final name
    import shutil
    import tempfile
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    try:
        counts = _write_batch_bag_to(staging / path.name, Writer, plugin, ts, qos, result, out, vicon, frame_id,
                                     accel_variance, gyro_variance, config_world_frame, position_variance)
        (staging / path.name).rename(path)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return counts


def _write_batch_bag_to(path, Writer, plugin, ts, qos, result, out, vicon, frame_id, accel_variance, gyro_variance,
                        config_world_frame, position_variance) -> dict[str, int]:
    from rclpy.serialization import serialize_message

    from imu_replay_node.messages import raw_imu_message, vicon_message
    from imu_replay_node.quaternion import from_matrix
    from ukf_orientation_node.messages import filter_messages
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


def check_bag(path: Path) -> None:
    """Raise one :class:`LogFormatError` line if ``path`` is not something AnyReader can open as a
    bag: missing, a file that is not ``.mcap``, a folder without ``metadata.yaml`` (then the line
    says which storage files it found and how to recover them)."""
    path = Path(path)
    if not path.exists():
        raise LogFormatError(path, None, "bag not found (no such file or folder)")
    if path.is_file():
        if path.suffix != ".mcap":
            raise LogFormatError(path, None, "is a file, not a rosbag2 bag; expected a bag folder (with "
                                             "metadata.yaml) or a .mcap file")
        return
    if not path.is_dir():
        raise LogFormatError(path, None, "is not a regular file or folder; expected a rosbag2 bag folder")
    if (path / "metadata.yaml").is_file():
        return
    mcaps, db3s = sorted(path.glob("*.mcap")), sorted(path.glob("*.db3"))
    if mcaps:
        sizes = ", ".join(f"{p.name} ({p.stat().st_size} bytes)" for p in mcaps)
        raise LogFormatError(path, None, f"no metadata.yaml (the recording did not finish: killed or disk "
                                         f"full); found {sizes}; rebuild it with: ukf_bag reindex {path}")
    if db3s:
        raise LogFormatError(path, None, f"no metadata.yaml (the recording did not finish); found "
                                         f"{', '.join(p.name for p in db3s)} (sqlite3; holds what was committed); "
                                         f"rebuild it with: ukf_bag reindex {path}")
    raise LogFormatError(path, None, "not a rosbag2 bag: no metadata.yaml and no .mcap or .db3 file in the folder")


@contextlib.contextmanager
def _reader(path: Path):
    """Open AnyReader on a checked bag; its open errors as one LogFormatError line."""
    from rosbags.highlevel import AnyReader
    check_bag(path)
    reader = AnyReader([Path(path)], default_typestore=_typestore())
    try:
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises assorted types on broken bags
        detail = " ".join(str(exc).split()) or type(exc).__name__
        hint = f"; if it was cut off, try: ukf_bag reindex {path}" if Path(path).is_dir() else ""
        raise LogFormatError(path, None, f"not a readable rosbag2 bag ({detail}){hint}") from None
    try:
        yield reader
    finally:
        reader.close()


def bag_info(path: Path) -> str:
    """Summary like ``ros2 bag info``: storage, duration, and per topic its type and count."""
    path = Path(path)
    with _reader(path) as r:
        lines = [f"bag:       {path}",
                 f"duration:  {(r.end_time - r.start_time) * 1e-9:.3f} s" if r.message_count else "duration:  0 s",
                 f"start:     {r.start_time * 1e-9:.3f} (unix s)" if r.message_count else "start:     -",
                 f"messages:  {r.message_count}", "topics:"]
        for c in sorted(r.connections, key=lambda c: c.topic):
            lines.append(f"  {c.topic:<22} {c.msgtype:<42} {c.msgcount:8d} msgs")
    return "\n".join(lines)


def read_quaternions(path: Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Header stamps (s) and quaternions (w, x, y, z) of a QuaternionStamped topic in a bag."""
    with _reader(path) as r:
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


def read_imu(path: Path, topic: str = RAW) -> SiLog:
    """The ``sensor_msgs/Imu`` samples of ``topic`` in a bag (a folder, or a bare ``.mcap``) as an
    :class:`~imu_replay_node.logs.SiLog`: header stamps (s), angular velocity (rad/s) and linear
    acceleration (m/s^2), in stamp order; the everyday case of filtering a recorded robot offline.
    Samples with non-finite values or a repeated stamp are dropped (as the node drops them). The
    whole topic in memory (56 B per sample); :func:`ukf_orientation_node.bag_reader.imu_chunks`
    reads it in chunks."""
    from ukf_orientation_node.bag_reader import read_imu_arrays
    t, gyro, accel = read_imu_arrays(path, topic)
    return SiLog(path=Path(path), t=t, gyro=gyro, accel=accel)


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


def _mcap_records(path: Path):
    """(schemas, channels, messages) of an mcap file read front to back; a file cut off by a
    SIGKILL or a full disk ends at its last complete record (completed chunks only)."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    schemas, channels, messages = {}, {}, []
    complete = False
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Message):
                    messages.append((record.channel_id, record.log_time, record.data))
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
            complete = True
        except (McapError, EOFError, ValueError, struct.error, OSError):
            pass
    return schemas, channels, messages, complete


def _db3_records(path: Path):
    """(channels, messages, complete) of a rosbags/rosbag2 sqlite3 file: what was committed (opened
    read-write, so that sqlite rolls back a transaction a kill left in its journal)."""
    import sqlite3
    try:
        with contextlib.closing(sqlite3.connect(path)) as conn:
            defs = {}
            with contextlib.suppress(sqlite3.Error):
                defs = {t: (enc, text) for t, enc, text in conn.execute(
                    "select topic_type, encoding, encoded_message_definition from message_definitions")}
            channels = {tid: (name, msgtype, qos, fmt) + defs.get(msgtype, ("", "")) for tid, name, msgtype, fmt, qos
                        in conn.execute("select id, name, type, serialization_format, offered_qos_profiles "
                                        "from topics")}
            messages = conn.execute("select topic_id, timestamp, data from messages order by id").fetchall()
    except sqlite3.Error as exc:
        raise LogFormatError(path, None, f"not a readable sqlite3 bag file ({exc})") from None
    return channels, messages, True


def _mcap_channels(path: Path):
    """(channels, messages, complete) of an mcap file in the form :func:`reindex_bag` writes."""
    schemas, channels, messages, complete = _mcap_records(path)
    out = {}
    for cid, ch in channels.items():
        schema = schemas.get(ch.schema_id)
        out[cid] = (ch.topic, schema.name if schema else "", ch.metadata.get("offered_qos_profiles", ""),
                    ch.message_encoding or "cdr", schema.encoding if schema else "",
                    schema.data.decode() if schema else "")
    return out, messages, complete


def reindex_bag(path: Path) -> tuple[dict[str, int], bool]:
    """Rebuild a bag folder that has no ``metadata.yaml`` (recorder SIGKILLed, disk full), like
    ``ros2 bag reindex``. mcap: the readable records (every completed chunk) are written to a new,
    complete ``.mcap`` (a cut-off file has no summary, which the ``mcap`` reader needs); sqlite3:
    the committed messages go to a new ``.db3``. Both with ``metadata.yaml`` (rosbags Writer,
    version 9), so AnyReader and the ``mcap`` readers open the bag; the original file is kept as
    ``<name>.orig``. Returns (messages per topic, whether the original file was complete)."""
    import shutil
    import tempfile

    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.metadata import parse_qos
    path = Path(path)
    if not path.exists():
        raise LogFormatError(path, None, "bag not found (no such folder)")
    if not path.is_dir():
        raise LogFormatError(path, None, "is not a folder; expected a rosbag2 bag folder holding a .mcap or .db3 file")
    if (path / "metadata.yaml").exists():
        raise LogFormatError(path, None, "already has a metadata.yaml; nothing to reindex")
    files = sorted(path.glob("*.mcap")) + sorted(path.glob("*.db3"))
    if len(files) != 1:
        raise LogFormatError(path, None, f"expected one .mcap or .db3 file, found {len(files)}"
                                         + (f" ({', '.join(f.name for f in files)})" if files else ""))
    source = files[0]
    mcap = source.suffix == ".mcap"
    channels, messages, complete = (_mcap_channels if mcap else _db3_records)(source)
    if not channels:
        raise LogFormatError(source, None, "no readable topic records (cut off before the first chunk or "
                                           "commit); nothing to recover")
    ts = _typestore()
    staging = Path(tempfile.mkdtemp(prefix=".reindex-", dir=path))
    counts: dict[str, int] = {}
    try:
        target = staging / path.name
        plugin = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
        with Writer(target, version=9, storage_plugin=plugin) as w:
            conns = {}
            for cid, (topic, msgtype, qos_text, fmt, encoding, msgdef) in sorted(channels.items()):
                try:
                    qos = parse_qos(qos_text) if qos_text else []
                except Exception:  # noqa: BLE001 - keep the data even if the QoS text is odd
                    qos = []
                if msgtype not in ts.fielddefs and msgdef:
                    from rosbags.typesys import get_types_from_idl, get_types_from_msg
                    ts.register(get_types_from_msg(msgdef, msgtype) if encoding == "ros2msg"
                                else get_types_from_idl(msgdef))
                conns[cid] = w.add_connection(topic, msgtype, typestore=ts, offered_qos_profiles=qos,
                                              serialization_format=fmt or "cdr")
                counts[topic] = 0
            for cid, log_time, data in messages:
                if cid in conns:
                    w.write(conns[cid], log_time, data)
                    counts[channels[cid][0]] += 1
        new_file = target / f"{path.name}{source.suffix}"
        source.rename(source.with_name(source.name + ".orig"))
        new_file.rename(path / new_file.name)
        (target / "metadata.yaml").rename(path / "metadata.yaml")
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return counts, complete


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
    p_re = sub.add_parser("reindex", help="rebuild metadata.yaml (and a complete .mcap) of a bag whose "
                                          "recording was killed")
    p_re.add_argument("bag", type=Path)
    args = parser.parse_args(argv)
    if args.command == "info":
        print(bag_info(args.bag))
    elif args.command == "reindex":
        counts, complete = reindex_bag(args.bag)
        print(f"reindexed {args.bag}: {sum(counts.values())} messages ("
              + ", ".join(f"{t} {n}" for t, n in counts.items()) + ")"
              + ("" if complete else "; the original file was cut off") + "; it is kept as *.mcap.orig "
              "(delete it once the bag reads well)")
    else:
        from ukf_orientation_node.evaluation import markdown_table
        aligned, raw = evaluate_bag(args.bag, args.estimate_topic, args.truth_topic)
        print(markdown_table([(str(args.bag), aligned), (str(args.bag), raw)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

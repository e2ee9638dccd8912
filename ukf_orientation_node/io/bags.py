"""Writing rosbag2 bags with ``rosbags``: a batch result as the nodes would publish it, the QoS
profiles a bag stores, and the re-indexing of a bag whose recording was cut off (``ukf_bag reindex``).
Reading bags: :mod:`ukf_orientation_node.io.bag_reader`; the ``ukf_bag`` tool:
:mod:`ukf_orientation_node.offline.bag_tool`.
"""
from __future__ import annotations

import contextlib
import functools
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from imu_replay_node.common.errors import LogFormatError
from imu_replay_node.ros import topics
from imu_replay_node.sensor.logs import ViconLog
from ukf_orientation_node.core.ukf import FilterOutput
from ukf_orientation_node.io.bag_reader import typestore

#: Absolute topic names as a bag stores them.
RAW, FILTERED, ORIENTATION, POSE, VICON = ("/" + t for t in (topics.IMU_RAW, topics.IMU_FILTERED, topics.ORIENTATION,
                                                          topics.POSE, topics.VICON))


def qos_from_rclpy(p):
    """rclpy QoSProfile -> rosbags Qos (for a bag's offered_qos_profiles)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def t(d):
        return QosTime(*divmod(d.nanoseconds, 10 ** 9))
    return Qos(QosHistory[p.history.name], p.depth, QosReliability[p.reliability.name],
               QosDurability[p.durability.name], t(p.deadline), t(p.lifespan),
               QosLiveliness[p.liveliness.name], t(p.liveliness_lease_duration), p.avoid_ros_namespace_conventions)


@dataclass(frozen=True)
class BagFrames:
    """How :func:`write_batch_bag` fills what the nodes take from their parameters: the frame ids
    (``fixed_frame`` of orientation, pose and Vicon; ``frame_id`` of the IMU messages), the pose's
    position variance (m^2) and the raw IMU messages' covariance diagonals ((m/s^2)^2, (rad/s)^2)."""

    fixed_frame: str = "odom"
    frame_id: str = "imu_link"
    position_variance: float = 1.0e6
    accel_variance: tuple[float, float, float] = (0.01, 0.01, 0.01)
    gyro_variance: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)


#: Byte offset of ``uncompressed_crc`` in an mcap Chunk record (opcode u8, length u64, message
#: start and end time u64, uncompressed size u64).
_CHUNK_CRC_AT = 33


@functools.cache
def _writer_class():
    """rosbags' Writer with an mcap storage whose chunks carry the CRC32 of their records (rosbags
    writes 0, "not computed", so a flipped bit would pass every reader)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.storage_mcap import McapWriter

    class CheckedMcapWriter(McapWriter):
        def close_chunk(self) -> None:
            crc = zlib.crc32(self.chunk.bio.getbuffer())
            start = self.bio.tell()
            super().close_chunk()
            end = self.bio.tell()
            self.bio.seek(start + _CHUNK_CRC_AT)
            self.bio.write(struct.pack("<I", crc))
            self.bio.seek(end)

    class BagWriter(Writer):
        STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: CheckedMcapWriter}

    return BagWriter


def bag_writer(path: Path, storage: str = "mcap"):
    """A rosbags ``Writer`` (metadata version 9, Jazzy) for a new bag folder ``path``; storage
    ``mcap`` (chunks with CRCs, checked by every reader) or ``sqlite3``. Not yet opened."""
    from rosbags.rosbag2 import StoragePlugin
    return _writer_class()(Path(path), version=9,
                           storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)


def write_batch_bag(path: Path, output: FilterOutput, accel: np.ndarray, gyro: np.ndarray,
                    vicon: ViconLog | None = None, frames: BagFrames = BagFrames(),
                    storage: str = "mcap") -> dict[str, int]:
    """Write a batch result as the nodes would publish it: imu/data_raw (the calibrated ``accel``
    m/s^2 and ``gyro`` rad/s, body frame), orientation, imu/data, pose (from ``output``) and
    vicon/orientation. Bag timestamps are the header stamps. Returns messages per topic."""
    import shutil
    import tempfile

    if Path(path).exists():
        raise LogFormatError(path, None, "bag already exists; refusing to overwrite it")
    # built in a hidden folder next to the destination and renamed into place when complete: an
    # interrupted or failed write leaves no half bag under the final name
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    try:
        with bag_writer(staging / path.name, storage) as writer:
            counts = _write_messages(writer, output, accel, gyro, vicon, frames)
        (staging / path.name).rename(path)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return counts


def _write_messages(writer, output: FilterOutput, accel: np.ndarray, gyro: np.ndarray, vicon: ViconLog | None,
                    frames: BagFrames) -> dict[str, int]:
    """The messages of :func:`write_batch_bag`, in time order, into an open rosbags ``writer``."""
    from rclpy.qos import QoSProfile
    from rclpy.serialization import serialize_message

    from imu_replay_node.ros.messages import raw_imu_message, vicon_message
    from imu_replay_node.sensor.quaternion import from_matrix
    from ukf_orientation_node.io.messages import filter_messages
    ts = typestore()
    qos = [qos_from_rclpy(QoSProfile(depth=100))]
    types = {RAW: "sensor_msgs/msg/Imu", ORIENTATION: "geometry_msgs/msg/QuaternionStamped",
             FILTERED: "sensor_msgs/msg/Imu", POSE: "geometry_msgs/msg/PoseWithCovarianceStamped"}
    if vicon is not None:
        types[VICON] = "geometry_msgs/msg/QuaternionStamped"
    conns = {name: writer.add_connection(name, msgtype, typestore=ts, offered_qos_profiles=qos)
             for name, msgtype in types.items()}
    counts = {name: 0 for name in conns}
    events = [(float(t), 0, k) for k, t in enumerate(output.t)]
    if vicon is not None:
        vq = from_matrix(vicon.rotations[vicon.valid])
        events += [(float(t), 1, k) for k, t in enumerate(vicon.t[vicon.valid])]
    events.sort()
    accel_variance, gyro_variance = np.asarray(frames.accel_variance), np.asarray(frames.gyro_variance)
    for t, kind, k in events:
        ns = int(round(t * 1e9))
        if kind == 0:
            raw = raw_imu_message(t, frames.frame_id, accel[k], gyro[k], accel_variance, gyro_variance)
            msgs = ((RAW, raw),) + tuple(zip(
                (ORIENTATION, FILTERED, POSE),
                filter_messages(raw.header, output.q[k], output.omega[k], output.covariance[k], raw,
                                frames.fixed_frame, frames.position_variance)))
        else:
            msgs = ((VICON, vicon_message(t, frames.fixed_frame, vq[k])),)
        for name, msg in msgs:
            writer.write(conns[name], ns, serialize_message(msg))
            counts[name] += 1
    return counts


def _mcap_records(path: Path):
    """(schemas, channels, messages, complete, damaged chunks) of an mcap file read front to back,
    chunk by chunk: a chunk whose CRC or records are wrong is left out (counted) and reading goes
    on; a file cut off by a SIGKILL or a full disk, or a record that cannot be framed, ends the
    read there (completed chunks only)."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk
    schemas, channels, messages = {}, {}, []
    complete, damaged = False, 0

    def take(record) -> None:
        if isinstance(record, Message):
            messages.append((record.channel_id, record.log_time, record.data))
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record

    with path.open("rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False, emit_chunks=True).records:
                if not isinstance(record, Chunk):
                    take(record)
                    continue
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except (McapError, EOFError, ValueError, struct.error, OSError, RuntimeError):
                    damaged += 1
                    continue
                for r in inner:
                    take(r)
            complete = True
        except (McapError, EOFError, ValueError, struct.error, OSError, RuntimeError):
            pass
    return schemas, channels, messages, complete, damaged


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
    return channels, messages, True, 0


def _mcap_channels(path: Path):
    """(channels, messages, complete, damaged chunks) of an mcap file in the form :func:`reindex_bag` writes."""
    schemas, channels, messages, complete, damaged = _mcap_records(path)
    out = {}
    for cid, ch in channels.items():
        schema = schemas.get(ch.schema_id)
        out[cid] = (ch.topic, schema.name if schema else "", ch.metadata.get("offered_qos_profiles", ""),
                    ch.message_encoding or "cdr", schema.encoding if schema else "",
                    schema.data.decode() if schema else "")
    return out, messages, complete, damaged


class Reindexed(NamedTuple):
    """What :func:`reindex_bag` rebuilt."""

    counts: dict[str, int]      # messages per topic in the rebuilt bag (read back and verified)
    complete: bool              # the original file was readable to its end
    damaged_chunks: int         # mcap chunks left out: CRC mismatch or unreadable records
    kept_as: Path               # the original storage file, renamed


#: Files sqlite keeps beside a database (a rollback journal, write-ahead log): they belong to the
#: original and move with it, never left beside the rebuilt file.
_SQLITE_SIDE_FILES = ("-journal", "-wal", "-shm")


def reindex_bag(path: Path, force: bool = False) -> Reindexed:
    """Rebuild a bag folder whose ``metadata.yaml`` is missing (recorder SIGKILLed, disk full) or,
    with ``force``, untrustworthy (a damaged file), like ``ros2 bag reindex``. mcap: every readable
    chunk (CRC checked; a damaged one is left out and counted) goes to a new, complete ``.mcap``;
    sqlite3: the committed messages go to a new ``.db3``. Both with ``metadata.yaml`` (version 9),
    read back and counted before they replace anything; the original file is kept as
    ``<name>.orig`` (an old ``metadata.yaml`` as ``metadata.yaml.orig``)."""
    import shutil
    import tempfile

    from rosbags.rosbag2.metadata import parse_qos
    path = Path(path)
    if not path.exists():
        raise LogFormatError(path, None, "bag not found (no such folder)")
    if not path.is_dir():
        raise LogFormatError(path, None, "is not a folder; expected a rosbag2 bag folder holding a .mcap or .db3 file")
    metadata = path / "metadata.yaml"
    if metadata.exists() and not force:
        raise LogFormatError(path, None, "already has a metadata.yaml; nothing to reindex (a damaged bag: "
                                         "ukf_bag reindex --force rebuilds it from its storage file)")
    files = sorted(path.glob("*.mcap")) + sorted(path.glob("*.db3"))
    if len(files) != 1:
        raise LogFormatError(path, None, f"expected one .mcap or .db3 file, found {len(files)}"
                                         + (f" ({', '.join(f.name for f in files)})" if files else ""))
    source = files[0]
    kept = source.with_name(source.name + ".orig")
    for old in (kept, metadata.with_name("metadata.yaml.orig") if metadata.exists() else None):
        if old is not None and old.exists():
            raise LogFormatError(path, None, f"{old.name} is there from an earlier reindex; move it away first")
    mcap = source.suffix == ".mcap"
    channels, messages, complete, damaged = (_mcap_channels if mcap else _db3_records)(source)
    if not channels:
        raise LogFormatError(source, None, "no readable topic records (cut off before the first chunk or "
                                           "commit); nothing to recover")
    ts = typestore()
    staging = Path(tempfile.mkdtemp(prefix=".reindex-", dir=path))
    counts: dict[str, int] = {}
    try:
        target = staging / path.name
        with bag_writer(target, "mcap" if mcap else "sqlite3") as w:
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
        _verify(target, counts)
        new_file = target / f"{path.name}{source.suffix}"
        source.rename(kept)
        for suffix in _SQLITE_SIDE_FILES:
            side = source.with_name(source.name + suffix)
            if side.exists():
                side.rename(kept.with_name(kept.name + suffix))
        if metadata.exists():
            metadata.rename(metadata.with_name("metadata.yaml.orig"))
        new_file.rename(path / new_file.name)
        (target / "metadata.yaml").rename(metadata)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return Reindexed(counts, complete, damaged, kept)


def _verify(bag: Path, counts: dict[str, int]) -> None:
    """Read the rebuilt ``bag`` back, every message (CRCs checked), and compare the counts per topic."""
    from ukf_orientation_node.io.bag_reader import checked_messages, open_reader
    got = dict.fromkeys(counts, 0)
    with open_reader(bag) as r:
        for conn, _, _ in checked_messages(r, list(r.connections), bag):
            got[conn.topic] = got.get(conn.topic, 0) + 1
    if got != counts:
        raise LogFormatError(bag, None, f"the rebuilt bag reads back {got}, expected {counts}; nothing replaced")

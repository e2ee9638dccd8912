"""Reading rosbag2 bags: opening and summarising them, and a topic in chunks of numpy arrays:
``sensor_msgs/Imu`` (and ``MagneticField``) samples of a bag of any length in time and memory
linear in the bag, with small constants.

Why not rosbags' deserialiser: turning each message into a Python object and a row of a Python
list costs about 14 us and 440 B per message (``benchmarks/results.md``, long_logs). Here the
serialized CDR bytes of many messages are read at once with numpy
(:func:`ukf_orientation_node.io.cdr.parse_imu_rows`, the vectorised :func:`~ukf_orientation_node.io.cdr.parse_imu`):

* **mcap** (a bag folder of ``.mcap`` files, or a bare ``.mcap``): the file's summary gives the
  chunks; each chunk is read, decompressed (none, zstd, lz4) and checked against its CRC, and the
  topic's message records are located in it (in one vectorised step when the chunk holds only
  that topic's messages of one size, else by a walk over the record headers). Messages come in
  the order rosbags' reader gives them (log time, stable).
* **anything else** (sqlite3, compressed bags, mcap without a summary or with overlapping chunks):
  rosbags' reader hands over the raw bytes (no deserialisation), in batches.

Samples come as the bag holds them, in order of arrival (log time), each with its header stamp and
its log (receive) time, nothing dropped or reordered: what to do with a bad value or stamp is the
input rules' business (``kernels._admit``), the same for the batch as for the node, which sees the
messages in that order too.
"""
from __future__ import annotations

import contextlib
import struct
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path, PurePath
from typing import NamedTuple, TypeVar

import numpy as np

from imu_replay_node.common.errors import LogFormatError
from imu_replay_node.sensor.logs import SiLog, ViconLog
from imu_replay_node.sensor.quaternion import to_matrix
from imu_replay_node.sensor.stamps import seconds_from_stamp, seconds_from_stamps
from ukf_orientation_node.io import cdr
from ukf_orientation_node.io.streaming import Chunk, read_ahead

#: Samples per chunk handed on (as :data:`ukf_orientation_node.io.streaming.CHUNK`).
CHUNK = 65_536
#: Messages per batch taken from rosbags' reader (the path for sqlite3 and unusual mcap files).
RAW_BATCH = 16_384

IMU_TYPE = "sensor_msgs/msg/Imu"
MAGNETIC_FIELD_TYPE = "sensor_msgs/msg/MagneticField"

#: Samples of a topic: header stamps (n,) s and log (receive) times (n,) s first, then the value
#: arrays (n, 3) of the message type.
Columns = list[np.ndarray]
R = TypeVar("R")


class _Kind(NamedTuple):
    msgtype: str
    what: str                                             # "IMU", "MagneticField": for messages
    minimum: int                                          # samples a usable topic has at least
    parse_rows: Callable[[np.ndarray], tuple | None]      # (n, size) uint8 -> (sec, nanosec, *values)
    parse_one: Callable[[bytes], tuple]                   # raw -> (sec, nanosec, (values...))


def _imu_one(raw: bytes) -> tuple:
    s = cdr.parse_imu(raw)
    return s.sec, s.nanosec, (s.gyro, s.accel)


def _mag_one(raw: bytes) -> tuple:
    sec, nanosec, field = cdr.parse_magnetic_field(raw)
    return sec, nanosec, (field,)


IMU = _Kind(IMU_TYPE, "IMU", 2, cdr.parse_imu_rows, _imu_one)
MAGNETIC_FIELD = _Kind(MAGNETIC_FIELD_TYPE, "MagneticField", 1, cdr.parse_magnetic_field_rows, _mag_one)


# -- mcap, read directly ------------------------------------------------------------------------------
class _ChunkIndex(NamedTuple):
    start_time: int
    end_time: int
    offset: int
    length: int
    compression: str
    indexed: frozenset[int]          # channels with a message index for this chunk (empty: unknown)


_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_FOOTER = struct.Struct("<BQQQI")        # opcode 0x02, length 20, summary start, summary offset start, crc
_MAGIC = b"\x89MCAP0\r\n"


class _NotSimple(Exception):
    """The mcap file needs rosbags' general reader (no summary, overlapping chunks, a compression
    without its module)."""


def _string(buf: bytes | memoryview, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    return bytes(buf[off + 4:off + 4 + n]).decode("utf-8", "replace"), off + 4 + n


def _mcap_plan(path: Path, topic: str) -> tuple[set[int], list[_ChunkIndex]]:
    """Channel ids of ``topic`` and the chunks of an mcap file, in the order rosbags reads them
    (message start time, then file offset), from the file's summary section."""
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        if size < 2 * len(_MAGIC) + _FOOTER.size:
            raise _NotSimple
        f.seek(size - len(_MAGIC) - _FOOTER.size)
        tail = f.read(_FOOTER.size + len(_MAGIC))
        op, length, summary_start, summary_offset_start, _ = _FOOTER.unpack_from(tail)
        if op != 0x02 or length != 20 or tail[-8:] != _MAGIC or summary_start == 0:
            raise _NotSimple
        end = summary_offset_start or size - len(_MAGIC) - _FOOTER.size
        f.seek(summary_start)
        summary = f.read(end - summary_start)
    channels: set[int] = set()
    chunks: list[_ChunkIndex] = []
    off = 0
    while off + 9 <= len(summary):
        op, (length,) = summary[off], _U64.unpack_from(summary, off + 1)
        rec = memoryview(summary)[off + 9:off + 9 + length]
        if op == 0x04:                                   # Channel: id, schema id, topic, ...
            (cid,) = _U16.unpack_from(rec, 0)
            if _string(rec, 4)[0] == topic:
                channels.add(cid)
        elif op == 0x08:                                 # ChunkIndex
            start, stop, offset, chunk_length = struct.unpack_from("<QQQQ", rec, 0)
            (index_bytes,) = _U32.unpack_from(rec, 32)
            indexed = frozenset(cid for cid, _ in struct.iter_unpack("<HQ", rec[36:36 + index_bytes]))
            compression, _ = _string(rec, 36 + index_bytes + 8)
            chunks.append(_ChunkIndex(start, stop, offset, chunk_length, compression, indexed))
        off += 9 + length
    if not chunks:
        raise _NotSimple
    chunks.sort(key=lambda c: (c.start_time, c.offset))
    for a, b in zip(chunks, chunks[1:]):
        # rosbags merges chunks by log time: file order only when they do not overlap in time
        if b.start_time < a.end_time or (b.start_time == a.end_time and b.offset < a.offset):
            raise _NotSimple
    return channels, chunks


def _decompressor(compression: str) -> Callable[[bytes], bytes]:
    """The decompression function of an mcap chunk compression (from the modules rosbags reads them
    with); :class:`_NotSimple` if it is unknown or its module is missing."""
    import importlib
    modules = {"zstd": ("compression.zstd", "backports.zstd", "zstandard"), "lz4": ("lz4.frame",)}
    for name in modules.get(compression, ()):
        try:
            return importlib.import_module(name).decompress
        except ImportError:
            continue
    raise _NotSimple


def _decompress(data: memoryview, compression: str) -> bytes | memoryview:
    return data if compression == "" else _decompressor(compression)(bytes(data))


def _damaged_chunk(path: Path, offset: int, why: str) -> LogFormatError:
    """One line for a damaged mcap chunk: where it is, why, and how to recover the rest."""
    folder = path.parent if (path.parent / "metadata.yaml").is_file() else None
    hint = f"; recover the readable chunks with: ukf_bag reindex --force {folder}" if folder else ""
    return LogFormatError(path, None, f"damaged mcap chunk at byte {offset} ({why}){hint}")


def _chunk_messages(f, chunk: _ChunkIndex, channels: set[int], path: Path
                    ) -> tuple[bytes | memoryview, np.ndarray, np.ndarray, np.ndarray] | None:
    """(records, data starts, data sizes, log times in ns) of the channels' messages in one chunk,
    in log-time order."""
    f.seek(chunk.offset)
    data = memoryview(f.read(chunk.length))
    try:
        if data[0] != 0x06:
            raise ValueError(f"no chunk record at byte {chunk.offset}")
        _, _, usize, crc = struct.unpack_from("<QQQI", data, 9)
        compression, off = _string(data, 37)
        (rlen,) = _U64.unpack_from(data, off)
        records = _decompress(data[off + 8:off + 8 + rlen], compression)
    except (ValueError, struct.error, IndexError) as exc:
        raise _damaged_chunk(path, chunk.offset, str(exc)) from None
    except _NotSimple:
        raise
    except Exception as exc:  # noqa: BLE001 - decompressors raise their own types
        raise _damaged_chunk(path, chunk.offset, f"{type(exc).__name__}: {exc}") from None
    if len(records) != usize:
        raise _damaged_chunk(path, chunk.offset, f"{len(records)} bytes of records, the chunk says {usize}")
    if crc and zlib.crc32(records) != crc:
        raise _damaged_chunk(path, chunk.offset, "CRC mismatch")
    starts = _message_records(records, channels, chunk.offset, path)
    if starts is None:
        return None
    rec, length, log_time = starts
    log_time = log_time.view(np.int64)
    if log_time.size > 1 and np.any(np.diff(log_time) < 0):
        order = np.argsort(log_time, kind="stable")     # rosbags sorts a chunk by log time
        rec, length, log_time = rec[order], length[order], log_time[order]
    return records, rec + 31, length - 22, log_time


def _message_records(records: bytes | memoryview, channels: set[int], where: int, path: Path
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Record offsets, record lengths and log times of the channels' Message records (opcode 5:
    channel u16, sequence u32, log time u64, publish time u64, data) in a chunk's records; None if
    there are none."""
    buf = np.frombuffer(records, np.uint8)
    size = buf.size
    unpack = _U64.unpack_from
    corrupt = _damaged_chunk(path, where, "a record runs past its end")
    off = 0
    try:
        # up to the first message of the channels; if from there on the chunk is one run of
        # messages of one channel and one length (an IMU-only bag), they are found in one step
        while off < size:
            (length,) = unpack(records, off + 1)
            if buf[off] == 0x05 and length >= 22 and _U16.unpack_from(records, off + 9)[0] in channels:
                stride = 9 + length
                m = (size - off) // stride
                if off + m * stride == size:
                    grid = np.lib.stride_tricks.as_strided(buf[off:], shape=(m, 11), strides=(stride, 1),
                                                           writeable=False)
                    if np.all(grid == grid[0]):          # opcode, length and channel alike
                        rec = off + stride * np.arange(m, dtype=np.int64)
                        return rec, np.full(m, length, np.int64), _gather_u64(buf, rec + 15)
                break
            off += 9 + length
        else:
            if off != size:
                raise corrupt
            return None
        starts = []                            # else walk every record header
        off = 0
        while off < size:
            starts.append(off)
            off += 9 + unpack(records, off + 1)[0]
    except struct.error:
        raise corrupt from None
    if off != size:
        raise corrupt
    rec = np.asarray(starts, dtype=np.int64)
    rec = rec[buf[rec] == 0x05]
    length = _gather_u64(buf, rec + 1).astype(np.int64)
    if np.any(length < 22):
        raise _damaged_chunk(path, where, "a message record shorter than its header")
    channel = buf[rec + 9].astype(np.uint16) | (buf[rec + 10].astype(np.uint16) << 8)
    mine = np.isin(channel, np.fromiter(channels, np.uint16, len(channels)))
    rec, length = rec[mine], length[mine]
    if rec.size == 0:
        return None
    return rec, length, _gather_u64(buf, rec + 15)


def _gather_u64(buf: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Little-endian uint64 at byte offsets ``at`` of ``buf``."""
    return np.ascontiguousarray(buf[at[:, None] + np.arange(8)]).view("<u8")[:, 0]


def _mcap_batches(files: list[Path], topic: str) -> Callable[[], Iterator[tuple]]:
    """A generator of (records, data starts, data sizes, log times) per chunk of the files; planned from their
    summaries first, so :class:`_NotSimple` is raised before anything is read if one of them needs
    rosbags' reader."""
    plans = [(f, *_mcap_plan(f, topic)) for f in files]
    for _, _, chunks in plans:
        for c in chunks:
            if c.compression:
                _decompressor(c.compression)         # unknown or its module missing: rosbags' reader

    def batches() -> Iterator[tuple]:
        for f, channels, chunks in plans:
            if not channels:
                continue
            with open(f, "rb") as fh:
                for c in chunks:
                    if c.indexed and not c.indexed & channels:
                        continue                 # indexed, and none of the topic's messages in it
                    got = _chunk_messages(fh, c, channels, f)
                    if got is not None:
                        yield got
    return batches


# -- any bag, through rosbags' reader (raw bytes) ---------------------------------------------------
def _mcap_files(path: Path) -> list[Path] | None:
    """The ``.mcap`` files of a bag in rosbags' reading order, or None if rosbags must read it
    (another storage, compressed files or messages)."""
    if path.is_file():
        return [path] if path.suffix == ".mcap" else None
    try:
        import yaml
        meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        if meta.get("storage_identifier") != "mcap" or (meta.get("compression_mode") or "").lower() not in ("", "none"):
            return None
        files = [path / PurePath(x).name for x in meta["relative_file_paths"]]
    except Exception:  # noqa: BLE001 - rosbags opened it; anything odd goes through rosbags
        return None
    return files if files and all(f.suffix == ".mcap" and f.is_file() for f in files) else None


def _rosbags_batches(reader, conns, path: Path) -> Iterator[tuple]:
    raws: list[bytes] = []
    times: list[int] = []
    for _, log_time, raw in checked_messages(reader, conns, path):
        raws.append(raw)
        times.append(log_time)
        if len(raws) == RAW_BATCH:
            yield _joined(raws, times)
            raws, times = [], []
    if raws:
        yield _joined(raws, times)


def _joined(raws: list[bytes], times: list[int]) -> tuple[bytes, np.ndarray, np.ndarray, np.ndarray]:
    sizes = np.fromiter(map(len, raws), np.int64, len(raws))
    starts = np.zeros(len(raws), np.int64)
    np.cumsum(sizes[:-1], out=starts[1:])
    return b"".join(raws), starts, sizes, np.asarray(times, np.int64)


def _raw_batches(path: Path, topic: str, kind: _Kind) -> Iterator[tuple]:
    """(buffer, data starts, data sizes, log times ns) of ``topic``'s serialized messages, batch by
    batch, in the order rosbags' reader yields them; checks the topic exists with the expected type first."""
    path = Path(path)
    with open_reader(path) as r:
        conns = topic_connections(r, path, topic)
        wrong = [c.msgtype for c in conns if c.msgtype != kind.msgtype]
        if wrong:
            raise LogFormatError(path, topic, f"expected {kind.msgtype}, got {wrong[0]}")
        files = _mcap_files(path)
        batches = None
        if files is not None:
            try:
                batches = _mcap_batches(files, conns[0].topic)
            except _NotSimple:
                batches = None
            except (OSError, ValueError, struct.error):
                batches = None              # rosbags opened it: let its reader say what is wrong
        if batches is None:
            yield from _rosbags_batches(r, conns, path)
            return
    yield from batches()


# -- opening a bag --------------------------------------------------------------------------------------
def typestore():
    """The ROS 2 Jazzy message types (rosbags), as the bags this package writes use them."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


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
def open_reader(path: Path):
    """Open AnyReader on a checked bag; its open errors as one LogFormatError line."""
    from rosbags.highlevel import AnyReader
    check_bag(path)
    reader = AnyReader([Path(path)], default_typestore=typestore())
    try:
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises assorted types on broken bags
        detail = " ".join(str(exc).split()) or type(exc).__name__
        force = "--force " if (Path(path) / "metadata.yaml").is_file() else ""
        hint = f"; if it was cut off or damaged, try: ukf_bag reindex {force}{path}" if Path(path).is_dir() else ""
        raise LogFormatError(path, None, f"not a readable rosbag2 bag ({detail}){hint}") from None
    try:
        yield reader
    finally:
        reader.close()


def resolve_topic(name: str) -> str:
    """A topic name as ROS resolves it in the root namespace, so that the name a node uses matches
    the bag's: ``imu/data_raw``, ``/imu/data_raw`` and ``/imu/data_raw/`` are all ``/imu/data_raw``."""
    name = name.strip().rstrip("/")
    return name if name.startswith("/") else "/" + name


def topic_connections(reader, path: Path, topic: str) -> list:
    """The connections of ``topic`` (resolved as :func:`resolve_topic`) in an open reader; one
    :class:`LogFormatError` line naming the topics there are if it has none."""
    wanted = resolve_topic(topic)
    conns = [c for c in reader.connections if resolve_topic(c.topic) == wanted]
    if not conns:
        raise LogFormatError(path, topic, f"expected topic {wanted} in the bag, found "
                                          f"{sorted({c.topic for c in reader.connections})}")
    return conns


def has_topic(path: Path, topic: str) -> bool:
    """Whether the bag has ``topic`` (resolved as :func:`resolve_topic`)."""
    with open_reader(path) as reader:
        return any(resolve_topic(c.topic) == resolve_topic(topic) for c in reader.connections)


def checked_messages(reader, conns: list, path: Path) -> Iterator[tuple]:
    """``reader.messages(connections=conns)``, a damaged record (rosbags raises assorted types on
    one: a CRC mismatch, a length running past the chunk) as one :class:`LogFormatError` line
    counting the messages read before it."""
    n = 0
    try:
        for item in reader.messages(connections=conns):
            yield item
            n += 1
    except LogFormatError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags' errors on damaged data have no common base
        detail = " ".join(str(exc).split()) or type(exc).__name__
        raise LogFormatError(path, None, f"damaged record after {n} messages of {conns[0].topic} ({detail}); "
                                         f"recover the readable part with: ukf_bag reindex --force {path}") from None


def bag_info(path: Path) -> str:
    """Summary like ``ros2 bag info``: storage, duration, and per topic its type and count."""
    path = Path(path)
    with open_reader(path) as r:
        lines = [f"bag:       {path}",
                 f"duration:  {(r.end_time - r.start_time) * 1e-9:.3f} s" if r.message_count else "duration:  0 s",
                 f"start:     {r.start_time * 1e-9:.3f} (unix s)" if r.message_count else "start:     -",
                 f"messages:  {r.message_count}", "topics:"]
        for c in sorted(r.connections, key=lambda c: c.topic):
            lines.append(f"  {c.topic:<22} {c.msgtype:<42} {c.msgcount:8d} msgs")
    return "\n".join(lines)


#: The message type of the orientation topics :func:`read_quaternions` reads.
QUATERNION_STAMPED = "geometry_msgs/msg/QuaternionStamped"


def read_quaternions(path: Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Header stamps (s) and quaternions (w, x, y, z) of a QuaternionStamped topic in a bag."""
    with open_reader(path) as r:
        conns = topic_connections(r, path, topic)
        wrong = [c.msgtype for c in conns if c.msgtype != QUATERNION_STAMPED]
        if wrong:
            raise LogFormatError(path, topic, f"expected {QUATERNION_STAMPED}, got {wrong[0]}")
        t, q = [], []
        for conn, _, raw in checked_messages(r, conns, path):
            m = r.deserialize(raw, conn.msgtype)
            t.append(seconds_from_stamp(m.header.stamp.sec, m.header.stamp.nanosec))
            q.append((m.quaternion.w, m.quaternion.x, m.quaternion.y, m.quaternion.z))
    order = np.argsort(t, kind="stable")
    return np.asarray(t)[order], np.asarray(q, dtype=float).reshape(-1, 4)[order]



def read_truth(path: Path, topic: str) -> ViconLog:
    """The truth of a bag (geometry_msgs/QuaternionStamped on ``topic``, body-to-world, e.g. the
    replay's ``/vicon/orientation``) as a :class:`ViconLog` at its header stamps; a repeated or
    older stamp is left out. Fewer than 2 frames is one :class:`LogFormatError` line."""
    t, q = read_quaternions(path, topic)
    keep = np.r_[True, np.diff(t) > 0] if len(t) else np.zeros(0, bool)
    if int(keep.sum()) < 2:
        raise LogFormatError(path, topic, f"expected at least 2 truth messages, got {int(keep.sum())}")
    return ViconLog(path=Path(path), rotations=to_matrix(q[keep]), t=t[keep], valid=np.ones(int(keep.sum()), bool))

def read_imu(path: Path, topic: str) -> SiLog:
    """The ``sensor_msgs/Imu`` samples of ``topic`` in a bag (a folder, or a bare ``.mcap``) as an
    :class:`~imu_replay_node.sensor.logs.SiLog`: header stamps (s), log (receive) times (s), angular
    velocity (rad/s) and linear acceleration (m/s^2), in order of arrival; the everyday case of
    filtering a recorded robot offline. The whole topic in memory (64 B per sample);
    :func:`imu_chunks` reads it in chunks."""
    t, received, gyro, accel = read_imu_arrays(path, topic)
    return SiLog(path=Path(path), t=t, gyro=gyro, accel=accel, received=received)


# -- decoding ---------------------------------------------------------------------------------------------
def _rows(buf: np.ndarray, blob, starts: np.ndarray, size: int) -> np.ndarray:
    """(n, size) uint8 rows of the messages at ``starts``: a strided view where they are evenly
    spaced (one topic per chunk, or joined raw bytes), else a copy."""
    n = starts.size
    if n == 1 or (n > 1 and np.all(np.diff(starts) == starts[1] - starts[0]) and starts[1] - starts[0] >= size):
        stride = int(starts[1] - starts[0]) if n > 1 else size
        return np.lib.stride_tricks.as_strided(buf[int(starts[0]):], shape=(n, size), strides=(stride, 1),
                                               writeable=False)
    mv = memoryview(blob)
    return np.frombuffer(b"".join([mv[s:s + size] for s in starts.tolist()]), np.uint8).reshape(n, size)


def _decode(kind: _Kind, blob, starts: np.ndarray, sizes: np.ndarray, log_times: np.ndarray, first: int,
            path: Path, topic: str) -> Columns:
    """Stamps (s, ``sec + nanosec * 1e-9`` as :func:`~imu_replay_node.sensor.stamps.seconds_from_stamp`),
    log times (s) and values of a batch of serialized messages; a message that is not one of
    ``kind`` is a :class:`LogFormatError` naming its index (``first`` + position) in the topic."""
    n = starts.size
    buf = np.frombuffer(blob, np.uint8)
    sec, nanosec = np.empty(n, np.int64), np.empty(n, np.int64)
    values: list[np.ndarray] | None = None
    if n and np.all(sizes == sizes[0]):
        groups: list[tuple[slice | np.ndarray, int]] = [(slice(None), int(sizes[0]))]
    else:
        groups = [(np.flatnonzero(sizes == s), int(s)) for s in np.unique(sizes)]
    for sel, size in groups:
        st = starts[sel]
        parsed = kind.parse_rows(_rows(buf, blob, st, size)) if size > 0 else None
        if parsed is None:
            parsed = _one_by_one(kind, blob, st, size, np.arange(n)[sel], first, path, topic)
        if values is None:
            values = [np.empty((n,) + p.shape[1:]) for p in parsed[2:]]
        sec[sel], nanosec[sel] = parsed[0], parsed[1]
        for v, p in zip(values, parsed[2:]):
            v[sel] = p
    return [seconds_from_stamps(sec, nanosec), log_times * 1e-9, *(values or [])]


def _one_by_one(kind: _Kind, blob, starts: np.ndarray, size: int, index: np.ndarray, first: int, path: Path,
                topic: str) -> tuple:
    mv = memoryview(blob)
    out = []
    for k, s in zip(index.tolist(), starts.tolist()):
        try:
            out.append(kind.parse_one(bytes(mv[s:s + size])))
        except (ValueError, struct.error) as exc:
            raise LogFormatError(path, topic, f"message {first + k}: expected a serialized {kind.msgtype} "
                                              f"(plain CDR), {exc}") from None
    sec = np.array([o[0] for o in out], np.int64)
    nanosec = np.array([o[1] for o in out], np.int64)
    return (sec, nanosec, *(np.array([o[2][j] for o in out], float).reshape(-1, 3) for j in range(len(out[0][2]))))


def _samples(path: Path, topic: str, kind: _Kind) -> Iterator[Columns]:
    """Stamps, log times and values of ``topic``'s messages, batch by batch, in the bag's (rosbags') order."""
    first = 0
    for blob, starts, sizes, log_times in _raw_batches(path, topic, kind):
        if starts.size:
            yield _decode(kind, blob, starts, sizes, log_times, first, path, topic)
            first += starts.size


# -- whole topics and chunks ----------------------------------------------------------------------------------
def _too_few(path: Path, topic: str, kind: _Kind, n: int) -> LogFormatError:
    return LogFormatError(path, topic, f"expected at least {kind.minimum} {kind.what} message"
                                       f"{'s' if kind.minimum > 1 else ''}, got {n}")


def read_topic(path: Path, topic: str, kind: _Kind) -> Columns:
    """Every sample of ``topic`` (whole bag in memory): stamps (s), log times (s) and values, in
    order of arrival."""
    parts = list(_samples(Path(path), topic, kind))
    if parts:
        cols = [np.concatenate(p) for p in zip(*parts)]
    else:
        cols = [np.empty(0), np.empty(0)] + [np.empty((0, 3))] * (2 if kind is IMU else 1)
    if cols[0].size < kind.minimum:
        raise _too_few(Path(path), topic, kind, cols[0].size)
    return [np.ascontiguousarray(c) for c in cols]


def topic_chunks(path: Path, topic: str, kind: _Kind, chunk: int = CHUNK) -> Iterator[Columns]:
    """``topic``'s samples in chunks of ``chunk`` (the last one shorter): :func:`read_topic` cut
    into pieces, in memory independent of the bag's length."""
    path = Path(path)
    pending: Columns = []
    handed = 0
    for cols in _samples(path, topic, kind):
        pending = [np.concatenate(p) for p in zip(pending, cols)] if pending else cols
        while pending[0].size >= chunk:
            yield [np.ascontiguousarray(c[:chunk]) for c in pending]
            handed += chunk
            pending = [c[chunk:] for c in pending]
    n = pending[0].size if pending else 0
    if handed + n < kind.minimum:
        raise _too_few(path, topic, kind, handed + n)
    if n:
        yield [np.ascontiguousarray(c) for c in pending]


# -- the public API -------------------------------------------------------------------------------------
def read_imu_arrays(path: Path, topic: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A whole ``sensor_msgs/Imu`` topic in order of arrival: header stamps (T,) s, log (receive)
    times (T,) s, angular velocity (T, 3) rad/s, linear acceleration (T, 3) m/s^2; a
    :class:`LogFormatError` naming the bag and topic for anything else."""
    t, received, gyro, accel = read_topic(path, topic, IMU)
    return t, received, gyro, accel


def imu_chunks(path: Path, topic: str, chunk: int = CHUNK
               ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`read_imu_arrays` in chunks of ``chunk`` samples (stamps s, log times s, gyro rad/s,
    accel m/s^2), memory independent of the bag's length."""
    for cols in topic_chunks(path, topic, IMU, chunk):
        yield cols[0], cols[1], cols[2], cols[3]


def read_magnetic_field(path: Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """A whole ``sensor_msgs/MagneticField`` topic: header stamps t (T,) s and the field (T, 3) in
    tesla (body frame), in stamp order, non-finite samples left out (as the node leaves them out:
    they match no IMU sample)."""
    t, _, field = read_topic(path, topic, MAGNETIC_FIELD)
    ok = np.all(np.isfinite(field), axis=1) & np.isfinite(t)
    order = np.argsort(t[ok], kind="stable")
    if not ok.any():
        raise _too_few(Path(path), topic, MAGNETIC_FIELD, 0)
    return t[ok][order], field[ok][order]


def _first_frame_id(path: Path, topic: str, kind: _Kind) -> str:
    for blob, starts, sizes, _ in _raw_batches(path, topic, kind):
        if starts.size:
            try:
                return cdr.header_frame_id(bytes(memoryview(blob)[int(starts[0]):int(starts[0] + sizes[0])]))
            except (KeyError, struct.error):
                return ""           # not plain CDR: unknown, as an empty frame_id
    return ""


def check_same_frame(path: Path, imu_topic: str, mag_topic: str) -> None:
    """Raise one :class:`LogFormatError` line when the first messages of the IMU and magnetometer
    topics name different frame_ids (both set): the field must be given in the IMU's axes (the
    node drops such magnetometer samples with a warning)."""
    imu_frame, mag_frame = _first_frame_id(path, imu_topic, IMU), _first_frame_id(path, mag_topic, MAGNETIC_FIELD)
    if imu_frame and mag_frame and imu_frame != mag_frame:
        raise LogFormatError(path, mag_topic, f"frame_id '{mag_frame}' is not the IMU's '{imu_frame}' (on "
                                              f"{imu_topic}): expected the field in the IMU's axes (rotate it in "
                                              "the driver, or leave out --mag)")


def stream_imu(path: Path, topic: str, consume: Callable[[Iterator[Chunk]], R], chunk: int = CHUNK) -> R:
    """``consume(chunks)`` over the bag's IMU samples in order of arrival (stamps s as the node reads
    them, NaN for an invalid stamp; receive times s, gyro rad/s, accel m/s^2), read ahead in a
    background thread."""
    path = Path(path)
    return consume(read_ahead((Chunk(t, gyro, accel, received=received)
                               for t, received, gyro, accel in imu_chunks(path, topic, chunk)), lambda c: c))

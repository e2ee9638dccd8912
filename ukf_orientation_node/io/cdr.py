"""The filter node's hot path in serialized form: read ``sensor_msgs/Imu`` CDR bytes, write the
three outputs' CDR bytes (no rclpy context needed).

Why: turning a CDR sample into a Python ``Imu`` (the subscription's take) and the three output
messages back into C structs (each ``publish``) cost more than the filter step itself
(``benchmarks/results.md``, node_latency). The node subscribes with ``raw=True`` and publishes
``bytes``; this module reads the handful of fields the filter needs with ``struct`` and writes
the outputs with precompiled ``struct.Struct``\\ s. The values are the very floats
:func:`ukf_orientation_node.io.messages.filter_messages` puts into the message objects
(``test/test_overload.py`` checks that both decode to equal messages).

Layout (plain CDR, XCDR1, what Fast DDS sends for ROS 2 Jazzy): a 4-byte encapsulation header
(``00 01 00 00`` little-endian, ``00 00 ..`` big-endian), then the fields in order, each aligned
to its size counted from the end of that header. ``std_msgs/Header`` is ``int32 sec, uint32
nanosec, uint32 n, n bytes of frame_id including its NUL``; every later field of the three types
here is a float64, so after the header comes one run of doubles starting at the next multiple of 8.
"""
from __future__ import annotations

import struct
import sys

import numpy as np

#: Encapsulation header of plain little-endian CDR (what ``serialize_message`` writes on x86).
CDR_LE = b"\x00\x01\x00\x00"
_HEAD = {b"\x00\x01": struct.Struct("<iII"), b"\x00\x00": struct.Struct(">iII")}
# angular_velocity (3 doubles at +104 from orientation), its covariance (9), linear_acceleration (3)
_GYRO_ACCEL = {b"\x00\x01": struct.Struct("<3d72x3d"), b"\x00\x00": struct.Struct(">3d72x3d")}
_QUAT = {b"\x00\x01": struct.Struct("<4d"), b"\x00\x00": struct.Struct(">4d")}
_VEC3 = {b"\x00\x01": struct.Struct("<3d"), b"\x00\x00": struct.Struct(">3d")}
_F8 = {b"\x00\x01": np.dtype("<f8"), b"\x00\x00": np.dtype(">f8")}
_NATIVE = b"\x00\x01" if sys.byteorder == "little" else b"\x00\x00"   # numpy's float64 byte order
#: Bytes of an Imu from the start of ``orientation`` to its end (4 + 9 + 3 + 9 + 3 + 9 doubles).
IMU_BODY = 296
_ORI_TO_ACCEL = 200    # orientation .. angular_velocity_covariance: the part the filter node writes


def _align8(n: int) -> int:
    return (n + 7) & ~7


class ImuSample:
    """What the filter reads from one serialized ``sensor_msgs/Imu`` (see :func:`parse_imu`)."""

    __slots__ = ("raw", "sec", "nanosec", "body", "gyro", "accel", "endian")

    def __init__(self, raw: bytes, sec: int, nanosec: int, body: int, gyro: tuple, accel: tuple, endian: bytes):
        self.raw, self.sec, self.nanosec, self.body = raw, sec, nanosec, body
        self.gyro, self.accel, self.endian = gyro, accel, endian

    @property
    def frame_id(self) -> str:
        """``header.frame_id`` (the body frame), decoded from the bytes."""
        return header_frame_id(self.raw)


def header_frame_id(raw: bytes) -> str:
    """``header.frame_id`` of a serialized message that starts with a ``std_msgs/Header`` (plain CDR)."""
    n = _HEAD[raw[:2]].unpack_from(raw, 4)[2]
    return bytes(raw[16:16 + max(n - 1, 0)]).decode("utf-8", "replace")


def _stamped_header(raw: bytes, body_size: int, what: str) -> tuple[bytes, int, int, int]:
    """(endian, sec, nanosec, body offset) of a serialized message that starts with a
    ``std_msgs/Header`` and has ``body_size`` bytes after it; ``ValueError`` for bytes that are not
    plain CDR or are too short for a ``what``."""
    endian = raw[:2]
    head = _HEAD.get(endian)
    if head is None or len(raw) < 16:
        raise ValueError(f"not plain CDR (encapsulation {raw[:4].hex()})")
    sec, nanosec, n = head.unpack_from(raw, 4)
    body = 4 + _align8(12 + n)
    if len(raw) < body + body_size:
        raise ValueError(f"{len(raw)} bytes: too short for {what} with a {n}-byte frame_id")
    return endian, sec, nanosec, body


def parse_imu(raw: bytes) -> ImuSample:
    """Stamp, body rate and specific force of a serialized ``sensor_msgs/Imu``; raises
    ``ValueError`` for bytes that are not a plain-CDR Imu (the node then uses rclpy's decoder)."""
    endian, sec, nanosec, body = _stamped_header(raw, IMU_BODY, "an Imu")
    gx, gy, gz, ax, ay, az = _GYRO_ACCEL[endian].unpack_from(raw, body + 104)
    return ImuSample(raw, sec, nanosec, body, (gx, gy, gz), (ax, ay, az), endian)


def _frame_block(frame_id: str) -> bytes:
    """``uint32 n`` + frame_id + NUL + zero padding up to the 8-byte boundary of the doubles."""
    name = frame_id.encode() + b"\x00"
    block = struct.pack("<I", len(name)) + name
    return block + b"\x00" * (_align8(8 + len(block)) - 8 - len(block))


class OutputWriter:
    """Serialized ``orientation``, ``imu/data`` and ``pose`` of one estimate, as
    :func:`~ukf_orientation_node.io.messages.filter_messages` builds them as messages."""

    def __init__(self, fixed_frame: str, position_variance: float):
        frame = _frame_block(fixed_frame)
        # encapsulation, stamp, frame_id block, then quaternion x y z w
        self._orientation = struct.Struct(f"<4siI{len(frame)}s4d")
        # ... then position (0, 0, 0), quaternion x y z w; the 36 covariance doubles follow
        self._pose = struct.Struct(f"<4siI{len(frame)}s3d4d")
        self._frame = frame
        self._cov6 = np.zeros((6, 6))
        self._cov6[:3, :3] = np.eye(3) * position_variance
        #: inputs whose linear_acceleration_covariance was not finite (published as zeros: unknown)
        self.unknown_covariances = 0

    def orientation(self, sec: int, nanosec: int, q_wxyz) -> bytes:
        w, x, y, z = q_wxyz
        return self._orientation.pack(CDR_LE, sec, nanosec, self._frame, x, y, z, w)

    def imu(self, sample: ImuSample, q_wxyz, omega, cov_world: np.ndarray, cov_omega: np.ndarray) -> bytes:
        """The input with orientation, its covariance (world axes), angular velocity and its
        covariance replaced; header, linear acceleration and its covariance kept, byte for byte."""
        e = sample.endian
        w, x, y, z = q_wxyz
        raw, b = sample.raw, sample.body
        if e != _NATIVE:
            cov_world, cov_omega = cov_world.astype(_F8[e]), cov_omega.astype(_F8[e])
        tail = raw[b + _ORI_TO_ACCEL:b + IMU_BODY]         # linear_acceleration, its covariance
        if not np.all(np.isfinite(np.frombuffer(tail, dtype=_F8[e], offset=24))):
            # a non-finite input covariance is published as "unknown" (all zeros, REP 145), counted
            tail = tail[:24] + bytes(72)
            self.unknown_covariances += 1
        # tobytes() writes C order, also for a strided view such as the 3x3 block of the 6x6
        return b"".join((raw[:b], _QUAT[e].pack(x, y, z, w), cov_world.tobytes(),
                         _VEC3[e].pack(omega[0], omega[1], omega[2]), cov_omega.tobytes(), tail,
                         raw[b + IMU_BODY:]))

    def pose(self, sec: int, nanosec: int, q_wxyz, cov_world: np.ndarray) -> bytes:
        w, x, y, z = q_wxyz
        cov6 = self._cov6
        cov6[3:, 3:] = cov_world
        return self._pose.pack(CDR_LE, sec, nanosec, self._frame, 0.0, 0.0, 0.0, x, y, z, w) + cov6.tobytes()


# -- many messages at once (bag reading) ------------------------------------------------------------------
#: Bytes of a ``sensor_msgs/MagneticField`` after its header: magnetic_field (3 doubles), its covariance (9).
MAGNETIC_FIELD_BODY = 96
#: Offsets in an Imu body (from ``orientation``) of angular_velocity and linear_acceleration (3 doubles each).
IMU_GYRO, IMU_ACCEL = 104, 200


def _header_rows(rows: np.ndarray, body_bytes: int) -> tuple[np.ndarray, np.ndarray, int] | None:
    """(sec, nanosec, offset of the first double) of ``rows`` (n, size) uint8, each a serialized
    message of one size; None unless every row is little-endian plain CDR with the same header
    layout (frame_id lengths that pad to the same offset) and room for ``body_bytes`` after it."""
    n, size = rows.shape
    if n == 0 or size < 16 or not (np.all(rows[:, 0] == 0) and np.all(rows[:, 1] == 1)):
        return None
    head = np.ascontiguousarray(rows[:, 4:16]).view("<u4")          # sec, nanosec, len(frame_id) + 1
    frame = head[:, 2]
    if not np.all(frame == frame[0]):
        pad = (12 + frame.astype(np.int64) + 7) & ~7
        if not np.all(pad == pad[0]):
            return None
    body = 4 + _align8(12 + int(frame[0]))
    if size < body + body_bytes:
        return None
    return head[:, 0].view("<i4").astype(np.int64), head[:, 1].astype(np.int64), body


def _doubles(rows: np.ndarray, start: int, count: int) -> np.ndarray:
    """(n, count) float64 read from byte ``start`` of each little-endian row."""
    return np.ascontiguousarray(rows[:, start:start + 8 * count]).view("<f8").astype(np.float64)


def parse_imu_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`parse_imu` for many messages at once: ``rows`` (n, size) uint8 holds n serialized
    ``sensor_msgs/Imu`` of one size (a strided view is fine). Returns header ``sec`` (n,) and
    ``nanosec`` (n,) as int64, angular velocity (n, 3) rad/s and linear acceleration (n, 3) m/s^2,
    the very floats :func:`parse_imu` reads; None if the rows are not all little-endian with one
    header layout (then parse them one by one)."""
    head = _header_rows(rows, IMU_BODY)
    if head is None:
        return None
    sec, nanosec, body = head
    return sec, nanosec, _doubles(rows, body + IMU_GYRO, 3), _doubles(rows, body + IMU_ACCEL, 3)


def parse_magnetic_field(raw: bytes) -> tuple[int, int, tuple[float, float, float]]:
    """Stamp (sec, nanosec) and magnetic field (x, y, z, tesla) of a serialized
    ``sensor_msgs/MagneticField``; raises ``ValueError`` for bytes that are not a plain-CDR one."""
    endian, sec, nanosec, body = _stamped_header(raw, MAGNETIC_FIELD_BODY, "a MagneticField")
    x, y, z = _VEC3[endian].unpack_from(raw, body)
    return sec, nanosec, (x, y, z)


def parse_magnetic_field_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """:func:`parse_magnetic_field` for many messages of one size at once (see :func:`parse_imu_rows`):
    ``sec``, ``nanosec`` (n,) int64 and the field (n, 3) in tesla; None if the rows need parsing one by one."""
    head = _header_rows(rows, MAGNETIC_FIELD_BODY)
    if head is None:
        return None
    sec, nanosec, body = head
    return sec, nanosec, _doubles(rows, body, 3)

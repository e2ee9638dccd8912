"""Conversion between log times (float unix seconds) and ROS stamps (int sec, int nanosec).

The batch mode feeds the filter ``seconds_from_stamp(*stamp_from_seconds(t))``, exactly the time
the node reads from the replayed message headers, so both compute the same dt to the last bit.
"""
from __future__ import annotations

import math

import numpy as np


#: Range of times (s) a ``builtin_interfaces/Time`` holds: ``sec`` is int32, so 2^31 s
#: (2038-01-19T03:14:08Z) would silently wrap to 1901 (rclpy does not check field ranges by
#: default); negative times are refused as rclpy.time.Time does.
STAMP_MIN_SECONDS = 0.0
STAMP_MAX_SECONDS = float(2 ** 31)


def stamp_from_seconds(t: float) -> tuple[int, int]:
    """(sec, nanosec) nearest to ``t`` seconds; nanosec in [0, 1e9). Raises ``ValueError`` for a
    time a ROS stamp cannot hold (see :data:`STAMP_MAX_SECONDS`) instead of wrapping."""
    t = float(t)
    if not STAMP_MIN_SECONDS <= t < STAMP_MAX_SECONDS:
        raise ValueError(f"time {t!r} s is outside what a ROS stamp (int32 sec) holds: "
                         f"[0, {STAMP_MAX_SECONDS:.0f}) s, i.e. before 2038-01-19T03:14:08Z")
    ns = int(round(t * 1e9))
    sec, nanosec = ns // 1_000_000_000, ns % 1_000_000_000
    if sec >= 2 ** 31:      # t just below 2^31 rounding up to it
        raise ValueError(f"time {t!r} s is outside what a ROS stamp (int32 sec) holds")
    return sec, nanosec


def seconds_from_stamp(sec: int, nanosec: int) -> float:
    """Float seconds of a stamp (the one conversion used everywhere); NaN for a stamp no ROS time
    can be (``sec`` negative, ``nanosec`` outside [0, 1e9)), which the filter's input rules then drop."""
    return sec + nanosec * 1e-9 if sec >= 0 and 0 <= nanosec < 1_000_000_000 else math.nan


def seconds_from_stamps(sec: np.ndarray, nanosec: np.ndarray) -> np.ndarray:
    """:func:`seconds_from_stamp` element-wise (int arrays in, float seconds out, the same operations)."""
    with np.errstate(invalid="ignore"):
        t = sec.astype(float) + nanosec.astype(float) * 1e-9
    t[(sec < 0) | (nanosec < 0) | (nanosec >= 1_000_000_000)] = math.nan
    return t


def quantize_to_stamps(t: np.ndarray) -> np.ndarray:
    """``t`` (s) rounded through ROS stamps, element-wise, as the node will see them: exactly
    ``seconds_from_stamp(*stamp_from_seconds(x))`` for every element (the same roundings, half to
    even, and the same float operations), vectorised; raises the same ``ValueError``."""
    t = np.asarray(t, dtype=float)
    ns = np.rint(t * 1e9)
    bad = ~((t >= STAMP_MIN_SECONDS) & (t < STAMP_MAX_SECONDS)) | (ns >= 2 ** 31 * 1e9)
    if bad.any():
        stamp_from_seconds(float(t[np.flatnonzero(bad)[0]]))     # raises, naming the time
    ns_int = ns.astype(np.int64)
    sec, nanosec = ns_int // 1_000_000_000, ns_int % 1_000_000_000
    return sec.astype(float) + nanosec.astype(float) * 1e-9

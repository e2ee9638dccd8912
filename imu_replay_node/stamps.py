"""Conversion between log times (float unix seconds) and ROS stamps (int sec, int nanosec).

The batch mode feeds the filter ``seconds_from_stamp(*stamp_from_seconds(t))``, exactly the time
the node reads from the replayed message headers, so both compute the same dt to the last bit.
"""
from __future__ import annotations

import numpy as np


def stamp_from_seconds(t: float) -> tuple[int, int]:
    """(sec, nanosec) nearest to ``t`` seconds; nanosec in [0, 1e9)."""
    ns = int(round(float(t) * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def seconds_from_stamp(sec: int, nanosec: int) -> float:
    """Float seconds of a stamp (the one conversion used everywhere)."""
    return sec + nanosec * 1e-9


def quantize_to_stamps(t: np.ndarray) -> np.ndarray:
    """``t`` (s) rounded through ROS stamps, element-wise, as the node will see them."""
    return np.array([seconds_from_stamp(*stamp_from_seconds(x)) for x in np.asarray(t, dtype=float)])

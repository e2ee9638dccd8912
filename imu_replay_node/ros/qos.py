"""QoS of the package's topics.

The data topics' profiles are built here (:func:`make_qos`), one rule for every node.
"""
from __future__ import annotations

from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy


def make_qos(history: str, depth: int, reliability: str = "reliable") -> QoSProfile:
    """QoS of the data topics. ``keep_all`` + ``reliable`` gives back-pressure instead of loss: a
    publisher waits for a slow subscriber rather than overwriting unread messages."""
    qos = QoSProfile(depth=depth)
    qos.history = HistoryPolicy.KEEP_ALL if history == "keep_all" else HistoryPolicy.KEEP_LAST
    qos.reliability = ReliabilityPolicy.BEST_EFFORT if reliability == "best_effort" else ReliabilityPolicy.RELIABLE
    return qos

"""QoS of the package's topics: the data topics' profiles (:func:`make_qos`), one rule for every
node, and their description in log lines (:func:`describe_qos`).

``keep_last`` (the filter node's default) is live: a slow subscriber loses its own oldest messages
and no one else notices; ``keep_all`` + ``reliable`` is lossless: a slow subscriber back-pressures
the publisher (what the replay pipeline wants; a live robot does not).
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


def describe_qos(qos: QoSProfile) -> str:
    """A QoS profile in a few words (``best_effort keep_last depth 100``), for log lines."""
    history = "keep_all" if qos.history == HistoryPolicy.KEEP_ALL else f"keep_last depth {qos.depth}"
    return f"{qos.reliability.name.lower()} {history}"

"""Publishing under back-pressure (``publish_with_retry``): the same message retried and counted, a
timeout with one line, other errors not hidden."""
from __future__ import annotations
import time
import pytest
rclpy = pytest.importorskip("rclpy")
from rclpy._rclpy_pybind11 import RCLError  # noqa: E402
from imu_replay_node.ros.publishing import PublishTimeoutError, publish_with_retry  # noqa: E402


# -- 6. back-pressure -----------------------------------------------------------------------------------
class _FullHistory:
    """A publisher whose history is full ``busy`` times (rclpy's error), then accepts."""

    topic_name = "/t"

    def __init__(self, busy: int):
        self.busy, self.sent = busy, []

    def publish(self, msg):
        if self.busy:
            self.busy -= 1
            raise RCLError("Failed to publish: cannot publish data, at /project/src/rmw_publish.cpp:66")
        self.sent.append(msg)


def test_publish_with_retry_retries_the_same_message_and_counts():
    pub, waits = _FullHistory(busy=5), []
    assert publish_with_retry(pub, "m1", timeout=10, on_wait=lambda n, s: waits.append(n), retry_pause=0) == 5
    assert pub.sent == ["m1"] and waits == [1, 2, 3, 4, 5]


def test_publish_with_retry_gives_up_after_the_timeout_with_one_line():
    pub = _FullHistory(busy=10 ** 9)
    start = time.monotonic()
    with pytest.raises(PublishTimeoutError) as info:
        publish_with_retry(pub, "m", timeout=0.3, retry_pause=0.01)
    assert 0.3 <= time.monotonic() - start < 5 and pub.sent == []
    assert "/t" in str(info.value) and "0.3 s" in str(info.value) and "\n" not in str(info.value)


def test_publish_with_retry_does_not_hide_other_errors():
    class Broken:
        def publish(self, msg):
            raise RCLError("publisher's context is invalid")
    with pytest.raises(RCLError):
        publish_with_retry(Broken(), "m")

"""Publishing under back-pressure: wait and retry the same message, never skip it, never crash.

A reliable ``keep_all`` publisher whose history is full (a slow subscriber has not acknowledged
enough samples; with Fast DDS about 10,000 samples, whatever ``depth`` says) blocks in
``publish`` for the writer's ``max_blocking_time`` (100 ms) and then raises rclpy's
``RCLError: Failed to publish: cannot publish data``. :func:`publish_with_retry` publishes the
same message again until it goes through, counting the waits, and gives up with
:class:`PublishTimeoutError` (one line naming the topic and the time waited) only after
``timeout`` seconds without progress: by then the subscriber is gone or stuck. Used by
``imu_replay_node`` for every message and meant for the filter node's three publishes.
"""
from __future__ import annotations

import time
from collections.abc import Callable

from imu_replay_node.ros.runtime import RCLError

#: Default time (s) to keep retrying one message before giving up.
DEFAULT_PUBLISH_TIMEOUT = 60.0


class PublishTimeoutError(RuntimeError):
    """A message could not be published within the timeout (its subscriber stopped taking messages)."""


class PublishAborted(RuntimeError):
    """``should_stop()`` became true while waiting to publish (shutdown requested)."""


def _is_back_pressure(exc: Exception) -> bool:
    return "Failed to publish" in str(exc) and "context" not in str(exc).lower()


def publish_with_retry(publisher, msg, *, timeout: float = DEFAULT_PUBLISH_TIMEOUT,
                       on_wait: Callable[[int, float], None] | None = None,
                       should_stop: Callable[[], bool] | None = None,
                       retry_pause: float = 0.005) -> int:
    """Publish ``msg``; while the publisher's history is full, wait and publish the same message again.

    Args:
        publisher: an rclpy ``Publisher`` (anything with ``publish(msg)``).
        msg: the message; never dropped.
        timeout: seconds of failed attempts after which :class:`PublishTimeoutError` is raised.
        on_wait: called as ``on_wait(attempt, waited_seconds)`` after each failed attempt
            (counting, logging); attempt 1 is the first retry.
        should_stop: polled between attempts; when true, :class:`PublishAborted` is raised.
        retry_pause: seconds slept between attempts (``publish`` itself already blocks up to the
            writer's max blocking time).

    Returns:
        The number of failed attempts (waits) before the message went out: 0 without back-pressure.
    """
    waits = 0
    start = None
    while True:
        try:
            publisher.publish(msg)
            return waits
        except RCLError as exc:
            if not _is_back_pressure(exc):
                raise
            now = time.monotonic()
            start = start if start is not None else now
            waits += 1
            waited = now - start
            if on_wait is not None:
                on_wait(waits, waited)
            if waited >= timeout:
                topic = getattr(publisher, "topic_name", "?")
                raise PublishTimeoutError(
                    f"gave up publishing on {topic} after {waited:.1f} s of retries ({waits} attempts; "
                    f"publish_timeout {timeout:g} s): a subscriber stopped taking messages") from None
            if should_stop is not None and should_stop():
                raise PublishAborted(f"shutdown while waiting to publish on "
                                     f"{getattr(publisher, 'topic_name', '?')}") from None
            if retry_pause > 0:
                time.sleep(retry_pause)

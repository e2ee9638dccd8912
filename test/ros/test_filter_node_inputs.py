"""The filter node's inputs: bad messages (non-finite, out of range, gaps) counted while filtering goes
on, property-based message sequences, /diagnostics, blocked outputs retried, non-finite covariances
published as unknown."""
from __future__ import annotations
import math
import numpy as np
import pytest
from helpers import spin_until
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402
from imu_replay_node.ros.messages import raw_imu_message  # noqa: E402
from ukf_orientation_node.ros.filter_node import UkfOrientationNode  # noqa: E402


def _msg(t, gyro, accel):
    return raw_imu_message(t, "imu_link", np.asarray(accel, float), np.asarray(gyro, float), np.ones(3), np.ones(3))


def _state_ok(node: UkfOrientationNode) -> bool:
    u = node.ukf
    cov = u.covariance
    return (bool(np.all(np.isfinite(u.q)) and np.all(np.isfinite(cov)) and abs(np.linalg.norm(u.q) - 1) < 1e-9)
            and np.allclose(cov, cov.T) and bool(np.all(np.linalg.eigvalsh(cov) > 0)))


finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)


value = st.one_of(finite, st.sampled_from([0.0, math.nan, math.inf, -math.inf, 1e300, -1e-300, 25.0]))


sample = st.tuples(st.sampled_from([0.0, 1e-9, 0.001, 0.01, 0.01, 0.01, -0.01, 5.0, -100.0]),
                   st.tuples(value, value, value), st.tuples(value, value, value))


def test_out_of_range_and_gaps_are_counted_and_filtering_goes_on(ros_context):
    node = UkfOrientationNode(context=ros_context, parameter_overrides=[
        Parameter("max_dt", value=0.05), Parameter("max_angular_rate", value=20.0),
        Parameter("max_acceleration", value=80.0)])          # the rig profile's gates
    try:
        node._on_imu(_msg(1.0, (0, 0, 0), (0, 0, 9.81)))
        node._on_imu(_msg(1.01, (50.0, 0, 0), (0, 0, 9.81)))        # beyond max_angular_rate (20 rad/s)
        node._on_imu(_msg(1.02, (0, 0, 0), (0, 0, 500.0)))          # beyond max_acceleration (80 m/s^2)
        node._on_imu(_msg(1.03, (0, 0, 0), (0, 0, 9.81)))
        node._on_imu(_msg(6.03, (0, 0, 0), (0, 0, 9.81)))           # a 5 s gap: bridged
        st = node.ukf.status
        assert st.dropped_out_of_range == 2 and node.counters["published"] == 3
        assert st.clamped_steps == 1 and st.time_jump_resets == 0
        assert _state_ok(node)
        node._on_imu(_msg(0.0, (0, 0, 0), (0, 0, 0.0)))             # zero accel, stamp 6 s back: a restart
        node._on_imu(_msg(0.01, (0.1, 0, 0), (0, 0, 9.81)))
        assert node.ukf.status.time_jump_resets == 1 and node.counters["published"] == 5 and _state_ok(node)
    finally:
        node.destroy_node()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(sample, min_size=1, max_size=60))
def test_no_message_sequence_breaks_the_filter(ros_context, sequence):
    """Property: whatever arrives (NaN, Inf, huge or zero values, any stamp order or gap), the node
    never raises and everything it publishes is finite with a positive definite covariance."""
    node = UkfOrientationNode(context=ros_context)
    published = []
    # capture without DDS (the node publishes serialized messages)
    node.pub_imu.publish = lambda raw: published.append(deserialize_message(raw, Imu))
    try:
        t = 1000.0
        for dt, gyro, accel in sequence:
            t = max(t + dt, 1e-3)
            node._on_imu(_msg(t, gyro, accel))
            assert _state_ok(node)
        for m in published:
            assert np.all(np.isfinite([m.orientation.w, m.orientation.x, m.orientation.y, m.orientation.z]))
            cov = np.array(m.orientation_covariance).reshape(3, 3)
            assert np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > 0)
            assert np.all(np.isfinite(m.angular_velocity_covariance))
    finally:
        node.destroy_node()


def _with_diagnostics(ros_context, executor_with):
    """A filter node reporting every 0.1 s (stale after 0.3 s), the /diagnostics messages a probe
    receives (a list that grows), and an executor spinning both."""
    node = UkfOrientationNode(context=ros_context, parameter_overrides=[
        Parameter("diagnostics_period", value=0.1), Parameter("stale_timeout", value=0.3)])
    probe = Node("probe", context=ros_context)
    got: list = []
    probe.create_subscription(DiagnosticArray, "/diagnostics", got.append, 10)
    return node, got, executor_with(node, probe)


def test_diagnostics_report_counters_and_stale_input(ros_context, executor_with):
    node, got, ex = _with_diagnostics(ros_context, executor_with)
    for k in range(20):
        node._on_imu(_msg(1.0 + 0.01 * k, (0, 0, 0), (0, 0, 9.81)))
    node._on_imu(_msg(2.0, (math.nan, 0, 0), (0, 0, 9.81)))
    assert spin_until(ex, lambda: any(s.level == DiagnosticStatus.OK for m in got for s in m.status), timeout=120)
    ok = next(s for m in got for s in m.status if s.level == DiagnosticStatus.OK)
    values = {kv.key: kv.value for kv in ok.values}
    for key in ("input_rate_hz", "dropped_nonfinite", "frozen_gyro_episodes", "resets", "covariance_trace",
                "processing_time_mean_ms", "processing_time_max_ms", "accel_rejected"):
        assert key in values, key
    assert values["dropped_nonfinite"] == "1" and values["published"] == "20"
    assert float(values["processing_time_max_ms"]) > 0 and float(values["covariance_trace"]) > 0
    assert spin_until(ex, lambda: any("stale" in s.message for m in got for s in m.status), timeout=120)
    stale = next(s for m in got for s in m.status if "stale" in s.message)
    assert stale.level == DiagnosticStatus.WARN


def test_diagnostics_name_why_arriving_input_is_dropped(ros_context, executor_with):
    """Messages that keep arriving but are all dropped are not "stale input": /diagnostics says why
    (issue 27, item 6), here a stamp that never advances with no receive time to go by."""
    node, got, ex = _with_diagnostics(ros_context, executor_with)
    node._on_imu(_msg(5.0, (0, 0, 0), (0, 0, 9.81)), 100.0)

    def dropped_said() -> bool:
        node._on_imu(_msg(5.0, (0, 0, 0), (0, 0, 9.81)), 100.0)    # the same stamp, the same receive time
        return any("input dropped: stamps not advancing" in s.message for m in got for s in m.status)
    assert spin_until(ex, dropped_said, timeout=120)
    assert not any("stale" in s.message for m in got for s in m.status)
    assert node.ukf.status.dropped_repeated_stamp > 0 and node.counters["published"] == 1


def test_a_state_that_is_not_finite_restarts_the_filter_and_is_reported(ros_context, executor_with):
    """A filter state that is not finite (injected: a numerical failure) is no reason to publish NaN
    until someone restarts the node: the filter restarts from the next input, publishes finite
    output, warns once and says so on /diagnostics (WARN, state_resets), then reports OK again."""
    node, got, ex = _with_diagnostics(ros_context, executor_with)
    published = []
    node.pub_imu.publish = lambda raw: published.append(deserialize_message(raw, Imu))
    for k in range(20):
        node._on_imu(_msg(1.0 + 0.01 * k, (0, 0, 0.2), (0, 0, 9.81)))
    node.ukf._q[:] = np.nan
    node._on_imu(_msg(1.2, (0, 0, 0.2), (0, 0, 9.81)))
    assert node.ukf.status.state_resets == 1 and _state_ok(node) and len(published) == 21
    m = published[-1]
    assert np.all(np.isfinite([m.orientation.w, m.orientation.x, m.orientation.y, m.orientation.z]))
    assert spin_until(ex, lambda: any("not finite" in s.message for m in got for s in m.status), timeout=120)
    warned = next(s for m in got for s in m.status if "not finite" in s.message)
    assert warned.level == DiagnosticStatus.WARN and {kv.key: kv.value for kv in warned.values}["state_resets"] == "1"

    def ok_again() -> bool:
        node._on_imu(_msg(1.2 + 0.01 * len(published), (0, 0, 0.2), (0, 0, 9.81)))
        return bool(got) and any(s.level == DiagnosticStatus.OK for s in got[-1].status if s.name.endswith("filter"))
    assert spin_until(ex, ok_again, timeout=120)
    assert node.ukf.status.state_resets == 1


def test_filter_node_retries_a_blocked_output_and_never_dies(ros_context):
    """A reliable keep_all subscriber that does not keep up makes publish raise after its blocking
    time: the node publishes the same bytes again (counted), and drops a message only after
    publish_timeout (one error line), then goes on."""
    from rclpy._rclpy_pybind11 import RCLError
    node = UkfOrientationNode(context=ros_context, parameter_overrides=[Parameter("publish_timeout", value=0.2)])
    sent, fail = [], {"left": 3}

    def flaky(data):
        if fail["left"]:
            fail["left"] -= 1
            raise RCLError("Failed to publish: cannot publish data")
        sent.append(data)
    try:
        node.pub_orientation.publish = flaky
        node._on_imu(_msg(1.0, (0, 0, 0), (0, 0, 9.81)))
        assert len(sent) == 1 and node.counters["publish_waits"] == 3 and node.counters["dropped_outputs"] == 0
        fail["left"] = 10 ** 9                                       # a subscriber that never takes again
        node._on_imu(_msg(1.01, (0, 0, 0), (0, 0, 9.81)))
        assert node.counters["dropped_outputs"] == 1 and len(sent) == 1
        fail["left"] = 0
        node._on_imu(_msg(1.02, (0, 0, 0), (0, 0, 9.81)))             # and it goes on
        assert len(sent) == 2 and node.counters["published"] == 3
    finally:
        node.destroy_node()


def test_non_finite_input_covariance_is_published_as_unknown(ros_context):
    node = UkfOrientationNode(context=ros_context)
    out = []
    node.pub_imu.publish = out.append
    try:
        msg = _msg(1.0, (0, 0, 0), (0, 0, 9.81))
        msg.linear_acceleration_covariance[4] = math.nan
        node._on_imu(msg)
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import Imu
        published = deserialize_message(out[0], Imu)
        assert list(published.linear_acceleration_covariance) == [0.0] * 9      # unknown (REP 145)
        assert np.all(np.isfinite(published.orientation_covariance))
        assert node._writer.unknown_covariances == 1
    finally:
        node.destroy_node()

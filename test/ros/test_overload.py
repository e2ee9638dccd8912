"""Input faster than the filter: batched, bounded, visible in /diagnostics; lighter outputs; the
serialized hot path (ukf_orientation_node.io.cdr) equal to the message-object path.

Every check is by counts (messages published, taken, dropped), none by timing: a flood is published
into the node's subscription while the node's executor does not spin, so it is all waiting when the
node runs."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import spin_until

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped, QuaternionStamped  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import Imu  # noqa: E402

from imu_replay_node.ros.messages import raw_imu_message  # noqa: E402
from ukf_orientation_node.core.kernels import world_covariance  # noqa: E402
from ukf_orientation_node.core.ukf import FilterConfig, QuaternionUKF, run_filter  # noqa: E402
from ukf_orientation_node.io.cdr import OutputWriter, parse_imu  # noqa: E402
from ukf_orientation_node.io.messages import filter_messages  # noqa: E402
from ukf_orientation_node.ros import filter_node as node_module  # noqa: E402
from ukf_orientation_node.ros.filter_node import UkfOrientationNode  # noqa: E402

# like imu_replay_node and config/ukf.yaml: reliable keep_all, deep enough for every flood here
KEEP_ALL = QoSProfile(depth=10000, history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)


def _level(k: int) -> tuple[float, np.ndarray, np.ndarray]:
    t = 100.0 + 0.001 * k
    return t, np.array([0.01 * np.sin(0.01 * k), 0.0, 0.02]), np.array([0.1 * np.cos(0.003 * k), 0.0, 9.81])


def _inputs(n: int) -> list[Imu]:
    return [raw_imu_message(t, "imu_link", a, g, [0.01] * 3, [1e-4] * 3) for t, g, a in map(_level, range(n))]


class Probe(Node):
    def __init__(self, ctx):
        super().__init__("overload_probe", context=ctx)
        self.got = {"orientation": [], "imu/data": [], "pose": [], "/diagnostics": []}
        for topic, cls in (("orientation", QuaternionStamped), ("imu/data", Imu),
                           ("pose", PoseWithCovarianceStamped), ("/diagnostics", DiagnosticArray)):
            self.create_subscription(cls, topic, self.got[topic].append, KEEP_ALL)
        self.pub = self.create_publisher(Imu, "imu/data_raw", KEEP_ALL)


def _node(ctx, **params) -> UkfOrientationNode:
    params = {"qos_depth": 10000, "diagnostics_period": 0.1, "input_reliability": "reliable", **params}
    return UkfOrientationNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def _record_batches(node: UkfOrientationNode) -> list[list[int]]:
    """[taken, filtered] per subscription callback (wraps the node's hooks, not its logic)."""
    batches: list[list[int]] = []
    on_batch, process = node.diagnostics.on_batch, node._process

    def batch(taken):
        batches.append([taken, 0])
        on_batch(taken)

    def proc(raw, received):
        if batches:
            batches[-1][1] += 1
        process(raw, received)
    node.diagnostics.on_batch, node._process = batch, proc
    return batches


def _diagnostic_values(probe: Probe) -> list[dict[str, str]]:
    return [{kv.key: kv.value for kv in s.values} for m in probe.got["/diagnostics"] for s in m.status]


def _flood(ex, node, probe, msgs) -> None:
    """Publish every message while the node does not spin (they all wait), then let it run."""
    assert spin_until(ex, lambda: probe.pub.get_subscription_count() >= 1
                      and probe.count_publishers("orientation") >= 1, timeout=30)
    for m in msgs:
        probe.pub.publish(m)


@pytest.mark.timeout(120)
def test_flood_with_a_bound_keeps_the_newest_drops_and_counts_the_rest(ros_context, executor_with):
    n, bound = 3000, 50
    node, probe = _node(ros_context, input_queue_size=bound), Probe(ros_context)
    batches = _record_batches(node)
    ex = executor_with(node, probe)
    msgs = _inputs(n)
    _flood(ex, node, probe, msgs)
    assert spin_until(ex, lambda: node.counters["received"] == n, timeout=60), node.counters
    c = node.counters
    assert c["dropped_queue_full"] > 0 and c["published"] + c["dropped_queue_full"] == n, c
    # the bound: no callback filtered more than `bound` inputs; what it did not keep it counted
    assert batches and max(f for _, f in batches) <= bound, batches[:5]
    assert sum(t - f for t, f in batches) == c["dropped_queue_full"]
    assert max(t for t, _ in batches) > bound            # a queue did form
    # the newest were kept: the last input is the last output
    assert spin_until(ex, lambda: len(probe.got["orientation"]) == c["published"], timeout=30)
    assert probe.got["orientation"][-1].header.stamp == msgs[-1].header.stamp
    # /diagnostics shows it: the queue seen, the bound, the drops and the lag of the waiting inputs
    assert spin_until(ex, lambda: any(int(v["input_queue"]) > bound for v in _diagnostic_values(probe)),
                      timeout=30)
    seen = next(v for v in _diagnostic_values(probe) if int(v["input_queue"]) > bound)
    assert seen["input_queue_size"] == str(bound) and int(seen["input_queue"]) <= n
    assert float(seen["lag_ms"]) > 0.0 and float(seen["lag_mean_ms"]) > 0.0
    assert spin_until(ex, lambda: _diagnostic_values(probe)[-1]["dropped_queue_full"] == str(c["dropped_queue_full"]),
                      timeout=30)


@pytest.mark.timeout(120)
def test_flood_without_a_bound_is_batched_and_lossless_equal_to_the_batch(ros_context, executor_with):
    n = 2500
    node, probe = _node(ros_context), Probe(ros_context)        # input_queue_size 0 (default): no drops
    batches = _record_batches(node)
    ex = executor_with(node, probe)
    msgs = _inputs(n)
    _flood(ex, node, probe, msgs)
    assert spin_until(ex, lambda: len(probe.got["orientation"]) == n, timeout=90), node.counters
    assert node.counters["published"] == n and node.counters["dropped_queue_full"] == 0
    # batched: callbacks took many waiting inputs at once, at most MAX_BATCH each
    assert max(t for t, _ in batches) > 1 and max(t for t, _ in batches) <= node_module.MAX_BATCH
    assert all(t == f for t, f in batches)
    # sample for sample the batch mode's result
    t, g, a = (np.array(x) for x in zip(*map(_level, range(n))))
    batch = run_filter(t, g, a, node.ukf.config)
    q = np.array([[m.quaternion.w, m.quaternion.x, m.quaternion.y, m.quaternion.z] for m in probe.got["orientation"]])
    assert np.abs(q - batch.q).max() < 1e-9
    assert spin_until(ex, lambda: any(int(v["input_queue"]) > 1 for v in _diagnostic_values(probe)), timeout=30)
    assert _diagnostic_values(probe)[-1]["input_queue_size"] == "0"


@pytest.mark.timeout(60)
def test_decimated_outputs_and_cached_parameters_follow_changes(ros_context, executor_with):
    node, probe = _node(ros_context, imu_data_every=3, pose_every=0), Probe(ros_context)
    ex = executor_with(node, probe)
    msgs = _inputs(20)
    _flood(ex, node, probe, msgs[:10])
    assert spin_until(ex, lambda: len(probe.got["orientation"]) == 10 and len(probe.got["imu/data"]) == 4,
                      timeout=30)
    assert probe.got["pose"] == [] and [m.header.stamp for m in probe.got["imu/data"]] == \
        [msgs[k].header.stamp for k in (0, 3, 6, 9)]
    # runtime changes reach the data path (cached values, updated by the set-parameters callback)
    assert all(r.successful for r in node.set_parameters([Parameter("pose_every", value=1),
                                                          Parameter("max_acceleration", value=5.0)]))
    assert not node.set_parameters([Parameter("imu_data_every", value=-1)])[0].successful
    for m in msgs[10:]:
        probe.pub.publish(m)
    assert spin_until(ex, lambda: node.counters["received"] == 20, timeout=30)
    dropped = node.ukf.status.dropped_out_of_range       # every accel z is 9.81 m/s^2 > 5
    assert dropped == 10 and node.counters["published"] == 10


def test_serialized_outputs_equal_the_message_objects():
    """OutputWriter's bytes decode to exactly what filter_messages builds, for frame ids of every
    length modulo 8 (alignment) and random states; parse_imu reads what rclpy serialised."""
    rng = np.random.default_rng(5)
    ukf = QuaternionUKF(FilterConfig())
    for k, (body, world) in enumerate([("", "w"), ("i", "world"), ("imu_link", "map"), ("abcdefghij", "odometry7"),
                                       ("x" * 13, "")]):
        for j in range(3):
            t = 50.0 + k + 0.01 * j
            imu_in = raw_imu_message(t, body, rng.normal(size=3), rng.normal(size=3), rng.uniform(0.1, 1, 3),
                                     rng.uniform(0.1, 1, 3))
            raw = serialize_message(imu_in)
            sample = parse_imu(raw)
            assert (sample.sec, sample.nanosec) == (imu_in.header.stamp.sec, imu_in.header.stamp.nanosec)
            assert sample.gyro == (imu_in.angular_velocity.x, imu_in.angular_velocity.y, imu_in.angular_velocity.z)
            assert sample.accel == (imu_in.linear_acceleration.x, imu_in.linear_acceleration.y,
                                    imu_in.linear_acceleration.z)
            ukf.advance(t, np.array(sample.gyro), np.array(sample.accel))
            q, omega, cov = ukf.views()
            writer = OutputWriter(world, 17.5)
            cov_world = world_covariance(q, cov)      # as the node: the 6x6 itself
            ori, imu, pose = filter_messages(imu_in.header, ukf.q, ukf.omega, ukf.covariance, imu_in, world, 17.5)
            assert deserialize_message(writer.orientation(sample.sec, sample.nanosec, q), QuaternionStamped) == ori
            assert deserialize_message(writer.imu(sample, q, omega, cov_world, cov[3:6, 3:6]), Imu) == imu
            assert deserialize_message(writer.pose(sample.sec, sample.nanosec, q, cov_world),
                                       PoseWithCovarianceStamped) == pose
    with pytest.raises(ValueError):
        parse_imu(b"\x00\x07\x00\x00" + raw[4:])
    with pytest.raises(ValueError):
        parse_imu(raw[:40])

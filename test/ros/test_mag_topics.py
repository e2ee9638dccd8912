"""``imu/mag`` through ROS: the replay publishes sensor_msgs/MagneticField (tesla, the IMU's stamps,
its QoS) for a log with a magnetometer and nothing for the rig; the recorder stores it by default.
In-process nodes, a fresh context per test (conftest: localhost discovery, a domain per run)."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import BROAD_RATE, DEMO_DATA, broad_mag_file, spin_until

rclpy = pytest.importorskip("rclpy")
from ros_helpers import DEEP  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import Imu, MagneticField  # noqa: E402

from imu_replay_node.ros.replay_node import ImuReplayNode  # noqa: E402
from imu_replay_node.sensor.logs import load_broad_log  # noqa: E402

N = 400


def _mag_ut(n: int = N) -> np.ndarray:
    """A magnetometer turning through orientations (uT), distinct values per sample."""
    rng = np.random.default_rng(12)
    u = rng.normal(size=(n, 3))
    return 45.0 * u / np.linalg.norm(u, axis=1, keepdims=True) + [3.0, -7.0, 11.0]


def _replay(ctx, path, **overrides):
    params = {"imu_file": str(path), "rate": 0.0, "qos_depth": 10000, "wait_for_subscribers": 1, **overrides}
    return ImuReplayNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def _t(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


@pytest.mark.timeout(300)
def test_replay_publishes_imu_mag_in_tesla_with_the_imu_stamps(ros_context, executor_with, tmp_path):
    f = broad_mag_file(tmp_path / "trial.mat", _mag_ut())
    log = load_broad_log(f)
    replay = _replay(ros_context, f, frame_id="mag_test_link")
    probe = Node("mag_probe", context=ros_context)
    imu, mag = [], []
    probe.create_subscription(Imu, "imu/data_raw", imu.append, DEEP)
    probe.create_subscription(MagneticField, "imu/mag", mag.append, DEEP)
    ex = executor_with(replay, probe)
    assert spin_until(ex, lambda: replay.done and len(imu) == N and len(mag) == N, timeout=120), \
        (replay.published, len(imu), len(mag))
    assert replay.published["imu/mag"] == N == replay.published["imu/data_raw"]
    field = np.array([[m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z] for m in mag])
    np.testing.assert_array_equal(field, log.mag)                     # tesla, bit for bit
    assert np.abs(field).max() < 1e-4                                 # not microtesla
    t_mag = np.array([_t(m.header) for m in mag])
    np.testing.assert_array_equal(t_mag, np.array([_t(m.header) for m in imu]))   # the IMU's stamps
    np.testing.assert_allclose(t_mag, np.arange(N) / BROAD_RATE, atol=1e-9, rtol=0)
    assert {m.header.frame_id for m in mag} == {"mag_test_link"}
    assert all(not np.any(m.magnetic_field_covariance) for m in mag)  # all zeros: unknown
    # the same QoS as imu/data_raw (reliable keep_all, the replay's depth), as the graph shows it
    offered = {t: probe.get_publishers_info_by_topic(t)[0].qos_profile for t in ("/imu/data_raw", "/imu/mag")}
    for attr in ("reliability", "durability", "history", "depth"):
        assert getattr(offered["/imu/mag"], attr) == getattr(offered["/imu/data_raw"], attr), attr


@pytest.mark.timeout(300)
def test_rig_replay_has_no_magnetometer_topic(ros_context):
    replay = ImuReplayNode(context=ros_context, parameter_overrides=[
        Parameter("data_dir", value=str(DEMO_DATA)), Parameter("dataset", value="0")])
    try:
        topics = dict(replay.get_topic_names_and_types())
        assert "/imu/data_raw" in topics and "/imu/mag" not in topics
        assert replay.pub_mag is None and "imu/mag" not in replay.published
    finally:
        replay.destroy_node()


@pytest.mark.timeout(300)
def test_recorder_records_imu_mag_by_default(ros_context, executor_with, tmp_path):
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader

    from ukf_orientation_node.ros.recorder import OrientationRecorder
    f = broad_mag_file(tmp_path / "trial.mat", _mag_ut())
    log = load_broad_log(f)
    bag = tmp_path / "bag"
    replay = _replay(ros_context, f)
    rec = OrientationRecorder(context=ros_context, parameter_overrides=[Parameter("output", value=str(bag))])
    assert "/imu/mag" in rec.topics                                   # a default topic
    ex = executor_with(replay, rec)
    try:
        assert spin_until(ex, lambda: replay.done and rec.counts["/imu/mag"] == N
                          and rec.counts["/imu/data_raw"] == N, timeout=120), (replay.published, rec.counts)
    finally:
        rec.close()
    with AnyReader([bag]) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert conns["/imu/mag"].msgtype == "sensor_msgs/msg/MagneticField"
        got = [deserialize_message(raw, MagneticField)
               for _, _, raw in reader.messages(connections=[conns["/imu/mag"]])]
    field = np.array([[m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z] for m in got])
    np.testing.assert_array_equal(field, log.mag)
    np.testing.assert_allclose([_t(m.header) for m in got], np.arange(N) / BROAD_RATE, atol=1e-9, rtol=0)
    assert "/imu/mag 400" in rec.summary()

"""Any IMU through ROS: a foreign (BROAD-layout) log replayed through the node equals the batch, and
the node with no parameters takes a best-effort driver and serves a default reliable subscriber."""
from __future__ import annotations
import numpy as np
import pytest
from helpers import broad_trial_file, knock_until_answered, needs_real_broad, real_broad_excerpt, spin_until
from ros_helpers import msg_quaternion  # noqa: E402
from ukf_orientation_node.offline.batch import load_input, run_input
from ukf_orientation_node.core.profiles import load_filter_config


@pytest.mark.timeout(600)
def test_broad_file_through_replay_and_node_equals_the_batch(ros_context, executor_with, tmp_path):
    from rclpy.parameter import Parameter

    from imu_replay_node.ros.replay_node import ImuReplayNode
    from ukf_orientation_node.ros.filter_node import UkfOrientationNode
    from ros_helpers import Probe
    f = broad_trial_file(tmp_path / "trial.mat", seconds=10.0)
    replay = ImuReplayNode(context=ros_context, parameter_overrides=[
        Parameter("imu_file", value=str(f)), Parameter("rate", value=0.0), Parameter("qos_depth", value=10000),
        Parameter("wait_for_subscribers", value=1)])
    ukf = UkfOrientationNode(context=ros_context, parameter_overrides=[Parameter("qos_depth", value=10000),
                                                                      Parameter("input_reliability", value="reliable")])
    probe = Probe(ros_context)
    ex = executor_with(replay, ukf, probe)
    n = len(replay.imu_t)
    assert spin_until(ex, lambda: replay.done and len(probe.got["orientation"]) == n, timeout=300)
    batch = run_input(load_input(f, "/imu/data_raw"), load_filter_config()).output
    q_node = np.array([msg_quaternion(m.quaternion) for m in probe.got["orientation"]])
    np.testing.assert_allclose(q_node, batch.q, rtol=0, atol=1e-12)
    assert len(probe.got["vicon/orientation"]) == n          # the truth rides on the ground-truth topic


@pytest.mark.timeout(600)
@needs_real_broad
def test_real_broad_trial_with_magnetometer_through_replay_and_node_equals_the_batch(ros_context, executor_with,
                                                                                     tmp_path):
    """Issue 27, item 4: BROAD trial 01 (its first 12 s) replayed with ``imu/mag`` into the node with
    ``use_mag``: every quaternion equals ``ukf_batch --input --mag``'s (one rule for matching the
    magnetometer to the IMU: a sample goes to the first IMU sample stamped after it)."""
    from rclpy.parameter import Parameter

    from imu_replay_node.ros.replay_node import ImuReplayNode
    from ukf_orientation_node.offline.batch import input_mag
    from ukf_orientation_node.ros.filter_node import UkfOrientationNode
    from ros_helpers import Probe
    # 12 s: 3,428 messages, under the 5,000 samples a DDS reader holds by default (the probe reads
    # only between the node's callbacks in this one executor)
    f = real_broad_excerpt(tmp_path / "trial01.mat", "01", seconds=12.0)
    replay = ImuReplayNode(context=ros_context, parameter_overrides=[
        Parameter("imu_file", value=str(f)), Parameter("rate", value=0.0), Parameter("qos_history", value="keep_last"),
        Parameter("qos_depth", value=10000), Parameter("wait_for_subscribers", value=2)])   # the probe and the node
    ukf = UkfOrientationNode(context=ros_context, parameter_overrides=[
        Parameter("use_mag", value=True), Parameter("qos_depth", value=10000),
        Parameter("input_reliability", value="reliable")])
    probe = Probe(ros_context)
    ex = executor_with(replay, ukf, probe)
    n = len(replay.imu_t)
    assert spin_until(ex, lambda: replay.done and len(probe.got["orientation"]) == n, timeout=300), \
        (replay.done, n, len(probe.got["orientation"]), ukf.counters, ukf.ukf.status)
    log = load_input(f, "/imu/data_raw")
    batch = run_input(log, load_filter_config(), mag=input_mag(log, f, 0.1)).output
    q_node = np.array([msg_quaternion(m.quaternion) for m in probe.got["orientation"]])
    assert ukf.ukf.status.mag_samples > 0.9 * n
    np.testing.assert_allclose(q_node, batch.q, rtol=0, atol=1e-12)


@pytest.mark.timeout(600)
def test_default_node_takes_a_best_effort_driver_and_serves_a_default_reliable_subscriber(ros_context, executor_with):
    """The node with its defaults (no parameters file), as behind a real IMU driver: the driver
    publishes with the sensor-data QoS (best effort), a subscriber uses the default QoS (reliable)."""
    import subprocess

    from geometry_msgs.msg import QuaternionStamped
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu

    from helpers import console_script
    from imu_replay_node.ros.messages import raw_imu_message
    proc = subprocess.Popen(console_script("ukf_orientation_node"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        probe = Node("driver_and_user", context=ros_context)
        got = []
        probe.create_subscription(QuaternionStamped, "orientation", got.append, 10)      # default: reliable
        driver = probe.create_publisher(Imu, "imu/data_raw", qos_profile_sensor_data)    # best effort
        ex = executor_with(probe)
        assert spin_until(ex, lambda: driver.get_subscription_count() >= 1
                          and probe.count_publishers("orientation") >= 1, timeout=300), "node did not come up"
        assert knock_until_answered(ex, driver, lambda: len(got) > 0), "no orientation from a best-effort driver"
        level = (np.array([0.0, 0.0, 9.81]), np.zeros(3), np.ones(3), np.ones(3))
        for k in range(20):
            driver.publish(raw_imu_message(5.0 + 0.01 * k, "imu_link", *level))
            spin_until(ex, lambda k=k: sum(m.header.stamp.sec == 5 for m in got) > k, timeout=10)
        assert sum(m.header.stamp.sec == 5 for m in got) == 20
        assert probe.get_publishers_info_by_topic("orientation")[0].qos_profile.reliability.name == "RELIABLE"
    finally:
        proc.send_signal(2)
        out = proc.communicate(timeout=120)[0]
    assert proc.returncode == 0, out

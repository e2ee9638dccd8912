"""Any IMU through ROS: a foreign (BROAD-layout) log replayed through the node equals the batch, and
the node with no parameters takes a best-effort driver and serves a default reliable subscriber."""
from __future__ import annotations
import numpy as np
import pytest
from helpers import knock_until_answered, spin_until
from ros_helpers import msg_quaternion  # noqa: E402
from scipy import io
from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor import simulator as sim
from ukf_orientation_node.offline.batch import load_input, run_input
from ukf_orientation_node.core.profiles import load_filter_config


RATE = 285.714285714


def broad_trial_file(path, seconds: float = 20.0, seed: int = 3, rate: float = RATE):
    """A BROAD-layout file of simulated motion in SI units at ``rate`` Hz (truth = the simulator's)."""
    log = sim.simulate(seed=seed, duration=seconds, frozen_gyro_episodes=0)
    t_sim = log.t_imu - log.t_imu[0]
    n = int(t_sim[-1] * rate)
    t = np.arange(n) / rate
    q_true = quat.interpolate(t_sim, log.q_true, t)[0]
    omega = np.column_stack([np.interp(t, t_sim, log.omega_true[:, k]) for k in range(3)])
    force = np.column_stack([np.interp(t, t_sim, log.specific_force_true[:, k]) for k in range(3)])
    rng = np.random.default_rng(seed)
    io.savemat(str(path), {"imu_gyr": omega + rng.normal(0, 0.01, omega.shape) + [0.01, -0.005, 0.003],
                           "imu_acc": force + rng.normal(0, 0.05, force.shape), "opt_quat": q_true,
                           "movement": np.ones((n, 1), np.uint8), "sampling_rate": np.array([[rate]]),
                           "imu_mag": np.tile([20.0, 0.0, -40.0], (n, 1))})
    return path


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

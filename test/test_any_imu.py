"""Any IMU: generic defaults, foreign inputs (BROAD-layout .mat, rosbag2 bags), the replay of a
foreign log through the node (== the batch), and the generic defaults on BROAD trials."""
from __future__ import annotations

import csv

import numpy as np
import pytest
from helpers import REPO, assert_one_line_error, knock_until_answered, run_module, spin_until
from scipy import io

from imu_replay_node import quaternion as quat
from imu_replay_node import simulator as sim
from imu_replay_node.logs import load_broad_log
from ukf_orientation_node.batch import load_input, run_input
from ukf_orientation_node.config import default_params_file, load_filter_config, rig_params_file
from ukf_orientation_node.evaluation import benchmark_errors
from ukf_orientation_node.parameters import FilterConfig

BROAD = REPO.parent / "shared" / "data" / "broad"
needs_broad = pytest.mark.skipif(not any(BROAD.glob("*.mat")), reason=f"no BROAD trials in {BROAD}")
RATE = 285.714285714


def _broad_file(path, seconds: float = 20.0, seed: int = 3, rate: float = RATE):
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


def test_generic_defaults_are_the_table_and_have_no_rig_checks():
    generic = load_filter_config(default_params_file())
    assert generic == FilterConfig()
    assert generic.gyro_saturation == np.inf and generic.frozen_gyro_samples == 0 and generic.accel_norm_gate == np.inf
    rig = load_filter_config(rig_params_file())
    assert rig.gyro_saturation == 5.5 and rig.frozen_gyro_samples == 10


def test_measurement_noise_is_a_density_so_the_rate_does_not_change_the_answer(tmp_path):
    """The same motion sampled at 100 Hz and at 1 kHz gives the same attitude (per second, each
    rate's samples carry the same weight)."""
    slow, fast = (load_broad_log(_broad_file(tmp_path / f"r{r}.mat", rate=r)) for r in (100.0, 1000.0))
    errs = []
    for log in (slow, fast):
        out = run_input(load_input(log.path, "/imu/data_raw"), FilterConfig()).output
        errs.append(benchmark_errors(out.q, log.truth, log.movement).inclination_rmse)
    assert errs[0] < 1.5 and errs[1] < 1.5 and abs(errs[0] - errs[1]) < 0.35, errs


def test_ukf_batch_input_broad_file_writes_the_csv_and_the_benchmark_metric(tmp_path):
    f = _broad_file(tmp_path / "trial_A.mat")
    out = tmp_path / "out"
    res = run_module("ukf_orientation_node.batch", "--input", str(f), "--out", str(out))
    assert res.returncode == 0, res.stderr
    rows = list(csv.reader((out / "trial_A.csv").open()))
    log = load_broad_log(f)
    assert rows[0][:5] == ["t", "qw", "qx", "qy", "qz"] and len(rows) - 1 == len(log)
    q = np.array([[float(x) for x in r[1:5]] for r in rows[1:]])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert "inclination" in res.stdout and (out / "benchmark.md").is_file()
    expected = run_input(load_input(f, "/imu/data_raw"), load_filter_config()).output.q
    np.testing.assert_allclose(q, expected, atol=1e-12)       # the CSV is the filter's output


def test_ukf_batch_input_rejects_unknown_layouts_in_one_line(tmp_path):
    bad = tmp_path / "other.mat"
    io.savemat(str(bad), {"foo": np.zeros(3)})
    res = run_module("ukf_orientation_node.batch", "--input", str(bad), "--out", str(tmp_path / "o"))
    assert res.returncode == 2
    assert_one_line_error(res.stderr, "unknown layout", "other.mat")
    res = run_module("ukf_orientation_node.batch", "--input", str(REPO / "data/imu/imuRaw0.mat"), "--out",
                     str(tmp_path / "o"))
    assert res.returncode == 2
    assert_one_line_error(res.stderr, "--data-dir/--dataset")
    res = run_module("ukf_orientation_node.batch", "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "--input" in res.stderr


def test_ukf_batch_input_reads_a_recorded_bag(tmp_path):
    """A bag of the filter's own input topic (as orientation_recorder or ros2 bag record writes
    it): the batch reads its sensor_msgs/Imu and filters exactly as from the file."""
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from imu_replay_node.messages import raw_imu_message
    log = load_broad_log(_broad_file(tmp_path / "t.mat", seconds=8.0))
    bag = tmp_path / "bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/imu/data_raw", "sensor_msgs/msg/Imu", typestore=get_typestore(Stores.ROS2_JAZZY))
        for k in range(len(log)):
            msg = raw_imu_message(1000.0 + log.t[k], "imu_link", log.accel[k], log.gyro[k], np.ones(3), np.ones(3))
            w.write(c, int(1e9 * (1000.0 + log.t[k])), serialize_message(msg))
    from_bag = load_input(bag, "/imu/data_raw")
    assert len(from_bag) == len(log)
    np.testing.assert_allclose(from_bag.t - from_bag.t[0], log.t - log.t[0], atol=1e-6)
    out = tmp_path / "out"
    res = run_module("ukf_orientation_node.batch", "--input", str(bag), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert sum(1 for _ in (out / "bag.csv").open()) - 1 == len(log)
    res = run_module("ukf_orientation_node.batch", "--input", str(bag), "--imu-topic", "/nope", "--out", str(out))
    assert res.returncode == 2 and "/nope" in res.stderr


@pytest.mark.timeout(600)
def test_broad_file_through_replay_and_node_equals_the_batch(ros_context, executor_with, tmp_path):
    from rclpy.parameter import Parameter

    from imu_replay_node.replay_node import ImuReplayNode
    from ukf_orientation_node.node import UkfOrientationNode
    from test_nodes import Probe, _q
    f = _broad_file(tmp_path / "trial.mat", seconds=10.0)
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
    q_node = np.array([_q(m.quaternion) for m in probe.got["orientation"]])
    np.testing.assert_allclose(q_node, batch.q, rtol=0, atol=1e-12)
    assert len(probe.got["vicon/orientation"]) == n          # the truth rides on the ground-truth topic


@needs_broad
def test_generic_defaults_on_the_broad_trials():
    """Measured: 1.05 deg mean inclination RMSE online over the 15 trials (held-out folds give the
    same choice of densities, benchmarks/broad.py --cv); the rig configuration with its checks off
    and its noise rescaled by hand: 4.2 deg. Bound with margin."""
    generic = load_filter_config()
    errs = []
    for f in sorted(BROAD.glob("*.mat")):
        log = load_input(f, "/imu/data_raw")
        errs.append(benchmark_errors(run_input(log, generic).output.q, log.truth, log.movement).inclination_rmse)
    assert np.mean(errs) < 1.5, errs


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
    from imu_replay_node.messages import raw_imu_message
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



def test_quantize_to_stamps_equals_the_per_sample_conversion():
    """The vectorised rounding through ROS stamps is the scalar one, bit for bit, ties included."""
    from imu_replay_node.stamps import quantize_to_stamps, seconds_from_stamp, stamp_from_seconds
    rng = np.random.default_rng(5)
    t = np.concatenate([rng.uniform(0, 2 ** 31 - 1, 2000), 1.3e9 + np.cumsum(rng.uniform(0.005, 0.015, 2000)),
                        np.arange(2000) / RATE, [0.0, 2.5e-9, 3.5e-9, 1.0000000005, 2 ** 31 - 1.0]])
    expected = np.array([seconds_from_stamp(*stamp_from_seconds(x)) for x in t])
    np.testing.assert_array_equal(quantize_to_stamps(t), expected)
    for bad in (-1.0, 2.0 ** 31, np.inf, np.nan, 2 ** 31 - 1e-10):
        with pytest.raises(ValueError, match="ROS stamp"):
            quantize_to_stamps(np.array([1.0, bad]))

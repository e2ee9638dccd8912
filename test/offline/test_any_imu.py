"""Any IMU offline: generic defaults, foreign inputs (BROAD-layout .mat, rosbag2 bags) through
``ukf_batch --input``, and the generic defaults on BROAD trials."""
from __future__ import annotations
import csv
import numpy as np
from helpers import REAL_BROAD, REPO, assert_one_line_error, broad_trial_file, needs_real_broad, run_module
from scipy import io
from imu_replay_node.sensor.logs import load_broad_log
from ukf_orientation_node.offline.batch import load_input, run_input
from ukf_orientation_node.core.profiles import default_params_file, load_filter_config, rig_params_file
from ukf_orientation_node.offline.evaluation import benchmark_errors
from ukf_orientation_node.core.parameters import FilterConfig


def test_generic_defaults_are_the_table_and_have_no_rig_checks():
    generic = load_filter_config(default_params_file())
    assert generic == FilterConfig()
    assert generic.gyro_saturation == np.inf and generic.frozen_gyro_samples == 0 and generic.accel_norm_gate == np.inf
    rig = load_filter_config(rig_params_file())
    assert rig.gyro_saturation == 5.5 and rig.frozen_gyro_samples == 10


def test_measurement_noise_is_a_density_so_the_rate_does_not_change_the_answer(tmp_path):
    """The same motion sampled at 100 Hz and at 1 kHz gives the same attitude (per second, each
    rate's samples carry the same weight)."""
    slow, fast = (load_broad_log(broad_trial_file(tmp_path / f"r{r}.mat", rate=r)) for r in (100.0, 1000.0))
    errs = []
    for log in (slow, fast):
        out = run_input(load_input(log.path, "/imu/data_raw"), FilterConfig()).output
        errs.append(benchmark_errors(out.q, log.truth, log.movement).inclination_rmse)
    assert errs[0] < 1.5 and errs[1] < 1.5 and abs(errs[0] - errs[1]) < 0.35, errs


def test_ukf_batch_input_broad_file_writes_the_csv_and_the_benchmark_metric(tmp_path):
    f = broad_trial_file(tmp_path / "trial_A.mat")
    out = tmp_path / "out"
    res = run_module("ukf_orientation_node.offline.batch", "--input", str(f), "--out", str(out))
    assert res.returncode == 0, res.stderr
    rows = list(csv.reader((out / "trial_A.csv").open()))
    log = load_broad_log(f)
    assert rows[0][:5] == ["t", "qw", "qx", "qy", "qz"] and len(rows) - 1 == len(log)
    q = np.array([[float(x) for x in r[1:5]] for r in rows[1:]])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert "inclination" in res.stdout and (out / "benchmark.md").is_file()
    expected = run_input(load_input(f, "/imu/data_raw"), load_filter_config()).output.q
    np.testing.assert_allclose(q, expected, atol=1e-12)       # the CSV is the filter's output


def test_broad_truth_rows_that_are_no_rotation_are_missing_truth_without_warnings(tmp_path, recwarn):
    """``opt_quat`` rows of zeros (some exporters' lost frames), Inf or far from unit norm become NaN
    (missing truth, as BROAD marks it): not published by the replay, not scored (issue 27, 13)."""
    path = broad_trial_file(tmp_path / "t.mat", seconds=8.0)
    data = {k: v for k, v in io.loadmat(str(path)).items() if not k.startswith("__")}
    truth = data["opt_quat"].astype(float)
    truth[10] = 0.0
    truth[11] = np.inf
    truth[12] *= 3.0
    truth[13] *= 1.05                                   # slightly off: normalised, kept
    io.savemat(str(path), {**data, "opt_quat": truth})
    log = load_broad_log(path)
    assert np.isnan(log.truth[10:13]).all() and np.isfinite(log.truth[13]).all()
    np.testing.assert_allclose(np.linalg.norm(log.truth[np.isfinite(log.truth[:, 0])], axis=1), 1.0, atol=1e-12)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_ned_style_axes_get_one_hint_and_the_filter_runs(tmp_path):
    """An IMU whose axes are NED-style reads about -g on z when level: roll near 180 deg, so the
    batch (like the node) adds one note line that says why and what to do (issue 27, 13)."""
    from ukf_orientation_node.core.faults import axes_hint
    assert axes_hint([0.0, 0.0, 9.81]) is None and axes_hint([0.0, 9.81, 0.0]) is None
    assert axes_hint([0.3, 0.0, 30.0]) is None and "NED-style" in axes_hint([0.1, -0.2, -9.8])
    path = broad_trial_file(tmp_path / "ned.mat", seconds=8.0)
    data = {k: v for k, v in io.loadmat(str(path)).items() if not k.startswith("__")}
    flip = np.array([1.0, -1.0, -1.0])                   # ENU/FLU body axes -> FRD
    io.savemat(str(path), {**data, "imu_gyr": data["imu_gyr"] * flip, "imu_acc": data["imu_acc"] * flip})
    res = run_module("ukf_orientation_node.offline.batch", "--input", str(path), "--out", str(tmp_path / "o"),
                     timeout=300)
    assert res.returncode == 0, res.stderr
    notes = [ln for ln in res.stderr.splitlines() if "NED-style" in ln]
    assert len(notes) == 1 and notes[0].startswith(f"{path}: note: ") and "REP 145" in notes[0], res.stderr


def test_ukf_batch_input_rejects_unknown_layouts_in_one_line(tmp_path):
    bad = tmp_path / "other.mat"
    io.savemat(str(bad), {"foo": np.zeros(3)})
    res = run_module("ukf_orientation_node.offline.batch", "--input", str(bad), "--out", str(tmp_path / "o"))
    assert res.returncode == 2
    assert_one_line_error(res.stderr, "unknown layout", "other.mat")
    res = run_module("ukf_orientation_node.offline.batch", "--input", str(REPO / "data/imu/imuRaw0.mat"), "--out",
                     str(tmp_path / "o"))
    assert res.returncode == 2
    assert_one_line_error(res.stderr, "--data-dir/--dataset")
    res = run_module("ukf_orientation_node.offline.batch", "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "--input" in res.stderr


def test_ukf_batch_input_reads_a_recorded_bag(tmp_path):
    """A bag of the filter's own input topic (as orientation_recorder or ros2 bag record writes
    it): the batch reads its sensor_msgs/Imu and filters exactly as from the file."""
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from imu_replay_node.ros.messages import raw_imu_message
    log = load_broad_log(broad_trial_file(tmp_path / "t.mat", seconds=8.0))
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
    res = run_module("ukf_orientation_node.offline.batch", "--input", str(bag), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert sum(1 for _ in (out / "bag.csv").open()) - 1 == len(log)
    res = run_module("ukf_orientation_node.offline.batch", "--input", str(bag), "--imu-topic", "/nope",
                     "--out", str(out))
    assert res.returncode == 2 and "/nope" in res.stderr


@needs_real_broad
def test_generic_defaults_on_the_broad_trials():
    """Measured: 1.05 deg mean inclination RMSE online over the 15 trials (held-out folds give the
    same choice of densities, benchmarks/broad.py --cv); the rig configuration with its checks off
    and its noise rescaled by hand: 4.2 deg. Bound with margin."""
    generic = load_filter_config()
    errs = []
    for f in sorted(REAL_BROAD.glob("*.mat")):
        log = load_input(f, "/imu/data_raw")
        errs.append(benchmark_errors(run_input(log, generic).output.q, log.truth, log.movement).inclination_rmse)
    assert np.mean(errs) < 1.5, errs

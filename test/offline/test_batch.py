"""Batch mode: the estimate_rot grading contract, the ukf_batch console script, and the evaluation
functions against Vicon."""
from __future__ import annotations

import re

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import DEMO_DATA, REAL_DATA, needs_real_data

from imu_replay_node.common.errors import LogFormatError
from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor import simulator as sim
from imu_replay_node.sensor.logs import load_imu_log, load_vicon_log
from ukf_orientation_node.offline.batch import CSV_COLUMNS, estimate_rot
from ukf_orientation_node.offline.batch import main as batch_main
from ukf_orientation_node.offline.evaluation import accuracy, align_yaw, markdown_table, match_vicon, rotation_errors


def _check_rpy(result, n_samples):
    assert isinstance(result, tuple) and len(result) == 3
    for a in result:
        assert isinstance(a, np.ndarray)
        assert a.shape == (n_samples,) and a.dtype == np.float64
        assert np.all(np.isfinite(a))
    roll, pitch, yaw = result
    assert np.all(np.abs(roll) <= np.pi) and np.all(np.abs(yaw) <= np.pi)
    assert np.all(np.abs(pitch) <= np.pi / 2)
    # radians, not degrees: a hand-held log turns, yet never beyond the radian ranges above
    assert max(np.ptp(roll), np.ptp(pitch), np.ptp(yaw)) > 0.1


# -- estimate_rot --------------------------------------------------------------------------------------------
def test_estimate_rot_on_an_imu_only_data_dir(tmp_path):
    (tmp_path / "imu").mkdir()
    shutil.copy(DEMO_DATA / "imu" / "imuRaw0.mat", tmp_path / "imu" / "imuRaw0.mat")
    assert not (tmp_path / "vicon").exists()
    n = len(load_imu_log(tmp_path / "imu" / "imuRaw0.mat"))
    result = estimate_rot(0, data_dir=tmp_path)
    _check_rpy(result, n)
    # the returned arrays are independent copies, consistent with one ZYX quaternion per sample
    roll, pitch, yaw = result
    assert not np.shares_memory(roll, pitch)
    q = quat.from_euler_zyx(np.column_stack(result))
    np.testing.assert_allclose(quat.to_euler_zyx(q)[:, 1], pitch, atol=1e-9)
    # data_num may be a string; the same input gives the same output
    again = estimate_rot("0", data_dir=str(tmp_path))
    for a, b in zip(result, again):
        np.testing.assert_array_equal(a, b)


def test_estimate_rot_starts_from_the_accelerometer(tmp_path):
    (tmp_path / "imu").mkdir()
    shutil.copy(DEMO_DATA / "imu" / "imuRaw0.mat", tmp_path / "imu" / "imuRaw0.mat")
    roll, pitch, yaw = estimate_rot(0, data_dir=tmp_path)
    # yaw is unobservable: the filter starts at yaw 0; the demo log starts at rest
    assert abs(yaw[0]) < 1e-3
    vicon = load_vicon_log(DEMO_DATA / "vicon" / "viconRot0.mat")
    imu = load_imu_log(tmp_path / "imu" / "imuRaw0.mat")
    q_v, ok = match_vicon(vicon, imu.t[:100])
    rpy_v = quat.to_euler_zyx(q_v[ok])
    # with the shipped (real-rig) calibration on the simulated demo log, measured: 0.22 / 0.44 deg
    assert np.degrees(np.abs(roll[:100][ok] - rpy_v[:, 0])).mean() < 3.0
    assert np.degrees(np.abs(pitch[:100][ok] - rpy_v[:, 1])).mean() < 3.0


@needs_real_data
def test_estimate_rot_on_a_real_log(tmp_path):
    n = len(load_imu_log(REAL_DATA / "imu" / "imuRaw1.mat"))
    _check_rpy(estimate_rot(1, data_dir=REAL_DATA), n)


# -- ukf_batch ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def batch_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("batch") / "out"
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = batch_main(["--data-dir", str(DEMO_DATA), "--dataset", "0", "--out", str(out), "--plots"])
    return out, code, buf.getvalue()


def test_ukf_batch_writes_the_documented_csv(batch_out):
    out, code, stdout = batch_out
    assert code == 0
    n = len(load_imu_log(DEMO_DATA / "imu" / "imuRaw0.mat"))
    path = out / "estimate0.csv"
    assert f"{n} samples -> {path}" in stdout
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == list(CSV_COLUMNS)
    assert CSV_COLUMNS[:8] == ["t", "qw", "qx", "qy", "qz", "wx", "wy", "wz"]
    assert len(rows) == n + 1
    table = np.array(rows[1:], dtype=float)
    assert np.all(np.isfinite(table))
    col = {name: i for i, name in enumerate(CSV_COLUMNS)}
    imu = load_imu_log(DEMO_DATA / "imu" / "imuRaw0.mat")
    # the IMU stamps as the node sees them (rounded through ROS (sec, nanosec) stamps)
    np.testing.assert_allclose(table[:, col["t"]], imu.t, rtol=0, atol=1e-6)
    assert np.all(np.diff(table[:, col["t"]]) > 0)
    q = table[:, [col["qw"], col["qx"], col["qy"], col["qz"]]]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(table[:, [col["roll"], col["pitch"], col["yaw"]]], quat.to_euler_zyx(q), atol=1e-9)
    assert np.all(table[:, [col[f"P{i}{i}"] for i in range(6)]] > 0)
    assert set(np.unique(table[:, col["accel_used"]])) <= {0.0, 1.0}
    assert set(np.unique(table[:, col["gyro_used"]])) <= {0.0, 1.0}


def test_ukf_batch_writes_the_evaluation_and_plots(batch_out):
    out, _, stdout = batch_out
    md = (out / "evaluation.md").read_text()
    assert "| log | yaw aligned | rotation angle RMSE [deg] | roll [deg] | pitch [deg] | yaw [deg] | samples |" in md
    rows = [ln for ln in md.splitlines() if ln.startswith("| dataset 0 |")]
    assert len(rows) == 2 and rows[0].startswith("| dataset 0 | yes |") and rows[1].startswith("| dataset 0 | no |")
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        values = [float(c) for c in cells[2:6]]
        assert all(np.isfinite(v) and 0.0 <= v <= 180.0 for v in values)
        samples = re.fullmatch(r"(\d+)(?: \((\d+) Euler\))?", cells[6])     # "N" or "N (M Euler)"
        assert samples and int(samples[1]) > 3000 and int(samples[2] or samples[1]) <= int(samples[1])
    assert "mean rotation-angle RMSE (yaw aligned):" in md
    assert md in stdout or md.strip() in stdout
    for name in ("dataset0_filter.png", "dataset0_euler.png"):
        png = out / name
        assert png.is_file() and png.stat().st_size > 10_000
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_ukf_batch_without_vicon_writes_no_evaluation(tmp_path, capsys):
    (tmp_path / "imu").mkdir()
    shutil.copy(DEMO_DATA / "imu" / "imuRaw0.mat", tmp_path / "imu" / "imuRaw3.mat")
    assert batch_main(["--data-dir", str(tmp_path), "--dataset", "3", "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "estimate3.csv").is_file()
    assert not (tmp_path / "o" / "evaluation.md").exists()
    assert "estimate3.csv" in capsys.readouterr().out


# -- evaluation ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_vicon(tmp_path_factory):
    log = sim.simulate(seed=1, duration=20.0, frozen_gyro_episodes=0)
    _, vp = sim.write_mat(log, tmp_path_factory.mktemp("evalsim"), 1)
    return log, load_vicon_log(vp)


def test_accuracy_of_the_vicon_itself_is_zero(sim_vicon):
    log, vicon = sim_vicon
    t = log.t_imu
    q_v, ok = match_vicon(vicon, t)
    assert 0.9 < ok.mean() < 1.0  # dropouts, glitches and the different start/stop are excluded
    for aligned in (False, True):
        acc = accuracy(q_v, t, vicon, yaw_aligned=aligned)
        assert acc.samples == ok.sum() and acc.yaw_aligned == aligned
        for v in (acc.rotation_rmse, acc.roll_rmse, acc.pitch_rmse, acc.yaw_rmse, acc.yaw_offset_deg):
            assert abs(v) < 1e-6


def test_accuracy_of_the_truth_is_the_vicon_noise(sim_vicon):
    # Vicon noise 5e-4 rad per axis: measured rotation RMSE 0.041 deg with the clock offset, 1.86 deg without
    log, vicon = sim_vicon
    acc = accuracy(log.q_true, log.t_imu, vicon, yaw_aligned=False, clock_offset=log.vicon_clock_offset)
    assert acc.rotation_rmse < 0.1 and acc.roll_rmse < 0.15 and acc.pitch_rmse < 0.15 and acc.yaw_rmse < 0.15
    late = accuracy(log.q_true, log.t_imu, vicon, yaw_aligned=False)
    assert late.rotation_rmse > 10 * acc.rotation_rmse


@pytest.mark.parametrize("offset_deg", [30.0, -75.0, 170.0])
def test_constant_yaw_offset(sim_vicon, offset_deg):
    log, vicon = sim_vicon
    qz = quat.exp([0.0, 0.0, np.radians(offset_deg)])
    q_est = quat.multiply(qz, log.q_true)  # rotated about world z
    off = log.vicon_clock_offset
    raw = accuracy(q_est, log.t_imu, vicon, yaw_aligned=False, clock_offset=off)
    assert abs(raw.rotation_rmse - abs(offset_deg)) < 0.1
    assert abs(raw.yaw_rmse - abs(offset_deg)) < 0.5  # Euler yaw is off by the same angle
    assert raw.roll_rmse < 0.15 and raw.pitch_rmse < 0.15 and raw.yaw_offset_deg == 0.0
    al = accuracy(q_est, log.t_imu, vicon, yaw_aligned=True, clock_offset=off)
    assert al.rotation_rmse < 0.1 and al.yaw_rmse < 0.15
    assert abs(al.yaw_offset_deg + offset_deg) < 0.1  # the correction undoes the offset
    table = markdown_table([("x", al), ("x", raw)])
    assert "| x | yes | " in table and "| x | no | " in table and "'yaw aligned' yes: the initial yaw" in table


def test_align_yaw_and_rotation_errors():
    rng = np.random.default_rng(5)
    q_true = quat.normalize(rng.normal(size=(200, 4)))
    t = np.linspace(0.0, 2.0, 200)
    q_est = quat.multiply(quat.exp([0.0, 0.0, 0.4]), q_true)
    np.testing.assert_allclose(rotation_errors(q_est, q_true), 0.4, atol=1e-12)
    np.testing.assert_allclose(rotation_errors(-q_est, q_true), 0.4, atol=1e-12)  # sign-free
    aligned, offset = align_yaw(q_est, q_true, t)
    assert abs(offset + 0.4) < 1e-9
    np.testing.assert_allclose(rotation_errors(aligned, q_true), 0.0, atol=1e-7)


def test_euler_columns_leave_out_gimbal_lock_and_say_so():
    """Near pitch +-90 deg roll and yaw are undefined (issue 27, item 14): a 1-degree error there
    would read as tens of degrees of roll and yaw; those samples leave the Euler columns (the rotation
    angle keeps them) and the table says so. The streamed evaluation applies the same rule."""
    from imu_replay_node.sensor.logs import ViconLog
    from ukf_orientation_node.offline.evaluation import StreamingEvaluation
    t = np.linspace(0.0, 20.0, 2001)
    pitch = np.radians(np.minimum(t / 10.0, 1.0) * 89.5)
    q_true = np.array([quat.from_euler_zyx([0.0, p, 0.3]) for p in pitch])
    q_est = quat.multiply(q_true, quat.exp([np.radians(1.0), 0.0, 0.0])[None, :])       # 1 deg about body x
    vicon = ViconLog(path=Path("truth"), rotations=quat.to_matrix(q_true), t=t, valid=np.ones(t.size, bool))
    acc = accuracy(q_est, t, vicon, yaw_aligned=False)
    matched = match_vicon(vicon, t)[1]
    kept = int(np.count_nonzero(matched & (np.abs(np.degrees(pitch)) <= 80.0)))
    assert acc.samples == matched.sum() and 0 < acc.euler_samples == kept < acc.samples
    assert abs(acc.rotation_rmse - 1.0) < 0.01 and acc.roll_rmse < 1.5 and acc.yaw_rmse < 1.5
    assert f"({kept} Euler)" in acc.row()[-1] and "gimbal lock" in markdown_table([("x", acc)])
    streamed = StreamingEvaluation(vicon)
    streamed.add(np.arange(t.size), t, q_est, np.tile(np.eye(6) * 1e-4, (t.size, 1, 1)))
    raw = streamed.result().raw
    assert raw.euler_samples == kept
    np.testing.assert_allclose([raw.rotation_rmse, raw.roll_rmse, raw.pitch_rmse, raw.yaw_rmse],
                               [acc.rotation_rmse, acc.roll_rmse, acc.pitch_rmse, acc.yaw_rmse], rtol=1e-9)


def test_accuracy_without_overlap_raises(sim_vicon):
    log, vicon = sim_vicon
    with pytest.raises(LogFormatError) as info:  # a user error: ukf_batch reports it in one line
        accuracy(log.q_true, log.t_imu + 1e5, vicon)
    assert str(vicon.path) in str(info.value) and "overlap" in str(info.value)


def test_self_calibration_recovers_a_gyro_scale_error_and_keeps_a_good_one():
    """A 5 % z-sensitivity error (about what separates the real logs) is found again from the
    accelerometer innovations alone, and a correct calibration is left alone."""
    from imu_replay_node.sensor.calibration import ImuCalibration
    from imu_replay_node.sensor.logs import ImuLog
    from ukf_orientation_node.core.profiles import load_filter_config
    from ukf_orientation_node.offline.batch import run_log, self_calibrate_gyro_scale
    log = sim.simulate(seed=4, duration=40.0, frozen_gyro_episodes=0)
    imu = ImuLog(path=Path("sim"), counts=log.counts.astype(float), t=log.t_imu)
    true = sim.TRUE_CALIBRATION
    cfg = load_filter_config()
    kept = self_calibrate_gyro_scale(imu, true, cfg)
    assert np.allclose(kept.gyro_sensitivity, true.gyro_sensitivity)
    wrong_sens = np.array(true.gyro_sensitivity) * [1.0, 1.0, 1.05]
    wrong = ImuCalibration(accel_bias=true.accel_bias, accel_sensitivity=true.accel_sensitivity,
                           gyro_bias=true.gyro_bias, gyro_sensitivity=wrong_sens)
    fixed = self_calibrate_gyro_scale(imu, wrong, cfg)
    ratio = np.array(fixed.gyro_sensitivity) / np.array(true.gyro_sensitivity)
    assert abs(ratio[2] - 1.0) < 0.02 and np.allclose(ratio[:2], 1.0, atol=0.02), ratio

    def err(cal, self_calibrate):
        out = run_log(imu, cal, cfg, self_calibrate=self_calibrate).output
        q, _ = align_yaw(out.q, log.q_true, log.t_imu)
        return float(np.degrees(np.sqrt(np.mean(rotation_errors(q, log.q_true) ** 2))))
    assert err(wrong, True) < 0.7 * err(wrong, False)


def test_shipped_parameter_files_hold_numbers_not_strings():
    """PyYAML (YAML 1.1) reads ``1e-05`` as a string and ROS reads ``10`` as an integer: every
    numeric parameter the batch mode reads must come out as a float (or an int or a bool where the
    parameter table declares one: its default's type)."""
    from dataclasses import fields

    from ukf_orientation_node.core.profiles import load_filter_parameters, rig_params_file
    from ukf_orientation_node.core.ukf import FilterConfig
    params = load_filter_parameters(rig_params_file())
    defaults = FilterConfig()
    for f in fields(FilterConfig):
        value = params[f.name]
        items = value if isinstance(value, list) else [value]
        default = getattr(defaults, f.name)
        expected = type(default) if isinstance(default, (bool, int)) else float
        assert all(type(v) is expected for v in items), (f.name, value)


def test_truth_scores_align_the_yaw_and_measure_the_rest():
    """``truth_rotation_rmse`` / ``truth_consistency``: against a truth at the estimate's samples, a
    constant yaw offset is removed, a tilt offset is what remains, and d2 follows the covariance."""
    from ukf_orientation_node.offline.evaluation import truth_consistency, truth_rotation_rmse
    rng = np.random.default_rng(6)
    q_true = quat.normalize(rng.normal(size=(300, 4)))
    t = np.linspace(0.0, 3.0, 300)
    q_est = quat.multiply(quat.exp([0.0, 0.0, 0.7]), q_true)            # world-yaw offset only
    assert truth_rotation_rmse(q_est, q_true, t) < 1e-5
    tilted = quat.multiply(q_true, quat.exp([0.01, 0.0, 0.0]))           # 0.01 rad about body x
    assert truth_rotation_rmse(tilted, q_true, np.linspace(0.0, 0.1, 300)) == pytest.approx(np.degrees(0.01), rel=1e-3)
    cov = np.tile(np.diag([1e-4, 1e-4, 1e-4, 1.0, 1.0, 1.0]), (300, 1, 1))
    inside, nees = truth_consistency(tilted, cov, q_true, np.linspace(0.0, 0.1, 300))
    assert inside == 1.0 and nees == pytest.approx(1e-4 / 1e-4, rel=1e-2)   # (0.01 rad)^2 / 1e-4 rad^2
    inside, nees = truth_consistency(tilted, cov / 100.0, q_true, np.linspace(0.0, 0.1, 300))
    assert inside == 0.0 and nees == pytest.approx(100.0, rel=1e-2)

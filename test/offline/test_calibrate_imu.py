"""``calibrate_imu``: the Vicon auto-calibration recovers a simulated rig's constants and clock
offsets, and agrees with the real logs at rest."""
from __future__ import annotations
import numpy as np
import pytest
from helpers import REAL_DATA, REAL_DATASETS, needs_real_data
from dataclasses import replace
from imu_replay_node.sensor import simulator as sim
from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file
from ukf_orientation_node.offline.calibrate import (STILL_RATE, STILL_SAMPLES, accel_tilt_errors, align_log, calibrate,
                                                    fit_calibration, main as calibrate_main)
from imu_replay_node.sensor.calibration import GYRO_COLUMNS, ImuCalibration
from imu_replay_node.sensor.logs import load_dataset
from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor.calibration import load_calibration
from ukf_orientation_node.offline.evaluation import match_vicon


TRUE = sim.TRUE_CALIBRATION


G = 9.81


# -- auto-calibration against Vicon on simulated logs ---------------------------------------------------------
# Measured (seeds 0-7, one 40 s log each, frozen_gyro_episodes=0, offset 25 ms), at HEAD 4668dc3 / with the
# calibrate.py being reworked while these tests were written: |accel bias error| <= 0.30 / 0.25 counts,
# |accel sensitivity error| <= 0.47 / 0.59 %, |gyro bias error| <= 0.03 / 0.04 counts, |gyro sensitivity
# error| <= 0.20 / 0.21 %, |clock offset error| <= 0.67 / 0.15 ms. The two logs below (seeds 11, 12, offsets
# +31 / -18 ms) pooled: accel bias <= 0.11 / 0.13 counts, accel sensitivity <= 0.07 / 0.14 %, gyro bias
# <= 0.013 / 0.018 counts, gyro sensitivity <= 0.05 / 0.15 %, offsets +30.89 / -18.01 and +30.96 / -18.00 ms.
# Tolerances below leave a margin of >= 2.5x over the worst single-log value.
ACCEL_BIAS_TOL = 1.0      # counts


ACCEL_SENS_TOL = 0.015    # relative


GYRO_BIAS_TOL = 0.3       # counts


GYRO_SENS_TOL = 0.01      # relative


OFFSET_TOL = 0.003        # s


SIM_OFFSETS = {1: (11, 0.031), 2: (12, -0.018)}


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("simcal")
    for n, (seed, offset) in SIM_OFFSETS.items():
        sim.write_mat(sim.simulate(seed=seed, duration=40.0, frozen_gyro_episodes=0, vicon_clock_offset=offset), d, n)
    return d


@pytest.fixture(scope="module")
def sim_result(sim_dir):
    return calibrate(sim_dir, [1, 2])


# -- the shipped calibration on the real logs -----------------------------------------------------------------
REST_SECONDS = 1.5  # every real log starts with the board lying still


@pytest.fixture(scope="module")
def real_rest():
    cal = load_calibration()
    rows = []
    for n in REAL_DATASETS:
        imu, vicon = load_dataset(REAL_DATA, n)
        rest = imu.t < imu.t[0] + REST_SECONDS
        rows.append((n, imu, vicon, rest, cal.accel(imu.counts[rest])))
    return cal, rows


def test_calibration_recovers_the_simulators_constants(sim_result):
    cal = sim_result.calibration
    assert np.all(np.abs(cal.accel_bias - TRUE.accel_bias) < ACCEL_BIAS_TOL), cal.accel_bias
    assert np.all(np.abs(cal.accel_sensitivity / TRUE.accel_sensitivity - 1) < ACCEL_SENS_TOL), cal.accel_sensitivity
    assert np.all(np.abs(cal.gyro_bias - TRUE.gyro_bias) < GYRO_BIAS_TOL), cal.gyro_bias
    assert np.all(np.abs(cal.gyro_sensitivity / TRUE.gyro_sensitivity - 1) < GYRO_SENS_TOL), cal.gyro_sensitivity
    # the flip signs are found, not assumed
    np.testing.assert_array_equal(np.sign(cal.accel_sensitivity), np.sign(TRUE.accel_sensitivity))
    # residuals are at the sensor noise (accel: 1 count ~0.1 m/s^2; gyro: 0.7 count ~0.012 rad/s plus the
    # Vicon differentiation noise), measured 0.10-0.12 m/s^2 and 0.007-0.03 rad/s
    for fit in sim_result.accel:
        assert 0.05 < fit.residual < 0.2 and fit.samples > 300
    for fit in sim_result.gyro:
        assert 0.0 < fit.residual < 0.06 and fit.samples > 500


def test_clock_offset_is_recovered_per_log(sim_result):
    assert [log.name for log in sim_result.logs] == ["dataset 1", "dataset 2"]
    for log, (_, offset) in zip(sim_result.logs, SIM_OFFSETS.values()):
        assert abs(log.clock_offset - offset) < OFFSET_TOL, (log.name, log.clock_offset, offset)
        assert log.dropout_frames > 0 and log.glitch_frames > 0  # the simulator's quirks were seen
    # the report lists every log's offset in ms
    rows = {ln.split()[1]: float(ln.split()[2]) for ln in sim_result.report().splitlines()
            if ln.startswith("dataset ")}
    assert set(rows) == {"1", "2"}
    for n, (_, offset) in SIM_OFFSETS.items():
        assert abs(rows[str(n)] - 1000 * offset) < 1000 * OFFSET_TOL


def test_calibrated_accelerometer_agrees_with_vicon_tilt(sim_result):
    for log in sim_result.logs:
        err = accel_tilt_errors(sim_result.calibration, log)
        assert np.degrees(np.sqrt(np.mean(err["tilt"] ** 2))) < 1.5
        assert np.degrees(np.abs(np.mean(err["roll"]))) < 0.3 and np.degrees(np.abs(np.mean(err["pitch"]))) < 0.3


def test_calibrate_cli_writes_a_loadable_yaml(sim_dir, tmp_path, capsys):
    out = tmp_path / "sub" / "calibration.yaml"
    assert calibrate_main(["--data-dir", str(sim_dir), "--dataset", "1", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "clock offset" in stdout and f"wrote {out}" in stdout
    cal = ImuCalibration.from_yaml(out)
    assert np.all(np.abs(cal.accel_bias - TRUE.accel_bias) < ACCEL_BIAS_TOL)
    assert np.all(np.abs(cal.gyro_sensitivity / TRUE.gyro_sensitivity - 1) < GYRO_SENS_TOL)
    assert out.read_text().startswith("# Fitted by: calibrate_imu")


@needs_real_data
def test_gravity_magnitude_at_rest_on_real_logs(real_rest):
    # Measured with config/calibration.yaml: mean |a| over the first 1.5 s = 9.769, 9.768, 9.857 m/s^2
    # (logs 1, 2, 3; per-sample sd ~0.03), 9.798 averaged (file of HEAD 4668dc3); 9.791, 9.790, 9.880,
    # 9.820 averaged (re-fitted file of 55a8ed1).
    cal, rows = real_rest
    means = []
    for n, _, _, rest, a in rows:
        assert rest.sum() > 100
        norm = np.linalg.norm(a, axis=1)
        means.append(norm.mean())
        # one ADC count of the z accelerometer is 3300/(1023*332 mV/g)*9.81 = 0.096 m/s^2: each log's rest
        # mean is within one count of g
        count_z = 3300.0 / (1023.0 * abs(cal.accel_sensitivity[2])) * G
        assert 0.09 < count_z < 0.1
        assert abs(norm.mean() - G) < count_z, (n, norm.mean())
        assert norm.std() < 0.1
    assert abs(np.mean(means) - G) < 0.05, means


@needs_real_data
def test_accelerometer_roll_pitch_match_vicon_at_rest_on_real_logs(real_rest):
    # Measured (calibration of 4668dc3 / 55a8ed1): mean(accel - Vicon) roll -0.06/+0.00/-0.02 deg (both),
    # pitch +0.15/+0.02/+0.09 / +0.22/+0.09/+0.16 deg; per-sample max roll 0.19/0.05/0.45 deg, pitch
    # 0.52/0.23/0.69 / 0.59/0.30/0.76 deg. At rest the clock offset (measured +26/+28/-0.3 ms) changes these
    # by < 0.03 deg, so the Vicon stamps are used as they are.
    _, rows = real_rest
    for n, imu, vicon, rest, a in rows:
        q, ok = match_vicon(vicon, imu.t[rest])
        assert ok.sum() > 80, n  # Vicon starts up to 0.5 s after the IMU
        rpy = quat.to_euler_zyx(q[ok])
        a = a[ok]
        roll = np.arctan2(a[:, 1], a[:, 2])
        pitch = np.arctan2(-a[:, 0], np.hypot(a[:, 1], a[:, 2]))
        d_roll, d_pitch = np.degrees(roll - rpy[:, 0]), np.degrees(pitch - rpy[:, 1])
        assert abs(d_roll.mean()) < 1.0 and abs(d_pitch.mean()) < 1.0, (n, d_roll.mean(), d_pitch.mean())
        assert np.abs(d_roll).max() < 1.5 and np.abs(d_pitch).max() < 1.5, n


# -- a gyro freeze while the board rests (calibrate.py step 4, second half) --------------------------------------
# The rig's gyro sticks at counts about 8-14 above its rest reading (benchmarks/rig_freezes.py). At rest the
# accelerometer does not move, so the window rule misses the freeze. Measured on the two logs below (an 8 s
# rest, 4 s of it stuck; accelerometer noise 0.3 counts, as quiet as the real board's): one fit, gyro bias off by
# 0.41 / 0.32 / 0.33 counts; with the second fit 0.028 / 0.015 / 0.011 (clean logs: 0.024 / 0.016 / 0.006).
STUCK_ABOVE_REST = np.array([12.0, 8.0, 10.0])   # counts, body x y z


@pytest.fixture(scope="module")
def frozen_at_rest(tmp_path_factory):
    d = tmp_path_factory.mktemp("frozen_at_rest")
    logs, stuck = [], []
    for n, (seed, offset) in SIM_OFFSETS.items():
        log = sim.simulate(seed=seed, duration=40.0, frozen_gyro_episodes=0, vicon_clock_offset=offset,
                           static_seconds=8.0, accel_noise_counts=0.3)
        rel = log.t_imu - log.t_imu[0]
        inside = (rel >= 2.0) & (rel < 6.0)
        counts = log.counts.copy()
        counts[np.ix_(inside, list(GYRO_COLUMNS))] = np.round(TRUE.gyro_bias) + STUCK_ABOVE_REST
        sim.write_mat(replace(log, counts=counts), d, n)
        logs.append(align_log(*load_dataset(d, n), name=f"dataset {n}"))
        stuck.append(int(inside.sum()))
    return logs, stuck


def test_a_freeze_while_resting_is_left_out_of_the_gyro_fit(frozen_at_rest):
    logs, stuck = frozen_at_rest
    # the fault is real: the window rule (accelerometer motion) leaves it in, and one fit is biased by it
    assert all(log.gyro_ok.all() for log in logs)
    one_fit = fit_calibration(logs, leave_out_freezes_at_rest=False).calibration
    assert np.max(np.abs(one_fit.gyro_bias - TRUE.gyro_bias)) > 0.25, one_fit.gyro_bias
    result = fit_calibration(logs)
    for log, n_stuck in zip(result.logs, stuck):
        excluded = int((~log.gyro_ok).sum())
        assert n_stuck <= excluded <= n_stuck + 5, (log.name, excluded, n_stuck)
    cal = result.calibration
    assert np.all(np.abs(cal.gyro_bias - TRUE.gyro_bias) < 0.1), cal.gyro_bias
    assert np.all(np.abs(cal.gyro_sensitivity / TRUE.gyro_sensitivity - 1) < 0.003), cal.gyro_sensitivity


def test_the_calibrations_still_rule_is_the_rig_profiles():
    rig = load_filter_config(rig_params_file())
    assert (STILL_SAMPLES, STILL_RATE) == (rig.frozen_gyro_still_samples, rig.static_gyro_threshold)

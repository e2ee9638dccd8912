"""Tests of the rig simulator: layout of the written logs, sensor model, trajectory and log quirks."""
from __future__ import annotations

import time

import numpy as np
import pytest
from scipy import io

from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor import simulator as sim
from imu_replay_node.sensor.calibration import GYRO_COLUMNS, ImuCalibration
from imu_replay_node.sensor.logs import imu_path, load_imu_log, load_vicon_log, vicon_path

G = np.array([0.0, 0.0, 9.81])


@pytest.fixture(scope="module")
def log() -> sim.SimulatedLog:
    return sim.simulate(seed=0, duration=40.0)


@pytest.fixture(scope="module")
def written(log, tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    return d, sim.write_mat(log, d, 5)


def _rel(log: sim.SimulatedLog) -> np.ndarray:
    return log.t_imu - log.t_imu[0]


def _not_frozen(log: sim.SimulatedLog) -> np.ndarray:
    keep = np.ones(log.t_imu.size, bool)
    for a, b in log.frozen_intervals:
        keep &= ~((log.t_imu >= a) & (log.t_imu <= b))
    return keep


# -- determinism and shapes --------------------------------------------------------------------------
def test_deterministic_for_a_seed():
    a, b = sim.simulate(seed=7, duration=12.0), sim.simulate(seed=7, duration=12.0)
    c = sim.simulate(seed=8, duration=12.0)
    np.testing.assert_array_equal(a.counts, b.counts)
    np.testing.assert_array_equal(a.t_imu, b.t_imu)
    np.testing.assert_array_equal(a.vicon_rotations, b.vicon_rotations)  # NaNs compare equal here
    np.testing.assert_array_equal(a.t_vicon, b.t_vicon)
    assert a.frozen_intervals == b.frozen_intervals and a.vicon_glitches == b.vicon_glitches
    assert a.t_imu.size != c.t_imu.size or not np.array_equal(a.counts, c.counts)


def test_shapes_and_dtypes(log):
    t, m = log.t_imu.size, log.t_vicon.size
    assert 3800 < t < 4600 and 3500 < m < 4500
    assert log.counts.shape == (t, 6) and log.counts.dtype == np.uint16
    assert log.q_true.shape == (t, 4) and log.omega_true.shape == (t, 3)
    assert log.vicon_rotations.shape == (m, 3, 3) and log.q_vicon_true.shape == (m, 4)
    assert log.t_imu.dtype == np.float64 and 1.2e9 < log.t_imu[0] < 1.4e9
    np.testing.assert_allclose(np.linalg.norm(log.q_true, axis=1), 1.0, atol=1e-12)
    assert log.counts.max() <= 1023
    assert log.calibration is sim.TRUE_CALIBRATION


def test_true_calibration_differs_from_class_defaults():
    d = ImuCalibration()
    for name in ("accel_bias", "accel_sensitivity", "gyro_bias", "gyro_sensitivity"):
        assert not np.allclose(getattr(sim.TRUE_CALIBRATION, name), getattr(d, name)), name
    assert np.all(sim.TRUE_CALIBRATION.accel_sensitivity[:2] < 0) and sim.TRUE_CALIBRATION.accel_sensitivity[2] > 0


# -- files ------------------------------------------------------------------------------------------
def test_files_have_the_real_layout_and_round_trip(log, written):
    d, (ip, vp) = written
    assert ip == imu_path(d, 5) and vp == vicon_path(d, 5)
    raw = io.loadmat(str(ip))
    assert raw["vals"].dtype == np.uint16 and raw["vals"].shape == (6, log.t_imu.size)
    assert raw["ts"].dtype == np.float64 and raw["ts"].shape == (1, log.t_imu.size)
    rv = io.loadmat(str(vp))
    assert rv["rots"].dtype == np.float64 and rv["rots"].shape == (3, 3, log.t_vicon.size)
    assert rv["ts"].shape == (1, log.t_vicon.size)

    imu = load_imu_log(ip)
    np.testing.assert_array_equal(imu.counts, log.counts.astype(float))
    np.testing.assert_array_equal(imu.t, log.t_imu)
    vic = load_vicon_log(vp)
    np.testing.assert_array_equal(vic.t, log.t_vicon)
    np.testing.assert_array_equal(vic.rotations, log.vicon_rotations)
    expected_invalid = np.zeros(log.t_vicon.size, bool)
    for a, b in log.vicon_dropouts:
        expected_invalid[a:b] = True
    np.testing.assert_array_equal(~vic.valid, expected_invalid)


def test_file_size_and_speed(written):
    _, paths = written
    total = sum(p.stat().st_size for p in paths)
    assert total < 400 * 1024, total
    t0 = time.perf_counter()
    sim.simulate(seed=3, duration=40.0)
    assert time.perf_counter() - t0 < 1.0


# -- timing -----------------------------------------------------------------------------------------
def test_imu_sample_spacing(log):
    dt = np.diff(log.t_imu)
    assert dt.min() >= 0.006 - 2e-6 and dt.max() <= 0.014 + 2e-6
    assert 0.0093 < np.median(dt) < 0.0099
    assert np.std(dt) > 2e-4  # uneven, not a fixed rate
    assert abs(_rel(log)[-1] - 40.0) < 0.015


def test_vicon_timing_and_clock_offset(log):
    dv = np.diff(log.t_vicon)
    assert np.all(dv > 0) and 0.0095 < np.median(dv) < 0.0105 and np.std(dv) > 1e-4
    assert abs(log.t_vicon[0] - log.t_imu[0]) > 1e-3 and abs(log.t_vicon[-1] - log.t_imu[-1]) > 1e-3
    assert log.vicon_clock_offset == 0.025
    # vicon_ts = true_time + offset: frames whose true time is (almost) an IMU time show that orientation
    true_t = log.t_vicon - log.vicon_clock_offset
    k = np.clip(np.searchsorted(log.t_imu, true_t), 1, log.t_imu.size - 1)
    k = np.where(np.abs(log.t_imu[k - 1] - true_t) < np.abs(log.t_imu[k] - true_t), k - 1, k)
    close = np.abs(log.t_imu[k] - true_t) < 3e-4
    assert close.sum() > 50
    err = quat.angle(quat.multiply(quat.conjugate(log.q_true[k[close]]), log.q_vicon_true[close]))
    assert err.max() < 5e-3
    # ... and ignoring the offset is clearly worse during motion
    moving = close & (true_t - log.t_imu[0] > 5.0)
    k2 = np.clip(np.searchsorted(log.t_imu, log.t_vicon[moving]), 0, log.t_imu.size - 1)
    err2 = quat.angle(quat.multiply(quat.conjugate(log.q_true[k2]), log.q_vicon_true[moving]))
    assert np.median(err2) > 5 * np.median(err[moving[close]]) and np.median(err2) > 0.01


def test_vicon_clock_offset_sign_convention():
    a = sim.simulate(seed=2, duration=10.0, vicon_clock_offset=0.0)
    b = sim.simulate(seed=2, duration=10.0, vicon_clock_offset=0.1)
    np.testing.assert_allclose(b.t_vicon - a.t_vicon, 0.1, atol=2e-6)
    np.testing.assert_array_equal(a.t_imu, b.t_imu)
    err = quat.angle(quat.multiply(quat.conjugate(a.q_vicon_true), b.q_vicon_true))
    assert err.max() < 1e-4  # same true instants, stamped 0.1 s later by the Vicon clock


# -- trajectory ---------------------------------------------------------------------------------------
def test_static_stretch(log):
    static = _rel(log) < log.static_seconds - 0.05
    assert static.sum() > 250
    assert np.all(log.omega_true[static] == 0.0)
    assert np.all(np.linalg.norm(log.accel_world_true[static], axis=1) == 0.0)
    assert quat.angle(quat.multiply(quat.conjugate(log.q_true[0]), log.q_true[static])).max() < 1e-12
    gyro = log.counts[static][:, GYRO_COLUMNS].astype(float)
    np.testing.assert_allclose(gyro.mean(axis=0), sim.TRUE_CALIBRATION.gyro_bias, atol=0.2)
    assert np.abs(gyro - sim.TRUE_CALIBRATION.gyro_bias).max() <= 4.0
    assert 0.4 < gyro.std(axis=0).min() and gyro.std(axis=0).max() < 1.0
    tilt = np.rad2deg(np.arccos(quat.rotate(log.q_true[0], [0.0, 0.0, 1.0])[2]))
    assert 0.1 < tilt < 20.0
    # the board moves afterwards
    assert np.linalg.norm(log.omega_true[_rel(log) > log.static_seconds + 1.5], axis=1).mean() > 0.5


def test_motion_is_large_and_hand_like(log):
    moving = _rel(log) > log.static_seconds + 1.0
    w = np.linalg.norm(log.omega_true[moving], axis=1)
    assert 0.8 < np.median(w) < 2.5 and 3.0 < w.max() < 7.0
    pitch = np.rad2deg(quat.to_euler_zyx(log.q_true)[:, 1])
    assert np.abs(pitch).max() > 60.0
    kinds = [m[0] for m in log.manoeuvres]
    assert "yaw_turn" in kinds and "pitch" in kinds
    # a full yaw turn: the heading of the body x axis, unwrapped, sweeps at least 2 pi somewhere
    heading = np.unwrap(np.arctan2(*quat.rotate(log.q_true, [1.0, 0.0, 0.0])[:, 1::-1].T))
    assert np.ptp(heading) > 1.8 * np.pi
    a = np.linalg.norm(log.accel_world_true[moving], axis=1)
    assert 0.3 < np.sqrt(np.mean(a * a)) < 1.0


def test_omega_integrates_to_q_true(log):
    dt = np.diff(log.t_imu)[:, None]
    w_mid = 0.5 * (log.omega_true[:-1] + log.omega_true[1:])
    pred = quat.multiply(log.q_true[:-1], quat.exp(w_mid * dt))
    err = quat.angle(quat.multiply(quat.conjugate(pred), log.q_true[1:]))
    assert err.max() < 1e-3 and np.median(err) < 1e-4
    # the wrong (world-frame) convention would not match
    wrong = quat.multiply(quat.exp(w_mid * dt), log.q_true[:-1])
    assert np.median(quat.angle(quat.multiply(quat.conjugate(wrong), log.q_true[1:]))) > 10 * np.median(err)


# -- sensor model --------------------------------------------------------------------------------------
def test_accelerometer_measures_specific_force(log):
    cal = sim.TRUE_CALIBRATION
    acc = cal.accel(log.counts)
    static = _rel(log) < log.static_seconds - 0.05
    g_body = quat.rotate(quat.conjugate(log.q_true), G)
    assert abs(np.linalg.norm(acc[static].mean(axis=0)) - 9.81) < 0.05
    np.testing.assert_allclose(acc[static].mean(axis=0), g_body[static].mean(axis=0), atol=0.05)
    # everywhere: counts follow R^T (a_lin + g) within the noise; R^T g alone within the hand's acceleration
    np.testing.assert_allclose(log.specific_force_true,
                               quat.rotate(quat.conjugate(log.q_true), log.accel_world_true + G), atol=1e-9)
    res = acc - log.specific_force_true
    assert np.sqrt(np.mean(res ** 2)) < 0.15
    res_g = np.linalg.norm(acc - g_body, axis=1)
    assert 0.2 < np.sqrt(np.mean(res_g ** 2)) < 1.2
    # x and y read sign-flipped: level board, positive body x force -> counts below bias
    assert cal.accel_counts(np.array([1.0, 1.0, 1.0]))[:2].max() < cal.accel_bias[:2].min()


def test_gyro_matches_omega_outside_frozen_episodes(log):
    gyro = sim.TRUE_CALIBRATION.gyro(log.counts)
    keep = _not_frozen(log)
    rms = np.sqrt(np.mean((gyro[keep] - log.omega_true[keep]) ** 2, axis=0))
    assert np.all(rms < 0.03)
    assert np.all(np.abs(gyro[keep] - log.omega_true[keep]).max(axis=0) < 0.1)


def test_custom_calibration_is_used():
    cal = ImuCalibration(accel_bias=[480.0, 520.0, 490.0], accel_sensitivity=[-300.0, -310.0, 320.0],
                         gyro_bias=[360.0, 380.0, 365.0], gyro_sensitivity=[200.0, 180.0, 210.0])
    s = sim.simulate(seed=1, duration=6.0, calibration=cal, frozen_gyro_episodes=0, vicon_dropouts=0,
                     vicon_glitches=0)
    assert s.calibration is cal
    static = _rel(s) < s.static_seconds - 0.05
    np.testing.assert_allclose(s.counts[static][:, GYRO_COLUMNS].mean(axis=0), cal.gyro_bias, atol=0.3)
    assert np.sqrt(np.mean((cal.accel(s.counts) - s.specific_force_true) ** 2)) < 0.15


# -- quirks -----------------------------------------------------------------------------------------------
def test_frozen_gyro_episode(log):
    assert len(log.frozen_intervals) == 1
    a, b = log.frozen_intervals[0]
    assert a > log.t_imu[0] + log.static_seconds
    assert 1.3 < b - a < 1.6
    inside = np.flatnonzero((log.t_imu >= a) & (log.t_imu <= b))
    assert log.t_imu[inside[0]] == a and log.t_imu[inside[-1]] == b
    gyro_rows = log.counts[inside][:, 3:6]
    assert np.all(gyro_rows == gyro_rows[0])  # all three channels stuck
    assert np.any(log.counts[inside[-1] + 1, 3:6] != gyro_rows[0])  # and live again after
    # the board keeps moving: true rate and accelerometer change
    assert np.ptp(log.omega_true[inside], axis=0).max() > 0.5
    assert np.ptp(log.counts[inside][:, :3].astype(int), axis=0).max() > 5


def test_frozen_episode_count_is_a_parameter():
    none = sim.simulate(seed=4, duration=15.0, frozen_gyro_episodes=0)
    assert none.frozen_intervals == []
    two = sim.simulate(seed=4, duration=30.0, frozen_gyro_episodes=2)
    assert len(two.frozen_intervals) == 2
    (a0, b0), (a1, b1) = two.frozen_intervals
    assert b0 < a1
    for a, b in two.frozen_intervals:
        rows = two.counts[(two.t_imu >= a) & (two.t_imu <= b)][:, 3:6]
        assert len(rows) > 100 and np.all(rows == rows[0])


def test_vicon_dropouts_and_glitch(log):
    rots = log.vicon_rotations
    nan = ~np.all(np.isfinite(rots), axis=(1, 2))
    assert len(log.vicon_dropouts) == 2 and len(log.vicon_glitches) == 1
    expected = np.zeros(nan.size, bool)
    for a, b in log.vicon_dropouts:
        assert 3 <= b - a <= 25
        expected[a:b] = True
    np.testing.assert_array_equal(nan, expected)
    assert np.all(np.isnan(rots[nan]))

    q_meas = np.full((rots.shape[0], 4), np.nan)
    q_meas[~nan] = quat.from_matrix(rots[~nan])
    err = np.rad2deg(quat.angle(quat.multiply(quat.conjugate(log.q_vicon_true), q_meas)))
    (g0, g1), = log.vicon_glitches
    assert 2 <= g1 - g0 <= 6
    assert np.all((err[g0:g1] > 19.0) & (err[g0:g1] < 41.0))
    good = ~nan
    good[g0:g1] = False
    assert err[good].max() < 0.5  # elsewhere only small Vicon noise
    # the glitch shows up as a jump between consecutive frames, and it comes back
    step = np.rad2deg(quat.angle(quat.multiply(quat.conjugate(q_meas[:-1]), q_meas[1:])))
    assert step[g0 - 1] > 15.0 and step[g1 - 1] > 15.0
    assert np.nanmax(np.delete(step, [g0 - 1, g1 - 1])) < 10.0


def test_no_vicon_events_when_disabled():
    s = sim.simulate(seed=5, duration=8.0, vicon_dropouts=0, vicon_glitches=0)
    assert s.vicon_dropouts == [] and s.vicon_glitches == []
    assert np.all(np.isfinite(s.vicon_rotations))


def test_invalid_parameters_raise():
    from imu_replay_node.common.errors import ParameterError
    with pytest.raises(ParameterError, match="duration"):
        sim.simulate(duration=-1.0)
    with pytest.raises(ParameterError, match="static_seconds"):
        sim.simulate(duration=5.0, static_seconds=6.0)
    with pytest.raises(ParameterError, match="too short"):
        sim.simulate(duration=6.0, frozen_gyro_episodes=5)


# -- CLI --------------------------------------------------------------------------------------------------
def test_cli_writes_files(tmp_path, capsys):
    rc = sim.main(["--out", str(tmp_path), "--dataset", "9", "--seed", "1", "--duration", "8",
                   "--vicon-glitches", "0"])
    assert rc == 0
    out = capsys.readouterr().out
    ip, vp = imu_path(tmp_path, 9), vicon_path(tmp_path, 9)
    assert str(ip) in out and str(vp) in out and "KiB" in out
    imu = load_imu_log(ip)
    assert 7.9 < imu.t[-1] - imu.t[0] <= 8.0
    assert load_vicon_log(vp).valid.sum() > 600
    with pytest.raises(SystemExit) as exc:
        sim.main(["--out", str(tmp_path), "--duration", "-3"])
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_varied_logs_differ_as_the_rigs_logs_do():
    """``varied_logs``: each log's true gyro sensitivity off the nominal constants by a few per cent,
    every other one with a 1 s frozen gap, no Vicon faults, reproducible."""
    logs = sim.varied_logs(4, duration=12.0)
    again = sim.varied_logs(4, duration=12.0)
    assert [lg.seed for lg in logs] == [300, 301, 302, 303]
    for i, (lg, lg2) in enumerate(zip(logs, again)):
        np.testing.assert_array_equal(lg.counts, lg2.counts)
        rel = lg.calibration.gyro_sensitivity / sim.TRUE_CALIBRATION.gyro_sensitivity - 1.0
        assert np.all(np.abs(rel) < 5 * sim.VARIED_SENSITIVITY_SPREAD) and np.any(rel != 0.0)
        assert len(lg.frozen_intervals) == i % 2
        if lg.frozen_intervals:
            a, b = lg.frozen_intervals[0]
            assert 0.9 <= b - a <= 1.0
        assert not lg.vicon_dropouts and not lg.vicon_glitches
    sens = np.array([lg.calibration.gyro_sensitivity for lg in logs])
    assert len({tuple(s) for s in sens}) == 4

"""The estimator's extensions (gyro-bias state, rest detection, accelerometer low-pass) and the
magnetometer (heading-only update, disturbance rejection), on simulated motion with known truth
and, where the data are here, on BROAD trials."""
from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import FIELD_WORLD, GYRO_BIAS, REAL_BROAD, needs_real_broad, simulated_motion

from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor import simulator as sim
from imu_replay_node.sensor.logs import load_broad_log
from imu_replay_node.sensor.magnetometer import match_to_imu
from ukf_orientation_node.core import kernels as k
from ukf_orientation_node.core.parameters import FilterConfig
from ukf_orientation_node.core.ukf import QuaternionUKF, run_filter
from ukf_orientation_node.offline.evaluation import (benchmark_error_angles, benchmark_errors,
                                                    inclination_consistency, inclination_nees,
                                                    signed_heading_error)


# -- gyro bias ---------------------------------------------------------------------------------------------
def test_bias_state_learns_the_gyro_bias_in_motion():
    """No rest anywhere (the board moves from the first sample): the bias state still converges,
    from the accelerometer's view of the tilt drift, and the tilt is better for it."""
    t, gyro, accel, _, q_true = simulated_motion(static=0.0, seconds=90.0)
    cfg = FilterConfig(gyro_bias_estimation=True, rest_seconds=0.0, startup_bias_seconds=0.0, accel_lowpass_seconds=0.0)
    out = run_filter(t, gyro, accel, cfg)
    err = np.linalg.norm(out.gyro_bias[-500:].mean(axis=0) - GYRO_BIAS)
    assert err < 0.3 * np.linalg.norm(GYRO_BIAS), (out.gyro_bias[-1], GYRO_BIAS)
    plain = run_filter(t, gyro, accel, cfg.replace(gyro_bias_estimation=False))
    assert plain.gyro_bias is None and plain.covariance.shape[1:] == (6, 6) and out.covariance.shape[1:] == (9, 9)
    incl = [benchmark_errors(o.q, q_true).inclination_rmse for o in (out, plain)]
    assert incl[0] < incl[1], incl


def test_rest_detection_reports_rest_and_pins_the_bias():
    """At rest (the first 10 s) the detector says so after rest_seconds and the zero-rate pseudo
    measurement makes the bias the mean gyro; in motion it is not at rest."""
    t, gyro, accel, _, _ = simulated_motion(static=10.0, seconds=30.0)
    cfg = FilterConfig(gyro_bias_estimation=True, rest_seconds=1.5, startup_bias_seconds=0.0)
    ukf = QuaternionUKF(cfg)
    at_rest = np.empty(t.shape[0], bool)
    bias_at_10s = None
    for i in range(t.shape[0]):
        at_rest[i] = ukf.step(t[i], gyro[i], accel[i]).at_rest
        if bias_at_10s is None and t[i] >= 9.9:
            bias_at_10s = ukf.gyro_bias
    assert not at_rest[t < 1.4].any() and at_rest[(t > 2.0) & (t < 9.9)].all()
    assert at_rest[t > 12.0].mean() < 0.05
    assert np.abs(bias_at_10s - GYRO_BIAS).max() < 4e-3, bias_at_10s      # from 0.03 rad/s off at the start
    assert ukf.status.rest_samples == int(at_rest.sum())


def test_appendix_configuration_is_the_plain_six_state_ukf():
    """Every extension is one switch: the Appendix configuration has the 6 x 6 covariance, no bias
    state, no rest or low-pass, and still tracks the tilt; each extension changes the answer."""
    t, gyro, accel, _, q_true = simulated_motion(seconds=30.0, bias=np.zeros(3))
    plain = FilterConfig.appendix()
    switches = (plain.state_size, plain.rest_seconds, plain.accel_lowpass_seconds, plain.startup_bias_seconds)
    assert switches == (6, 0, 0, 0)
    assert (plain.rate_orientation_noise, plain.heading_process_noise, plain.smoother_accel_lowpass_seconds,
            plain.smoother_decouple_heading) == (0.0, 0.0, 0.0, False)      # round two's too
    out = run_filter(t, gyro, accel, plain)
    assert out.covariance.shape[1:] == (6, 6) and out.gyro_bias is None and out.status.rest_samples == 0
    assert benchmark_errors(out.q, q_true).inclination_rmse < 2.0
    for change in ({"gyro_bias_estimation": True}, {"rest_seconds": 1.5}, {"accel_lowpass_seconds": 1.0}):
        assert not np.array_equal(run_filter(t, gyro, accel, plain.replace(**change)).q, out.q), change


def test_low_pass_rejects_the_bodys_own_acceleration():
    """Hand motion plus a 4 m/s^2 shake of the whole body (1.3 and 0.9 Hz, horizontal), an exact
    gyro: after the start-up (8 s; the first attitude comes from a shaken sample either way) the
    inertial-frame low-pass keeps the tilt where the raw accelerometer is pulled off by the motion.
    VQF's gyro-integrated frame (exactly inertial with this gyro) does it best; the 6-D default, the
    estimate's frame, less well (0.75 against 0.46 deg, raw 0.87: the price of following the
    estimate instead of the gyro, ``benchmarks/estimator_round2.md``) but still better than raw."""
    log = sim.simulate(seed=7, duration=40.0, frozen_gyro_episodes=0)
    t = log.t_imu - log.t_imu[0]
    accel = sim.shaken_specific_force(log, 4.0)
    raw = FilterConfig(accel_lowpass_seconds=0.0)
    after = t > 8.0
    errs = [benchmark_errors(run_filter(t, log.omega_true, accel, c).q[after], log.q_true[after]).inclination_rmse
            for c in (raw, raw.replace(accel_lowpass_seconds=2.0, accel_lowpass_estimate_frame=False), FilterConfig())]
    assert errs[1] < 0.6 * errs[0] and errs[2] < 0.9 * errs[0], errs


def test_the_accelerometer_does_not_turn_the_heading():
    """6-D, an exact gyro, hand motion plus a 2 m/s^2 horizontal shake, the raw accelerometer: gravity holds
    no heading, so with ``accel_decouple_heading`` (the default) the heading is the gyro's integral and the
    accelerometer only levels. With its full gain the filter's tilt-heading correlations let the shaken
    accelerometer turn the heading: yaw error (start heading removed) rms 0.44 / 0.51 / 0.54 deg against
    0.86 / 0.83 / 0.99 on seeds 7-9, the inclination the same (1.18 / 1.22 / 1.17 deg both)."""
    raw = FilterConfig(accel_lowpass_seconds=0.0)
    for seed in (7, 8, 9):
        log = sim.simulate(seed=seed, duration=40.0, frozen_gyro_episodes=0)
        t = log.t_imu - log.t_imu[0]
        accel = sim.shaken_specific_force(log, 2.0)
        yaw, inclination = [], []
        for cfg in (raw, raw.replace(accel_decouple_heading=False)):
            q = run_filter(t, log.omega_true, accel, cfg).q
            heading = signed_heading_error(q, log.q_true)
            yaw.append(np.degrees(np.sqrt(np.mean((heading - heading[0]) ** 2))))
            inclination.append(benchmark_errors(q, log.q_true).inclination_rmse)
        assert yaw[0] < 0.75 * yaw[1], (seed, yaw)
        assert abs(inclination[0] - inclination[1]) < 0.05, (seed, inclination)


def test_smoother_runs_its_own_low_pass():
    """The smoother's forward pass low-passes with ``smoother_accel_lowpass_seconds`` (0: the raw
    accelerometer) and its own noise density, not the online filter's: in 9-D, and in 6-D without
    the zero-phase accelerometer; always in the gyro-integrated frame (the online filter's 6-D
    estimate frame is not the smoother's)."""
    default = FilterConfig()
    assert default.offline(magnetometer=True).accel_lowpass_seconds == default.smoother_accel_lowpass_seconds > 0.0
    assert default.offline().accel_lowpass_seconds == default.smoother_zero_phase_seconds > 0.0
    assert default.accel_lowpass_estimate_frame and not default.offline().accel_lowpass_estimate_frame
    cfg = FilterConfig(accel_lowpass_seconds=2.0, smoother_noise_scale=1.0, smoother_accel_lowpass_seconds=0.0,
                       smoother_zero_phase_seconds=0.0)
    assert cfg.offline().accel_lowpass_seconds == 0.0
    assert cfg.offline().replace(accel_lowpass_seconds=2.0, accel_lowpass_estimate_frame=True) == cfg
    t, gyro, accel, _, _ = simulated_motion(seconds=20.0)
    np.testing.assert_array_equal(run_filter(t, gyro, accel, cfg, smooth=True).q,
                                  run_filter(t, gyro, accel, cfg.offline(), smooth=True).q)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(quat.angle(quat.multiply(quat.conjugate(a), b)))


def test_noise_level_scales_the_covariance_and_keeps_the_estimate():
    """``noise_scaled(c)``: every gain stays, so the estimate stays (to hundredths of a degree: the
    sigma points spread with the covariance) while the covariance scales by c."""
    t, gyro, accel, mag, _ = simulated_motion(seconds=30.0)
    cfg = FilterConfig()
    for c, use_mag in ((0.5, None), (2.0, mag)):
        a, b = (run_filter(t, gyro, accel, x, mag=use_mag) for x in (cfg, cfg.noise_scaled(c)))
        late = t > 5.0
        assert _angle_deg(a.q[late], b.q[late]).max() < 0.05
        ratio = b.covariance[late][:, [0, 1, 2], [0, 1, 2]] / a.covariance[late][:, [0, 1, 2], [0, 1, 2]]
        assert np.median(ratio) == pytest.approx(c, rel=0.03), np.median(ratio)
    scaled = cfg.noise_scaled(4.0)
    assert scaled.process_noise == tuple(4.0 * x for x in cfg.process_noise)
    assert scaled.rest_rate_std == pytest.approx(2.0 * cfg.rest_rate_std)
    assert scaled.initial_covariance == tuple(4.0 * x for x in cfg.initial_covariance)


def test_smoother_noise_scale_sets_the_smoothed_covariance_only():
    t, gyro, accel, _, _ = simulated_motion(seconds=30.0)
    base, cfg = FilterConfig(smoother_noise_scale=1.0), FilterConfig(smoother_noise_scale=0.25)
    offline = cfg.offline()
    assert offline.smoother_noise_scale == 1.0 and offline.offline() is offline
    assert offline == base.noise_scaled(0.25).replace(accel_lowpass_seconds=base.smoother_zero_phase_seconds,
                                                      accel_lowpass_estimate_frame=False,
                                                      accel_lowpass_noise=0.25 * base.smoother_zero_phase_noise)
    nine = cfg.offline(magnetometer=True)
    assert nine == base.noise_scaled(0.25).replace(accel_lowpass_seconds=base.smoother_accel_lowpass_seconds,
                                                   accel_lowpass_estimate_frame=False,
                                                   accel_lowpass_noise=0.25 * base.smoother_accel_lowpass_noise)
    assert nine.offline(magnetometer=True) is nine
    np.testing.assert_array_equal(run_filter(t, gyro, accel, cfg).q, run_filter(t, gyro, accel, base).q)  # online
    a, b = (run_filter(t, gyro, accel, x, smooth=True) for x in (base, cfg))
    late = t > 5.0
    assert _angle_deg(a.q[late], b.q[late]).max() < 0.05
    ratio = b.covariance[late][:, [0, 1], [0, 1]] / a.covariance[late][:, [0, 1], [0, 1]]
    assert np.median(ratio) == pytest.approx(0.25, rel=0.03), np.median(ratio)


@needs_real_broad
@pytest.mark.parametrize("smooth", [False, True], ids=["online", "smoothed"])
def test_generic_defaults_are_honest_on_broad(smooth):
    """Generic defaults on every BROAD trial here: >= 95 % of the scored samples inside the
    inclination's 3-sigma bound (2 dof) and a mean NEES near 2."""
    inside, nees, weight = [], [], []
    for f in sorted(REAL_BROAD.glob("*.mat")):
        log = load_broad_log(f)
        out = run_filter(log.t, log.gyro, log.accel, FilterConfig(), smooth=smooth)
        i, d = inclination_consistency(out.q, out.covariance, log.truth, log.movement)
        inside.append(i)
        nees.append(d)
        weight.append(log.movement.sum())
    inside_all, nees_all = np.average(inside, weights=weight), np.average(nees, weights=weight)
    # measured: online 96.9 % and NEES 1.99, smoothed 97.4 % and 2.03 (2 expected; in-sample: the
    # level was chosen on these trials, held out 2.45 / 2.14, tools/levels_broad.md)
    assert inside_all >= 0.95 and 1.5 <= nees_all <= 2.5, (inside_all, nees_all)


def test_inclination_consistency_is_blind_to_heading():
    """A pure heading offset is no inclination error; a tilt error of one sigma gives d2 = 1."""
    q = quat.normalize(np.random.default_rng(0).normal(size=(50, 4)))
    turn = np.array([math.cos(0.4), 0.0, 0.0, math.sin(0.4)])
    cov = np.tile(np.eye(6) * 1e-4, (50, 1, 1))
    assert inclination_consistency(q, cov, quat.multiply(turn[None, :], q))[1] < 1e-12
    tilt = np.array([math.cos(0.005), math.sin(0.005), 0.0, 0.0])         # 0.01 rad about world x
    inside, nees = inclination_consistency(q, cov, quat.multiply(tilt[None, :], q))
    assert inside == 1.0 and nees == pytest.approx(1.0, rel=1e-3)
    truth = quat.multiply(tilt[None, :], q)
    truth[[3, 7]] = np.nan                                              # optical dropouts
    d2 = inclination_nees(q, cov, truth)
    assert np.isnan(d2[[3, 7]]).all() and d2[~np.isnan(d2)] == pytest.approx(np.ones(48), rel=1e-3)
    scored = np.arange(50) % 2 == 0
    assert inclination_consistency(q, cov, truth, scored)[1] == pytest.approx(1.0, rel=1e-3)


# -- magnetometer ------------------------------------------------------------------------------------------
def _mag_state(q, v, cov, norm, dip):
    aux, counts = np.zeros(k.N_AUX), np.zeros(k.N_COUNTS, np.int64)
    aux[k.A_MAG_INIT], aux[k.A_MAG_NORM], aux[k.A_MAG_DIP] = 1.0, norm, dip
    aux[k.A_MAG_QUIET_SECONDS] = 1.0
    return aux, counts


def test_mag_update_is_the_heading_only_kalman_update():
    """Small covariance, level-ish attitude: the unscented heading update equals the linearised
    Kalman update with H from finite differences, its rotation projected on the world vertical
    (the tilt does not change), and P+ = P - K Pxz^T - Pxz K^T + K S K^T."""
    rng = np.random.default_rng(1)
    q = quat.normalize(np.array([1.0, 0.05, -0.03, 0.4]))
    v = np.zeros(6)
    a = rng.normal(size=(9, 9))
    cov = (a @ a.T + 9 * np.eye(9)) * 1e-6
    heading_error = 0.03
    turn = np.array([math.cos(heading_error / 2), 0.0, 0.0, math.sin(heading_error / 2)])
    m = quat.to_matrix(quat.multiply(turn, q)).T @ FIELD_WORLD        # the field of a turned truth
    params = k.pack_config(FilterConfig(mag_heading_noise=1e-4))
    dt = 0.01
    norm, dip = np.linalg.norm(m), math.asin(-(quat.to_matrix(q)[2] @ m) / np.linalg.norm(m))
    aux, counts = _mag_state(q, v, cov, norm, dip)
    q_new, v_new, cov_new = q.copy(), v.copy(), cov.copy()
    k._mag_step(q_new, v_new, cov_new, aux, counts, params, m, dt)
    assert counts[k.C_MAG_USED] == 1

    def h(delta):
        return k._field_heading(quat.multiply(q, quat.exp(delta)), m)
    eps = 1e-6
    jac = np.zeros(9)
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        jac[i] = (h(d) - h(-d)) / (2 * eps)
    s = jac @ cov @ jac + 1e-4 / dt
    pxz = cov @ jac
    gain = pxz / s
    up = quat.to_matrix(q)[2]
    gain[:3] = (up @ gain[:3]) * up
    gain[3:] = 0.0
    nu = k._wrap(math.pi / 2 - h(np.zeros(3)))
    assert nu == pytest.approx(heading_error, abs=1e-9)
    expected_q = quat.multiply(q, quat.exp(gain[:3] * nu))
    np.testing.assert_allclose(quat.multiply(q_new, quat.conjugate(expected_q))[1:], 0.0, atol=2e-6)
    expected_cov = cov - np.outer(gain, pxz) - np.outer(pxz, gain) + s * np.outer(gain, gain)
    np.testing.assert_allclose(cov_new, expected_cov, atol=1e-7, rtol=0)      # entries ~1e-5: 1 %
    np.testing.assert_array_equal(v_new, v)
    # heading only: the change is a turn about the world vertical
    change = quat.multiply(q_new, quat.conjugate(q))
    assert abs(change[1]) < 1e-12 and abs(change[2]) < 1e-12 and change[3] > 0


def test_first_mag_sample_sets_the_heading_and_it_stays():
    """The truth is turned 100 deg away from the filter's start and the magnetometer comes in only
    after 10 s: its first sample brings the heading to magnetic north, the rest keep it there;
    before it, the filter is 6-D (the magnetometer changes nothing)."""
    t, gyro, accel, mag, q_true = simulated_motion(seconds=40.0, yaw_offset=math.radians(100.0))
    mag[t < 10.0] = np.nan
    cfg = FilterConfig(gyro_bias_estimation=True, rest_seconds=1.5)
    out = run_filter(t, gyro, accel, cfg, mag=mag)
    six = run_filter(t, gyro, accel, cfg)
    before = t < 10.0
    np.testing.assert_array_equal(out.q[before], six.q[before])
    heading = np.degrees(benchmark_error_angles(out.q, q_true)[1])
    assert heading[before].mean() > 80.0
    assert heading[t > 11.0].max() < 4.0 and np.sqrt(np.mean(heading[t > 11.0] ** 2)) < 2.0
    # 9-D inclination no worse than 6-D with the same accelerometer low-pass (once the heading is fused,
    # 9-D runs it in the gyro-integrated frame, not the estimate's)
    six_gyro_frame = run_filter(t, gyro, accel, cfg.replace(accel_lowpass_estimate_frame=False))
    incl = [benchmark_errors(o.q[t > 11.0], q_true[t > 11.0]).inclination_rmse for o in (out, six_gyro_frame)]
    assert incl[0] <= incl[1] + 0.05, incl


def test_magnet_fixed_to_the_sensor_is_rejected():
    """20 s with a magnet on the board (a body-frame offset of 25 uT whose effect on heading
    changes as the board turns): most samples are rejected, the heading error stays well below
    what fusing them anyway (checks off) gives, and is back within 3 deg 5 s after the magnet is
    gone. (Not all: where the bent field's norm and dip happen to match the reference for 0.5 s
    it is fused; measured 36 deg rms during the disturbance against 64 unprotected.)"""
    def magnet(t):
        return np.where(((t > 20.0) & (t < 40.0))[:, None], np.array([25e-6, -10e-6, 5e-6]), 0.0)
    t, gyro, accel, mag, q_true = simulated_motion(seconds=60.0, bias=np.zeros(3), mag_offset=magnet)
    cfg = FilterConfig()
    on = run_filter(t, gyro, accel, cfg, mag=mag)
    off = run_filter(t, gyro, accel, cfg.replace(mag_norm_tolerance=10.0, mag_dip_tolerance=3.2, mag_heading_gate=3.2),
                     mag=mag)
    head_on, head_off = (np.degrees(benchmark_error_angles(o.q, q_true)[1]) for o in (on, off))
    during = (t > 20.0) & (t < 40.0)
    rms = [float(np.sqrt(np.mean(h[during] ** 2))) for h in (head_on, head_off)]
    assert rms[0] < 0.7 * rms[1], rms
    assert head_on[t < 20.0].max() < 3.0 and head_on[t > 45.0].max() < 3.0
    assert on.status.mag_rejected >= 0.85 * during.sum() and off.status.mag_rejected == 0


def test_a_field_that_changes_for_good_becomes_the_reference():
    """After mag_rejection_seconds of a steady new field (another room: norm and dip changed) the
    filter takes it as the reference (a recovery) and fuses it again."""
    t, gyro, accel, mag, q_true = simulated_motion(seconds=60.0, bias=np.zeros(3))
    later = t > 15.0
    r = quat.to_matrix(q_true[later])
    mag[later] = np.einsum("nji,j->ni", r, np.array([0.0, 30e-6, -25e-6]))      # stronger, shallower field
    cfg = FilterConfig(mag_rejection_seconds=10.0)
    out = run_filter(t, gyro, accel, cfg, mag=mag)
    assert out.status.mag_recoveries == 1
    heading = np.degrees(benchmark_error_angles(out.q, q_true)[1])
    assert heading[t > 40.0].max() < 3.0


def test_match_to_imu_is_the_nodes_rule():
    """A magnetometer sample goes to the first IMU sample stamped after it (one of equal stamp, sent
    after its IMU sample, reaches the node in time for the next), within max_age, the latest of
    several winning; out-of-order IMU stamps take none."""
    t_imu = np.array([0.0, 0.01, 0.02, 0.03, 0.04, 0.5])
    t_mag = np.array([-0.001, 0.005, 0.006, 0.02, 0.3])
    mag = np.arange(15, dtype=float).reshape(5, 3)
    out = match_to_imu(t_imu, t_mag, mag, max_age=0.1)
    np.testing.assert_array_equal(out[0], mag[0])         # stamped after it
    np.testing.assert_array_equal(out[1], mag[2])         # two for one IMU sample: the latest
    assert np.isnan(out[2]).all()                          # equal stamps: not yet ...
    np.testing.assert_array_equal(out[3], mag[3])         # ... but at the next sample
    assert np.isnan(out[4]).all()
    assert np.isnan(out[5]).all()                          # 0.2 s late: older than max_age, dropped
    back = match_to_imu(np.array([0.0, 0.02, 0.01, 0.03]), np.array([0.015]), mag[:1], max_age=0.1)
    np.testing.assert_array_equal(back[1], mag[0])        # 0.02 is the first stamp past 0.015
    assert np.isnan(back[[0, 2, 3]]).all()


@needs_real_broad
def test_nine_d_heading_on_broad_trials():
    """Generic defaults with the magnetometer on the undisturbed slow-rotation trial and a trial
    with a magnet attached: heading within a few degrees, inclination no worse than 6-D with the same
    accelerometer low-pass (the gyro-integrated frame: 6-D's estimate frame is not used in 9-D)."""
    for stem, limit in (("01_", 3.5), ("32_", 4.0)):
        log = load_broad_log(next(REAL_BROAD.glob(stem + "*.mat")))
        nine = benchmark_errors(run_filter(log.t, log.gyro, log.accel, FilterConfig(), mag=log.mag).q,
                                log.truth, log.movement)
        gyro_frame = FilterConfig(accel_lowpass_estimate_frame=False)
        six = benchmark_errors(run_filter(log.t, log.gyro, log.accel, gyro_frame).q, log.truth, log.movement)
        assert nine.heading_rmse < limit and nine.inclination_rmse <= six.inclination_rmse + 0.05, (stem, nine, six)


def test_the_filter_applies_the_hard_and_soft_iron_calibration():
    """A sensor with a hard-iron offset and a soft-iron distortion: with ``mag_hard_iron`` /
    ``mag_soft_iron`` (what calibrate_mag writes) the heading is right, without them it is not."""
    t, gyro, accel, mag, q_true = simulated_motion(seconds=40.0, bias=np.zeros(3))
    hard = np.array([15e-6, -8e-6, 6e-6])
    distortion = np.array([[1.15, 0.05, 0.0], [0.05, 0.9, 0.02], [0.0, 0.02, 1.0]])
    raw = mag @ distortion.T + hard                               # what the sensor reports
    fix = np.linalg.inv(distortion)                               # m = fix (raw - hard)
    cfg = FilterConfig(mag_hard_iron=tuple(hard), mag_soft_iron=tuple(fix.ravel()))
    good = np.degrees(benchmark_error_angles(run_filter(t, gyro, accel, cfg, mag=raw).q, q_true)[1])
    bad = np.degrees(benchmark_error_angles(run_filter(t, gyro, accel, FilterConfig(), mag=raw).q, q_true)[1])
    assert np.sqrt(np.mean(good[t > 2.0] ** 2)) < 2.0 and np.sqrt(np.mean(bad[t > 2.0] ** 2)) > 5.0

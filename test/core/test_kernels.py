"""The compiled kernels against their numpy counterparts, the update against a closed-form Kalman
update, and the smoother (what ``estimate_rot`` returns) on the real logs."""
from __future__ import annotations

import numpy as np
import pytest
from helpers import REAL_DATA, REAL_DATASETS, assert_same_rotation, needs_real_data, random_quaternions

from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor.calibration import load_calibration
from imu_replay_node.sensor.logs import load_dataset
from ukf_orientation_node.core import kernels as k
from ukf_orientation_node.core.parameters import FilterConfig
from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file
from ukf_orientation_node.offline.batch import run_log
from ukf_orientation_node.offline.evaluation import accuracy, consistency

RNG = np.random.default_rng(11)


def _spd(n: int, rng: np.random.Generator = RNG) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return a @ a.T + 0.1 * np.eye(n)


# -- quaternion kernels --------------------------------------------------------------------------------
def test_quaternion_kernels_match_the_quaternion_module():
    a, b = random_quaternions(RNG, (50,)), random_quaternions(RNG, (50,))
    v = RNG.normal(size=(50, 3)) * np.r_[np.full(25, 1e-9), np.full(25, 2.0)][:, None]
    np.testing.assert_allclose(k._qmul(a, b), quat.multiply(a, b), atol=1e-15)
    np.testing.assert_allclose(k._qmul(a[:1], b), quat.multiply(a[:1], b), atol=1e-15)   # broadcast one row
    np.testing.assert_allclose(k._qconj(a), quat.conjugate(a), atol=0)
    np.testing.assert_allclose(k._qexp(v), quat.exp(v), atol=1e-15)
    np.testing.assert_allclose(k._qlog(k._qexp(v)), quat.log(quat.exp(v)), atol=1e-12)
    np.testing.assert_allclose(k._qlog(a), quat.log(a), atol=1e-12)       # both signs of w: shortest vector
    np.testing.assert_allclose(k._gravity_in_body(a, 9.81), quat.rotate(quat.conjugate(a), [0.0, 0.0, 9.81]),
                               atol=1e-13)
    for q in a[:10]:
        np.testing.assert_allclose(k.rotation_matrix(q), quat.to_matrix(q), atol=1e-15)
        np.testing.assert_allclose(k._normalized(3.0 * q), q, atol=1e-15)
        np.testing.assert_array_equal(k._row(q), q[None, :])
    locked = quat.from_euler_zyx(np.array([[0.3, np.pi / 2, 1.0], [0.0, -np.pi / 2, -2.0]]))
    for q in np.vstack([a, locked]):                              # gimbal lock included
        assert k._yaw(q) == pytest.approx(quat.to_euler_zyx(q)[2], abs=1e-12)


def test_attitude_from_accel_matches_roll_pitch_from_accel():
    accel = RNG.normal(size=(30, 3)) * 5.0 + [0.0, 0.0, 9.81]
    for a, yaw in zip(accel, RNG.uniform(-3, 3, 30)):
        roll, pitch = quat.roll_pitch_from_accel(a)
        assert_same_rotation(k.attitude_from_accel(a, yaw), quat.from_euler_zyx([roll, pitch, yaw]), atol=1e-12)
        g = quat.rotate(quat.conjugate(k.attitude_from_accel(a, yaw)), [0.0, 0.0, 1.0])
        np.testing.assert_allclose(g, a / np.linalg.norm(a), atol=1e-12)    # gravity matches the reading


def test_quaternion_mean_is_the_point_of_zero_mean_error():
    center = random_quaternions(RNG, (1,))
    cloud = quat.multiply(center, quat.exp(RNG.normal(scale=0.3, size=(12, 3))))
    mean, errors, iterations = k._quaternion_mean(cloud, cloud[0], 1e-12, 100)
    np.testing.assert_allclose(errors.mean(axis=0), 0.0, atol=1e-10)
    np.testing.assert_allclose(quat.log(quat.multiply(quat.conjugate(mean), cloud)), errors, atol=1e-9)
    assert iterations < 100 and abs(np.linalg.norm(mean) - 1.0) < 1e-15


# -- linear algebra ------------------------------------------------------------------------------------
def test_linear_algebra_kernels_match_numpy():
    a, b = RNG.normal(size=(6, 4)), RNG.normal(size=(4, 3))
    np.testing.assert_allclose(k._mm(a, b), a @ b, atol=1e-14)
    np.testing.assert_array_equal(k._transpose(a), a.T)
    dev, other = RNG.normal(size=(12, 6)), RNG.normal(size=(12, 3))
    np.testing.assert_allclose(k._mean_outer(dev, other), dev.T @ other / 12, atol=1e-14)
    np.testing.assert_allclose(k._column_means(dev), dev.mean(axis=0), atol=1e-15)
    m = RNG.normal(size=(6, 6))
    np.testing.assert_allclose(k._symmetrized(m), 0.5 * (m + m.T), atol=0)
    s = _spd(6)
    low, ok = k._cholesky(s)
    assert ok
    np.testing.assert_allclose(low, np.linalg.cholesky(s), atol=1e-12)
    rhs = RNG.normal(size=(6, 2))
    np.testing.assert_allclose(k._chol_solve(low, rhs), np.linalg.solve(s, rhs), atol=1e-10)
    cross = RNG.normal(size=(4, 6))
    np.testing.assert_allclose(k._gain(cross, low), cross @ np.linalg.inv(s), atol=1e-10)
    dst1, dst2 = np.empty(6), np.empty((6, 6))
    k._set1(dst1, s[0])
    k._set2(dst2, s)
    np.testing.assert_array_equal(dst1, s[0])
    np.testing.assert_array_equal(dst2, s)


def test_make_pd_repairs_a_matrix_that_is_not_positive_definite():
    s = _spd(6)
    fixed, low = k._make_pd(s)
    np.testing.assert_allclose(fixed, s, atol=1e-15)          # already PD: unchanged (symmetrised)
    w, v = np.linalg.eigh(s)
    w[0] = -1e-9                                              # slightly indefinite, as rounding makes it
    bad = (v * w) @ v.T
    fixed, low = k._make_pd(bad)
    np.testing.assert_allclose(low @ low.T, fixed, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(fixed) > 0) and np.abs(fixed - bad).max() < 1e-6
    fixed, low = k._make_pd(np.full((6, 6), np.nan))          # non-finite: identity, never a loop
    np.testing.assert_array_equal(fixed, np.eye(6))


def test_initial_covariance_rotates_the_world_axes_into_the_body():
    q = random_quaternions(RNG, (1,))[0]
    d = np.array([0.05, 0.02, 1e-6, 0.1, 0.2, 0.3])
    r = quat.to_matrix(q)
    expected = np.diag(d)
    expected[:3, :3] = r.T @ np.diag(d[:3]) @ r
    np.testing.assert_allclose(k.initial_covariance(q, d, 6, 0.0), expected, atol=1e-15)
    with_bias = k.initial_covariance(q, d, 9, 0.02)
    np.testing.assert_allclose(with_bias[:6, :6], expected, atol=1e-15)
    np.testing.assert_array_equal(with_bias[6:, 6:], np.diag([0.02 ** 2] * 3))
    assert not with_bias[6:, :6].any()


# -- the update against a closed-form Kalman update -----------------------------------------------------
#: The update's configuration here: gravity 9.81, no Mahalanobis gate, the raw accelerometer.
UPDATE_PARAMS = k.pack_config(FilterConfig(accel_lowpass_seconds=0.0))


def _update(q, v, cov, z, noise, accel: bool, gyro: bool, rate: bool):
    """``kernels._update`` with the row groups given as flags (6-D: no magnetometer decoupling)."""
    rows = np.zeros(3, dtype=bool)
    rows[k.ROW_ACCEL], rows[k.ROW_GYRO], rows[k.ROW_RATE] = accel, gyro, rate
    return k._update(q, v, cov, z, noise, rows, UPDATE_PARAMS, False)

def test_gyro_update_equals_the_closed_form_kalman_update():
    """A gyro measurement is linear in the state (h(x) = omega): the unscented update must be the
    Kalman update K = P H^T (H P H^T + R)^-1, H = [0 I], on the manifold's error coordinates."""
    q = random_quaternions(RNG, (1,))[0]
    omega = RNG.normal(size=3)
    cov = _spd(6) * 0.01
    z = np.r_[0.0, 0.0, 9.81, omega + RNG.normal(scale=0.05, size=3), 0.0, 0.0, 0.0]
    r_diag = np.r_[1.0, 1.0, 1.0, 0.004, 0.006, 0.005, np.inf, np.inf, np.inf]
    q_new, omega_new, cov_new, accel_used, d2 = _update(q, omega, cov, z, r_diag, False, True, False)
    h = np.hstack([np.zeros((3, 3)), np.eye(3)])
    s = h @ cov @ h.T + np.diag(r_diag[3:6])
    gain = cov @ h.T @ np.linalg.inv(s)
    dx = gain @ (z[3:6] - omega)
    np.testing.assert_allclose(omega_new, omega + dx[3:], atol=1e-12)
    assert_same_rotation(q_new, quat.multiply(q, quat.exp(dx[:3])), atol=1e-12)
    np.testing.assert_allclose(cov_new, cov - gain @ s @ gain.T, atol=1e-12)
    assert not accel_used and np.isnan(d2)


@pytest.mark.parametrize("rows", ["gyro", "rate", "both"])
def test_gyro_and_rate_updates_with_the_bias_state_equal_the_closed_form_kalman_update(rows):
    """With the bias state (n = 9) the gyro row measures omega + b (H = [0 I I]) and the zero-rate
    row omega alone (H = [0 I 0]): both linear, so the unscented update is the Kalman update."""
    q = random_quaternions(RNG, (1,))[0]
    v = RNG.normal(size=6) * [1.0, 1.0, 1.0, 0.01, 0.01, 0.01]
    cov = _spd(9) * 0.01
    gyro = v[:3] + v[3:] + RNG.normal(scale=0.05, size=3)
    z = np.r_[0.0, 0.0, 9.81, gyro, 0.0, 0.0, 0.0]
    r_diag = np.r_[1.0, 1.0, 1.0, 0.004, 0.006, 0.005, 0.01, 0.02, 0.03]
    use_gyro, use_rate = rows in ("gyro", "both"), rows in ("rate", "both")
    q_new, v_new, cov_new, _, _ = _update(q, v, cov, z, r_diag, False, use_gyro, use_rate)
    blocks, noise, nu = [], [], []
    if use_gyro:
        blocks.append(np.hstack([np.zeros((3, 3)), np.eye(3), np.eye(3)]))
        noise += list(r_diag[3:6])
        nu += list(gyro - v[:3] - v[3:])
    if use_rate:
        blocks.append(np.hstack([np.zeros((3, 3)), np.eye(3), np.zeros((3, 3))]))
        noise += list(r_diag[6:])
        nu += list(-v[:3])
    h = np.vstack(blocks)
    s = h @ cov @ h.T + np.diag(noise)
    gain = cov @ h.T @ np.linalg.inv(s)
    dx = gain @ np.array(nu)
    np.testing.assert_allclose(v_new, v + dx[3:], atol=1e-12)
    assert_same_rotation(q_new, quat.multiply(q, quat.exp(dx[:3])), atol=1e-12)
    np.testing.assert_allclose(cov_new, cov - gain @ s @ gain.T, atol=1e-12)


def test_bias_state_prediction_keeps_the_bias_and_adds_its_random_walk():
    """Predict with n = 9: the bias mean is unchanged, its variance grows by gyro_bias_noise dt,
    and the 6-state part equals the 6-state prediction when bias and rate are uncorrelated."""
    q = random_quaternions(RNG, (1,))[0]
    v = np.r_[RNG.normal(size=3), 0.01, -0.02, 0.03]
    cov = np.zeros((9, 9))
    cov[:6, :6] = _spd(6) * 0.01
    cov[6:, 6:] = np.diag([1e-4, 2e-4, 3e-4])
    process = np.r_[1e-5, 1e-5, 1e-5, 10.0, 10.0, 10.0, 1e-6, 1e-6, 1e-6]
    dt = 0.01
    q9, v9, p9, _, _ = k._predict(q, v, cov, process, dt, 1e-9, 50, 0.0)
    np.testing.assert_allclose(v9[3:], v[3:], atol=1e-15)
    np.testing.assert_allclose(np.diag(p9)[6:], np.diag(cov)[6:] + 1e-6 * dt, rtol=1e-9)
    q6, v6, p6, _, _ = k._predict(q, v[:3].copy(), cov[:6, :6].copy(), process[:6], dt, 1e-9, 50, 0.0)
    # the sigma points differ (sqrt(9) vs sqrt(6) spread), the second-order moments agree closely
    assert_same_rotation(q9, q6, atol=1e-6)
    np.testing.assert_allclose(v9[:3], v6, atol=1e-12)
    np.testing.assert_allclose(p9[:6, :6], p6, rtol=2e-3, atol=1e-6)


def test_update_with_nothing_to_use_changes_nothing():
    q, omega, cov = random_quaternions(RNG, (1,))[0], RNG.normal(size=3), _spd(6) * 0.01
    q_new, omega_new, cov_new, _, _ = _update(q, omega, cov, np.zeros(9), np.ones(9), False, False, False)
    np.testing.assert_array_equal(q_new, q)
    np.testing.assert_array_equal(omega_new, omega)


# -- the smoother: what estimate_rot returns ------------------------------------------------------------
@pytest.fixture(scope="module")
def real_runs():
    cal, cfg = load_calibration(), load_filter_config(rig_params_file())
    runs = {}
    for n in REAL_DATASETS:
        imu, vicon = load_dataset(REAL_DATA, n)
        runs[n] = vicon, run_log(imu, cal, cfg), run_log(imu, cal, cfg, smooth=True)
    return runs


@needs_real_data
@pytest.mark.parametrize("n", REAL_DATASETS)
def test_smoother_is_accurate_and_honest_on_the_real_logs(real_runs, n):
    """Shipped configuration, in-sample: measured 1.31/1.95/1.26 deg (filter 1.40/1.81/1.26) and
    94.7/97.2/98.1 % of samples inside the 3-sigma bound, mean NEES 3.0-3.2 (the level is set from
    the leave-one-out runs' out-of-sample errors, tools/tune.py step 3)."""
    vicon, filtered, smoothed = real_runs[n]
    out = smoothed.output
    acc = accuracy(out.q, out.t, vicon)
    inside, nees = consistency(out.q, out.covariance, out.t, vicon)
    assert acc.rotation_rmse < 2.5
    # the rig profile is tuned for the online filter: in-sample the smoother is within 0.2 deg of it
    assert acc.rotation_rmse <= accuracy(filtered.output.q, out.t, vicon).rotation_rmse + 0.2
    assert inside >= 0.93 and 1.5 < nees < 4.5
    assert np.all(np.abs(np.linalg.norm(out.q, axis=1) - 1.0) < 1e-12)


@needs_real_data
def test_rig_covariance_is_honest_over_the_real_logs(real_runs):
    """Mean over the three logs, in-sample: measured filter 97.5 % inside 3 sigma, mean NEES 2.72;
    smoother 96.7 %, 3.06 (3 dof: 3 expected)."""
    for mode in (1, 2):                  # filtered, smoothed
        rows = [consistency(run[mode].output.q, run[mode].output.covariance, run[mode].output.t, run[0])
                for run in real_runs.values()]
        inside, nees = np.mean(rows, axis=0)
        assert inside >= 0.95 and 2.0 < nees < 4.5, (mode, inside, nees)

"""The estimator's round-two parameters (benchmarks/estimator_round2.md): each off is the filter
before it; each on does what it says."""
from __future__ import annotations

import numpy as np
import pytest

from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor import simulator as sim
from ukf_orientation_node.core import kernels as k
from ukf_orientation_node.core.parameters import FilterConfig
from ukf_orientation_node.core.ukf import QuaternionUKF, run_filter
from ukf_orientation_node.offline.evaluation import benchmark_error_angles


def _swing(seconds: float = 20.0, rate: float = 100.0, field: bool = False):
    """A board at rest for 2 s, then swinging about x (and turning about z), with a magnetometer
    sample per step when ``field``."""
    t = np.arange(int(seconds * rate)) / rate
    on = t > 2.0
    w = np.zeros((t.size, 3))
    w[:, 0] = 1.2 * np.sin(2 * np.pi * 0.4 * t) * on
    w[:, 2] = 0.6 * np.sin(2 * np.pi * 0.13 * t) * on
    q = np.empty((t.size, 4))
    q[0] = [1.0, 0.0, 0.0, 0.0]
    for i in range(1, t.size):
        q[i] = quat.multiply(q[i - 1][None], quat.exp((w[i] / rate)[None]))[0]
    accel = quat.rotate(quat.conjugate(q), np.tile([0.0, 0.0, 9.81], (t.size, 1)))
    rng = np.random.default_rng(0)
    gyro = w + 0.004 + rng.normal(0, 0.003, w.shape)
    accel = accel + rng.normal(0, 0.05, accel.shape)
    mag = quat.rotate(quat.conjugate(q), np.tile([0.0, 20e-6, -40e-6], (t.size, 1))) if field else None
    return t, gyro, accel, q, mag


OFF = dict(rate_orientation_noise=0.0, heading_process_noise=0.0, smoother_decouple_heading=False,
           smoother_accel_lowpass_seconds=0.0, smoother_zero_phase_seconds=0.0)


def test_switches_off_leave_their_other_knobs_unused():
    off = FilterConfig(**OFF)
    t, gyro, accel, _, mag = _swing(field=True)
    a = run_filter(t, gyro, accel, off, smooth=True, mag=mag)
    b = run_filter(t, gyro, accel, off.replace(smoother_accel_lowpass_noise=1.0), smooth=True, mag=mag)
    np.testing.assert_array_equal(a.q, b.q)       # the smoother's low-pass noise is unused while it is off
    np.testing.assert_array_equal(a.covariance, b.covariance)
    a, b = (run_filter(t, gyro, accel, off.replace(smoother_zero_phase_noise=x), smooth=True) for x in (0.01, 1.0))
    np.testing.assert_array_equal(a.q, b.q)       # and the zero-phase one's
    on = FilterConfig(**{**OFF, "smoother_zero_phase_seconds": 1.0})
    a, b = (run_filter(t, gyro, accel, on.replace(smoother_zero_phase_noise=x), smooth=True, mag=mag)
            for x in (0.01, 1.0))
    np.testing.assert_array_equal(a.q, b.q)       # 9-D: the causal low-pass (here none), not the zero-phase one


def test_online_filter_ignores_the_smoother_knobs():
    t, gyro, accel, _, mag = _swing(field=True)
    a = run_filter(t, gyro, accel, FilterConfig(), mag=mag)
    b = run_filter(t, gyro, accel, FilterConfig(smoother_accel_lowpass_seconds=3.0, smoother_accel_lowpass_noise=1.0,
                                                smoother_zero_phase_seconds=3.0, smoother_zero_phase_noise=1.0,
                                                smoother_decouple_heading=False), mag=mag)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.covariance, b.covariance)


def test_offline_config_with_the_smoother_lowpass():
    cfg = FilterConfig(smoother_accel_lowpass_seconds=0.5, smoother_accel_lowpass_noise=0.1, smoother_noise_scale=0.4,
                       smoother_zero_phase_seconds=0.0)
    off = cfg.offline()
    assert off.accel_lowpass_seconds == 0.5
    assert off.accel_lowpass_noise == pytest.approx(0.04)
    assert off.smoother_accel_lowpass_noise == pytest.approx(0.04)
    assert off.rate_orientation_noise == pytest.approx(0.4 * cfg.rate_orientation_noise)
    assert off.heading_process_noise == pytest.approx(0.4 * cfg.heading_process_noise)
    assert off.smoother_noise_scale == 1.0
    assert off.offline() is off
    raw = FilterConfig(smoother_accel_lowpass_seconds=0.0, smoother_zero_phase_seconds=0.0).offline()
    assert raw.accel_lowpass_seconds == 0.0
    assert raw.offline() is raw
    zero_phase = cfg.replace(smoother_zero_phase_seconds=1.5, smoother_zero_phase_noise=0.2)
    assert zero_phase.offline().accel_lowpass_seconds == 1.5
    assert zero_phase.offline().accel_lowpass_noise == pytest.approx(0.08)
    assert zero_phase.offline(magnetometer=True) == off.replace(smoother_zero_phase_seconds=1.5,
                                                                smoother_zero_phase_noise=0.4 * 0.2)


def test_noise_scaled_scales_the_new_variances():
    cfg = FilterConfig(rate_orientation_noise=1e-5, heading_process_noise=2e-5, smoother_accel_lowpass_noise=0.3,
                       smoother_zero_phase_noise=0.2)
    s = cfg.noise_scaled(0.5)
    assert (s.rate_orientation_noise, s.heading_process_noise, s.smoother_accel_lowpass_noise,
            s.smoother_zero_phase_noise) == pytest.approx((5e-6, 1e-5, 0.15, 0.1))
    assert s.smoother_accel_lowpass_seconds == cfg.smoother_accel_lowpass_seconds


def test_decoupled_smoother_changes_nothing_without_a_magnetometer():
    t, gyro, accel, _, _ = _swing()
    a = run_filter(t, gyro, accel, FilterConfig(smoother_decouple_heading=False), smooth=True)
    b = run_filter(t, gyro, accel, FilterConfig(smoother_decouple_heading=True), smooth=True)
    np.testing.assert_array_equal(a.q, b.q)
    ukf = QuaternionUKF(FilterConfig())
    ukf.run(t, gyro, accel)
    assert not ukf.smoother_decouples
    ukf = QuaternionUKF(FilterConfig())
    ukf.run(t, gyro, accel, mag=_swing(field=True)[4])
    assert ukf.smoother_decouples
    ukf = QuaternionUKF(FilterConfig(smoother_decouple_heading=False))
    ukf.run(t, gyro, accel, mag=_swing(field=True)[4])
    assert not ukf.smoother_decouples


def test_split_about_vertical_removes_the_cross_terms():
    """``Pv_a G Pv_b + Ph_a G Ph_b``: a vertical difference moves only the vertical, a horizontal
    one only the horizontal; the identity stays the identity when the two frames agree."""
    rng = np.random.default_rng(3)
    qa, qb = quat.normalize(rng.normal(size=(2, 4)))
    gain = rng.normal(size=(9, 9))
    split = gain.copy()
    k._split_about_vertical(split, qa, qb)
    ua, ub = k._vertical_in_body(qa), k._vertical_in_body(qb)
    np.testing.assert_allclose(ua, quat.to_matrix(qa[None])[0][2], atol=1e-15)
    pva, pvb = np.outer(ua, ua), np.outer(ub, ub)
    g = gain[:3, :3]
    np.testing.assert_allclose(split[:3, :3], pva @ g @ pvb + (np.eye(3) - pva) @ g @ (np.eye(3) - pvb), atol=1e-12)
    np.testing.assert_array_equal(split[3:], gain[3:])
    np.testing.assert_array_equal(split[:3, 3:], gain[:3, 3:])
    eye = np.eye(6)
    k._split_about_vertical(eye, qa, qa)
    np.testing.assert_allclose(eye, np.eye(6), atol=1e-12)


def test_decoupled_smoother_keeps_the_heading_and_the_tilt_apart():
    """9-D: with the split gain, the smoothed heading stays within a degree of the truth and the
    smoothed inclination is no worse than without the split."""
    t, gyro, accel, q_true, mag = _swing(field=True)
    errors = []
    for decouple in (False, True):
        out = run_filter(t, gyro, accel, FilterConfig(smoother_decouple_heading=decouple), smooth=True, mag=mag)
        e = quat.normalize(quat.multiply(quat.conjugate(q_true), out.q))
        tilt = np.degrees(np.arccos(np.clip(quat.rotate(e, np.tile([0.0, 0.0, 1.0], (t.size, 1)))[:, 2], -1, 1)))
        heading = np.degrees(2 * np.arctan(np.abs(e[:, 3] / e[:, 0])))
        errors.append((np.sqrt(np.mean(tilt[300:] ** 2)), np.sqrt(np.mean(heading[300:] ** 2))))
    assert errors[1][1] < 1.0, errors
    assert errors[1][0] <= errors[0][0] + 0.01, errors


def test_heading_process_noise_grows_only_the_heading_variance():
    t, gyro, accel, _, _ = _swing(seconds=6.0)
    a = run_filter(t, gyro, accel, FilterConfig(heading_process_noise=0.0))
    b = run_filter(t, gyro, accel, FilterConfig(heading_process_noise=1e-3))
    r = quat.to_matrix(b.q[-1][None])[0]
    world_a = r @ a.covariance[-1][:3, :3] @ r.T
    world_b = r @ b.covariance[-1][:3, :3] @ r.T
    assert world_b[2, 2] > world_a[2, 2] + 1e-3
    np.testing.assert_allclose(world_b[:2, :2], world_a[:2, :2], rtol=0.05, atol=1e-7)


def test_rate_orientation_noise_widens_the_covariance_in_motion_only():
    t, gyro, accel, _, _ = _swing(seconds=6.0)
    a = run_filter(t, gyro, accel, FilterConfig(heading_process_noise=0.0, rate_orientation_noise=0.0))
    b = run_filter(t, gyro, accel, FilterConfig(heading_process_noise=0.0, rate_orientation_noise=1e-4))
    np.testing.assert_allclose(b.covariance[150, :3, :3], a.covariance[150, :3, :3], rtol=1e-3)   # at rest
    assert np.trace(b.covariance[-1, :3, :3]) > 1.2 * np.trace(a.covariance[-1, :3, :3])


def test_process_diagonal_adds_the_rate_term_to_the_orientation_only():
    params = k.pack_config(FilterConfig(rate_orientation_noise=1e-3))
    base = k._process_diagonal(params, 9, np.zeros(3))
    moving = k._process_diagonal(params, 9, np.array([1.0, 2.0, 2.0]))
    np.testing.assert_allclose(moving[:3] - base[:3], 9e-3, rtol=1e-12)
    np.testing.assert_array_equal(moving[3:], base[3:])


def _spin(seconds: float = 40.0, rate: float = 200.0, scale: float = 1.01, tilt: float = 0.0):
    """``simulator.steady_spin`` (2 rad/s about a body axis 30 deg from z after 2 s at rest, tilted
    by ``tilt`` rad about x) read by a gyro with a scale-factor error ``scale``."""
    t, w, accel, q = sim.steady_spin(seconds, rate, tilt)
    return t, scale * w, accel, q


def _tilt_error_deg(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Per-sample inclination error (BROAD's, :func:`benchmark_error_angles`), deg."""
    return np.degrees(benchmark_error_angles(q_est, q_true)[0])


def test_estimate_frame_removes_the_low_pass_lag_of_a_gyro_scale_error():
    """In sustained rotation a gyro scale error turns VQF's gyro-integrated frame away from the world,
    and the 2 s low-pass lags that drift: a lasting tilt error. In the estimate's frame, which the
    filter holds to gravity, it is smaller (here about 2x)."""
    t, gyro, accel, q_true = _spin()
    late = t > 20.0
    err = {frame: _tilt_error_deg(run_filter(t, gyro, accel, FilterConfig(accel_lowpass_estimate_frame=frame)).q,
                                  q_true)[late].mean() for frame in (False, True)}
    assert err[True] < 0.6 * err[False], err
    # with an exact gyro both frames are right
    t, gyro, accel, q_true = _spin(scale=1.0)
    for frame in (False, True):
        assert _tilt_error_deg(run_filter(t, gyro, accel, FilterConfig(accel_lowpass_estimate_frame=frame)).q,
                               q_true)[late].mean() < 0.1


def test_estimate_frame_is_six_d_only():
    """With a magnetometer sample from the first step on, the 9-D filter runs the gyro-integrated frame
    whatever accel_lowpass_estimate_frame says (bit for bit); in 6-D the switch acts."""
    t, gyro, accel, _, mag = _swing(field=True)
    on, off = FilterConfig(), FilterConfig(accel_lowpass_estimate_frame=False)
    np.testing.assert_array_equal(run_filter(t, gyro, accel, on, mag=mag).q, run_filter(t, gyro, accel, off, mag=mag).q)
    assert not np.array_equal(run_filter(t, gyro, accel, on).q, run_filter(t, gyro, accel, off).q)


def test_switching_the_frame_at_run_time_restarts_the_low_pass():
    """accel_lowpass_estimate_frame changed while running (a node's parameter): switched on, the
    low-pass starts over in the estimate's frame instead of reading the gyro-integrated frame's vector
    in it; switched off, the gyro-integrated frame continues from the estimate's. Either way the tilt
    stays right."""
    t, gyro, accel, q_true = _spin(seconds=30.0, scale=1.0, tilt=0.7)
    half = t.size // 2
    for first in (False, True):
        ukf = QuaternionUKF(FilterConfig(accel_lowpass_estimate_frame=first))
        ukf.run(t[:half], gyro[:half], accel[:half])
        ukf.set_config(FilterConfig(accel_lowpass_estimate_frame=not first))
        q = ukf.run(t[half:], gyro[half:], accel[half:]).q
        assert _tilt_error_deg(q, q_true[half:]).max() < 0.5, first

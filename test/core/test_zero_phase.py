"""The 6-D smoother's zero-phase accelerometer (``ukf.zero_phase_accel``, ``kernels.zero_phase_sweep``):
gravity passes through any rotation, the body's own accelerations average out without a delay,
unused samples are skipped, and on real BROAD trials the smoother is more accurate with it."""
from __future__ import annotations

import math

import numpy as np
from helpers import REAL_BROAD, needs_real_broad, simulated_motion

from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor.logs import load_broad_log
from ukf_orientation_node.core.ukf import USED_AFTER_RESTART, FilterConfig, run_filter, zero_phase_accel
from ukf_orientation_node.io import streaming
from ukf_orientation_node.offline.batch import CSV_COLUMNS
from ukf_orientation_node.offline.evaluation import benchmark_errors

GRAVITY = np.array([0.0, 0.0, 9.81])


def _tumbling(seconds: float = 30.0, rate: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (s) and body-to-world quaternions of a board turning about a wandering axis (up to 3 rad/s)."""
    t = np.arange(0.0, seconds, 1.0 / rate)
    w = np.stack([3.0 * np.sin(0.7 * t), 2.0 * np.cos(1.3 * t), 1.5 * np.sin(0.4 * t + 1.0)], axis=1)
    q = np.empty((t.size, 4))
    q[0] = [1.0, 0.0, 0.0, 0.0]
    for i in range(1, t.size):
        q[i] = quat.multiply(q[i - 1][None], quat.exp((w[i] / rate)[None]))[0]
    return t, q


def _in_body(q: np.ndarray, world: np.ndarray) -> np.ndarray:
    return quat.rotate(quat.conjugate(q), world)


def test_gravity_passes_through_any_rotation_unchanged():
    t, q = _tumbling()
    accel = _in_body(q, np.tile(GRAVITY, (t.size, 1)))
    out = zero_phase_accel(t, q, accel, np.ones(t.size, bool), 1.0)
    np.testing.assert_allclose(out, accel, atol=1e-9)


def test_the_bodys_accelerations_average_out_without_a_delay():
    """World-frame accelerations at 2 Hz are attenuated about 1 + (2 pi f tau)^2 = 159 times; a
    slow one (0.02 Hz) passes in phase (a causal low-pass of the same tau lags it by 7 degrees)."""
    t, q = _tumbling(seconds=120.0)
    fast = np.stack([3.0 * np.sin(2 * math.pi * 2.0 * t), np.zeros(t.size), np.zeros(t.size)], axis=1)
    out = zero_phase_accel(t, q, _in_body(q, GRAVITY + fast), np.ones(t.size, bool), 1.0)
    left = quat.rotate(q, out) - GRAVITY                          # what is left of it, world frame
    middle = (t > 10.0) & (t < 110.0)
    assert np.abs(left[middle]).max() < 3.0 / 100.0
    slow = np.stack([np.zeros(t.size), 2.0 * np.sin(2 * math.pi * 0.02 * t), np.zeros(t.size)], axis=1)
    out = zero_phase_accel(t, q, _in_body(q, GRAVITY + slow), np.ones(t.size, bool), 1.0)
    y = (quat.rotate(q, out) - GRAVITY)[middle, 1]
    phase = 2 * math.pi * 0.02 * t[middle]
    in_phase, quadrature = (np.mean(y * np.sin(phase)), np.mean(y * np.cos(phase)))
    assert abs(math.degrees(math.atan2(quadrature, in_phase))) < 0.5
    assert 1.9 < 2.0 * in_phase < 2.0                              # amplitude 2 times 1 / (1 + (2 pi f tau)^2)


def test_unused_samples_are_skipped_and_come_out_nan():
    t, q = _tumbling(seconds=10.0)
    rng = np.random.default_rng(3)
    accel = _in_body(q, GRAVITY + rng.normal(0.0, 0.5, (t.size, 3)))
    used = rng.random(t.size) > 0.2
    garbage = accel.copy()
    garbage[~used] = 1e6
    out = zero_phase_accel(t, q, garbage, used, 0.5)
    assert np.isnan(out[~used]).all()
    np.testing.assert_array_equal(out[used], zero_phase_accel(t[used], q[used], accel[used], np.ones(used.sum(), bool),
                                                              0.5))


def test_the_zero_phase_smoother_over_bad_samples_and_a_restart_streams_the_same(tmp_path):
    """Dropped samples (NaN, inf, a repeated stamp) and a time jump (a filter restart): the
    smoothed estimate stays finite and the streamed smoother (windows shorter than the log)
    writes the in-memory one's rows."""
    t, gyro, accel, _, _ = simulated_motion(seconds=30.0)
    t, gyro, accel = t.copy(), gyro.copy(), accel.copy()
    accel[500] = np.nan
    gyro[900] = np.inf
    t[1500:] += 50.0
    t[2000] = t[1999]
    out = run_filter(t, gyro, accel, FilterConfig(), smooth=True)
    assert np.isfinite(out.q).all() and np.count_nonzero(out.outcome == USED_AFTER_RESTART) == 1
    assert np.count_nonzero(~out.used) == 3
    summary = streaming.stream_smoother(streaming.si_chunks(t, gyro, accel, chunk=700), FilterConfig(),
                                        tmp_path / "s.csv", list(CSV_COLUMNS), chunk=700)
    assert summary.rows == np.count_nonzero(out.used)
    table = np.loadtxt(tmp_path / "s.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(table[:, 1:5], out.q[out.used])


@needs_real_broad
def test_the_zero_phase_smoother_beats_the_causal_one_on_broad():
    """Generic defaults, 6-D smoothed inclination (in-sample; held out on folds in
    benchmarks/estimator_round2.md): measured 15 fast translation 0.583 -> 0.555 deg and 28 stationary
    magnet 0.910 -> 0.806 with the zero-phase accelerometer."""
    for stem in ("15_", "28_"):
        log = load_broad_log(next(REAL_BROAD.glob(stem + "*.mat")))
        causal, zero_phase = (benchmark_errors(run_filter(log.t, log.gyro, log.accel, cfg, smooth=True).q, log.truth,
                                               log.movement).inclination_rmse
                              for cfg in (FilterConfig(smoother_zero_phase_seconds=0.0), FilterConfig()))
        assert zero_phase < causal - 0.02, (stem, causal, zero_phase)

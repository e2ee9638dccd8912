"""The filter's health over long runs (an hour at 100 Hz: memory flat, unit quaternions) and with
saturated gyro samples (not used, counted)."""
from __future__ import annotations
import os
import numpy as np
import pytest
rclpy = pytest.importorskip("rclpy")
from imu_replay_node.sensor.simulator import TRUE_CALIBRATION, simulate  # noqa: E402
from ukf_orientation_node.core.ukf import FilterConfig, QuaternionUKF  # noqa: E402


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.timeout(900)
def test_soak_one_hour_at_100hz_memory_flat_and_unit_quaternion():
    log = simulate(seed=3, duration=60.0, frozen_gyro_episodes=1)
    gyro, accel = TRUE_CALIBRATION.gyro(log.counts), TRUE_CALIBRATION.accel(log.counts)
    t0 = log.t_imu - log.t_imu[0]
    period = t0[-1] + 0.01
    ukf = QuaternionUKF(FilterConfig(frozen_gyro_samples=10, frozen_gyro_pseudo_std=0.3))
    n_total = int(3600 * len(t0) / period)                         # one hour of samples
    rss = []
    worst_norm = 0.0
    for k in range(n_total):
        i = k % len(t0)
        ukf.step((k // len(t0)) * period + t0[i], gyro[i], accel[i])
        worst_norm = max(worst_norm, abs(float(np.linalg.norm(ukf.q)) - 1.0))
        if k % 36000 == 0:
            rss.append(_rss_bytes())
    assert n_total >= 360_000 * 0.95
    assert worst_norm < 1e-9
    assert np.all(np.isfinite(ukf.covariance)) and np.all(np.linalg.eigvalsh(ukf.covariance) > 0)
    # flat memory: after warm-up, resident size grows by less than 5 MB over the hour
    assert max(rss[2:]) - rss[1] < 5 * 2 ** 20, [r // 2 ** 20 for r in rss]


def test_saturated_gyro_samples_are_not_used_and_counted():
    ukf = QuaternionUKF(FilterConfig(gyro_saturation=5.5))
    level = np.array([0.0, 0.0, 9.81])
    for k in range(5):
        ukf.step(0.01 * k, np.zeros(3), level)
    st = ukf.step(0.05, np.array([-5.75, 0.0, 0.0]), level)      # clipped at the ADC's end
    assert not st.gyro_used and st.gyro_saturated_samples == 1 and st.accel_used
    assert np.all(np.isfinite(ukf.q)) and abs(ukf.omega[0]) < 1.0    # the clipped value was not taken
    st = ukf.step(0.06, np.array([1.0, 0.0, 0.0]), level)
    assert st.gyro_used and st.gyro_saturated_samples == 1

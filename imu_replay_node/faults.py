"""Sensor faults of the rig, detected causally (no look-ahead) so the filter can use them online."""
from __future__ import annotations

import numpy as np

from ukf_orientation_node._jit import njit

# Layout of the detector's scalar state (one float array, so the compiled filter step can own it):
DET_COUNT, DET_FROZEN, DET_EPISODES, DET_STUCK = 0, 1, 2, 3     # DET_STUCK: 3 values (x, y, z)
DET_SIZE = 6


@njit(cache=True)
def frozen_gyro_update(det, gyro_window, accel_window, gyro, accel, window, tolerance, accel_motion):
    """One step of the frozen-gyro detector (see :class:`FrozenGyroDetector`), in place.

    ``det`` (``DET_SIZE``) holds the sample count, the frozen flag, the episode count and the stuck
    value; ``gyro_window``/``accel_window`` (>= ``window`` rows, 3 columns) the last samples.
    Returns True while the gyro is judged frozen (always False with ``window`` 0).
    """
    if window <= 0:
        return False
    n = int(det[DET_COUNT])
    i = n % window
    for k in range(3):
        gyro_window[i, k] = gyro[k]
        accel_window[i, k] = accel[k]
    n += 1
    det[DET_COUNT] = n
    if det[DET_FROZEN] != 0.0:
        for k in range(3):
            if abs(gyro[k] - det[DET_STUCK + k]) > tolerance:
                det[DET_FROZEN] = 0.0
    elif n >= window:
        gyro_spread = 0.0
        accel_spread = 0.0
        for k in range(3):
            g_hi = g_lo = gyro_window[0, k]
            a_hi = a_lo = accel_window[0, k]
            for j in range(1, window):
                g_hi = max(g_hi, gyro_window[j, k])
                g_lo = min(g_lo, gyro_window[j, k])
                a_hi = max(a_hi, accel_window[j, k])
                a_lo = min(a_lo, accel_window[j, k])
            gyro_spread = max(gyro_spread, g_hi - g_lo)
            accel_spread = max(accel_spread, a_hi - a_lo)
        if gyro_spread <= tolerance and accel_spread >= accel_motion:
            det[DET_FROZEN] = 1.0
            det[DET_EPISODES] += 1.0
            for k in range(3):
                g_hi = g_lo = gyro_window[0, k]
                for j in range(1, window):
                    g_hi = max(g_hi, gyro_window[j, k])
                    g_lo = min(g_lo, gyro_window[j, k])
                det[DET_STUCK + k] = 0.5 * (g_hi + g_lo)
    return det[DET_FROZEN] != 0.0


class FrozenGyroDetector:
    """Causal detector of a stuck gyroscope (no look-ahead).

    The rig's gyro sometimes stops updating for 1-3 s while the board moves: its channels then
    flicker by at most one ADC count around a constant, usually non-zero, value. Over the last
    ``window`` samples: every gyro channel within ``tolerance`` peak to peak **and** the
    accelerometer moving by ``accel_motion`` or more starts an episode (a board at rest has a
    quiet accelerometer, so rest is not flagged); the episode ends with the first gyro reading
    farther than ``tolerance`` from the stuck value. Units are the caller's (counts or SI).

    The step is :func:`frozen_gyro_update`, the same compiled code the filter runs.
    """

    def __init__(self, window: int, tolerance: float, accel_motion: float):
        self.window, self.tolerance, self.accel_motion = int(window), float(tolerance), float(accel_motion)
        self._det = np.zeros(DET_SIZE)
        self._gyro = np.zeros((max(self.window, 1), 3))
        self._accel = np.zeros((max(self.window, 1), 3))

    @property
    def frozen(self) -> bool:
        return bool(self._det[DET_FROZEN])

    @property
    def episodes(self) -> int:
        return int(self._det[DET_EPISODES])

    def update(self, gyro: np.ndarray, accel: np.ndarray) -> bool:
        """Add one sample; True while the gyro is judged frozen (always False with window 0)."""
        return bool(frozen_gyro_update(self._det, self._gyro, self._accel, np.asarray(gyro, dtype=float),
                                       np.asarray(accel, dtype=float), self.window, self.tolerance,
                                       self.accel_motion))

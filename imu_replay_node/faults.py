"""Sensor faults of the rig, detected causally (no look-ahead) so the filter can use them online."""
from __future__ import annotations

import numpy as np


class FrozenGyroDetector:
    """Causal detector of a stuck gyroscope (no look-ahead).

    The rig's gyro sometimes stops updating for 1-3 s while the board moves: its channels then
    flicker by at most one ADC count around a constant, usually non-zero, value. Over the last
    ``window`` samples: every gyro channel within ``tolerance`` peak to peak **and** the
    accelerometer moving by ``accel_motion`` or more starts an episode (a board at rest has a
    quiet accelerometer, so rest is not flagged); the episode ends with the first gyro reading
    farther than ``tolerance`` from the stuck value.
    """

    def __init__(self, window: int, tolerance: float, accel_motion: float):
        self.window, self.tolerance, self.accel_motion = window, tolerance, accel_motion
        self._gyro = np.zeros((max(window, 1), 3))
        self._accel = np.zeros((max(window, 1), 3))
        self._n = 0
        self.frozen = False
        self._stuck = np.zeros(3)
        self.episodes = 0

    def update(self, gyro: np.ndarray, accel: np.ndarray) -> bool:
        """Add one sample; True while the gyro is judged frozen (always False with window 0)."""
        if self.window <= 0:
            return False
        i = self._n % self.window
        self._gyro[i] = gyro
        self._accel[i] = accel
        self._n += 1
        if self.frozen:
            if np.max(np.abs(gyro - self._stuck)) > self.tolerance:
                self.frozen = False
        elif self._n >= self.window:
            g = self._gyro
            if (np.max(g.max(axis=0) - g.min(axis=0)) <= self.tolerance
                    and np.max(self._accel.max(axis=0) - self._accel.min(axis=0)) >= self.accel_motion):
                self.frozen = True
                self._stuck = 0.5 * (g.max(axis=0) + g.min(axis=0))
                self.episodes += 1
        return self.frozen

"""Sensor faults of the rig, detected causally (no look-ahead) so the filter can use them online."""
from __future__ import annotations

import numpy as np

from ukf_orientation_node.core.kernels import DET_EPISODES, DET_FROZEN, DET_SIZE, frozen_gyro_update


class FrozenGyroDetector:
    """Causal detector of a stuck gyroscope (no look-ahead).

    The rig's gyro sometimes stops updating for 1-3 s while the board moves: its channels then
    flicker by at most one ADC count around a constant, usually non-zero, value. Over the last
    ``window`` samples: every gyro channel within ``tolerance`` peak to peak **and** the
    accelerometer moving by ``accel_motion`` or more starts an episode (a board at rest has a
    quiet accelerometer, so rest is not flagged); the episode ends with the first gyro reading
    farther than ``tolerance`` from the stuck value. Units are the caller's (counts or SI).

    The step is :func:`ukf_orientation_node.core.ukf.frozen_gyro_update`, the compiled code the filter
    runs (it lives next to the filter step: numba's cache only notices edits to a kernel's own file).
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

"""Sensor faults, detected causally (no look-ahead) so the filter can use them online, and set-up
mistakes worth one hint line (axes in another convention)."""
from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from ukf_orientation_node.core.kernels import DET_EPISODES, DET_FROZEN, DET_SIZE, frozen_gyro_update


class FrozenGyroDetector:
    """Causal detector of a stuck gyroscope (no look-ahead).

    The rig's gyro sometimes stops updating for 1-3 s: its channels then flicker by at most one ADC
    count around a constant value, the same in every log (about 0.29 rad/s calibrated, not the
    board's rest reading). Over the last ``window`` samples: every gyro channel within
    ``tolerance`` peak to peak **and** the accelerometer moving by ``accel_motion`` or more starts
    an episode (a board at rest has a quiet accelerometer, so rest is not flagged). With
    ``still_samples`` > 0 a run of ``still_samples`` readings within ``tolerance`` whose value has a
    norm of ``still_rate`` or more starts one too, whatever the accelerometer does: a board at rest
    reads its bias, and a turning one does not hold one count that long (on the rig's logs: at most
    9 samples at 100 Hz while moving, 127-153 when frozen), so a freeze while the board rests is
    caught as well. The episode ends with the first gyro reading farther than ``tolerance`` from
    the stuck value. Units are the caller's (counts or SI; ``still_rate`` in the gyro's units
    after any bias removal the caller does).

    The step is :func:`ukf_orientation_node.core.kernels.frozen_gyro_update`, the compiled code the filter
    runs (it lives next to the filter step: numba's cache only notices edits to a kernel's own file).
    """

    def __init__(self, window: int, tolerance: float, accel_motion: float, still_samples: int = 0,
                 still_rate: float = math.inf):
        self.window, self.tolerance, self.accel_motion = int(window), float(tolerance), float(accel_motion)
        self.still_samples, self.still_rate = int(still_samples), float(still_rate)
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
                                       self.accel_motion, self.still_samples, self.still_rate))


def axes_hint(accel: ArrayLike, gravity: float = 9.80665) -> str | None:
    """A hint when the first accelerometer sample (m/s^2, body frame) reads about -g on z, as an
    IMU whose axes are NED-style (z down) does when level, or None. REP 145 wants the body frame z
    up (x forward, y left): at rest a level board reads +g on z. The filter still runs (a board
    may start upside down); the hint says why roll would come out near 180 deg."""
    a = np.asarray(accel, dtype=float).reshape(-1)[:3]
    norm = float(np.linalg.norm(a))
    if not np.all(np.isfinite(a)) or abs(norm - gravity) > 0.2 * gravity or a[2] > -0.8 * gravity:
        return None
    return (f"the first accelerometer sample reads z = {a[2]:.2f} m/s^2 (about -g): if the IMU was level, its "
            "axes are NED-style (z down), and roll will come out near 180 deg; REP 145 (ROS) wants z up at rest "
            "(+g): convert the axes in the driver (x, y, z -> x, -y, -z), unless the board really started "
            "upside down")

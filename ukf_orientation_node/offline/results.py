"""What the offline tools produce for one log: the input, the calibrated signals and the estimate."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor.logs import ImuLog, SiLog
from ukf_orientation_node.core.ukf import FilterOutput


@dataclass(frozen=True)
class BatchResult:
    """One log through the filter: the input log, the calibrated signals and the estimate."""

    imu: ImuLog | SiLog
    accel: np.ndarray    # (T, 3) m/s^2 body
    gyro: np.ndarray     # (T, 3) rad/s body
    output: FilterOutput

    @property
    def rpy(self) -> np.ndarray:
        """(T, 3) roll, pitch, yaw, rad (ZYX)."""
        return quat.to_euler_zyx(self.output.q)

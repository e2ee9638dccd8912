"""The sensor side of ukf_orientation: IMU and Vicon logs, calibration, quaternions, the simulator,
and the log replay node (``imu_replay_node.ros.replay_node``).

Layers (each may import only those above it; ``test/architecture`` checks):

* :mod:`imu_replay_node.common`: errors, parameter tables, parameter files (no ROS);
* :mod:`imu_replay_node.sensor`: logs, calibration, magnetometer, Vicon, stamps, quaternions,
  simulator (no ROS);
* :mod:`imu_replay_node.ros`: topics, messages, QoS, node parameters and ``run_node``, the replay node.

The public names below are importable from here (``from imu_replay_node import ImuCalibration``);
each is loaded on first use, and none imports rclpy. Quaternions are Hamilton ``(w, x, y, z)``,
body-to-world, world ENU (REP 103).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from imu_replay_node.common.lazy import lazy_names

#: Where each public name lives.
_MODULES = {
    "imu_replay_node.common.errors": ("LogFormatError", "ParameterError"),
    "imu_replay_node.common.parameter_table": ("ParameterSpec", "ParameterTable"),
    "imu_replay_node.sensor.calibration": ("ImuCalibration", "ImuSamples", "calibrated_samples",
                                           "load_calibration"),
    "imu_replay_node.sensor.logs": ("ImuLog", "ViconLog", "SiLog", "load_imu_log", "load_vicon_log",
                                    "load_broad_log", "imu_path", "vicon_path"),
    "imu_replay_node.sensor.magnetometer": ("MagCalibration", "fit_ellipsoid", "match_to_imu"),
    "imu_replay_node.sensor.vicon": ("ViconMotion", "vicon_motion"),
    "imu_replay_node.sensor.simulator": ("simulate", "SimulatedLog"),
}
__all__ = ["ImuCalibration", "ImuLog", "ImuSamples", "LogFormatError", "MagCalibration", "ParameterError",
           "ParameterSpec", "ParameterTable", "SiLog", "SimulatedLog", "ViconLog", "ViconMotion",
           "calibrated_samples", "fit_ellipsoid", "imu_path", "load_broad_log", "load_calibration",
           "load_imu_log", "load_vicon_log", "match_to_imu", "simulate", "vicon_motion", "vicon_path"]
__getattr__, __dir__ = lazy_names(__name__, _MODULES)

if TYPE_CHECKING:  # the same names, for type checkers and IDEs
    from imu_replay_node.common.errors import LogFormatError, ParameterError
    from imu_replay_node.common.parameter_table import ParameterSpec, ParameterTable
    from imu_replay_node.sensor.calibration import ImuCalibration, ImuSamples, calibrated_samples, load_calibration
    from imu_replay_node.sensor.logs import (ImuLog, SiLog, ViconLog, imu_path, load_broad_log, load_imu_log,
                                             load_vicon_log, vicon_path)
    from imu_replay_node.sensor.magnetometer import MagCalibration, fit_ellipsoid, match_to_imu
    from imu_replay_node.sensor.simulator import SimulatedLog, simulate
    from imu_replay_node.sensor.vicon import ViconMotion, vicon_motion

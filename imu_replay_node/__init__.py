"""Everything about IMU/Vicon logs and the sensor: loading, calibration, simulation, replay.

Importing this package does not import rclpy; only :mod:`imu_replay_node.replay_node` does.
"""
from imu_replay_node.errors import LogFormatError, ParameterError
from imu_replay_node.logs import ImuLog, ViconLog, load_imu_log, load_vicon_log

__all__ = ["ImuLog", "ViconLog", "LogFormatError", "ParameterError", "load_imu_log", "load_vicon_log"]

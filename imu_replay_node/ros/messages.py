"""ROS messages of the sensor side: stamps, calibrated IMU samples, magnetometer samples, Vicon truth
(no rclpy context needed).

Layouts: ROS quaternions are ``(x, y, z, w)``; the package's arrays are ``(w, x, y, z)`` (Hamilton).
This module and ``ukf_orientation_node.io.messages`` are the only places that convert between them.
"""
from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import QuaternionStamped
from sensor_msgs.msg import Imu, MagneticField

from imu_replay_node.sensor.stamps import stamp_from_seconds


def stamp(t: float) -> Time:
    """ROS stamp of float seconds ``t``."""
    sec, nanosec = stamp_from_seconds(t)
    return Time(sec=sec, nanosec=nanosec)


def set_quaternion(msg_q, q_wxyz: np.ndarray) -> None:
    """Write a ``(w, x, y, z)`` array into a ``geometry_msgs/Quaternion``."""
    msg_q.w, msg_q.x, msg_q.y, msg_q.z = (float(v) for v in q_wxyz)


def vicon_message(t: float, fixed_frame: str, q_wxyz: np.ndarray) -> QuaternionStamped:
    """Vicon ground truth as published on ``vicon/orientation``: body-to-world at Vicon's stamp ``t``."""
    msg = QuaternionStamped()
    msg.header.stamp = stamp(t)
    msg.header.frame_id = fixed_frame
    set_quaternion(msg.quaternion, q_wxyz)
    return msg


def raw_imu_message(t: float, frame_id: str, accel: np.ndarray, gyro: np.ndarray,
                    accel_variance: np.ndarray, gyro_variance: np.ndarray) -> Imu:
    """Calibrated IMU sample: specific force (m/s^2) and body rate (rad/s), no orientation
    (``orientation_covariance[0] = -1``), diagonal covariances from the given variances."""
    msg = Imu()
    msg.header.stamp = stamp(t)
    msg.header.frame_id = frame_id
    msg.orientation_covariance[0] = -1.0
    msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (float(v) for v in accel)
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (float(v) for v in gyro)
    msg.linear_acceleration_covariance = np.diag(np.asarray(accel_variance, float)).ravel()
    msg.angular_velocity_covariance = np.diag(np.asarray(gyro_variance, float)).ravel()
    return msg


def magnetic_field_message(t: float, frame_id: str, field_tesla: np.ndarray,
                           covariance: np.ndarray | None = None) -> MagneticField:
    """Magnetometer sample as published on ``imu/mag``: the field in **tesla** (SI, REP 145; BROAD
    logs are converted from uT on loading), body frame ``frame_id``. ``magnetic_field_covariance``
    (T^2, row-major 3x3) is all zeros = unknown (the message's documented convention) unless a
    3x3 ``covariance`` is given."""
    msg = MagneticField()
    msg.header.stamp = stamp(t)
    msg.header.frame_id = frame_id
    msg.magnetic_field.x, msg.magnetic_field.y, msg.magnetic_field.z = (float(v) for v in field_tesla)
    if covariance is not None:
        msg.magnetic_field_covariance = np.asarray(covariance, float).reshape(9)
    return msg

"""The filter node's output messages, also written by the batch-to-bag writer (no rclpy context
needed): orientation, imu/data, pose, the tf transforms and the debug roll/pitch/yaw, and the
world conventions the node publishes in.

Layouts: ROS quaternions are ``(x, y, z, w)``; the package's arrays are ``(w, x, y, z)``.
Covariances are row-major; orientation covariances are about the fixed world axes (REP 145:
``sensor_msgs/Imu.orientation_covariance`` is given in the frame of the orientation's parent).

World conventions (``world_frame``): the filter runs in ENU (REP 103: x east, y north, z up); the
node turns its body-to-world quaternion into NED (x north, y east, z down) or NWU (x north, y
west, z up) at the outputs, ``q_out = q_world_from_enu * q`` (the body frame is the IMU's own, as
the driver publishes it): a level board at rest reads world z up in ENU and NWU, down in NED.
"""
from __future__ import annotations

import math

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped, QuaternionStamped, TransformStamped, Vector3Stamped
from sensor_msgs.msg import Imu

from imu_replay_node.sensor import quaternion as quat

from imu_replay_node.ros.messages import set_quaternion
from ukf_orientation_node.core.ukf import world_covariance


def world_orientation_covariance(q_wxyz: np.ndarray, cov_body: np.ndarray) -> np.ndarray:
    """Body-frame orientation-error covariance (3x3, rad^2; or the filter's 6x6, whose upper-left
    block is used) re-expressed about the world axes: ``R P R^T`` (compiled: ``core.ukf.world_covariance``)."""
    return world_covariance(np.ascontiguousarray(q_wxyz, dtype=float), np.ascontiguousarray(cov_body, dtype=float))


_HALF = math.sqrt(0.5)
#: The rotation from the filter's ENU world into each published world convention (w, x, y, z):
#: NED is ENU turned by 180 deg about the north-east diagonal, NWU by -90 deg about up.
WORLD_FROM_ENU = {"enu": np.array([1.0, 0.0, 0.0, 0.0]), "ned": np.array([0.0, _HALF, _HALF, 0.0]),
                  "nwu": np.array([_HALF, 0.0, 0.0, -_HALF])}


def in_world(q_enu: np.ndarray, world_frame: str) -> np.ndarray:
    """Body-to-world quaternion(s) (w, x, y, z) of the filter (ENU) in the ``world_frame``
    convention (``enu``, ``ned`` or ``nwu``); ENU is returned as given."""
    if world_frame == "enu":
        return q_enu
    return quat.multiply(WORLD_FROM_ENU[world_frame], q_enu)


def transform_message(header, fixed_frame: str, child_frame: str, q_wxyz: np.ndarray, reverse: bool = False,
                      out: TransformStamped | None = None) -> TransformStamped:
    """The tf transform of an orientation estimate (imu_tools' ``publish_tf`` / ``reverse_tf``):
    ``fixed_frame`` -> ``child_frame`` (the IMU message's frame_id) rotated by the body-to-world
    ``q_wxyz``, zero translation; with ``reverse`` the inverse, ``child_frame`` -> ``fixed_frame``.
    The stamp is the input's (``header``); ``out``: a message to fill in again."""
    msg = out if out is not None else TransformStamped()
    msg.header.stamp = header.stamp
    msg.header.frame_id, msg.child_frame_id = (child_frame, fixed_frame) if reverse else (fixed_frame, child_frame)
    t = msg.transform.translation
    t.x = t.y = t.z = 0.0
    set_quaternion(msg.transform.rotation, quat.conjugate(q_wxyz) if reverse else q_wxyz)
    return msg


def rpy_message(header, frame_id: str, q_wxyz: np.ndarray, out: Vector3Stamped | None = None) -> Vector3Stamped:
    """imu_tools' debug topic ``imu/rpy/filtered``: roll, pitch, yaw (rad; ZYX, x = roll) of the
    orientation, in a Vector3Stamped with the input's stamp."""
    msg = out if out is not None else Vector3Stamped()
    msg.header.stamp = header.stamp
    msg.header.frame_id = frame_id
    msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in quat.to_euler_zyx(q_wxyz))
    return msg


FilterMessages = tuple[QuaternionStamped, Imu, PoseWithCovarianceStamped]
_UNKNOWN_COVARIANCE = np.zeros(9)    # sensor_msgs/Imu: all zeros = covariance unknown


def filter_messages(header, q_wxyz: np.ndarray, omega: np.ndarray, covariance: np.ndarray,
                    imu_in: Imu | None, fixed_frame: str, position_variance: float,
                    out: FilterMessages | None = None) -> FilterMessages:
    """The filter node's three outputs for one estimate.

    Args:
        header: the input's ``std_msgs/Header`` (its stamp is reused; its frame_id names the body frame).
        q_wxyz: body-to-world orientation; omega: body rate (rad/s); covariance: 6x6 filter covariance.
        imu_in: the input message (its linear acceleration and covariance are passed through), or None.
        fixed_frame: frame_id of ``orientation`` and ``pose``.
        position_variance: variance (m^2) published for the (unknown, zero) position in ``pose``.
        out: messages from an earlier call to fill in again instead of building new ones (the node
            does this: ``publish`` serialises at once, and building messages costs more than filling
            them); every field written here is overwritten, so no value of the earlier call remains.
    """
    cov_world = world_orientation_covariance(q_wxyz, covariance[:3, :3])
    orientation, imu, pose = out if out is not None else (QuaternionStamped(), Imu(), PoseWithCovarianceStamped())
    orientation.header.stamp = header.stamp
    orientation.header.frame_id = fixed_frame
    set_quaternion(orientation.quaternion, q_wxyz)

    imu.header.stamp = header.stamp
    imu.header.frame_id = header.frame_id
    set_quaternion(imu.orientation, q_wxyz)
    # numpy arrays of the right size take the generated setters' fast path (lists are checked per element)
    imu.orientation_covariance = cov_world.ravel()
    imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z = (float(v) for v in omega)
    imu.angular_velocity_covariance = np.ascontiguousarray(covariance[3:6, 3:6]).ravel()
    a = imu.linear_acceleration      # copied by value: ``out`` must not share parts with an input
    if imu_in is not None:
        a_in = imu_in.linear_acceleration
        a.x, a.y, a.z = a_in.x, a_in.y, a_in.z
        cov_in = np.asarray(imu_in.linear_acceleration_covariance, dtype=float)
        # a non-finite covariance is published as "unknown" (all zeros, REP 145), as the node does
        imu.linear_acceleration_covariance = cov_in if np.all(np.isfinite(cov_in)) else _UNKNOWN_COVARIANCE
    else:
        a.x = a.y = a.z = 0.0
        imu.linear_acceleration_covariance = _UNKNOWN_COVARIANCE

    pose.header.stamp = header.stamp
    pose.header.frame_id = fixed_frame
    set_quaternion(pose.pose.pose.orientation, q_wxyz)
    cov6 = np.zeros((6, 6))
    cov6[:3, :3] = np.eye(3) * position_variance
    cov6[3:, 3:] = cov_world
    pose.pose.covariance = cov6.ravel()
    return orientation, imu, pose


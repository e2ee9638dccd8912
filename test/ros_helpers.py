"""ROS helpers of the node tests (rclpy imported here, not in helpers.py)."""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped, QuaternionStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Imu

#: A deep reliable queue: a probe that must not lose a message of a test's run.
DEEP = QoSProfile(depth=10000)


class Probe(Node):
    """Subscribes every output of the pipeline (messages kept in ``got``) and can publish raw IMU samples."""

    def __init__(self, ctx):
        super().__init__("probe", context=ctx)
        self.got = {"orientation": [], "imu/data": [], "pose": [], "imu/data_raw": [], "vicon/orientation": []}
        for topic, cls in (("orientation", QuaternionStamped), ("imu/data", Imu), ("pose", PoseWithCovarianceStamped),
                           ("imu/data_raw", Imu), ("vicon/orientation", QuaternionStamped)):
            self.create_subscription(cls, topic, self.got[topic].append, DEEP)
        self.raw_pub = self.create_publisher(Imu, "imu/data_raw", DEEP)


def msg_quaternion(msg_q) -> np.ndarray:
    """A geometry_msgs/Quaternion as (w, x, y, z)."""
    return np.array([msg_q.w, msg_q.x, msg_q.y, msg_q.z])

"""The package's topic names, one table (relative names resolve in the node's namespace).

REP 145 names: ``imu/data_raw`` (calibrated, no orientation), ``imu/data`` (with orientation) and
``imu/mag`` (magnetic field, tesla).
"""
from __future__ import annotations

#: Calibrated IMU samples: replay -> filter (sensor_msgs/Imu).
IMU_RAW = "imu/data_raw"
#: Magnetometer samples, tesla, body frame: replay -> filter / recorder (sensor_msgs/MagneticField), only
#: for logs that have a magnetometer (BROAD-layout files); same stamps as ``imu/data_raw``.
IMU_MAG = "imu/mag"
#: The filter's IMU output: the input plus orientation (sensor_msgs/Imu).
IMU_FILTERED = "imu/data"
#: The filter's orientation (geometry_msgs/QuaternionStamped).
ORIENTATION = "orientation"
#: The filter's orientation as a pose with unknown position (geometry_msgs/PoseWithCovarianceStamped).
POSE = "pose"
#: Debug topics (``publish_debug_topics``), as imu_tools names them: roll, pitch, yaw of the filter's
#: orientation and of the accelerometer alone (geometry_msgs/Vector3Stamped, rad).
RPY_FILTERED = "imu/rpy/filtered"
RPY_RAW = "imu/rpy/raw"
#: Vicon ground truth (geometry_msgs/QuaternionStamped).
VICON = "vicon/orientation"
#: Simulated time from the replay (rosgraph_msgs/Clock).
CLOCK = "/clock"
#: Node health (diagnostic_msgs/DiagnosticArray).
DIAGNOSTICS = "/diagnostics"

#: Topics the recorder and the demo record by default (absolute, in the root namespace).
#: (The recorder subscribes a topic once it has a publisher: ``imu/mag`` is recorded where it exists.)
RECORDED = ["/" + IMU_RAW, "/" + IMU_MAG, "/" + ORIENTATION, "/" + IMU_FILTERED, "/" + POSE, "/" + VICON]

"""The sensor side, no ROS needed: quaternions (:mod:`.quaternion`), the rig's logs and foreign
BROAD-layout logs (:mod:`.logs`), Vicon truth clean-up (:mod:`.vicon`), the rig's calibration
(:mod:`.calibration`), magnetometer calibration and matching (:mod:`.magnetometer`), ROS stamp
rounding (:mod:`.stamps`) and the simulator of the rig (:mod:`.simulator`).

Imports: the standard library, numpy, scipy, PyYAML and :mod:`imu_replay_node.common`.
"""

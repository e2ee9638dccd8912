"""The ROS nodes of the filter package: the filter node (:mod:`.filter_node`) and the bag recorder
(:mod:`.recorder`), thin wrappers around :mod:`ukf_orientation_node.core` and
:mod:`ukf_orientation_node.io`.

Imports: rclpy and ROS messages, :mod:`imu_replay_node`, :mod:`ukf_orientation_node.core` and
:mod:`ukf_orientation_node.io`.
"""

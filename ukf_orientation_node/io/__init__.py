"""Reading and writing, no ROS node needed: rosbag2 bags (:mod:`.bag_reader` streams them,
:mod:`.bags` writes, summarises and re-indexes them), serialized messages (:mod:`.cdr`, the filter
node's hot path; :mod:`.messages`, the same outputs as message objects), the batch CSV
(:mod:`.csvfast`) and whole-log runs in chunks (:mod:`.streaming`).

Imports: rosbags, mcap, ROS message types and ``rclpy.serialization``/``rclpy.qos`` (values, no
context), :mod:`imu_replay_node` (not its nodes) and :mod:`ukf_orientation_node.core`.
"""

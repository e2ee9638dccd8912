"""The ROS side of the sensor package: topic names (:mod:`.topics`), message builders
(:mod:`.messages`), QoS (:mod:`.qos`), node parameters from tables (:mod:`.parameters`), the one
``main`` of every node script (:mod:`.runtime`), publishing under back-pressure
(:mod:`.publishing`) and the replay node (:mod:`.replay_node`).

Imports: rclpy and ROS messages, :mod:`imu_replay_node.common` and :mod:`imu_replay_node.sensor`.
"""

"""Offline tools: the batch and grading mode (:mod:`.batch`: ``ukf_batch``, ``estimate_rot``), its
results (:mod:`.results`), grading against motion capture (:mod:`.evaluation`), plots
(:mod:`.plots`), calibration from Vicon (:mod:`.calibrate`) and of a magnetometer
(:mod:`.calibrate_mag`), the bag tool (:mod:`.bag_tool`: ``ukf_bag``) and the demo (:mod:`.demo`,
which starts the nodes as processes).

Imports: :mod:`imu_replay_node`, :mod:`ukf_orientation_node.core` and :mod:`ukf_orientation_node.io`
(never :mod:`ukf_orientation_node.ros`: the nodes run as separate processes).
"""

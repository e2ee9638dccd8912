# The lossless replay pipeline (make demo, launch/replay_demo.launch.py): imu_replay_node ->
# ukf_orientation_node -> orientation_recorder, every message kept. Reliable keep_all QoS: a slow
# subscriber back-pressures its publisher instead of losing messages (a live robot wants the
# default, keep_last: docs/nodes.md, QoS). Give it after the rig or sensor profile:
#   ukf_orientation_node --ros-args --params-file config/penn_rig.yaml --params-file config/replay_pipeline.yaml
ukf_orientation_node:
  ros__parameters:
    input_reliability: reliable
    output_reliability: reliable
    qos_history: keep_all
    qos_depth: 1000
imu_replay_node:
  ros__parameters:
    qos_history: keep_all
    qos_depth: 1000

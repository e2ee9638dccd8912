"""The demo pipeline as ``make demo`` runs it: a logged IMU replayed, filtered and recorded to a
rosbag2 bag (``ros2 launch ukf_orientation replay_demo.launch.py data_dir:=... dataset:=1``).

Arguments: ``data_dir`` (the course rig's logs, with imu/ and vicon/; default: the bundled
simulated demo log), ``dataset``, ``bag`` (the bag folder to create), ``rate`` (replay speed,
default 10x real time). The filter runs the rig profile (``config/penn_rig.yaml``), all three
nodes the lossless QoS of ``config/replay_pipeline.yaml``. Grade the bag afterwards with
``ros2 run ukf_orientation ukf_bag evaluate <bag>``.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    share = FindPackageShare("ukf_orientation")
    config = PathJoinSubstitution([share, "config"])
    pipeline = PathJoinSubstitution([config, "replay_pipeline.yaml"])
    return LaunchDescription([
        DeclareLaunchArgument("data_dir", default_value=PathJoinSubstitution([share, "data"]),
                              description="folder with imu/imuRawN.mat (and vicon/viconRotN.mat)"),
        DeclareLaunchArgument("dataset", default_value="0", description="dataset number N"),
        DeclareLaunchArgument("bag", default_value="replay_demo_bag", description="bag folder to create"),
        DeclareLaunchArgument("rate", default_value="10.0", description="replay speed (1: real time)"),
        Node(package="ukf_orientation", executable="orientation_recorder", name="orientation_recorder",
             parameters=[{"output": LaunchConfiguration("bag"), "stop_after_idle": 2.0}], output="screen"),
        Node(package="ukf_orientation", executable="ukf_orientation_node", name="ukf_orientation_node",
             parameters=[PathJoinSubstitution([config, "penn_rig.yaml"]), pipeline], output="screen"),
        Node(package="ukf_orientation", executable="imu_replay_node", name="imu_replay_node",
             parameters=[PathJoinSubstitution([config, "calibration.yaml"]), pipeline,
                         {"data_dir": LaunchConfiguration("data_dir"), "dataset": LaunchConfiguration("dataset"),
                          "rate": LaunchConfiguration("rate"), "wait_for_subscribers": 2}],
             output="screen"),
    ])

"""The filter behind your IMU driver (``ros2 launch ukf_orientation ukf_orientation.launch.py``).

Arguments: ``params_file`` (default: the generic ``config/ukf.yaml``; the course board:
``config/penn_rig.yaml``), ``imu_topic`` (your driver's sensor_msgs/Imu, default ``imu/data_raw``),
``mag_topic`` (its sensor_msgs/MagneticField, with ``use_mag: true``), ``namespace``.
Example: ``ros2 launch ukf_orientation ukf_orientation.launch.py imu_topic:=/camera/imu``.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    config = PathJoinSubstitution([FindPackageShare("ukf_orientation"), "config"])
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=PathJoinSubstitution([config, "ukf.yaml"]),
                              description="parameters file of ukf_orientation_node (config/ukf.yaml: any MEMS IMU)"),
        DeclareLaunchArgument("imu_topic", default_value="imu/data_raw",
                              description="the driver's sensor_msgs/Imu topic (calibrated, SI units)"),
        DeclareLaunchArgument("mag_topic", default_value="imu/mag",
                              description="the driver's sensor_msgs/MagneticField topic (tesla; with use_mag)"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the filter node"),
        Node(package="ukf_orientation", executable="ukf_orientation_node", name="ukf_orientation_node",
             namespace=LaunchConfiguration("namespace"), parameters=[LaunchConfiguration("params_file")],
             remappings=[("imu/data_raw", LaunchConfiguration("imu_topic")),
                         ("imu/mag", LaunchConfiguration("mag_topic"))],
             output="screen"),
    ])

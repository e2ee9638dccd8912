"""ament_python build script for the ``ukf_orientation`` ROS 2 package.

The same file serves ``pip install`` (dev machines and CI, ROS 2 from PyPI wheels) and
``colcon build`` (a real Jazzy machine): colcon honours ``setup.cfg`` and puts the console
scripts into ``lib/ukf_orientation/`` where ``ros2 run`` looks for them.
"""
from glob import glob

from setuptools import find_packages, setup

package_name = "ukf_orientation"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["imu_replay_node", "imu_replay_node.*",
                                    "ukf_orientation_node", "ukf_orientation_node.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
        ("share/" + package_name + "/data/imu", glob("data/imu/*.mat")),
        ("share/" + package_name + "/data/vicon", glob("data/vicon/*.mat")),
    ],
    # ROS dependencies come from rosdep/apt (package.xml) or requirements.txt (pip); only the
    # pure-Python numerics are listed here.
    install_requires=["numpy", "scipy", "pyyaml", "numba"],
    extras_require={"test": ["pytest"]},
    zip_safe=True,
    maintainer="ukf_orientation developers",
    maintainer_email="dev@ukf-orientation.invalid",
    description="Quaternion UKF orientation estimation from a raw IMU, with ROS 2 nodes",
    license="BSD-3-Clause",
    entry_points={
        "console_scripts": [
            "imu_replay_node = imu_replay_node.ros.replay_node:main",
            "calibrate_imu = ukf_orientation_node.offline.calibrate:main",
            "calibrate_mag = ukf_orientation_node.offline.calibrate_mag:main",
            "make_demo_log = imu_replay_node.sensor.simulator:main",
            "ukf_orientation_node = ukf_orientation_node.ros.filter_node:main",
            "ukf_batch = ukf_orientation_node.offline.batch:main",
            "ukf_compile = ukf_orientation_node.core.compile:main",
            "orientation_recorder = ukf_orientation_node.ros.recorder:main",
            "ukf_bag = ukf_orientation_node.offline.bag_tool:main",
            "ekf_parameter_estimation = ukf_orientation_node.problem1.cli:main",
        ],
    },
)

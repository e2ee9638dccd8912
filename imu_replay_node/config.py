"""Where the shipped parameter files live (no rclpy needed).

``config/`` holds ROS parameter files: ``calibration.yaml`` (``imu_replay_node``: sensor
calibration) and ``ukf.yaml`` (``ukf_orientation_node``: filter tuning). The batch tools read the
very same files as the nodes.
"""
from __future__ import annotations

from pathlib import Path

from imu_replay_node.calibration import ImuCalibration

#: The ROS package name (share directory, ``ros2 run`` prefix).
PACKAGE = "ukf_orientation"


def config_dir() -> Path:
    """The package's ``config/`` folder: the source tree's, else the installed share directory."""
    source = Path(__file__).resolve().parents[1] / "config"
    if (source / "ukf.yaml").is_file():
        return source
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(PACKAGE)) / "config"
    except Exception:  # noqa: BLE001 - not installed as an ament package
        return source


def default_calibration_file() -> Path:
    """``config/calibration.yaml``: the course rig's calibration (parameters of ``imu_replay_node``)."""
    return config_dir() / "calibration.yaml"


def load_calibration(path: str | Path | None = None) -> ImuCalibration:
    """Calibration from a parameters file (default: the shipped one); raises ParameterError."""
    return ImuCalibration.from_yaml(path or default_calibration_file())

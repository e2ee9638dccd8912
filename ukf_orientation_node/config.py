"""Where the shipped parameter files live and how they are read (no rclpy needed).

``config/calibration.yaml`` holds the ROS parameters of ``imu_replay_node`` (sensor calibration),
``config/ukf.yaml`` those of ``ukf_orientation_node`` (filter tuning). The batch mode reads the
very same files as the nodes.
"""
from __future__ import annotations

from pathlib import Path

from imu_replay_node.calibration import ImuCalibration, read_node_parameters
from ukf_orientation_node.ukf import FilterConfig

PACKAGE = "ukf_orientation"
FILTER_NODE = "ukf_orientation_node"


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
    return config_dir() / "calibration.yaml"


def default_params_file() -> Path:
    return config_dir() / "ukf.yaml"


def load_calibration(path: str | Path | None = None) -> ImuCalibration:
    """Calibration from a parameters file (default: the shipped one); raises ParameterError."""
    return ImuCalibration.from_yaml(path or default_calibration_file())


def load_filter_parameters(path: str | Path | None = None) -> dict:
    """All ``ros__parameters`` of ``ukf_orientation_node`` in a parameters file."""
    return read_node_parameters(path or default_params_file(), FILTER_NODE)


def load_filter_config(path: str | Path | None = None) -> FilterConfig:
    """Filter tuning from a parameters file (default: the shipped one); raises ParameterError."""
    path = path or default_params_file()
    return FilterConfig.from_parameters(load_filter_parameters(path), source=str(path))

"""The filter's shipped parameter file and how it is read (no rclpy needed).

``config/ukf.yaml`` holds the ROS parameters of ``ukf_orientation_node``; the batch mode reads the
very same file as the node. Where ``config/`` is and how files are parsed:
:mod:`imu_replay_node.config`.
"""
from __future__ import annotations

from pathlib import Path

from imu_replay_node.config import config_dir
from imu_replay_node.parameters import read_node_parameters
from ukf_orientation_node.ukf import FilterConfig

FILTER_NODE = "ukf_orientation_node"


def default_params_file() -> Path:
    """``config/ukf.yaml``."""
    return config_dir() / "ukf.yaml"


def load_filter_parameters(path: str | Path | None = None) -> dict:
    """All ``ros__parameters`` of ``ukf_orientation_node`` in a parameters file."""
    return read_node_parameters(path or default_params_file(), FILTER_NODE)


def load_filter_config(path: str | Path | None = None) -> FilterConfig:
    """Filter tuning from a parameters file (default: the shipped one); raises ParameterError."""
    path = path or default_params_file()
    return FilterConfig.from_parameters(load_filter_parameters(path), source=str(path))

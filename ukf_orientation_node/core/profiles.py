"""The filter's shipped parameter files and how they are read (no rclpy needed).

``config/ukf.yaml``: the generic defaults of ``ukf_orientation_node`` for any MEMS IMU at any
rate (the parameter table's defaults). ``config/penn_rig.yaml``: the rig profile of the course
board (its noise, frozen-gyro and saturation checks, range gates), what the demo, ``estimate_rot``
and ``ukf_batch --data-dir`` on the rig's logs load. The batch mode reads the very same files as the
node. Where ``config/`` is and how files are parsed: :mod:`imu_replay_node.common.config_files`.
"""
from __future__ import annotations

from pathlib import Path

from imu_replay_node.common.config_files import config_dir, read_node_parameters
from ukf_orientation_node.core.parameters import FILTER_NODE
from ukf_orientation_node.core.ukf import FilterConfig


def default_params_file() -> Path:
    """``config/ukf.yaml``: the generic defaults."""
    return config_dir() / "ukf.yaml"


def rig_params_file() -> Path:
    """``config/penn_rig.yaml``: the course board's rig profile."""
    return config_dir() / "penn_rig.yaml"


def pipeline_params_file() -> Path:
    """``config/replay_pipeline.yaml``: the lossless replay pipeline's QoS (demo, launch/replay_demo.launch.py)."""
    return config_dir() / "replay_pipeline.yaml"


def load_filter_parameters(path: str | Path | None = None) -> dict:
    """All ``ros__parameters`` of ``ukf_orientation_node`` in a parameters file."""
    return read_node_parameters(path or default_params_file(), FILTER_NODE)


def load_filter_config(path: str | Path | None = None) -> FilterConfig:
    """Filter tuning from a parameters file (default: the shipped one); raises ParameterError."""
    path = path or default_params_file()
    return FilterConfig.from_parameters(load_filter_parameters(path), source=str(path))

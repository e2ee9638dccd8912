"""The filter's shipped parameter files and how they are read (no rclpy needed).

``config/ukf.yaml``: the generic defaults of ``ukf_orientation_node`` for any MEMS IMU at any
rate (the parameter table's defaults). ``config/penn_rig.yaml``: the rig profile of the course
board (its noise, frozen-gyro and saturation checks, range gates), what the demo, ``estimate_rot``
and ``ukf_batch --data-dir`` on the rig's logs load. The batch mode reads the very same files as the
node. Where ``config/`` is and how files are parsed: :mod:`imu_replay_node.common.config_files`.
"""
from __future__ import annotations

from pathlib import Path

from imu_replay_node.common.config_files import (config_dir, is_ros_own_parameter, read_node_parameters,
                                                 wildcard_only_keys)
from ukf_orientation_node.core.parameters import FILTER_NODE, PARAMETERS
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
    """The filter's ``ros__parameters`` in a parameters file, read as the node reads it: wildcard
    (``/**``) and own sections merged, ROS's own parameters (``use_sim_time``, ``qos_overrides``)
    left out, and so are the wildcard sections' keys that are not the filter's (meant for other
    nodes); an unknown key of its own section stays, for the table to refuse."""
    path = path or default_params_file()
    others = wildcard_only_keys([path], FILTER_NODE)
    return {name: value for name, value in read_node_parameters(path, FILTER_NODE).items()
            if not is_ros_own_parameter(name) and not (name in others and name not in PARAMETERS)}


def load_filter_config(path: str | Path | None = None) -> FilterConfig:
    """Filter tuning from a parameters file (default: the shipped one); raises ParameterError."""
    path = path or default_params_file()
    return FilterConfig.from_parameters(load_filter_parameters(path), source=str(path))

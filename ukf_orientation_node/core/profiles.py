"""The filter's shipped parameter files and how they are read (no rclpy needed).

``config/ukf.yaml``: the generic defaults of ``ukf_orientation_node`` for any MEMS IMU at any
rate (the parameter table's defaults). ``config/penn_rig.yaml``: the rig profile of the course
board (its noise, frozen-gyro and saturation checks, range gates), what the demo, ``estimate_rot``
and ``ukf_batch --data-dir`` on the rig's logs load. The batch mode reads the very same files as the
node. Where ``config/`` is and how files are parsed: :mod:`imu_replay_node.common.config_files`.
"""
from __future__ import annotations

from collections.abc import Sequence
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


def _files(paths: str | Path | Sequence[str | Path] | None) -> list[Path]:
    if paths is None or (not isinstance(paths, (str, Path)) and not paths):
        return [default_params_file()]
    return [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]


def load_filter_parameters(paths: str | Path | Sequence[str | Path] | None = None) -> dict:
    """The filter node's ``ros__parameters`` in one or more parameters files (default: the shipped
    one), read as the node reads them (``--params-file`` given once per file): in each file the
    wildcard (``/**``) and own sections merged, a later file overriding an earlier one key by key;
    ROS's own parameters (``use_sim_time``, ``qos_overrides``) left out, and so are the wildcard
    sections' keys that are not the node's (meant for other nodes); an unknown key of its own
    section stays, for the table to refuse."""
    merged: dict = {}
    for path in _files(paths):
        others = wildcard_only_keys([path], FILTER_NODE)
        merged.update({name: value for name, value in read_node_parameters(path, FILTER_NODE).items()
                       if not is_ros_own_parameter(name) and not (name in others and name not in PARAMETERS)})
    return merged


def load_filter_config(paths: str | Path | Sequence[str | Path] | None = None) -> FilterConfig:
    """Filter tuning from one or more parameters files merged in order (:func:`load_filter_parameters`;
    default: the shipped one); every key is checked as the node checks it, the node's own
    ones too; raises ParameterError naming the files."""
    files = _files(paths)
    return FilterConfig.from_parameters(load_filter_parameters(files), source=", ".join(map(str, files)))

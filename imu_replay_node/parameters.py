"""Reading ROS 2 parameter files (``<node>: ros__parameters: {...}``) without rclpy.

The nodes get the same files through ``--ros-args --params-file``; the batch tools read them here.
"""
from __future__ import annotations

from pathlib import Path

import yaml

from imu_replay_node.errors import ParameterError


def read_node_parameters(path: str | Path, node: str) -> dict:
    """``ros__parameters`` of ``node`` in a ROS 2 parameters YAML file (also accepts ``/**``)."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ParameterError(f"{path}: file not found") from None
    except (OSError, yaml.YAMLError) as exc:
        raise ParameterError(f"{path}: not a readable YAML parameters file ({exc})") from None
    if not isinstance(doc, dict):
        raise ParameterError(f"{path}: expected a mapping '{node}: {{ros__parameters: ...}}'")
    for key in (node, "/" + node, "/**"):
        section = doc.get(key)
        if isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict):
            return section["ros__parameters"]
    raise ParameterError(f"{path}: no '{node}: ros__parameters:' section (top-level keys: {sorted(doc)})")

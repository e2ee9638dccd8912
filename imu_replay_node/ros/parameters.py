"""A node's ROS parameters from its :class:`~imu_replay_node.common.parameter_table.ParameterTable`:
descriptors, declaration, validation and the unknown-key rule, one mechanism for every node.

Unknown keys: a key given to the node (``-p``, or its own section of a parameters file) that its
table does not know is an error naming it (a typo must not silently leave the default in place).
A key of a ``/**`` section (the usual way to give a driver and its filter one file) that is not
the node's is ignored, with one info line naming it: it was meant for another node.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import ParameterException
from rclpy.node import Node

from imu_replay_node.common.config_files import is_ros_own_parameter, wildcard_only_keys
from imu_replay_node.common.errors import ParameterError
from imu_replay_node.common.parameter_table import ParameterSpec, ParameterTable, Value

def ros_value(value: Value) -> Value:
    """A table value as rclpy declares it (lists for tuples, floats for inf)."""
    return list(value) if isinstance(value, tuple) else value


def python_value(value: Value) -> Value:
    """A ROS parameter value as the table validates it (lists as tuples)."""
    return tuple(value) if isinstance(value, (list, tuple, np.ndarray)) else value


#: What ``ros2 param describe`` says of a parameter that is not ``runtime`` (rclpy refuses a change
#: to it with "Trying to set a read-only parameter").
READ_ONLY_TEXT = ("read-only while the node runs: set it at start-up (a parameters file or --ros-args -p) "
                  "and restart the node")


def descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """The ROS descriptor of a table row: description with unit and valid range, read-only flag
    (and :data:`READ_ONLY_TEXT` as its additional constraints),
    and the range where a descriptor can hold it (it cannot also allow inf, nor exclude its lower
    end: those stay with :meth:`ParameterSpec.validate`, which every node runs on every value)."""
    text = spec.description + (f" [{spec.unit}]" if spec.unit else "") + (
        f"; valid: {spec.range_text()}" if spec.range_text() else "")
    # float parameters accept integers too (``gravity:=10``) and ``integer_text`` strings an
    # integer (``dataset:=2``): dynamic typing lets them through to the validation, which converts
    desc = ParameterDescriptor(description=text, read_only=not spec.runtime,
                               dynamic_typing=spec.kind in ("float", "diagonal") or spec.integer_text,
                               additional_constraints="" if spec.runtime else READ_ONLY_TEXT)
    if spec.kind == "int" and spec.low is not None and spec.high is not None:
        desc.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=1)]
    elif (spec.kind == "float" and spec.low is not None and spec.high is not None and not spec.inf_allowed
          and spec.low_inclusive):
        desc.floating_point_range = [FloatingPointRange(from_value=spec.low, to_value=spec.high)]
    return desc


def check_overrides(node: Node, table: ParameterTable, params_files: Iterable[str] = ()) -> None:
    """The unknown-key rule (module docstring) over the values given to ``node``: raises
    :class:`ParameterError` for an unknown key of its own; logs one info line naming the ``/**``
    keys of ``params_files`` that are not its."""
    given = [name for name in node._parameter_overrides       # noqa: SLF001 - what rclpy was given for this node
             if not is_ros_own_parameter(name)]
    unknown = [name for name in given if name not in table]
    others = wildcard_only_keys(params_files, node.get_name(), node.get_namespace())
    foreign = [name for name in unknown if name in others]
    table.check_known([name for name in unknown if name not in others], node.get_name())
    if foreign:
        node.get_logger().info(f"ignoring {', '.join(sorted(foreign))}: not parameters of {node.get_name()} "
                               f"(from a /** section, meant for another node)")


def declare_table(node: Node, table: ParameterTable, defaults: Mapping[str, Value] | None = None,
                  params_files: Iterable[str] = ()) -> dict[str, Value]:
    """Declare every row of ``table`` on ``node`` (``defaults`` replaces some rows' defaults, e.g.
    from a shipped file), apply :func:`check_overrides`, and return every value validated (raises
    :class:`ParameterError` naming the parameter and what was expected)."""
    defaults = {**table.defaults(), **(defaults or {})}
    for name, spec in table.items():
        try:
            node.declare_parameter(name, ros_value(defaults[name]), descriptor(spec))
        except ParameterException as exc:    # a range or type the descriptor refused: say it as the table does
            given = node._parameter_overrides.get(name)    # noqa: SLF001 - the value rclpy was given
            if given is not None:
                spec.validate(python_value(given.value))
            raise ParameterError(f"parameter '{name}': {exc}") from None
    check_overrides(node, table, params_files)
    return {name: spec.validate(python_value(node.get_parameter(name).value)) for name, spec in table.items()}

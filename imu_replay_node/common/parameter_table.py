"""Parameter tables: each node's parameters declared once, as data (no rclpy needed).

A :class:`ParameterTable` holds a node's :class:`ParameterSpec` rows: name, default, unit, valid
range, description and whether the value may change while the node runs. The one table of a node
is read by its validation, by its ROS ``ParameterDescriptor``\\ s
(:mod:`imu_replay_node.ros.parameters`), by the parameter-file readers (unknown keys are errors)
and by the documentation's parameter tables (:meth:`ParameterTable.markdown`, checked by a test).
"""
from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from imu_replay_node.common.errors import ParameterError

Value = Any


@dataclass(frozen=True)
class ParameterSpec:
    """One ROS parameter of a node.

    Attributes:
        name: parameter name (for the filter node's filter rows also the ``FilterConfig`` field).
        default: default value; its type is the parameter's type (a 6-tuple is a diagonal of
            6 floats, each element checked against the range).
        unit: SI unit of the value (of each element for a diagonal), "" for none.
        description: one line for the descriptor and the README.
        low, high: valid range (numbers only; ``high`` always included).
        low_inclusive: whether ``low`` itself is valid.
        inf_allowed: ``inf`` (``.inf`` in YAML) is also valid: it switches the check off.
        runtime: may change while the node runs (applies from the next sample); else read-only.
        in_filter: a ``FilterConfig`` field of the filter node (else a node-only parameter).
        choices: valid strings of a string parameter.
        integer_text: a string parameter that also takes an integer, as its decimal text
            (``-p dataset:=2``).
        required: the value may not be empty (a string, or a list of strings).
        default_doc: how the documentation states the default when it is not the value itself
            (a default taken from a shipped file).
        hint: added to the error message of a wrong value (what the user probably meant).
    """

    name: str
    default: Value
    unit: str
    description: str
    low: float | None = None
    high: float | None = None
    low_inclusive: bool = True
    inf_allowed: bool = False
    runtime: bool = True
    in_filter: bool = True
    choices: tuple[str, ...] = ()
    integer_text: bool = False
    required: bool = False
    default_doc: str = ""
    hint: str = ""

    @property
    def kind(self) -> str:
        """``'diagonal'`` (a fixed number of numbers), ``'strings'`` (a list of strings), ``'float'``,
        ``'int'``, ``'bool'`` or ``'str'``."""
        d = self.default
        if isinstance(d, tuple):
            return "strings" if d and all(isinstance(x, str) for x in d) else "diagonal"
        if isinstance(d, bool):
            return "bool"
        if isinstance(d, int):
            return "int"
        return "float" if isinstance(d, float) else "str"

    def range_text(self) -> str:
        """The valid values as text, e.g. ``(0, 100]`` or ``[1, 1000] or inf``."""
        if self.choices:
            return " / ".join(self.choices)
        if self.low is None or self.high is None:
            return ""
        text = f"{'[' if self.low_inclusive else '('}{self.low:g}, {self.high:g}]"
        return text + (" or inf" if self.inf_allowed else "")

    def _check_number(self, value: Value, where: str, what: str = "a number") -> float:
        is_number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
        if not is_number:
            raise ParameterError(f"{where}expected {what} in {self.range_text()} {self.unit}".rstrip()
                                 + f", got {value!r}")
        v = float(value)
        if self.inf_allowed and v == math.inf:
            return v
        assert self.low is not None and self.high is not None
        inside = math.isfinite(v) and (self.low <= v if self.low_inclusive else self.low < v) and v <= self.high
        if not inside:
            raise ParameterError(f"{where}expected {what} in {self.range_text()} {self.unit}".rstrip()
                                 + f", got {value!r}")
        return v

    def validate(self, value: Value) -> Value:
        """``value`` converted to the parameter's type; raises :class:`ParameterError` naming the
        parameter, the expected values and what was given."""
        where = f"parameter '{self.name}': "
        kind = self.kind
        if kind == "diagonal":
            if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != len(self.default):
                raise ParameterError(f"{where}expected {len(self.default)} numbers in {self.range_text()} "
                                     f"{self.unit}, got {value!r}")
            return tuple(self._check_number(v, f"{where}element {i}: ") for i, v in enumerate(value))
        if kind == "strings":
            if (isinstance(value, (str, bytes)) or not hasattr(value, "__len__")
                    or not all(isinstance(x, str) and x for x in value) or (self.required and len(value) == 0)):
                raise ParameterError(f"{where}expected a list of non-empty strings, got {value!r}")
            return tuple(value)
        if kind == "float":
            return self._check_number(value, where)
        if kind == "int":
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
                raise ParameterError(f"{where}expected an integer in {self.range_text()}, got {value!r}")
            self._check_number(value, where, "an integer")
            return int(value)
        if kind == "bool":
            if not isinstance(value, (bool, np.bool_)):
                raise ParameterError(f"{where}expected true or false, got {value!r}")
            return bool(value)
        if self.integer_text and isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
            value = str(int(value))
        if not isinstance(value, str) or (self.choices and value not in self.choices) or (self.required and not value):
            expected = (f"one of {list(self.choices)}" if self.choices else
                        "a non-empty string" if self.required else "a string")
            hint = f" ({self.hint})" if self.hint else ""
            raise ParameterError(f"{where}expected {expected}, got {value!r}{hint}")
        return value

    def default_text(self) -> str:
        """The default as the documentation shows it."""
        d = self.default
        if self.default_doc:
            return self.default_doc
        if self.kind == "strings":
            return "[" + ", ".join(d) + "]"
        if isinstance(d, tuple):
            return "[" + ", ".join(f"{x:g}" for x in d) + "]"
        if isinstance(d, bool):
            return str(d).lower()
        if isinstance(d, float):
            return f"{d:g}"
        return f"'{d}'" if d == "" else str(d)


class ParameterTable(Mapping[str, ParameterSpec]):
    """The parameters of one node, by name, in declaration order (a read-only mapping)."""

    def __init__(self, node: str, specs: Iterable[ParameterSpec], refused: Mapping[str, str] | None = None):
        """``refused``: names another package gives parameters that have no meaning here, each
        with what to use instead (an imu_tools file moved over)."""
        self.node = node
        self.refused = dict(refused or {})
        self._specs: dict[str, ParameterSpec] = {}
        for spec in specs:
            if spec.name in self._specs:
                raise ValueError(f"parameter table of {node}: '{spec.name}' twice")
            self._specs[spec.name] = spec

    def __getitem__(self, name: str) -> ParameterSpec:
        return self._specs[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._specs)

    def __len__(self) -> int:
        return len(self._specs)

    def defaults(self) -> dict[str, Value]:
        """``{name: default}`` of every row."""
        return {name: spec.default for name, spec in self._specs.items()}

    def check_known(self, names: Iterable[str], source: str) -> None:
        """Raise :class:`ParameterError` naming the first of ``names`` that is not in the table (a
        typo such as ``proces_noise`` must not silently leave the default in place); the
        ``refused`` names among them all in one line, each with what to use instead."""
        names = list(names)
        refused = [name for name in names if name in self.refused]
        if refused:
            raise ParameterError(f"{source}: " + "; ".join(f"parameter '{name}' has no meaning in {self.node}: "
                                                        f"{self.refused[name]}" for name in refused))
        for name in names:
            if name not in self._specs:
                close = difflib.get_close_matches(name, self._specs, n=3, cutoff=0.7)
                hint = f"did you mean {' or '.join(repr(c) for c in close)}? " if close else ""
                raise ParameterError(f"{source}: unknown parameter '{name}' of {self.node}; {hint}"
                                     f"known: {', '.join(self._specs)}")

    def validate(self, values: Mapping[str, Value], source: str = "") -> dict[str, Value]:
        """Every row's value from ``values`` (its default where absent), validated; unknown names
        are errors. Raises :class:`ParameterError` naming ``source`` and the parameter."""
        self.check_known(values, source or f"parameters of {self.node}")
        out = {}
        for name, spec in self._specs.items():
            try:
                out[name] = spec.validate(values.get(name, spec.default))
            except ParameterError as exc:
                raise ParameterError(f"{source}: {exc}" if source else str(exc)) from None
        return out

    def markdown(self) -> str:
        """The documentation's table of these parameters (docs/nodes.md; a test checks it is current)."""
        rows = ["| parameter | default | unit | valid | runtime | meaning |", "|---|---|---|---|---|---|"]
        for p in self._specs.values():
            rows.append(f"| `{p.name}` | {p.default_text()} | {p.unit} | {p.range_text()} | "
                        f"{'yes' if p.runtime else 'no'} | {p.description} |")
        return "\n".join(rows)

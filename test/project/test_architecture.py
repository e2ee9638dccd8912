"""The codebase's layout rules, written down once (:data:`RULES`) and checked folder by folder, lazy
imports included: which project folders each folder may import, which may not touch ROS; no import
cycles; no private name imported across folders; every compiled kernel in one module; the kernel
layouts and the parameter table agree."""
from __future__ import annotations

import ast
from dataclasses import fields
from pathlib import Path

import pytest
from helpers import REPO

from ukf_orientation_node.core import kernels
from ukf_orientation_node.core.parameters import FILTER_PARAMETER_NAMES, PARAMETERS, FilterConfig

#: ROS, launch and bag packages: the folders marked ``ros=False`` may import none of them.
ROS_ROOTS = ("rclpy", "rcl_interfaces", "builtin_interfaces", "std_msgs", "sensor_msgs", "geometry_msgs",
             "diagnostic_msgs", "std_srvs", "rosgraph_msgs", "tf2_ros", "tf2_msgs", "launch", "launch_ros",
             "rosbags", "mcap", "mcap_ros2")
_COMMON, _SENSOR, _ROS = "imu_replay_node.common", "imu_replay_node.sensor", "imu_replay_node.ros"
_CORE, _IO = "ukf_orientation_node.core", "ukf_orientation_node.io"

#: Folder (package) -> the project packages its modules may import, and whether ROS may be imported
#: (``True``; ``"values"``: ROS message types and ``rclpy.qos``/``rclpy.serialization`` only, no node).
RULES: dict[str, tuple[tuple[str, ...], bool | str]] = {
    "imu_replay_node": ((_COMMON, _SENSOR), False),                                  # the top: lazy API
    _COMMON: ((_COMMON,), False),
    _SENSOR: ((_COMMON, _SENSOR), False),
    _ROS: ((_COMMON, _SENSOR, _ROS), True),
    "ukf_orientation_node": ((_COMMON, _CORE, "ukf_orientation_node.offline"), False),   # the top: lazy API
    _CORE: ((_COMMON, _SENSOR, _CORE), False),
    _IO: ((_COMMON, _SENSOR, f"{_ROS}.topics", f"{_ROS}.messages", _CORE, _IO), "values"),
    "ukf_orientation_node.ros": ((_COMMON, _SENSOR, _ROS, _CORE, _IO, "ukf_orientation_node.ros"), True),
    "ukf_orientation_node.offline": ((_COMMON, _SENSOR, _ROS, _CORE, _IO, "ukf_orientation_node.offline"), True),
    "ukf_orientation_node.problem1": (("ukf_orientation_node.problem1",), False),
}
#: What ``"values"`` allows of ROS.
ROS_VALUES = ("rclpy.qos", "rclpy.serialization", "builtin_interfaces.msg", "std_msgs.msg", "sensor_msgs.msg",
              "geometry_msgs.msg", "rosbags", "mcap", "mcap_ros2")


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def folder_of(module: str, path: Path) -> str:
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for top in ("imu_replay_node", "ukf_orientation_node")
            for p in sorted((REPO / top).rglob("*.py"))}


def imports(path: Path, module: str) -> list[tuple[str, str | None, int]]:
    """(imported module, imported name or None, line) of every import in the file, relative ones
    resolved, imports inside functions included."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, None, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                base = ".".join(parent + ([base] if base else []))
            found += [(base, a.name, node.lineno) for a in node.names]
    return found


def resolved_targets(modules: dict[str, Path], imported: str, name: str | None) -> list[str]:
    """The project modules an import statement loads: ``from pkg import mod`` names a module."""
    if name is not None and f"{imported}.{name}" in modules:
        return [f"{imported}.{name}"]
    return [imported] if imported in modules else []


def violations(modules: dict[str, Path]) -> list[str]:
    found = []
    for module, path in modules.items():
        folder = folder_of(module, path)
        allowed, ros = RULES[folder]
        for imported, name, line in imports(path, module):
            where = f"{path.relative_to(REPO)}:{line}"
            root = imported.split(".")[0]
            if root in ("imu_replay_node", "ukf_orientation_node"):
                loaded = (resolved_targets(modules, imported, name) or [imported])[0]
                if not any(loaded == a or loaded.startswith(a + ".") for a in allowed):
                    found.append(f"{where}: {folder} imports {loaded} (allowed: {', '.join(allowed)})")
                target = ".".join(filter(None, (imported, name)))
                private = [p for p in target.split(".")[2:] if p.startswith("_") and not p.startswith("__")]
                other_folder = not (imported == folder or imported.startswith(folder + "."))
                if private and other_folder:
                    found.append(f"{where}: {module} imports the private {target} from another folder")
            elif root in ROS_ROOTS:
                target = ".".join(filter(None, (imported, name)))
                ok = ros is True or (ros == "values" and any(target == v or target.startswith(v + ".")
                                                             or imported == v for v in ROS_VALUES))
                if not ok:
                    found.append(f"{where}: {folder} may not import {target} (ROS: {ros})")
    return found


def cycles(modules: dict[str, Path]) -> list[list[str]]:
    graph = {m: sorted({t for imp, name, _ in imports(p, m) for t in resolved_targets(modules, imp, name)} - {m})
             for m, p in modules.items()}
    found, state, stack = [], {}, []

    def visit(m: str) -> None:
        state[m] = "open"
        stack.append(m)
        for n in graph[m]:
            if state.get(n) == "open":
                found.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = "done"
    for m in graph:
        if m not in state:
            visit(m)
    return found


def test_every_folder_has_a_rule_and_keeps_it():
    modules = project_modules()
    assert {folder_of(m, p) for m, p in modules.items()} == set(RULES), "a folder without a rule (or a stale rule)"
    assert not violations(modules), "\n".join(violations(modules))


def test_no_import_cycles():
    found = cycles(project_modules())
    assert not found, "import cycles: " + "; ".join(" -> ".join(c) for c in found)


def test_the_rules_catch_what_they_forbid(tmp_path, monkeypatch):
    bad = {
        "ukf_orientation_node.core.bad": "def f():\n    from ukf_orientation_node.ros.filter_node import main\n",
        "imu_replay_node.sensor.bad": "import rclpy\n",
        "ukf_orientation_node.offline.bad": "from ukf_orientation_node.core.kernels import _step\n",
        "ukf_orientation_node.io.bad": "from rclpy.node import Node\n",
        "imu_replay_node.common.bad": "from imu_replay_node.sensor import quaternion\n",
    }
    modules = {}
    for name, text in bad.items():
        path = REPO / (name.replace(".", "/") + ".py")
        fake = tmp_path / path.relative_to(REPO)
        fake.parent.mkdir(parents=True, exist_ok=True)
        fake.write_text(text)
        modules[name] = fake
    monkeypatch.setattr(__import__(__name__), "REPO", tmp_path)
    found = violations(modules)
    assert len(found) == len(bad), found
    cyc = {"a.x.m": tmp_path / "a/x/m.py", "a.x.n": tmp_path / "a/x/n.py"}
    for p in cyc.values():
        p.parent.mkdir(parents=True, exist_ok=True)
    cyc["a.x.m"].write_text("from a.x import n\n")
    cyc["a.x.n"].write_text("def f():\n    import a.x.m\n")
    assert cycles(cyc), "a cycle through a lazy import must be found"


def test_kernels_are_imported_by_core_only():
    modules = project_modules()
    users = sorted(m for m, p in modules.items() if not m.startswith(_CORE) and any(
        f"{_CORE}.kernels" in resolved_targets(modules, imp, name) for imp, name, _ in imports(p, m)))
    assert not users, f"use the filter API (ukf_orientation_node.core.ukf), not the kernels: {users}"


def test_every_compiled_kernel_lives_in_the_kernels_module():
    """numba's cache keys a kernel on its own file: a kernel calling into another file could run stale code."""
    with_njit = sorted(str(p.relative_to(REPO)) for p in project_modules().values()
                       if any(isinstance(d, (ast.Name, ast.Call)) and "njit" in ast.unparse(d)
                              for n in ast.walk(ast.parse(p.read_text())) if isinstance(n, ast.FunctionDef)
                              for d in n.decorator_list))
    assert with_njit == ["ukf_orientation_node/core/kernels.py"]


def test_filter_config_fields_are_the_filter_rows_of_the_table():
    assert tuple(f.name for f in fields(FilterConfig)) == FILTER_PARAMETER_NAMES
    defaults = {n: PARAMETERS[n].default for n in FILTER_PARAMETER_NAMES}
    assert FilterConfig().as_parameters() == {n: list(v) if isinstance(v, tuple) else v for n, v in defaults.items()}


def test_the_packed_configuration_is_the_parameter_table():
    """Each filter parameter is a slot of the packed configuration, of its size, or named in
    ``kernels.UNPACKED``; and ``pack_config`` puts each field's values at its offset."""
    packed = dict(kernels.CONFIG.fields)
    assert set(packed) | set(kernels.UNPACKED) == set(FILTER_PARAMETER_NAMES)
    assert not set(packed) & set(kernels.UNPACKED)
    for name, size in packed.items():
        default = PARAMETERS[name].default
        assert size == (len(default) if isinstance(default, tuple) else 1), name
    config = FilterConfig(process_noise=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0), max_dt=0.25, mag_heading_gate=0.5)
    p = kernels.pack_config(config)
    assert p.shape == (kernels.N_PARAMS,)
    for name, size in packed.items():
        at = kernels.CONFIG.offset(name)
        value = getattr(config, name)
        assert list(p[at:at + size]) == (list(value) if isinstance(value, tuple) else [float(value)]), name


@pytest.mark.parametrize("layout", ["CONFIG", "STATE", "COUNTERS", "DETECTOR"])
def test_layout_offsets_are_contiguous_and_named_constants_match(layout):
    lay = getattr(kernels, layout)
    at = 0
    for name, size in lay.fields:
        assert lay.offset(name) == at
        at += size
    assert at == lay.size
    with pytest.raises(ValueError):
        kernels.Layout(("a", 1), ("a", 2))


def test_shipped_parameter_files_name_only_known_parameters():
    import yaml
    for name in ("ukf.yaml", "penn_rig.yaml"):
        doc = yaml.safe_load((REPO / "config" / name).read_text())
        assert set(doc["ukf_orientation_node"]["ros__parameters"]) <= set(PARAMETERS), name

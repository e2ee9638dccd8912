"""The ROS package as a real Jazzy machine installs it: ``package.xml`` declares every package the
code imports (so ``rosdep install`` gives a node that starts), ``setup.py`` installs the launch
files, and each launch file starts executables the package has with parameter files it ships."""
from __future__ import annotations

import ast
import re
import sys
import xml.etree.ElementTree as ET

import pytest
from helpers import REPO

#: Python modules of ROS packages whose ROS package name differs from the module's.
ROS_PACKAGE_OF = {"tf2_ros": "tf2_ros_py", "tf2_msgs": "tf2_msgs"}
#: ROS packages (by their Python module): anything importable from a ROS distribution.
ROS_MODULES = {"rclpy", "rcl_interfaces", "builtin_interfaces", "ament_index_python", "std_msgs", "sensor_msgs",
               "geometry_msgs", "std_srvs", "diagnostic_msgs", "rosgraph_msgs", "tf2_ros", "tf2_msgs", "launch",
               "launch_ros"}
#: Python packages and their rosdep keys (the -pip keys install from PyPI).
ROSDEP_KEY_OF = {"numpy": "python3-numpy", "scipy": "python3-scipy", "yaml": "python3-yaml", "numba": "python3-numba",
                 "matplotlib": "python3-matplotlib", "rosbags": "python3-rosbags-pip", "mcap": "python3-mcap-pip",
                 "mcap_ros2": "python3-mcap-ros2-support-pip"}


def _depends(kind: str) -> set[str]:
    root = ET.parse(REPO / "package.xml").getroot()
    return {e.text.strip() for e in root.iter(kind) if e.text}


def _imported_roots(paths) -> set[str]:
    roots = set()
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                roots.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                roots.add(node.module.split(".")[0])
    return roots - set(sys.stdlib_module_names) - {"imu_replay_node", "ukf_orientation_node", "__future__"}


def _package_sources():
    return [p for top in ("imu_replay_node", "ukf_orientation_node", "launch")
            for p in sorted((REPO / top).rglob("*.py"))]


def test_every_import_of_the_package_is_an_exec_depend():
    exec_depends = _depends("exec_depend")
    missing = []
    for root in sorted(_imported_roots(_package_sources())):
        if root in ROS_MODULES:
            key = ROS_PACKAGE_OF.get(root, root)
        elif root in ROSDEP_KEY_OF:
            key = ROSDEP_KEY_OF[root]
        else:
            missing.append(f"{root}: no rosdep key known (add it to this test's tables and to package.xml)")
            continue
        if key not in exec_depends:
            missing.append(f"{root}: <exec_depend>{key}</exec_depend> missing")
    assert not missing, missing


def test_every_import_of_the_tests_is_a_dependency():
    depends = _depends("exec_depend") | _depends("test_depend")
    roots = _imported_roots(sorted((REPO / "test").rglob("*.py"))) - {"helpers", "ros_helpers"}
    test_keys = {"pytest": "python3-pytest", "hypothesis": "python3-hypothesis"}
    missing = [r for r in sorted(roots) if ROSDEP_KEY_OF.get(r, test_keys.get(r, ROS_PACKAGE_OF.get(r, r)))
               not in depends]
    assert not missing, missing


def test_the_rule_catches_an_undeclared_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import os\nfrom tf2_ros import TransformBroadcaster\nimport pandas\n")
    assert _imported_roots([bad]) == {"tf2_ros", "pandas"}


# -- launch files -----------------------------------------------------------------------------------------------
def _console_scripts() -> set[str]:
    text = (REPO / "setup.py").read_text()
    return set(re.findall(r'"(\w+) = [\w.]+:main"', text))


def _launch_files():
    return sorted((REPO / "launch").glob("*.launch.py"))


def test_the_launch_files_are_there_and_installed():
    assert [p.name for p in _launch_files()] == ["replay_demo.launch.py", "ukf_orientation.launch.py"]
    assert '("share/" + package_name + "/launch", glob("launch/*.launch.py"))' in (REPO / "setup.py").read_text()


@pytest.mark.parametrize("path", _launch_files(), ids=lambda p: p.name)
def test_a_launch_file_compiles_and_starts_what_the_package_has(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    compile(tree, str(path), "exec")
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
    nodes = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "Node"]
    assert nodes
    scripts = _console_scripts()
    for call in nodes:
        kw = {k.arg: k.value for k in call.keywords}
        assert ast.literal_eval(kw["package"]) == "ukf_orientation"
        assert ast.literal_eval(kw["executable"]) in scripts, ast.literal_eval(kw["executable"])
    named = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)
             and n.value.endswith(".yaml")}
    assert named and all((REPO / "config" / name).is_file() for name in named), named


@pytest.mark.parametrize("path", _launch_files(), ids=lambda p: p.name)
def test_a_launch_file_builds_its_description_through_launch_ros(path):
    pytest.importorskip("launch_ros", reason="launch_ros is not installed here (no pip wheel); it is on every "
                                             "ROS 2 machine")
    import importlib.util

    from launch import LaunchDescription
    from launch_ros.actions import Node
    spec = importlib.util.spec_from_file_location(path.stem.replace(".", "_"), path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    assert isinstance(description, LaunchDescription)
    assert any(isinstance(e, Node) for e in description.entities)

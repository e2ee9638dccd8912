"""The codebase's layout rules: one-way layers, every compiled kernel in one module, one parameter table."""
from __future__ import annotations

import ast
import re
from dataclasses import fields
from pathlib import Path

from helpers import REPO

from ukf_orientation_node.parameters import FILTER_PARAMETER_NAMES, PARAMETERS, FilterConfig, markdown_table


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_sensor_side_never_imports_the_estimation_side():
    """``ukf_orientation_node`` may import ``imu_replay_node``, never the reverse (lazy imports included)."""
    offenders = {str(p.relative_to(REPO)): sorted(n for n in _imports(p) if n.split(".")[0] == "ukf_orientation_node")
                 for p in sorted((REPO / "imu_replay_node").rglob("*.py"))}
    offenders = {k: v for k, v in offenders.items() if v}
    assert not offenders, f"imports against the layer direction: {offenders}"


def test_the_rule_itself_catches_an_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from ukf_orientation_node.ukf import run_filter\n")
    assert "ukf_orientation_node.ukf" in _imports(bad)


def test_every_compiled_kernel_lives_in_the_kernels_module():
    """numba's cache keys a kernel on its own file: a kernel calling into another file could run stale code."""
    with_njit = sorted(str(p.relative_to(REPO)) for p in REPO.glob("*_node/**/*.py")
                       if re.search(r"^@njit", p.read_text(), re.M))
    assert with_njit == ["ukf_orientation_node/kernels.py"]


def test_filter_config_fields_are_the_filter_rows_of_the_table():
    assert tuple(f.name for f in fields(FilterConfig)) == FILTER_PARAMETER_NAMES
    defaults = {n: PARAMETERS[n].default for n in FILTER_PARAMETER_NAMES}
    assert FilterConfig().as_parameters() == {n: list(v) if isinstance(v, tuple) else v for n, v in defaults.items()}


def test_readme_parameter_table_is_the_generated_one():
    assert markdown_table() in (REPO / "README.md").read_text(), \
        "README's parameter table differs from parameters.markdown_table(); paste its output into the README"


def test_shipped_parameter_file_names_only_known_parameters():
    import yaml
    doc = yaml.safe_load((REPO / "config" / "ukf.yaml").read_text())
    assert set(doc["ukf_orientation_node"]["ros__parameters"]) <= set(PARAMETERS)

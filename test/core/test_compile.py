"""The kernel compile of ``ukf_compile``: one compiled filter entry, and a helper process that does
useful work (its signatures are the loop's, so the loop loads instead of compiling again)."""
from __future__ import annotations

import ast
import os
import subprocess
import sys

import pytest
from helpers import REPO

from ukf_orientation_node.core import kernels
from ukf_orientation_node.core.compile import helper_signatures

numba = pytest.importorskip("numba")


@pytest.mark.timeout(900)
def test_ukf_compile_on_an_empty_cache_uses_the_helpers_kernels(tmp_path):
    """``ukf_compile`` from an empty cache (its own folder): afterwards the cache holds exactly one
    signature of each helper kernel. A helper signature the loop does not call would be a second
    entry: the helper's work wasted and the loop compiling its own (whether the helper or the loop
    got there first, the same signature is one entry)."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    done = subprocess.run([sys.executable, "-m", "ukf_orientation_node.core.compile"], env=env, capture_output=True,
                          text=True, timeout=840)
    assert done.returncode == 0 and "compiled in" in done.stdout, done.stdout + done.stderr
    assert "helper process failed" not in done.stderr, done.stderr
    helpers = kernels.separately_compiled()
    assert set(helper_signatures()) == set(helpers)
    functions = tuple(d.py_func.__name__ for d in helpers.values())
    indexes = {p.name.split("-")[0] for p in tmp_path.rglob("*.nbi")}
    assert {f"kernels.{name}" for name in functions + ("run_log",)} <= indexes, indexes
    for name in functions:
        (index,) = tmp_path.rglob(f"kernels.{name}-*.nbi")
        data = list(index.parent.glob(index.name.replace(".nbi", ".*.nbc")))
        assert len(data) == 1, f"kernels.{name}: {len(data)} signatures in the cache: {data}"


def test_the_inlined_step_is_called_from_the_loop_only():
    """``_step`` is typed as part of ``run_log``; a call from Python (or another kernel) would compile
    it a second time, alone."""
    callers = []
    for path in sorted(REPO.glob("*_node/**/*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.FunctionDef):
                for call in (c for c in ast.walk(node) if isinstance(c, ast.Call)):
                    if getattr(call.func, "id", getattr(call.func, "attr", "")) == "_step":
                        callers.append(f"{path.relative_to(REPO)}:{node.name}")
    assert callers == ["ukf_orientation_node/core/kernels.py:run_log"]

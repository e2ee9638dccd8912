"""The kernel compile of ``ukf_compile``: one compiled filter entry, and a helper process that does
useful work (its signatures are the loop's, so the loop loads instead of compiling again)."""
from __future__ import annotations

import ast

import pytest

from helpers import REPO

from ukf_orientation_node import kernels
from ukf_orientation_node.compile import HELPER_KERNELS, compile_helper_kernels, helper_signatures, kernels_cached
from ukf_orientation_node.ukf import warm_up

numba = pytest.importorskip("numba")


def test_helper_compiles_the_signatures_the_filter_loop_calls():
    """After the helper's kernels and the filter loop (and smoother) are compiled or loaded, numba's
    cache holds exactly one signature of each helper kernel: a signature the loop does not call
    would be a second entry (the helper's work wasted, the loop compiling its own)."""
    assert set(helper_signatures()) == set(HELPER_KERNELS)
    compile_helper_kernels()
    warm_up()
    assert kernels_cached()
    for name in HELPER_KERNELS:
        entries = getattr(kernels, name)._cache._cache_file._load_index()
        assert len(entries) == 1, f"kernels.{name}: cache holds {len(entries)} signatures: {list(entries)}"


def test_the_inlined_step_is_called_from_the_loop_only():
    """``_step`` is typed as part of ``_run_log``; a call from Python (or another kernel) would compile
    it a second time, alone."""
    callers = []
    for path in sorted(REPO.glob("*_node/**/*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.FunctionDef):
                for call in (c for c in ast.walk(node) if isinstance(c, ast.Call)):
                    if getattr(call.func, "id", getattr(call.func, "attr", "")) == "_step":
                        callers.append(f"{path.relative_to(REPO)}:{node.name}")
    assert callers == ["ukf_orientation_node/kernels.py:_run_log"]

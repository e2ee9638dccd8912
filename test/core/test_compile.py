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


_CACHED_KERNEL = '''
import sys
sys.path.insert(0, {repo!r})
from ukf_orientation_node.core._jit import njit

@njit(cache=True)
def twice(x):
    return 2.0 * x

print(twice(21.0))
'''


@pytest.mark.timeout(300)
@pytest.mark.parametrize("damage", ["truncate .nbc", "truncate .nbi", "garbage .nbc"])
def test_a_damaged_cache_file_is_recompiled_with_one_line(tmp_path, damage):
    """A cut-off or corrupt numba cache file (full disk, killed write) is a cache miss: one line
    names it, the kernel is compiled again and re-cached (issue 27, item 7)."""
    script = tmp_path / "cached_kernel.py"
    script.write_text(_CACHED_KERNEL.format(repo=str(REPO)))

    def run() -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=240,
                              env={**os.environ, "NUMBA_CACHE_DIR": ""})
    first = run()
    assert first.returncode == 0 and first.stdout.strip() == "42.0", first.stderr
    cache = tmp_path / "__pycache__"
    suffix = ".nbi" if "nbi" in damage else ".nbc"
    (victim,) = cache.glob(f"cached_kernel.twice-*{suffix}")
    if damage.startswith("truncate"):
        os.truncate(victim, 10)
    else:
        victim.write_bytes(b"\x80\x04" + os.urandom(200))
    second = run()
    assert second.returncode == 0 and second.stdout.strip() == "42.0", second.stderr
    assert "Traceback" not in second.stderr
    if suffix == ".nbc":         # a damaged index is simply stale to numba: recompiled without a word
        lines = [ln for ln in second.stderr.splitlines() if "damaged kernel cache entry" in ln]
        assert len(lines) == 1 and "compiling it again" in lines[0], second.stderr
    third = run()                # re-cached: loads cleanly
    assert third.returncode == 0 and third.stdout.strip() == "42.0" and "damaged" not in third.stderr, third.stderr

"""The documentation stays true: the README's first lines are the two set-up commands that CI runs,
every relative link (and heading anchor) in the README and docs/ resolves, the parameter tables of
docs/nodes.md are the ones the parameter tables generate, and what users import is there."""
from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

import pytest
from helpers import REPO

PAGES = [REPO / "README.md", REPO / "benchmarks" / "README.md", *sorted((REPO / "docs").glob("*.md"))]
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


def _anchors(page: Path) -> set[str]:
    """GitHub's heading anchors of a markdown page (lower case, punctuation dropped, spaces to -)."""
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    return {re.sub(r"[^\w\- ]", "", m[1].strip().lower()).replace(" ", "-")
            for m in re.finditer(r"^#+ (.+)$", text, re.M)}


def test_the_readme_starts_with_the_two_commands_and_ci_runs_the_test_one():
    lines = (REPO / "README.md").read_text().splitlines()
    assert lines[0].startswith("# ") and lines[2] == "```bash"
    assert lines[3].startswith("make demo") and lines[4].startswith("make test") and lines[5] == "```"
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    assert ci[-1].strip() == "make test"
    makefile = (REPO / "Makefile").read_text()
    assert re.search(r"^demo: \$\(STAMP\)", makefile, re.M) and re.search(r"^test: \$\(STAMP\)", makefile, re.M)
    assert re.search(r"^\$\(STAMP\): .*\n(\t.*\n)*\t\$\(PYTHON\) -m venv", makefile, re.M)      # the set-up itself


def test_the_readme_is_short():
    """A newcomer reads it in five minutes; the rest lives in docs/."""
    assert len((REPO / "README.md").read_text().splitlines()) <= 150


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(REPO)) for p in PAGES])
def test_every_relative_link_resolves(page):
    broken = []
    for m in LINK.finditer(page.read_text()):
        target = m[1] or m[2]
        if re.match(r"[a-z]+:", target):        # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            broken.append(target)
        elif anchor and file.suffix == ".md" and anchor not in _anchors(file):
            broken.append(target + " (no such heading)")
    assert not broken, broken


def test_the_parameter_tables_of_the_docs_are_current():
    sys.path.insert(0, str(REPO / "tools"))
    try:
        docs_tables = importlib.import_module("docs_tables")
    finally:
        sys.path.remove(str(REPO / "tools"))
    text = docs_tables.DOC.read_text()
    assert docs_tables.filled(text) == text, "run: .venv/bin/python tools/docs_tables.py"


@pytest.mark.parametrize("package", ["imu_replay_node", "ukf_orientation_node"])
def test_the_public_api_resolves(package):
    module = importlib.import_module(package)
    assert module.__all__
    for name in module.__all__:
        assert getattr(module, name) is not None, f"{package}.{name}"
    if package == "ukf_orientation_node":
        assert {"estimate_rot", "run_filter", "QuaternionUKF", "FilterConfig"} <= set(module.__all__)


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(REPO)) for p in PAGES])
def test_every_project_path_named_in_the_docs_exists(page):
    """Files the docs name in backticks (``test/...``, ``ukf_orientation_node/...``, ``config/...``)."""
    folders = "test|ukf_orientation_node|imu_replay_node|benchmarks|tools|config|launch|docs|data"
    quoted = " ".join(re.findall(r"`([^`]+)`", page.read_text()))
    named = re.findall(r"(?<![\w./])((?:" + folders + r")/[\w./-]*\w)", quoted)
    missing = sorted({p for p in named if not (REPO / p).exists() and not (REPO / p).with_suffix(".py").exists()})
    assert not missing, missing

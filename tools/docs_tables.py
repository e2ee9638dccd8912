#!/usr/bin/env python3
"""Rewrite the parameter tables of ``docs/nodes.md`` from the nodes' parameter tables (the one
source of truth: ``ParameterTable.markdown``); ``--check`` only says whether they are current
(``test/project/test_docs.py`` checks the same).

Run from the project root: ``.venv/bin/python tools/docs_tables.py [--check]``.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "nodes.md"


def tables() -> dict[str, str]:
    """Node name -> its generated markdown table."""
    from imu_replay_node.ros.replay_node import PARAMETERS as REPLAY
    from ukf_orientation_node.core.parameters import PARAMETERS as FILTER
    from ukf_orientation_node.ros.recorder import PARAMETERS as RECORDER
    return {t.node: t.markdown() for t in (FILTER, REPLAY, RECORDER)}


def filled(text: str) -> str:
    """``text`` with every ``<!-- parameters:NODE:begin -->``..``end`` block holding NODE's table."""
    for node, table in tables().items():
        begin, end = f"<!-- parameters:{node}:begin -->", f"<!-- parameters:{node}:end -->"
        pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
        if not pattern.search(text):
            raise SystemExit(f"{DOC}: no {begin} ... {end} block")
        block = f"{begin}\n{table}\n{end}"
        text = pattern.sub(lambda _m, block=block: block, text, count=1)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/nodes.md's tables are not current")
    args = parser.parse_args(argv)
    text = DOC.read_text()
    new = filled(text)
    if args.check:
        print("current" if new == text else f"{DOC}: tables out of date; run tools/docs_tables.py")
        return 0 if new == text else 1
    DOC.write_text(new)
    print(f"wrote the parameter tables of {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Rewrite the README's parameter table from ``ukf_orientation_node.core.parameters.markdown_table()``
(``test_architecture`` checks that they agree)."""
from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ukf_orientation_node.core.parameters import markdown_table  # noqa: E402

HEAD = "| parameter | default | unit | valid | runtime | meaning |"


def main() -> int:
    path = REPO / "README.md"
    lines = path.read_text().split("\n")
    start = lines.index(HEAD)
    end = start
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    lines[start:end] = markdown_table().split("\n")
    path.write_text("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""docs/reliability.md: every test id in its tables names a test that exists."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "reliability.md"
_ID = re.compile(r"`(tests/[\w/]+\.py)::(\w+)(?:\[([^\]`]+)\])?`")


def test_every_test_id_in_reliability_md_exists():
    text = PAGE.read_text()
    ids = _ID.findall(text)
    assert len(ids) >= 10, "docs/reliability.md lost its test ids"
    stale = []
    for path, name, param in ids:
        source = REPO / path
        if not source.is_file() or not re.search(rf"^def {name}\(", source.read_text(), re.M):
            stale.append(f"{path}::{name}")
        elif param and param not in source.read_text():
            stale.append(f"{path}::{name}[{param}]")
    assert not stale, f"docs/reliability.md names tests that do not exist: {stale}"


def test_every_row_names_a_test():
    rows = [line for line in PAGE.read_text().splitlines()
            if line.startswith("| ") and not line.startswith(("| bad input", "|---"))]
    assert rows
    missing = [row for row in rows if not _ID.search(row.rsplit("|", 2)[-2])]
    assert not missing, "rows of docs/reliability.md without a test id:\n" + "\n".join(missing)

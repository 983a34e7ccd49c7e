"""docs/safety.md names, for every hazard, the test that proves its mitigation (and
docs/reliability.md, for every fault, load and input it says the rig survives): each named test
file exists and defines each named test, so a guarantee cannot outlive its proof."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SAFETY = REPO / "docs" / "safety.md"
RELIABILITY = REPO / "docs" / "reliability.md"
REFERENCE = re.compile(r"`(tests/[\w/]+\.py)(?:::(\w+))?")


def defined_tests(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {node.name for node in ast.walk(tree) if isinstance(node, ast.FunctionDef)}


@pytest.mark.parametrize(("doc", "at_least"), [(SAFETY, 50), (RELIABILITY, 20)])
def test_every_test_the_hazard_table_names_exists(doc: Path, at_least: int) -> None:
    references = REFERENCE.findall(doc.read_text())
    assert len(references) > at_least, f"{doc.name} names its tests"
    missing = []
    for file, name in references:
        path = REPO / file
        if not path.is_file() or (name and name not in defined_tests(path)):
            missing.append(f"{file}::{name}" if name else file)
    assert not missing, f"docs/{doc.name} names tests that do not exist: {missing}"


def test_every_hazard_row_names_a_test() -> None:
    rows = [line for line in SAFETY.read_text().splitlines() if re.match(r"\| [A-Z]+\d+ ", line)]
    assert len(rows) > 40
    unproven = [row.split("|")[1].strip() for row in rows if not REFERENCE.search(row)]
    assert not unproven, f"hazards without a test: {unproven}"

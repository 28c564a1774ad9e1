"""DESIGN.md §8: the perceiver (lid/, model/, track/) never imports the simulator or its side table."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

import ehope

PACKAGE = Path(ehope.__file__).parent
PERCEIVER = ("lid", "model", "track")
FORBIDDEN = ("ehope.sim", "ehope.data.side_table", "ehope.eval.", "ehope.evaluate")


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports, at top level or inside functions (lazy imports count too)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


@pytest.mark.parametrize("package", PERCEIVER)
def test_perceiver_does_not_import_ground_truth(package):
    files = sorted((PACKAGE / package).rglob("*.py"))
    assert files
    for path in files:
        bad = sorted(m for m in imported_modules(path) if m.startswith(FORBIDDEN) or m == "ehope.eval")
        assert not bad, f"{path.relative_to(PACKAGE)} imports {bad} (DESIGN.md §8)"


def test_simulator_does_not_import_the_perceiver():
    for path in sorted((PACKAGE / "sim").rglob("*.py")):
        bad = sorted(m for m in imported_modules(path) if m.startswith(tuple(f"ehope.{p}" for p in PERCEIVER)))
        assert not bad, f"{path.relative_to(PACKAGE)} imports {bad} (DESIGN.md §8)"

"""docs/architecture.md's equation table names code that exists.

A newcomer reads the table to find, for each of the seed's equations, the
function that implements it; a renamed or moved function must not leave the
table pointing at nothing.  Every backticked ``path.py: name`` (and the plain
identifiers after it, up to the next path) is looked up among the names that
module defines: functions and classes at any depth, assignments (module,
class and ``self.`` attributes, dataclass fields) and imports.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TABLE = ROOT / "docs" / "architecture.md"
EQUATIONS = ([f"2.{i}" for i in range(1, 12)] + [f"3.{i}" for i in range(1, 7)]
             + [f"4.{i}" for i in range(1, 11)])
_PATH = re.compile(r"^((?:common|worker|coordinator|deploy)/[\w/]+\.py):?\s*(.*)$")
_IDENT = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")


def _rows() -> dict[str, str]:
    """equation -> its row's "implemented by" column."""
    rows = {}
    for line in TABLE.read_text().splitlines():
        m = re.match(r"^\|\s*(\d\.\d+)\s*\|", line)
        if m:
            rows[m.group(1)] = re.split(r"(?<!\\)\|", line)[3]  # "\|" is a pipe within a cell
    return rows


def _defined(path: str) -> set[str]:
    tree = ast.parse((ROOT / path).read_text(), filename=path)
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.Attribute):  # self.x = ..., or a method it calls: dynamics.propagate
            names.add(node.attr)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
    return names


def _references(column: str) -> list[tuple[str, str]]:
    """(module path, name) for every name the column gives after a module path."""
    out, module = [], None
    for token in re.findall(r"`([^`]+)`", column):
        m = _PATH.match(token)
        if m:
            module, token = m.group(1), m.group(2)
        if module is None:
            continue
        for part in re.split(r"\s*(?:,|/|\+)\s*", token.strip()):
            if part and _IDENT.match(part):
                out.append((module, part.split(".")[-1]))
    return out


def test_every_equation_of_the_seed_has_a_row():
    rows = _rows()
    assert [e for e in EQUATIONS if e not in rows] == []
    for eq in EQUATIONS:
        assert _references(rows[eq]) or "No function" in rows[eq], f"eq. {eq} names no function"


@pytest.mark.parametrize("eq", EQUATIONS + ["4.11", "4.12"])
def test_every_name_in_the_row_is_defined_where_it_says(eq):
    row = _rows()[eq]
    missing = []
    for module, name in _references(row):
        assert (ROOT / module).is_file(), f"eq. {eq}: {module} is not in the repository"
        if name not in _defined(module):
            missing.append(f"{module}: {name}")
    assert missing == [], f"eq. {eq} names what its module does not define"


def test_the_check_finds_a_missing_name():
    # the lookup is not vacuous: a name that is not there is reported
    assert "calibrate_cameras_cmd" not in _defined("coordinator/calibration/cameras.py")
    assert ("coordinator/calibration/cameras.py", "calibrate_cameras_cmd") in _references(
        "`coordinator/calibration/cameras.py: calibrate_cameras` (inner `residuals`), `calibrate_cameras_cmd`")

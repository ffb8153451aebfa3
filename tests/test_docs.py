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
import warnings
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


# --- the command lines of the docs -------------------------------------------

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "deploy").rglob("*.md"))]


def _command_lines(text: str) -> list[str]:
    """The ``phalanx ...`` lines of a markdown file's code blocks, indented or
    fenced (continuation lines joined) and its inline code spans (but those about any
    command, ``phalanx -v CMD ...``)."""
    out = [" ".join(s.split()) for s in re.findall(r"(?<!`)`(phalanx [^`]+)`", text) if "CMD" not in s.split()]
    lines, i, fenced = text.splitlines(), 0, False
    while i < len(lines):
        if lines[i].startswith("```"):
            fenced = not fenced
            i += 1
            continue
        s = lines[i].strip() if fenced or lines[i].startswith("    ") else ""
        while s.endswith("\\") and i + 1 < len(lines):
            i += 1
            s = s[:-1].rstrip() + " " + lines[i].strip()
        if s.startswith("$ "):
            s = s[2:]
        if s.startswith("phalanx "):
            out.append(s)
        i += 1
    return out


def _options(command) -> set[str]:
    return {"--help"} | {o for p in command.params for o in (*p.opts, *p.secondary_opts)}


def _check_command_line(line: str) -> list[str]:
    """The subcommand path of a documented command line; raises UsageError for an
    unknown command or an option its command does not take (placeholders such as
    ``[--spawn]`` and ``...`` and a trailing ``# comment`` are dropped)."""
    import shlex

    import click

    from coordinator.cli import main

    text = re.sub(r"\[[^\]]*\]", "", line.split("  #")[0]).replace("...", "")
    args = shlex.split(text)[1:]
    command, ctx, path = main, None, []
    while True:
        ctx = command.make_context(path[-1] if path else "phalanx", list(args), parent=ctx, resilient_parsing=True)
        if not isinstance(command, click.Group):
            break
        # the group's own options stop at its first argument: the subcommand (or its default's)
        while args and args[0].startswith("-"):
            opt = args.pop(0).split("=")[0]
            if opt not in _options(command):
                raise click.UsageError(f"{' '.join(['phalanx', *path])}: no option {opt}")
            param = next(p for p in command.params if opt in p.opts or opt in p.secondary_opts)
            if not getattr(param, "is_flag", False) and "=" not in opt:
                args.pop(0)
        if not args:
            break
        # what the group's own parse_args leaves (a group may put a default subcommand first)
        ctx = command.make_context(path[-1] if path else "phalanx", list(args), parent=ctx.parent,
                                   resilient_parsing=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            args = [*ctx.protected_args, *ctx.args]
        name, sub, args = command.resolve_command(ctx, args)
        if sub is None:  # what resolve_command gives for an unknown name when parsing resiliently
            raise click.UsageError(f"{' '.join(['phalanx', *path])}: no command {name}")
        command = sub
        path.append(name)
    for token in args:
        if token == "--":
            break
        if token.startswith("-") and not re.match(r"^-\d", token):
            if token.split("=")[0] not in _options(command):
                raise click.UsageError(f"{' '.join(['phalanx', *path])}: no option {token.split('=')[0]}")
    return path


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_documented_command_line_names_real_commands_and_options(doc):
    bad = []
    for line in _command_lines(doc.read_text()):
        try:
            _check_command_line(line)
        except Exception as exc:  # click.UsageError, or a line shlex cannot split
            bad.append(f"{line}: {exc}")
    assert bad == []


def test_the_command_check_finds_what_is_wrong():
    import click

    assert _check_command_line("phalanx -v track SEQ --particles 128 --out t.npz") == ["track"]
    assert _check_command_line("phalanx experiment experiments/table_4_2.toml --out r --jobs 2") == ["experiment", "run"]
    assert _check_command_line("phalanx train motion a b --out m.npz") == ["train", "motion"]
    for line in ("phalanx trak SEQ", "phalanx track SEQ --particle 128", "phalanx --verbosee track SEQ",
                 "phalanx train motion a --bogus"):
        with pytest.raises(click.UsageError):
            _check_command_line(line)
    assert _command_lines("text\n\n    phalanx track a \\\n      --out b\n    other\n") == ["phalanx track a --out b"]
    assert _command_lines("a `phalanx track\nSEQ --out t.npz` and `phalanx -v CMD ...`") == ["phalanx track SEQ --out t.npz"]
    assert _command_lines("```\nphalanx live --out a \\\n  --fps 3\n```\nphalanx not code\n") == [
        "phalanx live --out a --fps 3"]

"""The layering is an executable contract (``.importlinter``), and imports sit at module level.

Layers, highest first: cli → workflows | doctor → reports | viz → diagnostics | training →
extractors → data | models | metrics → io; the shared helpers (errors, files, devices,
formatting, parsing) import none of them; no two modules of a package import each other
in a cycle. An import of the toolkit's own modules inside a function needs a comment on its
line that says why (an optional extra, start-up time).
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "copper_probe"


def test_the_import_contracts_hold(monkeypatch, capsys):
    import logging

    cli = pytest.importorskip("importlinter.cli")
    monkeypatch.chdir(ROOT)
    # import-linter configures logging with dictConfig, which disables every logger that exists
    # already (the toolkit's included): put them back, so later tests still capture their records.
    loggers = [lg for lg in logging.Logger.manager.loggerDict.values() if isinstance(lg, logging.Logger)]
    disabled = [lg.disabled for lg in loggers]
    root = logging.getLogger()
    root_state = (root.level, list(root.handlers))
    try:
        code = cli.lint_imports(config_filename=str(ROOT / ".importlinter"), no_cache=True, no_logo=True)
    finally:
        for lg, was in zip(loggers, disabled, strict=True):
            lg.disabled = was
        root.setLevel(root_state[0])
        root.handlers[:] = root_state[1]
    out = capsys.readouterr().out
    assert code == 0, out
    assert "3 kept, 0 broken" in out


def _inner_imports_without_reason(path: Path) -> list[str]:
    lines = path.read_text(encoding="utf-8").splitlines()
    found = []
    for node in ast.walk(ast.parse("\n".join(lines))):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for inner in ast.walk(node):
            if isinstance(inner, ast.ImportFrom) and (inner.module or "").startswith("copper_probe"):
                here = lines[inner.lineno - 1]
                if "#" not in here:  # the reason is a comment on the import's own line
                    found.append(f"{path.relative_to(ROOT)}:{inner.lineno}: {here.strip()}")
    return found


def test_toolkit_imports_inside_functions_say_why():
    offenders = [hit for path in sorted(PACKAGE.rglob("*.py")) for hit in _inner_imports_without_reason(path)]
    assert not offenders, "imports inside functions without a reason:\n" + "\n".join(offenders)

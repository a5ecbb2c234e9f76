"""The exploratory scripts under results/diagnostics run from the repository: no machine's
absolute paths written in, and every name they import from the project still exists (they are
not linted or tested otherwise, so a refactor would break them silently)."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((REPO / "results" / "diagnostics").rglob("scripts/*.py"))
PROJECT = ("interface", "gaze", "server", "studies", "web")


def test_there_are_scripts_to_check():
    assert len(SCRIPTS) >= 10


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: str(p.relative_to(REPO)))
def test_a_diagnostics_script_names_no_machine_path_and_imports_what_exists(path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    strings = [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)]
    absolute = [
        s for s in strings if isinstance(s, str) and s.startswith(("/work", "/home", "/root"))
    ]
    assert not absolute, absolute
    for node in ast.walk(tree):
        if not (isinstance(node, ast.ImportFrom) and node.level == 0 and node.module):
            continue
        if node.module.split(".")[0] not in PROJECT:
            continue
        module = importlib.import_module(node.module)
        for alias in node.names:
            if not hasattr(module, alias.name):
                importlib.import_module(f"{node.module}.{alias.name}")  # a submodule

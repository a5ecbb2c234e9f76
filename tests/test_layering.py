"""The import rules of docs/design.md ("Shape of the system"), checked on the source.

Every import statement counts, including those inside functions (lazy imports are still
dependencies). Not yet checked: studies/ reaching the store through `server.store` (it
goes away when the store moves out of server/).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def imported_roots(package: str) -> dict[str, set[str]]:
    """Top-level module name -> the files of `package` that import it."""
    out: dict[str, set[str]] = {}
    for path in sorted((REPO / package).rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                out.setdefault(name.split(".")[0], set()).add(str(path.relative_to(REPO)))
    return out


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        # the learning core knows nothing of HTTP, browsers, SQL or the other parts
        ("interface", {"server", "studies", "gaze", "web", "sqlalchemy", "fastapi", "psycopg"}),
        # one image -> one feature vector; nothing about interfaces, studies or the server
        ("gaze", {"interface", "server", "studies", "web", "sqlalchemy"}),
    ],
)
def test_a_layer_imports_nothing_above_it(package: str, forbidden: set[str]):
    roots = imported_roots(package)
    assert roots.get(package), f"found no imports in {package}/: wrong folder?"
    bad = {name: sorted(files) for name, files in roots.items() if name in forbidden}
    assert not bad, f"{package}/ imports {bad}"

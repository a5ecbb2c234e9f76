"""The import rules of docs/design.md ("Shape of the system"), checked on the source.

Every import statement counts, including those inside functions (lazy imports are still
dependencies).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STORE = "studies/store"
"""The episode store: the one package that speaks SQL."""


def imports_by_file(package: str) -> dict[str, set[str]]:
    """File of `package` (relative to the repository) -> the modules it imports."""
    out: dict[str, set[str]] = {}
    for path in sorted((REPO / package).rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        names: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module)
        out[path.relative_to(REPO).as_posix()] = names
    return out


def imported_roots(package: str) -> dict[str, set[str]]:
    """Top-level module name -> the files of `package` that import it."""
    out: dict[str, set[str]] = {}
    for file, names in imports_by_file(package).items():
        for name in names:
            out.setdefault(name.split(".")[0], set()).add(file)
    return out


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [
        # the learning core knows nothing of HTTP, browsers, SQL or the other parts
        ("interface", {"server", "studies", "gaze", "web", "sqlalchemy", "fastapi", "psycopg"}),
        # one image -> one feature vector; nothing about interfaces, studies or the server
        ("gaze", {"interface", "server", "studies", "web", "sqlalchemy"}),
        # protocols, the store and the analysis sit below the server: no cycle between them
        ("studies", {"server", "web", "fastapi"}),
    ],
)
def test_a_layer_imports_nothing_above_it(package: str, forbidden: set[str]):
    roots = imported_roots(package)
    assert roots.get(package), f"found no imports in {package}/: wrong folder?"
    bad = {name: sorted(files) for name, files in roots.items() if name in forbidden}
    assert not bad, f"{package}/ imports {bad}"


STORE_INTERNALS = ("studies.store.models", "studies.store.engine", "studies.store.codec")
"""The store's tables, engine and codec: used from inside the store only."""


def speaks_sql(module: str) -> bool:
    return module.split(".")[0] == "sqlalchemy" or module.startswith(STORE_INTERNALS)


@pytest.mark.parametrize("package", ["server", "studies", "interface", "gaze"])
def test_sql_lives_only_in_the_store(package: str):
    """Only studies/store builds SQL (engine, schema, codec, queries); the rest calls its
    methods and listings."""
    bad = {
        file: sorted(filter(speaks_sql, names))
        for file, names in imports_by_file(package).items()
        if not file.startswith(STORE + "/") and any(map(speaks_sql, names))
    }
    assert not bad, f"outside {STORE}/, these import SQLAlchemy or the store's internals: {bad}"


def test_the_store_is_where_the_server_finds_it():
    """server/ uses the store from studies/store (it no longer has one of its own)."""
    assert not (REPO / "server" / "store").exists()
    roots = imported_roots("server")
    assert roots.get("studies"), "server/ should import the store from studies/"

"""Shared test fixtures (keep this file small).

- One CPU thread everywhere: the machine's cores are shared.
- `store_url`: a fresh, empty episode-store database, parametrised over SQLite (a file in
  tmp_path) and PostgreSQL (a private schema on the server named by ORBIT_TEST_POSTGRES_URL;
  `scripts/start-postgres.sh` starts one and prints its URL). Without that variable the
  PostgreSQL cases are skipped with a message; in CI (CI=1/true/yes) an unreachable server fails.
- `store`: an `EpisodeStore` on `store_url`, closed afterwards.
"""

from __future__ import annotations

import os
import uuid

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")

POSTGRES_ENV = "ORBIT_TEST_POSTGRES_URL"


def in_ci() -> bool:
    """CI set to a true value (1, true, yes; any case): missing services fail instead of skip."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def pytest_configure(config: pytest.Config) -> None:
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def postgres_url() -> str:
    """The PostgreSQL server URL, after checking that it answers."""
    url = os.environ.get(POSTGRES_ENV)
    if not url:
        pytest.skip(
            f"PostgreSQL store tests skipped: {POSTGRES_ENV} is not set "
            "(url=$(bash scripts/start-postgres.sh) starts a local server)"
        )
    import sqlalchemy as sa

    from studies.store import normalize_url

    try:
        engine = sa.create_engine(normalize_url(url))
        with engine.connect() as conn:
            conn.execute(sa.text("select 1"))
        engine.dispose()
    except Exception as e:  # unreachable, bad credentials, missing driver
        msg = f"PostgreSQL at {POSTGRES_ENV} is not reachable: {e}"
        if in_ci():
            pytest.fail(msg)
        pytest.skip(msg)
    return normalize_url(url)


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def store_url(request: pytest.FixtureRequest, tmp_path):
    """URL of an empty database: a SQLite file, or a private PostgreSQL schema."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'store.db'}"
        return
    import sqlalchemy as sa

    base = request.getfixturevalue("postgres_url")
    schema = f"test_{uuid.uuid4().hex[:12]}"
    engine = sa.create_engine(base, isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(sa.text(f'create schema "{schema}"'))
    url = sa.engine.make_url(base).update_query_dict({"options": f"-csearch_path={schema}"})
    try:
        yield url.render_as_string(hide_password=False)
    finally:
        with engine.connect() as conn:
            conn.execute(sa.text(f'drop schema "{schema}" cascade'))
        engine.dispose()


@pytest.fixture
def store(store_url):
    from studies.store import EpisodeStore

    s = EpisodeStore(store_url)
    yield s
    s.close()

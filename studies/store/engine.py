"""The store's database engine: URL, SQLite settings, transactions, schema check.

Any SQLAlchemy URL works; a bare path means a SQLite file (the default). For SQLite the
engine turns on WAL (readers never block the live writer), foreign keys, and real
transactions: pysqlite's implicit transaction handling is switched off and the engine
emits BEGIN itself (BEGIN IMMEDIATE for writes, so two writers queue on the busy
timeout instead of failing on a lock upgrade), as SQLAlchemy's SQLite notes advise.
On first open the schema is created; an existing database must carry this code's
`SCHEMA_VERSION` (studies/store/models.py) or it is refused unchanged.
"""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Connection, Engine, create_engine, event, inspect, select, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DatabaseError

from studies.store.errors import SchemaVersionError, StoreError
from studies.store.models import SCHEMA_VERSION, Base, StoreInfo, utcnow

SCHEMA_LOCK_KEY = 0x4F52424954
"""PostgreSQL advisory lock held while creating the schema (concurrent first opens)."""


def normalize_url(url_or_path: str | Path) -> str:
    """A SQLAlchemy URL from a URL or a SQLite file path.

    `postgresql://` / `postgres://` select psycopg 3 (the driver this project installs)
    rather than SQLAlchemy's psycopg2 default.
    """
    s = str(url_or_path)
    if "://" not in s:
        path = Path(s).expanduser()
        if path.is_dir():
            raise StoreError(f"{path} is a directory; give a database file path or URL")
        path.parent.mkdir(parents=True, exist_ok=True)
        return f"sqlite:///{path}"
    for prefix in ("postgresql://", "postgres://"):
        if s.startswith(prefix):
            return "postgresql+psycopg://" + s[len(prefix) :]
    return s


def redacted_url(url_or_path: str | Path) -> str:
    """The URL with any password masked as ``***`` (for printing, logs, metadata)."""
    s = str(url_or_path)
    if "://" not in s:
        return s
    try:
        return make_url(s).render_as_string(hide_password=True)
    except Exception:  # not a URL SQLAlchemy can parse: show its scheme only
        return s.split("://", 1)[0] + "://***"


def _enable_wal(cur: sqlite3.Cursor, timeout_s: float) -> None:
    """PRAGMA journal_mode=WAL, retried while another connection holds the lock.

    Switching a new file to WAL needs an exclusive lock, and SQLite reports "database is locked"
    at once instead of waiting on the busy timeout: several connections opening a fresh store
    together (threads or processes) failed about 1 time in 10 without this."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            cur.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as e:
            if "locked" not in str(e) or time.monotonic() >= deadline:
                raise
            time.sleep(0.01)


def _install_sqlite_hooks(engine: Engine, synchronous: str, busy_timeout_s: float) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # the engine emits BEGIN itself (see "begin")
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA foreign_keys=ON")
        _enable_wal(cur, busy_timeout_s)
        cur.execute(f"PRAGMA synchronous={synchronous}")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection) -> None:
        write = conn.get_execution_options().get("orbit_write", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")


def is_sqlite(url: str) -> bool:
    """True for a sqlite:// URL (as `normalize_url` returns)."""
    return make_url(url).get_backend_name() == "sqlite"


def open_engine(
    url: str,
    *,
    busy_timeout_s: float = 30.0,
    sqlite_synchronous: str = "NORMAL",
    echo: bool = False,
) -> Engine:
    """An engine on the (normalized) `url` whose schema is checked, or created on first open.

    busy_timeout_s: how long a SQLite writer waits for another writer's lock.
    sqlite_synchronous: NORMAL (default) is safe with WAL, never corrupts, and survives
    process crashes; only an OS crash or power cut may lose the last commits. FULL
    syncs every commit (slower) for the most valuable data."""
    if sqlite_synchronous.upper() not in ("NORMAL", "FULL"):
        raise StoreError(f"sqlite_synchronous must be NORMAL or FULL, got {sqlite_synchronous!r}")
    sqlite = is_sqlite(url)
    kwargs: dict[str, Any] = {"echo": echo}
    if sqlite:
        kwargs["connect_args"] = {"timeout": busy_timeout_s, "check_same_thread": False}
    try:
        engine = create_engine(url, **kwargs)
    except Exception as e:  # bad URL, missing driver
        raise StoreError(f"cannot open store {redacted_url(url)}: {e}") from e
    if sqlite:
        _install_sqlite_hooks(engine, sqlite_synchronous.upper(), busy_timeout_s)
    try:
        ensure_schema(engine)
    except DatabaseError as e:
        engine.dispose()
        raise StoreError(f"cannot open store {redacted_url(url)}: {e.orig}") from e
    except Exception:
        engine.dispose()
        raise
    return engine


def close_engine(engine: Engine) -> None:
    """Checkpoint the SQLite WAL into the main file and release all connections."""
    if engine.dialect.name == "sqlite":
        try:
            with engine.connect() as conn:
                conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
        except DatabaseError:
            pass  # another process holds the WAL; it will checkpoint itself
    engine.dispose()


@contextmanager
def write_transaction(engine: Engine) -> Iterator[Connection]:
    """One write transaction (committed on success, rolled back on any exception)."""
    with engine.connect().execution_options(orbit_write=True) as conn:
        with conn.begin():
            yield conn


@contextmanager
def read_transaction(engine: Engine) -> Iterator[Connection]:
    """One read transaction (a consistent snapshot in SQLite WAL)."""
    with engine.connect() as conn:
        with conn.begin():
            yield conn


def _safe_url(engine: Engine) -> str:
    return engine.url.render_as_string(hide_password=True)


def ensure_schema(engine: Engine) -> None:
    """Check an existing store's schema version, or create the schema on first open.

    An up-to-date store is only read. Creation runs in one write transaction (DDL is
    transactional in SQLite and PostgreSQL) that re-checks first, so two processes
    opening a new file at once do not both create it.
    """
    with read_transaction(engine) as conn:
        if _has_current_schema(conn) and not (
            set(Base.metadata.tables) - set(inspect(conn).get_table_names())
        ):
            return
    with write_transaction(engine) as conn:
        if conn.dialect.name == "postgresql":  # SQLite's BEGIN IMMEDIATE already serialises
            conn.execute(text("select pg_advisory_xact_lock(:key)"), {"key": SCHEMA_LOCK_KEY})
        created = not _has_current_schema(conn)
        Base.metadata.create_all(conn)  # only the missing tables
        if created:
            import importlib.metadata as md

            try:
                made_by = f"orbit-hmi {md.version('orbit-hmi')}"
            except md.PackageNotFoundError:
                made_by = "orbit-hmi"
            conn.execute(
                StoreInfo.__table__.insert(),
                [
                    {"key": "schema_version", "value": str(SCHEMA_VERSION)},
                    {"key": "created_by", "value": made_by},
                    {"key": "created_at", "value": utcnow().isoformat()},
                ],
            )


def _has_current_schema(conn: Connection) -> bool:
    """True for a store of this schema version, False for an empty database; raises for
    a newer/older store or a database holding other tables under our names."""
    url = _safe_url(conn.engine)
    existing = set(inspect(conn).get_table_names())
    if "store_info" not in existing:
        clash = existing & set(Base.metadata.tables)
        if clash:
            raise StoreError(
                f"{url} has tables {sorted(clash)} but no store_info: "
                "not an ORBIT episode store (nothing was changed)"
            )
        return False
    row = conn.execute(
        select(StoreInfo.value).where(StoreInfo.key == "schema_version")
    ).scalar_one_or_none()
    if row is None:
        raise SchemaVersionError(f"{url}: store_info has no schema_version row")
    version = int(row)
    if version > SCHEMA_VERSION:
        raise SchemaVersionError(
            f"{url} has store schema version {version}, newer than this "
            f"code's {SCHEMA_VERSION}; upgrade orbit-hmi to read it (nothing was changed)"
        )
    if version < SCHEMA_VERSION:
        raise SchemaVersionError(
            f"{url} has store schema version {version}, older than this "
            f"code's {SCHEMA_VERSION}, and no migration exists (nothing was changed)"
        )
    return True


def schema_version(engine: Engine) -> int:
    """The version recorded in the store's `store_info` table."""
    with read_transaction(engine) as conn:
        return int(
            conn.execute(
                select(StoreInfo.value).where(StoreInfo.key == "schema_version")
            ).scalar_one()
        )

"""The database engine and its migrations.

SQLite (the default) gets WAL journaling, foreign keys and a busy timeout on every connection. A
PostgreSQL URL (driven by psycopg 3) selects the distributed shape. The schema is owned by the Alembic
migrations in ``migrations/``; Alembic is configured here in code, so no ``alembic.ini`` is needed.
"""

from __future__ import annotations

import json
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url

from app.service.resources import resource_dir

MIGRATIONS_DIR = resource_dir("migrations")


def is_sqlite(url: str) -> bool:
    return make_url(url).get_backend_name() == "sqlite"


def is_postgresql(url: str) -> bool:
    return make_url(url).get_backend_name() == "postgresql"


def normalize_url(url: str) -> str:
    """``postgresql://`` and ``postgres://`` URLs get the psycopg 3 driver; other URLs are kept."""
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix) :]
    return url


def libpq_url(url: str) -> str:
    """The libpq form (``postgresql://...``) of a SQLAlchemy PostgreSQL URL, for psycopg and procrastinate."""
    return make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)


def sqlite_file(url: str) -> Path | None:
    """The database file of a SQLite URL (None for an in-memory database)."""
    database = make_url(url).database
    if not database or database == ":memory:" or database.startswith("file:"):
        return None
    return Path(database).expanduser().resolve()


def _ensure_sqlite_directory(url: str) -> None:
    path = sqlite_file(url)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.close()


def _compact_json(value) -> str:
    return json.dumps(value, separators=(",", ":"))


def make_engine(url: str) -> Engine:
    """An engine for ``url`` that writes JSON columns without spaces; for SQLite, usable from worker threads and
    with the PRAGMAs above."""
    if not is_sqlite(url):
        return create_engine(url, pool_pre_ping=True, json_serializer=_compact_json)
    _ensure_sqlite_directory(url)
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30}, json_serializer=_compact_json)
    event.listen(engine, "connect", _sqlite_pragmas)
    return engine


def alembic_config(url: str) -> Config:
    if not (MIGRATIONS_DIR / "env.py").is_file():
        raise RuntimeError(f"the migrations folder is missing: {MIGRATIONS_DIR}")
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


class DatabaseNotReady(RuntimeError):
    """The schema is missing or older than this version's migrations."""


def upgrade_database(url: str) -> str:
    """Apply every migration to the database at ``url``, and on PostgreSQL create procrastinate's schema
    when it is missing; return the URL."""
    url = normalize_url(url)
    if is_sqlite(url):
        _ensure_sqlite_directory(url)
    command.upgrade(alembic_config(url), "head")
    if is_postgresql(url):
        _apply_queue_schema(url)
    return url


def _apply_queue_schema(url: str) -> None:
    """procrastinate's tables and functions, created once (procrastinate's own SQL, as `procrastinate schema
    --apply` would)."""
    import psycopg
    from procrastinate.schema import SchemaManager

    with psycopg.connect(libpq_url(url), autocommit=True) as connection:
        with connection.transaction():
            connection.execute("SELECT pg_advisory_xact_lock(hashtext('tensor_coord.queue_schema'))")
            if connection.execute("SELECT to_regclass('procrastinate_jobs')").fetchone()[0] is None:
                connection.execute(SchemaManager.get_schema())


def check_schema(url: str) -> None:
    """Raise DatabaseNotReady unless the migrations (and on PostgreSQL procrastinate's schema) are applied."""
    heads = set(ScriptDirectory.from_config(alembic_config(url)).get_heads())
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            current = set(MigrationContext.configure(connection).get_current_heads())
            queue_ready = (
                not is_postgresql(url)
                or connection.execute(text("SELECT to_regclass('procrastinate_jobs') IS NOT NULL")).scalar()
            )
    finally:
        engine.dispose()
    if current != heads or not queue_ready:
        shown = make_url(url).render_as_string(hide_password=True)
        raise DatabaseNotReady(
            f"the database {shown} is not initialised or not up to date: run `tensor-coord db upgrade` first"
        )

"""The Alembic migrations build exactly the schema of the models, and SQLite runs with WAL and foreign keys."""

from __future__ import annotations

from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text
from sqlmodel import SQLModel

from app.service import models  # noqa: F401
from app.service.db import make_engine, upgrade_database

from conftest import sqlite_url


def test_migrated_schema_matches_the_models(database_path):
    url = upgrade_database(sqlite_url(database_path))
    engine = make_engine(url)
    with engine.connect() as connection:
        diffs = compare_metadata(MigrationContext.configure(connection), SQLModel.metadata)
    engine.dispose()
    assert diffs == []


def test_upgrade_twice_is_harmless_and_makes_the_tables(database_path):
    url = sqlite_url(database_path)
    upgrade_database(url)
    upgrade_database(url)
    engine = make_engine(url)
    assert {"jobs", "iterations", "planner_calls", "alembic_version"} <= set(inspect(engine).get_table_names())
    engine.dispose()


def test_sqlite_connections_use_wal_and_foreign_keys(database_path):
    engine = make_engine(sqlite_url(database_path))
    with engine.connect() as connection:
        assert connection.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert connection.execute(text("PRAGMA foreign_keys")).scalar() == 1
    engine.dispose()


def test_the_database_directory_is_created(tmp_path):
    url = sqlite_url(tmp_path / "new" / "dir" / "db.sqlite")
    upgrade_database(url)
    assert (tmp_path / "new" / "dir" / "db.sqlite").is_file()

"""Alembic environment: the target is SQLModel.metadata of app.service.models; the URL comes from the
configuration set by app.service.db (or the service settings when run otherwise)."""

from alembic import context
from sqlmodel import SQLModel

from app.service import models  # noqa: F401  (registers the tables on SQLModel.metadata)
from app.service.db import make_engine
from app.service.settings import Settings

target_metadata = SQLModel.metadata


def ours(name, type_, parent_names) -> bool:
    """Only our tables: on PostgreSQL procrastinate's tables live beside them, owned by procrastinate."""
    return type_ != "table" or name in target_metadata.tables


def database_url() -> str:
    return context.config.get_main_option("sqlalchemy.url") or Settings().database_url


def run_migrations_offline() -> None:
    context.configure(
        url=database_url(), target_metadata=target_metadata, literal_binds=True, render_as_batch=True, include_name=ours
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    engine = make_engine(database_url())
    try:
        with engine.connect() as connection:
            if connection.dialect.name == "sqlite":
                # batch migrations rebuild tables: dropping the old one must not cascade to its children
                connection.exec_driver_sql("PRAGMA foreign_keys=OFF")
                connection.commit()
            context.configure(
                connection=connection, target_metadata=target_metadata, render_as_batch=True, include_name=ours
            )
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()

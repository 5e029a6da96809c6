"""Tensor-Coord web service: FastAPI app, job runner, SQLite or PostgreSQL storage with Alembic migrations.

The names below are imported on first use, so that a light module of the package (``lock``, ``db``,
``settings``) can be used without loading the whole application.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from app.service.api import create_app
    from app.service.db import upgrade_database
    from app.service.server import run_server
    from app.service.settings import Settings

_HOMES = {"Settings": ".settings", "create_app": ".api", "run_server": ".server", "upgrade_database": ".db"}

__all__ = ["Settings", "create_app", "run_server", "upgrade_database"]


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(_HOMES[name], __name__), name)

"""Tensor-Coord web service: FastAPI app, job runner, SQLite storage with Alembic migrations."""

from .api import create_app
from .db import upgrade_database
from .server import run_server
from .settings import Settings

__all__ = ["Settings", "create_app", "run_server", "upgrade_database"]

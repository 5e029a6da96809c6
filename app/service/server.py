"""Running the service with uvicorn. Embedded, the job runner lives in this process and the database's
lock is taken before anything starts; distributed, this process serves the API only."""

from __future__ import annotations

import uvicorn

from app.service.api import create_app
from app.service.db import check_schema
from app.service.lock import DatabaseLock
from app.service.logs import configure_logging
from app.service.settings import Settings


def run_server(
    host: str | None = None,
    port: int | None = None,
    settings: Settings | None = None,
    database_lock: DatabaseLock | None = None,
) -> None:
    """Serve on ``host:port`` (default: the settings', 127.0.0.1:8000) until interrupted. Embedded, the
    database's lock is taken first (``database_lock``: already taken by the caller)."""
    settings = settings or Settings()
    configure_logging(settings.log_level, settings.log_format)
    if settings.distributed:
        check_schema(settings.database_url)
    elif database_lock is None:
        database_lock = DatabaseLock.for_url(settings.database_url)
        if database_lock is not None:
            database_lock.acquire()
    app = create_app(settings)
    app.state.database_lock = database_lock
    uvicorn.run(
        app,
        host=host or settings.host,
        port=port or settings.port,
        log_level=settings.log_level,
        log_config=None,  # the handler configure_logging installed
        access_log=False,  # the request middleware logs each request, with its request id
        timeout_graceful_shutdown=15,
    )

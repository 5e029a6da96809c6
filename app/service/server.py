"""Running the service with uvicorn (one process: the job runner lives in it)."""

from __future__ import annotations

import uvicorn

from .api import create_app
from .logs import configure_logging
from .settings import Settings


def run_server(host: str | None = None, port: int | None = None, settings: Settings | None = None) -> None:
    """Serve on ``host:port`` (default: the settings', 127.0.0.1:8000) until interrupted."""
    settings = settings or Settings()
    configure_logging(settings.log_level, settings.log_format)
    uvicorn.run(
        create_app(settings),
        host=host or settings.host,
        port=port or settings.port,
        log_level=settings.log_level,
        log_config=None,  # the handler configure_logging installed
        access_log=False,  # the request middleware logs each request, with its request id
        timeout_graceful_shutdown=15,
    )

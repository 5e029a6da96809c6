"""The FastAPI application factory: settings, lifespan (database, migrations, job runner), middleware,
error handlers and the routers."""

from __future__ import annotations

import asyncio
import logging
import shutil
from contextlib import AsyncExitStack, asynccontextmanager
from typing import TYPE_CHECKING

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.middleware.gzip import GZipMiddleware
from fastapi.openapi.utils import get_openapi

from app.core.mapf.repair import warm_up
from app.llm.budget import make_budget_directory
from app.llm.profiles import load_profiles, read_environment
from app.service.compute import AnalysisPool, FigurePool
from app.service.db import check_schema, libpq_url, make_engine, upgrade_database
from app.service.deps import Services
from app.service.errors import ErrorResponse, install_error_handlers
from app.service.events import JobEvents, PostgresJobEvents
from app.service.lock import DatabaseLock
from app.service.metrics import Metrics
from app.service.middleware import ApiKeyMiddleware, BodySizeLimitMiddleware, RequestContextMiddleware, is_public_path
from app.service.repository import Repository
from app.service.routes import analyze, dashboard, experiments, health, instances, jobs, llm, presets, solve
from app.service.routes import metrics as metrics_route
from app.service.routes.health import package_version
from app.service.runner import JobRunner
from app.service.settings import Settings
from app.service.webhooks import WebhookDispatcher

if TYPE_CHECKING:
    from app.service.queue import QueueClient

log = logging.getLogger("tensor_coord.api")

DESCRIPTION = """\
Coordinate the plans of many agents. `POST /solve` plans, analyses and refines a multi-agent problem in
the background until the joint plan is conflict-free (ground truth: the exact simulator), and
`POST /analyze` scores a joint plan you already have (CC, the CP rank R*, conflicts, Tucker factors).

Every error body is `{"detail": [{"loc": [...], "msg": "...", "type": "..."}]}`, `loc` naming the field.
"""

COMMON_RESPONSES = {
    400: {"model": ErrorResponse, "description": "the request cannot be read (a bad Content-Length header)"},
    401: {"model": ErrorResponse, "description": "an API key is configured and the request lacks it"},
    413: {"model": ErrorResponse, "description": "the request body is over the limit"},
    422: {"model": ErrorResponse, "description": "a parameter or body field is invalid (named in loc)"},
}


@asynccontextmanager
async def lifespan(app: FastAPI):
    """Embedded: hold the database's lock, migrate, run jobs in child processes. Distributed: check the
    schema (`tensor-coord db upgrade` migrates), queue jobs for the workers, listen for their changes."""
    settings: Settings = app.state.settings
    async with AsyncExitStack() as stack:
        if settings.distributed:
            await asyncio.to_thread(check_schema, settings.database_url)
        else:
            held = app.state.database_lock
            lock = held or DatabaseLock.for_url(settings.database_url)
            if lock is not None:
                if held is None:
                    lock.acquire()
                stack.callback(lock.release)
            await asyncio.to_thread(upgrade_database, settings.database_url)
        engine = make_engine(settings.database_url)
        stack.callback(engine.dispose)
        repository = Repository(engine)
        budget_directory = make_budget_directory()
        stack.callback(shutil.rmtree, budget_directory, ignore_errors=True)
        read_environment(budget_directory)  # a malformed LLM variable stops the start, naming it
        load_profiles()  # as does a bad profiles file, naming the file, the profile and the field
        events, runner = _jobs_machinery(settings, repository, budget_directory)
        metrics = Metrics(repository)
        analysis = AnalysisPool(
            settings.analysis_workers,
            settings.analysis_timeout,
            observe=lambda seconds, outcome: metrics.analysis_duration.labels(outcome).observe(seconds),
        )
        figure_pool = FigurePool(settings.analysis_workers, settings.analysis_timeout)
        analysis.warm_up()
        figure_pool.warm_up()
        # the compiled searches into their disk cache (seconds the first time), so the jobs' processes load them
        warming = asyncio.create_task(asyncio.to_thread(warm_up))
        stack.push_async_callback(lambda: warming)
        services = app.state.services = Services(settings, repository, events, runner, analysis, figure_pool, metrics)
        stack.callback(services.close)
        await events.start()
        stack.push_async_callback(events.stop)
        webhooks = WebhookDispatcher(repository, settings)
        await runner.start()
        stack.push_async_callback(runner.stop)
        webhooks.start()
        stack.push_async_callback(webhooks.stop)
        yield


def _jobs_machinery(
    settings: Settings, repository: Repository, budget_directory: str
) -> tuple[JobEvents, JobRunner | QueueClient]:
    if settings.distributed:
        from app.service.queue import QueueClient

        return PostgresJobEvents(libpq_url(settings.database_url)), QueueClient(settings, repository)
    events = JobEvents()
    runner = JobRunner(
        repository,
        events,
        database_url=settings.database_url,
        max_concurrent_jobs=settings.max_concurrent_jobs,
        max_attempts=settings.max_job_attempts,
        llm_budget_directory=budget_directory,
    )
    return events, runner


def _include_routers(app: FastAPI) -> None:
    for module in (solve, jobs, analyze, presets, instances, llm, experiments):
        app.include_router(module.router, responses=COMMON_RESPONSES)
    app.include_router(health.router)
    app.include_router(metrics_route.router)
    app.include_router(dashboard.router)
    app.mount("/static", dashboard.StaticDirectory(directory=dashboard.STATIC_DIR), name="static")


def _add_middleware(app: FastAPI, settings: Settings) -> None:
    # Added innermost first: CORS runs before the key check, so preflight requests are answered.
    app.add_middleware(BodySizeLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    # Figures, jobs and the Plotly.js bundles shrink 4-10x; the event stream is left alone (its content type
    # is excluded), level 6 costs a few milliseconds for a 300 kB figure where 9 costs several times that.
    app.add_middleware(GZipMiddleware, minimum_size=1000, compresslevel=6)
    if settings.api_key is not None:
        app.add_middleware(ApiKeyMiddleware, api_key=settings.api_key.get_secret_value())
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type", "Idempotency-Key", "Last-Event-ID"],
            expose_headers=["Location", "X-Request-ID"],
        )
    app.add_middleware(RequestContextMiddleware)  # outermost: every answer, a 401 or 413 too, gets its request id


def _openapi(app: FastAPI, bearer: bool):
    """The generated schema with two fixes: error responses are JSON on every operation (also on the
    event stream), and with an API key a bearer security scheme on every protected operation."""

    def openapi() -> dict:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        for path, operations in schema["paths"].items():
            for operation in operations.values():
                for status, response in operation.get("responses", {}).items():
                    content = response.get("content", {})
                    if status[0] in "45" and "application/json" not in content and content:
                        response["content"] = {"application/json": next(iter(content.values()))}
                if bearer and not is_public_path(path):
                    operation["security"] = [{"bearer": []}]
        if bearer:
            schema.setdefault("components", {})["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
        app.openapi_schema = schema
        return schema

    return openapi


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new application; nothing is opened until its lifespan starts."""
    settings = settings or Settings()
    app = FastAPI(
        title="Tensor-Coord",
        version=package_version(),
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.database_lock = None  # run_server takes it before starting, to refuse with one clear line
    install_error_handlers(app)
    _add_middleware(app, settings)
    _include_routers(app)
    app.openapi = _openapi(app, bearer=settings.api_key is not None)
    return app

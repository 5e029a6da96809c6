"""Liveness, the database and the job queue; and the version."""

from __future__ import annotations

import asyncio
from importlib.metadata import PackageNotFoundError, version
from typing import Literal

from fastapi import APIRouter, Request, Response
from pydantic import BaseModel, Field

router = APIRouter(tags=["health"])

CHECK_TIMEOUT_SECONDS = 5.0


class QueueHealth(BaseModel):
    workers: int = Field(description="workers that sent a heartbeat within TENSORCOORD_JOB_RETRY_AFTER seconds")
    jobs_waiting: int
    jobs_running: int


class Health(BaseModel):
    status: str = Field(description="ok, or unavailable when the database does not answer (HTTP 503)")
    shape: Literal["embedded", "distributed"]
    database: str = Field(description="ok, or why the database check failed")
    jobs_running: int | None = Field(description="solves running (over every worker when distributed)")
    jobs_waiting: int | None
    queue: QueueHealth | None = Field(default=None, description="distributed only: procrastinate's queue")


class Version(BaseModel):
    name: str
    version: str


def package_version() -> str:
    try:
        return version("tensor-coord")
    except PackageNotFoundError:
        return "0.0.0+unknown"


async def _checked(awaitable):
    """(result, None), or (None, why it failed) when it raised or took over CHECK_TIMEOUT_SECONDS."""
    try:
        return await asyncio.wait_for(awaitable, CHECK_TIMEOUT_SECONDS), None
    except TimeoutError:
        return None, f"no answer within {CHECK_TIMEOUT_SECONDS:g} s"
    except Exception as exc:  # whatever the driver raises: the service cannot work without its database
        return None, f"{type(exc).__name__}: {exc}"


@router.get(
    "/health",
    operation_id="health",
    response_model=Health,
    summary="Liveness, the database and the job queue (no API key needed)",
    responses={503: {"model": Health, "description": "the database does not answer"}},
)
async def health(request: Request, response: Response) -> Health:
    services = request.app.state.services
    shape = "distributed" if services.settings.distributed else "embedded"
    _, problem = await _checked(services.ping_database())  # on its own thread: never behind the requests
    counts, problem = (None, problem) if problem else await _checked(services.runner.status())
    if problem:
        response.status_code = 503
        return Health(status="unavailable", shape=shape, database=problem, jobs_running=None, jobs_waiting=None)
    return Health(status="ok", shape=shape, database="ok", **counts)


@router.get("/version", operation_id="get_version", response_model=Version)
async def service_version() -> Version:
    return Version(name="tensor-coord", version=package_version())

"""Liveness and version."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

import asyncio

from fastapi import APIRouter, Request, Response
from pydantic import BaseModel, Field

router = APIRouter(tags=["health"])


DATABASE_TIMEOUT_SECONDS = 5.0


class Health(BaseModel):
    status: str = Field(description="ok, or unavailable when the database does not answer (HTTP 503)")
    database: str = Field(description="ok, or why the database check failed")
    jobs_running: int
    jobs_waiting: int


class Version(BaseModel):
    name: str
    version: str


def package_version() -> str:
    try:
        return version("tensor-coord")
    except PackageNotFoundError:
        return "0.0.0+unknown"


@router.get("/health", response_model=Health, summary="Liveness and the database (no API key needed)",
            responses={503: {"model": Health, "description": "the database does not answer"}})
async def health(request: Request, response: Response) -> Health:
    services = request.app.state.services
    try:
        await asyncio.wait_for(services.ping_database(), DATABASE_TIMEOUT_SECONDS)
        database = "ok"
    except TimeoutError:
        database = f"no answer within {DATABASE_TIMEOUT_SECONDS:g} s"
    except Exception as exc:  # whatever the driver raises: the service cannot work without its database
        database = f"{type(exc).__name__}: {exc}"
    if database != "ok":
        response.status_code = 503
    runner = services.runner
    return Health(status="ok" if database == "ok" else "unavailable", database=database,
                  jobs_running=runner.running, jobs_waiting=runner.waiting)


@router.get("/version", response_model=Version)
async def service_version() -> Version:
    return Version(name="tensor-coord", version=package_version())

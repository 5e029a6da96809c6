"""Liveness and version."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from fastapi import APIRouter, Request
from pydantic import BaseModel

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str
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


@router.get("/health", response_model=Health, summary="Liveness (no API key needed)")
async def health(request: Request) -> Health:
    runner = request.app.state.services.runner
    return Health(status="ok", jobs_running=runner.running, jobs_waiting=runner.waiting)


@router.get("/version", response_model=Version)
async def service_version() -> Version:
    return Version(name="tensor-coord", version=package_version())

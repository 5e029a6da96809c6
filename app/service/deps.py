"""What a route can ask for: the service's parts, built once per app by the lifespan."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

from fastapi import Depends, Path, Request

from app.service.compute import AnalysisPool, FigurePool
from app.service.errors import not_found
from app.service.events import JobEvents
from app.service.metrics import Metrics
from app.service.models import Job
from app.service.repository import Repository
from app.service.runner import JobRunner

if TYPE_CHECKING:
    from app.service.queue import QueueClient
from app.service.settings import Settings

T = TypeVar("T")


@dataclass
class Services:
    settings: Settings
    repository: Repository
    events: JobEvents
    runner: JobRunner | QueueClient  # the embedded runner, or the distributed queue: the same methods
    analysis: AnalysisPool
    figures: FigurePool
    metrics: Metrics
    # the health check's own thread: it must not wait behind the requests' database work
    _health_thread: ThreadPoolExecutor = field(
        default_factory=lambda: ThreadPoolExecutor(max_workers=1, thread_name_prefix="health")
    )

    async def db(self, method: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Run a repository method in a worker thread."""
        return await asyncio.to_thread(method, *args, **kwargs)

    async def ping_database(self) -> None:
        await asyncio.get_running_loop().run_in_executor(self._health_thread, self.repository.ping)

    def close(self) -> None:
        self.analysis.close()
        self.figures.close()
        self._health_thread.shutdown(wait=False)


def get_services(request: Request) -> Services:
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]

JobId = Annotated[str, Path(description="the job id returned by POST /solve", max_length=64)]


async def existing_job(job_id: JobId, services: ServicesDep) -> Job:
    job = await services.db(services.repository.get_job, job_id)
    if job is None:
        raise not_found(["path", "job_id"], f"no job with id '{job_id}'")
    return job


JobDep = Annotated[Job, Depends(existing_job)]

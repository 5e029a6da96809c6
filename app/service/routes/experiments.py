"""POST /experiments: a grid of solves (presets or instances x seeds x methods x profiles), one job each;
GET /experiments/{id}: its progress and the table per (problem, method, profile) over the seeds, and
GET /experiments/{id}.csv: one row per job."""

from __future__ import annotations

import asyncio
import csv
import io
import itertools
import logging
import statistics
import uuid
from typing import Annotated

from fastapi import APIRouter, Header, Path, Response
from sqlalchemy.exc import IntegrityError

from app.api_models import (
    ExperimentCell,
    ExperimentProgress,
    ExperimentPublic,
    ExperimentRequest,
    SolveRequest,
)
from app.core.domain import DomainError
from app.core.models import total_cost
from app.service.deps import ServicesDep
from app.service.errors import ApiError, ErrorResponse, conflict, not_found
from app.service.models import Experiment, Job, JobStatus
from app.service.routes.solve import build_job, request_hash, with_spending_caps

router = APIRouter(prefix="/experiments", tags=["experiments"])
log = logging.getLogger("tensor_coord.api")

ExperimentId = Annotated[str, Path(min_length=1, max_length=32, pattern=r"^[0-9a-f]+$")]
IdempotencyKey = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        min_length=1,
        max_length=200,
        description="retry-safe submission: the same key and body give the same experiment (200); "
        "the same key with another body is refused (409)",
    ),
]
FINISHED = (JobStatus.succeeded.value, JobStatus.failed.value, JobStatus.cancelled.value)
CSV_COLUMNS = (
    "job_id",
    "problem",
    "seed",
    "method",
    "profile",
    "status",
    "success",
    "iterations",
    "conflicts_per_iteration",
    "final_conflicts",
    "prompt_tokens",
    "completion_tokens",
    "cost_usd",
    "wall_seconds",
)


def build_jobs(body: ExperimentRequest, experiment_id: str, services) -> list[Job]:
    """One queued job per combination, each validated as POST /solve would (CPU work: call in a thread)."""
    sources = [("preset", name) for name in body.presets] or [("instance", item) for item in body.instances]
    jobs = []
    for (kind, source), seed, method, profile in itertools.product(
        sources, body.seeds, body.methods, body.profiles or [None]
    ):
        config = {"repair": "none", **body.config, "method": method, "seed": seed}
        if profile is not None:
            config["llm"] = {**(body.config.get("llm") or {}), "profile": profile}
        try:
            request = SolveRequest.model_validate(
                {"preset": source, "seed": seed, "config": config}
                if kind == "preset"
                else {"instance": source, "config": config}
            )
        except ValueError as exc:  # a pydantic ValidationError: the first problem, at its field
            error = exc.errors()[0]
            raise DomainError(".".join(str(p) for p in error["loc"]), error["msg"]) from None
        with_spending_caps(request.config, services.settings)
        job = build_job(
            request,
            None,
            request_hash(request),
            distributed=services.settings.distributed,
            limits=services.settings.limits,
        )
        job.experiment_id = experiment_id
        jobs.append(job)
    return jobs


@router.post(
    "",
    operation_id="create_experiment",
    status_code=202,
    response_model=ExperimentPublic,
    summary="Start a grid of solves",
    responses={
        200: {"model": ExperimentPublic, "description": "a replay: this Idempotency-Key and body made it before"},
        409: {"model": ErrorResponse, "description": "the Idempotency-Key was used with another body"},
        503: {"model": ErrorResponse, "description": "the job queue cannot be reached"},
    },
)
async def create_experiment(
    services: ServicesDep, body: ExperimentRequest, response: Response, idempotency_key: IdempotencyKey = None
) -> ExperimentPublic:
    """Queue one job per (preset or instance, seed, method, profile) with `config` (repair `none` unless it
    says otherwise, so the methods are compared on what the loop itself does) and answer at once (202, with
    `Location`). With an `Idempotency-Key`, a repeat of the request gives the same experiment (200)."""
    repo = services.repository
    digest = request_hash(body)
    if idempotency_key is not None:
        existing = await services.db(repo.experiment_by_idempotency_key, idempotency_key)
        if existing is not None:
            return await _replay(services, existing, digest, response)
    experiment = Experiment(
        id=uuid.uuid4().hex, request=body.model_dump(mode="json"), idempotency_key=idempotency_key, request_hash=digest
    )
    jobs = await asyncio.to_thread(build_jobs, body, experiment.id, services)
    try:
        await services.db(repo.add_experiment, experiment, jobs)
    except IntegrityError:  # the same key arrived twice at once: the other request made the experiment
        existing = await services.db(repo.experiment_by_idempotency_key, idempotency_key)
        if existing is None:
            raise
        return await _replay(services, existing, digest, response)
    try:
        for job in jobs:
            await services.runner.submit(job.id)
    except Exception:  # leave no experiment behind whose jobs nothing will run: a retry makes it again
        log.exception("experiment %s could not be queued whole", experiment.id)
        await services.db(repo.delete_experiment, experiment.id)
        raise ApiError(503, [], "the job queue cannot be reached; retry later", "unavailable") from None
    response.headers["Location"] = f"/experiments/{experiment.id}"
    return await experiment_document(services, experiment.id)


async def _replay(services, experiment: Experiment, digest: str, response: Response) -> ExperimentPublic:
    if experiment.request_hash != digest:
        raise conflict(["header", "Idempotency-Key"], "this key was used with another request body")
    response.status_code = 200
    response.headers["Location"] = f"/experiments/{experiment.id}"
    return await experiment_document(services, experiment.id)


async def _read(services, experiment_id: str):
    found = await services.db(services.repository.experiment, experiment_id)
    if found is None:
        raise not_found(["path", "experiment_id"], f"no experiment {experiment_id}")
    return found


def _problem(job: Job) -> str:
    return job.preset if job.preset is not None else job.instance_name


def _profile(job: Job) -> str | None:
    return (job.config.get("llm") or {}).get("profile")


def _wall_seconds(job: Job) -> float | None:
    if job.started_at is None or job.finished_at is None:
        return None
    return (job.finished_at - job.started_at).total_seconds()


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.fmean(values) if values else None


def cell(jobs: list[Job], conflicts: dict[str, list[int]]) -> ExperimentCell:
    done = [job for job in jobs if job.status in FINISHED]
    solved = [job for job in done if job.status == JobStatus.succeeded.value]
    runs = [conflicts[job.id] for job in done]
    longest = max((len(r) for r in runs), default=0)
    return ExperimentCell(
        problem=_problem(jobs[0]),
        method=jobs[0].config.get("method", "tensor_coord"),
        profile=_profile(jobs[0]),
        jobs=len(jobs),
        finished=len(done),
        success_rate=(sum(bool(job.success) for job in solved) / len(done)) if done else None,
        mean_iterations=_mean(job.iterations_done for job in done),
        conflicts_per_iteration=[_mean(r[k] for r in runs if k < len(r)) for k in range(longest)],
        prompt_tokens=sum(job.prompt_tokens for job in jobs),
        completion_tokens=sum(job.completion_tokens for job in jobs),
        cost_usd=total_cost(job.cost_usd for job in jobs),
        wall_seconds=_mean(_wall_seconds(job) for job in done),
    )


async def experiment_document(services, experiment_id: str) -> ExperimentPublic:
    experiment, jobs, conflicts = await _read(services, experiment_id)
    groups: dict[tuple, list[Job]] = {}
    for job in jobs:
        groups.setdefault((_problem(job), job.config.get("method"), _profile(job)), []).append(job)
    return ExperimentPublic(
        id=experiment.id,
        created_at=experiment.created_at,
        progress=ExperimentProgress(jobs=len(jobs), finished=sum(job.status in FINISHED for job in jobs)),
        cells=[cell(group, conflicts) for group in groups.values()],
        job_ids=[job.id for job in jobs],
        links={
            "self": f"/experiments/{experiment.id}",
            "csv": f"/experiments/{experiment.id}.csv",
            "dashboard": f"/dashboard/experiments/{experiment.id}",
        },
    )


@router.get(
    "/{experiment_id}.csv",
    operation_id="get_experiment_csv",
    summary="One row per job of an experiment, as CSV",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}}, 404: {"model": ErrorResponse, "description": "no such experiment"}},
)
async def experiment_csv(services: ServicesDep, experiment_id: ExperimentId) -> Response:
    _, jobs, conflicts = await _read(services, experiment_id)
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(CSV_COLUMNS)
    for job in jobs:
        writer.writerow(
            [
                job.id,
                _problem(job),
                job.config.get("seed"),
                job.config.get("method"),
                _profile(job) or "",
                job.status,
                "" if job.success is None else job.success,
                job.iterations_done,
                ";".join(str(n) for n in conflicts[job.id]),
                "" if job.conflicts is None else job.conflicts,
                job.prompt_tokens,
                job.completion_tokens,
                "" if job.cost_usd is None else f"{job.cost_usd:.8f}",
                "" if _wall_seconds(job) is None else f"{_wall_seconds(job):.3f}",
            ]
        )
    return Response(out.getvalue(), media_type="text/csv; charset=utf-8")


@router.get(
    "/{experiment_id}",
    operation_id="get_experiment",
    response_model=ExperimentPublic,
    summary="An experiment's progress and its table per cell",
    responses={404: {"model": ErrorResponse, "description": "no such experiment"}},
)
async def get_experiment(services: ServicesDep, experiment_id: ExperimentId) -> ExperimentPublic:
    return await experiment_document(services, experiment_id)

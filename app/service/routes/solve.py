"""POST /solve: validate the problem, store a queued job, hand it to the runner, answer at once."""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import uuid
from typing import Annotated

from fastapi import APIRouter, Body, Header, Response
from pydantic import BaseModel
from sqlalchemy.exc import IntegrityError

from app.api_models import JobStatus, SolveAccepted, SolveRequest
from app.core.domain import ACTIONS, DEFAULT_LIMITS, DomainError, Instance, Limits, parse_instance
from app.core.instances import preset
from app.core.models import tucker_rank_problem
from app.llm.profiles import ProfileError, check_solve_profile, read_environment, select_profile
from app.llm.settings import resolve
from app.service.deps import ServicesDep
from app.service.errors import ApiError, ErrorResponse, conflict
from app.service.models import Job, job_links
from app.service.schemas import SOLVE_EXAMPLES
from app.service.webhooks import check_callback_url

router = APIRouter(tags=["solve"])
log = logging.getLogger("tensor_coord.api")

QUEUE_FULL_RETRY_AFTER_SECONDS = 2

IdempotencyKey = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        min_length=1,
        max_length=200,
        description="retry-safe submission: the same key and body give the same job (200); "
        "the same key with another body is refused (409)",
    ),
]


def request_hash(body: BaseModel) -> str:
    canonical = json.dumps(body.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def accepted(job: Job, response: Response) -> SolveAccepted:
    response.headers["Location"] = f"/jobs/{job.id}"
    return SolveAccepted(job_id=job.id, status=JobStatus(job.status), links=job_links(job.id))


def replay(job: Job, digest: str, response: Response) -> SolveAccepted:
    if job.request_hash != digest:
        raise conflict(["header", "Idempotency-Key"], "this key was used with another request body")
    response.status_code = 200
    return accepted(job, response)


def check_tucker_ranks(ranks: tuple[int, int, int] | None, instance: Instance) -> None:
    problem = tucker_rank_problem(ranks, (len(instance.agents), instance.horizon, len(ACTIONS)))
    if problem:
        raise DomainError("config.tucker_ranks", problem)


def check_planner_settings(config, *, distributed: bool) -> None:
    """An LLM planner needs a known profile and a model, from the request, the profile or the server's
    environment: refuse early, not later. A named profile decides the planner's kind (``config.planner`` is
    set to it).

    Distributed without a profiles file, the workers' environment holds the LLM settings, which the API cannot
    see: a worker without a model fails the job with that message instead."""
    try:
        config.planner = check_solve_profile(config.planner, config.llm.profile)
    except KeyError as exc:
        raise DomainError("config.llm.profile", exc.args[0]) from None
    except ProfileError as exc:
        raise DomainError("config.llm.profile", str(exc)) from None
    except ValueError as exc:
        raise DomainError("config.planner", str(exc)) from None
    if config.planner == "builtin":
        return
    try:
        selection = select_profile(config.llm.profile, read_environment())
        if distributed and not selection.from_file:
            return
        resolved = resolve(config.planner, config.llm, selection.environment)
    except KeyError as exc:
        raise DomainError("config.llm.profile", exc.args[0]) from None
    except ProfileError as exc:
        raise DomainError("config.llm.profile", str(exc)) from None
    except ValueError as exc:
        raise DomainError("config.llm", str(exc)) from None
    if not resolved.model:
        raise DomainError(
            "config.llm.model",
            f"the {config.planner} planner needs a model: set config.llm.model "
            "or TENSORCOORD_LLM_MODEL in the service's environment",
        )


def with_spending_caps(config, settings) -> None:
    """The server's default caps (TENSORCOORD_LLM_MAX_TOTAL_TOKENS, _MAX_COST_USD) where the solve sets none,
    written into the job's config so that whichever worker runs it holds to them."""
    llm = config.llm
    if llm.max_total_tokens is None:
        llm.max_total_tokens = settings.llm_max_total_tokens
    if llm.max_cost_usd is None:
        llm.max_cost_usd = settings.llm_max_cost_usd


def build_job(
    body: SolveRequest, key: str | None, digest: str, *, distributed: bool, limits: Limits = DEFAULT_LIMITS
) -> Job:
    """Validate the problem into a new queued job (CPU work for big instances: call in a thread)."""
    if body.preset is not None:
        instance = preset(body.preset, body.seed)
    else:
        instance = parse_instance(body.instance, "instance", limits)
    check_tucker_ranks(body.config.tucker_ranks, instance)
    check_planner_settings(body.config, distributed=distributed)
    return Job(
        id=uuid.uuid4().hex,
        source="preset" if body.preset is not None else "instance",
        preset=body.preset,
        preset_seed=body.seed,
        instance_name=instance.name,
        n_agents=len(instance.agents),
        max_iterations=body.config.max_iterations,
        instance=instance.to_json(),
        config=body.config.model_dump(mode="json"),
        idempotency_key=key,
        request_hash=digest,
        callback_url=None if body.callback_url is None else str(body.callback_url),
        callback_secret=body.callback_secret,
    )


@router.post(
    "/solve",
    operation_id="solve",
    status_code=202,
    response_model=SolveAccepted,
    summary="Start a solve in the background",
    responses={
        200: {"model": SolveAccepted, "description": "a replay: this Idempotency-Key and body made this job before"},
        409: {"model": ErrorResponse, "description": "the Idempotency-Key was used with another body"},
        429: {"model": ErrorResponse, "description": "too many jobs are waiting (see the Retry-After header)"},
        503: {"model": ErrorResponse, "description": "the database or the job queue cannot be reached"},
    },
)
async def create_solve(
    services: ServicesDep,
    response: Response,
    body: Annotated[SolveRequest, Body(openapi_examples=SOLVE_EXAMPLES)],
    idempotency_key: IdempotencyKey = None,
) -> SolveAccepted:
    """Queue a solve of an instance (or a preset) and return its job id at once (202, with `Location`).

    Follow it with `GET /jobs/{id}`, `GET /jobs/{id}/events` (server-sent events) or
    `GET /jobs/{id}/iterations`.
    """
    if body.preset is not None and body.seed is None:
        body.seed = 0
    with_spending_caps(body.config, services.settings)
    repo = services.repository
    digest = request_hash(body)
    if idempotency_key is not None:
        existing = await services.db(repo.job_by_idempotency_key, idempotency_key)
        if existing is not None:
            return replay(existing, digest, response)
    job = await asyncio.to_thread(
        build_job,
        body,
        idempotency_key,
        digest,
        distributed=services.settings.distributed,
        limits=services.settings.limits,
    )
    await check_callback_url(job.callback_url, services.settings)
    if await services.db(repo.count_queued) >= services.settings.max_queued_jobs:
        msg = f"{services.settings.max_queued_jobs} jobs are already waiting; retry later"
        raise ApiError(429, [], msg, "rate_limited", headers={"Retry-After": str(QUEUE_FULL_RETRY_AFTER_SECONDS)})
    try:
        await services.db(repo.add_job, job)
    except IntegrityError:  # the same key arrived twice at once: the other request made the job
        existing = await services.db(repo.job_by_idempotency_key, idempotency_key)
        if existing is None:
            raise
        return replay(existing, digest, response)
    try:
        await services.runner.submit(job.id)
    except Exception:  # the queue is out of reach: leave no job behind that nothing will run
        log.exception("job %s could not be queued", job.id)
        await services.db(repo.delete_job, job.id)
        raise ApiError(503, [], "the job queue cannot be reached; retry later", "unavailable") from None
    return accepted(job, response)

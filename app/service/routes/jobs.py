"""Jobs: list, read, iterations, cancel, delete, and progress as server-sent events."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterable
from typing import Annotated, Literal

from fastapi import APIRouter, Header, Path, Query, Response
from fastapi.responses import PlainTextResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent

from app.api_models import (
    ConstraintList,
    ConstraintsPublic,
    DeliveriesPublic,
    Detail,
    IterationPublic,
    IterationsPublic,
    JobPublic,
    JobsPublic,
    JobStatus,
    PlannerCallsPublic,
    PlansPublic,
)
from app.core.domain import parse_instance
from app.core.lacam_result import lacam_result
from app.core.models import IterationRecord
from app.core.plan_text import encode_plans
from app.core.simulate import simulate
from app.service.deps import JobDep, ServicesDep
from app.service.errors import ErrorResponse, conflict, not_found
from app.service.models import delivery_public, job_public, job_summary_public

router = APIRouter(prefix="/jobs", tags=["jobs"])

NOT_FOUND = {404: {"model": ErrorResponse, "description": "no such job"}}


@router.get("", operation_id="list_jobs", response_model=JobsPublic, summary="List jobs, newest first")
async def list_jobs(
    services: ServicesDep,
    status: Annotated[JobStatus | None, Query(description="only jobs with this status")] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
) -> JobsPublic:
    jobs, count = await services.db(
        services.repository.list_jobs, status=status.value if status else None, limit=limit, offset=offset
    )
    return JobsPublic(data=[job_summary_public(job) for job in jobs], count=count)


@router.get(
    "/{job_id}", operation_id="get_job", response_model=JobPublic, responses=NOT_FOUND, summary="One job in full"
)
async def get_job(job: JobDep, services: ServicesDep) -> JobPublic:
    """Status (queued, running, succeeded, failed, cancelled), progress, the summary of the result
    (converged, iterations, conflicts, CC, repaired, ...), where the analysis of the final plans is
    (``analysis_status``), the final plans and any error. Above ``TENSORCOORD_COMPACT_PLANS_ABOVE`` actions in
    all, the plans are run-length strings (``plans_form`` "rle"); ``links.plans`` gives every form."""
    return job_public(job, services.settings.compact_plans_above)


@router.get(
    "/{job_id}/plans",
    response_model=PlansPublic,
    responses={
        **NOT_FOUND,
        200: {"content": {"text/plain": {}}, "description": "format=lacam: lacam3's result.txt"},
        409: {"model": ErrorResponse, "description": "format=lacam for an instance with pickups"},
    },
    summary="The final plans: action lists, run-length strings, paths or lacam3's result.txt solution",
)
async def get_plans(
    job: JobDep,
    format: Annotated[
        Literal["actions", "rle", "paths", "lacam"],
        Query(description="actions, rle (docs/plans.md), paths (cells [x, y] at t = 0..T) or lacam (text)"),
    ] = "actions",
    offset: Annotated[int, Query(ge=0, le=10**6, description="the first agent, in agent order")] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000, description="agents at most (not for lacam)")] = 10_000,
) -> PlansPublic | Response:
    """The final plans of a finished job. ``lacam`` is the whole joint plan as lacam3 writes its ``result.txt``
    (MovingAI coordinates: y counted from the top row), what Kei18's mapf-visualizer reads; instances with pickups
    have no such form (409)."""
    if job.final_plans is None:
        raise not_found(["path", "job_id"], f"job '{job.id}' has no final plans (it is {job.status})")
    if format == "lacam":
        instance = await asyncio.to_thread(parse_instance, job.instance, limits=None)
        with_pickups = next((a.id for a in instance.agents if a.pickups), None)
        if with_pickups is not None:
            raise conflict(["query", "format"], f"lacam3's format has no pickups, and agent '{with_pickups}' has some")
        text = await asyncio.to_thread(lacam_result, instance, job.final_plans)
        return PlainTextResponse(text, headers={"Content-Disposition": f'attachment; filename="{job.id}-result.txt"'})
    return await asyncio.to_thread(_plans_public, job.instance, job.final_plans, format, offset, limit)


def _plans_public(instance: dict, final_plans: dict, format: str, offset: int, limit: int) -> PlansPublic:
    """Agents offset..offset+limit of the final plans in ``format`` (CPU work: in a worker thread)."""
    ids = [a["id"] for a in instance["agents"]]
    plans = {aid: final_plans[aid] for aid in ids[offset : offset + limit]}
    if format == "rle":
        plans = encode_plans(plans)
    elif format == "paths":
        parsed = parse_instance(instance)
        alone = parsed.model_copy(update={"agents": tuple(parsed.agent(aid) for aid in plans)})
        positions = simulate(alone, plans).positions.tolist()  # an agent's cells depend on its own plan only
        plans = {aid: [tuple(cell) for cell in rows] for aid, rows in zip(plans, positions, strict=True)}
    return PlansPublic(format=format, plans=plans, count=len(ids), offset=offset)


@router.get(
    "/{job_id}/iterations", operation_id="list_iterations", response_model=IterationsPublic, responses=NOT_FOUND
)
async def list_iterations(job: JobDep, services: ServicesDep) -> IterationsPublic:
    """A summary line per committed iteration; each links to the full record."""
    summaries = await services.db(services.repository.list_iterations, job.id)
    return IterationsPublic(data=summaries, count=len(summaries))


IterationNumber = Annotated[int, Path(ge=1, le=10_000, description="iteration, from 1")]
NO_ITERATION = {404: {"model": ErrorResponse, "description": "no such job or iteration"}}


def _no_iteration(job, k: int):
    return not_found(["path", "k"], f"job '{job.id}' has no iteration {k} (it has {job.iterations_done})")


@router.get(
    "/{job_id}/iterations/{k}",
    operation_id="get_iteration",
    response_model=IterationPublic | IterationRecord,
    responses=NO_ITERATION,
)
async def get_iteration(
    job: JobDep,
    services: ServicesDep,
    k: IterationNumber,
    detail: Annotated[
        Detail,
        Query(
            description="`full` adds the constraint lists (reserved paths and texts), "
            "the planner calls' prompts and answers and the CP factors"
        ),
    ] = "default",
) -> Response:
    """Everything iteration k recorded: plans, positions, exact and residual conflicts, the analysis (CC,
    rank curve, rho, the top conflict-score pairs, Tucker factors), the number of constraints given, in force
    next and new, and every planner call (agent, planner, model, latency, tokens, retries, error, fallback): a
    size that grows with agents x timesteps. `detail=full` adds the constraint lists (`constraints`,
    `next_constraints`), each planner call's `prompt` and `response`, the CP factors (`analysis.cp`: agents x
    R*, R* >= N; null unless the solve had `keep_cp_factors`) and repeats `plans`, `positions`, `conflicts` and
    `residual_conflicts` at the top level, as stored before. The constraints alone:
    `GET /jobs/{id}/iterations/{k}/constraints`; the planner calls with their texts alone:
    `GET /jobs/{id}/iterations/{k}/planner-calls`."""
    document = await services.db(services.repository.iteration_json, job.id, k, detail)
    if document is None:
        raise _no_iteration(job, k)
    return Response(document, media_type="application/json")


@router.get(
    "/{job_id}/iterations/{k}/constraints",
    operation_id="get_iteration_constraints",
    response_model=ConstraintsPublic,
    responses=NO_ITERATION,
)
async def get_iteration_constraints(
    job: JobDep,
    services: ServicesDep,
    k: IterationNumber,
    which: Annotated[
        ConstraintList,
        Query(
            description="`given`: to the agents in iteration k; `next`: in force "
            "for iteration k + 1; `new`: those of `next` made by k"
        ),
    ] = "given",
    agent: Annotated[str | None, Query(max_length=64, description="only the constraints of this agent")] = None,
) -> Response:
    """Iteration k's constraints in full: kind, agent, timestep, cells, the reserved path and the text a planner
    reads. A reservation's path shows the reserved agent's cells in iteration k's plan."""
    found = await services.db(services.repository.iteration_constraints, job.id, k)
    if found is None:
        raise _no_iteration(job, k)
    given, in_force = found
    chosen = {"given": given, "next": in_force, "new": [c for c in in_force if c.iteration == k]}[which]
    if agent is not None:
        chosen = [c for c in chosen if c.agent == agent]
    return Response(ConstraintsPublic(data=chosen, count=len(chosen)).model_dump_json(), media_type="application/json")


@router.get(
    "/{job_id}/iterations/{k}/planner-calls",
    operation_id="get_iteration_planner_calls",
    response_model=PlannerCallsPublic,
    responses=NO_ITERATION,
)
async def get_iteration_planner_calls(
    job: JobDep,
    services: ServicesDep,
    k: IterationNumber,
    agent: Annotated[str | None, Query(max_length=64, description="only the call of this agent")] = None,
) -> Response:
    """Iteration k's planner calls in full: each prompt sent and answer read (null for the built-in planner,
    which takes no prompt) with its latency, tokens, retries, error and fallback."""

    def encoded() -> bytes | None:  # in a worker thread: an LLM iteration's texts are about a MB
        calls = services.repository.iteration_planner_calls(job.id, k)
        if calls is None:
            return None
        chosen = [c for c in calls if agent is None or c.agent_id == agent]
        return PlannerCallsPublic(data=chosen, count=len(chosen)).model_dump_json().encode()

    document = await services.db(encoded)
    if document is None:
        raise _no_iteration(job, k)
    return Response(document, media_type="application/json")


@router.get(
    "/{job_id}/deliveries", operation_id="list_deliveries", response_model=DeliveriesPublic, responses=NOT_FOUND
)
async def list_deliveries(job: JobDep, services: ServicesDep) -> DeliveriesPublic:
    """Every attempt to deliver the job's webhook (its `callback_url`), oldest first: a failed attempt is
    followed by the next one, `pending` until its `scheduled_at`."""
    rows = await services.db(services.repository.list_deliveries, job.id)
    return DeliveriesPublic(data=[delivery_public(row) for row in rows], count=len(rows))


@router.post(
    "/{job_id}/cancel",
    operation_id="cancel_job",
    response_model=JobPublic,
    responses={**NOT_FOUND, 409: {"model": ErrorResponse, "description": "the job has already finished"}},
)
async def cancel_job(job: JobDep, services: ServicesDep) -> JobPublic:
    """Cancel a queued or running job (outstanding planner calls are cancelled); returns once it stopped."""
    if JobStatus(job.status).finished:
        raise conflict(["path", "job_id"], f"job '{job.id}' has already finished ({job.status})")
    await services.runner.cancel(job.id)
    return job_public(await services.db(services.repository.get_job, job.id))


@router.delete("/{job_id}", operation_id="delete_job", status_code=204, responses=NOT_FOUND)
async def delete_job(job: JobDep, services: ServicesDep) -> Response:
    """Delete a job with its iterations and planner calls, cancelling it first when unfinished."""
    if not JobStatus(job.status).finished:
        await services.runner.cancel(job.id)
    await services.db(services.repository.delete_job, job.id)
    services.events.notify(job.id)
    return Response(status_code=204)


@router.get(
    "/{job_id}/events", operation_id="stream_job_events", response_class=EventSourceResponse, responses=NOT_FOUND
)
async def job_events(
    job: JobDep,
    services: ServicesDep,
    last_event_id: Annotated[str | None, Header(alias="Last-Event-ID", max_length=32)] = None,
) -> AsyncIterable[ServerSentEvent]:
    """Server-sent events: `iteration` (an iteration summary, id = its index) for every committed
    iteration, then one `end` (the job's summary, id `end`). Connecting late replays the past iterations
    first; `Last-Event-ID` skips those already seen."""
    repo = services.repository
    last = int(last_event_id) if last_event_id and last_event_id.isdigit() else 0
    with services.events.listen(job.id) as changed:
        while True:
            changed.clear()
            for summary in await services.db(repo.list_iterations, job.id, last):
                last = summary.index
                yield ServerSentEvent(event="iteration", id=str(summary.index), data=summary)
            current = await services.db(repo.get_job, job.id)
            if current is None:
                yield ServerSentEvent(event="end", id="end", data={"id": job.id, "status": "deleted"})
                return
            if JobStatus(current.status).finished:
                yield ServerSentEvent(event="end", id="end", data=job_summary_public(current))
                return
            await changed.wait()

"""Database tables and the public shapes the API returns (SQLModel families per entity).

JSON columns hold the nested records of the core (analysis, constraints); scalar columns hold what is
filtered or summarised. An iteration's ``analysis`` is the core Analysis JSON of that joint plan, made with
the instance: its plans, positions, exact conflicts, success and invalid actions as well as CC, R*, rank
curve, residual rho, conflict scores and Tucker factors; nothing of it is stored a second time. Its CP
factors (N x R*, R* >= N: the one part that grows with N^2) are in ``cp``, only when the solve kept them
(``keep_cp_factors``), read only for ``detail=full``.
``constraints`` and ``next_constraints`` are in the compact form of :mod:`app.core.loop.compact`. A finished
job's ``final_analysis`` is the Analysis of its final plans (the figures of ``iteration=final`` read it).
The columns that grow with agents x timesteps (the analyses, CP factors, constraints, final plans and conflicts,
the repair, the planner calls' prompts and answers) are stored compressed (:mod:`app.service.compressed`), the
analyses member by member so that a part of one (its exact conflicts) is read without the rest.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import JSON, Text, UniqueConstraint
from sqlmodel import Field, SQLModel

from app.api_models import (  # the public shapes, defined once for the service and the client
    DeliveryPublic,
    DeliveryStatus,
    IterationSummary,
    JobLinks,
    JobPublic,
    JobResultSummary,
    JobSource,
    JobStatus,
    JobSummaryPublic,
    JobUsage,
    Progress,
)
from app.core.plan_text import encode_plans
from app.service.compressed import CompressedJSON, CompressedText


def utcnow() -> datetime:
    return datetime.now(UTC)


# ---------------------------------------------------------------- tables


class JobBase(SQLModel):
    status: str = Field(default=JobStatus.queued.value, index=True, max_length=16)
    source: str = Field(max_length=16)  # "preset" or "instance"
    preset: str | None = Field(default=None, max_length=64)
    preset_seed: int | None = None
    instance_name: str = Field(max_length=200)
    n_agents: int
    max_iterations: int


class Job(JobBase, table=True):
    __tablename__ = "jobs"

    id: str = Field(primary_key=True, max_length=32)
    created_at: datetime = Field(default_factory=utcnow, index=True)
    started_at: datetime | None = None
    finished_at: datetime | None = None
    instance: dict[str, Any] = Field(sa_type=JSON)
    config: dict[str, Any] = Field(sa_type=JSON)
    idempotency_key: str | None = Field(default=None, max_length=200, unique=True)
    request_hash: str | None = Field(default=None, max_length=64)
    attempts: int = 0
    iterations_done: int = 0
    converged: bool | None = None
    repaired: bool | None = None
    conflict_free: bool | None = None
    success: bool | None = None
    conflicts: int | None = None
    cc: float | None = None
    cp_rank: int | None = None
    best_iteration: int | None = None
    sum_of_costs: int | None = None
    makespan: int | None = None
    final_plans: dict[str, Any] | None = Field(default=None, sa_type=CompressedJSON)
    final_conflicts: list[Any] | None = Field(default=None, sa_type=CompressedJSON)
    repair: dict[str, Any] | None = Field(default=None, sa_type=CompressedJSON)
    final_analysis: dict[str, Any] | None = Field(default=None, sa_type=CompressedJSON(by_member=True))
    # the final plans' CP analysis: pending while it follows the plans, then done, skipped or failed
    analysis_status: str | None = Field(default=None, max_length=16)
    analysis_message: str | None = Field(default=None, sa_type=Text)
    timings: dict[str, Any] | None = Field(default=None, sa_type=JSON)  # seconds per stage of the solve
    error: str | None = Field(default=None, sa_type=Text)
    callback_url: str | None = Field(default=None, max_length=2000)
    callback_secret: str | None = Field(default=None, max_length=200)  # signs the webhooks; never returned
    planner_calls: int = 0  # totals over the stored iterations
    prompt_tokens: int = 0
    completion_tokens: int = 0
    reasoning_tokens: int = 0
    cached_tokens: int = 0
    planner_fallbacks: int = 0
    planner_errors: dict[str, Any] | None = Field(default=None, sa_type=JSON)  # calls by kind of error met
    cost_usd: float | None = None  # NULL: no call had a price
    experiment_id: str | None = Field(default=None, foreign_key="experiments.id", index=True, max_length=32)
    cached_calls: int = 0  # planner calls answered from the answer store
    loop_stopped: str | None = Field(default=None, sa_type=Text)  # why the loop stopped (a cap, convergence, ...)


class Iteration(SQLModel, table=True):
    __tablename__ = "iterations"
    __table_args__ = (UniqueConstraint("job_id", "number", name="uq_iterations_job_number"),)

    id: int | None = Field(default=None, primary_key=True)
    job_id: str = Field(foreign_key="jobs.id", ondelete="CASCADE", index=True, max_length=32)
    number: int  # IterationRecord.index, from 1
    created_at: datetime = Field(default_factory=utcnow)
    n_conflicts: int
    n_vertex: int
    n_swap: int
    n_residual: int
    detected: int
    cc: float | None = None
    cp_rank: int | None = None
    cp_rank_exact: bool | None = None  # False: cp_rank is the best bound found within the analysis budget
    n_constraints: int = 0
    n_replanned: int = 0  # the agents asked (one planner call each)
    prompt_tokens: int = 0
    completion_tokens: int = 0
    planner_fallbacks: int = 0  # of those calls, the ones answered by the fallback plan
    planner_errors: dict[str, Any] | None = Field(default=None, sa_type=JSON)  # calls by kind of error met
    cost_usd: float | None = None
    analysis: dict[str, Any] = Field(sa_type=CompressedJSON(by_member=True))  # its "cp" is null: see ``cp``
    # the analysis' CP factors when the solve kept them (keep_cp_factors), else SQL NULL
    cp: dict[str, Any] | None = Field(default=None, sa_type=CompressedJSON)
    constraints: list[Any] = Field(sa_type=CompressedJSON)  # app.core.loop.compact entries: the constraints given
    next_constraints: list[Any] = Field(sa_type=CompressedJSON)  # app.core.loop.compact entries against ``constraints``
    timings: dict[str, Any] = Field(sa_type=JSON)
    priorities: dict[str, Any] | None = Field(default=None, sa_type=JSON)  # the loop's raised priority levels
    raised: list[Any] | None = Field(default=None, sa_type=JSON)  # its pair order changes so far


class Experiment(SQLModel, table=True):
    """A grid of solves (POST /experiments): its jobs point to it."""

    __tablename__ = "experiments"

    id: str = Field(primary_key=True, max_length=32)
    created_at: datetime = Field(default_factory=utcnow)
    request: dict[str, Any] = Field(sa_type=JSON)
    idempotency_key: str | None = Field(default=None, max_length=200, unique=True)
    request_hash: str | None = Field(default=None, max_length=64)


class LLMAnswer(SQLModel, table=True):
    """One recorded LLM answer, keyed by the sha256 of its request (:mod:`app.llm.answers`). Never a key."""

    __tablename__ = "llm_answers"

    key: str = Field(primary_key=True, max_length=64)
    created_at: datetime = Field(default_factory=utcnow)
    request: dict[str, Any] = Field(sa_type=JSON)  # what the key was made of: kind, base URL, model, params, messages
    text: str | None = Field(default=None, sa_type=Text)
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    cached_tokens: int | None = None
    finish_reason: str | None = Field(default=None, max_length=32)


class PlannerCallRow(SQLModel, table=True):
    """One planner call: the prompt, the answer and what it cost. Never an API key."""

    __tablename__ = "planner_calls"

    id: int | None = Field(default=None, primary_key=True)
    job_id: str = Field(foreign_key="jobs.id", ondelete="CASCADE", index=True, max_length=32)
    iteration_id: int = Field(foreign_key="iterations.id", ondelete="CASCADE", index=True)
    iteration: int
    agent_id: str = Field(max_length=64)
    planner: str = Field(max_length=64)
    model: str | None = Field(default=None, max_length=200)
    prompt: str | None = Field(default=None, sa_type=CompressedText)
    response: str | None = Field(default=None, sa_type=CompressedText)
    latency_ms: float = 0.0
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    reasoning_tokens: int | None = None
    cached_tokens: int | None = None
    cost_usd: float | None = None
    profile: str | None = Field(default=None, max_length=64)
    replayed: bool = False
    retries: int = 0
    error: str | None = Field(default=None, sa_type=Text)
    error_kinds: list[str] | None = Field(default=None, sa_type=JSON)
    fallback: str | None = Field(default=None, max_length=16)
    valid: bool = True


class WebhookDelivery(SQLModel, table=True):
    """One attempt to POST a job's end to its ``callback_url``; a failed attempt schedules the next row.

    A dispatcher claims a due row by setting ``claimed_by`` and ``claimed_until`` in one conditional update,
    so several processes never send the same attempt; a claim left by a process that died expires.
    """

    __tablename__ = "webhook_deliveries"

    id: int | None = Field(default=None, primary_key=True)
    job_id: str = Field(foreign_key="jobs.id", ondelete="CASCADE", index=True, max_length=32)
    event: str = Field(max_length=32)
    url: str = Field(max_length=2000)
    attempt: int
    status: str = Field(default=DeliveryStatus.pending.value, max_length=16)
    payload: str = Field(sa_type=Text)  # the same bytes on every attempt
    scheduled_at: datetime = Field(default_factory=utcnow, index=True)
    attempted_at: datetime | None = None
    response_status: int | None = None
    duration_ms: float | None = None
    error: str | None = Field(default=None, sa_type=Text)
    claimed_by: str | None = Field(default=None, max_length=100)
    claimed_until: datetime | None = None


# ---------------------------------------------------------------- rows to public shapes


def job_links(job_id: str) -> JobLinks:
    base = f"/jobs/{job_id}"
    return JobLinks(
        self=base,
        plans=f"{base}/plans",
        iterations=f"{base}/iterations",
        events=f"{base}/events",
        cancel=f"{base}/cancel",
    )


def _result_summary(job: Job) -> JobResultSummary | None:
    if job.status != JobStatus.succeeded.value or job.converged is None:
        return None
    return JobResultSummary(
        converged=job.converged,
        iterations=job.iterations_done,
        conflicts=job.conflicts or 0,
        cc=job.cc,
        cp_rank=job.cp_rank,
        repaired=bool(job.repaired),
        conflict_free=bool(job.conflict_free),
        success=bool(job.success),
        best_iteration=job.best_iteration or 0,
        sum_of_costs=job.sum_of_costs or 0,
        makespan=job.makespan or 0,
        loop_stopped=job.loop_stopped,
    )


def _public_fields(job: Job) -> dict[str, Any]:
    return {
        "id": job.id,
        "status": JobStatus(job.status),
        "created_at": job.created_at,
        "started_at": job.started_at,
        "finished_at": job.finished_at,
        "source": JobSource(kind=job.source, preset=job.preset, seed=job.preset_seed),
        "instance_name": job.instance_name,
        "n_agents": job.n_agents,
        "config": job.config,
        "progress": Progress(iteration=job.iterations_done, max_iterations=job.max_iterations),
        "summary": _result_summary(job),
        "analysis_status": job.analysis_status,
        "analysis_message": job.analysis_message,
        "usage": JobUsage(
            planner_calls=job.planner_calls,
            prompt_tokens=job.prompt_tokens,
            completion_tokens=job.completion_tokens,
            reasoning_tokens=job.reasoning_tokens,
            cached_tokens=job.cached_tokens,
            planner_fallbacks=job.planner_fallbacks,
            planner_errors=job.planner_errors or {},
            cost_usd=job.cost_usd,
            cached_calls=job.cached_calls,
        ),
        "error": job.error,
        "links": job_links(job.id),
    }


def job_summary_public(job: Job) -> JobSummaryPublic:
    return JobSummaryPublic(**_public_fields(job))


def job_public(job: Job, compact_plans_above: int | None = None) -> JobPublic:
    """The job in full; its final plans as run-length strings when agents x timesteps exceed ``compact_plans_above``."""
    plans, form = job.final_plans, "actions"
    if plans and compact_plans_above is not None and sum(map(len, plans.values())) > compact_plans_above:
        plans, form = encode_plans(plans), "rle"
    return JobPublic(
        **_public_fields(job),
        instance=job.instance,
        final_plans=plans,
        plans_form=form,
        final_conflicts=job.final_conflicts,
        repair=job.repair,
        timings=job.timings,
        attempts=job.attempts,
        callback_url=job.callback_url,
    )


def delivery_public(row: WebhookDelivery) -> DeliveryPublic:
    return DeliveryPublic.model_validate(row)


def iteration_summary(row) -> IterationSummary:
    """From an Iteration row, or a row of just the columns :data:`SUMMARY_COLUMNS` names."""
    return IterationSummary(
        index=row.number,
        created_at=row.created_at,
        n_conflicts=row.n_conflicts,
        n_vertex=row.n_vertex,
        n_swap=row.n_swap,
        n_residual=row.n_residual,
        detected=row.detected,
        cc=row.cc,
        cp_rank=row.cp_rank,
        cp_rank_exact=row.cp_rank_exact,
        n_constraints=row.n_constraints,
        n_replanned=row.n_replanned,
        prompt_tokens=row.prompt_tokens,
        completion_tokens=row.completion_tokens,
        planner_fallbacks=row.planner_fallbacks,
        planner_errors=row.planner_errors or {},
        cost_usd=row.cost_usd,
        timings=row.timings,
        link=f"/jobs/{row.job_id}/iterations/{row.number}",
    )


SUMMARY_COLUMNS = (
    "job_id",
    "number",
    "created_at",
    "n_conflicts",
    "n_vertex",
    "n_swap",
    "n_residual",
    "detected",
    "cc",
    "cp_rank",
    "cp_rank_exact",
    "n_constraints",
    "n_replanned",
    "prompt_tokens",
    "completion_tokens",
    "planner_fallbacks",
    "planner_errors",
    "cost_usd",
    "timings",
)

"""The shapes of the HTTP API, shared by the service and its Python client (``app.client``): request
bodies, responses and the error body. Plain pydantic: importing it pulls in neither FastAPI nor the database."""

from __future__ import annotations

from datetime import datetime
from enum import Enum
from typing import Annotated, Any, Literal

from pydantic import AnyHttpUrl, BaseModel, ConfigDict, Field, WithJsonSchema, model_validator

from app.core.models import (
    AnalysisParams,
    Constraint,
    IterationBase,
    IterationRecord,
    PlannerCall,
    SolveConfig,
    SolveResult,
    tucker_rank_problem,
)


class JobStatus(str, Enum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"

    @property
    def finished(self) -> bool:
        return self in (JobStatus.succeeded, JobStatus.failed, JobStatus.cancelled)


# ---------------------------------------------------------------- requests


class SolveRequest(BaseModel):
    """Either an ``instance`` or a ``preset`` (with its ``seed``), and the solve's ``config``."""

    model_config = ConfigDict(extra="forbid")

    instance: dict[str, Any] | None = Field(default=None, description="instance JSON (DESIGN section 4)")
    preset: str | None = Field(default=None, max_length=64, description="a preset name, see GET /presets")
    seed: int | None = Field(default=None, ge=0, le=2**31 - 1, description="the preset's seed (default 0)")
    config: SolveConfig = Field(default_factory=SolveConfig)
    callback_url: AnyHttpUrl | None = Field(
        default=None,
        max_length=2000,
        description="when the job ends (succeeded, failed or cancelled) its summary is POSTed here (a webhook)",
    )
    callback_secret: str | None = Field(
        default=None,
        min_length=8,
        max_length=200,
        description="signs each webhook: X-TensorCoord-Signature: t=<unix time>,v1=<hex HMAC-SHA256 of '<t>.<body>'>",
    )

    @model_validator(mode="after")
    def _one_source(self) -> SolveRequest:
        if (self.instance is None) == (self.preset is None):
            raise ValueError("give exactly one of 'instance' and 'preset'")
        if self.instance is not None and self.seed is not None:
            raise ValueError("'seed' chooses a preset's instance; leave it out with 'instance'")
        if self.callback_secret is not None and self.callback_url is None:
            raise ValueError("'callback_secret' signs the webhooks of a 'callback_url': give both")
        problem = tucker_rank_problem(self.config.tucker_ranks)
        if problem:
            raise ValueError(f"config.{problem}")
        return self


# Documented as the two accepted shapes; validated by the core, whose messages name the agent and step.
PLANS_SCHEMA = {
    "anyOf": [
        {"type": "object", "additionalProperties": {"type": "array", "items": {"type": "string"}}},
        {"type": "array", "items": {"type": "array", "items": {"type": "string"}}},
    ]
}


class AnalyzeRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    plans: Annotated[Any, WithJsonSchema(PLANS_SCHEMA)] = Field(
        description="one action list per agent: an object by agent id, or a list in agent order"
    )
    instance: dict[str, Any] | None = Field(default=None, description="the instance, for exact conflicts")
    params: AnalysisParams = Field(default_factory=AnalysisParams)


# ---------------------------------------------------------------- responses


class ErrorItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ErrorResponse(BaseModel):
    detail: list[ErrorItem]


class Progress(BaseModel):
    iteration: int
    max_iterations: int


class JobResultSummary(BaseModel):
    converged: bool
    iterations: int
    conflicts: int
    cc: float | None
    cp_rank: int | None
    repaired: bool
    conflict_free: bool
    success: bool
    best_iteration: int
    sum_of_costs: int
    makespan: int
    loop_stopped: str | None = None  # why the refinement loop stopped: convergence, max_iterations, a cap, ...


class JobUsage(BaseModel):
    """What the job's planner calls cost so far (over its stored iterations)."""

    planner_calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float | None = None  # US dollars from the profiles' prices; null when no call had a price
    cached_calls: int = 0  # planner calls answered from the recorded answers (config.llm.cache), at no cost


class LLMProfilePublic(BaseModel):
    """One LLM profile as GET /llm/profiles lists it: never a key, nor the variable that holds it."""

    name: str
    kind: str  # "openai" or "azure"
    base_url: str | None = None
    model: str | None = None
    api_version: str | None = None
    deployment: str | None = None
    temperature: float | None = None
    max_completion_tokens: int | None = None
    reasoning_effort: str | None = None
    structured_output: bool | None = None
    price_input_per_mtok: float | None = None  # US dollars per million tokens; null: no price, cost unknown
    price_cached_input_per_mtok: float | None = None
    price_output_per_mtok: float | None = None
    max_in_flight: int | None = None
    requests_per_minute: int | None = None
    tokens_per_minute: int | None = None


class LLMProfilesPublic(BaseModel):
    data: list[LLMProfilePublic]
    default: str  # the profile a solve that names none runs with
    source: Literal["file", "environment"]  # TENSORCOORD_LLM_PROFILES, or the server's variables


class ExperimentRequest(BaseModel):
    """A grid of solves: every (preset or instance, seed, method, profile) is one job with ``config``."""

    model_config = ConfigDict(extra="forbid")

    presets: list[str] = Field(default_factory=list, max_length=20, description="preset names (or give instances)")
    instances: list[dict[str, Any]] = Field(default_factory=list, max_length=20, description="instance JSON")
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, max_length=100)
    methods: list[Literal["tensor_coord", "independent", "round_robin", "joint"]] = Field(
        default_factory=lambda: ["tensor_coord"], min_length=1, max_length=4
    )
    profiles: list[str] = Field(
        default_factory=list, max_length=20, description="LLM profiles (GET /llm/profiles); none: config's planner"
    )
    config: dict[str, Any] = Field(
        default_factory=dict, description="one solve config for every job; repair is 'none' unless it says otherwise"
    )

    @model_validator(mode="after")
    def _one_source(self) -> ExperimentRequest:
        if bool(self.presets) == bool(self.instances):
            raise ValueError("give exactly one of 'presets' and 'instances'")
        for field in ("method", "seed"):
            if field in self.config:
                raise ValueError(f"config.{field}: set by the grid ('{field}s'), not in config")
        if self.profiles and "profile" in (self.config.get("llm") or {}):
            raise ValueError("config.llm.profile: set by the grid ('profiles'), not in config")
        jobs = len(self.presets or self.instances) * len(self.seeds) * len(self.methods) * max(len(self.profiles), 1)
        if jobs > MAX_EXPERIMENT_JOBS:
            raise ValueError(f"the grid makes {jobs} jobs; at most {MAX_EXPERIMENT_JOBS}")
        return self


MAX_EXPERIMENT_JOBS = 1000


class ExperimentCell(BaseModel):
    """One (preset or instance, method, profile) over its seeds; the means are over its finished jobs."""

    problem: str  # the preset's name, or the instance's
    method: str
    profile: str | None
    jobs: int
    finished: int
    success_rate: float | None
    mean_iterations: float | None
    conflicts_per_iteration: list[float]  # mean exact conflicts after iteration 1, 2, ... (over the jobs that ran it)
    prompt_tokens: int
    completion_tokens: int
    cost_usd: float | None
    wall_seconds: float | None  # mean, start to end


class ExperimentProgress(BaseModel):
    jobs: int
    finished: int  # succeeded, failed or cancelled


class ExperimentPublic(BaseModel):
    id: str
    created_at: datetime
    progress: ExperimentProgress
    cells: list[ExperimentCell]
    job_ids: list[str]
    links: dict[str, str]


class JobLinks(BaseModel):
    self: str
    iterations: str
    events: str
    cancel: str


class JobSource(BaseModel):
    kind: str  # "preset" or "instance"
    preset: str | None = None
    seed: int | None = None


class JobPublicBase(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    status: JobStatus
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    source: JobSource
    instance_name: str
    n_agents: int
    config: dict[str, Any]
    progress: Progress
    summary: JobResultSummary | None
    usage: JobUsage = Field(default_factory=JobUsage)
    error: str | None
    links: JobLinks


class JobSummaryPublic(JobPublicBase):
    """A job in a list: everything but the instance and the plans."""


class JobPublic(JobPublicBase):
    """One job in full."""

    instance: dict[str, Any]
    final_plans: dict[str, list[str]] | None
    final_conflicts: list[dict[str, Any]] | None
    repair: dict[str, Any] | None
    attempts: int
    callback_url: str | None = None


class DeliveryStatus(str, Enum):
    pending = "pending"  # waiting for its time, or being sent
    delivered = "delivered"  # the receiver answered 2xx
    failed = "failed"  # another answer, a timeout, a refused connection or a refused address


class DeliveryPublic(BaseModel):
    """One attempt to deliver a job's webhook."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    event: str  # job.succeeded, job.failed or job.cancelled
    url: str
    attempt: int  # from 1
    status: DeliveryStatus
    scheduled_at: datetime
    attempted_at: datetime | None
    response_status: int | None
    duration_ms: float | None
    error: str | None


class DeliveriesPublic(BaseModel):
    data: list[DeliveryPublic]
    count: int


class JobsPublic(BaseModel):
    data: list[JobSummaryPublic]
    count: int  # jobs matching the filter, over all pages


class IterationSummary(BaseModel):
    index: int
    created_at: datetime
    n_conflicts: int
    n_vertex: int
    n_swap: int
    n_residual: int
    detected: int
    cc: float | None
    cp_rank: int | None
    cp_rank_exact: bool | None = None  # False: cp_rank is an upper bound (the rank search ran out of budget)
    n_constraints: int
    n_replanned: int = 0  # agents asked this iteration (one planner call each); the others kept their plans
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float | None = None
    timings: dict[str, Any]
    link: str


class IterationsPublic(BaseModel):
    data: list[IterationSummary]
    count: int


ConstraintList = Literal["given", "next", "new"]


class ConstraintsPublic(BaseModel):
    """Constraints of one iteration in full (``GET /jobs/{id}/iterations/{k}/constraints``)."""

    data: list[Constraint]
    count: int


class PlannerCallsPublic(BaseModel):
    """Planner calls of one iteration in full, prompts and answers included
    (``GET /jobs/{id}/iterations/{k}/planner-calls``)."""

    data: list[PlannerCall]
    count: int


class SolveAccepted(BaseModel):
    job_id: str
    status: JobStatus
    links: JobLinks


class PresetInfo(BaseModel):
    name: str
    description: str
    agents: int
    grid_size: int
    packages: int
    horizon: int
    obstacles: int
    link: str


Detail = Literal["default", "full"]  # the two forms of a document: default (grows with N x T) and full


class IterationPublic(IterationBase):
    """An iteration's default document, which grows with agents x timesteps: everything but its constraint
    lists (counted here; with their paths and texts from ``GET /jobs/{id}/iterations/{k}/constraints`` or
    ``detail=full``), the planner calls' prompts and answers (``GET /jobs/{id}/iterations/{k}/planner-calls``
    or ``detail=full``) and the analysis' CP factors (``analysis.cp`` is None; given with ``detail=full``). The
    plans, positions, exact and residual conflicts are those of ``analysis`` (``plans`` and the others are
    properties here), not repeated at the top level."""

    n_constraints: int  # given this iteration
    n_next_constraints: int  # in force for the next iteration
    n_new_constraints: int  # of those, made by this iteration from its detections


def iteration_public(record: IterationRecord) -> IterationPublic:
    """The default document of an iteration."""
    return IterationPublic(
        **{
            name: getattr(record, name)
            for name in IterationBase.model_fields
            if name not in ("analysis", "planner_calls")
        },
        analysis=record.analysis.without_cp(),
        planner_calls=[call.summary() for call in record.planner_calls],
        n_constraints=len(record.constraints),
        n_next_constraints=len(record.next_constraints),
        n_new_constraints=sum(1 for c in record.next_constraints if c.iteration == record.index),
    )


def iteration_document(record: IterationRecord, detail: Detail) -> dict[str, Any]:
    """An iteration as JSON, in its default or its full form."""
    return (record if detail == "full" else iteration_public(record)).model_dump(mode="json")


def result_document(result: SolveResult, detail: Detail) -> dict[str, Any]:
    """A solve's result as JSON. ``default``: each iteration's default document and the final analysis without its
    CP factors, a size that grows with agents x timesteps; ``full``: everything."""
    if detail == "full":
        return result.model_dump(mode="json")
    light = result.model_copy(update={"final_analysis": result.final_analysis.without_cp(), "iterations": []})
    return {**light.model_dump(mode="json"), "iterations": [iteration_document(r, detail) for r in result.iterations]}

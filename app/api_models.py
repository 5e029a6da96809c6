"""The shapes of the HTTP API, shared by the service and its Python client (``app.client``): request
bodies, responses and the error body. Plain pydantic: importing it pulls in neither FastAPI nor the database."""

from __future__ import annotations

from collections import Counter
from datetime import datetime
from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import AnyHttpUrl, BaseModel, ConfigDict, Field, TypeAdapter, WithJsonSchema, model_validator

from app.core.domain import AGENT_ID_PATTERN, MAX_AGENTS, MAX_GRID_CELLS
from app.core.models import (
    AnalysisParams,
    Conflict,
    Constraint,
    IterationBase,
    IterationRecord,
    PlannerCall,
    PlannerCallSummary,
    RepairReport,
    SolveConfig,
    SolveResult,
    total_cost,
    tucker_rank_problem,
)
from app.core.plan_text import decode_plans, encode_plans, encode_runs


class JobStatus(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"

    @property
    def finished(self) -> bool:
        return self in (JobStatus.succeeded, JobStatus.failed, JobStatus.cancelled)


# ---------------------------------------------------------------- documented shapes


class DocumentedAs:
    """In ``Annotated[dict[str, Any], DocumentedAs(Model)]``, the schema shows ``Model`` while the value is
    validated as the plain JSON it is: the core validates instances itself, with messages that name the agent
    and the field, and stored documents are returned as they were stored."""

    def __init__(self, shape: Any):
        self.shape = shape

    def __get_pydantic_json_schema__(self, core_schema, handler):
        return handler(TypeAdapter(self.shape).core_schema)


Cell = Annotated[list[int], Field(min_length=2, max_length=2, description="[x, y]")]


class GridDocument(BaseModel):
    """``obstacles`` as cells, or the same map as ``rows`` of text (one string of ``width`` characters per line,
    the first line on top, ``.`` free and ``@`` blocked); not both."""

    width: int = Field(ge=1, description=f"width x height at most {MAX_GRID_CELLS} cells by default (a setting)")
    height: int = Field(ge=1)
    obstacles: list[Cell] = Field(default_factory=list)
    rows: list[str] | None = Field(default=None, description="the map as text, instead of obstacles")


class AgentDocument(BaseModel):
    id: str = Field(pattern=AGENT_ID_PATTERN.pattern)
    start: Cell
    goal: Cell
    pickups: list[Cell] = Field(default_factory=list, description="package cells, collected in this order")
    pickup: Cell | None = Field(default=None, description="shorthand for one pickup (not with 'pickups')")


class InstanceDocument(BaseModel):
    """Instance JSON: the grid, the horizon and the agents (docs/domain.md)."""

    name: str = Field(default="instance", max_length=200)
    grid: GridDocument
    horizon: int = Field(ge=1, description="the number of actions of every plan")
    horizon_soft: bool = Field(default=False, description="a repair may return longer plans (docs/domain.md)")
    agents: list[AgentDocument] = Field(min_length=1, max_length=MAX_AGENTS)


InstanceJSON = Annotated[dict[str, Any], DocumentedAs(InstanceDocument)]


# ---------------------------------------------------------------- requests


class SolveRequest(BaseModel):
    """Either an ``instance`` or a ``preset`` (with its ``seed``), and the solve's ``config``."""

    model_config = ConfigDict(extra="forbid")

    instance: InstanceJSON | None = Field(default=None, description="instance JSON (docs/domain.md)")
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
_CELL_SCHEMA = {"type": "array", "items": {"type": "integer"}, "minItems": 2, "maxItems": 2}
_PLAN_SCHEMA = {
    "anyOf": [
        {"type": "array", "items": {"type": "string"}},
        {"type": "array", "items": _CELL_SCHEMA},  # a position path, MovingAI coordinates
    ]
}
PLANS_SCHEMA = {
    "anyOf": [
        {"type": "object", "additionalProperties": _PLAN_SCHEMA},
        {"type": "array", "items": _PLAN_SCHEMA},
        {"type": "string", "description": "the text of a lacam3 result.txt"},
    ]
}


class AnalyzeRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    plans: Annotated[Any, WithJsonSchema(PLANS_SCHEMA)] = Field(
        description="one action list per agent: an object by agent id, or a list in agent order; with an "
        "instance without pickups, a plan may also be a position path [[x, y], ...] from the start, in MovingAI "
        "coordinates (x the column, y the row from the top), and plans the text of a lacam3 result.txt"
    )
    instance: InstanceJSON | None = Field(default=None, description="the instance, for exact conflicts")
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
    """What the job's planner calls cost so far (over its stored iterations), and how many of their plans came
    from the fallback instead of the planner."""

    planner_calls: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    reasoning_tokens: int = 0  # of the completion tokens, where the endpoint reports them
    cached_tokens: int = 0  # of the prompt tokens, where the endpoint reports them
    planner_fallbacks: int = 0  # plans that are the fallback's (wait or builtin), not the planner's
    planner_errors: dict[str, int] = Field(default_factory=dict)  # calls that met each kind of error
    cost_usd: float | None = None  # US dollars from the profiles' prices; null when no call had a price
    cached_calls: int = 0  # planner calls answered from the recorded answers (config.llm.cache), at no cost

    @classmethod
    def of_calls(cls, calls: list[PlannerCallSummary]) -> JobUsage:
        return cls(
            planner_calls=len(calls),
            prompt_tokens=sum(c.prompt_tokens or 0 for c in calls),
            completion_tokens=sum(c.completion_tokens or 0 for c in calls),
            reasoning_tokens=sum(c.reasoning_tokens or 0 for c in calls),
            cached_tokens=sum(c.cached_tokens or 0 for c in calls),
            planner_fallbacks=sum(c.fallback is not None for c in calls),
            planner_errors=errors_by_kind(calls),
            cost_usd=total_cost([c.cost_usd for c in calls]),
            cached_calls=sum(c.replayed for c in calls),
        )


def errors_by_kind(calls: list[PlannerCallSummary]) -> dict[str, int]:
    """How many of ``calls`` met each kind of error (a call counts once per kind)."""
    return dict(sorted(Counter(kind for c in calls for kind in set(c.error_kinds)).items()))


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


ExperimentMethod = Literal["tensor_coord", "independent", "round_robin", "joint"]


def _only_tensor_coord() -> list[ExperimentMethod]:
    return ["tensor_coord"]


class ExperimentRequest(BaseModel):
    """A grid of solves: every (preset or instance, seed, method, profile) is one job with ``config``."""

    model_config = ConfigDict(extra="forbid")

    presets: list[str] = Field(default_factory=list, max_length=20, description="preset names (or give instances)")
    instances: list[dict[str, Any]] = Field(default_factory=list, max_length=20, description="instance JSON")
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, max_length=100)
    methods: list[ExperimentMethod] = Field(default_factory=_only_tensor_coord, min_length=1, max_length=4)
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
    plans: str  # the final plans in every form: ?format=actions|rle|paths|lacam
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
    # the final plans' CP analysis (cc and cp_rank of the summary): "pending" while it follows the plans of a
    # succeeded job, then "done", "skipped" or "failed" (analysis_message says why); None before the plans
    analysis_status: Literal["pending", "done", "skipped", "failed"] | None = None
    analysis_message: str | None = None
    usage: JobUsage = Field(default_factory=JobUsage)
    error: str | None
    links: JobLinks


class JobSummaryPublic(JobPublicBase):
    """A job in a list: everything but the instance and the plans."""


PlansForm = Literal["actions", "rle"]  # action lists, or run-length strings (app.core.plan_text, docs/plans.md)


class JobPublic(JobPublicBase):
    """One job in full. Above ``TENSORCOORD_COMPACT_PLANS_ABOVE`` agents x timesteps the final plans are
    run-length strings (``plans_form`` "rle"; :meth:`plans` reads both forms); every form from ``links.plans``."""

    instance: InstanceJSON
    final_plans: dict[str, list[str]] | dict[str, str] | None
    plans_form: PlansForm = "actions"
    final_conflicts: Annotated[list[dict[str, Any]], DocumentedAs(list[Conflict])] | None
    repair: Annotated[dict[str, Any], DocumentedAs(RepairReport)] | None
    timings: dict[str, float] | None = None  # seconds per stage: plan, analyze, repair, final_analysis, plans_out
    attempts: int
    callback_url: str | None = None

    def plans(self) -> dict[str, list[str]] | None:
        """The final plans as action lists, whichever form they came in."""
        return None if self.final_plans is None else decode_plans(self.final_plans, "final_plans")


class PlansPublic(BaseModel):
    """A job's final plans (``GET /jobs/{id}/plans``), agents ``offset`` to ``offset + limit`` in agent order:
    ``plans`` holds action lists (format ``actions``), run-length strings (``rle``) or cells ``[x, y]`` at
    t = 0..T (``paths``)."""

    format: Literal["actions", "rle", "paths"]
    plans: dict[str, list[str]] | dict[str, str] | dict[str, list[tuple[int, int]]]
    count: int  # agents in the job
    offset: int


class DeliveryStatus(StrEnum):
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
    planner_fallbacks: int = 0  # plans of this iteration that are the fallback's
    planner_errors: dict[str, int] = Field(default_factory=dict)  # its calls that met each kind of error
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


def result_document(result: SolveResult, detail: Detail, compact: bool = False) -> dict[str, Any]:
    """A solve's result as JSON, with its ``usage`` as ``GET /jobs/{id}`` gives it. ``default``: each
    iteration's default document and the final analysis without its CP factors, a size that grows with agents x
    timesteps; ``full``: everything. ``compact`` (default form only, ``plans_form`` "rle"): every action list
    (``final_plans``, each analysis' ``actions``) is a run-length string and the analyses leave their
    ``positions`` out (null; ``GET /jobs/{id}/plans?format=paths`` has them) and give their exact conflicts as
    rows ``[kind, i, j, t, x, y]`` (kind ``v`` or ``s``, i and j indices in ``agent_ids``; ``final_conflicts``
    too, against the instance's agents): docs/plans.md."""
    usage = {"usage": solve_usage(result).model_dump(mode="json")}
    if detail == "full":
        return {**result.model_dump(mode="json"), "plans_form": "actions", **usage}
    light = result.model_copy(update={"final_analysis": result.final_analysis.without_cp(), "iterations": []})
    if not compact:
        document = light.model_dump(mode="json")
        iterations = [iteration_document(r, detail) for r in result.iterations]
        return {**document, "iterations": iterations, "plans_form": "actions", **usage}
    document = light.model_dump(mode="json", exclude={"final_analysis": _BULKY})
    document["final_plans"] = encode_plans(result.final_plans)
    document["final_conflicts"] = _conflict_rows(result.final_conflicts, result.final_analysis.agent_ids)
    document["final_analysis"] = _compact_analysis(document["final_analysis"], result.final_analysis)
    iterations = []
    for record in result.iterations:
        item = iteration_public(record).model_dump(mode="json", exclude={"analysis": _BULKY})
        item["analysis"] = _compact_analysis(item["analysis"], record.analysis)
        iterations.append(item)
    return {**document, "iterations": iterations, "plans_form": "rle", **usage}


_BULKY = {"actions", "positions", "conflicts"}  # the compact form writes them its own way, or leaves them out


def _compact_analysis(document: dict[str, Any], analysis) -> dict[str, Any]:
    return {
        **document,
        "actions": [encode_runs(a) for a in analysis.actions],
        "positions": None,
        "conflicts": None if analysis.conflicts is None else _conflict_rows(analysis.conflicts, analysis.agent_ids),
    }


def _conflict_rows(conflicts, agent_ids: list[str]) -> list[list]:
    """Exact conflicts as rows ``[kind, i, j, t, x, y]``: a third of their objects' size (N^2 of them at worst)."""
    index = {aid: k for k, aid in enumerate(agent_ids)}
    return [[c.kind[0], index[c.agents[0]], index[c.agents[1]], c.t, *c.cell] for c in conflicts]


def solve_usage(result: SolveResult) -> JobUsage:
    """What ``GET /jobs/{id}`` gives as ``usage``, from a result's planner calls."""
    return JobUsage.of_calls([c for record in result.iterations for c in record.planner_calls])

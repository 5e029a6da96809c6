"""The models every stage shares: analysis parameters, solve configuration, iteration records, repair reports
and results. The CLI, the service, the storage and the dashboard all speak these.

They live here, apart from the code that fills them (refine, cbs, the planners), so that every module can
import them without importing each other.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import AliasChoices, BaseModel, ConfigDict, Field, computed_field, field_validator, model_validator

from app.core.domain import ACTIONS


class Conflict(BaseModel):
    """An exact conflict. A swap's ``t`` is the step from t to t+1; its ``cell`` is the first agent's cell at t."""

    model_config = ConfigDict(frozen=True)

    kind: Literal["vertex", "swap"]
    agents: tuple[str, str]
    t: int
    cell: tuple[int, int]

    @property
    def action_timestep(self) -> int:
        """The timestep (1..T) of the action that makes the conflict, the tensor analysis' ``t``: action t
        brings the agents to ``pos(t)`` (a vertex conflict at t), action t+1 takes them across each other
        (a swap between t and t+1)."""
        return self.t + 1 if self.kind == "swap" else self.t


class InvalidAction(BaseModel):
    """An action that could not be carried out at step t (the agent stayed where it was)."""

    model_config = ConfigDict(frozen=True)

    agent: str
    t: int
    action: str
    reason: str


def tucker_rank_problem(ranks, shape: tuple[int, int, int] | None = None) -> str | None:
    """What is wrong with Tucker ranks (P, Q, S) for a tensor of ``shape`` (N, T, K), or None when they fit.

    Each rank is a positive integer; with a shape, ``r_n <= min(I_n, prod_{m != n} I_m)`` (the rank of the
    mode-n unfolding). Without a shape only positivity is checked.
    """
    if ranks is None:
        return None
    if len(ranks) != 3 or any(int(r) != r or r < 1 for r in ranks):
        return f"tucker_ranks must be three positive integers, got {tuple(ranks)}"
    if shape is None:
        return None
    total = math.prod(shape)
    for rank, dim, mode in zip(ranks, shape, ("agents", "timesteps", "actions")):
        limit = min(dim, total // dim) if dim else 0
        if rank > limit:
            return (
                f"tucker_ranks {tuple(ranks)}: the {mode} rank {rank} exceeds {limit}, the most a tensor of "
                f"shape {tuple(shape)} allows"
            )
    return None


class TensorParams(BaseModel):
    """The scalar parameters of a tensor analysis with their bounds (an Analysis reports these)."""

    model_config = ConfigDict(extra="forbid")

    gamma: float = Field(default=0.8, gt=1 / len(ACTIONS), lt=1.0, description="soft-tensor confidence, in (1/K, 1)")
    epsilon: float = Field(default=0.1, gt=0.0, lt=1.0, description="CP relative-error threshold for R*")
    tau: float = Field(default=0.15, ge=0.0, description="residual conflict threshold on CS")
    seed: int = Field(default=0, ge=0, le=2**31 - 1, description="seed of everything random")


class AnalysisParams(TensorParams):
    """Every parameter of a tensor analysis, with its bounds: the one definition the core, the CLI and the API use."""

    tucker_ranks: tuple[int, int, int] | None = Field(
        default=None,
        description="Tucker ranks (P, Q, S), each at least 1 and at most its mode allows "
        "(tucker_rank_problem); default (min(N, 3), min(T, 4), min(K, 3))",
    )
    rank_time_limit: float = Field(
        default=10.0,
        gt=0.0,
        le=600.0,
        description="seconds the CP rank search may take; past them R* is the "
        "best upper bound found (cp_rank_exact false) and the analysis still completes",
    )

    def tensor_params(self) -> TensorParams:
        """The parameters an Analysis reports."""
        return TensorParams(**{name: getattr(self, name) for name in TensorParams.model_fields})


# ---------------------------------------------------------------- constraints (rules in app.core.loop.constraints)


class Constraint(BaseModel):
    model_config = ConfigDict(frozen=True)

    kind: Literal["avoid", "synchronize", "stagger", "reserve"]
    agent: str
    t: int
    cell: tuple[int, int] | None = None
    other: str | None = None
    region: tuple[tuple[int, int], ...] = ()
    delay: int = 0
    path: tuple[tuple[int, int], ...] = ()  # reserve: other's cells at t, t+1, ..., until
    iteration: int = 1

    @property
    def until(self) -> int:
        """The last timestep a ``reserve`` covers."""
        return self.t + len(self.path) - 1

    @computed_field
    @property
    def text(self) -> str:
        """The paper's text template, filled in: what an LLM planner reads."""
        return render(self)


def render(c: Constraint) -> str:
    """The paper's text templates, filled in."""
    if c.kind == "avoid":
        if c.cell is None:
            raise ValueError(f"an avoid constraint of agent {c.agent} at t={c.t} names no cell")
        x, y = c.cell
        return (
            f"AVOID position ({x},{y}) at timestep {c.t}. Robot {c.other} will be there. "
            "Take an alternate route or wait one step."
        )
    if c.kind == "reserve":
        return (
            f"RESERVED: Robot {c.other} keeps its route and will be at {_timed_cells(c)}. Do not be in those "
            f"cells at those timesteps and do not trade places with Robot {c.other}: wait or take another way."
        )
    if c.kind == "synchronize":
        return (
            f"SYNCHRONIZE at phase boundary t={c.t}. Complete your current phase actions before "
            f"timestep {c.t} to avoid the critical coordination window."
        )
    cells = ", ".join(f"({x},{y})" for x, y in c.region)
    return (
        f"You share a coordination role with Robot {c.other}. Stagger your movements through the shared "
        f"region, one of you should delay by 1-2 timesteps: do not enter {cells} before timestep {c.t}."
    )


def _timed_cells(c: Constraint) -> str:
    """``(x,y) at t=5, (x,y) at t=6-9, ...``: a reservation's path, a stay on one cell said once."""
    parts, start = [], 0
    for k in range(1, len(c.path) + 1):
        if k == len(c.path) or c.path[k] != c.path[start]:
            (x, y), first, last = c.path[start], c.t + start, c.t + k - 1
            parts.append(f"({x},{y}) at t={first}" if first == last else f"({x},{y}) at t={first}-{last}")
            start = k
    return ", ".join(parts)


# ---------------------------------------------------------------- the analysis of a joint plan


class RankPoint(BaseModel):
    rank: int
    error: float


class CPFactors(BaseModel):
    """CP factors with unit-norm columns: U agents x R, V timesteps x R, W actions x R."""

    weights: list[float]
    U: list[list[float]]
    V: list[list[float]]
    W: list[list[float]]


MAX_SCORED_PAIRS = 100  # the pairs an analysis lists in ``conflict_scores``
MAX_RESIDUAL_DETECTIONS = 1000  # the (pair, timestep) detections an analysis lists in ``residual_conflicts``


class PairScores(BaseModel):
    """One pair i < j with ``CS(i, j, t) = rho(i, t) rho(j, t) > tau`` at some timestep: its highest score,
    the timestep of it (1-based, the first if several) and how many timesteps are above tau. The whole
    series is ``rho_i * rho_j``, from the analysis' ``rho``."""

    agents: tuple[str, str]
    peak: float
    t: int
    above: int


class ResidualConflict(BaseModel):
    agents: tuple[str, str]
    t: int
    score: float


class Role(BaseModel):
    role: int
    agents: list[str]


class Phase(BaseModel):
    """Timesteps ``start..end`` (inclusive, 1-based) whose dominant Tucker phase is ``phase``."""

    phase: int
    start: int
    end: int


class ActionType(BaseModel):
    type: int
    actions: list[str]


class TuckerSummary(BaseModel):
    core: list[list[list[float]]]
    U: list[list[float]]
    V: list[list[float]]
    W: list[list[float]]
    ranks: tuple[int, int, int]
    relative_error: float
    squared_error: float
    error_bound: float
    singular_values: list[list[float]]
    roles: list[Role]
    phases: list[Phase]
    phase_boundaries: list[int]
    action_types: list[ActionType]


class Success(BaseModel):
    joint: bool
    agents: dict[str, bool]


class DetectorMetrics(BaseModel):
    """The residual detector scored against the exact conflicts (see :func:`detector_metrics`)."""

    true_positives: int
    detected: int
    actual: int
    precision: float | None
    recall: float | None
    f1: float | None
    roc_auc: float | None
    roc_auc_exact: bool = True  # False: estimated against a seeded sample of the negatives (many agents)


class Analysis(BaseModel):
    """Everything :func:`app.core.tensor.analysis.analyze` computes. Keys that need the instance are ``None``
    without one. Timestep ``t`` (1..T) is the t-th action; positions run over 0..T."""

    model_config = ConfigDict(frozen=True)

    # cc, cp_rank and relative_error are None when the CP rank search was left out (cp_search "skipped",
    # cp_rank_message says why); rho, rank_curve and the residual detections are then empty
    cc: float | None
    cp_rank: int | None
    relative_error: float | None
    rank_curve: list[RankPoint]
    cp_search: Literal["done", "skipped"] = "done"
    cp_rank_exact: bool = True  # False: the rank search hit its budget and cp_rank is an upper bound on R*
    budget_exhausted: bool = False
    cp_rank_message: str | None = None  # what is known about R* when it is not exact, or why it was not searched
    warm_started: bool = False  # the rank search started from the previous analysis's decomposition
    n_agents: int
    horizon: int
    params: TensorParams
    cp: CPFactors | None  # None in a default document: N x R* (R* >= N) numbers, given with detail=full
    rho: list[list[float]]
    conflict_scores: list[PairScores]  # the pairs with CS > tau, highest peak first, at most MAX_SCORED_PAIRS
    conflict_scores_omitted: int = 0  # pairs with CS > tau beyond those listed
    # (pair, t) with CS > tau, at most MAX_RESIDUAL_DETECTIONS (the highest scores; they grow with pairs of agents)
    residual_conflicts: list[ResidualConflict]
    residual_conflicts_omitted: int = 0  # detections beyond those listed
    tucker: TuckerSummary
    padded: dict[str, int]
    agent_ids: list[str]
    actions: list[list[str]]
    conflicts: list[Conflict] | None = None
    vertex_conflicts: int | None = None
    swap_conflicts: int | None = None
    success: Success | None = None
    conflict_free: bool | None = None
    invalid_actions: list[InvalidAction] | None = None
    sum_of_costs: int | None = None
    makespan: int | None = None
    positions: list[list[list[int]]] | None = None
    occupancy_vertex_conflicts: int | None = None
    detector: DetectorMetrics | None = None

    def without_cp(self) -> Analysis:
        """This analysis without its CP factors (``cp`` None): what every default document gives."""
        return self if self.cp is None else self.model_copy(update={"cp": None})


# ---------------------------------------------------------------- a solve


class LLMSettings(BaseModel):
    """Per-solve LLM settings (``config.llm``); a field left unset takes the server's ``TENSORCOORD_LLM_*``
    variable, else the default that follows from the model's name (``app.llm.settings.resolve``)."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    profile: str | None = Field(
        default=None, pattern=r"^[A-Za-z0-9_.-]{1,64}$", description="a profile of TENSORCOORD_LLM_PROFILES"
    )
    model: str | None = None
    temperature: float | None = Field(default=None, ge=0.0, le=2.0, description="not sent to reasoning models")
    max_completion_tokens: int | None = Field(
        default=None,
        ge=16,
        le=200_000,
        validation_alias=AliasChoices("max_completion_tokens", "max_tokens"),
        description="the first answer's token budget (max_tokens is accepted as its old name); default: from the "
        "answer's size, about 6 per step of the horizon plus 100, more for reasoning models",
    )
    reasoning_effort: Literal["minimal", "low", "medium", "high"] | None = None
    structured_output: bool | None = Field(
        default=None, description="send a strict JSON schema (response_format); default on for OpenAI and Azure"
    )
    timeout: float | None = Field(default=None, gt=0, le=600)
    retries: int | None = Field(default=None, ge=0, le=10)
    concurrency: int | None = Field(default=None, ge=1, le=256)
    max_total_tokens: int | None = Field(
        default=None, ge=1, description="per job: the loop stops before an iteration that would pass it"
    )
    max_cost_usd: float | None = Field(
        default=None, gt=0, description="per job, US dollars: the loop stops before an iteration that would pass it"
    )
    cache: Literal["off", "read", "write", "readwrite"] = Field(
        default="off", description="recorded answers: read replays only, write records, readwrite both"
    )


# The repair's default time limit: the refinement uses all of it. At scale (above LARGE_REPAIR_AGENTS) a whole
# solve should take at most about twice lacam3's first solution plus 2 s (random-64-64-10 at 1000 agents: 9.4 s),
# so there the limit only bounds LaCAM's first solution (LARGE_REPAIR_SECONDS_PER_AGENT: 20 s at 1000 agents,
# 200 s at 10,000), and what follows it (restarts, collision repair, refinement) gets LARGE_REFINE_SHARE of the
# time the first solution took (at least half a second: app.core.mapf.repair) (docs/configuration.md).
REPAIR_SECONDS = 7.0
LARGE_REPAIR_AGENTS = 500
LARGE_REPAIR_SECONDS_PER_AGENT = 0.02
LARGE_REFINE_SHARE = 0.2


class SolveConfig(AnalysisParams):
    """How a solve runs (see :mod:`app.core.loop.refine`); the analysis parameters apply to every iteration."""

    planner: Literal["builtin", "openai", "azure"] = "builtin"
    method: Literal["tensor_coord", "independent", "round_robin", "joint"] = "tensor_coord"
    max_iterations: int = Field(default=5, ge=1, le=50)
    detector: Literal["exact", "residual", "union"] = "exact"
    repair: Literal["auto", "cbs", "lacam", "none"] = "auto"
    repair_time_limit: float | None = Field(
        default=None,
        gt=0.0,
        le=600.0,
        description=f"seconds repair may take, the refinement using all of them; default {REPAIR_SECONDS:g}, and "
        f"above {LARGE_REPAIR_AGENTS} agents {LARGE_REPAIR_SECONDS_PER_AGENT:g} per agent for LaCAM's first "
        f"solution, then {LARGE_REFINE_SHARE:g} of its time for the refinement (repair_seconds, refine_share)",
    )
    noise: float = Field(default=0.0, ge=0.0, le=1.0, description="built-in planner only: chance to ignore constraints")
    fallback: Literal["wait", "builtin"] = "wait"
    max_constraints_per_agent: int = Field(default=15, ge=0, le=100)
    keep_cp_factors: bool = Field(
        default=False,
        description="keep the CP factors of every analysis in the "
        "result (agents x R*, R* >= N: N^2 numbers each); else `analysis.cp` is null",
    )
    llm: LLMSettings = Field(default_factory=LLMSettings)
    analysis: Literal["auto", "inline", "after", "none"] = Field(
        default="auto",
        description="when the CP rank search runs: 'inline' in every iteration; 'after' only on the final plans, "
        "once they are out (the iterations get the exact part and Tucker); 'none' never; 'auto': 'after' above "
        "analysis_after_agents agents with the exact detector, else 'inline'",
    )
    analysis_after_agents: int = Field(
        default=200,
        ge=1,
        le=10**6,
        description="'auto' analysis: above this many agents the analysis follows the plans",
    )
    cp_max_agents: int = Field(
        default=500,
        ge=1,
        le=10**6,
        description="above this many agents the final plans' CP rank search is skipped (R* >= N: N x R* numbers per "
        "factor), said so in cp_rank_message",
    )

    @model_validator(mode="after")
    def _analysis_for_the_detector(self) -> SolveConfig:
        if self.analysis in ("after", "none") and self.detector != "exact":
            raise ValueError(
                f"analysis: the '{self.detector}' detector reads the CP analysis of every iteration; "
                f"analysis '{self.analysis}' leaves it out (use 'inline' or 'auto')"
            )
        return self

    def analysis_params(self) -> AnalysisParams:
        return AnalysisParams(**{name: getattr(self, name) for name in AnalysisParams.model_fields})

    def repair_seconds(self, n_agents: int) -> float:
        """The repair's time limit for ``n_agents``: ``repair_time_limit``, or its default for that size."""
        if self.repair_time_limit is not None:
            return self.repair_time_limit
        if n_agents > LARGE_REPAIR_AGENTS:
            return min(600.0, LARGE_REPAIR_SECONDS_PER_AGENT * n_agents)
        return REPAIR_SECONDS

    def refine_share(self, n_agents: int) -> float | None:
        """What the repair does after LaCAM's first solution may take, as a share of the time that took (None:
        the rest of the time limit): bounded only by default above ``LARGE_REPAIR_AGENTS`` agents."""
        if self.repair_time_limit is not None or n_agents <= LARGE_REPAIR_AGENTS:
            return None
        return LARGE_REFINE_SHARE

    def analysis_mode(self, n_agents: int) -> Literal["inline", "after", "none"]:
        """When the CP rank search of a solve of ``n_agents`` runs (``analysis`` with 'auto' resolved)."""
        if self.analysis != "auto":
            return self.analysis
        return "after" if n_agents > self.analysis_after_agents and self.detector == "exact" else "inline"


class PlannerCallSummary(BaseModel):
    """One planner call without its texts: what an iteration's default document lists."""

    agent_id: str
    planner: str
    model: str | None = None  # the LLM's model or deployment name
    iteration: int = 1
    latency_ms: float = 0.0
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    reasoning_tokens: int | None = None  # of the completion tokens, those an endpoint reports as reasoning
    cached_tokens: int | None = None  # of the prompt tokens, those an endpoint reports as read from its cache
    cost_usd: float | None = None  # from the profile's prices; None without prices (or for the built-in planner)
    profile: str | None = None  # the LLM profile (app.llm.profiles) the call was made with
    replayed: bool = False  # every answer of the call came from the recorded answers (config.llm.cache)
    retries: int = 0
    error: str | None = None  # what made the call fall back (None: its plan is the planner's)
    # every kind of error the call met, once each, in order (timeout, truncated, invalid_answer, ...; see
    # docs/configuration.md), also when a retry then succeeded; the last one is the fallback's when there is one
    error_kinds: list[str] = Field(default_factory=list)
    fallback: Literal["wait", "builtin"] | None = None
    valid: bool = True

    @field_validator("error_kinds", mode="before")
    @classmethod
    def _none_is_empty(cls, value):
        return [] if value is None else value  # a call stored before the kinds were


class PlannerCall(PlannerCallSummary):
    """The record of one planner call with the prompt sent and the answer read (None for the built-in planner,
    which takes no prompt). The API key is never part of it."""

    prompt: str | None = None
    response: str | None = None

    def summary(self) -> PlannerCallSummary:
        return PlannerCallSummary(**{name: getattr(self, name) for name in PlannerCallSummary.model_fields})


class IterationBase(BaseModel):
    """What an iteration document always holds. ``index`` counts from 1.

    The joint plan's :class:`Analysis` (made with the instance) holds the plans, positions, exact conflicts,
    success and invalid actions; the fields of the same names are read from it, so each is stored once.
    """

    index: int
    analysis: Analysis
    detected: int  # what the configured detector counted: the loop's stopping signal
    planner_calls: list[PlannerCallSummary]  # one per agent replanned
    timings: dict[str, float]
    replanned: list[str] = Field(default_factory=list)  # the agents asked this iteration; the others kept their plans
    prompt_tokens: int = 0  # summed over this iteration's planner calls (0 for the built-in planner)
    completion_tokens: int = 0
    cost_usd: float | None = None  # summed over the calls with a cost; None when none has one
    priorities: dict[str, int] = Field(default_factory=dict)  # raised priority levels in force next (0 if absent)
    raised: list[tuple[str, str]] = Field(default_factory=list)  # (agent, agent it outranks) order changes so far

    # Read from the analysis; the full document repeats them at its top level, the default one does not.
    @property
    def plans(self) -> dict[str, list[str]]:
        return dict(zip(self.analysis.agent_ids, self.analysis.actions))

    @property
    def positions(self) -> list[list[list[int]]]:
        return self.analysis.positions or []

    @property
    def conflicts(self) -> list[Conflict]:
        return self.analysis.conflicts or []

    @property
    def residual_conflicts(self) -> list[ResidualConflict]:
        return self.analysis.residual_conflicts

    @computed_field
    @property
    def n_conflicts(self) -> int:
        return len(self.conflicts)

    @computed_field
    @property
    def n_vertex(self) -> int:
        return self.analysis.vertex_conflicts or 0

    @computed_field
    @property
    def n_swap(self) -> int:
        return self.analysis.swap_conflicts or 0

    @computed_field
    @property
    def n_residual(self) -> int:
        return len(self.analysis.residual_conflicts) + self.analysis.residual_conflicts_omitted

    @computed_field
    @property
    def success(self) -> dict[str, bool]:
        return dict(self.analysis.success.agents) if self.analysis.success else {}

    @computed_field
    @property
    def invalid_actions(self) -> list[InvalidAction]:
        return self.analysis.invalid_actions or []


class IterationRecord(IterationBase):
    """Everything one iteration did (the full document, ``detail=full``): its constraints with their
    reserved paths and texts, its planner calls with their prompts and answers, and the analysis with its CP
    factors (when the solve kept them: ``keep_cp_factors``)."""

    planner_calls: list[PlannerCall]  # type: ignore[assignment]  # pydantic narrows the field; lists are invariant
    constraints: list[Constraint]  # what the agents were given this iteration
    next_constraints: list[Constraint]  # all constraints in force for the next iteration

    @computed_field
    @property
    def plans(self) -> dict[str, list[str]]:
        return super().plans

    @computed_field
    @property
    def positions(self) -> list[list[list[int]]]:
        return super().positions

    @computed_field
    @property
    def conflicts(self) -> list[Conflict]:
        return super().conflicts

    @computed_field
    @property
    def residual_conflicts(self) -> list[ResidualConflict]:
        return super().residual_conflicts


class RepairReport(BaseModel):
    """What repair did (:mod:`app.core.mapf.repair`): ``method`` is the step that produced the final plans."""

    method: Literal["none", "cbs", "local", "neighborhood", "lacam", "lns2", "prioritized"]
    solved: bool
    changed_agents: list[str]
    sum_of_costs_before: int
    sum_of_costs_after: int
    nodes_expanded: int = 0
    seconds: float = 0.0
    message: str = ""
    # the final plans end within the instance's horizon (always, when it is hard; a soft horizon's plans
    # may go on: then ``solved`` is judged at their length)
    fits_horizon: bool = True


def total_cost(costs) -> float | None:
    """The sum of the costs that are known, or None when none is (no prices)."""
    known = [c for c in costs if c is not None]
    return sum(known) if known else None


class SolveResult(BaseModel):
    instance: dict[str, Any]
    config: SolveConfig
    final_plans: dict[str, list[str]]
    converged: bool  # the loop reached zero exact conflicts by itself
    repaired: bool  # repair changed the final plans
    best_iteration: int
    final_analysis: Analysis  # of the final plans: the best iteration's, or the repaired plans'
    repair: RepairReport | None
    iterations: list[IterationRecord]
    loop_stopped: str | None = None  # why the tensor_coord loop stopped (app.core.loop.refine.loop_stop)
    # the final plans' CP analysis: "pending" while it follows the plans (SolveConfig.analysis), "skipped" when
    # left out (analysis_message says why), "failed" when it raised
    analysis_status: Literal["pending", "done", "skipped", "failed"] = "done"
    analysis_message: str | None = None
    timings: dict[str, float] = Field(default_factory=dict)  # seconds per stage (app.core.loop.refine)

    def __repr__(self) -> str:
        # Short: asyncio.run (Python 3.11) formats its main task, result included, when it closes; the full
        # repr of a 200-agent result took seconds.
        return (
            f"SolveResult(converged={self.converged}, repaired={self.repaired}, conflict_free={self.conflict_free}, "
            f"best_iteration={self.best_iteration}, iterations={len(self.iterations)})"
        )

    @computed_field
    @property
    def conflict_free(self) -> bool:
        return bool(self.final_analysis.conflict_free)

    @computed_field
    @property
    def success(self) -> bool:
        return bool(self.final_analysis.success and self.final_analysis.success.joint)

    @computed_field
    @property
    def final_conflicts(self) -> list[Conflict]:
        return self.final_analysis.conflicts or []

    @computed_field
    @property
    def final_cc(self) -> float | None:
        return self.final_analysis.cc

    @computed_field
    @property
    def final_cp_rank(self) -> int | None:
        return self.final_analysis.cp_rank

    @computed_field
    @property
    def sum_of_costs(self) -> int:
        return self.final_analysis.sum_of_costs or 0

    @computed_field
    @property
    def makespan(self) -> int:
        return self.final_analysis.makespan or 0

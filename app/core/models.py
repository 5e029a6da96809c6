"""The models every stage shares: analysis parameters, solve configuration, iteration records, repair reports
and results. The CLI, the service, the storage and the dashboard all speak these.

They live here, apart from the code that fills them (refine, cbs, the planners), so that every module can
import them without importing each other.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from .domain import ACTIONS
from .constraints import Constraint
from .simulate import Conflict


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
        default=None, description="Tucker ranks (P, Q, S), each at least 1 and at most its mode allows "
        "(app.core.tensor.tucker_rank_problem); default (min(N, 3), min(T, 4), min(K, 3))")


class LLMSettings(BaseModel):
    """Per-solve LLM settings; unset fields fall back to the environment (TENSORCOORD_LLM_*)."""

    model_config = ConfigDict(extra="forbid")

    model: str | None = None
    temperature: float | None = Field(default=None, ge=0.0, le=2.0)
    max_tokens: int | None = Field(default=None, ge=16, le=32768)
    timeout: float | None = Field(default=None, gt=0, le=600)
    retries: int | None = Field(default=None, ge=0, le=10)
    concurrency: int | None = Field(default=None, ge=1, le=256)


class SolveConfig(AnalysisParams):
    """How a solve runs (see :mod:`app.core.refine`); the analysis parameters apply to every iteration."""

    planner: Literal["builtin", "openai", "azure"] = "builtin"
    method: Literal["tensor_coord", "independent", "round_robin", "joint"] = "tensor_coord"
    max_iterations: int = Field(default=5, ge=1, le=50)
    detector: Literal["exact", "residual", "union"] = "exact"
    repair: Literal["cbs", "none"] = "cbs"
    noise: float = Field(default=0.0, ge=0.0, le=1.0, description="built-in planner only: chance to ignore constraints")
    fallback: Literal["wait", "builtin"] = "wait"
    max_constraints_per_agent: int = Field(default=15, ge=0, le=100)
    llm: LLMSettings = Field(default_factory=LLMSettings)

    def analysis_params(self) -> AnalysisParams:
        return AnalysisParams(**{name: getattr(self, name) for name in AnalysisParams.model_fields})


class PlannerCall(BaseModel):
    """The record of one planner call. The API key is never part of it."""

    agent_id: str
    planner: str
    iteration: int = 1
    prompt: str | None = None
    response: str | None = None
    latency_ms: float = 0.0
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    retries: int = 0
    error: str | None = None
    fallback: Literal["wait", "builtin"] | None = None
    valid: bool = True


class IterationRecord(BaseModel):
    """Everything one iteration did. ``index`` counts from 1."""

    index: int
    plans: dict[str, list[str]]
    positions: list[list[tuple[int, int]]]
    conflicts: list[Conflict]
    residual_conflicts: list[dict[str, Any]]
    n_conflicts: int
    n_vertex: int
    n_swap: int
    n_residual: int
    detected: int  # what the configured detector counted: the loop's stopping signal
    success: dict[str, bool]
    invalid_actions: list[dict[str, Any]]
    analysis: dict[str, Any]  # the Analysis JSON of this joint plan (cc, cp_rank, rank_curve, rho, tucker, ...)
    constraints: list[Constraint]  # what the agents were given this iteration
    next_constraints: list[Constraint]  # all constraints in force for the next iteration
    planner_calls: list[PlannerCall]
    timings: dict[str, float]


class RepairReport(BaseModel):
    method: Literal["cbs", "prioritized", "none"]
    solved: bool
    changed_agents: list[str]
    sum_of_costs_before: int
    sum_of_costs_after: int
    nodes_expanded: int = 0
    seconds: float = 0.0
    message: str = ""


class SolveResult(BaseModel):
    instance: dict[str, Any]
    config: SolveConfig
    final_plans: dict[str, list[str]]
    converged: bool  # the loop reached zero exact conflicts by itself
    repaired: bool  # repair changed the final plans
    conflict_free: bool
    success: bool
    best_iteration: int
    final_conflicts: list[Conflict]
    final_cc: float | None
    final_cp_rank: int | None
    sum_of_costs: int
    makespan: int
    repair: RepairReport | None
    iterations: list[IterationRecord]

"""The refinement loop (paper Algorithm 1), the baselines, and the models of a solve.

The models below are the contract shared by the CLI, the service, the storage and the dashboard.
"""

from __future__ import annotations

from typing import Any, Awaitable, Callable, Literal

from pydantic import BaseModel, ConfigDict, Field

from .constraints import Constraint
from .domain import Instance
from .planners.base import Planner, PlannerCall
from .simulate import Conflict


class LLMSettings(BaseModel):
    """Per-solve LLM settings; unset fields fall back to the environment (TENSORCOORD_LLM_*)."""

    model_config = ConfigDict(extra="forbid")

    model: str | None = None
    temperature: float | None = Field(default=None, ge=0.0, le=2.0)
    max_tokens: int | None = Field(default=None, ge=16, le=32768)
    timeout: float | None = Field(default=None, gt=0, le=600)
    retries: int | None = Field(default=None, ge=0, le=10)
    concurrency: int | None = Field(default=None, ge=1, le=256)


class SolveConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    planner: Literal["builtin", "openai", "azure"] = "builtin"
    method: Literal["tensor_coord", "independent", "round_robin", "joint"] = "tensor_coord"
    max_iterations: int = Field(default=5, ge=1, le=50)
    detector: Literal["exact", "residual", "union"] = "exact"
    repair: Literal["cbs", "none"] = "cbs"
    gamma: float = Field(default=0.8, gt=1 / 7, lt=1.0)
    epsilon: float = Field(default=0.1, gt=0.0, lt=1.0)
    tau: float = Field(default=0.15, ge=0.0)
    tucker_ranks: tuple[int, int, int] | None = None
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    noise: float = Field(default=0.0, ge=0.0, le=1.0, description="built-in planner only: chance to ignore constraints")
    fallback: Literal["wait", "builtin"] = "wait"
    max_constraints_per_agent: int = Field(default=15, ge=0, le=100)
    llm: LLMSettings = Field(default_factory=LLMSettings)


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


ProgressCallback = Callable[[IterationRecord], Awaitable[None] | None]


async def solve(
    instance: Instance,
    config: SolveConfig | None = None,
    *,
    planner: Planner | None = None,
    progress: ProgressCallback | None = None,
    resume_from: list[IterationRecord] | None = None,
) -> SolveResult:
    """Run ``config.method`` on ``instance`` and return the result.

    ``planner`` defaults to the one ``config.planner`` names. ``progress`` is called (and awaited when it
    returns an awaitable) after every iteration. ``resume_from`` continues after already recorded
    iterations. Cancelling the task cancels outstanding planner calls.
    """
    raise NotImplementedError

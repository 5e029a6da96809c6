"""The planner protocol: one agent's problem and constraints in, T actions out, plus a record of the call."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

from pydantic import BaseModel

from ..constraints import Constraint
from ..domain import Instance


@dataclass(frozen=True)
class AgentProblem:
    """What a planner is asked: plan ``agent_id`` of ``instance`` for ``horizon`` steps under ``constraints``.

    ``reserved`` holds the positions over time (T+1 cells each) of agents planned before this one, for the
    round-robin baseline; the tensor-coord loop leaves it empty and speaks through constraints only.
    """

    instance: Instance
    agent_id: str
    horizon: int
    constraints: tuple[Constraint, ...] = ()
    reserved: dict[str, tuple[tuple[int, int], ...]] = field(default_factory=dict)
    iteration: int = 1
    seed: int = 0

    @property
    def agent(self):
        return self.instance.agent(self.agent_id)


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


class PlanResult(BaseModel):
    actions: list[str]
    call: PlannerCall


@runtime_checkable
class Planner(Protocol):
    """Every planner: ``plan`` one agent; ``plan_joint`` all agents in one request (baseline B3)."""

    name: str

    async def plan(self, problem: AgentProblem) -> PlanResult: ...

    async def plan_joint(self, problems: list[AgentProblem]) -> list[PlanResult]: ...

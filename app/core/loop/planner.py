"""The planner protocol: one agent's problem and constraints in, T actions out, plus a record of the call."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from pydantic import BaseModel

from app.core.domain import Instance
from app.core.loop.constraints import Constraint
from app.core.models import PlannerCall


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


class PlannerFailure(Exception):
    """A planner that cannot plan at all: the endpoint refused the key, the model or the request, or no call of
    the first iteration reached it. The solve fails with this message: no fallback plan stands in for it and
    no repair runs over it."""


# The kinds of error (``PlannerCall.error_kinds``) of a request that never got an answer, once retries are spent.
TRANSPORT_ERRORS = frozenset({"timeout", "connection", "server_error", "rate_limited"})


def check_reached(calls: list[PlannerCall]) -> None:
    """Raise :class:`PlannerFailure` when every call fell back for want of an answer from the endpoint."""
    lost = [c for c in calls if c.fallback is not None and c.error_kinds and c.error_kinds[-1] in TRANSPORT_ERRORS]
    if calls and len(lost) == len(calls):
        raise PlannerFailure(f"no planner call of the first iteration reached the endpoint: {lost[0].error}")


class PlanResult(BaseModel):
    actions: list[str]
    call: PlannerCall


@runtime_checkable
class Planner(Protocol):
    """Every planner: ``plan`` one agent; ``plan_joint`` all agents in one request (baseline B3)."""

    name: str

    async def plan(self, problem: AgentProblem) -> PlanResult: ...

    async def plan_joint(self, problems: list[AgentProblem]) -> list[PlanResult]: ...

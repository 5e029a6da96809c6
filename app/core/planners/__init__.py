"""Planners: the protocol, the built-in space-time A* planner and the OpenAI-compatible LLM planner."""

from __future__ import annotations

from ..models import SolveConfig
from .base import AgentProblem, Planner, PlannerCall, PlanResult
from .builtin import BuiltinPlanner
from .llm import LLMEnvironment, LLMPlanner

__all__ = ["AgentProblem", "BuiltinPlanner", "LLMEnvironment", "Planner", "PlannerCall", "PlanResult", "make_planner"]


def make_planner(config: SolveConfig, llm_environment: LLMEnvironment | None = None) -> Planner:
    """The planner ``config.planner`` names: ``builtin`` (with ``config.noise``), ``openai`` or ``azure``
    (with ``config.llm`` over ``llm_environment``, by default this process' environment read now)."""
    if config.planner == "builtin":
        return BuiltinPlanner(noise=config.noise)
    if config.planner in ("openai", "azure"):
        return LLMPlanner(config.llm, kind=config.planner, fallback=config.fallback, environment=llm_environment)
    raise ValueError(f"planner: '{config.planner}' is not a planner (expected builtin, openai or azure)")

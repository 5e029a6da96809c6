"""Planners: the protocol, the built-in space-time A* planner and the OpenAI-compatible LLM planner."""

from __future__ import annotations

from ..models import SolveConfig
from .base import AgentProblem, Planner, PlannerCall, PlanResult
from .builtin import BuiltinPlanner
from .llm import LLMPlanner

__all__ = ["AgentProblem", "BuiltinPlanner", "Planner", "PlannerCall", "PlanResult", "make_planner"]


def make_planner(config: SolveConfig) -> Planner:
    """The planner ``config.planner`` names: ``builtin`` (with ``config.noise``), ``openai`` or ``azure``."""
    if config.planner == "builtin":
        return BuiltinPlanner(noise=config.noise)
    if config.planner in ("openai", "azure"):
        return LLMPlanner(config.llm, kind=config.planner, fallback=config.fallback)
    raise ValueError(f"planner: '{config.planner}' is not a planner (expected builtin, openai or azure)")

"""Planners: the protocol, the built-in space-time A* planner and the OpenAI-compatible LLM planner."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .base import AgentProblem, Planner, PlannerCall, PlanResult
from .builtin import BuiltinPlanner

if TYPE_CHECKING:
    from ..refine import SolveConfig

__all__ = ["AgentProblem", "BuiltinPlanner", "Planner", "PlannerCall", "PlanResult", "make_planner"]


def make_planner(config: "SolveConfig") -> Planner:
    """The planner ``config.planner`` names: ``builtin`` (with ``config.noise``), ``openai`` or ``azure``."""
    if config.planner == "builtin":
        return BuiltinPlanner(noise=config.noise)
    if config.planner in ("openai", "azure"):
        try:
            from .llm import LLMPlanner
        except ImportError as exc:
            raise RuntimeError(
                f"planner '{config.planner}' needs app.core.planners.llm, which could not be imported: {exc}"
            ) from exc
        return LLMPlanner(config.llm, kind=config.planner, fallback=config.fallback)
    raise ValueError(f"planner: '{config.planner}' is not a planner (expected builtin, openai or azure)")

"""Request bodies and their OpenAPI examples."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema, model_validator

from app.core.models import AnalysisParams, SolveConfig
from app.core.tensor import tucker_rank_problem


EXAMPLE_INSTANCE = {
    "name": "two-robots",
    "grid": {"width": 5, "height": 5, "obstacles": [[2, 2]]},
    "horizon": 12,
    "agents": [
        {"id": "r0", "start": [0, 0], "pickups": [[1, 3]], "goal": [4, 4]},
        {"id": "r1", "start": [4, 0], "goal": [0, 4]},
    ],
}


class SolveRequest(BaseModel):
    """Either an ``instance`` or a ``preset`` (with its ``seed``), and the solve's ``config``."""

    model_config = ConfigDict(extra="forbid")

    instance: dict[str, Any] | None = Field(default=None, description="instance JSON (DESIGN section 4)")
    preset: str | None = Field(default=None, max_length=64, description="a preset name, see GET /presets")
    seed: int | None = Field(default=None, ge=0, le=2**31 - 1, description="the preset's seed (default 0)")
    config: SolveConfig = Field(default_factory=SolveConfig)

    @model_validator(mode="after")
    def _one_source(self) -> "SolveRequest":
        if (self.instance is None) == (self.preset is None):
            raise ValueError("give exactly one of 'instance' and 'preset'")
        if self.instance is not None and self.seed is not None:
            raise ValueError("'seed' chooses a preset's instance; leave it out with 'instance'")
        problem = tucker_rank_problem(self.config.tucker_ranks)
        if problem:
            raise ValueError(f"config.{problem}")
        return self


SOLVE_EXAMPLES = {
    "preset": {
        "summary": "A preset of the paper, built-in planner",
        "value": {"preset": "hard", "seed": 3, "config": {"max_iterations": 5}},
    },
    "instance": {
        "summary": "An instance of your own",
        "value": {"instance": EXAMPLE_INSTANCE, "config": {"planner": "builtin", "detector": "exact", "repair": "cbs"}},
    },
    "llm": {
        "summary": "An OpenAI-compatible model (key and endpoint from the server's environment)",
        "value": {
            "preset": "medium",
            "seed": 1,
            "config": {"planner": "openai", "max_iterations": 3, "llm": {"model": "gpt-4o-mini", "temperature": 0.2}},
        },
    },
}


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


ANALYZE_EXAMPLES = {
    "with_instance": {
        "summary": "A joint plan with its instance (exact conflicts, success, detector scores)",
        "value": {
            "plans": {
                "r0": ["move-N", "move-N", "move-N", "move-E", "pick-up", "move-N", "move-E", "move-E", "move-E",
                       "put-down"],
                "r1": ["move-N", "move-N", "move-N", "move-N", "move-W", "move-W", "move-W", "move-W"],
            },
            "instance": EXAMPLE_INSTANCE,
            "params": {"gamma": 0.8, "epsilon": 0.1, "tau": 0.15, "seed": 0},
        },
    },
    "plans_only": {
        "summary": "Plans alone, as lists in agent order (tensor analysis only)",
        "value": {"plans": [["move-E", "move-E", "wait"], ["move-W", "wait", "move-N"]]},
    },
}

"""Tensor-Coord core: pure functions and models, no web, database or HTTP code.

The shared base lives here (domain, simulate, instances, grid, models); the three parts in their packages:
``tensor`` (the plan tensors and their algebra), ``mapf`` (the multi-agent path-finding engines) and ``loop``
(the refinement loop, its constraints and planners). The names below load on first use, so importing one
part does not load the others.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "ACTIONS": "app.core.domain",
    "DomainError": "app.core.domain",
    "Instance": "app.core.domain",
    "JointPlan": "app.core.domain",
    "parse_instance": "app.core.domain",
    "parse_joint_plan": "app.core.domain",
    "PRESETS": "app.core.instances",
    "load_movingai": "app.core.instances",
    "parse_movingai": "app.core.instances",
    "preset": "app.core.instances",
    "SimulationResult": "app.core.simulate",
    "simulate": "app.core.simulate",
    "Analysis": "app.core.models",
    "analyze": "app.core.tensor.analysis",
}

__all__ = [
    "ACTIONS",
    "Analysis",
    "DomainError",
    "Instance",
    "JointPlan",
    "PRESETS",
    "SimulationResult",
    "analyze",
    "load_movingai",
    "parse_instance",
    "parse_joint_plan",
    "parse_movingai",
    "preset",
    "simulate",
]

if TYPE_CHECKING:
    from app.core.domain import ACTIONS, DomainError, Instance, JointPlan, parse_instance, parse_joint_plan
    from app.core.instances import PRESETS, load_movingai, parse_movingai, preset
    from app.core.models import Analysis
    from app.core.simulate import SimulationResult, simulate
    from app.core.tensor.analysis import analyze


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'app.core' has no attribute '{name}'")
    return getattr(importlib.import_module(_EXPORTS[name]), name)

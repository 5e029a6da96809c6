"""Tensor-Coord core: pure functions and models, no web, database or HTTP code."""

from .analysis import Analysis, analyze
from .domain import ACTIONS, DomainError, Instance, JointPlan, parse_instance, parse_joint_plan
from .instances import PRESETS, load_movingai, parse_movingai, preset
from .simulate import SimulationResult, simulate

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

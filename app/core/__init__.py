"""Tensor-Coord core: pure functions and models, no web, database or HTTP code."""

from .domain import ACTIONS, DomainError, Instance, JointPlan, parse_instance, parse_joint_plan
from .simulate import SimulationResult, simulate

__all__ = [
    "ACTIONS",
    "DomainError",
    "Instance",
    "JointPlan",
    "SimulationResult",
    "parse_instance",
    "parse_joint_plan",
    "simulate",
]

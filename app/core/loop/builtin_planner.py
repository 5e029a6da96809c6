"""The built-in planner: space-time A* that obeys the structured constraints (needs no LLM).

How each constraint kind is read:

- ``avoid``: a forbidden (cell, t): the agent is not at ``cell`` at time ``t`` (t = 0 is the start and is
  ignored: nothing can change it). Among equally short plans, the one that also keeps off ``cell`` at
  ``t - 1`` and ``t + 1`` is preferred: the named agent is usually there a step before or after, and
  dodging into its way only moves the conflict by one step.
- ``stagger``: no move from outside ``region`` into a region cell arriving before time ``t``; an agent
  already inside may stay or move within it.
- ``reserve``: the other agent's cells over the window are taken at their timesteps (vertex rules), and
  stepping into the cell it is leaving while it steps into ours is forbidden (swap rules).
- ``synchronize``: advice only, no hard effect. The boundary names no cell and no action; any plan of the
  right length "completes its phase" somewhere, so there is nothing exact to enforce.

``reserved`` paths (the round-robin baseline) are obstacles in space-time: vertex and swap rules, and each
reserved agent's final cell from its arrival on (prioritized planning).

When no plan meets everything within the horizon the planner relaxes, in this order, and says so in the
call's ``error``: keep only the ``reserve`` constraints, then drop the constraints (keep reserved paths),
then drop the reserved paths too, then the best
effort: the shortest plan ignoring the horizon, cut to the horizon (or wait-only when the task cannot be
reached at all). ``valid`` is True when the returned plan completes the agent's task within the horizon.

``noise`` emulates an imperfect LLM: with that probability per call the constraints and reserved paths are
ignored, and ties between equally good plans are broken at random. The draws are seeded by
(problem.seed, agent, iteration), so a run is reproducible.
"""

from __future__ import annotations

import asyncio
import functools
import random
import time
from collections import Counter
from dataclasses import replace

from app.core.grid import UNREACHABLE, GridIndex, Task, grid_index
from app.core.loop.constraints import Constraint
from app.core.loop.planner import AgentProblem, PlannerCall, PlanResult
from app.core.mapf.astar import PathResult, SpaceTimeRules, plan_path, shortest_length
from app.core.simulate import simulate, single_agent_instance


class BuiltinPlanner:
    """Space-time A* over (cell, t, pickups collected); see the module docstring for the rules."""

    name = "builtin"

    def __init__(self, noise: float = 0.0):
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"noise: {noise} is not a probability in [0, 1]")
        self.noise = noise

    async def plan(self, problem: AgentProblem) -> PlanResult:
        return await asyncio.to_thread(self.plan_now, problem)

    async def plan_joint(self, problems: list[AgentProblem]) -> list[PlanResult]:
        """Baseline B3 with this planner: one pass of prioritized planning over all agents in the given
        order (each agent treats the plans made before it as reserved), which is what round-robin does."""
        return await asyncio.to_thread(self.plan_joint_now, problems)

    def plan_joint_now(self, problems: list[AgentProblem]) -> list[PlanResult]:
        results: list[PlanResult] = []
        reserved: dict[str, tuple[tuple[int, int], ...]] = {}
        for problem in problems:
            merged = {**problem.reserved, **reserved}
            result = self.plan_now(_with_reserved(problem, merged))
            results.append(result)
            reserved[problem.agent_id] = _positions(problem, result.actions)
        return results

    def plan_now(self, problem: AgentProblem) -> PlanResult:
        """The synchronous plan (the async ``plan`` runs this in a worker thread)."""
        started = time.perf_counter()
        rng = random.Random(f"{problem.seed}:{problem.agent_id}:{problem.iteration}") if self.noise > 0 else None
        ignore_all = rng is not None and rng.random() < self.noise
        index = grid_index(problem.instance.grid)
        task = Task.of(index, problem.agent)
        path, notes = _plan_with_relaxation(index, task, problem, rng, ignore_all)
        if path is None:
            actions, valid = _best_effort(index, task, problem.horizon, rng)
            notes.append(
                "no plan completes the task within the horizon: best effort, cut to the horizon"
                if actions.count("wait") < len(actions)
                else "the task cannot be reached: waiting"
            )
        else:
            actions, valid = path.actions, True
        call = PlannerCall(
            agent_id=problem.agent_id,
            planner=self.name,
            iteration=problem.iteration,
            latency_ms=(time.perf_counter() - started) * 1000.0,
            error="; ".join(notes) or None,
            valid=valid,
        )
        return PlanResult(actions=actions, call=call)


def _plan_with_relaxation(
    index: GridIndex, task: Task, problem: AgentProblem, rng: random.Random | None, ignore_all: bool
) -> tuple[PathResult | None, list[str]]:
    mine = [c for c in problem.constraints if c.agent == problem.agent_id]
    notes: list[str] = []
    if ignore_all:
        if mine or problem.reserved:
            notes.append("noise: ignored the constraints and reserved paths")
        return plan_path(index, task, problem.horizon, rng=rng), notes
    reservations = [c for c in mine if c.kind == "reserve"]
    attempts = [mine] + ([reservations] if reservations and len(reservations) < len(mine) else [])
    for given in attempts if mine else []:
        rules = constraint_rules(index, given, problem.reserved)
        path = plan_path(index, task, problem.horizon, rules, avoidance=near_others(index, given) or None, rng=rng)
        if path is not None:
            if given is not mine:
                notes.append(
                    f"dropped {len(mine) - len(given)} constraints, kept the {len(given)} reservations: "
                    "no plan meets them all within the horizon"
                )
            return path, notes
    if mine:
        notes.append(f"dropped {len(mine)} constraints: no plan meets them within the horizon")
    if problem.reserved:
        path = plan_path(index, task, problem.horizon, constraint_rules(index, [], problem.reserved), rng=rng)
        if path is not None:
            return path, notes
        notes.append("ignored the reserved paths: no plan avoids them within the horizon")
    return plan_path(index, task, problem.horizon, rng=rng), notes


def constraint_rules(
    index: GridIndex, constraints: list[Constraint], reserved: dict[str, tuple[tuple[int, int], ...]]
) -> SpaceTimeRules:
    """Space-time rules from structured constraints and reserved paths (``synchronize`` adds nothing)."""
    rules = SpaceTimeRules(index.ncells)
    inside = functools.partial(_inside, index)
    for c in constraints:
        if c.kind == "avoid" and c.cell is not None and c.t > 0 and inside(c.cell):
            rules.forbid_vertex(index.cell_id(c.cell), c.t)
        elif c.kind == "reserve":
            _reserve(rules, index, c)
        elif c.kind == "stagger" and c.t > 1:
            region = frozenset(index.cell_id(cell) for cell in c.region if inside(cell))
            if region:
                rules.forbid_entry(region, c.t)
    for path in reserved.values():
        if path:
            rules.reserve_path([index.cell_id(cell) for cell in path])
    return rules


def _reserve(rules: SpaceTimeRules, index: GridIndex, c: Constraint) -> None:
    cells = [index.cell_id(cell) if _inside(index, cell) else None for cell in c.path]
    for k, cell in enumerate(cells):
        if cell is None:
            continue
        if c.t + k > 0:
            rules.forbid_vertex(cell, c.t + k)
        following = cells[k + 1] if k + 1 < len(cells) else None
        if following is not None and following != cell:
            rules.forbid_edge(c.t + k, following, cell)


def near_others(index: GridIndex, constraints: list[Constraint]) -> dict[int, int]:
    """Soft costs for ties between equally short plans (``plan_path``'s ``avoidance``): each AVOID's cell one
    step before and after its timestep, where the agent it names is likely to be as well."""
    near: Counter[int] = Counter()
    for c in constraints:
        if c.kind == "avoid" and c.cell is not None and _inside(index, c.cell):
            near.update(s * index.ncells + index.cell_id(c.cell) for s in (c.t - 1, c.t + 1) if s > 0)
    return dict(near)


def _inside(index: GridIndex, cell: tuple[int, int]) -> bool:
    return 0 <= cell[0] < index.width and 0 <= cell[1] < index.height


def _best_effort(index: GridIndex, task: Task, horizon: int, rng: random.Random | None) -> tuple[list[str], bool]:
    """The shortest plan ignoring the horizon, cut to it; wait-only when the task is cut off entirely."""
    length = shortest_length(index, task)
    if length >= UNREACHABLE:
        return ["wait"] * horizon, False
    path = plan_path(index, task, length, rng=rng)
    assert path is not None, "a path of the shortest length exists"
    return path.actions[:horizon] + ["wait"] * max(0, horizon - length), False


def _positions(problem: AgentProblem, actions: list[str]) -> tuple[tuple[int, int], ...]:
    """The agent's cells at t = 0..T when it carries out ``actions`` alone."""
    alone = single_agent_instance(problem.instance, problem.agent_id)
    alone = alone.model_copy(update={"horizon": len(actions)})
    result = simulate(alone, {problem.agent_id: actions})
    return tuple((int(x), int(y)) for x, y in result.positions[0])


def _with_reserved(problem: AgentProblem, reserved: dict[str, tuple[tuple[int, int], ...]]) -> AgentProblem:
    return replace(problem, reserved=reserved)

"""Joint plans in lacam3's ``result.txt`` format, the one Kei18's mapf-visualizer reads.

Header lines ``key=value`` (``agents``, ``map_file``, ``solver``, ``solved``, ``soc``, ``soc_lb``, ``makespan``,
``makespan_lb``, ``sum_of_loss``, ``sum_of_loss_lb``, then ``comp_time`` in milliseconds and ``seed`` when
known), ``starts=`` and ``goals=`` as ``(x,y),`` lists, and after ``solution=`` one line per timestep
``t:(x,y),(x,y),...`` with every agent's cell, agent order. Coordinates are MovingAI's: x the column, y the row
from the top of the map (our y flipped, as on import). A solved plan is written up to its makespan, as lacam3
writes its solutions; an unsolved one (``solved=0``) to its horizon, where lacam3 writes no solution at all.
Reading such a file back is :func:`app.core.domain.parse_lacam_result`.
"""

from __future__ import annotations

import numpy as np

from app.core.domain import DomainError, Instance, JointPlan
from app.core.instances import start_goal_distances
from app.core.simulate import simulate


def lacam_result(
    instance: Instance,
    plans: JointPlan | dict | list,
    *,
    map_file: str | None = None,
    comp_time_ms: float | None = None,
    seed: int | None = None,
) -> str:
    """The text of a lacam3 ``result.txt`` for the joint plan on the instance (see the module docstring);
    ``map_file`` defaults to the instance's name. Instances with pickups are refused: the format has none."""
    with_pickups = next((a.id for a in instance.agents if a.pickups), None)
    if with_pickups is not None:
        raise DomainError("instance", f"lacam3's format has no pickups, and agent '{with_pickups}' has some")
    sim = simulate(instance, plans)
    height = instance.grid.height
    steps = sim.makespan if sim.success else sim.horizon
    positions = sim.positions[:, : steps + 1]  # (N, steps + 1, 2)
    starts = [a.start for a in instance.agents]
    goals = [a.goal for a in instance.agents]
    lower = start_goal_distances(instance.grid, starts, goals)
    at_goal = np.all(positions == np.asarray(goals)[:, None, :], axis=2)
    loss = int((~(at_goal[:, :-1] & at_goal[:, 1:])).sum())  # steps not spent waiting at the goal
    header = {
        "agents": len(instance.agents),
        "map_file": map_file or instance.name,
        "solver": "tensor-coord",
        "solved": int(sim.success),
        "soc": sim.sum_of_costs,
        "soc_lb": int(lower.sum()),
        "makespan": steps,
        "makespan_lb": int(lower.max()),
        "sum_of_loss": loss,
        "sum_of_loss_lb": int(lower.sum()),
    }
    if comp_time_ms is not None:
        header["comp_time"] = round(comp_time_ms)
    if seed is not None:
        header["seed"] = seed
    lines = [f"{key}={value}" for key, value in header.items()]
    lines.append("starts=" + _cells(starts, height))
    lines.append("goals=" + _cells(goals, height))
    lines.append("solution=")
    for t in range(steps + 1):
        lines.append(f"{t}:" + _cells(positions[:, t].tolist(), height))
    return "\n".join(lines) + "\n"


def _cells(cells, height: int) -> str:
    return "".join(f"({x},{height - 1 - y})," for x, y in cells)

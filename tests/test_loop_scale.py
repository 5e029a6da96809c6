"""The loop at scale: the built-in planner at noise 0 and the loop alone (no repair) reach zero exact conflicts
within 10 iterations on each shipped MovingAI map with 50 agents (the first rows of its random-1 scenario;
empty-8-8's has 32), replanning only the agents that need it.

The CP analysis of a 50-agent plan takes seconds and nothing the loop decides with the exact detector
depends on it (the reservations come from the simulated positions), so here the tensor part of each
iteration's analysis is that of the first two agents; conflicts, positions, success and costs are the whole
joint plan's, from the simulator, as in every solve.
"""

from __future__ import annotations

import pytest

from app.core.instances import MOVINGAI_MAPS, load_shipped_movingai
from app.core.loop import refine
from app.core.loop.refine import solve
from app.core.models import SolveConfig, Success
from app.core.simulate import simulate
from app.core.tensor.analysis import analyze_with_warm_start

AGENTS = {"empty-8-8": 32}  # its scenario has 32 rows; 50 on the other maps


def simulated_analysis(plans, instance, **options):
    """The analysis of the first two agents, with the simulation of the whole joint plan (and the two agents'
    warm start)."""
    ids = instance.agent_ids
    pair = instance.model_copy(update={"agents": instance.agents[:2]})
    tensor_part, warm_start = analyze_with_warm_start({aid: plans[aid] for aid in ids[:2]}, pair, **options)
    sim = simulate(instance, plans)
    return tensor_part.model_copy(
        update=dict(
            n_agents=len(ids),
            agent_ids=ids,
            actions=[list(plans[aid]) for aid in ids],
            positions=sim.positions.tolist(),
            conflicts=list(sim.conflicts),
            vertex_conflicts=sim.vertex_conflicts,
            swap_conflicts=sim.swap_conflicts,
            conflict_free=sim.conflict_free,
            success=Success(joint=sim.success, agents=dict(sim.agent_success)),
            invalid_actions=list(sim.invalid_actions),
            sum_of_costs=sim.sum_of_costs,
            makespan=sim.makespan,
        )
    ), warm_start


@pytest.fixture
def fast_analysis(monkeypatch):
    monkeypatch.setattr(refine, "analyze_with_warm_start", simulated_analysis)


@pytest.mark.slow
@pytest.mark.parametrize("map_name", MOVINGAI_MAPS)
async def test_the_loop_alone_converges_on_every_map_with_50_agents(fast_analysis, map_name):
    instance = load_shipped_movingai(map_name, AGENTS.get(map_name, 50))
    result = await solve(instance, SolveConfig(repair="none", max_iterations=10))
    records = result.iterations
    assert result.converged and result.conflict_free and result.repair is None, [r.n_conflicts for r in records]
    assert records[-1].n_conflicts == 0 and len(records) <= 10
    assert simulate(instance, result.final_plans).conflict_free
    # replanning only those that need it: every later iteration asks fewer agents than the first
    assert len(records[0].replanned) == len(instance.agents)
    assert all(len(r.planner_calls) == len(r.replanned) < len(instance.agents) for r in records[1:])
    assert sum(len(r.replanned) for r in records[1:]) < len(instance.agents) * (len(records) - 1) / 2

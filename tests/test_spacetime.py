"""The compiled space-time A* (app.core.mapf.spacetime) against the reference search and the Python A*.

Hard mode: the random rules of tests/test_astar.py's cases (without region entries, which only the Python
search knows) are written into a held table by its documented layout; the plan found must cost the reference
optimum, obey every rule and do the task by the simulator. Soft mode: real agents' paths are held; the plan
minimises weight x collisions + cost (checked against a plain sweep over timesteps), and the collisions the
table counts are exactly the simulator's conflicts of that agent with the others.
"""

from __future__ import annotations

import random

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_astar import Case

from app.core.domain import parse_instance
from app.core.grid import Task, grid_index
from app.core.instances import load_shipped_movingai
from app.core.mapf import spacetime
from app.core.mapf.astar import SpaceTimeRules, plan_path
from app.core.mapf.repair import repair
from app.core.mapf.spacetime import HeldTable, plan_around
from app.core.simulate import simulate
from app.experiments import independent_plans

_DIRECTION = {(0, 1): 0, (0, -1): 1, (1, 0): 2, (-1, 0): 3}  # N, S, E, W: the table's move layout


def within_horizon(case: Case) -> bool:
    """A case whose rules a held table can hold: no region entries, nothing forbidden after the horizon (a
    table's paths end there, resting agents included)."""
    return (
        not case.entries
        and all(t <= case.horizon for _, t in case.vertex)
        and all(since <= case.horizon for since in case.blocked.values())
    )


def held_rules(case: Case) -> HeldTable:
    """The case's vertex, swap and resting rules as counts in a held table."""
    held = HeldTable(case.index, case.horizon)
    cid, ncells = case.index.cell_id, case.index.ncells
    for cell, t in case.vertex:
        if 1 <= t <= case.horizon:  # the rules at t = 0 or after the horizon constrain no plan
            held.at[t * ncells + cid(cell)] += 1
    for cell, since in case.blocked.items():
        for t in range(max(since, 1), case.horizon + 1):
            held.at[t * ncells + cid(cell)] += 1
    for t, a, b in case.edges:  # no a -> b at t: someone makes the move b -> a then
        if t < case.horizon:
            held.moves[(t * ncells + cid(b)) * 4 + _DIRECTION[(a[0] - b[0], a[1] - b[1])]] += 1
    return held


def task_of(case: Case) -> Task:
    return Task(
        case.index.cell_id(case.start),
        tuple(case.index.cell_id(p) for p in case.pickups),
        case.index.cell_id(case.goal),
    )


@given(st.integers(0, 10**9))
@settings(max_examples=400, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_hard_mode_finds_the_reference_optimum_and_obeys_the_held_table(seed):
    case = Case(seed)
    if not within_horizon(case):
        return
    expected = case.reference_cost()
    held = held_rules(case)
    path = plan_around(case.index, task_of(case), case.horizon, held, cost_bound=case.cost_bound)
    assert (path is None) == (expected is None)
    if path is not None:
        assert path.cost == expected
        case.check_plan(path.cells, path.actions, path.cost)
        assert held.collisions(path.cells) == 0


@given(st.integers(0, 10**9))
@settings(max_examples=200, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_hard_mode_costs_what_the_python_search_costs_around_held_paths(seed):
    """Both searches around the same other agents' paths: the same optimal cost."""
    instance, held_ids = crowd(seed)
    index = grid_index(instance.grid)
    tasks = [Task.of(index, a) for a in instance.agents]
    held = HeldTable(index, instance.horizon)
    rules = SpaceTimeRules(index.ncells)
    for i in held_ids:
        cells = plan_path(index, tasks[i], instance.horizon).cells
        held.add(cells)
        rules.reserve_path(cells)
    compiled = plan_around(index, tasks[0], instance.horizon, held)
    python = plan_path(index, tasks[0], instance.horizon, rules)
    assert (compiled is None) == (python is None)
    if compiled is not None:
        assert compiled.cost == python.cost


def crowd(seed: int):
    """A random grid with up to 6 agents (pickups for some); agent 0 is the one planned, the others held."""
    r = random.Random(seed)
    width, height = r.randint(2, 6), r.randint(2, 6)
    cells = [(x, y) for x in range(width) for y in range(height)]
    obstacles = [c for c in cells if r.random() < 0.15]
    free = [c for c in cells if c not in obstacles]
    n = min(len(free), r.randint(2, 6))
    starts, goals = r.sample(free, n), r.sample(free, n)
    agents = [
        {
            "id": f"a{i}",
            "start": list(starts[i]),
            "goal": list(goals[i]),
            "pickups": [list(r.choice(free)) for _ in range(r.choice((0, 0, 1, 2)))],
        }
        for i in range(n)
    ]
    instance = parse_instance(
        {
            "name": "crowd",
            "horizon": r.randint(width + height + 4, 3 * (width + height)),
            "grid": {"width": width, "height": height, "obstacles": [list(c) for c in obstacles]},
            "agents": agents,
        }
    )
    index = grid_index(instance.grid)
    held_ids = [i for i in range(1, n) if plan_path(index, Task.of(index, instance.agents[i]), instance.horizon)]
    return instance, held_ids


def fewest_weighted(index, task: Task, horizon: int, held: HeldTable, weight: int) -> int | None:
    """min over plans of weight x collisions + cost, by a sweep over timesteps of the least collisions met to be
    at each (cell, stage), ending at the goal with only goal-lying pickups left and resting there."""
    h = index.heuristic(task)
    ncells = index.ncells
    layer = {(task.start, 0): 0}
    best = None
    for t in range(horizon + 1):
        for (c, s), met in layer.items():
            if c == task.goal and s >= h.trail and t + h.finish(s) <= horizon:
                resting = sum(int(held.at[u * ncells + c]) for u in range(t + 1, horizon + 1))
                value = t + weight * (met + resting)
                best = value if best is None else min(best, value)
        if t == horizon:
            break
        nxt: dict[tuple[int, int], int] = {}
        for (c, s), met in layer.items():
            ns = s + 1 if s < h.npickups and c == task.pickups[s] else s
            for n in index.around[c]:
                stage = ns if n == c else s
                hits = int(held.at[(t + 1) * ncells + n])
                if n != c:
                    hits += swap_hits(held, index, t, c, n)
                nxt[(n, stage)] = min(nxt.get((n, stage), 1 << 30), met + hits)
        layer = nxt
    return best


def swap_hits(held: HeldTable, index, t: int, a: int, b: int) -> int:
    """Held agents moving b -> a between t and t + 1."""
    dx, dy = a % index.width - b % index.width, a // index.width - b // index.width
    return int(held.moves[(t * index.ncells + b) * 4 + _DIRECTION[(dx, dy)]])


@given(st.integers(0, 10**9), st.sampled_from([1, 4, 1000]))
@settings(max_examples=200, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_soft_mode_minimises_weighted_collisions_and_counts_them_as_the_simulator(seed, weight):
    instance, held_ids = crowd(seed)
    index = grid_index(instance.grid)
    tasks = [Task.of(index, a) for a in instance.agents]
    held = HeldTable(index, instance.horizon)
    plans = {}
    for i in held_ids:
        alone = plan_path(index, tasks[i], instance.horizon)
        held.add(alone.cells)
        plans[instance.agents[i].id] = alone.actions
    path = plan_around(index, tasks[0], instance.horizon, held, soft=True, weight=weight)
    expected = fewest_weighted(index, tasks[0], instance.horizon, held, weight)
    assert (path is None) == (expected is None)
    if path is None:
        return
    collisions = held.collisions(path.cells)
    assert path.cost + weight * collisions == expected
    me = instance.agents[0].id
    plans[me] = path.actions
    sim = simulate(
        instance.model_copy(update={"agents": [a for i, a in enumerate(instance.agents) if i == 0 or i in held_ids]}),
        plans,
    )
    assert sim.agent_success[me] and sim.costs[me] == path.cost
    assert sum(me in c.agents for c in sim.conflicts) == collisions


def test_removing_what_was_added_empties_the_table():
    instance, held_ids = crowd(7)
    index = grid_index(instance.grid)
    held = HeldTable(index, instance.horizon)
    paths = [plan_path(index, Task.of(index, instance.agents[i]), instance.horizon).cells for i in held_ids]
    for cells in paths:
        held.add(cells)
    assert held_ids and not held.empty()
    for cells in reversed(paths):
        held.remove(cells)
    assert held.empty()


def test_a_search_that_gives_up_returns_none_and_finds_the_plan_without_a_limit():
    case = next(
        c for c in map(Case, range(1000)) if c.blocked and within_horizon(c) and c.reference_cost() not in (None, 0)
    )
    held = held_rules(case)
    assert (
        plan_around(case.index, task_of(case), case.horizon, held, cost_bound=case.cost_bound, max_expansions=1) is None
    )
    found = plan_around(case.index, task_of(case), case.horizon, held, cost_bound=case.cost_bound)
    assert found is not None and found.cost == case.reference_cost()
    case.check_plan(found.cells, found.actions, found.cost)


def test_beyond_the_dense_limit_the_repair_plans_with_the_python_search(monkeypatch):
    """A space-time too large for the table: the collision repair is skipped (and says so) and the refinement
    plans with the Python search's rules; the plan is still conflict-free and complete."""
    monkeypatch.setattr(spacetime, "MAX_DENSE_STATES", 0)
    instance = load_shipped_movingai("random-32-32-20", 60)
    outcome = repair(instance, independent_plans(instance), strategy="lacam", time_limit=3.0, patience=20)
    sim = simulate(instance, outcome.plans)
    assert sim.conflict_free and sim.success, outcome.report.message
    assert "collision repair: skipped" in outcome.report.message
    assert "LNS:" in outcome.report.message

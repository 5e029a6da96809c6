"""The compiled space-time A* (app.core.mapf.spacetime) against the reference search and the Python A*.

Hard mode: the random rules of tests/test_astar.py's cases (without region entries, which only the Python
search knows) are written into a held table by its documented layout; the plan found must cost the reference
optimum, obey every rule and do the task by the simulator. Soft mode: real agents' paths are held; the plan
minimises weight x collisions + cost (checked against a plain sweep over timesteps), and the collisions the
table counts are exactly the simulator's conflicts of that agent with the others.
"""

from __future__ import annotations

import random
import re
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_astar import Case

from app.core.domain import parse_instance
from app.core.grid import Task, grid_index
from app.core.instances import load_shipped_movingai
from app.core.mapf import repair as repair_module
from app.core.mapf import spacetime
from app.core.mapf.astar import SpaceTimeRules, plan_path
from app.core.mapf.lacam import LacamProblem, first_solution
from app.core.mapf.neighbourhood_search import NeighbourhoodSearch, paths_from, stage_rows
from app.core.mapf.repair import repair
from app.core.mapf.spacetime import Fleet, FleetPlans, HeldTable, plan_around
from app.core.simulate import simulate
from app.experiments import independent_plans


def within_horizon(case: Case) -> bool:
    """A case whose rules a held table can hold: no region entries, nothing forbidden after the horizon (a
    table's paths end there, resting agents included)."""
    return (
        not case.entries
        and all(t <= case.horizon for _, t in case.vertex)
        and all(since <= case.horizon for since in case.blocked.values())
    )


def held_rules(case: Case, dense: bool = True) -> HeldTable:
    """The case's vertex, swap and resting rules as counts in a held table."""
    held = HeldTable(case.index, case.horizon, dense=dense)
    cid = case.index.cell_id
    for cell, t in case.vertex:
        if 1 <= t <= case.horizon:  # the rules at t = 0 or after the horizon constrain no plan
            held.add_at(t, cid(cell))
    for cell, since in case.blocked.items():
        for t in range(max(since, 1), case.horizon + 1):
            held.add_at(t, cid(cell))
    for t, a, b in case.edges:  # no a -> b at t: someone makes the move b -> a then
        if t < case.horizon:
            held.add_move(t, cid(b), cid(a))
    return held


def task_of(case: Case) -> Task:
    return Task(
        case.index.cell_id(case.start),
        tuple(case.index.cell_id(p) for p in case.pickups),
        case.index.cell_id(case.goal),
    )


@given(st.integers(0, 10**9), st.booleans())
@settings(max_examples=400, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_hard_mode_finds_the_reference_optimum_and_obeys_the_held_table(seed, dense):
    case = Case(seed)
    if not within_horizon(case):
        return
    expected = case.reference_cost()
    held = held_rules(case, dense)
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
    layer = {(task.start, 0): 0}
    best = None
    for t in range(horizon + 1):
        for (c, s), met in layer.items():
            if c == task.goal and s >= h.trail and t + h.finish(s) <= horizon:
                resting = sum(held.count_at(u, c) for u in range(t + 1, horizon + 1))
                value = t + weight * (met + resting)
                best = value if best is None else min(best, value)
        if t == horizon:
            break
        nxt: dict[tuple[int, int], int] = {}
        for (c, s), met in layer.items():
            ns = s + 1 if s < h.npickups and c == task.pickups[s] else s
            for n in index.around[c]:
                stage = ns if n == c else s
                hits = held.count_at(t + 1, n)
                if n != c:
                    hits += swap_hits(held, index, t, c, n)
                nxt[(n, stage)] = min(nxt.get((n, stage), 1 << 30), met + hits)
        layer = nxt
    return best


def swap_hits(held: HeldTable, index, t: int, a: int, b: int) -> int:
    """Held agents moving b -> a between t and t + 1."""
    return held.count_move(t, b, a)


@given(st.integers(0, 10**9), st.sampled_from([1, 4, 1000]), st.booleans())
@settings(max_examples=200, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_soft_mode_minimises_weighted_collisions_and_counts_them_as_the_simulator(seed, weight, dense):
    instance, held_ids = crowd(seed)
    index = grid_index(instance.grid)
    tasks = [Task.of(index, a) for a in instance.agents]
    held = HeldTable(index, instance.horizon, dense=dense)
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


def test_beyond_the_dense_limit_the_repair_runs_on_hashed_tables(monkeypatch):
    """A space-time too large for dense arrays: the collision repair and the refinement run on hashed tables;
    the plan is still conflict-free and complete, and the refinement worked."""
    monkeypatch.setattr(spacetime, "MAX_DENSE_STATES", 0)
    instance = load_shipped_movingai("random-32-32-20", 60)
    outcome = repair(instance, independent_plans(instance), strategy="lacam", time_limit=3.0, patience=20)
    sim = simulate(instance, outcome.plans)
    assert sim.conflict_free and sim.success, outcome.report.message
    assert "collision repair: skipped" not in outcome.report.message
    lns = re.search(r"LNS: (\d+) neighbourhoods, (\d+) improved", outcome.report.message)
    assert lns is not None and int(lns.group(1)) > 0, outcome.report.message


def test_above_its_agent_limit_on_hashed_tables_the_refinement_is_skipped_and_says_so(monkeypatch):
    """Over a space-time too large for dense tables, more agents than the limit: no refinement (its set-up
    would take gigabytes), the message says so, and the plan is LaCAM's, conflict-free and complete."""
    monkeypatch.setattr(spacetime, "MAX_DENSE_STATES", 0)
    monkeypatch.setattr(repair_module, "_HASHED_LNS_MAX_AGENTS", 40)
    instance = load_shipped_movingai("random-32-32-20", 60)
    outcome = repair(instance, independent_plans(instance), strategy="lacam", time_limit=3.0, patience=20)
    sim = simulate(instance, outcome.plans)
    assert sim.conflict_free and sim.success, outcome.report.message
    assert "LNS: skipped, 60 agents" in outcome.report.message


def test_the_refinement_runs_its_lanes_on_hashed_tables_beyond_the_dense_limit(monkeypatch):
    """With the dense limit below the space-time, both lanes of the refinement hold hashed tables, and the run
    lowers the sum of costs of LaCAM's first solution, conflict-free and complete."""
    monkeypatch.setattr(spacetime, "MAX_DENSE_STATES", 0)
    instance, index, tasks, found = first_solution_of("random-32-32-20", 80)
    paths = paths_from(found.cells, found.actions)
    lns = NeighbourhoodSearch(index, tasks, found.steps, instance.horizon, paths, random.Random(3), lanes=2)
    assert len(lns.tables) == 2 and not any(table.dense for table in lns.tables)
    report = lns.run(time.perf_counter() + 2.0)
    assert report.improved > 0 and report.cost_after < report.cost_before
    longer = instance.model_copy(update={"horizon": found.steps})
    sim = simulate(longer, {a.id: paths.actions[i] for i, a in enumerate(instance.agents)})
    assert sim.conflict_free and sim.success and sim.sum_of_costs == report.cost_after


def first_solution_of(name: str, agents: int):
    instance = load_shipped_movingai(name, agents)
    found = first_solution(LacamProblem(instance), time.perf_counter() + 30.0, seed=0)
    assert found.complete
    index = grid_index(instance.grid)
    return instance, index, [Task.of(index, a) for a in instance.agents], found


@given(st.integers(0, 10**9), st.booleans())
@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_a_hashed_table_counts_and_plans_as_the_dense_one(monkeypatch, seed, soft):
    """The same paths held in dense arrays and in hash tables (started at two slots, so rebuilt on the way,
    and with paths added and removed again, whose zero counts a rebuild drops): the same count at every
    (t, cell) and move, and the same plan in both modes (the hashed search's states also grow from a few)."""
    monkeypatch.setattr(spacetime, "_MIN_SLOTS", 2)
    monkeypatch.setattr(spacetime, "_FIRST_STATE_SLOTS", 4)
    instance, held_ids = crowd(seed)
    index = grid_index(instance.grid)
    tasks = [Task.of(index, a) for a in instance.agents]
    horizon = instance.horizon
    dense, hashed = HeldTable(index, horizon, dense=True), HeldTable(index, horizon, dense=False)
    rng = random.Random(seed)
    for i in held_ids:
        cells = plan_path(index, tasks[i], horizon, rng=rng).cells
        detour = plan_path(index, tasks[i], horizon, rng=rng).cells
        for table in (dense, hashed):
            table.add(detour)
            table.add(cells)
            table.remove(detour)
    for t in range(horizon + 1):
        for c in range(index.ncells):
            assert dense.count_at(t, c) == hashed.count_at(t, c)
            if t < horizon:
                for n in index.neighbors[c]:
                    assert dense.count_move(t, c, n) == hashed.count_move(t, c, n)
    plans = [plan_around(index, tasks[0], horizon, table, soft=soft, weight=4) for table in (dense, hashed)]
    assert (plans[0] is None) == (plans[1] is None)
    if plans[0] is not None:
        assert plans[0].cells == plans[1].cells and plans[0].expanded == plans[1].expanded


def test_hashed_tables_propose_what_dense_ones_propose():
    """Neighbourhoods of LaCAM's first solution proposed on a dense and on a hashed table: the same new plans
    and gains, and after the exchanges both tables count the same collisions for every agent."""
    instance, index, tasks, found = first_solution_of("random-32-32-20", 80)
    horizon = found.steps
    fleet = Fleet(index, tasks)
    paths = paths_from(found.cells, found.actions)
    plans = FleetPlans(
        found.cells.copy(),
        stage_rows(paths.actions),
        np.array(paths.costs, dtype=np.int64),
        np.array(paths.finish, dtype=np.int64),
    )
    tables = [HeldTable(index, horizon, dense=dense) for dense in (True, False)]
    for table in tables:
        for cells in plans.cells:
            table.add(cells)
    rng = random.Random(5)
    gains = 0
    for _ in range(40):
        order = np.array(rng.sample(range(len(tasks)), 6), dtype=np.int64)
        dense, hashed = (t.propose(fleet, plans, order, instance.horizon, 4 * sum(index.free)) for t in tables)
        assert dense.gain == hashed.gain
        if dense.gain >= 0:
            assert (dense.cells == hashed.cells).all() and (dense.costs == hashed.costs).all()
            old = plans.cells[order]
            assert all(table.exchange(old, dense.cells) for table in tables)
            plans.cells[order], plans.stages[order] = dense.cells, dense.stages
            plans.costs[order], plans.finish[order] = dense.costs, dense.finish
            gains += dense.gain
    assert gains > 0
    for cells in plans.cells:
        assert tables[0].collisions(cells) == tables[1].collisions(cells) == 1 + horizon  # itself, all along


@pytest.mark.parametrize("dense", [True, False], ids=["dense", "hashed"])
def test_a_copy_holds_the_same_paths_and_changes_apart(dense):
    instance, held_ids = crowd(11)
    index = grid_index(instance.grid)
    paths = np.array(
        [plan_path(index, Task.of(index, instance.agents[i]), instance.horizon).cells for i in held_ids],
        dtype=np.int64,
    )
    held = HeldTable(index, instance.horizon, dense=dense)
    held.add_rows(paths)
    twin = held.copy()
    assert [twin.collisions(p) for p in paths] == [held.collisions(p) for p in paths]
    for cells in paths:
        twin.remove(cells)
    assert twin.empty() and not held.empty()

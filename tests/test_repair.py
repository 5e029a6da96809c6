"""The repair on mazes with pickups, where the horizon is tight: every returned plan checked by the simulator."""

import random
import time

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_lacam import check, plans_of, small_instances

from app.core.domain import parse_instance
from app.core.grid import Task, grid_index
from app.core.instances import maze_rows
from app.core.mapf import lacam_kernel as kernel
from app.core.mapf.astar import plan_path, shortest_length
from app.core.mapf.lacam import Lacam, LacamProblem, first_solution, tasks_done
from app.core.mapf.repair import repair
from app.core.simulate import simulate


def maze_with_pickups(seed: int, agents: int = 16):
    """A 13 x 13 maze (corridors of 2), one pickup per agent, the horizon 2 steps above the second longest task
    alone: the longest task (when it is longer) cannot be done within it."""
    rng = random.Random(seed)
    rows = maze_rows(4, 2, seed)
    height, width = len(rows), len(rows[0])
    obstacles = [[x, height - 1 - y] for y in range(height) for x in range(width) if rows[y][x] == "@"]
    free = [(x, height - 1 - y) for y in range(height) for x in range(width) if rows[y][x] == "."]
    starts, goals = rng.sample(free, agents), rng.sample(free, agents)
    data = {
        "name": f"maze-{seed}",
        "horizon": 1000,
        "grid": {"width": width, "height": height, "obstacles": obstacles},
        "agents": [
            {"id": f"a{i}", "start": list(s), "pickups": [list(rng.choice(free))], "goal": list(g)}
            for i, (s, g) in enumerate(zip(starts, goals))
        ],
    }
    index = grid_index(parse_instance(data).grid)
    needs = sorted(shortest_length(index, Task.of(index, a)) for a in parse_instance(data).agents)
    data["horizon"] = needs[-2] + 2
    return parse_instance(data)


def lone_plans(instance):
    """Each agent's shortest plan alone, cut at the horizon (an agent whose task does not fit goes as far as it can)."""
    index = grid_index(instance.grid)
    out = {}
    for agent in instance.agents:
        task = Task.of(index, agent)
        path = plan_path(index, task, instance.horizon) or plan_path(index, task, 4 * instance.horizon)
        out[agent.id] = list(path.actions)[: instance.horizon]
    return out


def test_an_agent_whose_task_does_not_fit_the_horizon_is_named_and_planned_without_its_pickups():
    """Agent a12's task alone (with its pickup) needs more steps than the horizon: the repair says so and plans it
    to its goal without its pickup, so that it does not hold the others up. (How many of the others finish within
    the horizon depends on the time the repair gets: not asserted here.)"""
    instance = maze_with_pickups(7)
    index = grid_index(instance.grid)
    hopeless = [a.id for a in instance.agents if shortest_length(index, Task.of(index, a)) > instance.horizon]
    assert hopeless == ["a12"]
    outcome = repair(instance, lone_plans(instance), strategy="lacam", time_limit=10.0, patience=20)
    sim = check(instance, outcome.plans)
    assert sim.conflict_free and not sim.agent_success["a12"]
    report = outcome.report
    assert not report.solved and outcome.first_solution_seconds is None
    assert f"a12 ({shortest_length(index, Task.of(index, instance.agents[12]))} steps)" in report.message
    assert "without their pickups" in report.message


def test_without_time_for_lacam_the_repair_returns_a_conflict_free_plan_and_says_it_is_unfinished():
    """No time at all: LaCAM's prefix is its start (everyone waits), conflict-free where the given plans collide;
    the report says the tasks are not done."""
    instance = maze_with_pickups(7)
    plans = lone_plans(instance)
    assert not simulate(instance, plans).conflict_free
    outcome = repair(instance, plans, strategy="lacam", time_limit=0.0)
    sim = check(instance, outcome.plans)
    assert sim.conflict_free and not sim.success and not outcome.report.solved
    assert outcome.report.method == "lacam"
    assert "prefix of 0 steps" in outcome.report.message


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_instances(), st.floats(0.0, 0.003), st.integers(0, 3))
def test_lacam_first_solution_or_its_prefix_is_conflict_free(instance, seconds, seed):
    """Whether or not the search finishes before its deadline, its configurations are a conflict-free joint plan
    (the agents wait after the last one), and ``done`` says which tasks the simulator finds done."""
    problem = LacamProblem(instance)
    if problem.unsolvable_reason():
        return
    found = first_solution(problem, time.perf_counter() + seconds, seed=seed)
    longer = instance.model_copy(update={"horizon": max(instance.horizon, found.steps, 1)})
    actions = [row + ["wait"] * (longer.horizon - found.steps) for row in found.actions]
    sim = check(longer, plans_of(instance, actions))
    assert sim.conflict_free
    cells = np.asarray(
        sim.positions[:, : found.steps + 1, 1] * instance.grid.width + sim.positions[:, : found.steps + 1, 0]
    )
    assert (cells == found.cells).all()
    assert [bool(d) for d in found.done[:, -1]] == list(sim.agent_success.values())
    assert found.complete == bool(found.done[:, -1].all())


def test_maze_rows_are_a_connected_maze_of_the_given_corridors():
    rows = maze_rows(5, 3, seed=2)
    assert len(rows) == len(rows[0]) == 5 * 4 + 1 and rows == maze_rows(5, 3, seed=2)
    free = {(x, y) for y, row in enumerate(rows) for x, ch in enumerate(row) if ch == "."}
    assert len(free) == 25 * 9 + 24 * 3  # 25 rooms of 3 x 3 and the 24 openings of a spanning tree between them
    reached, frontier = {min(free)}, [min(free)]
    while frontier:
        x, y = frontier.pop()
        for cell in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if cell in free and cell not in reached:
                reached.add(cell)
                frontier.append(cell)
    assert reached == free


# Two rooms a wall apart. Above, a0 goes to the dead end (0, 3), which is a1's pickup, and a1 comes back from it
# to (1, 3): alone each fits the horizon of 5, together they need 7 steps. Below, c0 and c1 would have to pass
# each other in a corridor: no plan finishes every task, so LaCAM has no solution and keeps a prefix.
#   y=3  . . . .
#   y=2  @ . . .
#   y=1  @ @ @ @
#   y=0  . . . .
DEAD_END = {
    "name": "dead-end",
    "horizon": 5,
    "grid": {"width": 4, "height": 4, "obstacles": [[0, 1], [1, 1], [2, 1], [3, 1], [0, 2]]},
    "agents": [
        {"id": "a0", "start": [3, 2], "goal": [0, 3]},
        {"id": "a1", "start": [2, 3], "goal": [1, 3], "pickups": [[0, 3]]},
        {"id": "c0", "start": [0, 0], "goal": [3, 0]},
        {"id": "c1", "start": [2, 0], "goal": [1, 0]},
    ],
}


def nodes_of(search):
    """The search's nodes as the reference reads them: per node its depth along the parents, its tasks done
    (as the simulator counts them) and its steps left."""
    nodes = int(search.state[kernel.S_NODES])
    parents = search.info[:nodes, kernel.PARENT]
    depth = []
    for k in range(nodes):
        d, j = 0, k
        while parents[j] != kernel.NO:
            d, j = d + 1, parents[j]
        depth.append(d)
    cells = search.p.grid_cell[search.node_cells[:nodes]]  # the search's compact cell ids as grid ids
    done = tasks_done(search.p, cells.T, search.node_stages[:nodes].T).sum(axis=0)
    return np.asarray(depth), done, search.info[:nodes, kernel.H]


def cut_at(search, node, horizon):
    """Tasks done at the horizon when the path to ``node`` is cut there (the agents wait after its end)."""
    path = [node]
    while search.info[path[-1], kernel.PARENT] != kernel.NO:
        path.append(int(search.info[path[-1], kernel.PARENT]))
    path = path[::-1][: horizon + 1]
    cells = search.p.grid_cell[search.node_cells[path]]
    return int(tasks_done(search.p, cells.T, search.node_stages[path].T)[:, -1].sum())


def test_without_a_solution_the_prefix_kept_is_the_best_one_within_the_horizon():
    """The search explores every configuration (no solution exists). The most tasks done anywhere (3, at step
    7) lie past the horizon: that path cut at the horizon has 1 task done. The prefix kept ends within the
    horizon with 2 done, and the repair starting from it does at least as well."""
    instance = parse_instance(DEAD_END)
    problem = LacamProblem(instance)
    assert not problem.too_long() and not problem.unsolvable_reason()
    search = Lacam(problem)
    deadline = time.perf_counter() + 60.0  # far more than the exhaustive search needs
    assert search.run(deadline, anytime=False) is None
    assert search.state[kernel.S_STACK] == 0  # exhausted: the same nodes on any machine
    depth, done, _ = nodes_of(search)
    deepest = int(np.argmax(done))
    assert done[deepest] == 3 and depth[deepest] == 7 and cut_at(search, deepest, instance.horizon) == 1
    cells, stages = search.closest(instance.horizon)
    assert cells.shape[1] - 1 <= instance.horizon and tasks_done(problem, cells, stages)[:, -1].sum() == 2

    found = first_solution(problem, time.perf_counter() + 60.0)
    assert not found.complete and found.steps <= instance.horizon and found.done_at(instance.horizon).sum() == 2
    outcome = repair(instance, lone_plans(instance), strategy="lacam", time_limit=3.0)
    sim = check(instance, outcome.plans)
    assert sim.conflict_free and sum(sim.agent_success.values()) >= 2
    kept = next(note for note in outcome.report.message.split("; ") if note.startswith("LaCAM"))
    assert int(kept.split("prefix of ")[1].split(" steps")[0]) <= instance.horizon


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_instances(), st.floats(0.0, 0.003), st.integers(0, 3))
def test_the_prefix_kept_is_the_reference_best_within_the_horizon(instance, seconds, seed):
    """Wherever the search stopped: the configuration kept is within the horizon along the parents, with the
    most tasks done among the nodes there, then the fewest steps left; so it is never worse than cutting the
    path to any node the search holds at the horizon."""
    problem = LacamProblem(instance)
    if problem.unsolvable_reason():
        return
    search = Lacam(problem, seed=seed)
    search.run(time.perf_counter() + seconds, anytime=False)
    cells, stages = search.closest(instance.horizon)
    depth, done, left = nodes_of(search)
    within = depth <= instance.horizon
    best_done = done[within].max()
    kept_done = tasks_done(problem, cells, stages)[:, -1].sum()
    assert cells.shape[1] - 1 <= instance.horizon and kept_done == best_done
    kept = next(
        k
        for k in range(len(depth))
        if (problem.grid_cell[search.node_cells[k]] == cells[:, -1]).all()
        and (search.node_stages[k] == stages[:, -1]).all()
    )
    assert left[kept] == left[within & (done == best_done)].min()
    assert all(kept_done >= cut_at(search, k, instance.horizon) for k in range(len(depth)))

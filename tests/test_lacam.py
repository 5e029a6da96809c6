"""LaCAM* and the scalable repair: every output checked by the exact simulator."""

import random
import re
import time
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_cbs import conflicting_seeds, joint_optimum, random_tiny_instance

from app.core.domain import parse_instance
from app.core.grid import Task, grid_index
from app.core.instances import load_shipped_movingai
from app.core.loop.refine import solve
from app.core.mapf.astar import SpaceTimeRules
from app.core.mapf.lacam import Lacam, LacamProblem, first_solution, solve_lacam
from app.core.mapf.neighbourhood_search import NeighbourhoodSearch, paths_from
from app.core.mapf.repair import CBS_MAX_AGENTS, repair
from app.core.models import SolveConfig
from app.core.simulate import simulate
from app.experiments import independent_plans

HANG_GUARD_SECONDS = 600.0  # a deadline the searches are not expected to reach: they end on their own


def plans_of(instance, actions):
    return {a.id: row for a, row in zip(instance.agents, actions)}


def with_pickups(instance, per_agent, seed):
    """The instance with ``per_agent`` random pickups (free cells) added to every agent."""
    rng = random.Random(seed)
    blocked = instance.grid.blocked
    free = [(x, y) for x in range(instance.grid.width) for y in range(instance.grid.height) if (x, y) not in blocked]
    data = instance.to_json()
    for agent in data["agents"]:
        agent["pickups"] = [list(rng.choice(free)) for _ in range(per_agent)]
    problem = LacamProblem(parse_instance(data))
    longest = max(problem.needed(i) for i in range(len(data["agents"])))
    data["horizon"] = max(data["horizon"], 2 * longest + 10)
    return parse_instance(data)


@st.composite
def small_instances(draw, obstacles=True):
    width, height = draw(st.integers(2, 6)), draw(st.integers(2, 6))
    cells = [(x, y) for x in range(width) for y in range(height)]
    blocked = draw(st.lists(st.sampled_from(cells), max_size=len(cells) // 5, unique=True)) if obstacles else []
    free = [c for c in cells if c not in blocked]
    n = draw(st.integers(1, max(1, min(6, len(free) - 2))))
    starts = draw(st.permutations(free))[:n]
    goals = draw(st.permutations(free))[:n]
    agents = []
    for i in range(n):
        pickups = draw(st.lists(st.sampled_from(free), max_size=2))
        agents.append(
            {"id": f"r{i}", "start": list(starts[i]), "goal": list(goals[i]), "pickups": [list(p) for p in pickups]}
        )
    return parse_instance(
        {
            "name": "small",
            "grid": {"width": width, "height": height, "obstacles": blocked},
            "horizon": draw(st.integers(1, 40)),
            "agents": agents,
        }
    )


def check(instance, plans):
    sim = simulate(instance, plans)
    assert not sim.invalid_actions
    assert all(len(row) == instance.horizon for row in plans.values())
    return sim


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_instances())
def test_lacam_output_is_conflict_free_and_complete_when_solved(instance):
    result = solve_lacam(instance, time_limit=0.5, seed=0)
    sim = check(instance, plans_of(instance, result.actions))
    assert sim.conflict_free
    assert result.sum_of_costs == sim.sum_of_costs
    assert result.solved == sim.success  # solved: every task done within the horizon
    if result.steps > instance.horizon:
        assert not result.fits_horizon and "horizon" in result.message


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_instances(obstacles=False))
def test_lacam_solves_open_grids_given_the_steps(instance):
    """On a grid without obstacles and with room to spare, a solution always exists: LaCAM finds one."""
    instance = instance.model_copy(update={"horizon": 200})
    if LacamProblem(instance).unsolvable_reason():
        return  # shared goals
    result = solve_lacam(instance, time_limit=10.0, seed=1, anytime=False)
    assert result.solved, result.message
    assert check(instance, plans_of(instance, result.actions)).success


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_instances(), st.sampled_from(["auto", "lacam", "cbs"]))
def test_repair_of_independent_plans_is_checked_by_the_simulator(instance, strategy):
    plans = independent_plans(instance)
    outcome = repair(instance, plans, strategy=strategy, time_limit=0.5)
    sim = check(instance, outcome.plans)
    report = outcome.report
    assert report.solved == (sim.conflict_free if simulate(instance, plans).conflict_free else sim.success)
    assert report.sum_of_costs_after == sim.sum_of_costs
    assert report.changed_agents == [aid for aid in instance.agent_ids if outcome.plans[aid] != plans[aid]]
    if report.solved:
        assert sim.conflict_free


@pytest.mark.parametrize("seed", conflicting_seeds(12))
@pytest.mark.parametrize("strategy", ["auto", "lacam"])
def test_repair_matches_the_cbs_optimum_on_tiny_instances(seed, strategy):
    """auto proves the optimum with CBS on tiny instances; LaCAM plus LNS is never below it."""
    instance = random_tiny_instance(seed)
    optimum = joint_optimum(instance)
    outcome = repair(instance, independent_plans(instance), strategy=strategy, time_limit=5.0)
    sim = simulate(instance, outcome.plans)
    if optimum is None:
        assert not sim.success
        return
    assert sim.success, outcome.report.message
    if strategy == "auto":
        assert outcome.report.method == "cbs" and len(instance.agents) <= CBS_MAX_AGENTS
        assert sim.sum_of_costs == optimum
    else:
        assert outcome.report.method in ("lacam", "lns2")
        assert sim.sum_of_costs >= optimum


@pytest.mark.parametrize(
    "table, lanes", [(True, 1), (True, 2), (False, 2)], ids=["dense", "dense-2-lanes", "hashed-2-lanes"]
)
@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_instances(), st.integers(0, 3))
def test_lns_keeps_the_plan_conflict_free_complete_and_never_worse(table, lanes, instance, seed):
    """From LaCAM's first solution (perhaps longer than the horizon), LNS changes only the movable agents, and
    what it returns is conflict-free, does every task, and is no worse (late agents, then sum of costs); with
    dense tables (one neighbourhood at a time, or two in threads) and with the hashed ones it uses where the
    space-time is too large for dense arrays."""
    problem = LacamProblem(instance)
    found = None if problem.unsolvable_reason() else first_solution(problem, time.perf_counter() + 2.0, seed=seed)
    if found is None or not found.complete:
        return
    cells, actions = found.cells, found.actions
    length = max(instance.horizon, cells.shape[1] - 1)
    cells = np.concatenate([cells, np.repeat(cells[:, -1:], length + 1 - cells.shape[1], axis=1)], axis=1)
    actions = [row + ["wait"] * (length - len(row)) for row in actions]
    paths = paths_from(cells, actions)
    index = grid_index(instance.grid)
    tasks = [Task.of(index, a) for a in instance.agents]
    rng = random.Random(seed)
    movable = sorted(rng.sample(range(len(tasks)), rng.randint(1, len(tasks))))
    with mock.patch("app.core.mapf.neighbourhood_search.fits", return_value=table):
        lns = NeighbourhoodSearch(
            index, tasks, length, instance.horizon, paths, rng, movable=movable, size=3, lanes=lanes
        )
    before = [list(row) for row in paths.actions]
    report = lns.run(time.perf_counter() + 0.3)
    longer = instance.model_copy(update={"horizon": length})
    sim = check(longer, plans_of(instance, paths.actions))
    assert sim.conflict_free and sim.success
    assert sum(paths.costs) == sim.sum_of_costs == report.cost_after
    assert (report.late_after, report.cost_after) <= (report.late_before, report.cost_before)
    assert all(paths.actions[i] == before[i] for i in range(len(tasks)) if i not in movable)


def test_an_agent_neighbourhood_replans_the_delayed_agent_first_and_the_one_that_passed_its_goal_around():
    """a waits beside its goal for b, whose roundabout path passes over the goal: a's neighbourhood is a and
    b (on a's goal after a could have arrived), a is replanned first and settles at its goal, b goes round."""
    instance = parse_instance(
        {
            "name": "crossing",
            "horizon": 10,
            "grid": {"width": 5, "height": 4, "obstacles": []},
            "agents": [{"id": "a", "start": [2, 3], "goal": [2, 2]}, {"id": "b", "start": [0, 0], "goal": [4, 0]}],
        }
    )
    index = grid_index(instance.grid)
    route_b = [(0, 0), (1, 0), (1, 1), (1, 2), (2, 2), (3, 2), (3, 1), (4, 1), (4, 0)]
    route_a = [(2, 3)] * 5 + [(2, 2)]  # waits until b has passed its goal at t = 4
    cells = np.array(
        [
            [index.cell_id(c) for c in route + [route[-1]] * (instance.horizon + 1 - len(route))]
            for route in (route_a, route_b)
        ]
    )
    actions = [[index.move_name(a, b) if a != b else "wait" for a, b in zip(row, row[1:])] for row in cells.tolist()]
    paths = paths_from(cells, actions)
    assert paths.costs == [5, 8]
    tasks = [Task.of(index, a) for a in instance.agents]
    lns = NeighbourhoodSearch(index, tasks, instance.horizon, instance.horizon, paths, random.Random(0), lanes=1)
    report = lns.run(time.perf_counter() + HANG_GUARD_SECONDS)
    assert report.stopped == "the lower bound is reached"
    assert paths.costs == [1, 4]
    assert check(instance, plans_of(instance, paths.actions)).conflict_free


def test_neighbourhoods_replanned_at_once_keep_the_better_when_their_new_plans_collide():
    """a and b wait before crossing the centre of a 3 x 3 grid at different times; replanned at once in two
    lanes (each around the other's old path) both would cross it at t = 1. a's proposal gains more and is
    kept; b's collides with it and is not."""
    instance = parse_instance(
        {
            "name": "centre",
            "horizon": 6,
            "grid": {"width": 3, "height": 3, "obstacles": []},
            "agents": [{"id": "a", "start": [0, 1], "goal": [2, 1]}, {"id": "b", "start": [1, 0], "goal": [1, 2]}],
        }
    )
    index = grid_index(instance.grid)
    route_a = [(0, 1)] * 4 + [(1, 1), (2, 1)]  # through the centre at t = 4
    route_b = [(1, 0)] * 2 + [(1, 1), (1, 2)]  # through the centre at t = 2
    cells = np.array(
        [
            [index.cell_id(c) for c in route + [route[-1]] * (instance.horizon + 1 - len(route))]
            for route in (route_a, route_b)
        ]
    )
    actions = [[index.move_name(a, b) if a != b else "wait" for a, b in zip(row, row[1:])] for row in cells.tolist()]
    paths = paths_from(cells, actions)
    assert paths.costs == [5, 3]
    tasks = [Task.of(index, a) for a in instance.agents]
    # one agent per lane: the first round replans a and b at once, each around the other's old path
    lns = NeighbourhoodSearch(
        index, tasks, instance.horizon, instance.horizon, paths, random.Random(0), size=1, lanes=2
    )
    report = lns.run(time.perf_counter() + HANG_GUARD_SECONDS)
    assert report.stopped.startswith("stagnation")  # 2 + 3 is the optimum: both cannot cross at t = 1
    assert sorted(paths.costs) == [2, 3]
    assert check(instance, plans_of(instance, paths.actions)).conflict_free


def test_lns_lowers_the_cost_of_lacams_first_solution():
    """On 100 agents LaCAM's first solution is far from the bound; the LNS after it lowers the sum of costs
    (both run to their own ends: the deadlines only guard against a hang)."""
    instance = load_shipped_movingai("random-32-32-20", 100)
    problem = LacamProblem(instance)
    first = first_solution(problem, time.perf_counter() + HANG_GUARD_SECONDS)
    assert first.complete
    length = max(instance.horizon, first.steps)  # LaCAM's solution may be longer than the horizon
    actions = [row + ["wait"] * (length - first.steps) for row in first.actions]
    cells = np.concatenate([first.cells, np.repeat(first.cells[:, -1:], length - first.steps, axis=1)], axis=1)
    paths = paths_from(cells, actions)
    index = grid_index(instance.grid)
    tasks = [Task.of(index, a) for a in instance.agents]
    lns = NeighbourhoodSearch(index, tasks, length, instance.horizon, paths, random.Random(0), patience=5)
    report = lns.run(time.perf_counter() + HANG_GUARD_SECONDS)
    assert report.stopped != "the deadline"
    assert report.cost_after < report.cost_before
    sim = check(instance.model_copy(update={"horizon": length}), plans_of(instance, paths.actions))
    assert sim.conflict_free and sim.success and sim.sum_of_costs == report.cost_after


def test_the_repair_runs_the_lns_after_lacam():
    instance = load_shipped_movingai("random-32-32-20", 100)
    outcome = repair(instance, independent_plans(instance), strategy="lacam", time_limit=20.0, patience=20)
    assert "LNS:" in outcome.report.message
    assert simulate(instance, outcome.plans).conflict_free


def test_lacam_anytime_refinement_never_worsens_the_first_solution():
    instance = load_shipped_movingai("room-32-32-4", 40)
    first = solve_lacam(instance, time_limit=5.0, anytime=False)
    refined = solve_lacam(instance, time_limit=1.0, anytime=True)
    assert first.solved and refined.solved
    assert refined.first_solution_seconds is not None
    problem = LacamProblem(instance)
    assert _sum_of_loss(problem, refined.cells) <= _sum_of_loss(problem, first.cells)


def test_the_best_of_several_pibt_runs_per_step_gives_a_cheaper_first_solution():
    """Monte-Carlo configuration generation: each successor the best of 3 PIBT runs (by its cost plus the
    distances left) instead of one gives cheaper first solutions in a crowded room, over a few seeds."""
    problem = LacamProblem(load_shipped_movingai("room-32-32-4", 80))

    def cost(runs):
        total = 0
        for seed in range(4):
            search = Lacam(problem, seed=seed, pibt_runs=runs)
            cells, stages = search.run(time.perf_counter() + HANG_GUARD_SECONDS, anytime=False)
            assert problem.done(cells, stages)[:, -1].all()
            total += problem.cost(cells, stages)
        return total

    assert cost(3) < cost(1)


def test_the_repair_refines_the_cheaper_of_the_first_solution_and_one_with_ten_pibt_runs_per_step():
    """With time left after LaCAM's first solution, the repair runs LaCAM again with 10 PIBT steps per successor
    (lacam3's Monte-Carlo configuration generation) and the refinement starts from the cheaper of the two."""
    instance = load_shipped_movingai("room-32-32-4", 80)
    outcome = repair(instance, independent_plans(instance), strategy="lacam", time_limit=10.0, patience=10)
    message = outcome.report.message
    second = re.search(r"with 10 PIBT steps per successor: sum of costs (\d+) against (\d+), (not )?kept", message)
    assert second, message
    tried, first = int(second[1]), int(second[2])
    assert (second[3] is None) == (tried < first)
    refined = re.search(r"LNS: .*sum of costs (\d+) -> (\d+)", message)
    assert refined and int(refined[1]) == min(tried, first), message
    assert simulate(instance, outcome.plans).conflict_free


def _sum_of_loss(problem, cells):
    """LaCAM*'s own cost: every step of an agent not resting on its goal."""
    goals = np.asarray(problem.goals)[:, None]
    resting = (cells[:, :-1] == goals) & (cells[:, 1:] == goals)
    return int((~resting).sum())


def test_lacam_is_deterministic_per_seed():
    instance = load_shipped_movingai("maze-32-32-2", 30)
    a = solve_lacam(instance, time_limit=5.0, seed=3, anytime=False)
    b = solve_lacam(instance, time_limit=5.0, seed=3, anytime=False)
    assert a.actions == b.actions


def bordered(instance, border: int):
    """The instance on its grid surrounded by ``border`` blocked cells on every side (its cells shifted)."""
    grid = instance.grid
    wall = "@" * (grid.width + 2 * border)
    rows = [wall] * border + ["@" * border + row + "@" * border for row in grid.rows] + [wall] * border
    data = instance.to_json()
    data["grid"] = {"width": len(wall), "height": len(rows), "rows": rows}
    for agent in data["agents"]:
        for key in ("start", "goal"):
            agent[key] = [agent[key][0] + border, agent[key][1] + border]
        agent["pickups"] = [[x + border, y + border] for x, y in agent.get("pickups", [])]
    return parse_instance(data)


def test_the_search_numbers_the_free_cells_alone_and_hands_out_grid_ids():
    """Its tables are as wide as the free cells, and the two numberings convert both ways."""
    problem = LacamProblem(load_shipped_movingai("room-32-32-4", 80))
    free = np.flatnonzero(problem.instance.grid.free_mask)
    assert problem.nfree == free.size < problem.ncells
    assert problem.arrays.dist.shape == (len(set(problem.goals)), free.size)
    assert problem.arrays.neighbors.shape == (free.size, 5)
    assert (problem.grid_cell == free).all()
    assert (problem.compact_cell[problem.grid_cell] == np.arange(free.size)).all()
    assert (problem.compact_cell[~problem.instance.grid.free_mask] == -1).all()
    assert (problem.grid_cell[problem.arrays.goals] == problem.goals).all()
    assert problem.distances(0, 0)[problem.goals[0]] == 0


@pytest.mark.parametrize("pickups", [0, 1])
def test_a_blocked_border_changes_nothing_but_the_cell_ids(pickups):
    """The same map inside a wall 7 cells thick: the search sees the same free cells, finds the same
    configurations (each cell shifted by the wall) and returns the same actions."""
    instance = load_shipped_movingai("random-32-32-20", 100)
    if pickups:
        instance = with_pickups(instance, pickups, seed=4)
    walled = bordered(instance, 7)
    plain, inside = LacamProblem(instance), LacamProblem(walled)
    assert inside.nfree == plain.nfree and inside.ncells == 46 * 46
    assert (inside.arrays.neighbors == plain.arrays.neighbors).all()
    assert (inside.arrays.dist == plain.arrays.dist).all()
    deadline = time.perf_counter() + HANG_GUARD_SECONDS
    first, again = first_solution(plain, deadline), first_solution(inside, deadline)
    assert first.complete and again.complete
    x, y = first.cells % 32, first.cells // 32
    assert (again.cells == (y + 7) * walled.grid.width + x + 7).all()
    assert again.actions == first.actions
    assert (
        solve_lacam(walled, time_limit=2.0, anytime=False).actions
        == solve_lacam(instance, time_limit=2.0, anytime=False).actions
    )


@pytest.mark.parametrize(
    "map_name, agents",
    [("random-32-32-20", 100), ("warehouse-10-20-10-2-1", 60), ("maze-32-32-2", 40), ("room-32-32-4", 80)],
)
@pytest.mark.parametrize("pickups", [0, 2])
def test_repair_on_movingai_with_and_without_pickups(map_name, agents, pickups):
    instance = load_shipped_movingai(map_name, agents)
    if pickups:
        instance = with_pickups(instance, pickups, seed=agents)
    plans = independent_plans(instance)
    outcome = repair(instance, plans, time_limit=20.0, patience=10)
    sim = check(instance, outcome.plans)
    assert sim.conflict_free and sim.success, outcome.report.message
    assert outcome.report.solved
    assert outcome.report.method in ("local", "neighborhood", "lacam", "lns2")
    assert sim.sum_of_costs >= LacamProblem(instance).lower_bound()


@pytest.mark.parametrize("pickups", [0, 1])
def test_when_most_agents_are_in_conflict_everyone_goes_to_lacam_and_is_refined(pickups):
    """150 agents' independent plans on random-32-32-20: nearly all are in a conflict, so the ladder goes
    straight to LaCAM and its refinement; the result is conflict-free, does every task (pickups in order
    included) within the horizon, and says which step and agents."""
    instance = load_shipped_movingai("random-32-32-20", 150)
    if pickups:
        instance = with_pickups(instance, pickups, seed=150)
    plans = independent_plans(instance)
    outcome = repair(instance, plans, time_limit=20.0, patience=10)
    report = outcome.report
    sim = check(instance, outcome.plans)
    assert sim.conflict_free and sim.success, report.message
    assert report.method in ("lacam", "lns2") and report.solved
    assert report.message.startswith(
        f"{len({a for c in simulate(instance, plans).conflicts for a in c.agents})} "
        "of 150 agents are in a conflict: everyone is replanned"
    ), report.message
    assert report.changed_agents == [aid for aid in instance.agent_ids if outcome.plans[aid] != plans[aid]]
    assert "LNS:" in report.message and report.sum_of_costs_after == sim.sum_of_costs


def test_local_repair_changes_only_the_agents_in_conflict():
    instance = load_shipped_movingai("random-32-32-20", 40)
    plans = independent_plans(instance)
    before = simulate(instance, plans)
    in_conflict = {a for c in before.conflicts for a in c.agents}
    outcome = repair(instance, plans, time_limit=20.0, patience=10)
    assert outcome.report.method == "local", outcome.report.message
    assert set(outcome.report.changed_agents) <= in_conflict
    assert simulate(instance, outcome.plans).success


def test_the_neighbourhood_step_frees_an_agent_the_local_step_left_stuck():
    """On random-32-32-20 with 60 agents one agent finds no path around the others in the local step (its
    goal is a dead end behind another agent's goal); replanning the agents in its way after it frees it."""
    instance = load_shipped_movingai("random-32-32-20", 60)
    plans = independent_plans(instance)
    in_conflict = {a for c in simulate(instance, plans).conflicts for a in c.agents}
    outcome = repair(instance, plans, time_limit=20.0, patience=10)
    report = outcome.report
    assert report.method == "neighborhood", report.message
    changed = set(report.changed_agents)
    assert changed - in_conflict, "the neighbourhood replans agents in the way that were in no conflict"
    assert len(changed) < len(instance.agents)
    assert simulate(instance, outcome.plans).success


def test_a_solution_longer_than_the_horizon_is_cut_conflict_free_and_said():
    corridor = parse_instance(
        {
            "name": "corridor",
            "horizon": 6,
            "grid": {"width": 7, "height": 2, "obstacles": [[x, 1] for x in (0, 1, 2, 4, 5, 6)]},
            "agents": [{"id": "a", "start": [0, 0], "goal": [6, 0]}, {"id": "b", "start": [6, 0], "goal": [0, 0]}],
        }
    )
    result = solve_lacam(corridor, time_limit=5.0)
    assert result.steps > corridor.horizon and not result.fits_horizon and not result.solved
    assert "more than the horizon" in result.message
    sim = check(corridor, plans_of(corridor, result.actions))
    assert sim.conflict_free and not sim.success
    outcome = repair(corridor, independent_plans(corridor), time_limit=5.0)
    assert not outcome.report.solved and "horizon" in outcome.report.message
    assert simulate(corridor, outcome.plans).conflict_free


def test_repair_none_and_unsolvable_instances_are_reported():
    instance = load_shipped_movingai("empty-8-8", 6)
    plans = {aid: ["wait"] * instance.horizon for aid in instance.agent_ids}
    assert repair(instance, plans, strategy="none").report.method == "none"
    shared = parse_instance(
        {
            "name": "shared",
            "horizon": 6,
            "grid": {"width": 3, "height": 1},
            "agents": [{"id": "a", "start": [0, 0], "goal": [1, 0]}, {"id": "b", "start": [2, 0], "goal": [1, 0]}],
        }
    )
    report = repair(shared, independent_plans(shared)).report
    assert not report.solved and "share the goal" in report.message
    with pytest.raises(ValueError, match="strategy"):
        repair(instance, plans, strategy="magic")


def test_released_paths_leave_the_rules_as_before():
    index = grid_index(load_shipped_movingai("empty-8-8", 2).grid)
    rules = SpaceTimeRules(index.ncells)
    rules.reserve_path([0, 1, 2, 2])
    snapshot = (set(rules.vertex), set(rules.edges), dict(rules.blocked_from), rules.last_vertex_time(1))
    rules.reserve_path([9, 10, 11, 12, 12])
    rules.release_path([9, 10, 11, 12, 12])
    assert (set(rules.vertex), set(rules.edges), dict(rules.blocked_from), rules.last_vertex_time(1)) == snapshot


async def test_a_200_agent_solve_is_conflict_free_and_complete():
    instance = load_shipped_movingai("random-32-32-20", 200)
    result = await solve(instance, SolveConfig(max_iterations=1, repair_time_limit=4.0))
    sim = simulate(instance, result.final_plans)
    assert sim.conflict_free and sim.success
    assert result.conflict_free and result.success and result.repaired
    assert result.repair.method in ("local", "neighborhood", "lacam", "lns2")


def test_bench_movingai_writes_its_tables_with_the_baseline(tmp_path):
    pytest.importorskip("pymapf")
    from app.experiments import MOVINGAI_MODES, run_movingai_bench

    report = run_movingai_bench(
        maps=("empty-8-8",), counts=(4, 8), time_limit=20.0, out_dir=tmp_path, log=lambda line: None
    )
    assert {(r["agents"], r["mode"]) for r in report["runs"]} == {(k, m) for k in (4, 8) for m in MOVINGAI_MODES}
    for run in report["runs"]:
        assert run["solved"], run
        assert run["soc_over_lb"] >= 1.0
    text = (tmp_path / "movingai.md").read_text()
    assert "pymapf LaCAM (baseline)" in text and "| empty-8-8 | 8 | repair alone | yes |" in text
    assert (tmp_path / "movingai.json").exists() and (tmp_path / "movingai.html").exists()

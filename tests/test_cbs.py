"""CBS: optimal in sum of costs against a joint-state search, conflict-free on MovingAI; the repair reports what
it did."""

import heapq
import itertools
import random

import pytest

from app.core.domain import parse_instance
from app.core.grid import grid_index
from app.core.instances import load_shipped_movingai, preset
from app.core.mapf.cbs import _ConflictBasedSearch, path_conflicts, plans_of, prioritized, solve_cbs
from app.core.mapf.lacam import LacamProblem
from app.core.mapf.repair import repair
from app.core.simulate import simulate
from app.experiments import independent_plans

MOVES = [(0, 1), (0, -1), (1, 0), (-1, 0)]
NO_DEADLINE = float("inf")


def every_task_can_finish(instance) -> bool:
    """No agent is cut off from its task or needs more steps than the horizon, and no two share a goal."""
    problem = LacamProblem(instance)
    return problem.unsolvable_reason() is None and not problem.too_long()


def cbs_plans(instance, plans, node_limit=5_000):
    """CBS's joint plan from ``plans`` (None when it stops at its node limit)."""
    paths, _ = solve_cbs(instance, plans, node_limit=node_limit, deadline=NO_DEADLINE)
    return None if paths is None else plans_of(instance, paths)


def joint_optimum(instance):
    """The least sum of costs over joint plans in which each agent, once finished, stays at its goal.

    Dijkstra over (t, positions, pickups collected, finished) for all agents at once; an agent may finish at
    time t (its cost) when it stands on its goal and what is left to pick up lies there, with time left for
    those pick-ups and the put-down. Every unfinished agent pays 1 per step. None when nothing works.
    """
    grid, horizon = instance.grid, instance.horizon
    agents = instance.agents
    n = len(agents)

    def can_finish(i, cell, stage):
        agent = agents[i]
        rest = agent.pickups[stage:]
        return cell == agent.goal and all(p == agent.goal for p in rest)

    def finish_steps(i, stage):
        p = len(agents[i].pickups)
        return (p - stage) + (1 if p else 0)

    def options(i, cell, stage, t):
        out = []
        if can_finish(i, cell, stage) and t + finish_steps(i, stage) <= horizon:
            out.append(("done", cell, stage))
        if t == horizon:
            return out
        out.append(("go", cell, stage))
        agent = agents[i]
        if stage < len(agent.pickups) and agent.pickups[stage] == cell:
            out.append(("go", cell, stage + 1))
        for dx, dy in MOVES:
            nxt = (cell[0] + dx, cell[1] + dy)
            if grid.free(nxt):
                out.append(("go", nxt, stage))
        return out

    start = (0, tuple(a.start for a in agents), (0,) * n, (False,) * n)
    best = {start: 0}
    heap = [(0, 0, start)]
    counter = itertools.count()
    while heap:
        cost, _, state = heapq.heappop(heap)
        if best.get(state, None) != cost:
            continue
        t, cells, stages, done = state
        if all(done):
            return cost
        choices = []
        for i in range(n):
            if done[i]:
                choices.append([("stay", cells[i], stages[i])])
            else:
                choices.append(options(i, cells[i], stages[i], t))
        for combo in itertools.product(*choices):
            finished = tuple(d or kind == "done" for d, (kind, _, _) in zip(done, combo))
            if all(finished):
                new_state, step = (t, cells, stages, finished), 0
            else:
                if t == horizon:
                    continue
                nxt = tuple(c for _, c, _ in combo)
                if len(set(nxt)) < n:
                    continue
                if any(
                    nxt[i] == cells[j] and nxt[j] == cells[i] and cells[i] != cells[j]
                    for i in range(n)
                    for j in range(i + 1, n)
                ):
                    continue
                new_state = (t + 1, nxt, tuple(s for _, _, s in combo), finished)
                step = sum(not f for f in finished)
            if cost + step < best.get(new_state, 1 << 30):
                best[new_state] = cost + step
                heapq.heappush(heap, (cost + step, next(counter), new_state))
    return None


def random_tiny_instance(seed):
    rng = random.Random(seed)
    side = rng.choice([3, 3, 4])
    n = rng.choice([2, 2, 3]) if side == 3 else rng.choice([2, 3])
    cells = [(x, y) for x in range(side) for y in range(side)]
    obstacles = rng.sample(cells, rng.randint(0, 1))
    free = [c for c in cells if c not in obstacles]
    picked = rng.sample(free, 2 * n + (1 if rng.random() < 0.4 else 0))
    agents = [{"id": f"r{i}", "start": picked[i], "goal": picked[n + i]} for i in range(n)]
    if len(picked) > 2 * n:
        agents[0]["pickups"] = [picked[-1]]
        if rng.random() < 0.3:  # a package lying on the goal: picked up and put down after arriving, for free
            agents[0]["pickups"].append(agents[0]["goal"])
    horizon = rng.randint(5, 8)
    return parse_instance(
        {
            "name": f"tiny{seed}",
            "grid": {"width": side, "height": side, "obstacles": obstacles},
            "horizon": horizon,
            "agents": agents,
        }
    )


def conflicting_seeds(count):
    """Seeds of tiny instances whose independent shortest plans collide (the cases CBS has to work on)."""
    out = []
    for seed in itertools.count():
        instance = random_tiny_instance(seed)
        if every_task_can_finish(instance) and not simulate(instance, independent_plans(instance)).conflict_free:
            out.append(seed)
            if len(out) == count:
                return out


@pytest.mark.parametrize("seed", sorted(set(range(10)) | set(conflicting_seeds(30))))
def test_cbs_is_optimal_in_sum_of_costs_against_a_joint_search(seed):
    instance = random_tiny_instance(seed)
    optimum = joint_optimum(instance)
    if not every_task_can_finish(instance):
        assert optimum is None
        return
    plans = cbs_plans(instance, independent_plans(instance))  # infeasible ones stop at the node limit
    if optimum is None:
        assert plans is None
        return
    sim = simulate(instance, plans)
    assert sim.success and sim.sum_of_costs == optimum
    assert all(len(p) == instance.horizon for p in plans.values())


@pytest.mark.parametrize(
    "name, seed",
    [("hard", s) for s in range(6)] + [("very-hard", s) for s in range(6)] + [("empty-8-8", k) for k in (12, 16)],
)
def test_bypass_and_cardinal_conflicts_keep_the_textbook_optimum(name, seed):
    instance = load_shipped_movingai(name, seed) if name == "empty-8-8" else preset(name, seed)
    if not every_task_can_finish(instance):
        return
    plans = independent_plans(instance)
    results = []
    for enhanced in (True, False):
        search = _ConflictBasedSearch(instance, plans, enhanced=enhanced)
        paths = search.run(node_limit=5_000, deadline=float("inf"))
        results.append(None if paths is None else sum(p.cost for p in paths))
    if None not in results:
        assert results[0] == results[1]


def test_an_agent_parked_on_its_goal_gives_way_to_a_later_pass():
    # r1's goal lies on r0's only way; r1 must wait until r0 has passed, then sit down
    instance = parse_instance(
        {
            "grid": {"width": 5, "height": 2, "obstacles": [[0, 1], [2, 1], [3, 1], [4, 1]]},
            "horizon": 10,
            "agents": [{"id": "r0", "start": [0, 0], "goal": [4, 0]}, {"id": "r1", "start": [1, 1], "goal": [2, 0]}],
        }
    )
    outcome = repair(instance, independent_plans(instance))
    sim = simulate(instance, outcome.plans)
    assert sim.success and outcome.report.method == "cbs"
    assert sim.sum_of_costs == joint_optimum(instance)


def test_conflict_free_on_empty_8_8_with_16_agents_keeping_the_optimal_given_plans():
    instance = load_shipped_movingai("empty-8-8", 16)
    given = independent_plans(instance)
    before = simulate(instance, given)
    assert not before.conflict_free
    plans = cbs_plans(instance, given, node_limit=20_000)
    sim = simulate(instance, plans)
    assert sim.conflict_free and sim.success and sim.sum_of_costs >= before.sum_of_costs
    unchanged = [aid for aid in instance.agent_ids if plans[aid] == given[aid]]
    assert unchanged  # the agents whose shortest plan CBS did not have to change keep it


def test_cbs_and_prioritized_planning_are_deterministic():
    instance = load_shipped_movingai("random-32-32-20", 10)
    plans = independent_plans(instance)
    assert cbs_plans(instance, plans) == cbs_plans(instance, plans)
    shuffled = [[p.actions for p in prioritized(instance, seed=3)] for _ in range(2)]
    assert shuffled[0] == shuffled[1]


def test_a_conflict_free_plan_is_returned_unchanged():
    instance = preset("easy", 0)
    plans = {aid: ["wait"] * instance.horizon for aid in instance.agent_ids}
    outcome = repair(instance, plans)
    assert outcome.plans == plans
    assert outcome.report.method == "none" and outcome.report.changed_agents == []


def test_pickups_are_kept_by_cbs():
    solved = 0
    for seed in range(5):
        instance = preset("hard", seed)
        plans = cbs_plans(instance, independent_plans(instance))
        if plans is not None:
            sim = simulate(instance, plans)
            assert sim.success and all(sim.delivered[a.id] == len(a.pickups) for a in instance.agents)
            solved += 1
    assert solved


def test_an_agent_that_cannot_make_it_in_time_is_named_by_the_repair():
    instance = parse_instance(
        {
            "grid": {"width": 8, "height": 2},
            "horizon": 5,
            "agents": [{"id": "r0", "start": [0, 0], "goal": [7, 0]}, {"id": "r1", "start": [1, 0], "goal": [0, 0]}],
        }
    )
    plans = {"r0": ["move-E"] * 5, "r1": ["move-W"] * 5}
    outcome = repair(instance, plans, time_limit=0.5)
    assert not outcome.report.solved
    assert "more steps alone than the horizon 5: r0 (7 steps)" in outcome.report.message


def test_shared_goals_are_reported():
    instance = parse_instance(
        {
            "grid": {"width": 3, "height": 3},
            "horizon": 6,
            "agents": [{"id": "r0", "start": [0, 0], "goal": [1, 1]}, {"id": "r1", "start": [2, 2], "goal": [1, 1]}],
        }
    )
    outcome = repair(instance, independent_plans(instance))
    assert not outcome.report.solved and "share the goal" in outcome.report.message


def test_cbs_stops_at_its_node_limit():
    instance = load_shipped_movingai("empty-8-8", 16)
    paths, expanded = solve_cbs(instance, independent_plans(instance), node_limit=1, deadline=NO_DEADLINE)
    assert paths is None and expanded == 1


def test_prioritized_paths_avoid_each_other():
    instance = load_shipped_movingai("room-32-32-4", 10)
    paths = prioritized(instance)
    assert path_conflicts([p.cells for p in paths]) == (0, [])
    sim = simulate(instance, {a.id: p.actions for a, p in zip(instance.agents, paths)})
    assert sim.success


def test_count_conflicts_agrees_with_the_simulator():
    rng = random.Random(5)
    instance = parse_instance(
        {
            "grid": {"width": 3, "height": 3},
            "horizon": 6,
            "agents": [{"id": f"r{i}", "start": [i, 0], "goal": [i, 2]} for i in range(3)],
        }
    )
    index = grid_index(instance.grid)
    names = ["move-N", "move-S", "move-E", "move-W", "wait"]
    for _ in range(300):
        plans = {aid: [rng.choice(names) for _ in range(6)] for aid in instance.agent_ids}
        sim = simulate(instance, plans)
        cells = [[index.cell_id((int(x), int(y))) for x, y in row] for row in sim.positions]
        count, found = path_conflicts(cells)
        assert (count == 0) == sim.conflict_free
        if count == sim.total_conflicts:  # no three agents on one cell
            expected = [
                (c.kind, instance.agent_ids.index(c.agents[0]), instance.agent_ids.index(c.agents[1]), c.t)
                for c in sim.conflicts
            ]
            assert [("vertex" if a == b else "swap", i, j, t) for i, j, t, a, b in found] == expected

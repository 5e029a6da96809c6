"""The built-in planner: obeys its constraints, completes its task, relaxes honestly, is reproducible."""

import random

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from app.core.domain import parse_instance
from app.core.grid import Task, grid_index
from app.core.instances import load_shipped_movingai, preset
from app.core.loop.builtin_planner import BuiltinPlanner, constraint_rules
from app.core.loop.constraints import Constraint
from app.core.loop.planner import AgentProblem, Planner
from app.core.mapf.astar import plan_path
from app.core.models import SolveConfig
from app.core.simulate import simulate, single_agent_instance
from app.llm.planner import make_planner

MOVES = {"move-N": (0, 1), "move-S": (0, -1), "move-E": (1, 0), "move-W": (-1, 0)}


def alone(instance, agent_id, actions):
    return simulate(single_agent_instance(instance, agent_id), {agent_id: actions})


def cells_of(result):
    return [tuple(int(v) for v in p) for p in result.positions[0]]


def avoid(agent, cell, t):
    return Constraint(kind="avoid", agent=agent, t=t, cell=cell, other="x")


def reference_plan(instance, agent_id, rng):
    """A task-completing plan with random detours and waits: proof that a plan avoiding anything off it exists."""
    agent = instance.agent(agent_id)
    blocked = set(instance.grid.obstacles)
    grid = instance.grid
    pos, actions = agent.start, []
    for stop in [*agent.pickups, agent.goal]:
        while pos != stop:
            options = [(a, (pos[0] + d[0], pos[1] + d[1])) for a, d in MOVES.items()]
            options = [(a, c) for a, c in options if grid.free(c) and c not in blocked]
            closer = [
                (a, c)
                for a, c in options
                if abs(c[0] - stop[0]) + abs(c[1] - stop[1]) < abs(pos[0] - stop[0]) + abs(pos[1] - stop[1])
            ]
            choice = rng.random()
            if choice < 0.15:
                actions.append("wait")
                continue
            a, pos = rng.choice(closer if (closer and choice < 0.85) else options)
            actions.append(a)
        if stop != agent.goal:
            actions.append("pick-up")
    if agent.pickups:
        actions.append("put-down")
    return actions


@st.composite
def avoid_cases(draw):
    """An open 6x6 instance, a reference plan that fits the horizon and AVOIDs off the reference path."""
    rng = random.Random(draw(st.integers(0, 10_000)))
    cells = [(x, y) for x in range(6) for y in range(6)]
    start, goal, *pickups = rng.sample(cells, 2 + draw(st.integers(0, 2)))
    instance = parse_instance(
        {
            "grid": {"width": 6, "height": 6},
            "horizon": 40,
            "agents": [{"id": "r0", "start": start, "goal": goal, "pickups": pickups}],
        }
    )
    actions = reference_plan(instance, "r0", rng)
    assume(len(actions) <= instance.horizon)
    path = cells_of(alone(instance, "r0", actions))
    path += [path[-1]] * (instance.horizon + 1 - len(path))
    n = draw(st.integers(1, 40))
    constraints = []
    for _ in range(n):
        t = rng.randint(1, instance.horizon)
        cell = rng.choice([c for c in cells if c != path[min(t, len(path) - 1)]])
        constraints.append(avoid("r0", cell, t))
    return instance, actions, constraints


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(avoid_cases())
def test_every_avoid_is_obeyed_when_a_path_exists(case):
    instance, reference, constraints = case
    result = BuiltinPlanner().plan_now(AgentProblem(instance, "r0", instance.horizon, tuple(constraints)))
    assert len(result.actions) == instance.horizon
    assert result.call.error is None and result.call.valid
    sim = alone(instance, "r0", result.actions)
    assert sim.agent_success["r0"] and not sim.invalid_actions
    positions = cells_of(sim)
    for c in constraints:
        assert positions[c.t] != c.cell
    # never worse than the reference plan (which also avoids everything)
    ref = alone(instance, "r0", reference + ["wait"] * (instance.horizon - len(reference)))
    assert sim.costs["r0"] <= ref.costs["r0"]


def test_plain_plan_is_a_shortest_delivery():
    instance = parse_instance(
        {
            "grid": {"width": 5, "height": 5, "obstacles": [[2, 2]]},
            "horizon": 20,
            "agents": [{"id": "r0", "start": [0, 0], "pickups": [[1, 3], [4, 4]], "goal": [4, 4]}],
        }
    )
    result = BuiltinPlanner().plan_now(AgentProblem(instance, "r0", 20))
    sim = alone(instance, "r0", result.actions)
    assert sim.agent_success["r0"] and sim.delivered["r0"] == 2
    assert sim.costs["r0"] == 4 + 1 + 4  # to (1,3), pick-up, to (4,4); the second pick-up and put-down are free
    assert result.actions[9:11] == ["pick-up", "put-down"]
    assert result.call.planner == "builtin" and result.call.prompt is None and result.call.latency_ms >= 0


def test_stagger_keeps_the_agent_out_of_the_region_until_t():
    instance = parse_instance(
        {"grid": {"width": 5, "height": 5}, "horizon": 20, "agents": [{"id": "r1", "start": [4, 0], "goal": [0, 4]}]}
    )
    region = ((0, 3), (0, 4), (1, 4))
    stagger = Constraint(kind="stagger", agent="r1", t=12, region=region, other="r0", delay=2)
    result = BuiltinPlanner().plan_now(AgentProblem(instance, "r1", 20, (stagger,)))
    positions = cells_of(alone(instance, "r1", result.actions))
    assert all(positions[t] not in region for t in range(12))
    assert positions[12] in region and positions[-1] == (0, 4)
    assert result.call.error is None


def test_ties_keep_off_an_avoided_cell_one_step_early_or_late():
    instance = parse_instance(
        {"grid": {"width": 3, "height": 2}, "horizon": 6, "agents": [{"id": "r0", "start": [0, 0], "goal": [2, 1]}]}
    )
    plain = BuiltinPlanner().plan_now(AgentProblem(instance, "r0", 6))
    assert plain.actions[0] == "move-N"  # through (0,1) at t=1
    # r1 is at (0,1) at t=2, so likely there at t=1 or t=3 as well: another shortest plan is taken
    result = BuiltinPlanner().plan_now(AgentProblem(instance, "r0", 6, (avoid("r0", (0, 1), 2),)))
    positions = cells_of(alone(instance, "r0", result.actions))
    assert (0, 1) not in positions[1:4] and positions[3] == (2, 1) and result.call.error is None


# r0 goes east along a 5x2 strip's bottom row; r1 comes west along it; they would trade places at x=2..3
STRIP = parse_instance(
    {
        "grid": {"width": 5, "height": 2},
        "horizon": 10,
        "agents": [{"id": "r0", "start": [0, 0], "goal": [4, 0]}, {"id": "r1", "start": [4, 0], "goal": [0, 0]}],
    }
)


def test_a_reservation_keeps_off_the_others_cells_and_never_trades_places_with_it():
    r0 = cells_of(alone(STRIP, "r0", BuiltinPlanner().plan_now(AgentProblem(STRIP, "r0", 10)).actions))
    reserve = Constraint(kind="reserve", agent="r1", other="r0", t=0, path=tuple(r0[:9]))
    result = BuiltinPlanner().plan_now(AgentProblem(STRIP, "r1", 10, (reserve,)))
    assert result.call.error is None
    r1 = cells_of(alone(STRIP, "r1", result.actions))
    assert all(r1[t] != r0[t] for t in range(1, 9))
    assert not any(r1[t] == r0[t + 1] and r1[t + 1] == r0[t] for t in range(8))
    assert simulate(
        STRIP, {"r0": BuiltinPlanner().plan_now(AgentProblem(STRIP, "r0", 10)).actions, "r1": result.actions}
    ).success


def test_when_all_cannot_be_met_the_reservations_are_kept_and_the_rest_dropped():
    r0 = cells_of(alone(STRIP, "r0", BuiltinPlanner().plan_now(AgentProblem(STRIP, "r0", 10)).actions))
    reserve = Constraint(kind="reserve", agent="r1", other="r0", t=0, path=tuple(r0[:9]))
    impossible = avoid("r1", (0, 0), 10)  # its goal at T
    result = BuiltinPlanner().plan_now(AgentProblem(STRIP, "r1", 10, (reserve, impossible)))
    assert "dropped 1 constraints, kept the 1 reservations" in result.call.error
    r1 = cells_of(alone(STRIP, "r1", result.actions))
    assert all(r1[t] != r0[t] for t in range(1, 9)) and r1[-1] == (0, 0)


def test_a_goal_taken_until_late_searches_the_late_layer_only():
    instance = load_shipped_movingai("warehouse-10-20-10-2-1", 1, horizon=300)
    aid = instance.agent_ids[0]
    goal = instance.agent(aid).goal
    late = Constraint(kind="reserve", agent=aid, other="x", t=250, path=(goal,))
    result = BuiltinPlanner().plan_now(AgentProblem(instance, aid, 300, (late,)))
    positions = cells_of(alone(instance, aid, result.actions))
    assert result.call.error is None and positions[250] != goal and positions[-1] == goal
    index = grid_index(instance.grid)
    path = plan_path(index, Task.of(index, instance.agent(aid)), 300, constraint_rules(index, [late], {}))
    assert path.cost == 251 and path.expanded < 4 * 251  # not every (cell, t) below t = 251


def test_synchronize_is_advice_only():
    instance = preset("easy", 0)
    sync = Constraint(kind="synchronize", agent="r0", t=3)
    with_sync = BuiltinPlanner().plan_now(AgentProblem(instance, "r0", instance.horizon, (sync,)))
    without = BuiltinPlanner().plan_now(AgentProblem(instance, "r0", instance.horizon))
    assert with_sync.actions == without.actions and with_sync.call.error is None


def test_constraints_of_other_agents_are_ignored():
    instance = preset("easy", 0)
    theirs = tuple(avoid("r1", (x, y), t) for x in range(5) for y in range(5) for t in range(1, 11))
    result = BuiltinPlanner().plan_now(AgentProblem(instance, "r0", instance.horizon, theirs))
    assert result.call.error is None


def test_impossible_constraints_are_dropped_and_said_so():
    instance = parse_instance(
        {"grid": {"width": 4, "height": 4}, "horizon": 10, "agents": [{"id": "r0", "start": [0, 0], "goal": [3, 0]}]}
    )
    stay_away = (avoid("r0", (3, 0), 10),)  # the goal at T: no plan can end there
    result = BuiltinPlanner().plan_now(AgentProblem(instance, "r0", 10, stay_away))
    assert "dropped 1 constraints" in result.call.error
    assert result.call.valid
    assert alone(instance, "r0", result.actions).agent_success["r0"]


def test_a_horizon_too_short_gives_the_best_effort_cut_to_the_horizon():
    instance = parse_instance(
        {"grid": {"width": 8, "height": 1}, "horizon": 4, "agents": [{"id": "r0", "start": [0, 0], "goal": [7, 0]}]}
    )
    result = BuiltinPlanner().plan_now(AgentProblem(instance, "r0", 4))
    assert result.actions == ["move-E"] * 4
    assert not result.call.valid and "best effort" in result.call.error


def test_an_unreachable_goal_gives_waits():
    instance = parse_instance(
        {
            "grid": {"width": 3, "height": 1, "obstacles": [[1, 0]]},
            "horizon": 5,
            "agents": [{"id": "r0", "start": [0, 0], "goal": [2, 0]}],
        }
    )
    result = BuiltinPlanner().plan_now(AgentProblem(instance, "r0", 5))
    assert result.actions == ["wait"] * 5 and not result.call.valid and "cannot be reached" in result.call.error


def test_reserved_paths_are_obstacles_in_space_time():
    instance = parse_instance(
        {
            "grid": {"width": 5, "height": 1},
            "horizon": 8,
            "agents": [{"id": "r0", "start": [0, 0], "goal": [2, 0]}, {"id": "r1", "start": [4, 0], "goal": [3, 0]}],
        }
    )
    planner = BuiltinPlanner()
    first = planner.plan_now(AgentProblem(instance, "r0", 8))
    reserved = {"r0": tuple(cells_of(alone(instance, "r0", first.actions)))}
    second = planner.plan_now(AgentProblem(instance, "r1", 8, reserved=reserved))
    assert second.call.error is None
    joint = simulate(instance, {"r0": first.actions, "r1": second.actions})
    assert joint.success


@pytest.mark.parametrize("name", ["easy", "medium", "hard", "very-hard", "complex"])
async def test_plan_joint_is_prioritized_planning(name):
    instance = preset(name, 1)
    problems = [AgentProblem(instance, aid, instance.horizon) for aid in instance.agent_ids]
    results = await BuiltinPlanner().plan_joint(problems)
    sim = simulate(instance, {aid: r.actions for aid, r in zip(instance.agent_ids, results)})
    relaxed = [r for r in results if r.call.error]
    if not relaxed:
        assert sim.success
    # agents placed before any relaxation never collide with each other
    clean = []
    for aid, r in zip(instance.agent_ids, results):
        if r.call.error:
            break
        clean.append(aid)
    assert not [c for c in sim.conflicts if set(c.agents) <= set(clean)]


async def test_async_plan_matches_the_synchronous_one():
    instance = preset("hard", 2)
    problem = AgentProblem(instance, "r2", instance.horizon)
    planner = BuiltinPlanner()
    assert (await planner.plan(problem)).actions == planner.plan_now(problem).actions
    assert isinstance(planner, Planner)


def test_noise_is_reproducible_and_ignores_constraints_sometimes():
    instance = load_shipped_movingai("random-32-32-20", 1)
    aid = instance.agent_ids[0]
    plain = BuiltinPlanner().plan_now(AgentProblem(instance, aid, instance.horizon))
    path = cells_of(alone(instance, aid, plain.actions))
    blocks = tuple(avoid(aid, path[t], t) for t in range(1, len(path)) if path[t] != path[-1])
    noisy = BuiltinPlanner(noise=0.5)
    runs = [
        noisy.plan_now(AgentProblem(instance, aid, instance.horizon, blocks, iteration=k, seed=7)) for k in range(1, 13)
    ]
    again = [
        noisy.plan_now(AgentProblem(instance, aid, instance.horizon, blocks, iteration=k, seed=7)) for k in range(1, 13)
    ]
    assert [r.actions for r in runs] == [r.actions for r in again]
    ignored = [r for r in runs if r.call.error and "noise" in r.call.error]
    assert 0 < len(ignored) < len(runs)
    for r in runs:
        if r not in ignored:
            positions = cells_of(alone(instance, aid, r.actions))
            assert all(positions[c.t] != c.cell for c in blocks)
    always = BuiltinPlanner(noise=1.0).plan_now(AgentProblem(instance, aid, instance.horizon, blocks))
    assert "noise" in always.call.error
    with pytest.raises(ValueError, match="noise"):
        BuiltinPlanner(noise=1.5)


def test_deterministic_without_noise():
    instance = load_shipped_movingai("room-32-32-4", 5)
    planner = BuiltinPlanner()
    for aid in instance.agent_ids:
        problem = AgentProblem(instance, aid, instance.horizon)
        assert planner.plan_now(problem).actions == BuiltinPlanner().plan_now(problem).actions


def test_make_planner_builds_the_builtin_one():
    planner = make_planner(SolveConfig(noise=0.25))
    assert isinstance(planner, BuiltinPlanner) and planner.noise == 0.25 and planner.name == "builtin"


def test_many_constraints_on_a_32x32_map_are_planned():
    instance = load_shipped_movingai("maze-32-32-2", 3, horizon=300)
    aid = instance.agent_ids[0]
    first = BuiltinPlanner().plan_now(AgentProblem(instance, aid, 300))
    path = cells_of(alone(instance, aid, first.actions))
    blocks = tuple(avoid(aid, path[t], t) for t in range(1, 40))
    result = BuiltinPlanner().plan_now(AgentProblem(instance, aid, 300, blocks))
    assert result.call.error is None
    positions = cells_of(alone(instance, aid, result.actions))
    assert all(positions[c.t] != c.cell for c in blocks)

"""Collision repair (MAPF-LNS2): its plans are checked by the exact simulator."""

import random
import re
import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_lacam import check, plans_of, small_instances, with_pickups

from app.core.domain import parse_instance
from app.core.grid import Task, grid_index
from app.core.instances import load_shipped_movingai
from app.core.mapf import repair as repair_module
from app.core.mapf.astar import plan_path
from app.core.mapf.collision_repair import CollisionRepair
from app.core.mapf.lacam import LacamProblem
from app.core.mapf.repair import repair
from app.core.mapf.spacetime import HeldTable, plan_around
from app.experiments import independent_plans


def collision_repair(instance, seconds, seed=0):
    index = grid_index(instance.grid)
    tasks = [Task.of(index, a) for a in instance.agents]
    problem = LacamProblem(instance)
    order = sorted(range(len(tasks)), key=lambda i: -problem.needed(i))
    return CollisionRepair(index, tasks, instance.horizon, random.Random(seed)).run(
        order, time.perf_counter() + seconds
    )


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_instances(), st.booleans())
def test_collision_free_means_conflict_free_and_complete(instance, pickups):
    """With and without pickups: a result without collisions is conflict-free and does every task within the
    horizon (pickups in order, staying at the goal), and the collisions counted are the simulator's."""
    if not pickups:
        instance = instance.model_copy(
            update={"agents": [a.model_copy(update={"pickups": []}) for a in instance.agents]}
        )
    if LacamProblem(instance).unsolvable_reason():
        return
    result = collision_repair(instance, 0.3)
    if result is None:
        return  # some agent cannot do its task within the horizon even alone
    sim = check(instance, plans_of(instance, result.actions))
    assert (result.collisions == 0) == sim.conflict_free
    if result.collisions == 0:
        assert sim.success


def test_a_crowd_is_repaired_without_collisions():
    """200 agents on random-32-32-20: a few find no path in the prioritized pass; the repair removes every
    collision, and the plan is conflict-free and complete."""
    instance = load_shipped_movingai("random-32-32-20", 200)
    result = collision_repair(instance, 60.0)
    assert result.failed_first > 0 and result.collisions == 0, result.message()
    sim = check(instance, plans_of(instance, result.actions))
    assert sim.conflict_free and sim.success
    assert sim.sum_of_costs >= LacamProblem(instance).lower_bound()


def test_the_soft_search_goes_through_a_blocked_corridor_and_counts_it():
    """A corridor held by an agent resting in it: no plan avoids it, the soft search still returns the plan
    with the fewest collisions (as long as the shortest way: waiting does not help)."""
    instance = parse_instance(
        {
            "name": "corridor",
            "grid": {"width": 5, "height": 1, "obstacles": []},
            "horizon": 8,
            "agents": [{"id": "a", "start": [0, 0], "goal": [4, 0]}, {"id": "b", "start": [2, 0], "goal": [2, 0]}],
        }
    )
    index = grid_index(instance.grid)
    tasks = [Task.of(index, a) for a in instance.agents]
    held = HeldTable(index, instance.horizon)
    resting = plan_path(index, tasks[1], instance.horizon)
    held.add(resting.cells)
    assert plan_around(index, tasks[0], instance.horizon, held) is None
    path = plan_around(index, tasks[0], instance.horizon, held, soft=True, weight=4)
    assert path.cost == 4 and held.collisions(path.cells) == 1
    held.remove(resting.cells)
    assert held.empty()


def test_repair_hands_the_collision_repairs_plan_to_the_refinement_when_cheaper(monkeypatch):
    """200 agents: LaCAM's first solution comes first (its time is the first solution's); the collision
    repair's plan costs less, so the refinement starts from it and the report names it. (Without the second
    LaCAM search: with 10 PIBT steps per successor, LaCAM's plan is the cheaper one on this instance.)"""
    monkeypatch.setattr(repair_module, "_MORE_RUNS_SHARE", 0.0)
    instance = load_shipped_movingai("random-32-32-20", 200)
    outcome = repair(instance, independent_plans(instance), time_limit=20.0, patience=10)
    sim = check(instance, outcome.plans)
    assert sim.conflict_free and sim.success, outcome.report.message
    assert outcome.report.method == "lns2", outcome.report.message
    failed = re.search(r"collision repair: (\d+) agents without a path", outcome.report.message)
    assert failed and int(failed.group(1)) > 0, outcome.report.message


def test_repair_skips_the_collision_repair_above_its_agent_limit(monkeypatch):
    monkeypatch.setattr(repair_module, "_LNS2_MAX_AGENTS", 100)
    instance = load_shipped_movingai("random-32-32-20", 200)
    outcome = repair(instance, independent_plans(instance), time_limit=5.0, patience=10)
    assert check(instance, outcome.plans).success, outcome.report.message
    assert outcome.report.method == "lacam", outcome.report.message
    assert "collision repair: skipped, more than 100 agents" in outcome.report.message


def test_with_pickups_the_collision_repair_keeps_their_order():
    instance = with_pickups(load_shipped_movingai("random-32-32-20", 60), 2, seed=3)
    result = collision_repair(instance, 30.0)
    sim = check(instance, plans_of(instance, result.actions))
    assert result.collisions == 0 and sim.conflict_free and sim.success

"""The budgets of a whole solve at scale: the repair's default above 500 agents, the refinement's set-up that
watches the deadline, the Tucker analysis of plans too large for the dense tensor, and the analysis run without
the cyclic garbage collector."""

import gc
import math
import random
import time

import numpy as np
import pytest

from app.core.domain import parse_instance
from app.core.grid import Task, grid_index
from app.core.mapf.neighbourhood_search import NeighbourhoodSearch, paths_from
from app.core.mapf.repair import repair
from app.core.models import LARGE_REFINE_SHARE, REPAIR_SECONDS, SolveConfig
from app.core.tensor import analysis, tucker
from app.core.tensor.encoding import soft_tensor

CROSSING = {
    "name": "crossing",
    "horizon": 10,
    "grid": {"width": 5, "height": 4, "obstacles": []},
    "agents": [{"id": "a", "start": [2, 3], "goal": [2, 2]}, {"id": "b", "start": [0, 0], "goal": [4, 0]}],
}


def test_the_repair_default_above_500_agents_bounds_the_first_solution_and_shares_its_time_after_it():
    config = SolveConfig()
    assert config.repair_seconds(500) == REPAIR_SECONDS and config.refine_share(500) is None
    assert config.repair_seconds(1000) == pytest.approx(20.0) and config.repair_seconds(10_000) == pytest.approx(200.0)
    assert config.refine_share(1000) == LARGE_REFINE_SHARE
    given = SolveConfig(repair_time_limit=10)  # a given limit is all for the repair, the refinement included
    assert given.repair_seconds(1000) == 10 and given.refine_share(1000) is None


def test_with_a_refine_share_the_repair_says_how_long_the_steps_after_the_first_solution_had():
    instance = parse_instance(CROSSING)
    # both at (2, 0) at t = 3
    plans = {"a": ["move-S"] * 3 + ["wait"] * 7, "b": ["move-E"] * 2 + ["wait"] * 8}
    outcome = repair(instance, plans, strategy="lacam", time_limit=30, refine_share=0.2)
    assert outcome.report.solved
    assert "s after the first solution for the steps after it (0.2 of its time)" in outcome.report.message
    plain = repair(instance, plans, strategy="lacam", time_limit=30)
    assert "after the first solution" not in plain.report.message


def test_the_refinement_set_up_stops_at_a_deadline_already_passed_and_leaves_the_plan_as_it_was():
    instance = parse_instance(CROSSING)
    index = grid_index(instance.grid)
    route_b = [(0, 0), (1, 0), (1, 1), (1, 2), (2, 2), (3, 2), (3, 1), (4, 1), (4, 0)]
    route_a = [(2, 3)] * 5 + [(2, 2)]
    cells = np.array(
        [
            [index.cell_id(c) for c in route + [route[-1]] * (instance.horizon + 1 - len(route))]
            for route in (route_a, route_b)
        ]
    )
    actions = [[index.move_name(a, b) if a != b else "wait" for a, b in zip(row, row[1:])] for row in cells.tolist()]
    paths = paths_from(cells, actions)
    tasks = [Task.of(index, a) for a in instance.agents]
    past = time.perf_counter() - 1.0
    lns = NeighbourhoodSearch(index, tasks, 10, 10, paths, random.Random(0), lanes=1, deadline=past)
    assert not lns.ready
    report = lns.run(past)
    assert report.stopped == "the deadline, during its set-up (2 agents)"
    assert paths.costs == [5, 8] and report.cost_after == report.cost_before == 13
    ready = NeighbourhoodSearch(index, tasks, 10, 10, paths, random.Random(0), lanes=1)
    assert ready.ready and ready.run(math.inf).stopped == "the lower bound is reached"


@pytest.mark.parametrize("seed", [0, 1])
def test_the_tucker_of_a_large_plan_matches_the_dense_hosvd_without_making_the_tensor(monkeypatch, seed):
    """Plans with a clear structure (two groups of agents, two phases): the structured route finds the same
    leading factors and error as the dense HOSVD, and a bound that is still at least the error."""
    rng = np.random.default_rng(seed)
    n, horizon = 60, 40
    actions = rng.integers(0, 7, size=(n, horizon))
    actions[: n // 2, : horizon // 2] = 6  # half of the agents wait through the first half
    actions[n // 2 :, horizon // 2 :] = 2
    dense = tucker.tucker_hosvd(soft_tensor(actions, 0.8))
    assert tucker.soft_tucker(actions, 0.8).singular_values[0].size == dense.singular_values[0].size  # small: dense
    monkeypatch.setattr(tucker, "LARGE_TUCKER_STEPS", 0)
    large = tucker.soft_tucker(actions, 0.8, seed=seed)
    assert large.singular_values[0].size < dense.singular_values[0].size  # the structured route was taken
    assert large.relative_error == pytest.approx(dense.relative_error, rel=1e-3)
    assert large.squared_error <= large.error_bound + 1e-9 and large.error_bound >= dense.error_bound - 1e-6
    for mine, theirs in zip(large.factors, dense.factors):
        assert np.abs(mine[:, :2] - theirs[:, :2]).max() < 1e-6  # the leading two columns, signs fixed alike
    np.testing.assert_allclose(large.singular_values[2], dense.singular_values[2], atol=1e-9)


def test_the_analysis_runs_without_the_cyclic_collector_and_turns_it_back_on(monkeypatch):
    seen = []
    original = analysis.soft_tucker

    def spy(*args, **kwargs):
        seen.append(gc.isenabled())
        return original(*args, **kwargs)

    monkeypatch.setattr(analysis, "soft_tucker", spy)
    instance = parse_instance(CROSSING)
    plans = {"a": ["wait"] * 10, "b": ["move-E"] * 4 + ["wait"] * 6}
    assert gc.isenabled()
    analysis.analyze(plans, instance, skip_cp="not needed here")
    assert seen == [False] and gc.isenabled()

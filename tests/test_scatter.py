"""lacam3's scatter: paths within the margin that avoid each other, and PIBT following them."""

import time

import numpy as np

from app.core.domain import parse_instance
from app.core.mapf import scatter as sc
from app.core.mapf.lacam import LacamProblem, first_solution

HANG_GUARD_SECONDS = 600.0  # a deadline the scatter is not expected to reach: it ends on its own


def head_on() -> LacamProblem:
    """Two agents swapping ends of the middle row of an open 7x3 grid: their shortest paths meet head on."""
    return LacamProblem(
        parse_instance(
            {
                "name": "head-on",
                "horizon": 20,
                "grid": {"width": 7, "height": 3},
                "agents": [{"id": "a", "start": [0, 1], "goal": [6, 1]}, {"id": "b", "start": [6, 1], "goal": [0, 1]}],
            }
        )
    )


def followed(problem: LacamProblem, keys, cells, i: int) -> list[int]:
    """Agent i's scatter path in grid ids, read from the table (compact ids) from its start on."""
    path = [int(problem.compact_cell[problem.starts[i]])]
    while (step := sc.guide(keys, cells, i, path[-1], problem.nfree)) != sc.NO:
        path.append(int(step))
    return problem.grid_cell[path].tolist()


def test_scatter_paths_reach_the_goals_within_the_margin_and_avoid_each_other():
    problem = head_on()
    keys, cells, collisions = sc.scatter(problem, seed=0, deadline=time.perf_counter() + 30)
    assert collisions == 0
    paths = [followed(problem, keys, cells, i) for i in range(2)]
    for i, path in enumerate(paths):
        assert path[-1] == problem.goals[i]
        assert len(path) - 1 <= problem.needed(i) + sc.MARGIN
        assert all(b in problem.adjacent[a] for a, b in zip(path, path[1:], strict=False))
    # no cell shared at the same time, and no agent passing the other's goal after it arrived
    longest = max(len(p) for p in paths)
    at = [p + [p[-1]] * (longest - len(p)) for p in paths]
    assert all(x != y for x, y in zip(*at, strict=True))
    assert paths[0] != paths[1][::-1]  # not both on the middle row


def test_pibt_follows_the_scatter_paths():
    problem = head_on()
    keys, cells, _ = sc.scatter(problem, seed=0, deadline=time.perf_counter() + 30)
    spread = first_solution(problem, time.perf_counter() + 30, spread=True)
    plain = first_solution(problem, time.perf_counter() + 30, spread=False)
    assert spread.complete and plain.complete
    for i in range(2):
        path = followed(problem, keys, cells, i)
        assert spread.cells[i, : len(path)].tolist() == path  # nobody in the way: each walks its own path
    assert not np.array_equal(spread.cells, plain.cells)


def test_the_scatter_runs_on_a_big_map_of_few_free_cells():
    """A 1024 x 1024 map (2^20 cells, the most a grid may have) whose only free cells are a strip three rows
    high, two agents swapping its ends on the middle row: a dense (time x cell) table would have 5 x 1034 x
    2^20 entries (5.4 billion); the scatter's tables follow the paths, and they avoid each other."""
    side = 1024
    rows = ["@" * side] * (side - 3) + ["." * side] * 3
    problem = LacamProblem(
        parse_instance(
            {
                "name": "strip",
                "horizon": 2000,
                "grid": {"width": side, "height": side, "rows": rows},
                "agents": [
                    {"id": "a", "start": [0, 1], "goal": [side - 1, 1]},
                    {"id": "b", "start": [side - 1, 1], "goal": [0, 1]},
                ],
            }
        )
    )
    assert problem.nfree == 3 * side
    keys, cells, collisions = sc.scatter(problem, seed=0, deadline=time.perf_counter() + 60)
    assert collisions == 0
    paths = [followed(problem, keys, cells, i) for i in range(2)]
    assert [p[-1] for p in paths] == problem.goals
    assert all(len(p) - 1 <= side - 1 + sc.MARGIN for p in paths)
    longest = max(len(p) for p in paths)
    at = [p + [p[-1]] * (longest - len(p)) for p in paths]
    assert all(x != y for x, y in zip(*at, strict=True))  # never in the same cell at the same time
    found = first_solution(problem, time.perf_counter() + 60)
    assert found.complete and found.steps <= side - 1 + sc.MARGIN


def test_the_hashed_occupancy_table_grows_and_keeps_its_counts():
    """Rows with a zero count are dropped when it grows; the others keep their counts."""
    keys, counts = sc._hashed_table(4)
    fill = np.zeros(1, dtype=np.int64)
    neighbors = np.array([[0, 1, -1, -1, -1], [1, 0, -1, -1, -1]], dtype=np.int32)
    degree = np.array([2, 2], dtype=np.int32)
    resting = np.full(2, 9, dtype=np.int64)
    path = np.array([0, 1, 1, 0], dtype=np.int32)
    for part, sign in ((path, 1), (path[:2], 1), (path[:2], -1)):
        sc._enroll(part, part.size, keys, counts, 0, fill, resting, sign, neighbors, degree, 9)
    bigger, grown = sc._rehashed(keys, counts, fill, 100)
    assert bigger.shape[0] >= 200 and fill[0] == 4

    def count(table, table_counts, cell, t, column):
        return table_counts[sc._find(table, 0, cell, t), column]

    for table, table_counts in ((keys, counts), (bigger, grown)):
        assert [count(table, table_counts, cell, t, 0) for cell, t in ((0, 0), (1, 1), (1, 2), (0, 3))] == [1] * 4
        assert count(table, table_counts, 0, 0, 1) == 1  # leaving cell 0 for its neighbour 1 at t = 0
        assert count(table, table_counts, 1, 2, 1) == 1
        assert count(table, table_counts, 1, 1, 1) == 0  # it waits there
        assert count(table, table_counts, 0, 1, 0) == 0


def test_a_hashed_occupancy_table_gives_the_dense_ones_paths(monkeypatch):
    """warehouse-10-20-10-2-1 with 300 agents, small enough for a dense table: hashed, the scatter finds the same
    paths."""
    from app.core.instances import load_shipped_movingai

    problem = LacamProblem(load_shipped_movingai("warehouse-10-20-10-2-1", 300))
    steps = max(problem.needed(i) for i in range(problem.n)) + sc.MARGIN + 1
    assert sc.occupancy_table(problem.nfree, steps, 1)[2] == steps  # dense
    dense = sc.scatter(problem, seed=0, deadline=time.perf_counter() + HANG_GUARD_SECONDS)
    monkeypatch.setattr(sc, "DENSE_ROWS", 0)
    assert sc.occupancy_table(problem.nfree, steps, 1)[2] == 0  # hashed
    hashed = sc.scatter(problem, seed=0, deadline=time.perf_counter() + HANG_GUARD_SECONDS)
    assert dense[2] == hashed[2] > 0
    paths = [[followed(problem, *table[:2], i) for i in range(problem.n)] for table in (dense, hashed)]
    assert paths[0] == paths[1]


def test_no_scatter_without_agents_it_can_guide():
    problem = LacamProblem(
        parse_instance(
            {
                "name": "pickups",
                "horizon": 20,
                "grid": {"width": 4, "height": 2},
                "agents": [{"id": "a", "start": [0, 0], "pickups": [[3, 1]], "goal": [3, 0]}],
            }
        )
    )
    keys, cells, collisions = sc.scatter(problem, seed=0, deadline=time.perf_counter() + 30)
    assert (keys == sc.NO).all() and collisions == 0


def test_the_scatter_gets_half_of_the_time_left_and_a_quarter_above_2000_agents(monkeypatch):
    from types import SimpleNamespace

    from app.core.mapf import lacam

    budgets = []

    def recording_scatter(problem, seed, deadline):
        budgets.append(deadline - time.perf_counter())
        return np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int32), 0

    monkeypatch.setattr(lacam, "scatter", recording_scatter)
    for agents in (lacam._SCATTER_SHARE_MAX_AGENTS, lacam._SCATTER_SHARE_MAX_AGENTS + 1):
        lacam.scattered(SimpleNamespace(n=agents, guides={}), 0, time.perf_counter() + 100.0)
    assert 49.0 < budgets[0] <= 50.0
    assert 24.0 < budgets[1] <= 25.0

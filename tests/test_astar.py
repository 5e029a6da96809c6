"""The space-time A* against a plain reference search on small random grids with random rules.

The reference is a breadth-first sweep over timesteps of every reachable (cell, packages collected) pair,
written from the rules' meaning alone (it shares no code with app.core.mapf.astar): its first time at which the
agent can be at the goal with only goal-lying pickups left, stay there for good and finish within the horizon
and the cost bound is the optimal cost. Every plan returned is checked against each rule independently and run
through the simulator.
"""

from __future__ import annotations

import random

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.core.domain import Grid, parse_instance
from app.core.grid import UNREACHABLE, Task, grid_index
from app.core.mapf.astar import SpaceTimeRules, plan_path
from app.core.simulate import simulate

_MOVES = {(0, 1): "move-N", (0, -1): "move-S", (1, 0): "move-E", (-1, 0): "move-W"}


class Case:
    """A random grid, task and rules, kept both as SpaceTimeRules and as plain data for the reference."""

    def __init__(self, seed: int):
        r = random.Random(seed)
        self.width, self.height = r.randint(1, 5), r.randint(2, 5)
        cells = [(x, y) for x in range(self.width) for y in range(self.height)]
        self.obstacles = sorted(c for c in cells[1:] if r.random() < 0.15)  # the first cell stays free
        self.free = [c for c in cells if c not in self.obstacles]
        self.start, self.goal = r.choice(self.free), r.choice(self.free)
        self.pickups = [r.choice(self.free) for _ in range(r.choice((0, 0, 1, 2)))]
        self.horizon = r.randint(1, 14)
        self.cost_bound = r.randint(0, self.horizon) if r.random() < 0.2 else None
        self.vertex: set[tuple[tuple[int, int], int]] = set()  # (cell, t): not there then
        self.edges: set[tuple[int, tuple[int, int], tuple[int, int]]] = set()  # (t, a, b): no move a -> b at t
        self.entries: list[tuple[frozenset, int]] = []  # (region, until)
        self.blocked: dict[tuple[int, int], int] = {}  # cell -> taken from then on
        self.index = grid_index(self.grid())
        self.rules = SpaceTimeRules(self.index.ncells)
        cid = self.index.cell_id
        for _ in range(r.randint(0, 10)):
            cell, t = r.choice(self.free), r.randint(1, self.horizon)
            self.vertex.add((cell, t))
            self.rules.forbid_vertex(cid(cell), t)
        for _ in range(r.randint(0, 5)):
            a = r.choice(self.free)
            near = self._neighbours(a)
            if near:
                b, t = r.choice(near), r.randint(0, self.horizon)
                self.edges.add((t, a, b))
                self.rules.forbid_edge(t, cid(a), cid(b))
        for _ in range(r.choice((0, 0, 1, 2))):  # other agents' paths
            path = [r.choice(self.free)]
            for _ in range(r.randint(0, 6)):
                path.append(r.choice(self._neighbours(path[-1]) + [path[-1]]))
            self._reserve(path)
            self.rules.reserve_path([cid(c) for c in path])
        if r.random() < 0.25:
            region = frozenset(r.sample(self.free, min(len(self.free), r.randint(1, 3))))
            until = r.randint(1, self.horizon)
            self.entries.append((region, until))
            self.rules.forbid_entry(frozenset(cid(c) for c in region), until)

    def grid(self):
        from app.core.domain import Grid

        return Grid(width=self.width, height=self.height, obstacles=tuple(self.obstacles))

    def _neighbours(self, cell: tuple[int, int]) -> list[tuple[int, int]]:
        x, y = cell
        return [(x + dx, y + dy) for dx, dy in _MOVES if (x + dx, y + dy) in self.free]

    def _reserve(self, path: list[tuple[int, int]]) -> None:
        """Another agent's path, by the meaning of SpaceTimeRules.reserve_path: it is at path[t] at t until its
        last arrival, no swap with it, and it stays on its final cell from that arrival on."""
        arrival = len(path) - 1
        while arrival > 0 and path[arrival - 1] == path[-1]:
            arrival -= 1
        for t in range(arrival):
            self.vertex.add((path[t], t))
            if path[t] != path[t + 1]:
                self.edges.add((t, path[t + 1], path[t]))
        self.blocked[path[-1]] = min(arrival, self.blocked.get(path[-1], arrival))

    def allowed_at(self, cell: tuple[int, int], t: int) -> bool:
        return (cell, t) not in self.vertex and self.blocked.get(cell, t + 1) > t

    def allowed_move(self, a: tuple[int, int], b: tuple[int, int], t: int) -> bool:
        """The move a -> b between t and t + 1 (a != b)."""
        if (t, a, b) in self.edges:
            return False
        return not any(t + 1 < until and b in region and a not in region for region, until in self.entries)

    def can_finish(self, cell: tuple[int, int], stage: int, t: int) -> bool:
        """At the goal with only goal-lying pickups left, free there from t on, the rest done in the horizon."""
        left = self.pickups[stage:]
        if cell != self.goal or any(p != self.goal for p in left):
            return False
        if any(c == self.goal and s > t for c, s in self.vertex) or self.goal in self.blocked:
            return False
        finish = len(left) + (1 if self.pickups else 0)
        return t + finish <= self.horizon and (self.cost_bound is None or t <= self.cost_bound)

    def reference_cost(self) -> int | None:
        """The earliest t at which some plan can finish, sweeping every reachable (cell, stage) per timestep."""
        layer = {(self.start, 0)}
        for t in range(self.horizon + 1):
            if any(self.can_finish(c, s, t) for c, s in layer):
                return t
            nxt = set()
            for c, s in layer:
                options = [(c, s)] + [(n, s) for n in self._neighbours(c) if self.allowed_move(c, n, t)]
                if s < len(self.pickups) and self.pickups[s] == c:
                    options.append((c, s + 1))
                nxt.update((n, ns) for n, ns in options if self.allowed_at(n, t + 1))
            layer = nxt
        return None

    def check_plan(self, cells: list[int], actions: list[str], cost: int) -> None:
        """The plan obeys every rule, does the task (by the simulator) and costs ``cost``."""
        at = [self.index.cell(c) for c in cells]
        assert len(at) == self.horizon + 1 and len(actions) == self.horizon and at[0] == self.start
        for t in range(self.horizon):
            a, b = at[t], at[t + 1]
            assert self.allowed_at(b, t + 1), f"vertex rule broken at t={t + 1}"
            if a != b:
                assert b in self._neighbours(a) and self.allowed_move(a, b, t), f"move rule broken at t={t}"
                assert actions[t] == _MOVES[(b[0] - a[0], b[1] - a[1])]
            else:
                assert not actions[t].startswith("move-")
        instance = parse_instance(
            {
                "name": "one",
                "horizon": self.horizon,
                "grid": {"width": self.width, "height": self.height, "obstacles": [list(c) for c in self.obstacles]},
                "agents": [
                    {
                        "id": "a",
                        "start": list(self.start),
                        "goal": list(self.goal),
                        "pickups": [list(p) for p in self.pickups],
                    }
                ],
            }
        )
        sim = simulate(instance, {"a": actions})
        assert sim.success and not sim.invalid_actions
        assert sim.costs["a"] == cost
        assert [tuple(int(v) for v in p) for p in sim.positions[0]] == at


@given(st.integers(0, 10**9))
@settings(max_examples=400, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_plan_path_finds_the_reference_optimum_and_obeys_every_rule(seed):
    case = Case(seed)
    expected = case.reference_cost()
    task = Task(
        case.index.cell_id(case.start),
        tuple(case.index.cell_id(p) for p in case.pickups),
        case.index.cell_id(case.goal),
    )
    r = random.Random(seed)
    avoidance = {
        t * case.index.ncells + case.index.cell_id(c): r.randint(1, 2)
        for c in case.free
        for t in range(1, case.horizon)
        if r.random() < 0.3
    }
    for options in ({}, {"rng": random.Random(seed)}, {"avoidance": avoidance}):
        path = plan_path(case.index, task, case.horizon, case.rules, cost_bound=case.cost_bound, **options)
        assert (path is None) == (expected is None), options
        if path is not None:
            assert path.cost == expected, options
            case.check_plan(path.cells, path.actions, path.cost)


def test_a_search_that_gives_up_returns_none_and_the_same_search_without_a_limit_finds_the_plan():
    # other agents' paths leave nothing static after some time: the search cannot end on a static tail early
    case = next(c for c in map(Case, range(1000)) if c.blocked and c.reference_cost() not in (None, 0))
    task = Task(
        case.index.cell_id(case.start),
        tuple(case.index.cell_id(p) for p in case.pickups),
        case.index.cell_id(case.goal),
    )
    assert plan_path(case.index, task, case.horizon, case.rules, cost_bound=case.cost_bound, max_expansions=1) is None
    found = plan_path(case.index, task, case.horizon, case.rules, cost_bound=case.cost_bound)
    assert found is not None and found.cost == case.reference_cost()


def reference_distances(width: int, height: int, blocked: set[tuple[int, int]], target: tuple[int, int]) -> dict:
    """Plain BFS from the target over the free cells, 4-connected."""
    dist = {target: 0}
    frontier = [target]
    while frontier:
        reached = []
        for x, y in frontier:
            for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
                if 0 <= n[0] < width and 0 <= n[1] < height and n not in blocked and n not in dist:
                    dist[n] = dist[(x, y)] + 1
                    reached.append(n)
        frontier = reached
    return dist


@settings(max_examples=150, deadline=None, derandomize=True)
@given(width=st.integers(1, 12), height=st.integers(1, 12), density=st.floats(0, 0.6), seed=st.integers(0, 10**6))
def test_distance_maps_are_the_bfs_distances_with_walls_and_cut_off_parts(width, height, density, seed):
    """The grid index's distance maps (scipy's BFS order, layers found from the parents' positions) against a
    plain BFS, every cell: cut off and blocked cells are UNREACHABLE, a blocked target reaches only itself."""
    r = random.Random(seed)
    cells = [(x, y) for x in range(width) for y in range(height)]
    blocked = {c for c in cells if r.random() < density}
    index = grid_index(Grid(width=width, height=height, obstacles=tuple(sorted(blocked))))
    target = r.choice(cells)
    expected = reference_distances(width, height, blocked, target) if target not in blocked else {target: 0}
    got = index.distances(index.cell_id(target))
    assert got == [expected.get(c, UNREACHABLE) for c in (index.cell(i) for i in range(index.ncells))]


@given(st.integers(0, 10**9))
@settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_rules_allow_exactly_the_paths_that_break_no_vertex_swap_or_resting_rule(seed):
    case = Case(seed)
    r = random.Random(seed)
    path = [case.start]
    for _ in range(r.randint(0, case.horizon)):  # a random walk, waits included
        path.append(r.choice(case._neighbours(path[-1]) + [path[-1]] * 2))
    stays = not any(c == path[-1] and t >= len(path) for c, t in case.vertex) and path[-1] not in case.blocked
    expected = (
        stays
        and all(case.allowed_at(path[t], t) for t in range(1, len(path)))
        and all((t, path[t], path[t + 1]) not in case.edges for t in range(len(path) - 1) if path[t] != path[t + 1])
    )
    assert case.rules.allows([case.index.cell_id(c) for c in path]) == expected

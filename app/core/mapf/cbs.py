"""Conflict-Based Search: the optimal conflict-free joint plan of a small instance, the repair ladder's first step.

Standard CBS (Sharon et al., 2015) with vertex and swap constraints, the shared space-time A*
(:mod:`app.core.mapf.astar`) as its low level, a conflict-avoidance table to break ties between equally cheap
paths, and the bypass of ICBS (adopt a child's path when it costs the same and conflicts less).

Cost: exactly :func:`app.core.simulate.simulate`'s sum of costs (each agent's last arrival at its final
cell; pick-up steps on the way count, the pick-up and put-down done at the goal after arriving are free).
Like every MAPF solver, CBS keeps each agent at its goal from its final arrival on; the low level only
ends at the goal when no later vertex constraint falls on it. CBS is optimal in sum of costs among joint
plans of that form, within the horizon T (a hard bound: no plan is longer than T).

:func:`solve_cbs` gives up at its node limit or deadline (:mod:`app.core.mapf.repair` then goes on with its
ladder). :func:`prioritized` planning (agents in instance order, then a few seeded random orders) is the
baseline CBS is measured against in ``bench/cbs.py``.
"""

from __future__ import annotations

import heapq
import random
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from app.core.domain import Instance
from app.core.grid import GridIndex, Task, grid_index
from app.core.mapf.astar import PathResult, SpaceTimeRules, mdd_levels, plan_path
from app.core.simulate import conflict_pairs, simulate, single_agent_instance

DEFAULT_NODE_LIMIT = 20_000
_PRIORITIZED_ORDERS = 5

# A constraint of the tree: (agent, t, a, b). a == b: not at cell a at time t; else no move a -> b at t.
_Rule = tuple[int, int, int, int]
# A conflict: (i, j, t, a, b). a == b: both at cell a at time t; else i moves a -> b while j moves b -> a.
_Conflict = tuple[int, int, int, int, int]
_MDD_CACHE_ENTRIES = 50_000


@dataclass
class _Node:
    rules: tuple[_Rule, ...]
    paths: list[PathResult]
    cells: np.ndarray  # (N, T+1) cell ids of the paths
    cost: int
    conflicts: int
    found: list[_Conflict]  # the earliest conflicts, see path_conflicts


def solve_cbs(
    instance: Instance, given: dict[str, list[str]], *, node_limit: int = DEFAULT_NODE_LIMIT, deadline: float
) -> tuple[list[PathResult] | None, int]:
    """CBS alone: the optimal conflict-free paths (None when the node limit or the deadline came first) and
    the number of nodes expanded. Agents whose given plan is already optimal start from it."""
    search = _ConflictBasedSearch(instance, given)
    return search.run(node_limit, deadline), search.expanded


class _ConflictBasedSearch:
    def __init__(self, instance: Instance, given: dict[str, list[str]], *, enhanced: bool = True):
        self.enhanced = enhanced  # bypass and cardinal conflicts first; off: textbook CBS (for cross-checks)
        self.instance = instance
        self.horizon = instance.horizon
        self.index: GridIndex = grid_index(instance.grid)
        self.tasks = [Task.of(self.index, a) for a in instance.agents]
        self.given = given
        self.expanded = 0
        self._mdds: dict[tuple[int, tuple[_Rule, ...]], list[set[int]]] = {}

    def run(self, node_limit: int, deadline: float) -> list[PathResult] | None:
        root = self._root()
        if root is None:
            return None
        heap = [(root.cost, root.conflicts, 0, root)]
        counter = 1
        while heap:
            if self.expanded >= node_limit or time.perf_counter() > deadline:
                return None
            _, _, _, node = heapq.heappop(heap)
            if not node.found:
                return node.paths
            self.expanded += 1
            children = []
            conflict = self._choose(node) if self.enhanced else node.found[0]
            for agent, rule in self._branches(conflict):
                child = self._child(node, agent, rule)
                if child is None:
                    continue
                if self.enhanced and child.cost == node.cost and child.conflicts < node.conflicts:
                    # bypass: the new path costs the same and meets the node's own rules too: keep the
                    # node's rules (no split, so no solution is lost) with the better paths
                    children = [self._node(node.rules, child.paths)]
                    break
                children.append(child)
            for child in children:
                heapq.heappush(heap, (child.cost, child.conflicts, counter, child))
                counter += 1
        return None

    def _root(self) -> _Node | None:
        paths: list[PathResult | None] = [self._given_if_optimal(i) for i in range(len(self.tasks))]
        for i, path in enumerate(paths):
            if path is None:
                others = np.array([p.cells for p in paths if p is not None], dtype=np.int64)
                paths[i] = self._low_level(i, (), others)
                if paths[i] is None:
                    return None
        return self._node((), paths)

    def _given_if_optimal(self, i: int) -> PathResult | None:
        """The given plan of agent i when it alone is an optimal plan ending at the goal (kept unchanged)."""
        agent = self.instance.agents[i]
        alone = simulate(single_agent_instance(self.instance, agent.id), {agent.id: self.given[agent.id]})
        cells = [self.index.cell_id((int(x), int(y))) for x, y in alone.positions[0]]
        if alone.invalid_actions or not alone.success or cells[-1] != self.tasks[i].goal:
            return None
        best = plan_path(self.index, self.tasks[i], self.horizon)
        cost = alone.costs[agent.id]
        if best is None or cost != best.cost:
            return None
        return PathResult(cells=cells, actions=list(self.given[agent.id]), cost=cost, expanded=0)

    def _choose(self, node: _Node) -> _Conflict:
        """A cardinal conflict (splitting it raises the cost of both children) if there is one, else a
        semi-cardinal one, else the earliest (ICBS's conflict prioritisation, with MDDs)."""
        semi = None
        for conflict in node.found:
            i, j, t, a, b = conflict
            cardinal_i = self._cardinal(node, i, t, a, b)
            cardinal_j = self._cardinal(node, j, t, b, a)
            if cardinal_i and cardinal_j:
                return conflict
            if semi is None and (cardinal_i or cardinal_j):
                semi = conflict
        return semi or node.found[0]

    def _cardinal(self, node: _Node, agent: int, t: int, a: int, b: int) -> bool:
        """Whether every cheapest path of the agent under the node's rules is at a at t (and at b at t+1)."""
        cost = node.paths[agent].cost
        if a == b and t > cost:
            return True  # it is parked on its goal then: staying away costs more
        if t + (a != b) > cost:
            return False
        mine = tuple(rule for rule in node.rules if rule[0] == agent)
        key = (agent, mine)
        levels = self._mdds.get(key)
        if levels is None:
            if len(self._mdds) >= _MDD_CACHE_ENTRIES:
                self._mdds.clear()
            levels = mdd_levels(self.index, self.tasks[agent], self.horizon, self._rules(agent, mine), cost)
            self._mdds[key] = levels
        return levels[t] == {a} and (a == b or levels[t + 1] == {b})

    def _branches(self, conflict: _Conflict) -> list[tuple[int, _Rule]]:
        i, j, t, a, b = conflict
        if a == b:
            return [(i, (i, t, a, a)), (j, (j, t, a, a))]
        return [(i, (i, t, a, b)), (j, (j, t, b, a))]

    def _child(self, node: _Node, agent: int, rule: _Rule) -> _Node | None:
        rules = node.rules + (rule,)
        path = self._low_level(agent, rules, np.delete(node.cells, agent, axis=0))
        if path is None:
            return None
        paths = list(node.paths)
        paths[agent] = path
        return self._node(rules, paths)

    def _rules(self, agent: int, rules: tuple[_Rule, ...]) -> SpaceTimeRules:
        space_time = SpaceTimeRules(self.index.ncells)
        for k, t, a, b in rules:
            if k == agent:
                if a == b:
                    space_time.forbid_vertex(a, t)
                else:
                    space_time.forbid_edge(t, a, b)
        return space_time

    def _low_level(self, agent: int, rules: tuple[_Rule, ...], others: np.ndarray) -> PathResult | None:
        space_time = self._rules(agent, rules)
        task = self.tasks[agent]
        fastest = plan_path(self.index, task, self.horizon, space_time)
        if fastest is None or len(others) == 0:
            return fastest
        ncells = self.index.ncells
        steps = np.arange(others.shape[1]) * ncells
        avoidance = Counter((others + steps).ravel().tolist())
        if not any((t * ncells + c) in avoidance for t, c in enumerate(fastest.cells)):
            return fastest
        gentler = plan_path(self.index, task, self.horizon, space_time, avoidance=avoidance, cost_bound=fastest.cost)
        return gentler or fastest

    def _node(self, rules: tuple[_Rule, ...], paths: list[PathResult]) -> _Node:
        cells = np.array([p.cells for p in paths], dtype=np.int64)
        count, found = path_conflicts(cells)
        return _Node(
            rules=rules, paths=paths, cells=cells, cost=sum(p.cost for p in paths), conflicts=count, found=found
        )


def path_conflicts(cells: np.ndarray | list[list[int]], limit: int = 64) -> tuple[int, list[_Conflict]]:
    """Vertex and swap conflicts among paths of equal length (cell ids, shape (N, T+1)): their number and
    the earliest ``limit`` of them, found by the simulator's :func:`~app.core.simulate.conflict_pairs`.

    A conflict is ``(i, j, t, a, b)`` with i < j: a vertex conflict at cell a when a == b, else agent i moving
    a -> b while j moves b -> a between t and t+1. Sorted by (t, vertex before swap, i, j), as the simulator
    sorts its conflicts; the count is the simulator's (each pair, time and kind once).
    """
    cells = np.asarray(cells, dtype=np.int64)
    found = conflict_pairs(cells)
    count = len(found[0])
    i, j, t, is_swap = (v[:limit] for v in found)
    a = cells[i, t]
    b = np.where(is_swap, cells[i, np.minimum(t + 1, cells.shape[1] - 1)], a)
    return count, list(zip(*(v.tolist() for v in (i, j, t, a, b))))


def prioritized(instance: Instance, *, seed: int = 0) -> list[PathResult]:
    """Prioritized planning: agents one by one, each avoiding the paths planned before it.

    Tries the instance order, then seeded random orders; returns the best attempt (fewest agents left
    without a path). An agent left without a path gets its shortest plan ignoring the others.
    """
    index = grid_index(instance.grid)
    tasks = [Task.of(index, a) for a in instance.agents]
    rng = random.Random(seed)
    order = list(range(len(tasks)))
    best: tuple[int, list[PathResult]] | None = None
    for attempt in range(_PRIORITIZED_ORDERS):
        if attempt:
            rng.shuffle(order)
        rules = SpaceTimeRules(index.ncells)
        paths: list[PathResult | None] = [None] * len(tasks)
        for i in order:
            paths[i] = plan_path(index, tasks[i], instance.horizon, rules)
            if paths[i] is not None:
                rules.reserve_path(paths[i].cells)
        failed = sum(p is None for p in paths)
        if best is None or failed < best[0]:
            filled = [p or plan_path(index, tasks[i], instance.horizon) for i, p in enumerate(paths)]
            best = (failed, filled)
        if failed == 0:
            break
    return best[1]


def plans_of(instance: Instance, paths: list[PathResult]) -> dict[str, list[str]]:
    return {agent.id: list(path.actions) for agent, path in zip(instance.agents, paths)}

"""The grid as a graph: cell ids, neighbours, BFS distance maps, and each task's distance bounds through its
pickups to its goal (what every search of :mod:`app.core.mapf` reads as its heuristic).

Cells are integer ids ``y * width + x``; a task is the agent's start, ordered pickups and goal as cell ids.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import breadth_first_order

from app.core.domain import Agent, Cell, Grid

UNREACHABLE = 1 << 30
_CACHE_ENTRIES = 1024  # per grid: distance maps and heuristics kept before the cache is emptied
_MOVE_NAMES = {(0, 1): "move-N", (0, -1): "move-S", (1, 0): "move-E", (-1, 0): "move-W"}


class GridIndex:
    """A static grid with integer cell ids, neighbour lists and cached BFS distance maps."""

    def __init__(self, grid: Grid):
        self.width = grid.width
        self.height = grid.height
        self.ncells = grid.width * grid.height
        self.free = grid.free_mask.tolist()
        self.neighbors: list[tuple[int, ...]] = [self._neighbors(c) for c in range(self.ncells)]
        self.around: list[tuple[int, ...]] = [(c,) + self.neighbors[c] for c in range(self.ncells)]  # stay first
        self.move_names: list[dict[int, str]] = [
            {n: self.move_name(c, n) for n in self.neighbors[c]} for c in range(self.ncells)
        ]
        degrees = np.array([len(n) for n in self.neighbors], dtype=np.int64)
        adjacent = np.fromiter((n for ns in self.neighbors for n in ns), dtype=np.int32, count=int(degrees.sum()))
        # float64 edge weights with sorted indices: the form scipy's graph routines check for, so they do not
        # convert the graph on every call (that took a third of each distance map's time)
        self.graph = csr_matrix(
            (np.ones(adjacent.size), adjacent, np.concatenate([[0], np.cumsum(degrees)])),
            shape=(self.ncells, self.ncells),
        )
        self.graph.sort_indices()
        self._distances: dict[int, list[int]] = {}
        self._heuristics: dict[Task, TaskBounds] = {}

    def _neighbors(self, c: int) -> tuple[int, ...]:
        if not self.free[c]:
            return ()
        x, y = c % self.width, c // self.width
        out = []
        for dx, dy in _MOVE_NAMES:  # N, S, E, W
            nx, ny = x + dx, y + dy
            if 0 <= nx < self.width and 0 <= ny < self.height and self.free[ny * self.width + nx]:
                out.append(ny * self.width + nx)
        return tuple(out)

    def cell_id(self, cell: Cell) -> int:
        return cell[1] * self.width + cell[0]

    def cell(self, cid: int) -> Cell:
        return (cid % self.width, cid // self.width)

    def move_name(self, a: int, b: int) -> str:
        return _MOVE_NAMES[(b % self.width - a % self.width, b // self.width - a // self.width)]

    def heuristic(self, task: Task) -> TaskBounds:
        if task not in self._heuristics:
            if len(self._heuristics) >= _CACHE_ENTRIES:
                self._heuristics.clear()
            self._heuristics[task] = TaskBounds(self, task)
        return self._heuristics[task]

    def distances(self, target: int) -> list[int]:
        """4-connected BFS distance of every cell to ``target`` (``UNREACHABLE`` when cut off)."""
        if target not in self._distances:
            if len(self._distances) >= _CACHE_ENTRIES:
                self._distances.clear()
            self._distances[target] = bfs_distances(self.graph, target)
        return self._distances[target]


def bfs_distances(graph: csr_matrix, target: int) -> list[int]:
    """Steps from every node of ``graph`` to ``target`` (``UNREACHABLE`` when cut off).

    scipy's BFS gives the nodes in the order reached and each one's parent. It takes the parents from its
    queue in that order, so along the order the parents' positions never decrease, and each layer ends where
    the parents of the next one start: one binary search per layer instead of a Python step per cell (4 to 9
    times faster on a 256x256 map, as loaded as the machine was, where 400 agents' distance maps took 12 s,
    more than the repair's whole time limit; about the same on 32x32 maps). The list holds one int object per
    distance (``tolist()`` would make one per cell above 256, 28 bytes each: 560 MB more for those 400 maps).
    """
    order, parent = breadth_first_order(graph, target, directed=True, return_predecessors=True)
    position = np.empty(graph.shape[0], dtype=np.int64)
    position[order] = np.arange(order.size)
    parent_position = position[parent[order[1:]]]
    layer_ends = [1]
    while layer_ends[-1] < order.size:
        layer_ends.append(1 + int(np.searchsorted(parent_position, layer_ends[-1])))
    layer = np.full(graph.shape[0], len(layer_ends), dtype=np.int64)  # past the last layer: cut off
    layer[order] = np.repeat(np.arange(len(layer_ends)), np.diff(layer_ends, prepend=0))
    values = np.array([*range(len(layer_ends)), UNREACHABLE], dtype=object)
    return values[layer].tolist()


@lru_cache(maxsize=32)
def grid_index(grid: Grid) -> GridIndex:
    """The (cached) index of a grid: distance maps are computed once per grid and target."""
    return GridIndex(grid)


@dataclass(frozen=True)
class Task:
    """An agent's task on a grid index: start, ordered pickups and goal as cell ids."""

    start: int
    pickups: tuple[int, ...]
    goal: int

    @classmethod
    def of(cls, index: GridIndex, agent: Agent) -> Task:
        return cls(
            index.cell_id(agent.start), tuple(index.cell_id(p) for p in agent.pickups), index.cell_id(agent.goal)
        )


class TaskBounds:
    """Lower bounds through the remaining pickups: ``cost`` to the final arrival, ``total`` to the put-down."""

    def __init__(self, index: GridIndex, task: Task):
        p = len(task.pickups)
        targets = list(task.pickups) + [task.goal]
        self.maps = [index.distances(c) for c in targets]
        trail = p
        while trail > 0 and task.pickups[trail - 1] == task.goal:
            trail -= 1
        self.trail = trail  # stages >= trail may finish at the goal: what is left lies on the goal
        self.npickups = p
        tail = [0] * (p + 1)
        for s in range(p - 1, -1, -1):
            step = 1 if s < trail else 0
            tail[s] = step + self.maps[s + 1][targets[s]] + tail[s + 1]
        self.tail = tail
        # per stage and cell: the bound on the cost, as plain lists for the search's scalar lookups (the last
        # stage's is the goal's distance map itself)
        self.costs = [
            self.maps[s]
            if tail[s] == 0
            else np.minimum(np.asarray(self.maps[s], dtype=np.int64) + tail[s], UNREACHABLE).tolist()
            for s in range(p + 1)
        ]

    @cached_property
    def table(self) -> np.ndarray:
        """``costs`` as one (stages, cells) array, for the compiled search."""
        return np.asarray(self.costs, dtype=np.int64)

    def cost(self, cell: int, stage: int) -> int:
        return self.costs[stage][cell]

    def finish(self, stage: int) -> int:
        """Steps at the goal after the final arrival: the pickups lying there and the put-down."""
        return self.npickups - max(stage, self.trail) + (1 if self.npickups else 0)

    def total(self, cell: int, stage: int) -> int:
        """The bound on the steps to the put-down."""
        return min(self.costs[stage][cell] + self.finish(stage), UNREACHABLE)

"""The grid as a graph: cell ids, neighbours, BFS distance maps, and each task's distance bounds through its
pickups to its goal (what every search of :mod:`app.core.mapf` reads as its heuristic).

Cells are integer ids ``y * width + x``; a task is the agent's start, ordered pickups and goal as cell ids.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from numba import config as numba_config
from numba import njit
from numba.core import caching
from scipy.sparse import csr_matrix

from app.core.domain import Agent, Cell, Grid


def writable_numba_cache() -> None:
    """Numba keeps compiled code next to the files of app.core, else in the user's cache directory; where neither is
    writable (a read-only install run by a user without a home) it would refuse to decorate, so the compiled
    code goes to the temporary directory instead. ``NUMBA_CACHE_DIR`` set by the user always wins."""
    if numba_config.CACHE_DIR:  # type: ignore[attr-defined]  # numba sets its config at run time
        return
    for locator in (caching.InTreeCacheLocator, caching.UserWideCacheLocator):
        if locator.from_function(writable_numba_cache, __file__) is not None:
            return
    numba_config.CACHE_DIR = os.path.join(tempfile.gettempdir(), f"tensor-coord-numba-{os.getuid()}")  # type: ignore[attr-defined]


writable_numba_cache()

UNREACHABLE = 1 << 30
_CACHE_ENTRIES = 1024  # per grid: distance lists and heuristics kept before the cache is emptied
# per grid and cache: bytes of distance lists (8 per cell) or heuristic tables (4 per free cell, a view of the
# goal's distance array without pickups, which keeps it alive) kept before the cache is emptied
_TABLE_CACHE_BYTES = 1_000_000_000
_ARRAY_CACHE_BYTES = 2_000_000_000  # per grid: distance arrays kept (4 bytes per free cell) before it is emptied
_MOVE_NAMES = {(0, 1): "move-N", (0, -1): "move-S", (1, 0): "move-E", (-1, 0): "move-W"}


def free_cell_ids(free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The free cells' grid ids in order (a free cell's compact id is its rank among them) and, per grid id, its
    compact id (-1 for a blocked cell), both int32."""
    free_cells = np.flatnonzero(free).astype(np.int32)
    compact = np.full(free.size, -1, dtype=np.int32)
    compact[free_cells] = np.arange(free_cells.size, dtype=np.int32)
    return free_cells, compact


class GridIndex:
    """A static grid with integer cell ids, neighbour lists and cached BFS distance maps."""

    def __init__(self, grid: Grid):
        self.width = grid.width
        self.height = grid.height
        self.ncells = grid.width * grid.height
        free = grid.free_mask
        self.free = free.tolist()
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
        # each free cell's compact id (its rank among the free cells, -1 for a blocked one): the distance arrays
        # and the heuristic tables are indexed by it, 6 to 10 times smaller than by cell on the benchmark's
        # large maps (orz900d: 978k cells, 96.6k free); the BFS runs on the graph of the free cells
        self.free_cells, self.compact = free_cell_ids(free)
        self.nfree = int(self.free_cells.size)
        self._free_graph = self.graph[self.free_cells][:, self.free_cells].tocsr()
        self._distances: dict[int, list[int]] = {}
        self._arrays: dict[int, np.ndarray] = {}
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

    def _full(self, cache: dict, bytes_per_entry: int) -> bool:
        """The cache holds its most entries: ``_CACHE_ENTRIES``, fewer on a grid where they would take more
        than ``_TABLE_CACHE_BYTES``."""
        return len(cache) >= min(_CACHE_ENTRIES, max(1, _TABLE_CACHE_BYTES // bytes_per_entry))

    def heuristic(self, task: Task) -> TaskBounds:
        if task not in self._heuristics:
            if self._full(self._heuristics, 4 * self.nfree * (1 + len(task.pickups))):
                self._heuristics.clear()
            self._heuristics[task] = TaskBounds(self, task)
        return self._heuristics[task]

    def distances(self, target: int) -> list[int]:
        """4-connected BFS distance of every cell to ``target`` (``UNREACHABLE`` when cut off), as a list for
        the scalar lookups of the searches written in Python."""
        if target not in self._distances:
            if self._full(self._distances, 8 * self.ncells):
                self._distances.clear()
            table = self.distance_array(target)
            reached = table < UNREACHABLE
            # one int object per distance value, shared by the cells at that distance (28 bytes each above 256)
            values = np.array([*range(int(table.max(initial=0, where=reached)) + 1), UNREACHABLE], dtype=object)
            self._distances[target] = values[np.where(reached, table, values.size - 1)].tolist()
        return self._distances[target]

    def distance_array(self, target: int) -> np.ndarray:
        """:meth:`distances` as an int32 array per cell (made from :meth:`free_distances`, not kept)."""
        full = np.full(self.ncells, UNREACHABLE, dtype=np.int32)
        full[self.free_cells] = self.free_distances(target)
        full[target] = 0
        return full

    def free_distances(self, target: int) -> np.ndarray:
        """:meth:`distances` of the free cells, by compact id, as int32 (4 bytes per free cell), the array the
        compiled searches read: one per target, shared by every task that needs it (all ``UNREACHABLE`` for a
        blocked target). The BFS runs in machine code (compiled on first use and cached on disk like the
        searches of :mod:`app.core.mapf`): on a 256x256 map about 0.3 ms, where scipy's took 9 ms."""
        if target not in self._arrays:
            if len(self._arrays) * 4 * self.nfree >= _ARRAY_CACHE_BYTES:
                self._arrays.clear()
            layer = np.full(self.nfree, UNREACHABLE, dtype=np.int32)
            if self.compact[target] >= 0:
                _bfs(self._free_graph.indptr, self._free_graph.indices, self.compact[target], layer)
            self._arrays[target] = layer
        return self._arrays[target]


@njit(cache=True)
def _bfs(indptr: np.ndarray, indices: np.ndarray, target: int, layer: np.ndarray) -> None:
    queue = np.empty(layer.size, dtype=np.int32)
    queue[0] = target
    layer[target] = 0
    head, tail = 0, 1
    while head < tail:
        c = queue[head]
        head += 1
        following = layer[c] + 1
        for k in range(indptr[c], indptr[c + 1]):
            n = indices[k]
            if layer[n] == UNREACHABLE:
                layer[n] = following
                queue[tail] = n
                tail += 1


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
        self._index = index
        self.compact = index.compact
        self.targets = list(task.pickups) + [task.goal]
        arrays = [index.free_distances(c) for c in self.targets]
        trail = p
        while trail > 0 and task.pickups[trail - 1] == task.goal:
            trail -= 1
        self.trail = trail  # stages >= trail may finish at the goal: what is left lies on the goal
        self.npickups = p
        tail = [0] * (p + 1)
        for s in range(p - 1, -1, -1):
            step = 1 if s < trail else 0
            tail[s] = step + int(arrays[s + 1][index.compact[self.targets[s]]]) + tail[s + 1]
        self.tail = tail
        # per stage and free cell (by compact id): the bound on the cost, as one int32 (stages, free cells) array
        # for the compiled searches (a task without pickups: a view of its goal's distance array, shared with the
        # index and with every task of that goal)
        if p == 0:
            self.table = arrays[0][None, :]
        else:
            self.table = np.stack(
                [
                    np.minimum(a.astype(np.int64) + t, UNREACHABLE).astype(np.int32)
                    for a, t in zip(arrays, tail, strict=True)
                ]
            )

    @property
    def maps(self) -> list[list[int]]:
        """Per stage: the distance list to its target (for the searches written in Python; the index keeps
        them, within its cache's bound)."""
        return [self._index.distances(c) for c in self.targets]

    @property
    def costs(self) -> list[list[int]]:
        """``table`` per cell as plain lists, for the scalar lookups of the searches written in Python."""
        if self.npickups == 0:
            return self.maps
        return self._pickup_costs

    @cached_property
    def _pickup_costs(self) -> list[list[int]]:
        rows = []
        for s in range(self.npickups + 1):
            full = np.full(self._index.ncells, UNREACHABLE, dtype=np.int32)
            full[self._index.free_cells] = self.table[s]
            rows.append(full.tolist())
        return rows

    def cost(self, cell: int, stage: int) -> int:
        return self.costs[stage][cell]

    def finish(self, stage: int) -> int:
        """Steps at the goal after the final arrival: the pickups lying there and the put-down."""
        return self.npickups - max(stage, self.trail) + (1 if self.npickups else 0)

    def total(self, cell: int, stage: int) -> int:
        """The bound on the steps to the put-down."""
        return min(self.costs[stage][cell] + self.finish(stage), UNREACHABLE)

    def bound(self, cell: int, stage: int) -> int:
        """:meth:`total` read from ``table``: for a single lookup, without making the lists of every cell."""
        return min(int(self.table[stage, self.compact[cell]]) + self.finish(stage), UNREACHABLE)

"""The compiled low level of the collision repair and the refinement: a space-time A* against held paths.

:class:`HeldTable` counts how many of the paths held are at each (t, cell) (an agent resting at its final cell
counts there up to the horizon) and make each move (t, cell, direction): in dense arrays indexed by (t, cell)
where they fit (``fits``), else in open-addressing hash tables whose memory follows the paths held (a
(t, cell) no path visits takes nothing). The search's per-state arrays are dense or hashed likewise. :func:`plan_around`
plans one agent through its pickups to its goal around them, in one of two modes:

- hard: no collision at all (no (t, cell) taken, no swap, the goal free from the arrival to the horizon): the
  cheapest such plan, as :func:`app.core.mapf.astar.plan_path` with the same rules finds it;
- soft: the plan minimising ``weight`` per collision plus its cost; with ``weight`` above the horizon that is
  the fewest collisions, then the lowest cost (MAPF-LNS2's order).

States are (t, stage, cell) as in :mod:`app.core.mapf.astar`, with its stages, per-stage costs and caps
(``TaskBounds``); the search runs in machine code (numba, compiled on first use and cached on disk: see
docs/configuration.md). The cost is what :func:`app.core.simulate.simulate` reports.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit
from numba.typed import List as TypedList

from app.core.grid import GridIndex, Task, TaskBounds
from app.core.grid import writable_numba_cache as _writable_cache  # noqa: F401  (the kernels' modules import it here)
from app.core.mapf.astar import PathResult, plan_from_steps

_NO_LIMIT = -1
_DIRECTIONS = 4  # N, S, E, W as GridIndex orders them: the reverse of direction d is d ^ 1
# Dense, the table and the search's arrays take about 30 bytes per (t, cell) (and stage): up to this many, a few
# hundred MB (warehouse-10-20-10-2-1 with its horizon of 406 needs 4.1 million). Beyond it (brc202d's 255k cells
# over a horizon of 1060 would need 270 million) they are hash tables, whose memory follows the paths held and
# the states a search visits.
MAX_DENSE_STATES = 12_000_000
_EMPTY = -1  # a free slot of a hash table's keys
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: a key times this, its bits from the 32nd on
_MIN_SLOTS = 1 << 12
_FIRST_STATE_SLOTS = 1 << 16  # a hashed workspace's first size: doubled whenever a search fills half of it
# hashed: per free cell and span of 2^_SPAN_BITS steps, how many (t, cell) of the paths held lie there; the search
# looks a count up in the hash tables only where that is not zero (most cells are free of paths most of the time)
_SPAN_BITS = 4


@lru_cache(maxsize=8)
def step_table(index: GridIndex) -> np.ndarray:
    """Per cell: itself (the wait), then its neighbour to the N, S, E and W (-1 where blocked or off the grid);
    one per grid, read by every table of it."""
    table = np.full((index.ncells, 1 + _DIRECTIONS), -1, dtype=np.int32)
    width = index.width
    offsets = (width, -width, 1, -1)
    for c in range(index.ncells):
        if not index.free[c]:
            continue
        table[c, 0] = c
        for n in index.neighbors[c]:
            table[c, 1 + offsets.index(n - c)] = n
    return table


def fits(index: GridIndex, horizon: int, tasks: list[Task]) -> bool:
    """Whether dense arrays (a held table's and the search's) for these tasks fit the memory they may take."""
    stages = 1 + max((len(task.pickups) for task in tasks), default=0)
    return (horizon + 1) * index.ncells * stages <= MAX_DENSE_STATES


class HeldTable:
    """The paths held (each a cell per t = 0..horizon), counted per (t, cell) and per move: ``dense`` (the
    default where (horizon + 1) x cells fit ``MAX_DENSE_STATES``) in arrays indexed by key, else in hash tables
    (keys and counts, a slot per key ever held, emptied of zero counts when they are rebuilt)."""

    def __init__(self, index: GridIndex, horizon: int, *, dense: bool | None = None):
        self.index, self.horizon = index, horizon
        self.ncells, self.width = index.ncells, index.width
        self.dense = (horizon + 1) * index.ncells <= MAX_DENSE_STATES if dense is None else dense
        # counts of agents (at most 32767 agents), per key t * ncells + cell and (t * ncells + cell) * 4 + direction;
        # hashed: ``at`` and ``moves`` are the counts per slot, ``at_keys`` and ``move_keys`` the slots' keys
        # (empty arrays when dense), ``fill`` the slots taken in each, ``busy`` the counts per free cell and span
        # (see ``_SPAN_BITS``; empty when dense)
        no_keys = np.empty(0, dtype=np.int64)
        if self.dense:
            self.at = np.zeros((horizon + 1) * index.ncells, dtype=np.int16)
            self.moves = np.zeros(max(horizon, 1) * index.ncells * _DIRECTIONS, dtype=np.int16)
            self.at_keys, self.move_keys = no_keys, no_keys
            self.busy = np.zeros((0, 0), dtype=np.int16)
        else:
            self.at_keys, self.at = _hash_table(_MIN_SLOTS)
            self.move_keys, self.moves = _hash_table(_MIN_SLOTS)
            self.busy = np.zeros((index.nfree, (horizon >> _SPAN_BITS) + 1), dtype=np.int16)
        self.fill = np.zeros(2, dtype=np.int64)
        self.steps = step_table(index)
        self._workspace = _Workspace(0, dense=True)
        warm_up()

    @property
    def counts(self) -> tuple:
        """What the compiled functions read: (at, at_keys, moves, move_keys, fill, busy, the compact cell ids)."""
        return self.at, self.at_keys, self.moves, self.move_keys, self.fill, self.busy, self.index.compact

    def add(self, cells) -> None:
        self.make_room(1)
        _hold(self.counts, _row(cells), self.ncells, self.width, 1)

    def add_rows(self, rows: np.ndarray) -> None:
        """:meth:`add` each row (a path) of ``rows``."""
        self.make_room(rows.shape[0])
        _hold_rows(self.counts, np.asarray(rows, dtype=np.int64), self.ncells, self.width)

    def copy(self) -> HeldTable:
        """A table of its own holding the same paths (for a search in another thread)."""
        twin = copy.copy(self)
        twin.at, twin.at_keys, twin.moves, twin.move_keys = (a.copy() for a in self.counts[:4])
        twin.fill, twin.busy = self.fill.copy(), self.busy.copy()
        twin._workspace = _Workspace(0, dense=True)
        return twin

    def remove(self, cells) -> None:
        _hold(self.counts, _row(cells), self.ncells, self.width, -1)

    def add_at(self, t: int, cell: int) -> None:
        """One agent more at the cell at time t."""
        self.make_room(1)
        _add_at(self.counts, t, cell, self.ncells, 1)

    def add_move(self, t: int, a: int, b: int) -> None:
        """One agent more moving from a to b (neighbours) between t and t + 1."""
        self.make_room(1)
        _add(self.moves, self.move_keys, (t * self.ncells + a) * 4 + _direction(a, b, self.width), 1, self.fill, 1)
        if not self.dense:  # for the search's filter, as if an agent were at a then
            self.busy[self.index.compact[a], t >> _SPAN_BITS] += 1

    def count_at(self, t: int, cell: int) -> int:
        return int(_count(self.at, self.at_keys, t * self.ncells + cell))

    def count_move(self, t: int, a: int, b: int) -> int:
        """Agents moving from a to b (neighbours) between t and t + 1."""
        return int(_count(self.moves, self.move_keys, (t * self.ncells + a) * 4 + _direction(a, b, self.width)))

    def collisions(self, cells) -> int:
        """Collisions of a path (not held) with the paths held: agents met at each (t, cell) and swaps."""
        return int(_collisions(self.counts, _row(cells), self.ncells, self.width))

    def allows(self, cells) -> bool:
        return self.collisions(cells) == 0

    def make_room(self, paths: int) -> None:
        """Hashed: room for ``paths`` more paths' keys with no table more than half full (a table is rebuilt,
        without its zero counts, at least twice as large as what it then holds)."""
        if self.dense:
            return
        for which, need in ((0, paths * (self.horizon + 1)), (1, paths * self.horizon)):
            keys = self.at_keys if which == 0 else self.move_keys
            if 2 * (int(self.fill[which]) + need) <= keys.shape[0]:
                continue
            counts = self.at if which == 0 else self.moves
            held = int(np.count_nonzero(counts))
            size = _MIN_SLOTS
            while size < 4 * (held + need):
                size *= 2
            keys, counts = _rehashed(keys, counts, size)
            if which == 0:
                self.at_keys, self.at = keys, counts
            else:
                self.move_keys, self.moves = keys, counts
            self.fill[which] = held

    def plan(
        self,
        task: Task,
        *,
        cost_bound: int | None = None,
        max_expansions: int | None = None,
        soft: bool = False,
        weight: int = 1,
    ) -> PathResult | None:
        """:func:`plan_around` these paths."""
        return plan_around(
            self.index,
            task,
            self.horizon,
            self,
            soft=soft,
            weight=weight,
            cost_bound=cost_bound,
            max_expansions=max_expansions,
        )

    def empty(self) -> bool:
        return not self.at.any() and not self.moves.any()

    def workspace(self, nstates: int) -> _Workspace:
        """The search's per-state arrays for ``nstates`` states: dense with a dense table when they fit
        ``MAX_DENSE_STATES``, else hashed (grown by the search as it goes)."""
        dense = self.dense and nstates <= MAX_DENSE_STATES
        if self._workspace.dense != dense or (dense and self._workspace.size < nstates):
            self._workspace = _Workspace(nstates, dense=dense)
        return self._workspace

    def propose(
        self,
        fleet: Fleet,
        plans: FleetPlans,
        order: np.ndarray,
        limit: int,
        max_expansions: int,
        deadline: float | None = None,
    ) -> Proposal:
        """Replan the agents of ``order`` (held, as ``plans`` has them), one after another, around all the
        other paths held: their new plans and the gain over their old ones (fewer agents finishing after
        ``limit``, then a lower sum of costs), -1 when they are worse or some agent found no plan. An equal
        cost is a gain of 0: taking such plans moves the refinement along a plateau. The table and ``plans``
        stay as they were (:meth:`exchange` takes a proposal). An agent whose search gives up (after
        ``max_expansions`` states) keeps its old plan when the plans found before it left that one valid.
        Without a late agent in the group, each search is bounded by what the group's old cost leaves (no
        worse in sum), and by the agent's old cost while its old plan is valid. The compiled call releases the
        interpreter's lock (tables of their own can propose in threads) and does not look at the ``deadline``
        (a neighbourhood takes milliseconds)."""
        work = self.workspace((self.horizon + 1) * fleet.nstages * self.ncells)
        size = order.shape[0]
        self.make_room(size)
        new = Proposal(
            order,
            np.empty((size, self.horizon + 1), dtype=np.int64),
            np.empty((size, self.horizon + 1), dtype=np.int64),
            np.empty(size, dtype=np.int64),
            np.empty(size, dtype=np.int64),
            0,
        )
        gain, work.stamp, work.keys, work.states = _propose(
            self.counts,
            self.steps,
            self.ncells,
            self.width,
            self.horizon,
            limit,
            max_expansions,
            fleet.tables,
            fleet.finishes,
            fleet.pickups,
            fleet.npickups,
            fleet.starts,
            fleet.goals,
            fleet.trails,
            fleet.lowers,
            plans.cells,
            plans.stages,
            plans.costs,
            plans.finish,
            order,
            work.states,
            work.keys,
            work.stamp,
            new.cells,
            new.stages,
            new.costs,
            new.finish,
        )
        new.gain = int(gain)
        return new

    def exchange(self, old: np.ndarray, new: np.ndarray) -> bool:
        """Hold the paths ``new`` (rows) instead of ``old`` when they collide with nothing else held; whether
        they did (else the table stays as it was)."""
        self.make_room(new.shape[0])
        return bool(_exchange(self.counts, old, new, self.ncells, self.width))


@dataclass
class Proposal:
    """New plans for the agents of ``order`` (rows as in :class:`FleetPlans`) and their gain (-1: worse)."""

    order: np.ndarray
    cells: np.ndarray
    stages: np.ndarray
    costs: np.ndarray
    finish: np.ndarray
    gain: int


class Fleet:
    """Per agent, what the compiled searches of :meth:`HeldTable.propose` read: its cost-bound tables
    (stages x free cells, by compact id; agents of one goal without pickups share one), the steps at the goal
    after the final arrival per stage, its pickups (padded with -1), start, goal, trail (see ``TaskBounds``)
    and lower bound (its cost alone)."""

    def __init__(self, index: GridIndex, tasks: list[Task], heuristics: list[TaskBounds] | None = None):
        if heuristics is None:
            heuristics = [index.heuristic(task) for task in tasks]
        self.nstages = 1 + max((h.npickups for h in heuristics), default=0)
        self.tables = TypedList([h.table for h in heuristics])
        self.finishes = np.array([[h.finish(s) for s in range(self.nstages)] for h in heuristics], dtype=np.int64)
        self.pickups = np.full((len(tasks), self.nstages), -1, dtype=np.int64)
        for i, task in enumerate(tasks):
            self.pickups[i, : len(task.pickups)] = task.pickups
        self.npickups = np.array([h.npickups for h in heuristics], dtype=np.int64)
        self.starts = np.array([task.start for task in tasks], dtype=np.int64)
        self.goals = np.array([task.goal for task in tasks], dtype=np.int64)
        self.trails = np.array([h.trail for h in heuristics], dtype=np.int64)
        self.lowers = np.array(
            [h.table[0, index.compact[task.start]] for h, task in zip(heuristics, tasks, strict=True)], dtype=np.int64
        )


class FleetPlans:
    """The agents' plans as arrays: per agent its cell and stage
    (pick-ups and put-down done) at t = 0..horizon, its cost (last arrival at its final cell) and finish (the
    step after which nothing but waiting is left)."""

    def __init__(self, cells: np.ndarray, stages: np.ndarray, costs: np.ndarray, finish: np.ndarray):
        self.cells, self.stages = cells, stages
        self.costs, self.finish = costs, finish


class _Workspace:
    """Per-state arrays the search reuses from call to call (a state is valid when its stamp is the call's):
    ``states`` = (slots, seen, closed, best, parent). Dense, they are indexed by the state's key and ``slots``
    is empty; hashed, ``slots`` holds the key of each slot (a slot is taken in a call when its ``seen`` is the
    call's stamp, so a new stamp empties the table); a search that fills half of them has them doubled and
    runs again."""

    def __init__(self, size: int, *, dense: bool):
        self.size, self.dense = size, dense
        if dense:
            slots = np.empty(0, dtype=np.int64)
        else:
            size = _FIRST_STATE_SLOTS
            slots = np.zeros(size, dtype=np.int64)
        self.states = (
            slots,
            np.zeros(size, dtype=np.int32),
            np.zeros(size, dtype=np.int32),
            np.zeros(size, dtype=np.int32),
            np.zeros(size, dtype=np.int32 if dense else np.int64),  # a dense key fits ``MAX_DENSE_STATES``
        )
        self.keys = np.zeros(min(max(size, 16), 1 << 16), dtype=np.int64)  # the queue's entries: grown when needed
        self.stamp = 0

    def next_stamp(self) -> int:
        self.stamp += 1
        if self.stamp >= _STAMP_LIMIT:
            self.states[1][:] = 0
            self.states[2][:] = 0
            self.stamp = 1
        return self.stamp


def plan_around(
    index: GridIndex,
    task: Task,
    horizon: int,
    held: HeldTable,
    *,
    soft: bool = False,
    weight: int = 1,
    cost_bound: int | None = None,
    max_expansions: int | None = None,
) -> PathResult | None:
    """The agent's plan of ``horizon`` actions around the paths ``held`` (see the module docstring for the
    modes); ``cost_bound`` keeps only plans of at most that cost; None when there is no plan within the
    horizon (and the bound), or after ``max_expansions`` states."""
    h = index.heuristic(task)
    if h.total(task.start, 0) > horizon or (cost_bound is not None and h.cost(task.start, 0) > cost_bound):
        return None
    nstages = h.npickups + 1
    bound = horizon if cost_bound is None else min(cost_bound, horizon)
    caps = np.array([min(bound, horizon - h.finish(s)) for s in range(nstages)], dtype=np.int64)
    work = held.workspace((horizon + 1) * nstages * index.ncells)
    out = np.empty(horizon + 1, dtype=np.int64)
    out_stages = np.empty(horizon + 1, dtype=np.int64)
    length = _FULL
    while length == _FULL:
        length, expanded, work.keys = _astar_around(
            held.counts,
            held.steps,
            h.table,
            caps,
            np.asarray(task.pickups, dtype=np.int64),
            task.start,
            task.goal,
            h.trail,
            horizon,
            index.ncells,
            soft,
            weight,
            _NO_LIMIT if max_expansions is None else max_expansions,
            work.states,
            work.keys,  # grown by the search when it needs more room
            work.next_stamp(),
            out,
            out_stages,
        )
        if length == _FULL:
            work.states = _doubled(work.states)
    if length < 0:
        return None
    steps = list(zip(out[:length].tolist(), out_stages[:length].tolist()))
    return plan_from_steps(index, h, horizon, steps, int(expanded))


_STAMP_LIMIT = 1 << 30
_FULL = -2  # a search's answer when its hashed workspace is half full

_warm = False


def warm_up() -> None:
    """Load the compiled searches (or compile them, seconds, when no cache holds them yet): the first held
    table of a process does it, so that no timed search pays it; the service calls it at its start."""
    global _warm
    if _warm:
        return
    _warm = True
    from app.core.domain import Grid
    from app.core.grid import grid_index

    index = grid_index(Grid.of_obstacles(2, 2, ()))
    for dense in (True, False):
        held = HeldTable(index, 3, dense=dense)
        held.add([1, 1, 1, 1])
        for soft in (False, True):
            plan_around(index, Task(0, (2,), 3), 3, held, soft=soft, weight=2)
        held.collisions([0, 1, 3, 3])
        tasks = [Task(0, (), 3), Task(1, (), 1)]
        plans = FleetPlans(
            np.array([[0, 1, 3, 3], [1, 1, 1, 1]], dtype=np.int64),
            np.zeros((2, 4), dtype=np.int64),
            np.array([2, 0], dtype=np.int64),
            np.array([2, 0], dtype=np.int64),
        )
        held.add_rows(plans.cells[:1])
        held = held.copy()
        proposal = held.propose(Fleet(index, tasks), plans, np.array([0], dtype=np.int64), 3, 100)
        held.exchange(plans.cells[:1], proposal.cells)
    held.make_room(_MIN_SLOTS)  # rebuilds the hashed table
    agents_in_the_way(plans.cells, np.array([0, 1], dtype=np.int64), np.ones(2, dtype=np.bool_), 2)


def _row(cells) -> np.ndarray:
    return cells if isinstance(cells, np.ndarray) and cells.dtype == np.int64 else np.asarray(cells, dtype=np.int64)


@njit(cache=True, inline="always")
def _direction(a, b, width):
    delta = b - a
    if delta == width:
        return 0
    if delta == -width:
        return 1
    if delta == 1:
        return 2
    return 3


def _hash_table(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Empty keys and zero counts of ``size`` (a power of two) slots."""
    return np.full(size, _EMPTY, dtype=np.int64), np.zeros(size, dtype=np.int16)


@njit(cache=True)
def _rehashed(keys, counts, size):
    """The keys with a count other than zero, in new tables of ``size`` slots."""
    new_keys = np.full(size, _EMPTY, dtype=np.int64)
    new_counts = np.zeros(size, dtype=counts.dtype)
    for slot in range(keys.shape[0]):
        if keys[slot] != _EMPTY and counts[slot] != 0:
            to = _slot(new_keys, keys[slot])
            new_keys[to] = keys[slot]
            new_counts[to] = counts[slot]
    return new_keys, new_counts


@njit(cache=True, inline="always")
def _home(key, mask):
    return np.int64((np.uint64(key) * _GOLDEN) >> np.uint64(32)) & mask


@njit(cache=True, inline="always")
def _slot(keys, key):
    """The slot of ``key`` in a hash table with linear probing, or the free slot where it would go."""
    mask = keys.shape[0] - 1
    slot = _home(key, mask)
    while keys[slot] != key and keys[slot] != _EMPTY:
        slot = (slot + 1) & mask
    return slot


@njit(cache=True, inline="always")
def _count(counts, keys, key):
    """The count of ``key``: dense (no ``keys``) at its index, else in its slot."""
    if keys.shape[0] == 0:
        return np.int64(counts[key])
    slot = _slot(keys, key)
    return np.int64(counts[slot]) if keys[slot] == key else np.int64(0)


@njit(cache=True, inline="always")
def _add(counts, keys, key, delta, fill, which):
    if keys.shape[0] == 0:
        counts[key] += delta
        return
    slot = _slot(keys, key)
    if keys[slot] != key:
        keys[slot] = key
        fill[which] += 1
    counts[slot] += delta


@njit(cache=True, inline="always")
def _add_at(held, t, cell, ncells, delta):
    at, at_keys, _, _, fill, busy, compact = held
    _add(at, at_keys, t * ncells + cell, delta, fill, 0)
    if at_keys.shape[0] > 0:
        busy[compact[cell], t >> _SPAN_BITS] += delta


@njit(cache=True)
def _hold(held, cells, ncells, width, delta):
    at, at_keys, moves, move_keys, fill, busy, compact = held
    dense = at_keys.shape[0] == 0  # dense: indexed in place (a call per step would cost its reference counts)
    for t in range(cells.shape[0]):
        if dense:
            at[t * ncells + cells[t]] += delta
        else:
            _add(at, at_keys, t * ncells + cells[t], delta, fill, 0)
            busy[compact[cells[t]], t >> _SPAN_BITS] += delta
    for t in range(cells.shape[0] - 1):
        a, b = cells[t], cells[t + 1]
        if a != b:
            key = (t * ncells + a) * 4 + _direction(a, b, width)
            if dense:
                moves[key] += delta
            else:
                _add(moves, move_keys, key, delta, fill, 1)


@njit(cache=True)
def _hold_rows(held, rows, ncells, width):
    for j in range(rows.shape[0]):
        _hold(held, rows[j], ncells, width, 1)


@njit(cache=True)
def _collisions(held, cells, ncells, width):
    at, at_keys, moves, move_keys, _, _, _ = held
    dense = at_keys.shape[0] == 0
    total = 0
    for t in range(cells.shape[0]):
        total += at[t * ncells + cells[t]] if dense else _count(at, at_keys, t * ncells + cells[t])
    for t in range(cells.shape[0] - 1):
        a, b = cells[t], cells[t + 1]
        if a != b:
            key = (t * ncells + b) * 4 + _direction(b, a, width)
            total += moves[key] if dense else _count(moves, move_keys, key)
    return total


@njit(cache=True)
def _grown(array, size, fill):
    bigger = np.full(max(2 * array.shape[0], size), fill, dtype=array.dtype)
    bigger[: array.shape[0]] = array
    return bigger


@njit(cache=True, inline="always")
def _find(slots, seen, stamp, key):
    """The index of a state in the workspace: its key when dense (no ``slots``), else its slot (taken in this
    call, or the free one where it would go)."""
    if slots.shape[0] == 0:
        return key
    mask = slots.shape[0] - 1
    slot = _home(key, mask)
    while seen[slot] == stamp and slots[slot] != key:
        slot = (slot + 1) & mask
    return slot


@njit(cache=True)
def _doubled(states):
    """An empty hashed workspace twice as large (a search that filled half of one starts again in it: growing
    it within the search's loop would slow every dense search down by half)."""
    size = 2 * states[0].shape[0]
    return (
        np.zeros(size, dtype=states[0].dtype),
        np.zeros(size, dtype=states[1].dtype),
        np.zeros(size, dtype=states[2].dtype),
        np.zeros(size, dtype=states[3].dtype),
        np.zeros(size, dtype=states[4].dtype),
    )


@njit(cache=True)
def _astar_around(
    held,
    steps,
    costs,
    caps,
    pickups,
    start,
    goal,
    trail,
    horizon,
    ncells,
    soft,
    weight,
    limit,
    states,
    keys,
    stamp,
    out,
    out_stages,
):
    """A* over states key = (t * nstages + stage) * ncells + cell, with a bucket queue: one bucket per priority
    f (+ weight x collisions met), each a stack (the latest entry first: the deeper states of a bucket go
    first). ``keys`` and ``links`` hold the entries; a key of ``nstates`` or more ends the plan resting at the
    goal from state key - nstates on (soft mode). Returns (steps of the plan up to its arrival, -1 or ``_FULL``
    when a hashed workspace ``states`` is half full, states expanded, keys)."""
    at, at_keys, moves, move_keys, _, busy, compact = held
    filtered = at_keys.shape[0] > 0  # hashed: the counts are looked up where ``busy`` is not zero
    hashed = states[0].shape[0] > 0
    nstages = costs.shape[0]
    npickups = nstages - 1
    per_step = nstages * ncells
    nstates = (horizon + 1) * per_step
    # resting[t]: collisions of staying at the goal from t to the horizon
    resting = np.zeros(horizon + 2, dtype=np.int64)
    for t in range(horizon, -1, -1):
        there = np.int64(at[t * ncells + goal]) if not filtered else _count(at, at_keys, t * ncells + goal)
        resting[t] = resting[t + 1] + there
    floor = 0
    if not soft:  # no plan ends before the goal is free for good: every f is at least that
        floor = horizon + 1
        for t in range(horizon, -1, -1):
            if resting[t] > 0:
                break
            floor = t
        if floor > caps[nstages - 1]:
            return -1, 0, keys
    heads = np.full(horizon + 2, -1, dtype=np.int64)  # per priority: its latest entry
    links = np.empty(keys.shape[0], dtype=np.int64)  # per entry: the one pushed before it in its bucket
    left = costs[0, compact[start]]
    f = left if left > floor else floor
    slots, seen, closed, best, parent = states
    here = _find(slots, seen, stamp, start)
    if hashed:
        slots[here] = start
    seen[here] = stamp
    best[here] = 0
    parent[here] = -1
    taken = 1  # states seen in this call
    keys[0] = start
    links[0] = -1
    heads[f] = 0
    count = 1
    cursor = f
    expanded = 0
    while True:
        while cursor < heads.shape[0] and heads[cursor] < 0:
            cursor += 1
        if cursor >= heads.shape[0]:
            return -1, expanded, keys
        entry = heads[cursor]
        heads[cursor] = links[entry]
        key = keys[entry]
        if key >= nstates:  # a plan resting at the goal from this state on
            return _trace(states, stamp, key - nstates, ncells, nstages, out, out_stages), expanded, keys
        # the lookups are written out here, not called: a call with arrays costs their reference counts
        here = key
        if hashed:
            here = _home(key, slots.shape[0] - 1)
            while seen[here] == stamp and slots[here] != key:
                here = (here + 1) & (slots.shape[0] - 1)
        if closed[here] == stamp:
            continue
        closed[here] = stamp
        expanded += 1
        if limit >= 0 and expanded > limit:
            return -1, expanded, keys
        t = key // per_step
        s = (key // ncells) % nstages
        c = key % ncells
        met = best[here]
        pushes = 6  # room for this expansion: five successors and an end at the goal
        if count + pushes > keys.shape[0]:
            keys = _grown(keys, count + pushes, 0)
            links = _grown(links, count + pushes, 0)
        if hashed and 2 * (taken + pushes) > slots.shape[0]:
            return _FULL, expanded, keys  # the caller doubles the workspace and searches again
        if c == goal and s >= trail:
            rest = resting[t + 1]
            if rest == 0:
                return _trace(states, stamp, key, ncells, nstages, out, out_stages), expanded, keys
            if soft:
                priority = t + weight * (met + rest)
                if priority >= heads.shape[0]:
                    heads = _grown(heads, priority + 1, -1)
                keys[count] = nstates + key
                links[count] = heads[priority]
                heads[priority] = count
                count += 1
        if t >= horizon:
            continue
        nt = t + 1
        for k in range(5):
            n = steps[c, k]
            if n < 0:
                continue
            ns = s
            if k == 0 and s < npickups and c == pickups[s]:
                ns = s + 1  # the pick-up replaces the wait
            free_id = compact[n]
            left = costs[ns, free_id]
            if nt + left > caps[ns]:
                continue
            hits = 0
            if not filtered:
                hits = at[nt * ncells + n]
                if k > 0:
                    hits += moves[(t * ncells + n) * 4 + ((k - 1) ^ 1)]
            else:
                if busy[free_id, nt >> _SPAN_BITS] > 0:
                    probe = nt * ncells + n
                    slot = _home(probe, at_keys.shape[0] - 1)
                    while at_keys[slot] != probe and at_keys[slot] != _EMPTY:
                        slot = (slot + 1) & (at_keys.shape[0] - 1)
                    if at_keys[slot] == probe:
                        hits += at[slot]
                if k > 0 and busy[free_id, t >> _SPAN_BITS] > 0:
                    probe = (t * ncells + n) * 4 + ((k - 1) ^ 1)
                    slot = _home(probe, move_keys.shape[0] - 1)
                    while move_keys[slot] != probe and move_keys[slot] != _EMPTY:
                        slot = (slot + 1) & (move_keys.shape[0] - 1)
                    if move_keys[slot] == probe:
                        hits += moves[slot]
            if hits > 0 and not soft:
                continue
            nkey = (nt * nstages + ns) * ncells + n
            there = nkey
            if hashed:
                there = _home(nkey, slots.shape[0] - 1)
                while seen[there] == stamp and slots[there] != nkey:
                    there = (there + 1) & (slots.shape[0] - 1)
            if closed[there] == stamp:
                continue
            nmet = met + hits
            if seen[there] == stamp:
                if best[there] <= nmet:
                    continue
            else:
                taken += 1
                if hashed:
                    slots[there] = nkey
            seen[there] = stamp
            best[there] = nmet
            parent[there] = key
            f = nt + left
            if f < floor:
                f = floor
            priority = f + weight * nmet
            if priority >= heads.shape[0]:
                heads = _grown(heads, priority + 1, -1)
            if priority < cursor:
                cursor = priority
            keys[count] = nkey
            links[count] = heads[priority]
            heads[priority] = count
            count += 1


@njit(cache=True)
def _trace(states, stamp, key, ncells, nstages, out, out_stages):
    slots, seen, _, _, parent = states
    length = 0
    k = key
    while k != -1:
        length += 1
        k = parent[_find(slots, seen, stamp, k)]
    k = key
    for i in range(length - 1, -1, -1):
        out[i] = k % ncells
        out_stages[i] = (k // ncells) % nstages
        k = parent[_find(slots, seen, stamp, k)]
    return length


@njit(cache=True, nogil=True)
def _propose(
    held,
    steps,
    ncells,
    width,
    horizon,
    limit,
    max_expansions,
    tables,
    finishes,
    pickups,
    npickups,
    starts,
    goals,
    trails,
    lowers,
    cells,
    stages,
    costs,
    finish,
    order,
    states,
    keys,
    stamp,
    new_cells,
    new_stages,
    new_cost,
    new_finish,
):
    """:meth:`HeldTable.propose`: returns (gain or -1 when worse or not replanned, the workspace's stamp, keys,
    states)."""
    compact = held[6]
    size = order.shape[0]
    late_before, cost_before, lower_sum = 0, 0, 0
    for j in range(size):
        i = order[j]
        late_before += finish[i] > limit
        cost_before += costs[i]
        lower_sum += lowers[i]
        _hold(held, cells[i], ncells, width, -1)
    bounded = late_before == 0
    budget = cost_before - lower_sum
    out = np.empty(horizon + 1, dtype=np.int64)
    out_stages = np.empty(horizon + 1, dtype=np.int64)
    planned = 0
    for j in range(size):
        i = order[j]
        bound = budget + lowers[i] if bounded else horizon
        kept = _collisions(held, cells[i], ncells, width) == 0
        if kept and costs[i] < bound:
            bound = costs[i]
        if bound > horizon:
            bound = horizon
        table = tables[i]
        length = -1
        alone = table[0, compact[starts[i]]]
        if alone + finishes[i, 0] <= horizon and alone <= bound:
            caps = np.empty(npickups[i] + 1, dtype=np.int64)
            for s in range(caps.shape[0]):
                caps[s] = min(bound, horizon - finishes[i, s])
            length = _FULL
            while length == _FULL:
                stamp += 1
                if stamp >= _STAMP_LIMIT:
                    states[1][:] = 0
                    states[2][:] = 0
                    stamp = 1
                length, _, keys = _astar_around(
                    held,
                    steps,
                    table,
                    caps,
                    pickups[i, : npickups[i]],
                    starts[i],
                    goals[i],
                    trails[i],
                    horizon,
                    ncells,
                    False,
                    1,
                    max_expansions,
                    states,
                    keys,
                    stamp,
                    out,
                    out_stages,
                )
                if length == _FULL:
                    states = _doubled(states)
        if length >= 0:
            _fill_plan(out, out_stages, length, npickups[i], horizon, new_cells[j], new_stages[j])
            new_cost[j] = _arrival(new_cells[j])
            new_finish[j] = max(_last_action(new_cells[j], new_stages[j]), new_cost[j])
        elif kept:
            new_cells[j] = cells[i]
            new_stages[j] = stages[i]
            new_cost[j] = costs[i]
            new_finish[j] = finish[i]
        else:
            break
        _hold(held, new_cells[j], ncells, width, 1)
        planned += 1
        budget -= new_cost[j] - lowers[i]
    for j in range(planned):
        _hold(held, new_cells[j], ncells, width, -1)
    for j in range(size):
        _hold(held, cells[order[j]], ncells, width, 1)
    if planned < size:
        return -1, stamp, keys, states
    late_after, cost_after = 0, 0
    for j in range(size):
        late_after += new_finish[j] > limit
        cost_after += new_cost[j]
    if late_after > late_before or (late_after == late_before and cost_after > cost_before):
        return -1, stamp, keys, states
    return (late_before - late_after) * (limit + 1) + cost_before - cost_after, stamp, keys, states


@njit(cache=True)
def _exchange(held, old, new, ncells, width):
    for j in range(old.shape[0]):
        _hold(held, old[j], ncells, width, -1)
    for j in range(new.shape[0]):
        if _collisions(held, new[j], ncells, width) > 0:
            for k in range(j):
                _hold(held, new[k], ncells, width, -1)
            for k in range(old.shape[0]):
                _hold(held, old[k], ncells, width, 1)
            return False
        _hold(held, new[j], ncells, width, 1)
    return True


@njit(cache=True)
def _fill_plan(out, out_stages, length, npickups, horizon, cells, stages):
    """A plan's row from the search's steps up to its arrival: then the pick-ups left at the goal and the
    put-down (each a step of the stage), then resting there, up to the horizon (as ``plan_from_steps``)."""
    for t in range(length):
        cells[t] = out[t]
        stages[t] = out_stages[t]
    t = length - 1
    finishing = npickups - out_stages[t] + (1 if npickups > 0 else 0)
    for _ in range(finishing):
        t += 1
        cells[t] = cells[t - 1]
        stages[t] = stages[t - 1] + 1
    for u in range(t + 1, horizon + 1):
        cells[u] = cells[t]
        stages[u] = stages[t]


@njit(cache=True)
def _arrival(cells):
    arrival = cells.shape[0] - 1
    while arrival > 0 and cells[arrival - 1] == cells[-1]:
        arrival -= 1
    return arrival


@njit(cache=True)
def _last_action(cells, stages):
    """The steps up to the last that is not a wait (a move, a pick-up or the put-down)."""
    for t in range(cells.shape[0] - 1, 0, -1):
        if cells[t] != cells[t - 1] or stages[t] != stages[t - 1]:
            return t
    return 0


@njit(cache=True)
def agents_in_the_way(cells, route, keep, window):
    """Of the agents ``keep`` marks, given their cells (N, T+1): those on the route's last cell (a goal) from
    the route's arrival on, the latest there first, and those not there that are at a cell of the route within
    ``window`` steps of when the route is there (ascending ids)."""
    nagents, last = cells.shape[0], cells.shape[1] - 1
    goal, arrival = route[-1], route.shape[0] - 1
    crossing = np.empty(nagents, dtype=np.int64)
    latest = np.empty(nagents, dtype=np.int64)
    passing = np.empty(nagents, dtype=np.int64)
    ncrossing, npassing = 0, 0
    for a in range(nagents):
        if not keep[a]:
            continue
        there = -1
        for t in range(last, arrival - 1, -1):
            if cells[a, t] == goal:
                there = t
                break
        if there >= 0:
            crossing[ncrossing] = a
            latest[ncrossing] = there
            ncrossing += 1
            continue
        met = False
        for step in range(route.shape[0]):
            for t in range(max(0, step - window), min(last, step + window) + 1):
                if cells[a, t] == route[step]:
                    met = True
                    break
            if met:
                break
        if met:
            passing[npassing] = a
            npassing += 1
    order = np.argsort(-latest[:ncrossing], kind="mergesort")
    return crossing[:ncrossing][order], passing[:npassing]

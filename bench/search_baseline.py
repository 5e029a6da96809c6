"""Frozen copy of app/core/search.py before its speed-up (commit 9cbd2c8): the baseline bench/search.py measures
the current implementation against in the same run. Not used by the product. The original docstring:

Space-time A* for one agent through its pickups to its goal: the low level of the planner and of CBS.

States are (cell, t, stage) encoded as one integer; ``stage`` counts the pickups collected. Cells are
integer ids ``y * width + x``. The agent moves, waits, picks up (a pick-up replaces the wait when its next
pickup is under it: same positions, one package more, never worse) and finally stays at its goal, where it
picks up any remaining pickups that lie on the goal and puts everything down.

The cost minimised is exactly what :func:`app.core.simulate.simulate` reports: the time of the last arrival
at the final cell (pick-up steps away from the goal count, the pick-up and put-down steps done at the goal
after arriving are free). Plans keep the agent at its goal from that arrival on (the MAPF convention), so
the search only ends at a goal state that no later vertex rule forbids.
"""

from __future__ import annotations

import heapq
import random
from collections import deque
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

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
        blocked = grid.blocked
        self.free = [(c % self.width, c // self.width) not in blocked for c in range(self.ncells)]
        self.neighbors: list[tuple[int, ...]] = [self._neighbors(c) for c in range(self.ncells)]
        self.around: list[tuple[int, ...]] = [(c,) + self.neighbors[c] for c in range(self.ncells)]  # stay first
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
            dist = [UNREACHABLE] * self.ncells
            dist[target] = 0
            queue = deque([target])
            while queue:
                c = queue.popleft()
                for n in self.neighbors[c]:
                    if dist[n] == UNREACHABLE:
                        dist[n] = dist[c] + 1
                        queue.append(n)
            self._distances[target] = dist
        return self._distances[target]


@lru_cache(maxsize=32)
def grid_index(grid: Grid) -> GridIndex:
    """The (cached) index of a grid: distance maps are computed once per grid and target."""
    return GridIndex(grid)


@dataclass
class SpaceTimeRules:
    """What the agent must not do, in space-time.

    ``vertex`` holds keys ``t * ncells + cell`` (not at cell at time t); ``edges`` holds ``(t, a, b)`` (no
    move a -> b between t and t+1); ``entries`` holds ``(region, t)`` (no move from outside the region into it
    arriving before time t); ``blocked_from`` maps a cell to the time from which it is taken for good.
    """

    ncells: int
    vertex: set[int] = field(default_factory=set)
    edges: set[tuple[int, int, int]] = field(default_factory=set)
    entries: list[tuple[frozenset[int], int]] = field(default_factory=list)
    blocked_from: dict[int, int] = field(default_factory=dict)

    _times: dict[int, list[int]] = field(default_factory=dict)  # cell -> the times of its vertex rules

    def forbid_vertex(self, cell: int, t: int) -> None:
        key = t * self.ncells + cell
        if key not in self.vertex:
            self.vertex.add(key)
            self._times.setdefault(cell, []).append(t)

    def forbid_edge(self, t: int, a: int, b: int) -> None:
        self.edges.add((t, a, b))

    def forbid_entry(self, region: frozenset[int], t: int) -> None:
        self.entries.append((region, t))

    def reserve_path(self, cells: list[int] | tuple[int, ...]) -> None:
        """Another agent's path (its cells at t = 0, 1, ...): vertex and swap rules, and its final cell
        taken from its last arrival on (it stays there after its plan)."""
        arrival = len(cells) - 1
        while arrival > 0 and cells[arrival - 1] == cells[-1]:
            arrival -= 1
        for t in range(arrival):
            self.forbid_vertex(cells[t], t)
            if cells[t] != cells[t + 1]:
                self.forbid_edge(t, cells[t + 1], cells[t])
        final = cells[-1]
        self.blocked_from[final] = min(arrival, self.blocked_from.get(final, arrival))

    def release_path(self, cells: list[int] | tuple[int, ...]) -> None:
        """Undo :meth:`reserve_path` of the same cells (the paths of a conflict-free joint plan share no
        rule, so this removes exactly that path's rules)."""
        arrival = len(cells) - 1
        while arrival > 0 and cells[arrival - 1] == cells[-1]:
            arrival -= 1
        for t in range(arrival):
            key = t * self.ncells + cells[t]
            if key in self.vertex:
                self.vertex.discard(key)
                self._times[cells[t]].remove(t)
            self.edges.discard((t, cells[t + 1], cells[t]))
        if self.blocked_from.get(cells[-1]) == arrival:
            del self.blocked_from[cells[-1]]

    def last_vertex_time(self, cell: int) -> int:
        """The latest t at which the cell is forbidden (``UNREACHABLE`` if it is taken for good, -1 if never)."""
        if cell in self.blocked_from:
            return UNREACHABLE
        return max(self._times.get(cell, ()), default=-1)

    def static_after(self) -> int | None:
        """A time from which nothing is forbidden any more, or None when some cell is taken for good."""
        if self.blocked_from:
            return None
        last = max((key // self.ncells for key in self.vertex), default=0)
        last = max([last] + [t + 1 for t, _, _ in self.edges] + [t for _, t in self.entries])
        return last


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


@dataclass(frozen=True)
class PathResult:
    cells: list[int]  # the agent's cell at t = 0..T
    actions: list[str]  # exactly T actions
    cost: int  # last arrival at the goal, as simulate() counts it
    expanded: int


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
        # per stage and cell: the bound on the cost, and on the steps to the put-down (numpy, then plain lists
        # for the search's scalar lookups)
        costs = [np.minimum(np.asarray(self.maps[s], dtype=np.int64) + tail[s], UNREACHABLE) for s in range(p + 1)]
        self.costs = [row.tolist() for row in costs]
        self.totals = [np.minimum(row + self.finish(s), UNREACHABLE).tolist() for s, row in enumerate(costs)]

    def cost(self, cell: int, stage: int) -> int:
        return self.costs[stage][cell]

    def finish(self, stage: int) -> int:
        """Steps at the goal after the final arrival: the pickups lying there and the put-down."""
        return self.npickups - max(stage, self.trail) + (1 if self.npickups else 0)

    def total(self, cell: int, stage: int) -> int:
        return self.totals[stage][cell]


def shortest_length(index: GridIndex, task: Task) -> int:
    """Steps needed alone on the static grid to do the whole task, put-down included (``UNREACHABLE`` if cut off)."""
    return index.heuristic(task).total(task.start, 0)


def plan_path(
    index: GridIndex,
    task: Task,
    horizon: int,
    rules: SpaceTimeRules | None = None,
    *,
    avoidance: dict[int, int] | None = None,
    cost_bound: int | None = None,
    rng: random.Random | None = None,
    max_expansions: int | None = None,
) -> PathResult | None:
    """The cheapest plan of exactly ``horizon`` actions obeying ``rules``, or None if there is none.

    ``avoidance`` counts other agents per vertex key ``t * ncells + cell``: among plans of equal cost the
    one meeting fewer of them is preferred (CBS's conflict-avoidance table). ``cost_bound`` skips every
    state that cannot finish within that cost (pass the known optimum to search only its layer). ``rng``
    breaks the remaining ties at random; without it ties go to the deeper state, then the one closer to the
    end of its task, then the lower state number. No f is below the time after the goal's last forbidden
    timestep (no plan can end sooner), so a plan that must arrive late searches that late layer only.
    ``max_expansions`` gives up (None) after that many states: for callers that have a cheaper way out.
    """
    h = index.heuristic(task)
    if h.total(task.start, 0) > horizon:
        return None
    rules = rules or SpaceTimeRules(index.ncells)
    ncells, nstages = index.ncells, h.npickups + 1
    goal_last = rules.last_vertex_time(task.goal)
    if goal_last >= UNREACHABLE or (cost_bound is not None and goal_last >= cost_bound):
        return None  # another agent stays on the goal for good, or is there too late for the bound
    static_from = None if avoidance else rules.static_after()
    bound = UNREACHABLE if cost_bound is None else cost_bound
    limit = UNREACHABLE if max_expansions is None else max_expansions
    # the hot loop reads everything from locals: one expansion is a few dict and set lookups per successor
    costs, totals, around = h.costs, h.totals, index.around
    vertex, edges, entries, blocked = rules.vertex, rules.edges, rules.entries, rules.blocked_from
    goal, trail, pickups, npickups = task.goal, h.trail, task.pickups, h.npickups
    push, pop, random_tie = heapq.heappush, heapq.heappop, (rng.random if rng is not None else None)

    start_key = task.start  # t = 0, stage = 0
    parent: dict[int, int] = {start_key: -1}
    conflicts_at: dict[int, int] = {start_key: 0}
    closed: set[int] = set()
    floor = goal_last + 1  # no plan ends before the goal's last forbidden time: every f is at least this
    heap = [(max(costs[0][task.start], floor), 0, 0.0, 0, costs[0][task.start], start_key)]
    expanded = 0
    # Without avoidance a state's priority depends on the state alone (its t is its g), so the first push of a
    # state is final: ``parent`` is the set of states seen and nothing is pushed twice. With avoidance the
    # conflicts counted so far differ by path: a state is pushed again when reached with fewer.
    while heap:
        f, conf, _, neg_t, _, key = pop(heap)
        if avoidance:
            if key in closed:
                continue
            closed.add(key)
        expanded += 1
        if expanded > limit:
            return None
        t = -neg_t
        c = key % ncells
        s = (key // ncells) % nstages
        if c == goal and s >= trail and t > goal_last:
            return _result(index, task, h, horizon, parent, key, [], expanded)
        if static_from is not None and t >= static_from:
            return _result(index, task, h, horizon, parent, key, _static_tail(index, task, h, c, s, rng), expanded)
        nt = t + 1
        base = nt * ncells
        picks = s < npickups and c == pickups[s]  # a pick-up replaces the wait
        for n in around[c]:
            ns = s + 1 if picks and n == c else s
            left = costs[ns][n]
            if nt + totals[ns][n] > horizon or nt + left > bound:
                continue
            vkey = base + n
            if vkey in vertex or (blocked and blocked.get(n, UNREACHABLE) <= nt):
                continue
            if n != c:
                if edges and (t, c, n) in edges:
                    continue
                if entries and any(nt < until and n in region and c not in region for region, until in entries):
                    continue
            nkey = (nt * nstages + ns) * ncells + n
            if avoidance:
                if nkey in closed:
                    continue
                nconf = conf + avoidance.get(vkey, 0)
                if conflicts_at.get(nkey, UNREACHABLE) <= nconf:
                    continue
                conflicts_at[nkey] = nconf
            elif nkey in parent:
                continue
            else:
                nconf = 0
            parent[nkey] = key
            push(heap, (max(nt + left, floor), nconf, random_tie() if random_tie else 0.0, -nt, left, nkey))
    return None


class _Stepper:
    """The allowed (cell, stage) successors of (c, s) at time t: a pick-up when the next pickup is under the
    agent (else a wait), and the moves, minus what the rules forbid or what cannot finish in time."""

    def __init__(
        self, index: GridIndex, task: Task, h: TaskBounds, rules: SpaceTimeRules, horizon: int, cost_bound: int | None
    ):
        self.index, self.task, self.h, self.rules = index, task, h, rules
        self.horizon = horizon
        self.bound = UNREACHABLE if cost_bound is None else cost_bound

    def __call__(self, c: int, s: int, t: int) -> list[tuple[int, int]]:
        h, rules, ncells = self.h, self.rules, self.index.ncells
        nt = t + 1
        if s < h.npickups and c == self.task.pickups[s]:
            candidates = [(c, s + 1)]  # pick-up instead of wait
        else:
            candidates = [(c, s)]
        candidates += [(n, s) for n in self.index.neighbors[c]]
        out = []
        for n, ns in candidates:
            if nt * ncells + n in rules.vertex or rules.blocked_from.get(n, UNREACHABLE) <= nt:
                continue
            if n != c:
                if (t, c, n) in rules.edges:
                    continue
                if rules.entries and any(
                    nt < limit and n in region and c not in region for region, limit in rules.entries
                ):
                    continue
            if nt + h.totals[ns][n] > self.horizon or nt + h.costs[ns][n] > self.bound:
                continue
            out.append((n, ns))
        return out


def mdd_levels(index: GridIndex, task: Task, horizon: int, rules: SpaceTimeRules, cost: int) -> list[set[int]]:
    """The cells some plan of this cost (the optimum under ``rules``) visits at each t = 0..cost.

    A level with one cell is a cell every optimal plan goes through then (a cardinal point for CBS).
    """
    h = index.heuristic(task)
    step = _Stepper(index, task, h, rules, horizon, cost)
    goal_last = rules.last_vertex_time(task.goal)
    layers: list[dict[tuple[int, int], list[tuple[int, int]]]] = [{(task.start, 0): []}]
    for t in range(cost):
        nxt: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for c, s in layers[-1]:
            for state in step(c, s, t):
                nxt.setdefault(state, []).append((c, s))
        layers.append(nxt)
    alive = {(c, s) for c, s in layers[cost] if c == task.goal and s >= h.trail and cost > goal_last}
    levels = [set() for _ in range(cost + 1)]
    for t in range(cost, -1, -1):
        levels[t] = {c for c, _ in alive}
        if t:
            alive = {p for state in alive for p in layers[t][state]}
    return levels


def _static_tail(
    index: GridIndex, task: Task, h: TaskBounds, c: int, s: int, rng: random.Random | None
) -> list[tuple[int, int]]:
    """(cell, stage) steps of a shortest completion on the static grid from (c, s)."""
    out = []
    while not (c == task.goal and s >= h.trail):
        if s < h.npickups and c == task.pickups[s]:
            s += 1
        else:
            dist = h.maps[s]
            options = [n for n in index.neighbors[c] if dist[n] == dist[c] - 1]
            c = rng.choice(options) if rng is not None else options[0]
        out.append((c, s))
    return out


def _result(
    index: GridIndex,
    task: Task,
    h: TaskBounds,
    horizon: int,
    parent: dict[int, int],
    key: int,
    tail: list[tuple[int, int]],
    expanded: int,
) -> PathResult:
    ncells, nstages = index.ncells, h.npickups + 1
    steps = []
    while key != -1:
        steps.append((key % ncells, (key // ncells) % nstages))
        key = parent[key]
    steps.reverse()
    steps += tail
    cells = [c for c, _ in steps]
    actions = []
    for (c0, s0), (c1, s1) in zip(steps, steps[1:]):
        actions.append(index.move_name(c0, c1) if c1 != c0 else ("pick-up" if s1 > s0 else "wait"))
    cost = len(actions)
    while cost > 0 and cells[cost - 1] == cells[-1]:
        cost -= 1
    stage = steps[-1][1]
    finish = ["pick-up"] * (h.npickups - stage) + (["put-down"] if h.npickups else [])
    actions += finish
    actions += ["wait"] * (horizon - len(actions))
    cells += [cells[-1]] * (horizon + 1 - len(cells))
    return PathResult(cells=cells, actions=actions, cost=cost, expanded=expanded)

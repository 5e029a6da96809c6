"""A conflict-free joint plan for crowded instances by collision repair (MAPF-LNS2, Li et al., AAAI 2022).

1. Prioritized planning, the longest tasks first, each agent with the space-time A* of :mod:`app.core.mapf.astar`
   around the paths already planned. In a crowd some agents find no path: the agents resting on their goals
   wall them in (at 400 agents on random-32-32-20, about 75 of them).
2. Those agents get the path that meets the others least (each collision weighs ``COLLISION_WEIGHT`` steps):
   a soft-constraint search.
3. Collision repair, until no collision is left or the deadline: an agent in a collision and a few others (its
   component in the collision graph, then the agents resting on its lone shortest route, then agents near
   it) are replanned one after another in a random order around all the other paths: a path without
   collision where the A* finds one, else the soft search; the new paths are kept when they collide less
   (then, when they cost less), else the old ones are put back.

A collision is two agents at one cell at one time (an agent resting at its goal is there up to the horizon)
or two agents swapping cells; the count is over pairs and timesteps.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass

import numpy as np

from app.core.grid import GridIndex, Task
from app.core.mapf.astar import PathResult, lone_route, plan_path
from app.core.mapf.spacetime import HeldTable, fits

NEIGHBOURHOOD_SIZE = 8  # agents replanned per repair iteration
COLLISION_WEIGHT = 4  # steps a collision costs in the soft search
_EXPANSIONS_PER_CELL = 4  # a search gives up after this many states per free cell
_SOFT_PATIENCE = 5  # times as many for the soft search
_PACE_EVERY = 16  # agents of the prioritized pass between checks of its pace


@dataclass
class CollisionFreeResult:
    """``cells`` (N, H+1) and ``actions`` (N x H) of the joint plan; conflict-free when ``collisions`` is 0."""

    cells: np.ndarray
    actions: list[list[str]]
    collisions: int
    failed_first: int  # agents without a path in the prioritized pass
    iterations: int
    accepted: int
    seconds: float

    def message(self) -> str:
        state = "conflict-free" if self.collisions == 0 else f"{self.collisions} collisions left"
        return (
            f"collision repair: {self.failed_first} agents without a path in the prioritized pass, "
            f"{self.iterations} neighbourhoods ({self.accepted} kept), {state} after {self.seconds:.2f} s"
        )


class CollisionRepair:
    """The three steps of the module docstring on one instance (tasks on a grid index, plans of ``horizon``
    actions); :meth:`run` returns the joint plan, conflict-free when its collision count is 0."""

    def __init__(
        self,
        index: GridIndex,
        tasks: list[Task],
        horizon: int,
        rng: random.Random,
        *,
        size: int = NEIGHBOURHOOD_SIZE,
        weight: int = COLLISION_WEIGHT,
    ):
        self.index, self.tasks, self.horizon, self.rng = index, tasks, horizon, rng
        self.size = min(size, len(tasks))
        self.weight = weight
        self.max_expansions = _EXPANSIONS_PER_CELL * sum(index.free)
        self.held = HeldTable(index, horizon, dense=fits(index, horizon, tasks))
        self.paths: dict[int, PathResult] = {}  # agent -> its plan, once it has one
        self.routes: dict[int, list[int]] = {}
        self.reason = ""  # why :meth:`run` gave up

    def run(self, order: list[int], deadline: float, *, max_failed: int | None = None) -> CollisionFreeResult | None:
        """Plan the agents in ``order`` (the prioritized pass), then repair collisions until the deadline.
        None (``reason`` says why) when more than ``max_failed`` agents find no path in the prioritized pass,
        when some agent has no plan within the horizon at all, or when the deadline comes (or at its pace, the
        prioritized pass would end after it) before every agent has a plan."""
        started = time.perf_counter()
        failed = []
        for done, i in enumerate(order):
            now = time.perf_counter()
            pace = done % _PACE_EVERY == _PACE_EVERY - 1 and started + (now - started) * len(order) / done
            if now >= deadline or (pace and pace > deadline):
                self._give_up("its prioritized pass would not end in its time")
                return None
            path = self._hard(i)
            if path is None:
                failed.append(i)
                if max_failed is not None and len(failed) > max_failed:
                    self._give_up(f"more than {max_failed} agents find no path in its prioritized pass")
                    return None
                continue
            self._hold(i, path)
        for i in failed:
            if time.perf_counter() >= deadline:
                self._give_up("the deadline came before every agent had a path")
                return None
            path = self._soft(i) or plan_path(self.index, self.tasks[i], self.horizon)
            if path is None:
                self._give_up("an agent has no plan within the horizon even alone")
                return None
            self._hold(i, path)
        cells = np.array([p.cells for p in self._planned()], dtype=np.int64)
        iterations = accepted = 0
        colliding = _colliding(cells, self.index.ncells)
        while colliding.size and time.perf_counter() < deadline:
            agent = int(colliding[self.rng.randrange(colliding.size)])
            group = self._neighbourhood(agent, cells)
            iterations += 1
            if self._replan(group, cells, deadline):
                accepted += 1
                colliding = _colliding(cells, self.index.ncells)
        actions = [list(p.actions) for p in self._planned()]
        return CollisionFreeResult(
            cells,
            actions,
            _collision_count(cells, self.index.ncells),
            len(failed),
            iterations,
            accepted,
            time.perf_counter() - started,
        )

    def _give_up(self, reason: str) -> None:
        self.reason = reason

    def _planned(self) -> list[PathResult]:
        """Every agent's plan, in agent order (each agent has one after the prioritized pass)."""
        return [self.paths[i] for i in range(len(self.tasks))]

    def _hold(self, i: int, path: PathResult) -> None:
        self.paths[i] = path
        self.held.add(path.cells)

    def _hard(self, i: int) -> PathResult | None:
        return self.held.plan(self.tasks[i], max_expansions=self.max_expansions)

    def _soft(self, i: int) -> PathResult | None:
        return self.held.plan(
            self.tasks[i], soft=True, weight=self.weight, max_expansions=self.max_expansions * _SOFT_PATIENCE
        )

    def _neighbourhood(self, agent: int, cells: np.ndarray) -> list[int]:
        """The agent, the agents it collides with (and theirs, breadth first), then those resting on its
        lone shortest route, then agents passing near that route, up to the neighbourhood size."""
        group, frontier = [agent], [agent]
        seen = {agent}
        while frontier and len(group) < self.size:
            partners = np.flatnonzero(_partners(cells, frontier.pop(0))).tolist()
            self.rng.shuffle(partners)
            for j in partners:
                if j not in seen and len(group) < self.size:
                    seen.add(j)
                    group.append(j)
                    frontier.append(j)
        if len(group) < self.size:
            route = np.asarray(self._route(agent))
            resting = np.flatnonzero(np.isin(cells[:, -1], route)).tolist()
            passing = np.flatnonzero(np.isin(cells[:, : len(route)], route).any(axis=1)).tolist()
            for part in (resting, passing):
                self.rng.shuffle(part)
                for j in part:
                    if j not in seen and len(group) < self.size:
                        seen.add(j)
                        group.append(j)
        return group

    def _route(self, agent: int) -> list[int]:
        if agent not in self.routes:
            self.routes[agent] = lone_route(self.index, self.tasks[agent], self.horizon)
        return self.routes[agent]

    def _replan(self, group: list[int], cells: np.ndarray, deadline: float) -> bool:
        """Replan the group in a random order around all the others; keep the new paths when they collide
        less (or as much at a lower cost). True when kept."""
        held = self.held
        old = {i: self.paths[i] for i in group}
        before = 0
        for i in group:
            held.remove(old[i].cells)
            before += held.collisions(old[i].cells)  # with those still held: each pair once
        order = list(group)
        self.rng.shuffle(order)
        new: dict[int, PathResult] = {}
        after = 0
        for i in order:
            if time.perf_counter() >= deadline:
                break
            path = self._hard(i) or self._soft(i)
            if path is None:
                break
            after += held.collisions(path.cells)
            new[i] = path
            held.add(path.cells)
        kept = len(new) == len(group) and (after, sum(p.cost for p in new.values())) < (
            before,
            sum(p.cost for p in old.values()),
        )
        for path in new.values():
            held.remove(path.cells)
        for i in group:
            path = new[i] if kept else old[i]
            held.add(path.cells)
            self.paths[i] = path
            cells[i] = path.cells
        return kept


def _keys(cells: np.ndarray, ncells: int) -> np.ndarray:
    return np.arange(cells.shape[1], dtype=np.int64) * ncells + cells


def _swap_keys(cells: np.ndarray, ncells: int) -> tuple[np.ndarray, np.ndarray]:
    """Per agent and step: the move a -> b and its reverse b -> a as (t * ncells + a) * ncells + b."""
    t = np.arange(cells.shape[1] - 1, dtype=np.int64) * ncells
    a, b = cells[:, :-1], cells[:, 1:]
    return (t + a) * ncells + b, (t + b) * ncells + a


def _collision_count(cells: np.ndarray, ncells: int) -> int:
    """Pairs of agents at one cell at one time, summed over time, plus swaps."""
    counts = np.bincount(_keys(cells, ncells).ravel())
    vertex = int((counts * (counts - 1) // 2).sum())
    forward, backward = _swap_keys(cells, ncells)
    moving = cells[:, :-1] != cells[:, 1:]
    swaps = int(np.isin(backward[moving], forward[moving]).sum()) // 2
    return vertex + swaps


def _colliding(cells: np.ndarray, ncells: int) -> np.ndarray:
    """The agents in some collision."""
    keys = _keys(cells, ncells)
    counts = np.bincount(keys.ravel())
    hit = (counts[keys] > 1).any(axis=1)
    forward, backward = _swap_keys(cells, ncells)
    moving = cells[:, :-1] != cells[:, 1:]
    hit |= (np.isin(backward, forward[moving]) & moving).any(axis=1)
    return np.flatnonzero(hit)


def _partners(cells: np.ndarray, agent: int) -> np.ndarray:
    """Per agent: whether it collides with ``agent``."""
    row = cells[agent]
    hit = (cells == row).any(axis=1)
    hit |= ((cells[:, 1:] == row[:-1]) & (cells[:, :-1] == row[1:]) & (row[1:] != row[:-1])).any(axis=1)
    hit[agent] = False
    return hit

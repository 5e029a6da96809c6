"""Anytime refinement of a conflict-free joint plan by large neighbourhood search (MAPF-LNS, Li et al. 2021).

Each iteration removes a few agents' paths (the neighbourhood), replans them one after another with the
space-time A* around everyone else's fixed paths, and keeps the new paths when they are no worse (equal costs
move the search along a plateau), else puts the old ones back. An agent whose search gives up keeps its old
path when the paths planned before it left that one valid; a neighbourhood with an agent finishing after the
horizon gets searches 8 times as long. The joint plan is therefore conflict-free at every moment, and its cost
never goes up. Worse means, in this order: more agents that finish their task after the instance's horizon
(a first solution may be longer than the horizon), then a higher sum of costs.

The replanning of a neighbourhood is one compiled call (:meth:`app.core.mapf.spacetime.HeldTable.propose`, on the
plans as arrays). With two cores, two neighbourhoods (no agent in both) are proposed at once in threads, each
on its own copy of the table; the better is kept first, the other unless its new paths collide with it (as
DROP-LNS, Chan et al. 2024, does with more). Where the space-time is too large for dense tables (a big map over
a long horizon), the tables and the searches' states are hash tables (:class:`app.core.mapf.spacetime.HeldTable`).

Neighbourhoods (chosen adaptively by how much each kind has helped, as in MAPF-LNS):

- ``agent``: a delayed agent (or one that finishes too late) and the agents in its way: first those that
  pass over its goal after it could have arrived (its cost is its last arrival there, so it must wait for
  them), the latest there first, then those at cells of its lone shortest route around the times it would
  pass there. The delayed agent is replanned first: it takes its goal as early as it can and the others go
  round, from the least delayed to the most;
- ``random``: agents drawn at random, weighted towards the delayed ones, replanned from the least delayed to
  the most or the agents whose goal the others pass over first.

The search stops at the deadline, at the lower bound, or when it stagnates: the last ``patience`` iterations
lowered the sum of costs by less than 0.2% and left the number of late agents as it was (the reported time
is then when it stopped, not the whole budget). It does not stagnate while an agent that can finish within
the horizon is late: finishing a task is worth the time. An agent whose task alone needs more than the
horizon is late whatever is done and never chosen to start a neighbourhood.
"""

from __future__ import annotations

import os
import random
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from app.core.grid import GridIndex, Task
from app.core.mapf.astar import lone_route
from app.core.mapf.spacetime import Fleet, FleetPlans, HeldTable, Proposal, agents_in_the_way, fits

LANES = 2  # neighbourhoods replanned at once, in threads, each on its own copy of the table
NEIGHBOURHOOD_SIZE = 8  # agents replanned per iteration (docs/notes/repair-and-refinement.md)
# it stops when the last PATIENCE iterations lowered the sum of costs by less than this share of it (and
# brought no late agent back within the horizon)
PATIENCE = 400  # neighbourhoods gaining under 0.2% in a row before the refinement stops (docs/notes/)
_STALL_SHARE = 0.002
_KINDS = ("agent", "random")
_WEIGHT_DECAY = 0.1  # of the adaptive neighbourhood weights, per iteration
_WINDOW = 2  # steps around the time an agent would pass a cell, for the agents in its way
_EXPANSIONS_PER_CELL = 4  # an agent's search gives up after this many states per free cell (it keeps its path)
_LATE_EXPANSIONS = 8  # times as many in a neighbourhood with an agent finishing after the horizon: worth the time
_SET_UP_CHECK = 256  # agents set up between two looks at the deadline


@dataclass
class Paths:
    """A conflict-free joint plan being refined: per agent its cells at t = 0..H and its H actions."""

    cells: list[list[int]]
    actions: list[list[str]]
    finish: list[int]  # per agent: the step after which its task is done (its put-down included)
    costs: list[int]  # per agent: its last arrival at its final cell, as simulate() counts it


@dataclass
class LnsReport:
    iterations: int = 0
    improved: int = 0
    late_before: int = 0
    late_after: int = 0
    cost_before: int = 0
    cost_after: int = 0
    stopped: str = ""
    notes: list[str] = field(default_factory=list)

    def message(self) -> str:
        late = (
            f", agents finishing after the horizon {self.late_before} -> {self.late_after}" if self.late_before else ""
        )
        return (
            f"LNS: {self.iterations} neighbourhoods, {self.improved} improved, sum of costs "
            f"{self.cost_before} -> {self.cost_after}{late}; stopped: {self.stopped}"
        )


def path_cost(cells: list[int]) -> int:
    """The last arrival at the final cell (the time from which the agent stays)."""
    arrival = len(cells) - 1
    while arrival > 0 and cells[arrival - 1] == cells[-1]:
        arrival -= 1
    return arrival


def finish_time(actions: list[str], cells: list[int]) -> int:
    """The step after which nothing but waiting is left."""
    last = len(actions)
    while last > 0 and actions[last - 1] == "wait":
        last -= 1
    return max(last, path_cost(cells))


class NeighbourhoodSearch:
    """MAPF-LNS on one joint plan; :meth:`run` improves ``paths`` in place until the deadline (it works on
    arrays, :class:`app.core.mapf.spacetime.FleetPlans`, and writes the changed plans back into ``paths`` at its
    end)."""

    def __init__(
        self,
        index: GridIndex,
        tasks: list[Task],
        horizon: int,
        limit: int,
        paths: Paths,
        rng: random.Random,
        *,
        movable: list[int] | None = None,
        size: int = NEIGHBOURHOOD_SIZE,
        patience: int = PATIENCE,
        lanes: int | None = None,
        deadline: float | None = None,
    ):
        self.index, self.tasks, self.rng = index, tasks, rng
        lanes = lanes or available_lanes()
        self.horizon = horizon  # of the search: at least the longest path
        self.limit = limit  # the instance's horizon: finishing after it is late
        self.paths = paths
        self.report = LnsReport()
        self.plans = FleetPlans(
            np.asarray(paths.cells, dtype=np.int64),
            stage_rows(paths.actions),
            np.asarray(paths.costs, dtype=np.int64),
            np.asarray(paths.finish, dtype=np.int64),
        )
        # only these agents' paths may change (the others' stay as given)
        self.movable = np.asarray(sorted(movable) if movable is not None else range(len(tasks)), dtype=np.int64)
        self.is_movable = np.zeros(len(tasks), dtype=bool)
        self.is_movable[self.movable] = True
        self.size = min(size, len(self.movable))
        self.patience = patience
        self.max_expansions = _EXPANSIONS_PER_CELL * sum(index.free)
        self.weights = {kind: 1.0 for kind in _KINDS}
        self.draw = np.random.default_rng(rng.getrandbits(32))  # weighted draws, seeded by ``rng``
        self.changed: set[int] = set()  # agents whose plans in ``plans`` are not yet in ``paths``
        self.routes: dict[int, list[int]] = {}  # agent -> its lone shortest route
        # the set-up (each agent's distance tables, its paths held in the tables) takes seconds at thousands of
        # agents: it watches the deadline, and when that passes first the search has nothing to do (``ready``)
        self.ready = False
        heuristics = []
        for k, task in enumerate(tasks):
            if k % _SET_UP_CHECK == 0 and _past(deadline):
                return
            heuristics.append(index.heuristic(task))
        self.fleet = Fleet(index, tasks, heuristics)
        # agents whose task alone needs more than the horizon: always late, no neighbourhood can help them
        self.hopeless = np.array([h.bound(task.start, 0) > limit for h, task in zip(heuristics, tasks)], dtype=bool)
        # one table per lane (each proposes in a thread), copies of the first
        table = HeldTable(index, horizon, dense=fits(index, horizon, tasks))
        for k in range(0, len(tasks), _SET_UP_CHECK):
            if _past(deadline):
                return
            table.add_rows(self.plans.cells[k : k + _SET_UP_CHECK])
        self.tables = [table] + [table.copy() for _ in range(lanes - 1)]
        self.ready = True

    def late(self) -> int:
        return int((self.plans.finish > self.limit).sum())

    def cost(self) -> int:
        return int(self.plans.costs.sum())

    def run(self, deadline: float, on_time: Callable[[], None] | None = None) -> LnsReport:
        """Improve the plan until the deadline (or the lower bound, or ``patience`` idle iterations); ``on_time`` is
        called after each improvement that leaves no agent finishing after the horizon."""
        report = self.report
        report.late_before = self.late()
        report.cost_before = self.cost()
        history = [(self.late(), self.cost())]  # after each iteration
        report.stopped = "the deadline"
        if not self.ready:
            report.stopped = f"the deadline, during its set-up ({len(self.tasks)} agents)"
            report.late_after, report.cost_after = report.late_before, report.cost_before
            return report
        with ThreadPoolExecutor(len(self.tables)) if len(self.tables) > 1 else nullcontext() as pool:
            self._improve(deadline, on_time, history, pool)
        report.late_after = self.late()
        report.cost_after = self.cost()
        self.publish()
        return report

    def _improve(
        self,
        deadline: float,
        on_time: Callable[[], None] | None,
        history: list[tuple[int, int]],
        pool: ThreadPoolExecutor | None,
    ) -> None:
        report, lower = self.report, int(self.fleet.lowers.sum())
        while time.perf_counter() < deadline:
            if history[-1][0] == 0 and history[-1][1] <= lower:
                report.stopped = "the lower bound is reached"
                break
            # no stagnation while an agent that can finish within the horizon does not: the time goes to it
            if len(history) > self.patience and self.late() == int(self.hopeless.sum()):
                (late_then, cost_then), (late_now, cost_now) = history[-self.patience - 1], history[-1]
                if late_now == late_then and cost_then - cost_now < _STALL_SHARE * cost_now:
                    report.stopped = f"stagnation (the last {self.patience} neighbourhoods gained under 0.2%)"
                    break
            groups = self._groups()
            if not groups:
                report.stopped = "no agent is delayed"
                break
            for (kind, _), gain in zip(groups, self._replan_all([order for _, order in groups], deadline, pool)):
                report.iterations += 1
                self.weights[kind] = (1 - _WEIGHT_DECAY) * self.weights[kind] + _WEIGHT_DECAY * max(gain, 0)
                self.weights[kind] = max(self.weights[kind], 0.01)
                if gain > 0:
                    report.improved += 1
                    if on_time is not None and self.late() == 0:
                        on_time()
                history.append((self.late(), self.cost()))

    # ---------------------------------------------------------------- neighbourhoods

    def _groups(self) -> list[tuple[str, list[int]]]:
        """A neighbourhood per lane (kind, agents in replanning order), no agent in two."""
        groups: list[tuple[str, list[int]]] = []
        taken = np.zeros(len(self.tasks), dtype=bool)
        for _ in self.tables:
            kind = self._pick_kind()
            group = self._neighbourhood(kind, taken)
            if not group:
                break
            groups.append((kind, self._order(kind, group)))
            taken[group] = True
        return groups

    def _pick_kind(self) -> str:
        total = sum(self.weights.values())
        r = self.rng.random() * total
        for kind in _KINDS:
            r -= self.weights[kind]
            if r <= 0:
                return kind
        return _KINDS[-1]

    def _delays(self) -> np.ndarray:
        """Per movable agent: how far it is from its lone optimum (late agents count far more)."""
        plans, movable = self.plans, self.movable
        late = plans.finish[movable] > self.limit
        delays = (plans.costs[movable] - self.fleet.lowers[movable]) + late * (self.limit + 1)
        return np.where(self.hopeless[movable], 0, delays)

    def _neighbourhood(self, kind: str, taken: np.ndarray) -> list[int]:
        """Movable agents not ``taken`` (a mask over all agents) to replan together."""
        free = ~taken[self.movable]
        delays = np.where(free, self._delays(), 0)
        delayed = np.flatnonzero(delays > 0)
        if delayed.size == 0 or self.size < 1 or free.sum() < self.size:
            return []
        if kind == "random":  # weighted draws without replacement (Efraimidis and Spirakis): the largest keys
            weights = np.maximum(delays, 0) + 1.0
            keys = np.where(free, self.draw.random(self.movable.size) ** (1.0 / weights), -1.0)
            picked = np.argpartition(-keys, self.size - 1)[: self.size]
            return self.movable[np.sort(picked)].tolist()
        late = delayed[delays[delayed] > self.limit]
        pool = late if late.size else delayed
        weights = delays[pool].astype(np.float64)
        pick = self.draw.choice(pool.size, p=weights / weights.sum())
        seed = int(self.movable[pool[pick]])  # the more delayed, the likelier
        group = [seed] + [i for i in self._in_the_way(seed) if not taken[i]]
        if len(group) < self.size:
            unused = self.movable[free].tolist()
            chosen = set(group)
            others = [i for i in unused if i not in chosen]
            group += self.rng.sample(others, min(self.size - len(group), len(others)))
        return group[: self.size]

    def _in_the_way(self, agent: int) -> list[int]:
        """Movable agents on the agent's goal after it could have arrived there (it has to wait for them: its
        cost is its last arrival), the latest there first, then those at cells of its lone route when it would
        pass there (within a few steps), shuffled."""
        route = self.routes.get(agent)
        if route is None:
            route = self.routes[agent] = lone_route(self.index, self.tasks[agent], self.horizon)
        if not route:
            return []
        keep = self.is_movable.copy()
        keep[agent] = False
        crossing, passing = agents_in_the_way(self.plans.cells, np.asarray(route, dtype=np.int64), keep, _WINDOW)
        passing = passing.tolist()
        self.rng.shuffle(passing)
        return crossing.tolist() + passing

    def _order(self, kind: str, group: list[int]) -> list[int]:
        """For an ``agent`` neighbourhood its delayed agent first (it takes its goal as early as it can, the
        agents that passed over the goal then go round), then the others from the least delayed to the most
        (those near their best keep it, the delayed go round them); else half of the time that order (least
        delayed first), and otherwise the agents whose goal others of the group pass over first (they settle
        there and the others go round, instead of waiting at the goal for them to pass). Ties in random order."""
        if kind == "agent":
            return group[:1] + self._least_delayed_first(group[1:])
        if self.rng.random() < 0.5:
            return self._least_delayed_first(group)
        order = list(group)
        self.rng.shuffle(order)
        rows = self.plans.cells[order]
        passed = {i: int((rows == self.tasks[i].goal).any(axis=1).sum()) for i in order}
        return sorted(order, key=lambda i: -passed[i])  # stable: ties stay in the shuffled order

    def _least_delayed_first(self, agents: list[int]) -> list[int]:
        order = list(agents)
        self.rng.shuffle(order)
        delays = self.plans.costs[order] - self.fleet.lowers[order]
        return [order[k] for k in np.argsort(delays, kind="stable")]

    # ---------------------------------------------------------------- replanning

    def _replan_all(
        self, orders: list[list[int]], deadline: float, pool: ThreadPoolExecutor | None = None
    ) -> list[int]:
        """Replan each group (at most one per lane, no agent in two) around the others, in its order, each on
        its lane's table (in threads when there are several); then keep the better ones' new plans, the best
        first, each unless it collides with new plans kept before it. The gains (0 where not kept)."""
        jobs = [(table, np.asarray(order, dtype=np.int64)) for table, order in zip(self.tables, orders)]
        propose = partial(self._propose, deadline=deadline)
        proposals = list(
            pool.map(propose, *zip(*jobs))
            if pool is not None and len(jobs) > 1
            else (propose(table, order) for table, order in jobs)
        )
        gains = [0] * len(proposals)
        for k in sorted(range(len(proposals)), key=lambda k: -proposals[k].gain):
            gains[k] = self._take(proposals[k])
        return gains

    def _propose(self, table: HeldTable, order: np.ndarray, deadline: float) -> Proposal:
        late = bool((self.plans.finish[order] > self.limit).any())
        expansions = self.max_expansions * (_LATE_EXPANSIONS if late else 1)
        return table.propose(self.fleet, self.plans, order, self.limit, expansions, deadline)

    def _take(self, proposal: Proposal) -> int:
        """Its gain when the proposal is no worse and its plans collide with nothing held (they are then held
        and in ``plans``; equal costs move along a plateau), else 0."""
        if proposal.gain < 0:
            return 0
        plans, order = self.plans, proposal.order
        old = plans.cells[order]
        if not self.tables[0].exchange(old, proposal.cells):
            return 0
        for table in self.tables[1:]:
            table.exchange(old, proposal.cells)  # they all hold the same paths
        plans.cells[order], plans.stages[order] = proposal.cells, proposal.stages
        plans.costs[order], plans.finish[order] = proposal.costs, proposal.finish
        self.changed.update(order.tolist())
        return proposal.gain

    def publish(self) -> None:
        """The plans changed since the last call, from the arrays into ``paths`` (:meth:`run` ends with it)."""
        plans, names, paths = self.plans, self.index.move_names, self.paths
        for i in sorted(self.changed):
            cells, stages = plans.cells[i].tolist(), plans.stages[i].tolist()
            npickups = int(self.fleet.npickups[i])
            paths.cells[i] = cells
            paths.actions[i] = [
                names[a][b] if a != b else "wait" if s == r else "pick-up" if r <= npickups else "put-down"
                for a, b, s, r in zip(cells, cells[1:], stages, stages[1:])
            ]
            paths.costs[i], paths.finish[i] = int(plans.costs[i]), int(plans.finish[i])
        self.changed.clear()


def stage_rows(actions: list[list[str]]) -> np.ndarray:
    """Per plan, the pick-ups and put-down done by each t = 0..len(actions)."""
    done = np.array([[a in ("pick-up", "put-down") for a in row] for row in actions], dtype=np.int64)
    return np.concatenate([np.zeros((len(actions), 1), dtype=np.int64), np.cumsum(done, axis=1)], axis=1)


def available_lanes() -> int:
    """Neighbourhoods the refinement replans at once: one per core this process may use, at most ``LANES``."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(LANES, cores))


def _past(deadline: float | None) -> bool:
    return deadline is not None and time.perf_counter() >= deadline


def paths_from(cells: np.ndarray, actions: list[list[str]]) -> Paths:
    """The search's view of a conflict-free joint plan given as cell ids (N, H+1) and actions (N x H)."""
    rows = [row.tolist() for row in cells]
    return Paths(
        cells=rows,
        actions=[list(a) for a in actions],
        finish=[finish_time(a, c) for a, c in zip(actions, rows)],
        costs=[path_cost(c) for c in rows],
    )

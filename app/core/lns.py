"""Anytime refinement of a conflict-free joint plan by large neighbourhood search (MAPF-LNS, Li et al. 2021).

Each iteration removes a few agents' paths (the neighbourhood), replans them one after another with the
space-time A* around everyone else's fixed paths, and keeps the new paths when they are better, else puts the
old ones back. An agent whose search gives up keeps its old path when the paths planned before it left that one
valid; a neighbourhood with an agent finishing after the horizon gets searches 8 times as long. The joint plan
is therefore conflict-free at every moment, and its cost only goes down. Better means, in this order: fewer
agents that finish their task after the instance's horizon (a first solution may be longer than the horizon),
then a lower sum of costs. The replanning of a neighbourhood is one compiled call
(:meth:`app.core.spacetime.HeldTable.replan_group`, on the plans as arrays); where the space-time is too large
for its table, the same steps run with the Python search.

Neighbourhoods (chosen adaptively by how much each kind has helped, as in MAPF-LNS):

- ``agent``: a delayed agent (or one that finishes too late) and the agents in its way: first those that
  pass over its goal after it could have arrived (its cost is its last arrival there, so it must wait for
  them), the latest there first, then those at cells of its lone shortest route around the times it would
  pass there. The delayed agent is replanned first: it takes its goal as early as it can and the others go
  round;
- ``random``: agents drawn at random, weighted towards the delayed ones, replanned in a random order or the
  agents whose goal the others pass over first.

The search stops at the deadline, at the lower bound, or when it stagnates: the last ``patience`` iterations
lowered the sum of costs by less than 0.2% and left the number of late agents as it was (the reported time
is then when it stopped, not the whole budget). It does not stagnate while an agent that can finish within
the horizon is late: finishing a task is worth the time. An agent whose task alone needs more than the
horizon is late whatever is done and never chosen to start a neighbourhood.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .search import GridIndex, PathResult, SpaceTimeRules, Task, lone_route, plan_path, shortest_length
from .spacetime import Fleet, FleetPlans, HeldTable, fits

NEIGHBOURHOOD_SIZE = 8  # agents replanned per iteration: see docs/decisions.md (4 before the compiled search)
# it stops when the last PATIENCE iterations lowered the sum of costs by less than this share of it (and
# brought no late agent back within the horizon)
PATIENCE = 400  # 60, then 200, stopped refinements at 400 and 200 agents while gains still came
_STALL_SHARE = 0.002
_KINDS = ("agent", "random")
_WEIGHT_DECAY = 0.1  # of the adaptive neighbourhood weights, per iteration
_WINDOW = 2  # steps around the time an agent would pass a cell, for the agents in its way
_EXPANSIONS_PER_CELL = 4  # an agent's search gives up after this many states per free cell (it keeps its path)
_LATE_EXPANSIONS = 8  # times as many in a neighbourhood with an agent finishing after the horizon: worth the time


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
        late = (f", agents finishing after the horizon {self.late_before} -> {self.late_after}"
                if self.late_before else "")
        return (f"LNS: {self.iterations} neighbourhoods, {self.improved} improved, sum of costs "
                f"{self.cost_before} -> {self.cost_after}{late}; stopped: {self.stopped}")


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


class Refiner:
    """MAPF-LNS on one joint plan; :meth:`run` improves ``paths`` in place until the deadline (it works on
    arrays, :class:`app.core.spacetime.FleetPlans`, and writes the changed plans back into ``paths`` at its end)."""

    def __init__(self, index: GridIndex, tasks: list[Task], horizon: int, limit: int, paths: Paths,
                 rng: random.Random, *, movable: list[int] | None = None, size: int = NEIGHBOURHOOD_SIZE,
                 patience: int = PATIENCE):
        self.index, self.tasks, self.rng = index, tasks, rng
        self.horizon = horizon  # of the search: at least the longest path
        self.limit = limit  # the instance's horizon: finishing after it is late
        self.paths = paths
        self.fleet = Fleet(index, tasks)
        self.plans = FleetPlans(np.asarray(paths.cells, dtype=np.int64), stage_rows(paths.actions),
                                np.asarray(paths.costs, dtype=np.int64), np.asarray(paths.finish, dtype=np.int64))
        # only these agents' paths may change (the others' stay as given)
        self.movable = np.asarray(sorted(movable) if movable is not None else range(len(tasks)), dtype=np.int64)
        self.is_movable = np.zeros(len(tasks), dtype=bool)
        self.is_movable[self.movable] = True
        # agents whose task alone needs more than the horizon: always late, no neighbourhood can help them
        self.hopeless = np.array([shortest_length(index, task) > limit for task in tasks], dtype=bool)
        self.size = min(size, len(self.movable))
        self.patience = patience
        self.max_expansions = _EXPANSIONS_PER_CELL * sum(index.free)
        self.held = HeldTable(index, horizon) if fits(index, horizon, tasks) else _HeldRules(index, horizon)
        for cells in self.plans.cells:
            self.held.add(cells)
        self.weights = {kind: 1.0 for kind in _KINDS}
        self.draw = np.random.default_rng(rng.getrandbits(32))  # weighted draws, seeded by ``rng``
        self.changed: set[int] = set()  # agents whose plans in ``plans`` are not yet in ``paths``
        self.routes: dict[int, list[int]] = {}  # agent -> its lone shortest route
        self.report = LnsReport()

    def late(self) -> int:
        return int((self.plans.finish > self.limit).sum())

    def cost(self) -> int:
        return int(self.plans.costs.sum())

    def run(self, deadline: float, on_time: Callable[[], None] | None = None) -> LnsReport:
        """Refine until the deadline (or the lower bound, or ``patience`` idle iterations); ``on_time`` is
        called after each improvement that leaves no agent finishing after the horizon."""
        report = self.report
        report.late_before = self.late()
        report.cost_before = self.cost()
        lower = int(self.fleet.lowers.sum())
        history = [(self.late(), self.cost())]  # after each iteration
        report.stopped = "the deadline"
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
            kind = self._pick_kind()
            group = self._neighbourhood(kind)
            gain = self._replan(self._order(kind, group), deadline) if group else 0
            report.iterations += 1
            self.weights[kind] = (1 - _WEIGHT_DECAY) * self.weights[kind] + _WEIGHT_DECAY * max(gain, 0)
            self.weights[kind] = max(self.weights[kind], 0.01)
            if gain > 0:
                report.improved += 1
                if on_time is not None and self.late() == 0:
                    on_time()
            history.append((self.late(), self.cost()))
            if not group:
                report.stopped = "no agent is delayed"
                break
        report.late_after = self.late()
        report.cost_after = self.cost()
        self.publish()
        return report

    # ---------------------------------------------------------------- neighbourhoods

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

    def _neighbourhood(self, kind: str) -> list[int]:
        delays = self._delays()
        delayed = np.flatnonzero(delays > 0)
        if delayed.size == 0 or self.size < 1:
            return []
        if kind == "random":
            weights = np.maximum(delays, 0) + 1.0
            picked = self.draw.choice(self.movable.size, size=self.size, replace=False, p=weights / weights.sum())
            return self.movable[picked].tolist()
        late = delayed[delays[delayed] > self.limit]
        pool = late if late.size else delayed
        weights = delays[pool].astype(np.float64)
        pick = self.draw.choice(pool.size, p=weights / weights.sum())
        seed = int(self.movable[pool[pick]])  # the more delayed, the likelier
        group = [seed] + self._in_the_way(seed)
        if len(group) < self.size:
            taken = set(group)
            others = [i for i in self.movable.tolist() if i not in taken]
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
        cells = self.plans.cells
        goal, arrival = route[-1], len(route) - 1
        on_goal = cells[:, arrival:] == goal
        steps = np.arange(len(route))
        wanted = np.asarray(route)
        on_route = np.zeros(len(self.tasks), dtype=bool)
        for shift in range(-_WINDOW, _WINDOW + 1):
            on_route |= (cells[:, np.clip(steps + shift, 0, self.horizon)] == wanted).any(axis=1)
        keep = self.is_movable.copy()
        keep[agent] = False
        crossing = np.flatnonzero(on_goal.any(axis=1) & keep)
        last_there = on_goal.shape[1] - np.argmax(on_goal[crossing, ::-1], axis=1)
        passing = np.flatnonzero(on_route & ~on_goal.any(axis=1) & keep).tolist()
        self.rng.shuffle(passing)
        return crossing[np.argsort(-last_there, kind="stable")].tolist() + passing

    def _order(self, kind: str, group: list[int]) -> list[int]:
        """For an ``agent`` neighbourhood its delayed agent first (it takes its goal as early as it can, the
        agents that passed over the goal then go round); else half of the time a random order, and otherwise
        the agents whose goal others of the group pass over first (they settle there and the others go round,
        instead of waiting at the goal for them to pass)."""
        if kind == "agent":
            rest = group[1:]
            self.rng.shuffle(rest)
            return group[:1] + rest
        order = list(group)
        self.rng.shuffle(order)
        if self.rng.random() < 0.5:
            return order
        rows = self.plans.cells[order]
        passed = {i: int((rows == self.tasks[i].goal).any(axis=1).sum()) for i in order}
        return sorted(order, key=lambda i: -passed[i])  # stable: ties stay in the shuffled order

    # ---------------------------------------------------------------- replanning

    def _replan(self, order: list[int], deadline: float) -> int:
        """Replan the group around the others, in this order; keep the new paths when better. The gain (0 when
        rejected). An agent whose search gives up keeps its old path when the new paths left it valid."""
        late = bool((self.plans.finish[order] > self.limit).any())
        expansions = self.max_expansions * (_LATE_EXPANSIONS if late else 1)
        if isinstance(self.held, HeldTable):
            gain = self.held.replan_group(self.fleet, self.plans, np.asarray(order, dtype=np.int64), self.limit,
                                          expansions)
        else:
            gain = self._replan_with_rules(order, deadline, expansions)
        if gain > 0:
            self.changed.update(order)
        return gain

    def _replan_with_rules(self, order: list[int], deadline: float, expansions: int) -> int:
        """:meth:`HeldTable.replan_group` with the Python search (the space-time is too large for the table)."""
        plans, held, lowers = self.plans, self.held, self.fleet.lowers
        before = (int((plans.finish[order] > self.limit).sum()), int(plans.costs[order].sum()))
        for i in order:
            held.remove(plans.cells[i])
        budget = before[1] - 1 - int(lowers[order].sum()) if before[0] == 0 else None
        new: dict[int, tuple[np.ndarray, np.ndarray, int, int]] = {}
        for i in order:
            if time.perf_counter() >= deadline:
                break
            bound = None if budget is None else budget + int(lowers[i])
            kept = held.allows(plans.cells[i])
            if kept and (bound is None or plans.costs[i] < bound):
                bound = int(plans.costs[i])
            path = held.plan(self.tasks[i], cost_bound=bound, max_expansions=expansions)
            if path is not None:
                new[i] = (np.asarray(path.cells, dtype=np.int64), stage_rows([path.actions])[0], path.cost,
                          finish_time(path.actions, path.cells))
            elif kept:
                new[i] = (plans.cells[i], plans.stages[i], int(plans.costs[i]), int(plans.finish[i]))
            else:
                break
            held.add(new[i][0])
            if budget is not None:
                budget -= new[i][2] - int(lowers[i])
        after = None
        if len(new) == len(order):
            after = (sum(f > self.limit for _, _, _, f in new.values()), sum(c for _, _, c, _ in new.values()))
        if after is None or after >= before:
            for cells, _, _, _ in new.values():
                held.remove(cells)
            for i in order:
                held.add(plans.cells[i])
            return 0
        for i, (cells, stages, cost, finish) in new.items():
            plans.cells[i], plans.stages[i], plans.costs[i], plans.finish[i] = cells, stages, cost, finish
        return (before[0] - after[0]) * (self.limit + 1) + before[1] - after[1]

    def publish(self) -> None:
        """The plans changed since the last call, from the arrays into ``paths`` (:meth:`run` ends with it)."""
        plans, names, paths = self.plans, self.index.move_names, self.paths
        for i in sorted(self.changed):
            cells, stages = plans.cells[i].tolist(), plans.stages[i].tolist()
            npickups = int(self.fleet.npickups[i])
            paths.cells[i] = cells
            paths.actions[i] = [names[a][b] if a != b else
                                "wait" if s == r else "pick-up" if r <= npickups else "put-down"
                                for a, b, s, r in zip(cells, cells[1:], stages, stages[1:])]
            paths.costs[i], paths.finish[i] = int(plans.costs[i]), int(plans.finish[i])
        self.changed.clear()


def stage_rows(actions: list[list[str]]) -> np.ndarray:
    """Per plan, the pick-ups and put-down done by each t = 0..len(actions)."""
    done = np.array([[a in ("pick-up", "put-down") for a in row] for row in actions], dtype=np.int64)
    return np.concatenate([np.zeros((len(actions), 1), dtype=np.int64), np.cumsum(done, axis=1)], axis=1)


class _HeldRules:
    """The paths held as the Python search's rules, with :class:`HeldTable`'s methods the refiner uses: for
    space-times too large for the table's dense arrays (:func:`app.core.spacetime.fits`)."""

    def __init__(self, index: GridIndex, horizon: int):
        self.index, self.horizon = index, horizon
        self.rules = SpaceTimeRules(index.ncells)

    def add(self, cells: np.ndarray) -> None:
        self.rules.reserve_path(cells.tolist())

    def remove(self, cells: np.ndarray) -> None:
        self.rules.release_path(cells.tolist())

    def allows(self, cells: np.ndarray) -> bool:
        return self.rules.allows(cells.tolist())

    def plan(self, task: Task, *, cost_bound: int | None = None, max_expansions: int | None = None) -> PathResult | None:
        return plan_path(self.index, task, self.horizon, self.rules, cost_bound=cost_bound,
                         max_expansions=max_expansions)


def paths_from(cells: np.ndarray, actions: list[list[str]]) -> Paths:
    """The refiner's view of a conflict-free joint plan given as cell ids (N, H+1) and actions (N x H)."""
    rows = [row.tolist() for row in cells]
    return Paths(cells=rows, actions=[list(a) for a in actions],
                 finish=[finish_time(a, c) for a, c in zip(actions, rows)], costs=[path_cost(c) for c in rows])

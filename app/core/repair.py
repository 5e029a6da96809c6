"""Repair: make a joint plan conflict-free, changing as few agents as it can.

Strategies (``SolveConfig.repair``):

- ``auto`` (default): on small instances (at most ``CBS_MAX_AGENTS`` agents) CBS first, which proves its
  joint plan optimal in sum of costs; otherwise, or when CBS runs out of its share of the time, the ladder:

  1. ``local``: only the agents in a conflict are replanned, one after another with the space-time A* of
     :mod:`app.core.search`, around the fixed paths of all the others (and of those already replanned);
  2. ``neighborhood``: when some of them find no path, the neighbourhood grows by the agents whose paths
     block them (near their way within 1, 4, 16 steps of when they would pass, then at any time, or resting
     on it), and that larger set is replanned, the blocked ones first, one round per window, as long as it
     is at most half of the agents;
  3. ``lacam``: everyone, with LaCAM* (:mod:`app.core.lacam`), whose result is then polished agent by agent
     (each replanned around the others, kept when it is cheaper) while time is left.

- ``cbs``: CBS first whatever the size (its budget is the whole time limit minus a share kept for the
  ladder), then the ladder. This is the compatible meaning of the old setting, with the ladder instead of
  plain prioritized planning after CBS.
- ``lacam``: straight to step 3.
- ``none``: no repair.

Every candidate is checked by the exact simulator; the result is the best one seen (fewest exact conflicts,
then most agents done, then the lower sum of costs). The report names the step that produced it and the
agents whose plans changed. When no candidate finishes every task within the horizon, ``solved`` is False
and the message says why (e.g. LaCAM*'s solution needs more steps than the horizon: its conflict-free
prefix is returned).
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass

import numpy as np

from .cbs import RepairOutcome, plans_of, repair_outcome, solve_cbs
from .domain import Instance, JointPlan, parse_joint_plan
from .lacam import LacamProblem, solve_lacam
from .search import GridIndex, SpaceTimeRules, Task, grid_index, plan_path
from .simulate import SimulationResult, simulate

STRATEGIES = ("auto", "cbs", "lacam", "none")
CBS_MAX_AGENTS = 8  # auto: CBS first up to this many agents
_CBS_SHARE = 0.5  # of the time limit, when the ladder may still follow
_LOCAL_SHARE = 0.5  # of what is left, for the local and neighbourhood steps before LaCAM*
# rounds of the neighbourhood step: the agents within this many steps of a stuck agent's route are replanned
_NEIGHBORHOOD_WINDOWS = (1, 4, 16, 1 << 20)
_NEIGHBORHOOD_MAX_SHARE = 0.5  # a "neighbourhood" of more than half the agents goes to LaCAM* instead
# An agent whose space-time A* around the others passes this many states (a few times what a path takes
# when there is one) is handed to the next step instead of searching the whole space-time.
_EXPANSIONS_PER_CELL = 4
_MAX_PATIENCE = 16


@dataclass
class _Candidate:
    method: str
    plans: dict[str, list[str]]
    sim: SimulationResult
    note: str

    def rank(self) -> tuple[int, int, int]:
        return (self.sim.total_conflicts, -sum(self.sim.agent_success.values()), self.sim.sum_of_costs)


def repair(instance: Instance, plans: dict[str, list[str]] | JointPlan, *, strategy: str = "auto",
           time_limit: float = 10.0, seed: int = 0) -> RepairOutcome:
    """Repair the joint plan with ``strategy`` (see the module docstring) within ``time_limit`` seconds."""
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy: {strategy!r} is not one of {', '.join(STRATEGIES)}")
    started = time.perf_counter()
    deadline = started + time_limit
    given = parse_joint_plan(plans, instance).as_dict()
    before = simulate(instance, given)
    if strategy == "none" or before.conflict_free:
        note = "the joint plan is already conflict-free" if before.conflict_free else "repair is off"
        return repair_outcome(instance, given, given, before.sum_of_costs, "none", started, 0, note)
    problem = LacamProblem(instance)
    reason = problem.unsolvable_reason()
    if reason:
        return repair_outcome(instance, given, given, before.sum_of_costs, "none", started, 0, reason, solved=False)
    ladder = _Ladder(instance, problem, given, before, seed)
    if strategy == "cbs" or (strategy == "auto" and len(instance.agents) <= CBS_MAX_AGENTS):
        share = time_limit if strategy == "cbs" and len(instance.agents) <= CBS_MAX_AGENTS else time_limit * _CBS_SHARE
        paths, expanded = solve_cbs(instance, given, deadline=started + share)
        if paths is not None:
            return repair_outcome(instance, given, plans_of(instance, paths), before.sum_of_costs, "cbs", started,
                                  expanded, f"CBS found an optimal conflict-free joint plan after {expanded} nodes")
        ladder.notes.append(f"CBS stopped after {expanded} nodes")
    if strategy != "lacam":
        local_deadline = time.perf_counter() + (deadline - time.perf_counter()) * _LOCAL_SHARE
        if ladder.local(local_deadline) or ladder.neighborhood(local_deadline):
            return ladder.outcome(started)
    ladder.everyone(deadline)
    return ladder.outcome(started)


class _Ladder:
    """The steps of the scalable repair on one joint plan, keeping the best candidate seen."""

    def __init__(self, instance: Instance, problem: LacamProblem, given: dict[str, list[str]],
                 before: SimulationResult, seed: int):
        self.instance = instance
        self.problem = problem
        self.given = given
        self.before = before
        self.seed = seed
        self.rng = random.Random(seed)
        self.index: GridIndex = grid_index(instance.grid)
        self.tasks = [Task.of(self.index, a) for a in instance.agents]
        self.max_expansions = _EXPANSIONS_PER_CELL * sum(self.index.free)
        self.cells = _cell_ids(before.positions, instance.grid.width)  # current paths, (N, T+1)
        self.plans = dict(given)
        self.failed: list[int] = []
        self.notes: list[str] = []
        self.best = _Candidate("none", given, before, "")

    # ---------------------------------------------------------------- steps

    def local(self, deadline: float) -> bool:
        """Step 1: replan the agents in conflict around everyone else."""
        ids = {aid: i for i, aid in enumerate(self.instance.agent_ids)}
        conflicted = sorted({ids[a] for c in self.before.conflicts for a in c.agents})
        order = sorted(conflicted, key=lambda i: (self.problem.needed(i), i))
        return self._replan(order, "local", deadline)

    def neighborhood(self, deadline: float) -> bool:
        """Step 2: grow the set by the agents in the way of those that found no path, and replan it."""
        for window in _NEIGHBORHOOD_WINDOWS:
            if not self.failed or time.perf_counter() >= deadline:
                return False
            stuck = list(self.failed)
            group = set(stuck) | self._blockers(stuck, window)
            if len(group) > len(self.tasks) * _NEIGHBORHOOD_MAX_SHARE:
                self.notes.append(f"neighborhood: {len(group)} agents in the way, no longer a neighbourhood")
                return False
            rest = sorted(group - set(stuck))
            self.rng.shuffle(rest)
            if self._replan(stuck + rest, "neighborhood", deadline, patience=window):
                return True
        return False

    def everyone(self, deadline: float) -> None:
        """Step 3: LaCAM* for all agents, then single-agent polishing while time is left."""
        budget = max(deadline - time.perf_counter(), 0.05)
        result = solve_lacam(self.instance, time_limit=budget, seed=self.seed, problem=self.problem,
                             anytime=False)
        self.notes.append(f"LaCAM*: {result.message}")
        if result.steps == 0 and not result.solved:
            return
        self.cells = result.cells.copy()
        self.plans = {aid: row for aid, row in zip(self.instance.agent_ids, result.actions)}
        self._polish(deadline)
        self._consider("lacam", self.plans)

    # ---------------------------------------------------------------- helpers

    def _replan(self, order: list[int], method: str, deadline: float, patience: int = 1) -> bool:
        """Prioritized planning of ``order`` (in that order) around the fixed paths of all other agents;
        each search may pass ``patience`` times the usual number of states (waiting long takes more)."""
        moving = set(order)
        rules = SpaceTimeRules(self.index.ncells)
        for j in range(len(self.tasks)):
            if j not in moving:
                rules.reserve_path(self.cells[j].tolist())
        horizon = self.instance.horizon
        cells = self.cells.copy()
        plans = dict(self.plans)
        failed = []
        for i in order:
            if time.perf_counter() >= deadline:
                failed.append(i)
                continue
            path = plan_path(self.index, self.tasks[i], horizon, rules,
                             max_expansions=self.max_expansions * min(patience, _MAX_PATIENCE))
            if path is None:
                failed.append(i)
                continue
            rules.reserve_path(path.cells)
            cells[i] = path.cells
            plans[self.instance.agent_ids[i]] = list(path.actions)
        self.failed = failed
        self.cells, self.plans = cells, plans  # the failed agents keep their paths (and conflicts) for now
        if failed:
            self.notes.append(f"{method}: {len(order) - len(failed)} of {len(order)} agents replanned, "
                              f"{len(failed)} found no path around the others")
            self._consider(method, plans)
            return False
        self.notes.append(f"{method}: replanned {len(order)} agents around the others")
        return self._consider(method, plans)

    def _blockers(self, stuck: list[int], window: int) -> set[int]:
        """Agents in the way of the stuck ones: at a cell of a stuck agent's lone shortest route within
        ``window`` steps of when it would pass there, or resting for good on that route."""
        near: set[int] = set()
        horizon = self.instance.horizon
        for i in stuck:
            alone = plan_path(self.index, self.tasks[i], horizon)
            if alone is None:
                continue
            route = np.asarray(alone.cells[: alone.cost + 1])
            steps = self.cells.shape[1]
            for t, cell in enumerate(route.tolist()):
                lo, hi = max(0, t - window), min(steps, t + window + 1)
                near.update(np.flatnonzero((self.cells[:, lo:hi] == cell).any(axis=1)).tolist())
            near.update(np.flatnonzero(np.isin(self.cells[:, -1], route)).tolist())
        return near - set(stuck)

    def _polish(self, deadline: float) -> None:
        """Replan agents one at a time around all the others, most delayed (or unfinished) first; a new path
        is kept when it is cheaper. The joint plan stays conflict-free throughout."""
        rules = SpaceTimeRules(self.index.ncells)
        paths = [row.tolist() for row in self.cells]
        for path in paths:
            rules.reserve_path(path)
        sim = simulate(self.instance, self.plans)
        costs = sim.costs
        ids = self.instance.agent_ids
        excess = {i: (not sim.agent_success[aid], costs[aid] - self.problem.needed(i)) for i, aid in enumerate(ids)}
        order = sorted((i for i in excess if excess[i] > (False, 0)), key=lambda i: excess[i], reverse=True)
        improved = 0
        for i in order:
            if time.perf_counter() >= deadline:
                break
            aid = ids[i]
            rules.release_path(paths[i])
            path = plan_path(self.index, self.tasks[i], self.instance.horizon, rules,
                             max_expansions=self.max_expansions)
            if path is not None and (not sim.agent_success[aid] or path.cost < costs[aid]):
                paths[i] = path.cells
                self.plans[aid] = list(path.actions)
                improved += 1
            rules.reserve_path(paths[i])
        self.cells = np.asarray(paths, dtype=np.int64)
        self.notes.append(f"polish: {improved} of {len(order)} delayed agents improved")

    def _consider(self, method: str, plans: dict[str, list[str]]) -> bool:
        """Keep the candidate if it is the best so far; True when it is conflict-free with every task done."""
        sim = simulate(self.instance, plans)
        candidate = _Candidate(method, plans, sim, "")
        if candidate.rank() < self.best.rank():
            self.best = candidate
        return sim.success

    def outcome(self, started: float) -> RepairOutcome:
        best = self.best
        solved = best.sim.success
        message = "; ".join(self.notes)
        if not solved:
            message += ("; no candidate finishes every task conflict-free within the horizon "
                        f"{self.instance.horizon}: the best one is returned")
        return repair_outcome(self.instance, self.given, best.plans, self.before.sum_of_costs, best.method,
                              started, 0, message, solved=solved)


def _cell_ids(positions: np.ndarray, width: int) -> np.ndarray:
    return (positions[:, :, 1] * width + positions[:, :, 0]).astype(np.int64)


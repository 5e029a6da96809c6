"""Repair: make a joint plan conflict-free, changing as few agents as it can.

Strategies (``SolveConfig.repair``):

- ``auto`` (default): on small instances (at most ``CBS_MAX_AGENTS`` agents) CBS first, which proves its
  joint plan optimal in sum of costs; otherwise, or when CBS runs out of its share of the time, the ladder
  (straight to step 3 when more than half of the agents, and more than ``_LOCAL_MAX_AGENTS``, are in a
  conflict, as in the agents' independent plans at scale: "the few agents in conflict" would be nearly all of
  them, planned one after another, slower and costlier than LaCAM's first solution with its refinement):

  1. ``local``: only the agents in a conflict are replanned, one after another (the longest tasks first) with
     the space-time A* of :mod:`app.core.mapf.astar`, around the fixed paths of all the others (and of those
     already replanned); when more than a few of them find no path (``_LOCAL_GIVE_UP``) the plan is too
     crowded for this and the ladder goes straight to step 3;
  2. ``neighborhood``: when some of them find no path, the neighbourhood grows by the agents whose paths
     block them (near their way within 1, 4, 16 steps of when they would pass, then at any time, or resting
     on it), and that larger set is replanned, the blocked ones first, one round per window, as long as it
     is at most half of the agents;
  3. ``lacam``: everyone, with LaCAM's first solution (:mod:`app.core.mapf.lacam`; when it leaves agents
     unfinished at a hard horizon, other seeds are tried in half of the time left and the one leaving the
     fewest kept; without a solution before the deadline, its conflict-free prefix to the configuration within
     the horizon with the most tasks done, then the fewest steps left). It is cut at a hard horizon: the agents
     it leaves unfinished there are late for the refinement. A soft horizon follows it instead: the steps
     after it plan to its length and a tenth more, however long or short the derived horizon was. Then, in
     at most ``_LNS2_SHARE`` of the time left, ``lns2``: the collision repair of
     :mod:`app.core.mapf.collision_repair` (prioritized planning, then MAPF-LNS2's repair of the collisions
     of the agents it leaves without a path), given up
     as soon as more than ``_LNS2_MAX_FAILED`` of the agents find no path in its prioritized pass; when it
     reaches a conflict-free plan within the horizon cheaper than LaCAM's, that plan goes on (the report's
     method is then ``lns2``; above ``_LNS2_MAX_AGENTS`` agents it is skipped). Then the anytime large
     neighbourhood search of :mod:`app.core.mapf.neighbourhood_search` while time is left: it brings agents
     that finish after the horizon back within it and lowers the sum of costs, and stops early when it
     stagnates (``patience`` neighbourhoods gaining under 0.2%).

- ``cbs``: CBS first whatever the size (its budget is the whole time limit minus a share kept for the
  ladder), then the ladder. This is the compatible meaning of the old setting, with the ladder instead of
  plain prioritized planning after CBS.
- ``lacam``: straight to step 3.
- ``none``: no repair.

An agent whose task alone needs more steps than the horizon cannot finish whatever the plan: the message
names it, and the steps plan it to its goal without its pickups (so that it does not hold the others up)
while every other agent's task is planned to finish.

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

from app.core.domain import Instance, JointPlan, parse_joint_plan
from app.core.grid import GridIndex, Task, grid_index
from app.core.mapf import lacam, spacetime
from app.core.mapf.astar import SpaceTimeRules, lone_route, plan_path, shortest_length
from app.core.mapf.cbs import plans_of, solve_cbs
from app.core.mapf.collision_repair import CollisionRepair
from app.core.mapf.lacam import Configurations, LacamProblem, first_solution, path_costs, scattered
from app.core.mapf.neighbourhood_search import PATIENCE, NeighbourhoodSearch, paths_from
from app.core.mapf.spacetime import fits
from app.core.models import RepairReport
from app.core.simulate import SimulationResult, simulate

STRATEGIES = ("auto", "cbs", "lacam", "none")
CBS_MAX_AGENTS = 8  # auto: CBS first up to this many agents
_CBS_SHARE = 0.5  # of the time limit, when the ladder may still follow
_LOCAL_SHARE = 0.3  # of what is left, for the local and neighbourhood steps before LaCAM
_LACAM_RESTARTS = 8  # seeds tried for a LaCAM solution within the horizon
_RESTART_SHARE = 0.5  # of the time left after the first, for those restarts (the rest is the refinement's)
_SOFT_ROOM = 0.1  # a soft horizon becomes LaCAM's solution length and this share of it more
# after the first solution, LaCAM runs again with lacam3's 10 PIBT steps per successor (about three times as
# slow, up to a tenth cheaper on crowded maps: docs/decisions.md) when that fits in this share of the time left
_MORE_RUNS, _MORE_RUNS_SLOWER, _MORE_RUNS_SHARE = 10, 3.5, 0.75
_LOCAL_GIVE_UP = 0.02  # share of the agents (at least 4) left without a path that ends the local step
# rounds of the neighbourhood step: the agents within this many steps of a stuck agent's route are replanned
_NEIGHBORHOOD_WINDOWS = (1, 4, 16, 1 << 20)
_NEIGHBORHOOD_MAX_SHARE = 0.5  # a "neighbourhood" of more than half the agents goes to LaCAM* instead
_LOCAL_MAX_AGENTS = 100  # more agents in conflict than this (and than half of all) go to LaCAM* straight away
# An agent whose space-time A* around the others passes this many states (a few times what a path takes
# when there is one) is handed to the next step instead of searching the whole space-time.
_EXPANSIONS_PER_CELL = 4
_MAX_PATIENCE = 16
_CHECK_SHARE = 0.2  # of the time limit at most, kept for the simulation of the result
_LNS2_SHARE = 0.5  # of the time left after LaCAM's first solution, for the collision repair
# the collision repair gives up when more than this share of the agents (and _LNS2_MIN_FAILED) find no path
# in its prioritized pass: it then rarely reaches no collision in its time (docs/notes/repair-and-refinement.md)
_LNS2_MAX_FAILED = 0.025
_LNS2_MIN_FAILED = 4
# more agents than this to refine over a space-time too large for dense tables: the refinement is skipped (at
# 10,000 agents on warehouse-20-40-10-2-2 its set-up took 7.7 s and 2.8 GB: each agent's distance table over the
# free cells, 1.5 GB, and two lanes' hashed tables of 5 million (t, cell) each; docs/decisions.md)
_HASHED_LNS_MAX_AGENTS = 2000
_REFINE_MIN_SECONDS = 0.5  # what follows the first solution gets at least this with a refine share
# above this many agents the collision repair is skipped: it reached no conflict-free plan at 400 agents
# (docs/notes/repair-and-refinement.md) nor on any 1000-agent benchmark scenario (docs/decisions.md)
_LNS2_MAX_AGENTS = 500


@dataclass(frozen=True)
class RepairOutcome:
    plans: dict[str, list[str]]
    report: RepairReport
    # seconds from the start of the repair to its first conflict-free joint plan doing every task within the
    # horizon (the returned one may be a later, refined one: ``report.seconds`` is when the repair ended)
    first_solution_seconds: float | None = None


@dataclass
class _Candidate:
    method: str
    plans: dict[str, list[str]]
    sim: SimulationResult
    note: str

    def rank(self) -> tuple[int, int, int]:
        return (self.sim.total_conflicts, -sum(self.sim.agent_success.values()), self.sim.sum_of_costs)


def repair(
    instance: Instance,
    plans: dict[str, list[str]] | JointPlan,
    *,
    strategy: str = "auto",
    time_limit: float = 10.0,
    seed: int = 0,
    patience: int = PATIENCE,
    refine_share: float | None = None,
) -> RepairOutcome:
    """Repair the joint plan with ``strategy`` (see the module docstring) within ``time_limit`` seconds; the
    refinement stops sooner when its last ``patience`` neighbourhoods gained under 0.2%. With ``refine_share``,
    what follows LaCAM's first solution (restarts, collision repair, refinement) takes at most that share of the
    time the first solution took (at least ``_REFINE_MIN_SECONDS``): the budget of a whole solve at scale.

    With a soft horizon (``instance.horizon_soft``) LaCAM's solution is kept whole when it is longer than the
    horizon, and the steps after it plan to its length: the plans returned may be longer than the horizon,
    up to their last action that is not a wait; ``report.fits_horizon`` says whether they are within it."""
    outcome = _repair(instance, plans, strategy, time_limit, seed, patience, refine_share)
    longest = max(len(row) for row in outcome.plans.values())
    if longest <= instance.horizon:
        return outcome
    end = max(instance.horizon, max(_last_action(row) for row in outcome.plans.values()))
    final = {aid: row[:end] for aid, row in outcome.plans.items()}  # the waits after everyone's last action
    report = outcome.report.model_copy(update={"fits_horizon": end <= instance.horizon})
    return RepairOutcome(plans=final, report=report, first_solution_seconds=outcome.first_solution_seconds)


def _last_action(row: list[str]) -> int:
    """The length of the plan without its trailing waits."""
    end = len(row)
    while end and row[end - 1] == "wait":
        end -= 1
    return end


def _repair(
    instance: Instance,
    plans: dict[str, list[str]] | JointPlan,
    strategy: str,
    time_limit: float,
    seed: int,
    patience: int,
    refine_share: float | None,
) -> RepairOutcome:
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy: {strategy!r} is not one of {', '.join(STRATEGIES)}")
    started = time.perf_counter()
    deadline = started + time_limit
    parsed = parse_joint_plan(plans, instance)
    given = parsed.as_dict()
    simulated = time.perf_counter()
    before = simulate(instance, parsed)
    # the repair ends by simulating its result: the steps stop in time for that (about as long as this one;
    # the set-up before it is already off the deadline)
    deadline -= min(time.perf_counter() - simulated, time_limit * _CHECK_SHARE)
    if strategy == "none" or before.conflict_free:
        note = "the joint plan is already conflict-free" if before.conflict_free else "repair is off"
        return repair_outcome(instance, given, given, before.sum_of_costs, "none", started, 0, note, after=before)
    problem = LacamProblem(instance)
    reason = problem.unsolvable_reason()
    if reason:
        return repair_outcome(instance, given, given, before.sum_of_costs, "none", started, 0, reason, solved=False)
    too_long = problem.too_long()
    if too_long:  # they cannot finish: they go to their goals without their pickups, not to hold the others up
        problem = LacamProblem(_without_pickups(instance, too_long))
    ladder = _Ladder(instance, problem, given, before, seed, patience, too_long)
    if strategy == "cbs" or (strategy == "auto" and len(instance.agents) <= CBS_MAX_AGENTS):
        share = time_limit if strategy == "cbs" and len(instance.agents) <= CBS_MAX_AGENTS else time_limit * _CBS_SHARE
        paths, expanded = solve_cbs(instance, given, deadline=started + share)
        if paths is not None:
            return repair_outcome(
                instance,
                given,
                plans_of(instance, paths),
                before.sum_of_costs,
                "cbs",
                started,
                expanded,
                f"CBS found an optimal conflict-free joint plan after {expanded} nodes",
            )
        ladder.notes.append(f"CBS stopped after {expanded} nodes")
    if strategy != "lacam" and not ladder.most_in_conflict():
        local_deadline = time.perf_counter() + (deadline - time.perf_counter()) * _LOCAL_SHARE
        if ladder.local(local_deadline) or ladder.neighborhood(local_deadline):
            ladder.improve_changed(deadline)
            return ladder.outcome(started)
    ladder.everyone(deadline, refine_share)
    return ladder.outcome(started)


class _Ladder:
    """The steps of the scalable repair on one joint plan, keeping the best candidate seen."""

    def __init__(
        self,
        instance: Instance,
        problem: LacamProblem,
        given: dict[str, list[str]],
        before: SimulationResult,
        seed: int,
        patience: int,
        too_long: list[int],
    ):
        self.instance = instance
        self.problem = problem
        self.given = given
        self.before = before
        self.seed = seed
        self.patience = patience
        self.rng = random.Random(seed)
        self.index: GridIndex = grid_index(instance.grid)
        self.tasks = [Task.of(self.index, a) for a in problem.instance.agents]  # the tasks planned
        self.max_expansions = _EXPANSIONS_PER_CELL * sum(self.index.free)
        self.cells = _cell_ids(before.positions, instance.grid.width)  # current paths, (N, T+1)
        self.plans = dict(given)
        self.failed: list[int] = []
        self.notes: list[str] = []
        self.crowded = False  # the local step found too many agents without a path
        self.too_long = too_long  # agents that cannot finish within the horizon, even alone
        if too_long:
            self.notes.append(_too_long_note(instance, too_long))
        self.first_solution: float | None = None  # when the first candidate doing every task was found
        self.best = _Candidate("none", given, before, "")

    def most_in_conflict(self) -> bool:
        """More than half of the agents, and more than ``_LOCAL_MAX_AGENTS``, are in a conflict: the local step
        would be a prioritized plan of nearly everyone, one agent after another, slower and costlier than
        LaCAM's first solution with its refinement, so the ladder goes straight to step 3."""
        in_conflict = len(self.before.agents_in_conflict)
        if in_conflict > max(_LOCAL_MAX_AGENTS, len(self.tasks) * _NEIGHBORHOOD_MAX_SHARE):
            self.notes.append(f"{in_conflict} of {len(self.tasks)} agents are in a conflict: everyone is replanned")
            return True
        return False

    # ---------------------------------------------------------------- steps

    def local(self, deadline: float) -> bool:
        """Step 1: replan the agents in conflict around everyone else, the longest tasks first."""
        conflicted = self.before.agents_in_conflict.tolist()
        order = self._longest_first(conflicted)
        give_up = max(4, int(len(self.tasks) * _LOCAL_GIVE_UP))
        return self._replan(order, "local", deadline, give_up=give_up)

    def neighborhood(self, deadline: float) -> bool:
        """Step 2: grow the set by the agents in the way of those that found no path, and replan it."""
        if self.crowded:
            return False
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

    def everyone(self, deadline: float, refine_share: float | None = None) -> None:
        """Step 3: LaCAM's first solution for all agents, then LNS while time is left (with ``refine_share``, at
        most that share of the first solution's time). A solution longer than the horizon is cut at it: the
        refinement then brings the agents it leaves unfinished back within it."""
        horizon = self.instance.horizon
        lacam_started = time.perf_counter()
        scattered(self.problem, self.seed, deadline)  # kept with the problem: a second search reuses it
        search_started = time.perf_counter()
        found = first_solution(self.problem, deadline, seed=self.seed)
        search_seconds = time.perf_counter() - search_started
        if refine_share is not None and found.complete:
            after = max(_REFINE_MIN_SECONDS, (time.perf_counter() - lacam_started) * refine_share)
            deadline = min(deadline, time.perf_counter() + after)
            self.notes.append(
                f"{after:.1f} s after the first solution for the steps after it ({refine_share:g} of its time)"
            )
        tries = 1
        restarts_until = time.perf_counter() + (deadline - time.perf_counter()) * _RESTART_SHARE
        cannot = len(self.problem.too_long())  # even in the problem planned (without the hopeless' pickups)
        # a soft horizon follows the plan (below): the first solution is kept as it is, however long
        while (
            not self.instance.horizon_soft
            and found.complete
            and self._unfinished(found) > cannot
            and tries < _LACAM_RESTARTS
            and time.perf_counter() < restarts_until
        ):
            # PIBT's choices are seeded: another seed often leaves fewer agents unfinished at the horizon
            attempt = first_solution(self.problem, restarts_until, seed=self.seed + tries)
            tries += 1
            if attempt.complete and (self._unfinished(attempt), attempt.steps) < (self._unfinished(found), found.steps):
                found = attempt
        self.notes.append(self._lacam_note(found, tries))
        if found.complete and (self.instance.horizon_soft or found.steps <= horizon):
            self._on_time()
        found = self._more_pibt_runs(found, search_seconds, deadline)
        if self.instance.horizon_soft and found.complete:
            # a soft horizon follows the plan: T becomes the solution's length and a tenth (room for the
            # refinement's detours) for the steps after it, shorter or longer than the derived estimate; their
            # tables and searches shrink with it (the outcome pads shorter plans back to the instance's horizon)
            fitted = max(1, found.steps + int(found.steps * _SOFT_ROOM))
            if found.steps > horizon:
                self.notes.append(f"the horizon is soft: the plans may take {fitted} steps")
            horizon = fitted if found.steps > horizon else min(horizon, fitted)
            self.instance = self.instance.model_copy(update={"horizon": horizon})
        cells, actions = found.cells[:, : horizon + 1], [row[:horizon] for row in found.actions]
        if found.steps < horizon:  # agents wait after the last configuration
            cells = np.concatenate([cells, np.repeat(cells[:, -1:], horizon - found.steps, axis=1)], axis=1)
            actions = [row + ["wait"] * (horizon - found.steps) for row in actions]
        method = "lacam"
        if found.complete and found.steps <= horizon:
            self._on_time()
        collision_free = self._collision_repair(deadline) if found.complete else None
        if collision_free is not None and (
            self._unfinished(found) or path_costs(collision_free[0]) < path_costs(cells)
        ):
            method, (cells, actions) = "lns2", collision_free
            unfinished = np.zeros(len(self.tasks), dtype=bool)
        else:
            unfinished = ~found.done_at(horizon)
        self.improve(method, cells, actions, range(len(self.tasks)), deadline, unfinished=unfinished)

    def _more_pibt_runs(self, found: Configurations, search_seconds: float, deadline: float) -> Configurations:
        """LaCAM again with ``_MORE_RUNS`` PIBT steps per successor (the scatter reused) when the first search's
        time says it fits in ``_MORE_RUNS_SHARE`` of the time left: the cheaper of the two complete solutions
        (fewer agents unfinished at a hard horizon first)."""
        expected = search_seconds * _MORE_RUNS_SLOWER
        left = deadline - time.perf_counter()
        if not found.complete or expected > left * _MORE_RUNS_SHARE:
            return found
        budget = min(left * _MORE_RUNS_SHARE, 2 * expected)
        attempt = first_solution(self.problem, time.perf_counter() + budget, seed=self.seed, pibt_runs=_MORE_RUNS)
        if not attempt.complete:
            self.notes.append(f"LaCAM with {_MORE_RUNS} PIBT steps per successor: nothing in {budget:.1f} s")
            return found

        def rank(c: Configurations) -> tuple[int, int]:
            return (0 if self.instance.horizon_soft else self._unfinished(c), path_costs(c.cells))

        better = rank(attempt) < rank(found)
        self.notes.append(
            f"LaCAM with {_MORE_RUNS} PIBT steps per successor: sum of costs {path_costs(attempt.cells)} against "
            f"{path_costs(found.cells)}, {'kept' if better else 'not kept'}"
        )
        return attempt if better else found

    def _unfinished(self, found: Configurations) -> int:
        """Agents whose task is not done at the horizon in LaCAM's configurations."""
        return int((~found.done_at(self.instance.horizon)).sum())

    def _lacam_note(self, found: Configurations, tries: int) -> str:
        horizon = self.instance.horizon
        if not found.complete:
            return (
                f"LaCAM: no solution before the deadline, its conflict-free prefix of {found.steps} steps "
                f"kept ({self._unfinished(found)} agents unfinished)"
            )
        note = f"LaCAM: a first solution of {found.steps} steps"
        if found.steps > horizon:
            note += f", more than the horizon {horizon} ({self._unfinished(found)} agents unfinished there)"
        return note + (f" (the best of {tries} seeds)" if tries > 1 else "")

    def _collision_repair(self, deadline: float) -> tuple[np.ndarray, list[list[str]]] | None:
        """MAPF-LNS2 (:mod:`app.core.mapf.collision_repair`) in a share of the time left, when few enough agents
        find no path in its prioritized pass: its conflict-free plan within the horizon (cells, actions), or None."""
        if len(self.tasks) > _LNS2_MAX_AGENTS:
            self.notes.append(f"collision repair: skipped, more than {_LNS2_MAX_AGENTS} agents")
            return None
        until = time.perf_counter() + (deadline - time.perf_counter()) * _LNS2_SHARE
        order = self._longest_first(range(len(self.tasks)))
        collision_repair = CollisionRepair(self.index, self.tasks, self.instance.horizon, self.rng)
        result = collision_repair.run(
            order, until, max_failed=max(_LNS2_MIN_FAILED, int(len(self.tasks) * _LNS2_MAX_FAILED))
        )
        if result is None:
            self.notes.append(f"collision repair: given up, {collision_repair.reason}")
            return None
        self.notes.append(result.message())
        return (result.cells, result.actions) if result.collisions == 0 else None

    def improve(
        self,
        method: str,
        cells: np.ndarray,
        actions: list[list[str]],
        movable,
        deadline: float,
        unfinished: np.ndarray | None = None,
    ) -> None:
        """LNS on a conflict-free joint plan (cells (N, T+1), actions N x T), changing only ``movable`` agents;
        ``unfinished`` agents have not done their task at the horizon (their plan was cut there). The result
        is the step's candidate."""
        if time.perf_counter() < deadline:  # else no time to improve it: the plan as it is
            cells, actions = self._improved(cells, actions, movable, deadline, unfinished)
        self.plans = {aid: actions[i] for i, aid in enumerate(self.instance.agent_ids)}
        self.cells = cells
        self._consider(method, self.plans)

    def _improved(
        self, cells: np.ndarray, actions: list[list[str]], movable, deadline: float, unfinished: np.ndarray | None
    ) -> tuple[np.ndarray, list[list[str]]]:
        movable = list(movable)
        if len(movable) > _HASHED_LNS_MAX_AGENTS and not fits(self.index, self.instance.horizon, self.tasks):
            self.notes.append(
                f"LNS: skipped, {len(movable)} agents over a space-time too large for dense tables: its set-up "
                "(each agent's distance table, the hashed tables of every path) takes gigabytes at that size"
            )
            return cells, actions
        paths = paths_from(cells, actions)
        if unfinished is not None:
            for i in np.flatnonzero(unfinished).tolist():
                paths.finish[i] = self.instance.horizon + 1  # late: its task is not done within the horizon
        lns = NeighbourhoodSearch(
            self.index,
            self.tasks,
            self.instance.horizon,
            self.instance.horizon,
            paths,
            self.rng,
            movable=movable,
            patience=self.patience,
            deadline=deadline,
        )
        if lns.late() == 0:
            self._on_time()
        report = lns.run(deadline, on_time=self._on_time)
        self.notes.append(report.message())
        return np.asarray(paths.cells, dtype=np.int64), paths.actions

    def improve_changed(self, deadline: float) -> None:
        """LNS on the conflict-free plan of the local or neighbourhood step, among the agents it changed."""
        ids = self.instance.agent_ids
        changed = [i for i, aid in enumerate(ids) if self.plans[aid] != self.given[aid]]
        plans = [self.plans[aid] for aid in ids]
        self.improve(self.best.method, self.cells, plans, changed, deadline)

    def _on_time(self) -> None:
        if self.first_solution is None and not self.too_long:
            self.first_solution = time.perf_counter()

    # ---------------------------------------------------------------- helpers

    def _replan(
        self, order: list[int], method: str, deadline: float, patience: int = 1, give_up: int | None = None
    ) -> bool:
        """Prioritized planning of ``order`` (in that order) around the fixed paths of all other agents;
        each search may pass ``patience`` times the usual number of states (waiting long takes more).
        More than ``give_up`` agents without a path ends it (the plan is too crowded for this step)."""
        moving = set(order)
        rules = SpaceTimeRules(self.index.ncells)
        for j in range(len(self.tasks)):
            if j not in moving:
                rules.reserve_path(self.cells[j].tolist())
        horizon = self.instance.horizon
        cells = self.cells.copy()
        plans = dict(self.plans)
        failed: list[int] = []
        for i in order:
            if time.perf_counter() >= deadline or (give_up is not None and len(failed) > give_up):
                failed.append(i)
                continue
            path = plan_path(
                self.index,
                self.tasks[i],
                horizon,
                rules,
                max_expansions=self.max_expansions * min(patience, _MAX_PATIENCE),
            )
            if path is None:
                failed.append(i)
                continue
            rules.reserve_path(path.cells)
            cells[i] = path.cells
            plans[self.instance.agent_ids[i]] = list(path.actions)
        self.failed = failed
        self.cells, self.plans = cells, plans  # the failed agents keep their paths (and conflicts) for now
        if give_up is not None and len(failed) > give_up:
            self.crowded = True
            self.notes.append(
                f"{method}: more than {give_up} agents found no path around the others, too crowded to replan a few"
            )
            return False
        if failed:
            self.notes.append(
                f"{method}: {len(order) - len(failed)} of {len(order)} agents replanned, "
                f"{len(failed)} found no path around the others"
            )
            self._consider(method, plans)
            return False
        self.notes.append(f"{method}: replanned {len(order)} agents around the others")
        return self._consider(method, plans)

    def _longest_first(self, agents) -> list[int]:
        return sorted(agents, key=lambda i: (-self.problem.needed(i), i))

    def _blockers(self, stuck: list[int], window: int) -> set[int]:
        """Agents in the way of the stuck ones: at a cell of a stuck agent's lone shortest route within
        ``window`` steps of when it would pass there, or resting for good on that route."""
        near: set[int] = set()
        horizon = self.instance.horizon
        for i in stuck:
            route = np.asarray(lone_route(self.index, self.tasks[i], horizon))
            if route.size == 0:
                continue
            steps = self.cells.shape[1]
            for t, cell in enumerate(route.tolist()):
                lo, hi = max(0, t - window), min(steps, t + window + 1)
                near.update(np.flatnonzero((self.cells[:, lo:hi] == cell).any(axis=1)).tolist())
            near.update(np.flatnonzero(np.isin(self.cells[:, -1], route)).tolist())
        return near - set(stuck)

    def _consider(self, method: str, plans: dict[str, list[str]]) -> bool:
        """Keep the candidate if it is the best so far; True when it is conflict-free with every task done
        but those of the agents that cannot finish within the horizon at all."""
        sim = simulate(self.instance, plans)
        candidate = _Candidate(method, plans, sim, "")
        if candidate.rank() < self.best.rank():
            self.best = candidate
        if sim.success and self.first_solution is None:
            self.first_solution = time.perf_counter()
        failed = {i for i, aid in enumerate(self.instance.agent_ids) if not sim.agent_success[aid]}
        return sim.conflict_free and failed <= set(self.too_long)

    def outcome(self, started: float) -> RepairOutcome:
        best = self.best
        solved = best.sim.success
        plans = best.plans
        length = len(next(iter(self.given.values())))  # the horizon given (a soft one may have been fitted since)
        if len(next(iter(plans.values()))) < length:  # planned to a soft horizon fitted to a shorter plan
            plans = {aid: row + ["wait"] * (length - len(row)) for aid, row in plans.items()}
        message = "; ".join(self.notes)
        if not solved:
            message += (
                "; no candidate finishes every task conflict-free within the horizon "
                f"{self.instance.horizon}: the best one is returned"
            )
        first = None if self.first_solution is None else self.first_solution - started
        return repair_outcome(
            self.instance,
            self.given,
            plans,
            self.before.sum_of_costs,
            best.method,
            started,
            0,
            message,
            solved=solved,
            first_solution_seconds=first,
            after=best.sim,
        )


def warm_up() -> None:
    """Load the repair's compiled searches, the space-time A* and LaCAM's (or compile them into their disk cache,
    seconds, when it holds none yet), so that no timed repair pays it: the service calls it in a thread at its
    start, the Docker image at its build."""
    spacetime.warm_up()
    lacam.warm_up()


def _too_long_note(instance: Instance, agents: list[int], shown: int = 5) -> str:
    index = grid_index(instance.grid)
    names = ", ".join(
        f"{instance.agent_ids[i]} ({shortest_length(index, Task.of(index, instance.agents[i]))} steps)"
        for i in agents[:shown]
    )
    more = f" and {len(agents) - shown} more" if len(agents) > shown else ""
    return (
        f"{len(agents)} agents need more steps alone than the horizon {instance.horizon}: {names}{more}; "
        "no plan can finish their tasks: they are planned to their goals without their pickups, out of the "
        "way of the others, whose tasks are planned to finish"
    )


def _without_pickups(instance: Instance, agents: list[int]) -> Instance:
    """The instance with the pickups of these agents dropped."""
    dropped = set(agents)
    return instance.model_copy(
        update={
            "agents": tuple(
                a.model_copy(update={"pickups": ()}) if i in dropped else a for i, a in enumerate(instance.agents)
            )
        }
    )


def _cell_ids(positions: np.ndarray, width: int) -> np.ndarray:
    return (positions[:, :, 1] * width + positions[:, :, 0]).astype(np.int64)


def repair_outcome(
    instance: Instance,
    given: dict[str, list[str]],
    final: dict[str, list[str]],
    cost_before: int,
    method: str,
    started: float,
    expanded: int,
    message: str,
    solved: bool | None = None,
    first_solution_seconds: float | None = None,
    after: SimulationResult | None = None,
) -> RepairOutcome:
    """The outcome with its report (``after``: the simulation of ``final`` when the caller has it); the first
    solution's time defaults to the end when the result is solved."""
    after = after or simulate(instance, final)
    if solved is None:
        solved = after.conflict_free if method == "none" else after.success
    report = RepairReport(
        method=method,
        solved=solved,
        changed_agents=[aid for aid in instance.agent_ids if final[aid] != given[aid]],
        sum_of_costs_before=cost_before,
        sum_of_costs_after=after.sum_of_costs,
        nodes_expanded=expanded,
        seconds=time.perf_counter() - started,
        message=message,
    )
    if first_solution_seconds is None and solved and method != "none":
        first_solution_seconds = report.seconds
    return RepairOutcome(plans=final, report=report, first_solution_seconds=first_solution_seconds)

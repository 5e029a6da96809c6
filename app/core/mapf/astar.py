"""Space-time A* for one agent through its pickups to its goal: the low level of the built-in planner, of CBS
and of the repair's Python paths. States are (cell, t, stage) encoded as one integer; ``stage`` counts the
pickups collected. The agent moves, waits, picks up (a pick-up replaces the wait when its next pickup is under
it: same positions, one package more, never worse) and finally stays at its goal, where it picks up any
remaining pickups that lie on the goal and puts everything down.

The cost minimised is exactly what :func:`app.core.simulate.simulate` reports: the time of the last arrival
at the final cell (pick-up steps away from the goal count, the pick-up and put-down steps done at the goal
after arriving are free). Plans keep the agent at its goal from that arrival on (the MAPF convention), so
the search only ends at a goal state that no later vertex rule forbids.
"""

from __future__ import annotations

import heapq
import random
from bisect import insort
from dataclasses import dataclass, field
from functools import lru_cache

from app.core.grid import UNREACHABLE, GridIndex, Task, TaskBounds


@dataclass
class SpaceTimeRules:
    """What the agent must not do, in space-time.

    ``vertex`` holds keys ``t * ncells + cell`` (not at cell at time t); ``edges`` holds keys
    ``(t * ncells + a) * ncells + b`` (no move a -> b between t and t+1); ``entries`` holds ``(region, t)`` (no
    move from outside the region into it arriving before time t); ``blocked_from`` maps a cell to the time from
    which it is taken for good. Change them through the methods only: the search also reads a per-cell copy of
    ``blocked_from`` and the times of each cell's vertex rules, kept up to date by them.
    """

    ncells: int
    vertex: set[int] = field(default_factory=set)
    edges: set[int] = field(default_factory=set)
    entries: list[tuple[frozenset[int], int]] = field(default_factory=list)
    blocked_from: dict[int, int] = field(default_factory=dict)

    _times: dict[int, list[int]] = field(default_factory=dict)  # cell -> the times of its vertex rules, sorted
    _blocked_at: list[int] = field(default_factory=list)  # per cell: blocked_from, or UNREACHABLE

    def __post_init__(self) -> None:
        self._blocked_at = [UNREACHABLE] * self.ncells
        for cell, t in self.blocked_from.items():
            self._blocked_at[cell] = t

    def forbid_vertex(self, cell: int, t: int) -> None:
        key = t * self.ncells + cell
        if key not in self.vertex:
            self.vertex.add(key)
            insort(self._times.setdefault(cell, []), t)

    def forbid_edge(self, t: int, a: int, b: int) -> None:
        self.edges.add((t * self.ncells + a) * self.ncells + b)

    def forbid_entry(self, region: frozenset[int], t: int) -> None:
        self.entries.append((region, t))

    def reserve_path(self, cells: list[int] | tuple[int, ...]) -> None:
        """Another agent's path (its cells at t = 0, 1, ...): vertex and swap rules, and its final cell
        taken from its last arrival on (it stays there after its plan)."""
        ncells, vertex, edges, times = self.ncells, self.vertex, self.edges, self._times
        arrival = len(cells) - 1
        while arrival > 0 and cells[arrival - 1] == cells[-1]:
            arrival -= 1
        for t in range(arrival):
            here, there = cells[t], cells[t + 1]
            key = t * ncells + here
            if key not in vertex:
                vertex.add(key)
                insort(times.setdefault(here, []), t)
            if here != there:
                edges.add((t * ncells + there) * ncells + here)
        final = cells[-1]
        self.blocked_from[final] = self._blocked_at[final] = min(arrival, self._blocked_at[final])

    def release_path(self, cells: list[int] | tuple[int, ...]) -> None:
        """Undo :meth:`reserve_path` of the same cells (the paths of a conflict-free joint plan share no
        rule, so this removes exactly that path's rules)."""
        ncells, vertex, edges, times = self.ncells, self.vertex, self.edges, self._times
        arrival = len(cells) - 1
        while arrival > 0 and cells[arrival - 1] == cells[-1]:
            arrival -= 1
        for t in range(arrival):
            here = cells[t]
            key = t * ncells + here
            if key in vertex:
                vertex.discard(key)
                times[here].remove(t)
            edges.discard((t * ncells + cells[t + 1]) * ncells + here)
        final = cells[-1]
        if self.blocked_from.get(final) == arrival:
            del self.blocked_from[final]
            self._blocked_at[final] = UNREACHABLE

    def allows(self, cells: list[int] | tuple[int, ...]) -> bool:
        """Whether a path (cells at t = 0, 1, ..., staying at its final cell afterwards) breaks none of the
        vertex, swap and resting rules (``entries`` are not checked)."""
        ncells, vertex, edges, blocked_at = self.ncells, self.vertex, self.edges, self._blocked_at
        for t in range(1, len(cells)):
            here = cells[t]
            if t * ncells + here in vertex or blocked_at[here] <= t:
                return False
            before = cells[t - 1]
            if before != here and ((t - 1) * ncells + before) * ncells + here in edges:
                return False
        final = cells[-1]
        times = self._times.get(final)
        return blocked_at[final] == UNREACHABLE and not (times and times[-1] >= len(cells))

    def last_vertex_time(self, cell: int) -> int:
        """The latest t at which the cell is forbidden (``UNREACHABLE`` if it is taken for good, -1 if never)."""
        if cell in self.blocked_from:
            return UNREACHABLE
        times = self._times.get(cell)
        return times[-1] if times else -1

    def static_after(self) -> int | None:
        """A time from which nothing is forbidden any more, or None when some cell is taken for good."""
        if self.blocked_from:
            return None
        last = max((key // self.ncells for key in self.vertex), default=0)
        per_step = self.ncells * self.ncells
        last = max([last] + [key // per_step + 1 for key in self.edges] + [t for _, t in self.entries])
        return last


@dataclass(frozen=True)
class PathResult:
    cells: list[int]  # the agent's cell at t = 0..T
    actions: list[str]  # exactly T actions
    cost: int  # last arrival at the goal, as simulate() counts it
    expanded: int


def shortest_length(index: GridIndex, task: Task) -> int:
    """Steps needed alone on the static grid to do the whole task, put-down included (``UNREACHABLE`` if cut off)."""
    return index.heuristic(task).bound(task.start, 0)


def lone_route(index: GridIndex, task: Task, horizon: int) -> list[int]:
    """The agent's cells along its shortest plan alone, from the start to its last arrival at the goal (empty
    when it cannot finish within the horizon)."""
    alone = plan_path(index, task, horizon)
    return alone.cells[: alone.cost + 1] if alone is not None else []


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

    ``avoidance`` counts other agents per vertex key ``t * ncells + cell`` (non-negative counts): among plans
    of equal cost the one meeting fewer of them is preferred (CBS's conflict-avoidance table). ``cost_bound``
    skips every state that cannot finish within that cost (pass the known optimum to search only its layer).
    ``rng`` breaks the remaining ties at random. No f is below the time after the goal's last forbidden
    timestep (no plan can end sooner), so a plan that must arrive late searches that late layer only.
    ``max_expansions`` gives up (None) after that many states: for callers that have a cheaper way out.

    Without ``rng`` ties go to the deeper state, then the one closer to the end of its task, then the lower
    state number.
    """
    h = index.heuristic(task)
    if h.bound(task.start, 0) > horizon or (cost_bound is not None and h.cost(task.start, 0) > cost_bound):
        return None
    rules = rules or _no_rules(index.ncells)
    goal_last = rules.last_vertex_time(task.goal)
    if goal_last >= UNREACHABLE or (cost_bound is not None and goal_last >= cost_bound):
        return None  # another agent stays on the goal for good, or is there too late for the bound
    search = _AStar(index, task, h, horizon, rules, goal_last, cost_bound, max_expansions)
    if avoidance or rng is not None:
        return search.with_ties(avoidance, rng)
    return search.plain()


class _AStar:
    """One call of :func:`plan_path`: what both of its searches share."""

    def __init__(
        self,
        index: GridIndex,
        task: Task,
        h: TaskBounds,
        horizon: int,
        rules: SpaceTimeRules,
        goal_last: int,
        cost_bound: int | None,
        max_expansions: int | None,
    ):
        self.index, self.task, self.h, self.horizon, self.rules = index, task, h, horizon, rules
        self.goal_last = goal_last
        self.floor = goal_last + 1  # no plan ends before the goal's last forbidden time: every f is at least this
        self.limit = UNREACHABLE if max_expansions is None else max_expansions
        bound = UNREACHABLE if cost_bound is None else cost_bound
        # A successor at time t with bound ``left`` on the rest is kept when t + left is within its stage's cap:
        # the cost bound, and the horizon less the steps at the goal after the arrival (the pick-ups there and
        # the put-down).
        self.caps = [min(bound, horizon - h.finish(stage)) for stage in range(h.npickups + 1)]

    def plain(self) -> PathResult | None:
        """The search without avoidance or random ties: the hot path of the repair and the refinement. It is
        :meth:`with_ties` without their bookkeeping: the same states in the same order, the same plans."""
        index, task, h, rules, horizon = self.index, self.task, self.h, self.rules, self.horizon
        ncells, nstages = index.ncells, h.npickups + 1
        static_from = rules.static_after()
        static_from = UNREACHABLE if static_from is None else static_from
        if static_from == 0 and self.limit >= 1:  # nothing forbidden: the start's first pop takes the static tail
            return self._result([(task.start, 0)], _static_tail(index, task, h, task.start, 0, None), 1)
        per_step = nstages * ncells  # a state's key is t * per_step + stage * ncells + cell
        per_edge_step = ncells * ncells  # an edge rule's key is t * per_edge_step + a * ncells + b
        # The heap holds plain ints, the priority (f, -t, left, key) packed in one: each field below a power
        # of the next field's range, so int order is the tuple's order.
        span = horizon + 2
        unit_left = (horizon + 1) * per_step
        unit_depth = unit_left * span
        unit_f = unit_depth * span
        costs, neighbors, caps, floor, limit, goal_last = (
            h.costs,
            index.neighbors,
            self.caps,
            self.floor,
            self.limit,
            self.goal_last,
        )
        vertex, edges, entries, blocked_at = rules.vertex, rules.edges, rules.entries, rules._blocked_at
        goal, trail, pickups, npickups = task.goal, h.trail, task.pickups, h.npickups
        push, pop = heapq.heappush, heapq.heappop

        start_key = task.start  # t = 0, stage = 0
        parent: dict[int, int] = {start_key: -1}  # also the set of states seen: nothing is pushed twice
        left = costs[0][task.start]
        heap = [max(left, floor) * unit_f + (span - 1) * unit_depth + left * unit_left + start_key]
        expanded = 0
        while heap:
            key = pop(heap) % unit_left
            expanded += 1
            if expanded > limit:
                return None
            t, c = divmod(key, per_step)
            s, c = divmod(c, ncells)
            if c == goal and s >= trail and t > goal_last:
                return self._result(self._steps(parent, key), [], expanded)
            if t >= static_from:
                return self._result(self._steps(parent, key), _static_tail(index, task, h, c, s, None), expanded)
            nt = t + 1
            vertex_base = nt * ncells
            depth = (span - 1 - nt) * unit_depth
            # the wait, or the pick-up that replaces it when the next pickup is under the agent
            ns = s + 1 if s < npickups and c == pickups[s] else s
            left = costs[ns][c]
            if nt + left <= caps[ns] and vertex_base + c not in vertex and blocked_at[c] > nt:
                nkey = (nt * nstages + ns) * ncells + c
                if nkey not in parent:
                    parent[nkey] = key
                    f = nt + left
                    push(heap, (f if f > floor else floor) * unit_f + depth + left * unit_left + nkey)
            # the moves
            room = caps[s] - nt
            row = costs[s]
            key_base = (nt * nstages + s) * ncells
            edge_base = t * per_edge_step + c * ncells
            rest = depth + key_base
            for n in neighbors[c]:
                left = row[n]
                if left > room or vertex_base + n in vertex or blocked_at[n] <= nt:
                    continue
                if edges and edge_base + n in edges:
                    continue
                if entries and any(nt < until and n in region and c not in region for region, until in entries):
                    continue
                nkey = key_base + n
                if nkey in parent:
                    continue
                parent[nkey] = key
                f = nt + left
                push(heap, (f if f > floor else floor) * unit_f + left * unit_left + rest + n)
        return None

    def with_ties(self, avoidance: dict[int, int] | None, rng: random.Random | None) -> PathResult | None:
        index, task, h, rules, horizon = self.index, self.task, self.h, self.rules, self.horizon
        ncells, nstages = index.ncells, h.npickups + 1
        static_from = None if avoidance else rules.static_after()
        per_step = nstages * ncells  # a state's key is t * per_step + stage * ncells + cell
        # The heap holds plain ints, the priority (f, conflicts met, random tie, -t, left, key) packed in one:
        # each field below a power of the next field's range, so int order is the tuple's order.
        span = horizon + 2
        unit_left = (horizon + 1) * per_step
        unit_depth = unit_left * span
        unit_tie = unit_depth * span
        tie_range = 1 << 53 if rng is not None else 1  # random() is k / 2**53: k orders exactly as random() does
        unit_conf = unit_tie * tie_range
        conf_range = max(avoidance.values(), default=0) * (horizon + 1) + 1 if avoidance else 1
        unit_f = unit_conf * conf_range
        costs, around, caps, floor, limit, goal_last = (
            h.costs,
            index.around,
            self.caps,
            self.floor,
            self.limit,
            self.goal_last,
        )
        vertex, edges, entries, blocked_at = rules.vertex, rules.edges, rules.entries, rules._blocked_at
        check_moves = bool(edges or entries)
        goal, trail, pickups, npickups = task.goal, h.trail, task.pickups, h.npickups
        push, pop, random_tie = heapq.heappush, heapq.heappop, (rng.random if rng is not None else None)

        start_key = task.start  # t = 0, stage = 0
        parent: dict[int, int] = {start_key: -1}
        conflicts_at: dict[int, int] = {start_key: 0}
        closed: set[int] = set()
        left = costs[0][task.start]
        heap = [max(left, floor) * unit_f + (span - 1) * unit_depth + left * unit_left + start_key]
        expanded = 0
        conf = 0
        # Without avoidance a state's priority depends on the state alone (its t is its g), so the first push of a
        # state is final: ``parent`` is the set of states seen and nothing is pushed twice. With avoidance the
        # conflicts counted so far differ by path: a state is pushed again when reached with fewer.
        while heap:
            key = pop(heap) % unit_left
            if avoidance:
                if key in closed:
                    continue
                closed.add(key)
                conf = conflicts_at[key]
            expanded += 1
            if expanded > limit:
                return None
            t, c = divmod(key, per_step)
            s, c = divmod(c, ncells)
            if c == goal and s >= trail and t > goal_last:
                return self._result(self._steps(parent, key), [], expanded)
            if static_from is not None and t >= static_from:
                return self._result(self._steps(parent, key), _static_tail(index, task, h, c, s, rng), expanded)
            nt = t + 1
            vertex_base = nt * ncells
            move_base = (nt * nstages + s) * ncells
            depth = (span - 1 - nt) * unit_depth
            wait_stage = s + 1 if s < npickups and c == pickups[s] else s  # a pick-up replaces the wait
            row, cap = costs[s], caps[s]
            for n in around[c]:
                if n == c:
                    ns = wait_stage
                    left = costs[ns][n]
                    if nt + left > caps[ns]:
                        continue
                    nkey = (nt * nstages + ns) * ncells + n
                else:
                    left = row[n]
                    if nt + left > cap:
                        continue
                    if check_moves:
                        if (t * ncells + c) * ncells + n in edges:
                            continue
                        if entries and any(nt < until and n in region and c not in region for region, until in entries):
                            continue
                    nkey = move_base + n
                vkey = vertex_base + n
                if vkey in vertex or blocked_at[n] <= nt:
                    continue
                f = nt + left
                if f < floor:
                    f = floor
                if avoidance:
                    if nkey in closed:
                        continue
                    nconf = conf + avoidance.get(vkey, 0)
                    if conflicts_at.get(nkey, UNREACHABLE) <= nconf:
                        continue
                    conflicts_at[nkey] = nconf
                    f = f * unit_f + nconf * unit_conf
                elif nkey in parent:
                    continue
                else:
                    f *= unit_f
                parent[nkey] = key
                if random_tie is not None:
                    f += int(random_tie() * tie_range) * unit_tie
                push(heap, f + depth + left * unit_left + nkey)
        return None

    def _steps(self, parent: dict[int, int], key: int) -> list[tuple[int, int]]:
        ncells, nstages = self.index.ncells, self.h.npickups + 1
        steps = []
        while key != -1:
            steps.append((key % ncells, (key // ncells) % nstages))
            key = parent[key]
        steps.reverse()
        return steps

    def _result(self, steps: list[tuple[int, int]], tail: list[tuple[int, int]], expanded: int) -> PathResult:
        return plan_from_steps(self.index, self.h, self.horizon, steps + tail, expanded)


def plan_from_steps(
    index: GridIndex, h: TaskBounds, horizon: int, steps: list[tuple[int, int]], expanded: int = 0
) -> PathResult:
    """The plan of (cell, stage) steps from t = 0 (ending at the goal), then the finish at the goal (the pick-ups
    left there and the put-down) and waits up to the horizon."""
    cells = [c for c, _ in steps]
    names = index.move_names
    actions = [
        names[c0][c1] if c1 != c0 else ("pick-up" if s1 > s0 else "wait")
        for (c0, s0), (c1, s1) in zip(steps, steps[1:])
    ]
    cost = len(actions)
    while cost > 0 and cells[cost - 1] == cells[-1]:
        cost -= 1
    stage = steps[-1][1]
    finish = ["pick-up"] * (h.npickups - stage) + (["put-down"] if h.npickups else [])
    actions += finish
    actions += ["wait"] * (horizon - len(actions))
    cells += [cells[-1]] * (horizon + 1 - len(cells))
    return PathResult(cells=cells, actions=actions, cost=cost, expanded=expanded)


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
            if nt * ncells + n in rules.vertex or rules._blocked_at[n] <= nt:
                continue
            if n != c:
                if (t * ncells + c) * ncells + n in rules.edges:
                    continue
                if rules.entries and any(
                    nt < limit and n in region and c not in region for region, limit in rules.entries
                ):
                    continue
            if nt + h.total(n, ns) > self.horizon or nt + h.costs[ns][n] > self.bound:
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
    levels: list[set[int]] = [set() for _ in range(cost + 1)]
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
            # the array, not the lists: no list of every cell made for a plan on a free grid
            dist, compact = h.table[s], index.compact
            closer = dist[compact[c]] - 1
            options = [n for n in index.neighbors[c] if dist[compact[n]] == closer]
            c = rng.choice(options) if rng is not None else options[0]
        out.append((c, s))
    return out


@lru_cache(maxsize=8)
def _no_rules(ncells: int) -> SpaceTimeRules:
    """The rules of a search without rules (read-only, shared by every grid of that size)."""
    return SpaceTimeRules(ncells)

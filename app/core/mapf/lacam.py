"""LaCAM*: a complete, anytime configuration-space search for hundreds of agents (Okumura 2023).

Three parts, as in the papers:

- **PIBT** (Okumura et al., AIJ 2022) is the one-step successor: agents in priority order each take the
  neighbouring cell closest to their current target, pushing lower-priority agents out of the way (priority
  inheritance), so one call moves every agent at once without vertex or swap conflicts.
  Each successor is the best of ``PIBT_RUNS`` such steps (their random ties differ) by its cost plus the
  distances left: lacam3's Monte-Carlo configuration generation.
- **LaCAM** (AAAI 2023) searches configurations (one cell per agent) depth-first; each high-level node
  carries a lazily grown tree of low-level constraints ("agent i goes to cell v next") that PIBT must
  respect, so every successor of a configuration is eventually tried: the search is complete.
- **LaCAM*** (IJCAI 2023) keeps searching after the first solution: configurations met again are linked,
  better costs are propagated along the links (Dijkstra), and nodes whose cost plus lower bound cannot beat
  the best solution are pruned. The sum of costs only improves while time is left.

This product's domain: each agent visits its pickups in order (the step after arriving at a pickup cell,
it stays there: the ``pick-up`` action), then its goal, where an agent with pickups stays one more step
(``put-down``) and then remains. A configuration is therefore (cell, stage) per agent, where the stage
counts the pick-ups and put-down done. Plans are exactly ``horizon`` actions: a solution that needs more
steps is cut at the horizon (a prefix of a conflict-free sequence is conflict-free) and ``fits_horizon``
says it does not finish; it is never stretched or squeezed into conflicts.

Speed: the search runs in machine code (:mod:`app.core.mapf.lacam_kernel`, numba, compiled once and cached on disk like
the space-time A*; :func:`warm_up` loads it, and
:func:`app.core.mapf.repair.warm_up` both). A node is a row of arrays (cells, stages, priorities, order),
configurations are found again through a hash table, the low-level constraints and LaCAM*'s links are
linked lists in arrays, and the search hands back to Python about every 10 ms to watch its deadline. The
distances are one BFS table per waypoint cell, shared by the agents that target it, of two bytes per cell
wherever every distance fits (else four).

Cell ids: the compiled search, its distance tables and the scatter number the free cells alone, 0..F-1 in the
order of their grid ids (``grid_cell`` and ``compact_cell`` convert), so that a big map with few free cells
(orz900d: 97k of 978k) costs what its free cells need. Everything handed out (starts, goals, configurations,
results) is in grid ids ``y * width + x``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from app.core.domain import Instance
from app.core.grid import UNREACHABLE, GridIndex, free_cell_ids, grid_index
from app.core.mapf import lacam_kernel as kernel
from app.core.mapf.scatter import empty_guide, scatter

_BYTES_PER_NODE = 12  # per agent: cell (int32), stage (int16), priority (float32), order (int16)
_FIRST_ROWS = 256  # nodes a search has room for at first (a power of two; grown by doubling)
_FIRST_BUDGET = 16  # iterations of the first call of the compiled search
_CALL_SECONDS = 0.01  # the compiled search runs about this long per call: the deadline is checked between calls
_BOUNDED_SHARE = 0.5  # of the time limit, for the search of a solution within the horizon
_SCATTER_SHARE = 0.5  # of the time to the deadline at most, for the scatter (as lacam3; docs/decisions.md)
# above this many agents a quarter: at 5000 agents half of the repair's default budget went to the scatter and
# the first solution came later than C++ lacam3's (docs/decisions.md)
_SCATTER_SHARE_MAX_AGENTS, _SCATTER_SHARE_LARGE = 2000, 0.25
PIBT_RUNS = 3  # PIBT steps per successor, the best kept (Monte-Carlo configuration generation; docs/decisions.md)
DEFAULT_MEMORY = 400_000_000  # bytes of high-level nodes a search may hold (the node limit follows from it)


@dataclass(frozen=True)
class LacamResult:
    """What a LaCAM* run found.

    ``solved``: every agent finished its task (``steps`` configurations after the start); ``fits_horizon``:
    ``steps <= horizon``, so ``actions`` (always exactly ``horizon`` per agent) carries the whole solution.
    ``cells[i]`` is agent i's cell id (``y * width + x``) at t = 0..horizon of those actions.
    ``sum_of_costs`` counts as :func:`app.core.simulate.simulate` does, on the returned actions.
    """

    actions: list[list[str]]
    cells: np.ndarray
    solved: bool
    fits_horizon: bool
    steps: int
    sum_of_costs: int
    lower_bound: int
    nodes: int
    first_solution_seconds: float | None
    seconds: float
    message: str


class LacamProblem:
    """An instance compiled for the search: neighbour lists, waypoints and distance tables per agent.

    Agent i's waypoints are its pickups, then its goal (twice when it has pickups: arriving, then the
    put-down). Stage s means waypoints 0..s-1 are done; the final stage ``final[i]`` targets the goal.
    """

    def __init__(self, instance: Instance):
        self.instance = instance
        grid = instance.grid
        self.width = grid.width
        self.ncells = grid.width * grid.height
        self.n = len(instance.agents)
        self.horizon = instance.horizon
        self.waypoints: list[list[int]] = []
        for agent in instance.agents:
            points = [_cell_id(p, self.width) for p in agent.pickups] + [_cell_id(agent.goal, self.width)]
            if agent.pickups:
                points.append(points[-1])
            self.waypoints.append(points)
        self.npickups = [len(a.pickups) for a in instance.agents]
        self.final = [len(w) - 1 for w in self.waypoints]
        self.starts = [_cell_id(a.start, self.width) for a in instance.agents]
        self.goals = [w[-1] for w in self.waypoints]
        free = grid.free_mask
        # per free cell (its compact id): its grid id; per grid id: its compact id (-1 blocked)
        self.grid_cell, self.compact_cell = free_cell_ids(free)
        self.nfree = int(self.grid_cell.size)
        self._graph = _graph_arrays(free, grid.width, grid.height, self.grid_cell, self.compact_cell)
        self.guides: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # the scatter's tables by seed (``scattered``)
        self.dead_end = np.zeros(self.ncells, dtype=bool)  # per grid id
        self.dead_end[self.grid_cell] = self._graph[2]
        # one distance table per waypoint cell, shared by the agents (and stages) that target it
        targets = np.unique(np.fromiter((c for w in self.waypoints for c in w), dtype=np.int64))
        self.dist, self.unreachable = distance_table(self._graph[0], self._graph[1], self.compact_cell[targets])
        stages = max((len(w) for w in self.waypoints), default=1)
        self.rows = np.zeros((self.n, stages), dtype=np.int32)  # per agent and stage: its target's table row
        self.waypoint_cells = np.full((self.n, stages), -1, dtype=np.int32)
        for i, w in enumerate(self.waypoints):
            self.rows[i, : len(w)] = np.searchsorted(targets, w)
            self.waypoint_cells[i, : len(w)] = w
        # per agent and stage: the steps left after reaching the stage's target (1 per pick-up or put-down)
        self.rest = np.zeros((self.n, stages), dtype=np.int64)
        for s in range(stages - 2, -1, -1):
            has = self.waypoint_cells[:, s + 1] >= 0
            legs = self._distance(self.rows[has, s + 1], self.waypoint_cells[has, s])
            self.rest[has, s] = np.minimum(1 + legs + self.rest[has, s + 1], UNREACHABLE)
        self._needed = np.minimum(
            self._distance(self.rows[:, 0], np.asarray(self.starts, dtype=np.int64)) + self.rest[:, 0], UNREACHABLE
        )

    @cached_property
    def index(self) -> GridIndex:
        return grid_index(self.instance.grid)

    @property
    def adjacent(self) -> list[tuple[int, ...]]:
        """Per grid id: its free neighbours."""
        return self.index.neighbors

    @property
    def neighbors(self) -> list[tuple[int, ...]]:
        """Per grid id: itself, then its free neighbours."""
        return self.index.around

    def _distance(self, rows: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Distances from grid ``cells`` to the targets of table ``rows`` as int64 (``UNREACHABLE`` when cut
        off)."""
        d = self.dist[rows, self.compact_cell[cells]].astype(np.int64)
        d[d == self.unreachable] = UNREACHABLE
        return d

    def distances(self, i: int, stage: int) -> np.ndarray:
        """Agent i's distances at ``stage`` (to its target then) per grid id (``unreachable`` when cut off or
        blocked)."""
        full = np.full(self.ncells, self.unreachable, dtype=self.dist.dtype)
        full[self.grid_cell] = self.dist[self.rows[i, stage]]
        return full

    def steps_left(self, i: int, stage: int, cell: int) -> int:
        """A lower bound on the steps agent i needs from grid ``cell`` at ``stage`` (``UNREACHABLE`` when cut
        off)."""
        d = int(self.dist[self.rows[i, stage], self.compact_cell[cell]])
        return UNREACHABLE if d == self.unreachable else min(d + int(self.rest[i, stage]), UNREACHABLE)

    def needed(self, i: int) -> int:
        """Steps agent i needs alone, its put-down included (``UNREACHABLE`` when cut off)."""
        return int(self._needed[i])

    def too_long(self) -> list[int]:
        """The agents whose task alone needs more steps than the horizon: no plan finishes it."""
        return np.flatnonzero((self._needed > self.horizon) & (self._needed < UNREACHABLE)).tolist()

    def lower_bound(self) -> int:
        """The sum over agents of the cost each would have alone (as simulate() counts costs: the last
        arrival at the goal; the put-down done there afterwards is free)."""
        return int((self._needed - (np.asarray(self.npickups) > 0)).sum())

    def unsolvable_reason(self) -> str | None:
        """Why no joint plan can finish every task (an agent cut off from its task, or a shared goal)."""
        cut_off = np.flatnonzero(self._needed >= UNREACHABLE)
        if cut_off.size:
            return f"agent {self.instance.agents[cut_off[0]].id} cannot reach its pickups and goal at all"
        seen: dict[int, str] = {}
        for i, agent in enumerate(self.instance.agents):
            if self.goals[i] in seen:
                x, y = agent.goal
                return f"agents {seen[self.goals[i]]} and {agent.id} share the goal [{x}, {y}]; both cannot stay there"
            seen[self.goals[i]] = agent.id
        return None

    @cached_property
    def arrays(self) -> _Arrays:
        """The problem as the compiled search reads it (built once, on its first search)."""
        neighbors, degree, dead_end = self._graph
        priorities = (self._needed / (self._needed.max(initial=0) + 1)).astype(np.float32)
        waypoints = np.where(self.waypoint_cells >= 0, self.compact_cell[self.waypoint_cells], -1)
        return _Arrays(
            neighbors,
            degree,
            dead_end,
            self.dist,
            self.unreachable,
            self.rows,
            self.rest,
            waypoints.astype(np.int32),
            self.compact_cell[self.starts],
            self.compact_cell[self.goals],
            np.asarray(self.final, dtype=np.int32),
            priorities,
        )

    def done(self, cells: np.ndarray, stages: np.ndarray) -> np.ndarray:
        """Per agent and configuration (cells and stages (N, L+1)): resting on its finished goal."""
        return (cells == np.asarray(self.goals)[:, None]) & (stages == np.asarray(self.final)[:, None])

    def cost(self, cells: np.ndarray, stages: np.ndarray) -> int:
        """LaCAM*'s cost of a configuration sequence: every step of an agent not resting on its finished goal
        in both configurations."""
        done = self.done(cells, stages)
        return int((~(done[:, :-1] & done[:, 1:])).sum())


class Lacam:
    """One LaCAM* search on a compiled problem (:mod:`app.core.mapf.lacam_kernel` runs it); :meth:`run` returns the best
    configuration sequence found."""

    def __init__(
        self,
        problem: LacamProblem,
        *,
        seed: int = 0,
        memory: int = DEFAULT_MEMORY,
        guide: tuple[np.ndarray, np.ndarray] | None = None,
        pibt_runs: int = PIBT_RUNS,
    ):
        warm_up()
        self.p = problem
        self.pibt_runs = pibt_runs  # PIBT steps per successor, the best kept (Monte-Carlo configuration generation)
        self.guide = guide or empty_guide()  # the scatter's next cells, which PIBT tries first
        self.rng = kernel.seeded(seed)
        self.node_limit = max(1000, memory // (_BYTES_PER_NODE * max(problem.n, 1) + 300))
        self.nodes = 0
        n = problem.n
        rows = min(_FIRST_ROWS, self.node_limit)
        self.node_cells = np.zeros((rows, n), dtype=np.int32)
        self.node_stages = np.zeros((rows, n), dtype=np.int16)
        self.node_priorities = np.zeros((rows, n), dtype=np.float32)
        self.node_orders = np.zeros((rows, n), dtype=np.int16)
        self.info = np.full((rows, kernel.INFO_COLUMNS), kernel.NO, dtype=np.int64)
        self.constraints = np.full((4 * rows, 5), kernel.NO, dtype=np.int32)
        self.edges = np.full((4 * rows, 3), kernel.NO, dtype=np.int64)
        self.table = np.full(4 * rows, kernel.NO, dtype=np.int64)  # a power of two
        self.stack = np.zeros(4 * rows, dtype=np.int64)
        self.state = np.zeros(kernel.STATE_SIZE, dtype=np.int64)

    def run(
        self, deadline: float, *, anytime: bool = True, horizon: int | None = None
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The configurations from the start to the goal, as cells and stages (N, L+1) (None if none found
        before the deadline).

        With ``horizon``, only solutions of at most that many steps are searched for (nodes that cannot
        finish in time are not expanded), without LaCAM*'s refinement.
        """
        p = self.p
        if horizon is not None:
            anytime = False
        a = p.arrays
        kernel.start(
            a.starts,
            np.zeros(p.n, dtype=np.int16),
            a.priorities,
            a.dist,
            a.rows,
            a.rest,
            a.unreachable,
            self.node_cells,
            self.node_stages,
            self.node_priorities,
            self.node_orders,
            self.info,
            self.constraints,
            self.table,
            self.state,
            self.stack,
        )
        budget = _FIRST_BUDGET
        status = kernel.RUNNING
        runs = self.pibt_runs
        spent, iterations = 0.0, 0  # of the calls with Monte-Carlo generation: its speed
        while status == kernel.RUNNING and time.perf_counter() < deadline:
            began = time.perf_counter()
            (
                status,
                self.node_cells,
                self.node_stages,
                self.node_priorities,
                self.node_orders,
                self.info,
                self.constraints,
                self.edges,
                self.table,
                self.stack,
            ) = kernel.run_lacam(
                budget,
                anytime,
                -1 if horizon is None else horizon,
                self.node_limit,
                a.neighbors,
                a.degree,
                a.dead_end,
                a.dist,
                a.rows,
                a.rest,
                a.unreachable,
                a.goals,
                a.final,
                a.waypoints,
                self.node_cells,
                self.node_stages,
                self.node_priorities,
                self.node_orders,
                self.info,
                self.constraints,
                self.edges,
                self.table,
                self.state,
                self.stack,
                *self.guide,
                self.rng,
                runs,
            )
            took = time.perf_counter() - began
            if runs > 1:
                spent, iterations = spent + took, iterations + budget
                if self._short_of_time(spent / iterations, deadline):
                    runs = 1
            budget = max(1, min(4 * budget, int(budget * _CALL_SECONDS / max(took, 1e-6))))
        self.nodes = int(self.state[kernel.S_NODES])
        goal = int(self.state[kernel.S_GOAL])
        return None if goal == kernel.NO else self._configurations(goal)

    def _short_of_time(self, seconds_per_iteration: float, deadline: float) -> bool:
        """Before the first solution: whether the steps the slowest agent still needs from the deepest node, one
        iteration each at this speed, would take longer than the time left. Monte-Carlo generation triples
        an iteration's time; where the first solution is thousands of steps deep (orz900d: 3263, 1.8 ms per
        step with 3 PIBT steps, 0.6 ms with one) it would not come in time."""
        if self.state[kernel.S_GOAL] != kernel.NO or self.state[kernel.S_STACK] == 0:
            return False
        deepest = self.stack[self.state[kernel.S_STACK] - 1]
        return self.info[deepest, kernel.LAST] * seconds_per_iteration > deadline - time.perf_counter()

    def closest(self, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """The configurations from the start to the node, at most ``horizon`` steps from it, with the most
        tasks done (as the simulator counts them), then the fewest steps left (summed over agents), that the
        search reached. Its deepest progress may lie past the horizon, where a plan cut there cannot use it:
        the best configuration within it is at least as good as the cut of any path at the horizon."""
        a = self.p.arrays
        nodes = int(self.state[kernel.S_NODES])
        return self._configurations(
            int(kernel.best_within(self.info, self.node_cells, self.node_stages, a.goals, a.final, nodes, horizon))
        )

    def _configurations(self, node: int) -> tuple[np.ndarray, np.ndarray]:
        path = kernel.backtrack(self.info, node, int(self.state[kernel.S_NODES]))
        return self.p.grid_cell[self.node_cells[path].T].astype(np.int64), self.node_stages[path].T.astype(np.int64)


def successor(
    problem: LacamProblem,
    cells: list[int],
    stages: list[int],
    order: list[int],
    pinned: list[tuple[int, int]],
    seed: int = 0,
) -> list[int] | None:
    """PIBT's one-step successor (the search's own): the next cells of all agents, agents in ``order`` (highest
    priority first), each (agent, cell) of ``pinned`` forced; None when that is impossible. Cells are grid ids."""
    warm_up()
    a = problem.arrays
    n, ncells = problem.n, problem.nfree
    to = np.empty(n, dtype=np.int32)
    pins = np.array(pinned, dtype=np.int32).reshape(-1, 2)
    ok = kernel.step(
        problem.compact_cell[np.asarray(cells, dtype=np.int64)],
        np.asarray(stages, dtype=np.int16),
        np.asarray(order, dtype=np.int16),
        pins[:, 0].copy(),
        problem.compact_cell[pins[:, 1]],
        len(pins),
        a.neighbors,
        a.degree,
        a.dead_end,
        a.dist,
        a.rows,
        a.goals,
        np.full(ncells, kernel.NO, dtype=np.int32),
        np.full(ncells, kernel.NO, dtype=np.int32),
        to,
        np.empty((n, 5), dtype=np.int32),
        np.empty((n, 5), dtype=np.float64),
        np.empty(n, dtype=np.int32),
        np.empty(n, dtype=np.int32),
        np.empty(n, dtype=np.int32),
        *empty_guide(),
        kernel.seeded(seed),
    )
    return problem.grid_cell[to].tolist() if ok else None


def _cell_id(cell: tuple[int, int], width: int) -> int:
    return cell[1] * width + cell[0]


def _graph_arrays(
    free: np.ndarray, width: int, height: int, grid_cell: np.ndarray, compact_cell: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per free cell, in compact ids: itself then its neighbours (F, 5; -1 after them), 1 + its neighbours, and
    whether it is a dead end (one neighbour). The neighbours are in ``GridIndex.around``'s order (N, S, E, W),
    found with array operations: a Python loop over orz900d's 978k cells took 2 s."""
    x, y = grid_cell % width, grid_cell // width
    neighbors = np.full((grid_cell.size, 5), -1, dtype=np.int32)
    neighbors[:, 0] = np.arange(grid_cell.size, dtype=np.int32)
    degree = np.ones(grid_cell.size, dtype=np.int32)
    for dx, dy in ((0, 1), (0, -1), (1, 0), (-1, 0)):  # N, S, E, W as GridIndex.around
        inside = (x + dx >= 0) & (x + dx < width) & (y + dy >= 0) & (y + dy < height)
        target = np.where(inside, grid_cell + dy * width + dx, 0)
        ok = inside & free[target]
        neighbors[ok, degree[ok]] = compact_cell[target[ok]]
        degree += ok
    return neighbors, degree, degree == 2


def distance_table(neighbors: np.ndarray, degree: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, int]:
    """BFS distances of every cell to each of ``targets`` (targets, cells; compact ids) and the value for a cell
    cut off: two bytes per distance (0xFFFF when cut off) unless some distance does not fit, then four."""
    for dtype, unreachable in ((np.uint16, 0xFFFF), (np.int32, UNREACHABLE)):
        table = np.empty((len(targets), neighbors.shape[0]), dtype=dtype)
        if kernel.bfs_table(neighbors, degree, targets.astype(np.int32), unreachable, table):
            return table, unreachable
    raise AssertionError("a distance does not fit 31 bits")


@dataclass(frozen=True)
class _Arrays:
    """A problem as the compiled search reads it (see :mod:`app.core.mapf.lacam_kernel`), in compact cell ids."""

    neighbors: np.ndarray  # (F, 5): the cell itself, then its neighbours (-1 after them)
    degree: np.ndarray  # per cell: 1 + its neighbours
    dead_end: np.ndarray
    dist: np.ndarray  # (targets, F): distances to each waypoint cell (``unreachable`` when cut off)
    unreachable: int
    rows: np.ndarray  # (N, stages): the row of ``dist`` of each agent's target at each stage
    rest: np.ndarray  # (N, stages): the steps left after reaching that target
    waypoints: np.ndarray  # (N, stages): the target cell
    starts: np.ndarray
    goals: np.ndarray
    final: np.ndarray
    priorities: np.ndarray  # PIBT's first priorities: the longer the task alone, the higher


_warm = False


def warm_up() -> None:
    """Load the compiled search (or compile it, seconds, when no cache holds it yet) once per process."""
    global _warm
    if _warm:
        return
    _warm = True
    from app.core.domain import parse_instance

    tiny = parse_instance(
        {
            "name": "warm-up",
            "horizon": 8,
            "grid": {"width": 3, "height": 2},
            "agents": [
                {"id": "a", "start": [0, 0], "goal": [2, 0], "pickups": [[1, 1]]},
                {"id": "b", "start": [2, 0], "goal": [0, 0]},
            ],
        }
    )
    problem = LacamProblem(tiny)
    scattered(problem, 0, time.perf_counter() + 60.0)
    for horizon in (None, 8):
        search = Lacam(problem)
        search.run(time.perf_counter() + 60.0, anytime=horizon is None, horizon=horizon)
    search.closest(problem.horizon)  # what a search without a solution keeps


def solve_lacam(
    instance: Instance,
    *,
    time_limit: float = 10.0,
    seed: int = 0,
    anytime: bool = True,
    memory: int = DEFAULT_MEMORY,
    problem: LacamProblem | None = None,
) -> LacamResult:
    """Solve the whole instance with LaCAM* within ``time_limit`` seconds (see the module docstring).

    ``anytime=False`` stops at the first solution. Without any solution in time (or when the instance
    cannot be solved at all) the result has ``solved=False`` and every agent waits.
    """
    warm_up()  # not on the clock
    started = time.perf_counter()
    deadline = started + time_limit
    p = problem or LacamProblem(instance)
    problem_text = p.unsolvable_reason()
    found, first, nodes = None, None, 0
    if not problem_text:
        # within the horizon first (half the time); else any solution, to be cut at the horizon
        search = Lacam(p, seed=seed, memory=memory)
        found = search.run(started + time_limit * _BOUNDED_SHARE, horizon=p.horizon)
        nodes += search.nodes
        if found is None:
            search = Lacam(p, seed=seed, memory=memory)
            found = search.run(deadline, anytime=False)
            nodes += search.nodes
        first = None if found is None else time.perf_counter() - started
        if found is not None and _steps(found) <= p.horizon and anytime and time.perf_counter() < deadline:
            search = Lacam(p, seed=seed, memory=memory)
            refined = search.run(deadline, anytime=True)  # LaCAM*, for the rest of the time
            nodes += search.nodes
            if refined is not None and _steps(refined) <= p.horizon and p.cost(*refined) < p.cost(*found):
                found = refined
    seconds = time.perf_counter() - started
    if found is None:
        message = problem_text or f"no solution within {time_limit:g} s ({nodes} nodes)"
        start = np.asarray(p.starts, dtype=np.int64)[:, None]
        return _result(p, (start, np.zeros_like(start)), False, nodes, first, seconds, message)
    steps = _steps(found)
    if steps > p.horizon:
        message = (
            f"the solution needs {steps} steps, more than the horizon {p.horizon}: "
            f"cut at the horizon: the agents not done by then do not finish"
        )
    else:
        message = f"solved in {steps} steps after {nodes} nodes"
    return _result(p, found, True, nodes, first, seconds, message)


def _steps(configurations: tuple[np.ndarray, np.ndarray]) -> int:
    return configurations[0].shape[1] - 1


@dataclass(frozen=True)
class Configurations:
    """A conflict-free sequence of configurations from the start: agent i's cell ids ``cells[i]`` (N, L+1), its
    actions (N x L) and when its task counts as done (``done``, (N, L+1), as the simulator's success: delivered,
    or at the goal for an agent without pickups). ``complete``: the sequence ends with every task done (a
    solution, whatever its length L, perhaps more than the horizon); otherwise it is the prefix up to the
    configuration within the horizon with the most agents done (then the fewest steps left) that the search
    reached before its deadline (:meth:`Lacam.closest`)."""

    cells: np.ndarray
    actions: list[list[str]]
    done: np.ndarray
    complete: bool

    @property
    def steps(self) -> int:
        return self.cells.shape[1] - 1

    def done_at(self, t: int) -> np.ndarray:
        """Which agents have their task done at step t (they wait after the last configuration)."""
        return self.done[:, min(t, self.steps)]


def first_solution(
    problem: LacamProblem,
    deadline: float,
    *,
    seed: int = 0,
    memory: int = DEFAULT_MEMORY,
    spread: bool = True,
    pibt_runs: int = PIBT_RUNS,
) -> Configurations:
    """LaCAM's first solution whatever its length (it may be longer than the horizon); when none is found
    before the deadline, the conflict-free prefix to the configuration within the horizon with the most
    agents done (then the fewest steps left) that the search reached (``complete`` False: the agents not
    done there wait, which keeps it conflict-free). ``pibt_runs``: PIBT steps per successor, the best kept."""
    guide = scattered(problem, seed, deadline) if spread else None
    search = Lacam(problem, seed=seed, memory=memory, guide=guide, pibt_runs=pibt_runs)
    cells, stages = search.run(deadline, anytime=False) or search.closest(problem.horizon)
    done = tasks_done(problem, cells, stages)
    actions = configurations_to_actions(problem, cells, stages, cells.shape[1] - 1)
    return Configurations(cells, actions, done, complete=bool(done[:, -1].all()))


def scattered(problem: LacamProblem, seed: int, deadline: float) -> tuple[np.ndarray, np.ndarray]:
    """The scatter's table (:mod:`app.core.mapf.scatter`) in at most ``_SCATTER_SHARE`` of the time left
    (``_SCATTER_SHARE_LARGE`` above ``_SCATTER_SHARE_MAX_AGENTS`` agents), computed once per problem and seed."""
    if seed in problem.guides:
        return problem.guides[seed]
    now = time.perf_counter()
    share = _SCATTER_SHARE if problem.n <= _SCATTER_SHARE_MAX_AGENTS else _SCATTER_SHARE_LARGE
    keys, cells, _ = scatter(problem, seed, now + max(deadline - now, 0.0) * share)
    problem.guides[seed] = keys, cells
    return keys, cells


def tasks_done(p: LacamProblem, cells: np.ndarray, stages: np.ndarray) -> np.ndarray:
    """Per agent and step (cells and stages (N, L+1)): its task counts as done as the simulator counts success,
    delivered (the put-down done) for an agent with pickups, else at its goal."""
    at_goal = (cells == np.asarray(p.goals)[:, None]) | (np.asarray(p.npickups) > 0)[:, None]
    return at_goal & (stages == np.asarray(p.final)[:, None])


def _result(
    p: LacamProblem,
    found: tuple[np.ndarray, np.ndarray],
    solved: bool,
    nodes: int,
    first: float | None,
    seconds: float,
    message: str,
) -> LacamResult:
    steps = _steps(found)
    cells, stages = (a[:, : p.horizon + 1] for a in found)  # (N, len)
    actions = configurations_to_actions(p, cells, stages)
    full = np.concatenate([cells, np.repeat(cells[:, -1:], p.horizon + 1 - cells.shape[1], axis=1)], axis=1)
    # solved: every task done at the horizon (also when the solution goes on after it: an agent with pickups
    # that has delivered may still be pushed about)
    done_at_horizon = bool(tasks_done(p, cells, stages)[:, -1].all())
    return LacamResult(
        actions=actions,
        cells=full,
        solved=solved and done_at_horizon,
        fits_horizon=steps <= p.horizon,
        steps=steps,
        sum_of_costs=path_costs(full),
        lower_bound=p.lower_bound(),
        nodes=nodes,
        first_solution_seconds=first,
        seconds=seconds,
        message=message,
    )


_ACTIONS = np.array(["wait", "move-N", "move-S", "move-E", "move-W", "pick-up", "put-down"], dtype=object)


def configurations_to_actions(
    p: LacamProblem, cells: np.ndarray, stages: np.ndarray, length: int | None = None
) -> list[list[str]]:
    """Action lists of exactly ``length`` steps (default: the horizon) from per-agent cells and stages at
    t = 0..L (L <= length)."""
    length = p.horizon if length is None else length
    delta = np.diff(cells, axis=1)
    codes = np.zeros((p.n, length), dtype=np.int8)  # "wait"
    steps = codes[:, : delta.shape[1]]
    steps[delta == 1] = 3
    steps[delta == -1] = 4
    steps[delta == p.width] = 1  # after east and west: on a grid one cell wide, +-1 is north or south
    steps[delta == -p.width] = 2
    staged = (delta == 0) & (np.diff(stages, axis=1) > 0)
    picking = stages[:, :-1] < np.asarray(p.npickups)[:, None]
    steps[staged & picking] = 5
    steps[staged & ~picking] = 6
    return _ACTIONS[codes].tolist()


def path_costs(cells: np.ndarray) -> int:
    """Sum over agents of the last arrival at the final cell (as simulate() counts it)."""
    away = cells != cells[:, -1:]
    steps = cells.shape[1]
    last = np.where(away.any(axis=1), steps - 1 - np.argmax(away[:, ::-1], axis=1), -1)
    return int((last + 1).sum())
